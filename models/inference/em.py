"""Monte Carlo EM: the E-step's posterior draws from the particle filter, the M-step by Adam on
their complete-data log-likelihood with the draws' standardised noise held fixed (see
docs/design/latent-noise.md); several runs batched into one set of M-step gradients."""

from __future__ import annotations

import math
import time
from typing import Callable, NamedTuple

import torch

from models.data.trials import Trials
from models.inference.filtering import log_marginal_variance
from models.inference.likelihood import (
    CHUNK_ROWS,
    backward_in_chunks,
    draw_chunks,
    prior_observations,
    standardised_noise,
)
from models.inference.options import FitCancelled, FitOptions
from models.inference.parameters import Parameters, motor_fields
from models.inference.particle_filter import ParticleResult, sharded_particle_filter
from models.inference.policy import PolicyModel
from models.runtime import parallel


class Run(NamedTuple):
    log_likelihood: float  # the last particle estimate of the marginal log-likelihood
    iterations: int
    converged: bool
    trace: list[dict]
    monte_carlo_cov: torch.Tensor | None  # (F+1, F+1) of the returned estimate, where known


def em(
    model: PolicyModel,
    trials: Trials,
    params: Parameters,
    options: FitOptions,
    gen: torch.Generator,
    max_iterations: int,
    progress: Callable[[dict], None] | None,
    should_cancel: Callable[[], bool] | None,
    start_index: int | None,
    first_iteration: int = 1,
    phase: str = "em",
    stop_when_calm: bool = True,
) -> Run:
    """EM from params (moved in place) on trials, with the threads to itself: em_runs of one run."""
    return em_runs(
        model,
        trials,
        [params],
        options,
        [gen],
        max_iterations,
        progress,
        should_cancel,
        [start_index],
        first_iteration,
        [phase],
        [stop_when_calm],
    )[0]


