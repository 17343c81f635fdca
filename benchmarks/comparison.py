"""The likelihood-ratio test's false-positive rate on data simulated from the smaller model.

    python -m benchmarks.comparison [--quick] [--replicates R] [--trials N] [--free a,b] [--extra c]
                                    [--log FILE]

Each replicate draws θ from the prior, simulates N trials with the shipped ensemble's own model at
that θ, and fits them twice: with `--free` components free and the `--extra` one fixed at its true
value (the smaller model, which is true), and with the extra one free too (the bigger). The test
should reject the smaller model at its level (5 %) about 5 % of the time; the p-values should be
uniform (a Kolmogorov–Smirnov distance to the uniform is reported). Rejections are counted twice:
all of them, and those whose verdict the Monte Carlo error of the log-likelihoods does not decide
(the comparison says when it does). Each replicate is two fits of
minutes: `--log FILE` keeps each finished replicate and a rerun with the same file fits only the
missing ones (benchmarks/runlog.py). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from benchmarks.runlog import RunLog
from models.agent.bundle import load_bundle
from models.data.trials import Trials
from models.inference import FitOptions, fit, simulate_like
from models.inference.compare import compare_fits
from models.task.env import sample_starts


def replicate(ens, r: int, trials: int, free: list[str], extra: str, options: FitOptions) -> dict:
    spec = ens.spec
    gen = torch.Generator().manual_seed(10_007 + r)
    theta = spec.sample_theta((), gen)
    start = sample_starts(spec, trials, gen)
    shell = Trials(
        start.unsqueeze(1),
        torch.zeros((trials, 1, 2)),
        torch.ones((trials, 1), dtype=torch.bool),
        list(range(1, trials + 1)),
    )
    data = simulate_like(ens, shell, theta, 0.05, gen)
    truth = spec.theta_dict(theta)
    held = {k: v for k, v in truth.items() if k not in free}
    small = fit(ens, data, options.replaced(fixed=held, seed=r))
    big = fit(ens, data, options.replaced(fixed={k: v for k, v in held.items() if k != extra}, seed=r))
    context = {"n_trials": data.n, "ensemble": {"sha256": ens.sha256}}
    out = compare_fits(small.to_json(**context), big.to_json(**context))
    return {
        "replicate": r,
        "statistic": out["test"]["statistic"],
        "p_value": out["test"]["p_value"],
        "rejects": out["test"]["rejects_smaller"],
        "decided_by_noise": out["test"]["decided_by_monte_carlo_error"],
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.comparison")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--replicates", type=int, default=None)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--free", default="gain_v,goal_radius")
    parser.add_argument("--extra", default="action_cost_v")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--log", metavar="FILE", default=None, help="keep finished replicates; continue from them")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    replicates = args.replicates or (2 if args.quick else 40)
    trials = args.trials or (20 if args.quick else 150)
    free = [x for x in args.free.split(",") if x]
    options = FitOptions.of(
        starts=1,
        particles=8 if args.quick else 16,
        max_iterations=2 if args.quick else None,
        scoring_particles=32 if args.quick else None,
        uncertainty_particles=32 if args.quick else None,
        goodness_replicates=0,
    )
    ens = load_bundle("default")
    t0 = time.monotonic()
    log = RunLog(Path(args.log), ("quick", "replicate", "trials", "free", "extra")) if args.log else None
    rows = []
    for r in range(replicates):
        key = {"quick": args.quick, "replicate": r, "trials": trials, "free": free, "extra": args.extra}
        row = log.get(key) if log is not None else None
        if row is None:
            row = {**replicate(ens, r, trials, free, args.extra, options), **key}
            if log is not None:
                log.append(row)
        rows.append(row)
        print(json.dumps(row), flush=True)
    report = {
        "benchmark": "comparison",
        "trials": trials,
        "free": free,
        "extra": args.extra,
        **summarise(rows),
        "wall_s": time.monotonic() - t0,
    }
    print(json.dumps(report))
    return report


def summarise(rows: list[dict]) -> dict:
    """Over the replicates: how often the test rejected the (true) smaller model, and how often it
    did so with a verdict that the Monte Carlo error does not decide (the rejections the service
    stands behind); the p-values' Kolmogorov–Smirnov distance to the uniform."""
    p = torch.tensor(sorted(x["p_value"] for x in rows), dtype=torch.float64)
    n = len(p)
    ks = float(torch.max(torch.maximum(torch.arange(1, n + 1) / n - p, p - torch.arange(n) / n)))
    return {
        "replicates": n,
        "false_positive_rate": sum(x["rejects"] for x in rows) / n,
        "false_positive_rate_not_decided_by_noise": sum(x["rejects"] and not x["decided_by_noise"] for x in rows) / n,
        "level": 0.05,
        "ks_distance_to_uniform": ks,
        "decided_by_monte_carlo_error": sum(x["decided_by_noise"] for x in rows),
    }


if __name__ == "__main__":
    main()
