"""Wall time of a default fit with the K-member default ensemble against the single network, side by
side in one process on the same data (interleaved, so a machine's drift hits both alike).

    python -m benchmarks.fit_speed [--quick] [--trials N] [--rounds R] [--threads T]

The data: N trials simulated at a θ drawn from the prior by a held-out network (benchmarks/data).
Each round fits them once with each ensemble, in alternating order. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from benchmarks.recovery import HELDOUT, agent_trials
from models.agent.bundle import load_bundle
from models.inference import FitOptions, fit


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.fit_speed")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--rounds", type=int, default=None)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    trials = args.trials or (30 if args.quick else 500)
    rounds = args.rounds or (1 if args.quick else 2)
    options = (
        FitOptions.of(
            starts=1,
            particles=8,
            max_iterations=1,
            scoring_iterations=1,
            scoring_particles=16,
            uncertainty_particles=16,
            goodness_replicates=1,
        )
        if args.quick
        else FitOptions()
    )
    fitters = {"ensemble": load_bundle("default"), "single": load_bundle("single")}
    simulator = load_bundle(HELDOUT[0])
    spec = fitters["ensemble"].spec
    theta = spec.sample_theta((), torch.Generator().manual_seed(args.seed))
    data = agent_trials(simulator, theta, trials, args.seed, 0.05)
    walls: dict[str, list[float]] = {name: [] for name in fitters}
    phases: dict[str, list[dict]] = {name: [] for name in fitters}
    for r in range(rounds):
        order = list(fitters) if r % 2 == 0 else list(reversed(fitters))
        for name in order:
            t0 = time.monotonic()
            res = fit(fitters[name], data, options.replaced(seed=args.seed))
            walls[name].append(time.monotonic() - t0)
            phases[name].append({k: round(v, 1) for k, v in res.timing.items()})
            print(
                json.dumps({"round": r, "fitter": name, "wall_s": walls[name][-1], "timing": phases[name][-1]}),
                flush=True,
            )
    median = {name: statistics.median(w) for name, w in walls.items()}
    report = {
        "benchmark": "fit_speed",
        "trials": trials,
        "rounds": rounds,
        "threads": torch.get_num_threads(),
        "networks": {name: f.size for name, f in fitters.items()},
        "wall_s": walls,
        "median_wall_s": median,
        "ratio": median["ensemble"] / median["single"],
        "timing": phases,
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
