"""Experiment-design benchmark: do the trials models.inference.design ranks informative shrink the
intervals more than the trials it ranks low?

    python -m benchmarks.design [--quick] [--trials N] [--extra E] [--agents K] [--seed S] [--threads T]
                                [--log FILE]

Per agent: θ drawn from the prior, N trials (100) simulated by a network in no fitting ensemble
(benchmarks/data/heldout-*), fitted with the defaults a lab gets; the design at the fit; then,
for the parameter whose interval the design says more trials can shrink most, E more trials (100)
of its best type and, separately, E of its worst type are simulated from the same agent and the
data refitted with each. Reports per agent the predicted interval ratios (best, worst) and the
observed ones (the refit's interval width over the first fit's). Each agent is three fits:
`--log FILE` keeps each finished agent and a rerun with the same file fits only the missing ones
(benchmarks/runlog.py; every agent has its own seeds, so agent k is the same in every run). The
last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from benchmarks.recovery import HELDOUT, agent_trials
from benchmarks.runlog import RunLog
from models.agent.bundle import load_bundle
from models.data.trials import Trials
from models.inference import FitOptions, fit, simulate_like
from models.inference.design import DesignOptions, candidate_starts, design, start_shell


def _concat(a: Trials, b: Trials) -> Trials:
    t = max(a.states.shape[1], b.states.shape[1])

    def pad(x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.pad(x, (0, 0, 0, t - x.shape[1])) if x.dim() == 3 else x

    mask = [torch.nn.functional.pad(m, (0, t - m.shape[1])) for m in (a.mask, b.mask)]
    return Trials(
        torch.cat([pad(a.states), pad(b.states)]),
        torch.cat([pad(a.actions), pad(b.actions)]),
        torch.cat(mask),
        list(range(1, a.n + b.n + 1)),
    )


def _width(result, name: str) -> float:
    low, high = result.intervals[name]
    return high - low


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.design", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--agents", type=int, default=1)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--extra", type=int, default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--action-noise", type=float, default=0.05)
    parser.add_argument("--log", metavar="FILE", default=None, help="keep finished agents; continue from them")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not HELDOUT:
        parser.error("needs a held-out network bundle under benchmarks/data/heldout-*")
    quick = args.quick
    trials, extra = args.trials or (24 if quick else 100), args.extra or (16 if quick else 100)
    options = (
        FitOptions.of(optimizer="adam", particles=12, max_iterations=4, m_steps=5, lr=0.08, starts=1)
        if quick
        else FitOptions()
    ).resolved()
    grid = DesignOptions(distances=(1.0, 4.0), bearings_deg=(-40.0, 0.0, 40.0), per_candidate=4, particles=32)
    design_options = grid if quick else DesignOptions(seed=args.seed)
    ensemble, simulator = load_bundle("default"), load_bundle(HELDOUT[0])
    spec = ensemble.spec
    gen = torch.Generator().manual_seed(args.seed)
    thetas = [spec.sample_theta((), gen) for _ in range(args.agents)]
    log = RunLog(Path(args.log), ("quick", "seed", "trials", "extra", "agent")) if args.log else None
    rows = []
    for k, theta in enumerate(thetas):
        key = {"quick": quick, "seed": args.seed, "trials": trials, "extra": extra, "agent": k + 1}
        logged = log.get(key) if log is not None else None
        if logged is not None:
            rows.append(logged)
            print(json.dumps(logged), file=sys.stderr, flush=True)
            continue
        more_gen = torch.Generator().manual_seed(args.seed * 1000 + k + 500)  # the added trials', per agent
        data = agent_trials(simulator, theta, trials, args.seed * 1000 + k, args.action_noise)
        t0 = time.monotonic()
        first = fit(ensemble, data, options.replaced(seed=args.seed * 1000 + k))
        plan = design(ensemble, data, first.to_json(), design_options)
        design_s = time.monotonic() - t0
        per = plan["per_parameter"]
        name = min(per, key=lambda c: per[c]["best"]["interval_ratio"])
        row = {"agent": k + 1, "parameter": name, "truth": spec.theta_dict(theta), "design_s": design_s}
        for which in ("best", "worst"):
            cell = per[name][which]
            starts = candidate_starts(
                torch.full((extra,), float(cell["distance"])), torch.full((extra,), math.radians(cell["bearing_deg"]))
            )
            more = simulate_like(simulator, start_shell(starts), theta, args.action_noise, more_gen).trimmed()
            refit = fit(ensemble, _concat(data, more), options.replaced(seed=args.seed * 1000 + k))
            row[which] = {
                "distance": cell["distance"],
                "bearing_deg": cell["bearing_deg"],
                # The design's ratio is for as many more trials as were recorded; E may differ.
                "predicted_interval_ratio": cell["interval_ratio"],
                "observed_interval_ratio": _width(refit, name) / _width(first, name),
            }
        row["best_shrank_more"] = row["best"]["observed_interval_ratio"] < row["worst"]["observed_interval_ratio"]
        row.update(key)
        if log is not None:
            log.append(row)
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    report = {
        "benchmark": "design",
        "quick": quick,
        "threads": torch.get_num_threads(),
        "trials": trials,
        "extra": extra,
        "agents": rows,
        "best_shrank_more": sum(r["best_shrank_more"] for r in rows),
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
