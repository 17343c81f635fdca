"""Likelihood benchmark: seconds per likelihood + gradient step, and particle-steps per second.

    python -m benchmarks.likelihood [--quick] [--threads N] [--ensemble default]

Sizes: the paper's (N=500 trials, T=15 steps, L=50 particles) and N=100, T=15, L=10. A step is
one evaluation of the complete-data log-likelihood of all trials × particles with its gradient
with respect to θ and σ_a (what one of an M-step's Adam steps costs: backward_in_chunks on the
draws' standardised noise, as the fit runs it); the draws' prefix trees, built once per M-step
(prefix_tree_s), and the particle filter (one E-step) are timed too.

The trials are the shipped agent's own (θ at the prior centre, motor noise 0.05), cut to exactly T
rows, so that the particle filter's posterior draws are the ones a fit's M-step runs on. Those
share their early history, which the likelihood evaluates once per distinct prefix: the step is
timed on them (seconds_per_step, the headline) and on independent prior draws, where every row is
distinct (seconds_per_step_distinct_draws, the worst case). Peak RSS and threads are reported.
With --threads N the work is spread as a fit spreads it (models.runtime.parallel: the filter's shards and
the gradient's chunks over N threads, torch's ops one thread each).
The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from benchmarks.recovery import agent_trials as simulated_trials
from models.agent.bundle import load_bundle
from models.data.trials import Trials
from models.inference.likelihood import (
    backward_in_chunks,
    distinct_prefixes,
    draw_chunks,
    prior_observations,
    standardised_noise,
)
from models.inference.particle_filter import sharded_particle_filter
from models.inference.policy import PolicyModel
from models.runtime import parallel
from models.runtime.allocator import retain_freed_memory

SIZES = ((500, 15, 50), (100, 15, 10))


def agent_trials(ensemble, theta: torch.Tensor, n: int, T: int, sigma_a: float, seed: int) -> Trials:
    """n trials of exactly T rows: the ensemble's agent at θ with motor noise σ_a, from random starts,
    keeping trials that last at least T rows and cutting them there."""
    kept: list[Trials] = []
    have = 0
    while have < n:
        batch = simulated_trials(ensemble, theta, 2 * n, seed + len(kept), sigma_a)
        long_enough = torch.nonzero(batch.lengths >= T).squeeze(1)[: n - have]
        kept.append(batch.subset(long_enough))
        have += len(long_enough)
    return Trials(
        torch.cat([k.states[:, :T] for k in kept]),
        torch.cat([k.actions[:, :T] for k in kept]),
        torch.ones((n, T), dtype=torch.bool),
        list(range(n)),
    )


def _step_seconds(model: PolicyModel, trials: Trials, eps: torch.Tensor, repeats: int) -> tuple[float, float]:
    """(seconds per gradient step on the draws' chunks, seconds to build the chunks' prefix trees:
    once per M-step, for all of its Tuning.m_steps gradient steps)."""
    theta = model.spec.theta_centre().requires_grad_(True)
    log_sigma = torch.tensor(-3.0, requires_grad=True)
    times, tree_times = [], []
    for _ in range(repeats + 1):  # the first run warms up allocators and kernels
        t0 = time.perf_counter()
        chunks = draw_chunks(trials, eps)
        tree_times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        backward_in_chunks(model, chunks, lambda: theta, log_sigma.exp, 1.0, noise=True)
        times.append(time.perf_counter() - t0)
        theta.grad = None
        log_sigma.grad = None
    return min(times[1:]), min(tree_times[1:])


def time_size(ensemble, model: PolicyModel, n: int, T: int, L: int, repeats: int, gen) -> dict:
    spec = model.spec
    theta = spec.theta_centre()
    sigma_a = torch.tensor(0.05)
    trials = agent_trials(ensemble, theta, n, T, float(sigma_a), seed=n)
    t0 = time.perf_counter()
    pf = sharded_particle_filter(model, trials, theta, sigma_a, L, gen)
    pf_s = time.perf_counter() - t0
    posterior = standardised_noise(model, trials, theta, pf.obs)
    prior = standardised_noise(model, trials, theta, prior_observations(model, trials, theta, L, gen))
    step_s, tree_s = _step_seconds(model, trials, posterior, repeats)
    distinct_s, _ = _step_seconds(model, trials, prior, repeats)
    return {
        "N": n,
        "T": T,
        "L": L,
        "seconds_per_step": round(step_s, 4),
        "particle_steps_per_s": round(n * T * L / step_s),
        "prefix_tree_s": round(tree_s, 4),
        "seconds_per_step_distinct_draws": round(distinct_s, 4),
        "distinct_prefix_fraction": round(_distinct_fraction(pf.obs), 3),
        "particle_filter_s": round(pf_s, 4),
        "particle_filter_steps_per_s": round(n * T * L / pf_s),
    }


def _distinct_fraction(draws: torch.Tensor) -> float:
    """The share of trial × particle × row prefixes o_{1:t} that are distinct (the nodes the
    likelihood evaluates), draws (N, L, T, 2) of trials that all last T rows."""
    n, L, T1, _ = draws.shape
    node = torch.arange(n).unsqueeze(1).expand(n, L)
    distinct = 0
    for t in range(1, T1):
        first, node = distinct_prefixes(node, draws[:, :, t])
        distinct += len(first)
    return distinct / (n * L * (T1 - 1))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.likelihood")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--ensemble", default="default")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    retain_freed_memory()  # as fit does
    ens = load_bundle(args.ensemble)
    model = PolicyModel(ens.spec, ens.actor, ens.spec.world.dt)
    gen = torch.Generator().manual_seed(0)
    repeats = 1 if args.quick else 3
    threads = torch.get_num_threads()
    with parallel.threads(threads):  # as fit spreads its work
        results = [time_size(ens, model, n, T, L, repeats, gen) for n, T, L in SIZES]
    report = {
        "benchmark": "likelihood",
        "threads": threads,
        "actor_hidden": ens.manifest["architecture"]["actor"]["hidden"],
        "sizes": results,
        "paper_size_seconds_per_step": results[0]["seconds_per_step"],
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
