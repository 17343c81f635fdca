"""Likelihood benchmark: seconds per likelihood + gradient step, and particle-steps per second.

    python -m benchmarks.likelihood [--quick] [--threads N] [--ensemble default]

Sizes: the paper's (N=500 trials, T=15 steps, L=50 particles) and N=100, T=15, L=10. A step is
one evaluation of the complete-data log-likelihood of all trials × particles with its gradient
with respect to θ and σ_a (what one M-step iteration costs: backward_in_chunks on the draws'
standardised noise, as the fit runs it); the particle filter (one E-step) is timed too. Peak RSS and threads are reported. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from models import belief as B
from models.bundle import load_bundle
from models.likelihood import (PolicyModel, backward_in_chunks, particle_filter, prior_observations,
                               standardised_noise)
from models.trials import Trials

SIZES = ((500, 15, 50), (100, 15, 10))


def synthetic_trials(spec, n: int, T: int, gen: torch.Generator) -> Trials:
    """n trials of exactly T rows driven by smooth random joystick actions in the default world."""
    state = torch.zeros((n, 5))
    d = 1.0 + 3.0 * torch.rand(n, generator=gen)
    ang = (torch.rand(n, generator=gen) * 2 - 1) * spec.target_angle
    state[:, 0], state[:, 1] = -d * torch.cos(ang), -d * torch.sin(ang)
    action = torch.stack((0.5 + 0.4 * torch.rand(n, generator=gen), 0.3 * torch.randn(n, generator=gen)), -1)
    states, actions = [], []
    w = spec.world
    for _ in range(T):
        action = (action + 0.1 * torch.randn((n, 2), generator=gen)).clamp(-0.95, 0.95)
        states.append(state)
        actions.append(action)
        state = B.transition(state, action, torch.tensor(w.gain_v), torch.tensor(w.gain_w), w.dt)
    return Trials(torch.stack(states, 1), torch.stack(actions, 1), torch.ones((n, T), dtype=torch.bool),
                  list(range(n)))


def time_size(model: PolicyModel, n: int, T: int, L: int, repeats: int, gen) -> dict:
    spec = model.spec
    trials = synthetic_trials(spec, n, T, gen)
    theta0 = spec.theta_centre()
    eps = standardised_noise(model, trials, theta0, prior_observations(model, trials, theta0, L, gen))
    theta = theta0.clone().requires_grad_(True)
    log_sigma = torch.tensor(-2.0, requires_grad=True)
    times = []
    for _ in range(repeats + 1):  # the first run warms up allocators and kernels
        t0 = time.perf_counter()
        backward_in_chunks(model, trials, lambda: theta, log_sigma.exp, eps, 1.0, noise=True)
        times.append(time.perf_counter() - t0)
        theta.grad = None
        log_sigma.grad = None
    step_s = min(times[1:])
    t0 = time.perf_counter()
    particle_filter(model, trials, theta0, torch.tensor(0.1), L, gen)
    pf_s = time.perf_counter() - t0
    return {"N": n, "T": T, "L": L, "seconds_per_step": round(step_s, 4),
            "particle_steps_per_s": round(n * T * L / step_s),
            "particle_filter_s": round(pf_s, 4), "particle_filter_steps_per_s": round(n * T * L / pf_s)}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.likelihood")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--ensemble", default="default")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    ens = load_bundle(args.ensemble)
    model = PolicyModel(ens.spec, ens.actor, ens.spec.world.dt)
    gen = torch.Generator().manual_seed(0)
    repeats = 1 if args.quick else 3
    results = [time_size(model, n, T, L, repeats, gen) for n, T, L in SIZES]
    report = {"benchmark": "likelihood", "threads": torch.get_num_threads(),
              "actor_hidden": ens.manifest["architecture"]["actor"]["hidden"],
              "sizes": results, "paper_size_seconds_per_step": results[0]["seconds_per_step"],
              "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
