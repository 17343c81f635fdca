"""Inverse Rational Control by Monte Carlo EM: the fit's phases in order.

    fit(ensemble, trials, options)  ->  FitResult

E-step: L observation sequences per trial drawn from p(o_{1:T} | s, a; θ_k) by the particle
filter (which also estimates the marginal log-likelihood for convergence and model comparison).
M-step: Adam on the sample average of the complete-data log-likelihood, the draws' standardised
observation noise held fixed (FitOptions.latent).
`estimator="prior-samples"` is the published variant (o drawn from O(o|s;θ) and redrawn every
iteration), kept so the two can be compared.

Uncertainty: observed information from the outer product of per-trial scores (Fisher identity:
the marginal score is the posterior mean of the complete-data score), in the natural scale of
each component (log scale for log-uniform ones); near-singular directions are reported.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Mapping, NamedTuple

import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference.diagnostics import warn_between_networks, warn_not_converged, warn_off_maximum
from models.inference.em import Run, em, em_runs
from models.inference.filtering import run_filter
from models.inference.goodness import box_edges, goodness_of_fit, goodness_warnings
from models.inference.intervals import Filtered, laplace, member_scores
from models.inference.options import FitOptions, scoring_particle_count, uncertainty_particle_count
from models.inference.parameters import MOTOR_CHANNELS, Parameters, motor_fields
from models.inference.particle_filter import ParticleResult
from models.inference.policy import PolicyModel
from models.inference.refine import refine
from models.inference.result import FitResult
from models.inference.scoring import scoring
from models.inference.sensory import sensory_check
from models.runtime import parallel
from models.runtime.allocator import retain_freed_memory
from models.task.spec import TaskSpec


def check_trials(ensemble: Ensemble, trials: Trials) -> None:
    if trials.n == 0:
        raise ValueError("no trials to fit")
    if not bool(trials.mask[:, 0].all()):
        raise ValueError("every trial needs its first row")
    if bool((trials.actions.abs() > 1 + 1e-6).any()):
        raise ValueError("actions must lie within [-1, 1]")


def fit(
    ensemble: Ensemble,
    trials: Trials,
    options: FitOptions = FitOptions(),
    progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    dt: float | None = None,
    on_phase: Callable[[dict], None] | None = None,
    member: int | None = None,
) -> FitResult:
    """Maximum-likelihood θ (and σ_a) for the recorded trials, by MCEM from one or several starts.

    It uses as many CPU threads as torch has (torch.set_num_threads), for its filters' shards and
    its gradients' chunks (see models.runtime.parallel); the result does not depend on how many. progress
    (each trace entry, as it is made) and should_cancel are called from the calling thread only, and so
    is on_phase: `{"phase": "intervals" | "goodness of fit", "step": 0, "steps": m}` as those phases
    begin, which make no trace entries of their own before they end (the intervals' refinement steps
    come through progress as phase "refine", up to refine_iterations).

    member: fit under member k's action with the ensemble's spread (the likelihood behind one
    member's score in the between-network spread, maximised instead of stepped once; for
    benchmarks.recovery's member-refits). Its result has no between-network part."""
    if member is not None and ensemble.size < 2:
        raise ValueError("a fit under one member with the ensemble's spread needs an ensemble of several networks")
    if member is not None and not 0 <= member < ensemble.size:
        raise ValueError(f"member {member} is not one of the ensemble's {ensemble.size} networks")
    with parallel.threads(torch.get_num_threads()):
        return _fit(ensemble, trials, options, progress, should_cancel, dt, on_phase, member)


@dataclass(frozen=True)
class FitContext:
    """What every phase of a fit reads and none changes: the model, the trials and their subsets,
    the resolved options, the fit's one generator (consumed in phase order), the callbacks."""

    model: PolicyModel
    trials: Trials  # all of them: scoring and the intervals
    em_trials: Trials  # the basin search's (EM, the sensory check, scoring's approach)
    start_trials: Trials  # the multi-start's short runs'
    options: FitOptions
    gen: torch.Generator
    progress: Callable[[dict], None] | None
    should_cancel: Callable[[], bool] | None
    on_phase: Callable[[dict], None] | None = None  # see fit

    @property
    def approach(self) -> bool:
        """Whether scoring climbs on EM's trials first (see FitOptions.scoring_approach)."""
        o = self.options
        return (
            searches(o) and o.optimizer == "scoring" and o.tuning.scoring_approach and self.em_trials.n < self.trials.n
        )


@dataclass(frozen=True)
class FitState:
    """Where a fit stands between phases. Each phase takes one and returns a new one."""

    params: Parameters
    iterations: int = 0  # entries of the trace so far, numbered from 1
    trace: tuple[dict, ...] = ()
    run: Run | None = None  # the optimizer's last run
    # A filter of scoring's particles at params that scoring may take as its first (the sensory
    # check's comparison).
    start_filter: ParticleResult | None = None
    timing: Mapping[str, float] = field(default_factory=dict)  # wall seconds per phase

    def advanced(self, entries: list[dict], seconds_key: str, seconds: float, **changes: Any) -> FitState:
        """This state with entries appended to the trace and the phase's seconds recorded."""
        return replace(
            self,
            iterations=self.iterations + len(entries),
            trace=self.trace + tuple(entries),
            timing={**self.timing, seconds_key: seconds},
            **changes,
        )


class Uncertainty(NamedTuple):
    """The intervals' phase: the two filters at the final θ̂ and what moved it there."""

    at_estimate: Filtered
    refinement: dict | None  # the refinement's record, where it stepped
    landing_cov: torch.Tensor | None  # its last landing's Monte Carlo covariance, where it stepped
    particles: int


def searches(options: FitOptions) -> bool:
    """Whether the fit searches for the basin (multi-start, EM, the sensory check) before scoring;
    a bootstrap refit (one explicit start at θ̂) is in the basin already and goes straight to it."""
    return options.optimizer == "adam" or options.start is None or options.starts > 1


def validated(options: FitOptions, ensemble: Ensemble, trials: Trials) -> FitOptions:
    """The options resolved (see FitOptions.resolved), after checking them and the trials."""
    if options.estimator not in ("mcem", "prior-samples"):
        raise ValueError(f"unknown estimator {options.estimator!r}; use 'mcem' or 'prior-samples'")
    options = options.resolved()
    if options.optimizer not in ("scoring", "adam"):
        raise ValueError(f"unknown optimizer {options.optimizer!r}; use 'scoring' or 'adam'")
    if options.optimizer == "scoring" and options.estimator != "mcem":
        raise ValueError("the prior-samples estimator has no posterior draws to score; use optimizer='adam'")
    if options.tuning.latent not in ("noise", "observations"):
        raise ValueError(f"unknown latent {options.tuning.latent!r}; use 'noise' or 'observations'")
    assert options.particles is not None  # resolved() sets it
    if options.particles < 2:
        raise ValueError("particles must be at least 2")
    check_trials(ensemble, trials)
    return options


def _fit(
    ensemble: Ensemble,
    trials: Trials,
    options: FitOptions,
    progress: Callable[[dict], None] | None,
    should_cancel: Callable[[], bool] | None,
    dt: float | None,
    on_phase: Callable[[dict], None] | None = None,
    member: int | None = None,
) -> FitResult:
    """The phases in order: starts → EM → sensory check → scoring → uncertainty → result."""
    options = validated(options, ensemble, trials)
    retain_freed_memory()  # the filter and the likelihood reallocate the same buffers all fit long
    spec = ensemble.spec
    model = PolicyModel(spec, ensemble.actor, spec.world.dt if dt is None else dt, member)
    trials = trials.to(dtype=trials.states.dtype)
    gen = torch.Generator().manual_seed(options.seed)
    t0 = time.monotonic()
    starts = start_points(spec, options, gen, trials.states.dtype)
    # The basin search's subsets: the first trials of one random order (drawn only where one is taken).
    scoring_fit = options.optimizer == "scoring"
    sizes = ([options.tuning.start_trials] if len(starts) > 1 else []) + (
        [options.tuning.em_trials] if scoring_fit else []
    )
    order = torch.randperm(trials.n, generator=gen) if any(trials.n > k > 0 for k in sizes) else None
    ctx = FitContext(
        model,
        trials,
        first_trials(trials, order, options.tuning.em_trials) if scoring_fit else trials,
        first_trials(trials, order, options.tuning.start_trials) if len(starts) > 1 else trials,
        options,
        gen,
        progress,
        should_cancel,
        on_phase,
    )
    state = search_starts(ctx, starts, t0)
    check = None
    if searches(options):
        state = run_em(ctx, state)
        if options.starts > 1 and options.tuning.sensory_check_iterations > 0:
            state, check = check_sensory_hypotheses(ctx, state)
    if scoring_fit:
        state = climb_by_scoring(ctx, state)
    t_fit = time.monotonic() - t0
    t1 = time.monotonic()
    uncertainty = None
    if options.uncertainty and bool(state.params.free_idx):
        _phase(ctx, "intervals", options.refine_iterations)
        state, uncertainty = estimate_uncertainty(ctx, state)
    result = assemble_result(ctx, state, uncertainty, check, t_fit)
    if uncertainty is not None:
        result.timing["uncertainty_s"] = time.monotonic() - t1
    result.timing["total_s"] = time.monotonic() - t0
    return result


def start_points(spec: TaskSpec, options: FitOptions, gen: torch.Generator, dtype: torch.dtype) -> list[torch.Tensor]:
    """The given θ or the prior centre, and for multi-start a Latin hypercube over the prior box (it
    spans every component's range, which a few plain prior draws often do not)."""
    starts = [spec.theta_vector(options.start, dtype)]
    if options.start is not None:
        spec.check_theta(starts[0])
    if options.starts > 1:
        starts.extend(spec.stratified_theta(options.starts - 1, gen, dtype).unbind(0))
    return starts


def search_starts(ctx: FitContext, starts: list[torch.Tensor], t0: float) -> FitState:
    """Multi-start (see docs/design/multi-start.md): a few EM iterations from each start on a subset of
    the trials (the choice of basin needs far fewer trials than the final estimate); the best by
    marginal likelihood goes on. One start: its parameters, nothing run."""
    spec, options = ctx.model.spec, ctx.options
    dtype = ctx.trials.states.dtype
    start_params = [Parameters(spec, options.fixed, s, options.tuning.sigma_a_start, dtype) for s in starts]
    if len(starts) == 1:
        return FitState(start_params[0])
    short_runs = em_runs(
        ctx.model,
        ctx.start_trials,
        start_params,
        options,
        parallel.generators(ctx.gen, len(starts)),
        options.tuning.start_iterations,
        None,
        ctx.should_cancel,
        list(range(len(starts))),
    )
    entries = [e for run in short_runs for e in run.trace]  # each numbered from 1, as its start says
    for e in entries:
        _report(ctx, e)
    best = max(range(len(starts)), key=lambda k: short_runs[k].log_likelihood)
    # The short runs' entries are numbered by start, not on from each other: EM numbers from 1.
    return FitState(start_params[best], trace=tuple(entries), timing={"starts_s": time.monotonic() - t0})


def run_em(ctx: FitContext, state: FitState) -> FitState:
    """EM on the basin search's trials until its gains are lost in the Monte Carlo noise: it reaches
    the basin robustly (see docs/design/basin-search.md)."""
    t = time.monotonic()
    params = state.params.copy()
    assert ctx.options.max_iterations is not None  # resolved options (see validated)
    run = em(
        ctx.model,
        ctx.em_trials,
        params,
        ctx.options,
        ctx.gen,
        ctx.options.max_iterations,
        ctx.progress,
        ctx.should_cancel,
        start_index=None,
    )
    return replace(
        state,
        params=params,
        iterations=run.iterations,
        trace=state.trace + tuple(run.trace),
        run=run,
        timing={**state.timing, "em_s": time.monotonic() - t},
    )


def check_sensory_hypotheses(ctx: FitContext, state: FitState) -> tuple[FitState, dict | None]:
    """The other hypotheses about the agent's trust in its observations (see
    docs/design/sensory-check.md); the state goes on from the one kept."""
    t = time.monotonic()
    params = state.params.copy()
    assert state.run is not None  # run_em's, which comes first
    check, entries, chosen, chosen_run, start_filter = sensory_check(
        ctx.model,
        ctx.em_trials if ctx.approach else ctx.trials,
        ctx.em_trials,
        ctx.start_trials,
        params,
        state.run,
        ctx.options,
        ctx.gen,
        ctx.progress,
        ctx.should_cancel,
        state.iterations + 1,
    )
    changes: dict[str, Parameters | Run | ParticleResult | None] = {"params": params, "start_filter": start_filter}
    if chosen is not None:  # another hypothesis (or the estimate after more EM) to go on from
        changes = {"params": chosen, "run": chosen_run, "start_filter": start_filter}
    return state.advanced(entries, "sensory_check_s", time.monotonic() - t, **changes), check


def climb_by_scoring(ctx: FitContext, state: FitState) -> FitState:
    """Fisher scoring to the maximum (see docs/design/scoring.md): first on EM's trials up to their
    maximum where the approach is on (see docs/design/basin-search.md), then on all of them."""
    options = ctx.options
    params = state.params.copy()
    t = time.monotonic()
    steps, start_filter = 0, state.start_filter
    if ctx.approach:  # the sensory check's filter (start_filter) ran on EM's trials too
        climb = scoring(
            ctx.model,
            ctx.em_trials,
            params,
            options,
            ctx.gen,
            options.tuning.scoring_iterations // 2,
            ctx.progress,
            ctx.should_cancel,
            start_index=None,
            first_iteration=state.iterations + 1,
            first_filter=start_filter,
            approach=True,
        )
        state = state.advanced(climb.trace, "approach_s", time.monotonic() - t)
        steps, start_filter = climb.iterations, None  # the filter was at the approach's start
        t = time.monotonic()
    run = scoring(
        ctx.model,
        ctx.trials,
        params,
        options,
        ctx.gen,
        options.tuning.scoring_iterations - steps,
        ctx.progress,
        ctx.should_cancel,
        start_index=None,
        first_iteration=state.iterations + 1,
        first_filter=start_filter,
        first_step=steps + 1,
    )
    return state.advanced(run.trace, "scoring_s", time.monotonic() - t, params=params, run=run, start_filter=None)


def estimate_uncertainty(ctx: FitContext, state: FitState) -> tuple[FitState, Uncertainty]:
    """The intervals' two filters at θ̂, after refining θ̂ on them where their score says it is not
    the maximum (see docs/design/refinement.md). The refinement may move θ̂ (and σ_a)."""
    params = state.params.copy()
    particles = uncertainty_particle_count(ctx.options, ctx.trials.n)
    at_estimate, refinement, entries, landing_cov = refine(
        ctx.model,
        ctx.trials,
        params,
        ctx.options,
        ctx.gen,
        particles,
        ctx.progress,
        ctx.should_cancel,
        state.iterations + 1,
    )
    state = replace(
        state, params=params, iterations=state.iterations + len(entries), trace=state.trace + tuple(entries)
    )
    return state, Uncertainty(at_estimate, refinement, landing_cov, particles)


def assemble_result(
    ctx: FitContext, state: FitState, uncertainty: Uncertainty | None, check: dict | None, t_fit: float
) -> FitResult:
    """The result at the final state: θ̂, the log-likelihood (the intervals' first filter, or a filter
    of scoring's particles without intervals), information criteria, intervals and warnings."""
    spec, options, params, trials = ctx.model.spec, ctx.options, state.params, ctx.trials
    if uncertainty is not None:
        per_trial = uncertainty.at_estimate.per_trial
        log_likelihood_se = math.sqrt(uncertainty.at_estimate.variance())
    else:
        assert options.particles is not None  # resolved options (see validated)
        final_particles = (
            scoring_particle_count(options, trials.n) if options.optimizer == "scoring" else options.particles
        )
        per_trial = run_filter(
            ctx.model, trials, params.theta().detach(), params.sigma().detach(), final_particles, ctx.gen, options
        ).log_marginal
        log_likelihood_se = None
    theta = params.theta().detach()
    k = len(params.free_idx) + MOTOR_CHANNELS
    n_obs = int(trials.mask.sum())
    total = float(per_trial.sum())
    # Set by then: the optimizer's last run (EM's or scoring's), and the optimizer by resolved().
    assert state.run is not None and options.optimizer is not None
    result = FitResult(
        theta=spec.theta_dict(theta),
        **motor_fields(params.sigma()),
        log_likelihood=total,
        log_likelihood_se=log_likelihood_se,
        aic=2 * k - 2 * total,
        bic=k * math.log(n_obs) - 2 * total,
        n_parameters=k,
        iterations=state.iterations,
        converged=state.run.converged,
        trace=list(state.trace),
        per_trial_log_likelihood=per_trial.tolist(),
        timing={**state.timing, "fit_s": t_fit},
        free=[spec.theta_names[i] for i in params.free_idx],
        fixed={spec.theta_names[i]: float(theta[i]) for i in params.fixed_idx},
        sensory_check=check,
        refinement=None if uncertainty is None else uncertainty.refinement,
    )
    warn_not_converged(result, options.optimizer, state.run)
    if uncertainty is not None:
        # A refined θ̂ is one Newton landing: its Monte Carlo error replaces the optimizer's.
        landing = state.run.monte_carlo_cov if uncertainty.landing_cov is None else uncertainty.landing_cov
        laplace(
            ctx.model,
            params,
            uncertainty.at_estimate.scores,
            result,
            landing,
            members=member_scores(ctx.model, params, uncertainty.at_estimate),
        )
        assert result.score_at_estimate is not None  # set by laplace
        result.score_at_estimate["particles"] = uncertainty.particles
        warn_off_maximum(result)
        warn_between_networks(result)
        if options.tuning.goodness_replicates > 0:
            _phase(ctx, "goodness of fit", 1)
            result.goodness_of_fit = goodness_of_fit(
                ctx.model, trials, params, per_trial, uncertainty.particles, options, ctx.gen
            )
    edges = box_edges(params)
    if result.goodness_of_fit is not None or edges:
        result.goodness_of_fit = {**(result.goodness_of_fit or {}), "at_box_edge": edges}
    result.warnings.extend(goodness_warnings(result.goodness_of_fit if uncertainty is not None else None, edges))
    return result


def _report(ctx: FitContext, entry: dict) -> None:
    if ctx.progress is not None:
        ctx.progress(entry)


def _phase(ctx: FitContext, phase: str, steps: int) -> None:
    """A phase without trace entries of its own begins (see fit's on_phase)."""
    if ctx.on_phase is not None:
        ctx.on_phase({"phase": phase, "step": 0, "steps": steps})


def first_trials(trials: Trials, order: torch.Tensor | None, n: int) -> Trials:
    """The first n trials in `order` (all of them when there are no more than n, or n is 0)."""
    return trials.subset(order[:n]).trimmed() if trials.n > n > 0 and order is not None else trials
