"""Benchmarks run and print one JSON object on their last line."""

import json
import subprocess
import sys


def test_training_benchmark_quick_shows_learning():
    proc = subprocess.run([sys.executable, "-m", "benchmarks.training", "--quick", "--threads", "1"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["benchmark"] == "training" and report["updates"] > 0 and report["env_steps"] > 0
    assert report["learning_happened"] and report["trained_return"] > report["untrained_return"]
