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


def _last_json(args):
    proc = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_likelihood_benchmark_quick_reports_both_sizes():
    report = _last_json(["benchmarks.likelihood", "--quick", "--threads", "1"])
    sizes = {(s["N"], s["T"], s["L"]): s for s in report["sizes"]}
    assert set(sizes) == {(500, 15, 50), (100, 15, 10)}
    assert all(s["seconds_per_step"] > 0 and s["particle_steps_per_s"] > 0 for s in sizes.values())
    assert report["peak_rss_mb"] > 0


def test_recovery_benchmark_quick_reports_every_parameter():
    report = _last_json(["benchmarks.recovery", "--quick", "--threads", "1"])
    per = report["self"]["per_parameter"]
    assert len(per) == 9 and all(0 <= v["coverage_90"] <= 1 for v in per.values())
    assert report["self"]["wall_s_per_fit"] > 0
