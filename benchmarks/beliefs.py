"""Belief-table benchmark: wall time of a fit's belief table (GET /v1/fits/{id}/beliefs), computed
as the beliefs job computes it (models.inference.beliefs.beliefs_of_fit in the job's chunks of
trials, the service's particles per trial).

    python -m benchmarks.beliefs [--quick] [--trials N] [--particles L] [--threads T] [--seed S]

The data: N trials (500; --quick 30) of the shipped default ensemble's own agent at a θ drawn from
the prior (motor noise 0.05), and the table at that θ, as a fit at the truth would have it. One
torch thread unless --threads says otherwise. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from app.core.settings import Settings
from benchmarks.recovery import agent_trials
from models.agent.bundle import load_bundle
from models.inference.beliefs import beliefs_of_fit
from worker.beliefs import CHUNK_TRIALS

MOTOR_NOISE = 0.05


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.beliefs")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--particles", type=int, default=None, help="default: the service's IRC_BELIEFS_PARTICLES")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=7)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    n = args.trials or (30 if args.quick else 500)
    particles = args.particles or Settings.model_fields["beliefs_particles"].default
    ensemble = load_bundle("default")
    spec = ensemble.spec
    theta = spec.sample_theta((), torch.Generator().manual_seed(args.seed))
    trials = agent_trials(ensemble, theta, n, args.seed, MOTOR_NOISE)
    result = {"estimates": spec.theta_dict(theta), "motor_noise": {"action_v": MOTOR_NOISE, "action_w": MOTOR_NOISE}}
    chunks: list[float] = []
    t0 = time.monotonic()
    table = beliefs_of_fit(
        ensemble,
        trials,
        result,
        particles=particles,
        seed=args.seed,
        chunk_trials=CHUNK_TRIALS,
        progress=lambda step, steps, done: chunks.append(time.monotonic() - t0),
    )
    wall = time.monotonic() - t0
    report = {
        "benchmark": "beliefs",
        "ensemble": "default",
        "networks": ensemble.size,
        "trials": trials.n,
        "rows": int(len(table["trial"])),
        "particles": particles,
        "chunk_trials": CHUNK_TRIALS,
        "threads": torch.get_num_threads(),
        "theta": {k: round(v, 4) for k, v in spec.theta_dict(theta).items()},
        "wall_s": wall,
        "seconds_per_trial": wall / trials.n,
        "chunk_done_s": [round(c, 2) for c in chunks],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
