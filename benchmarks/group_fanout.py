"""Group fan-out benchmark: the wall time of a group fit through the service, its cells spread over
W worker processes, for several W, against the serial run (W = 1).

    python -m benchmarks.group_fanout [--quick] [--subjects S] [--trials N] [--workers 1,2,4]
                                      [--seed S] [--options JSON]

For each W a real `irc serve` (embedded: SQLite, the filesystem broker, its worker with W
processes of one torch thread each; benchmarks.recovery_check.embedded_service) on a fresh home
gets the same upload: S subjects (10; --quick 2) of N trials each (40; --quick 12), subject k
simulated by the shipped default ensemble's agent at its own θ drawn from the prior. The group fit
(every component random, the cells fitted with --options: cheap ones by default, since what is
measured is the fan-out, not the science) is timed from its POST to its result. Reports per W the
wall time, its ratio to W = 1 (`speedup_vs_serial`) and whether the populations agree (the cells'
seeds do not depend on W, so they should be equal). The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from benchmarks.recovery_check import MOTOR_NOISE, embedded_service
from benchmarks.runlog import machine
from benchmarks.service import _csv
from models.agent.bundle import load_bundle
from models.data.simulate import simulate_dataset

CHEAP_CELLS = {"particles": 16, "starts": 1, "optimizer": "adam", "max_iterations": 10, "refine_iterations": 0}
QUICK_CELLS = {"particles": 8, "starts": 1, "optimizer": "adam", "max_iterations": 1, "refine_iterations": 0}


def group_csv(subjects: int, trials: int, seed: int) -> bytes:
    """`subjects` × `trials` simulated trials with a `subject` column (s0, s1, …), trial ids unique
    across subjects, each subject at its own θ from the prior."""
    ensemble = load_bundle("default")
    spec = ensemble.spec
    parts: list[dict] = []
    for k in range(subjects):
        theta = spec.theta_dict(spec.sample_theta((), torch.Generator().manual_seed(seed + k)))
        cols = simulate_dataset(ensemble, theta=theta, trials=trials, seed=seed + k, action_noise=MOTOR_NOISE).columns
        cols = {name: np.asarray(v) for name, v in cols.items()}
        cols["trial"] = cols["trial"] + k * trials
        cols["subject"] = np.array([f"s{k}"] * len(cols["trial"]), dtype=object)
        parts.append(cols)
    return _csv({name: np.concatenate([p[name] for p in parts]) for name in parts[0]})


def run_once(workers: int, content: bytes, options: dict) -> dict:
    """One group fit of `content` on a fresh service with `workers` worker processes."""
    from app.client import Client

    with embedded_service(workers, "irc-group-fanout-") as (url, key, home):
        path = home / "group.csv"
        path.write_bytes(content)
        with Client(url, key, max_poll_interval=1.0) as client:
            dataset = client.upload(path)
            t0 = time.monotonic()
            group = client.group_fit(dataset, options=options, wait=True)
            wall_s = time.monotonic() - t0
    result = group.result or {}
    return {
        "workers": workers,
        "status": group.status,
        "wall_s": round(wall_s, 1),
        "cells": len(result.get("cells") or []),
        "population": {k: p.get("mean") for k, p in (result.get("population") or {}).items()},
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.group_fanout")
    parser.add_argument("--quick", action="store_true", help="2 subjects × 12 trials, one EM iteration: the machinery")
    parser.add_argument("--subjects", type=int, default=None)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--workers", default="1,2,4", help="comma-separated worker process counts")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--options", default=None, help="each cell's fit options as JSON")
    args = parser.parse_args(argv)
    try:
        counts = [int(w) for w in args.workers.split(",")]
    except ValueError:
        parser.error(f"--workers {args.workers!r}: comma-separated whole numbers, e.g. 1,2,4")
    if not counts or min(counts) < 1:
        parser.error("--workers: each count at least 1")
    subjects = args.subjects or (2 if args.quick else 10)
    trials = args.trials or (12 if args.quick else 40)
    options = json.loads(args.options) if args.options else (QUICK_CELLS if args.quick else CHEAP_CELLS)
    content = group_csv(subjects, trials, args.seed)
    runs = []
    for w in counts:
        runs.append(run_once(w, content, options))
        print(f"W={w}: {runs[-1]['wall_s']} s ({runs[-1]['status']})", file=sys.stderr, flush=True)
    serial = next((r["wall_s"] for r in runs if r["workers"] == 1), None)
    for r in runs:
        r["speedup_vs_serial"] = round(serial / r["wall_s"], 2) if serial and r["wall_s"] else None
    report = {
        "benchmark": "group_fanout",
        "subjects": subjects,
        "trials_per_subject": trials,
        "options": options,
        "runs": runs,
        "populations_agree": all(r["population"] == runs[0]["population"] for r in runs),
        "cpu": machine()["cpu"],
        "cores": os.cpu_count(),
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
