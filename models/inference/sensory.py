"""The sensory check: the other hypotheses about how far the agent trusts its observations (see
docs/design/sensory-check.md)."""

from __future__ import annotations

import itertools
import math
from typing import Callable

import torch

from models.data.trials import Trials
from models.inference.em import Run, em, em_runs
from models.inference.filtering import log_marginal_variance, run_filters
from models.inference.options import FitOptions, scoring_particle_count
from models.inference.parameters import Parameters
from models.inference.particle_filter import ParticleResult, sharded_particle_filter
from models.inference.policy import PolicyModel
from models.runtime import parallel
from models.task.spec import TaskSpec

OBS_NOISE = ("obs_noise_v", "obs_noise_w")
TWIN_UNIT = 0.75  # the other hypotheses start three quarters of the way out in their half of the range


def sensory_twins(spec: TaskSpec, params: Parameters, options: FitOptions) -> list[Parameters]:
    """The current estimate with the free observation-noise components moved into every other
    combination of halves of their prior ranges (unit coordinates ±0.75), everything else as
    estimated: with both free, the three regimes (low, high), (high, low), (high, high) around an
    estimate in the (low, low) one; none when both are fixed."""
    moved = [i for i in (spec.index(n) for n in OBS_NOISE) if i in params.free_idx]
    unit = spec.theta_to_unit(params.theta().detach())
    own = tuple(float(unit[i]) > 0 for i in moved)
    twins = []
    for halves in itertools.product((False, True), repeat=len(moved)):
        if halves == own:
            continue
        u = unit.clone()
        for i, high in zip(moved, halves):
            u[i] = TWIN_UNIT if high else -TWIN_UNIT
        twins.append(Parameters(spec, options.fixed, spec.theta_from_unit(u), params.sigma().detach(), u.dtype))
    return twins