def em_runs(
    model: PolicyModel,
    trials: Trials,
    runs: list[Parameters],
    options: FitOptions,
    gens: list[torch.Generator],
    max_iterations: int,
    progress: Callable[[dict], None] | None,
    should_cancel: Callable[[], bool] | None,
    start_indices: list[int | None],
    first_iteration: int = 1,
    phases: list[str] | None = None,
    stop_when_calm: list[bool] | None = None,
) -> list[Run]:
    """EM from each of runs (moved in place) on the same trials, each run as it would go alone (its
    own generator, Adam, trace and stop) but their M-steps in one batch: θ and σ_a a row per trial.
    stop_when_calm (default all True): per run, whether it stops once converged (see Tuning.tol)
    or goes on to max_iterations, its converged flag then telling whether it was calm at the end.

    The multi-start's and the sensory check's short runs and its continued pair are independent
    fits of the same trials. Side by side, one a thread, the small ops of each held the GIL part of
    the time; batched, every gradient evaluation is one set of larger ops for all of them, in at
    least ALONE_CHUNKS chunks. Three short runs (100 simulated trials, 16 particles, a filter and 10
    M-step gradients each) took 2.76–3.33 s side by side on two threads and 2.19–2.23 s batched.
    Adam is elementwise, so one optimizer per run is the same as one over their stacked parameters;
    a run that has converged leaves the batch (unless it goes on, see stop_when_calm). Each
    iteration's filters (one per run, its own generator) run side by side. Entries report the
    iteration's seconds, shared by the batch."""
    phases = phases or ["em"] * len(runs)
    stop_when_calm = stop_when_calm or [True] * len(runs)
    opts = [torch.optim.Adam([p.z, p.log_sigma], lr=options.tuning.lr) for p in runs]
    mcem = options.estimator == "mcem"
    non_centred = mcem and options.tuning.latent == "noise"
    particles = options.particles
    assert particles is not None  # resolved options (see FitOptions.resolved)
    n = trials.n
    tol = options.tuning.tol * n
    traces: list[list[dict]] = [[] for _ in runs]
    last: list[tuple[float, float] | None] = [None] * len(runs)
    calm = [0] * len(runs)
    ll = [-math.inf] * len(runs)
    converged = [False] * len(runs)
    batch_trials: Trials | None = None
    batch_of: list[int] | None = None
    for it in range(1, max_iterations + 1):
        active = [r for r in range(len(runs)) if not (converged[r] and stop_when_calm[r])]
        if not active:
            break
        if should_cancel is not None and should_cancel():
            raise FitCancelled("fit cancelled")
        t_it = time.monotonic()
        thetas = [runs[r].theta().detach() for r in active]
        sigmas = [runs[r].sigma().detach() for r in active]

        def e_step(k: int) -> tuple[ParticleResult, torch.Tensor]:
            r = active[k]
            pf = sharded_particle_filter(model, trials, thetas[k], sigmas[k], particles, gens[r], options.proposal)
            if not mcem:
                return pf, prior_observations(model, trials, thetas[k], particles, gens[r])
            return pf, standardised_noise(model, trials, thetas[k], pf.obs) if non_centred else pf.obs

        steps = parallel.map(e_step, range(len(active)))
        if batch_of != active:  # the runs' trials one after the other (each run's draws are its own)
            batch_trials = trials if len(active) == 1 else trials.subset(torch.arange(n).repeat(len(active)))
            batch_of = active
        assert batch_trials is not None  # set on the first iteration (batch_of None)
        # The M-step's draws are fixed: their tree is built once.
        chunks = draw_chunks(
            batch_trials, torch.cat([obs for _, obs in steps]), em_chunk_rows(batch_trials.n, particles)
        )
        theta_fn: Callable[[], torch.Tensor]
        sigma_fn: Callable[[], torch.Tensor]
        if len(active) == 1:
            theta_fn, sigma_fn = runs[active[0]].theta, runs[active[0]].sigma
        else:

            def theta_fn() -> torch.Tensor:  # (R·n, D)
                return torch.cat([runs[r].theta().expand(n, -1) for r in active])

            def sigma_fn() -> torch.Tensor:  # (R·n, 2)
                return torch.cat([runs[r].sigma().expand(n, -1) for r in active])

        for _ in range(options.tuning.m_steps):
            for r in active:
                opts[r].zero_grad(set_to_none=True)
            backward_in_chunks(model, chunks, theta_fn, sigma_fn, -1.0 / n, noise=non_centred)  # ascend Q / n
            for r in active:
                opts[r].step()
        seconds = time.monotonic() - t_it
        for k, r in enumerate(active):
            pf = steps[k][0]
            ll[r] = float(pf.log_marginal.sum())
            noise = log_marginal_variance(pf, trials)
            entry = {
                "iteration": first_iteration + it - 1,
                "phase": phases[r],
                "trials": n,
                "log_likelihood": ll[r],
                "theta": model.spec.theta_dict(thetas[k]),
                **motor_fields(sigmas[k]),
                "start": start_indices[r],
                "ess_min": float(pf.ess[trials.mask].min()),
                "seconds": seconds,
            }
            previous = last[r]
            if previous is not None:
                gain = ll[r] - previous[0]
                se = math.sqrt(noise + previous[1])  # the two estimates are independent
                entry["gain"], entry["gain_se"] = gain, se
                # Calm: no gain beyond the noise, and no loss far beyond it either (a fixed number of
                # Adam steps can overshoot: after a switch to another sensory hypothesis one M-step
                # lost 2500, and counting that as calm stopped EM there). Losses of 2–3 se are common
                # near the maximum (the variance estimate is on the low side): 5 se, or a run never
                # settles.
                calm[r] = calm[r] + 1 if -(tol + 5.0 * se) <= gain <= max(tol, 2.0 * se) else 0
            traces[r].append(entry)
            if progress is not None:
                progress(entry)
            converged[r] = calm[r] >= options.tuning.patience
            last[r] = (ll[r], noise)
    return [Run(ll[r], len(traces[r]), converged[r], traces[r], None) for r in range(len(runs))]


# M-step chunks of an EM batch (em_runs), at least: on EM's 150 trials × 16 particles CHUNK_ROWS
# makes one, and one thread sat idle through EM and the sensory check's continued run. With two,
# an EM iteration on 150 simulated trials took 1.50–1.57 s against 1.78–1.96 s on two threads
# (three runs of 6 iterations each, interleaved; the filter's shards did not pay there, small ops:
# 0.33–0.35 s against 0.29–0.32 s). A constant, not the number of threads, so that the results do
# not depend on it.
ALONE_CHUNKS = 2


def em_chunk_rows(n_trials: int, particles: int) -> int:
    """Trials × particles per M-step chunk of an EM batch: at least ALONE_CHUNKS chunks."""
    return min(CHUNK_ROWS, -(-n_trials // ALONE_CHUNKS) * particles)
