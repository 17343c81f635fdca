"""The filters of scoring, the intervals and the final log-likelihood, and the Monte Carlo error
of a filter's log-likelihood (see docs/design/paired-variance.md)."""

from __future__ import annotations

import torch

from models.data.trials import Trials
from models.inference.options import FitOptions
from models.inference.particle_filter import ParticleResult, sharded_particle_filter
from models.inference.policy import PolicyModel
from models.runtime import parallel


def run_filter(
    model: PolicyModel,
    trials: Trials,
    theta: torch.Tensor,
    sigma: torch.Tensor,
    particles: int,
    gen: torch.Generator | None,
    options: FitOptions,
    shard_trials: int | None = None,
) -> ParticleResult:
    """The filter of scoring, the intervals and the final log-likelihood: `particles`, and
    options.tuning.boost × as many on the trials it loses. (EM and the sensory check, which look for the
    basin, keep the plain filter: at EM's 16 or 32 particles the floor would boost most trials.)
    shard_trials: as sharded_particle_filter's."""
    return sharded_particle_filter(
        model,
        trials,
        theta,
        sigma,
        particles,
        gen,
        options.proposal,
        options.tuning.boost,
        options.tuning.boost_below,
        shard_trials,
    )


def run_filters(
    model: PolicyModel,
    trials: Trials,
    points: list[tuple[torch.Tensor, torch.Tensor]],
    particles: int,
    gen: torch.Generator | None,
    options: FitOptions,
) -> list[ParticleResult]:
    """run_filter at each (θ, σ_a) of points, the filters side by side over parallel.map's threads:
    each filter is one piece on all the trials, with its own generator (seeded from gen), so the
    results do not depend on the threads. Scoring, the sensory check's comparison and the intervals
    run their filters in pairs. A filter's shards pay its per-row overhead (about a thousand small ops
    a row) once each: on 500 simulated trials at 128 particles one filter took 4.5–5.0 s on one
    thread and its 4 shards 5.4–6.8 s, and two filters side by side 6.6–7.7 s on two threads against
    8.2–9.1 s for the two sharded filters one after the other."""
    gens = parallel.generators(gen, len(points))
    return parallel.map(
        lambda k: run_filter(model, trials, *points[k], particles, gens[k], options, shard_trials=trials.n),
        range(len(points)),
    )


def paired_variance(a: torch.Tensor, b: torch.Tensor) -> float:
    """Monte Carlo variance of one filter's summed log-likelihood from two independent filters'
    per-trial ones a, b (N,): ½ Σ_n (a_n − b_n)² (the trials' filters are independent).

    The weights' own estimate (log_marginal_variance) misses the variance that resampling carries
    along the ancestral lines. At 20 simulated agents' estimates (benchmarks.recovery, seed 7, two
    256-particle filters) this one's standard error was 1.4–3.0 × the weights' on the 16 whose
    filters kept their trials (median 1.8) and 3.5–9.8 × on three that lost some; over 30 pairs of
    16-particle filters on 40 trials it matched the sums' variance across filters (0.86 and 1.16 of
    it, on two seeds) where the weights' gave 0.8–1 %. Scoring's gains and the refinement's undo
    read it (EM and the sensory check, which run one filter per point, read the weights')."""
    return 0.5 * float(((a.double() - b.double()) ** 2).sum())


def log_marginal_variance(pf: ParticleResult, trials: Trials) -> float:
    """Monte Carlo variance of the summed log-marginal estimate, from the filter's own weights.

    With resampling at every row, the mean weight at row t has relative variance (L/ESS_t − 1)/L,
    so Var ln Ẑ_n ≈ Σ_t (1/ESS_t − 1/L) (L: the trial's own particles, boosted or not); trials are
    independent, so the variances add."""
    L = pf.particles.double().unsqueeze(1).expand_as(pf.ess)[trials.mask]
    ess = pf.ess.double()[trials.mask]
    return float((1.0 / ess - 1.0 / L).clamp_min(0).sum())