def sensory_check(
    model: PolicyModel,
    comparison_trials: Trials,
    em_trials: Trials,
    subset: Trials,
    params: Parameters,
    estimate_run: Run,
    options: FitOptions,
    gen: torch.Generator,
    progress: Callable[[dict], None] | None,
    should_cancel: Callable[[], bool] | None,
    first_iteration: int,
) -> tuple[dict | None, list[dict], Parameters | None, Run | None, ParticleResult | None]:
    """Try the other hypotheses about the agent's trust in its observations; keep the best.

    Behaviour can often be explained two ways: the agent trusts its observations (low observation
    noise) with one set of believed gains, or it ignores them and relies on its internal model (high
    observation noise) with another. Between the two lies a valley of the likelihood that EM does not
    cross: on a simulated agent (500 trials, obs_noise_v 0.82, obs_noise_w 0.44, gain_v 1.89) EM
    from 3 starts ended at obs_noise_v 0.07, gain_v 1.80, ln p̂ 1680 below the truth's (its 90 %
    interval 104 standard errors off). The two components need not agree, so each other
    combination of halves is tried (sensory_twins): a short EM run on the multi-start subset from
    there, then one particle filter on EM's trials (em_trials) at its end. The best of them goes on
    by EM on those (up to max_iterations), and replaces the estimate when its marginal
    log-likelihood on comparison_trials and the scoring particles (boosted, see run_filter) is higher
    by more than twice the Monte Carlo standard error of the difference. comparison_trials are the
    trials the fit goes on with, so that the winner's filter is scoring's first: EM's under
    scoring's approach (the comparison on all 500 of a simulated agent's trials took 6 s of the
    check's 35, and the approach used 150 of them), else all of them. Where the estimate's own EM
    run (estimate_run) had not converged, it goes on by as many iterations, in one batch with the
    hypothesis's run (see em_runs), before the two are compared: on another simulated agent a
    hypothesis won only by its extra iterations (135 above an estimate EM's 15 had left short), and
    the fit that followed it held 2 of 9 intervals, 9 of 9 without. (It went on only where the
    hypothesis had won against the estimate as it was, then the two were compared again: on seed
    8's agents 1–5 of benchmarks.recovery that was every time, one EM run after the other and a
    third filter.) The hypothesis's continued run goes on to max_iterations even when calm: at EM's
    16 particles two calm iterations are no sign of a maximum. On seed 7's agent 16 of
    benchmarks.recovery (the agent below) it fell calm after 4 (gains 21 and −7, se 12) and lost by
    149; run on, its iterations gained 75, 161, −210, 27, −35 and 194 (the se is far below their
    real spread), it won by 181, and the fit held 8 of 9 intervals against 2 (ln p̂ 11603 against
    11329; the truth's 11592–11600 by two 256-particle boosted filters).

    Why not compare the short runs themselves: on a simulated agent (500 trials, gain_w 1.08,
    proc_noise_w 0.72, obs_noise_w 0.10) EM ended at 1.54, 0.21, 0.28, 170 below the truth's
    log-likelihood on 128 particles. The short run from the low-noise half was the best hypothesis
    but still 740 below the estimate (at 128 particles; 1170 at EM's 32, whose bias differs between
    the two regimes by hundreds), and it took EM on all the trials to end 120 above it, next to the
    truth. Returns (the outcome, or None where both observation noises are fixed; the runs' trace;
    the parameters and EM run to continue from, the hypothesis's or the continued estimate's, or
    None, None where the estimate stands as it was; and the scoring-particle filter at the point the
    fit goes on from, which scoring takes as its first)."""
    spec = model.spec
    twins = sensory_twins(spec, params, options)
    if not twins:
        return None, [], None, None, None

    starts = [spec.theta_dict(twin.theta().detach()) for twin in twins]
    run_gens = parallel.generators(gen, len(twins))
    shorts = em_runs(
        model,
        subset,
        twins,
        options,
        run_gens,
        options.tuning.sensory_check_iterations,
        None,
        should_cancel,
        [None] * len(twins),
        phases=["sensory check"] * len(twins),
    )

    def end_filter(j: int) -> float:  # each hypothesis's marginal log-likelihood on EM's trials
        assert options.particles is not None  # resolved options (see FitOptions.resolved)
        pf = sharded_particle_filter(
            model,
            em_trials,
            twins[j].theta().detach(),
            twins[j].sigma().detach(),
            options.particles,
            run_gens[j],
            options.proposal,
        )
        return float(pf.log_marginal.sum())

    ends = parallel.map(end_filter, range(len(twins)))
    trace: list[dict] = []
    tried: list[dict] = []

    def number_on(entries: list[dict]) -> None:
        """Side-by-side runs' entries: numbered on from the fit's trace, then reported."""
        for e in entries:
            e["iteration"] = first_iteration + len(trace)
            trace.append(e)
            if progress is not None:
                progress(e)

    for j, short in enumerate(shorts):
        for e in short.trace:
            e["hypothesis"] = j
        number_on(short.trace)
        tried.append({"start": starts[j], "end": spec.theta_dict(twins[j].theta().detach()), "log_likelihood": ends[j]})
    best = max(range(len(twins)), key=lambda j: tried[j]["log_likelihood"])
    ours_run = None
    assert options.max_iterations is not None  # resolved options (see FitOptions.resolved)
    if estimate_run.converged:  # the hypothesis's run alone, numbered and reported as it goes
        run = em(
            model,
            em_trials,
            twins[best],
            options,
            gen,
            options.max_iterations,
            progress,
            should_cancel,
            start_index=None,
            first_iteration=first_iteration + len(trace),
            phase="sensory check",
            stop_when_calm=False,
        )
        trace.extend(run.trace)
    else:  # the hypothesis's run and the estimate's (the caller's params) in one batch
        run, ours_run = em_runs(
            model,
            em_trials,
            [twins[best], params],
            options,
            parallel.generators(gen, 2),
            options.max_iterations,
            None,
            should_cancel,
            [None, None],
            phases=["sensory check", "em"],
            stop_when_calm=[False, True],
        )
    for e in run.trace:
        e["hypothesis"], e["continued"] = best, True
    if ours_run is not None:
        number_on(run.trace + ours_run.trace)
    particles = scoring_particle_count(options, comparison_trials.n)

    points = [(p.theta().detach(), p.sigma().detach()) for p in (params, twins[best])]
    ours_pf, theirs_pf = run_filters(model, comparison_trials, points, particles, gen, options)
    (ours, ours_variance), (theirs, theirs_variance) = (
        (float(pf.log_marginal.sum()), log_marginal_variance(pf, comparison_trials)) for pf in (ours_pf, theirs_pf)
    )
    difference_se = math.sqrt(ours_variance + theirs_variance)
    continued = {
        "hypothesis": best,
        "iterations": run.iterations,
        "converged": run.converged,
        "end": spec.theta_dict(twins[best].theta().detach()),
        "particles": particles,
        "trials": comparison_trials.n,
        "log_likelihood": theirs,
        "estimate_log_likelihood": ours,
        "difference_se": difference_se,
    }
    if ours_run is not None:
        continued["estimate_continued"] = {"iterations": ours_run.iterations, "converged": ours_run.converged}
    switched = theirs > ours + 2.0 * difference_se
    outcome = {"hypotheses": tried, "best": best, "continued": continued, "switched": switched}
    if switched:
        return outcome, trace, twins[best], run, theirs_pf
    if ours_run is not None:
        return outcome, trace, params, ours_run, ours_pf
    return outcome, trace, None, None, ours_pf
