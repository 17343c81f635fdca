"""Refinement: scoring steps on the intervals' own filters where their score says θ̂ is clearly not
the maximum (see docs/design/refinement.md)."""

from __future__ import annotations

import math
import time
from typing import Callable

import torch

from models.data.trials import Trials
from models.inference.intervals import Filtered, uncertainty_scores
from models.inference.options import FitCancelled, FitOptions
from models.inference.parameters import Parameters, motor_fields
from models.inference.policy import PolicyModel
from models.inference.scores import (
    centred_information,
    denoised_information,
    parameter_names,
    score_at_estimate,
    score_statistic,
)
from models.inference.scoring import count_unsaturated, scoring_step


def refine(
    model: PolicyModel,
    trials: Trials,
    params: Parameters,
    options: FitOptions,
    gen: torch.Generator | None,
    particles: int,
    progress: Callable[[dict], None] | None,
    should_cancel: Callable[[], bool] | None,
    first_iteration: int,
) -> tuple[Filtered, dict | None, list[dict], torch.Tensor | None]:
    """The intervals' scores at θ̂, after scoring steps on them where they say θ̂ is clearly not
    the maximum (off_maximum).

    The fit's own filters (scoring's 8 × particles) lose trials where the agent stops, and their
    maximum then is not the likelihood's; the intervals' filters (16 ×) see it closer. On 20
    simulated agents (500 trials each) 4 fits ended 7–13 standard errors from that maximum and held
    26 of the 48 misses of the 90 % intervals. So from such a θ̂: steps as scoring's (scoring_step)
    on the intervals' scores, until the score statistic is within 1 per parameter plus 2 sd of zero
    and no Newton step is over 2 standard errors, or refine_iterations steps are spent. It is a local
    method: far from the maximum the scores' information is inflated by the misfit and the steps are
    short. A step whose log-likelihood is lower than where it started by more than twice the Monte
    Carlo standard error of the difference (Newton overshoots where the information understates the
    curvature) is undone, and the steps after it are half as long. (Not by the score statistic: on a
    simulated agent a step raised it 35 → 63 while the log-likelihood rose by 36.) A fit already at
    its maximum pays nothing. Returns (the two filters at the final θ̂, as uncertainty_scores; the
    refinement's record or None; its trace; the Monte Carlo covariance of the last landing kept,
    H⁻¹CH⁻¹, or None)."""
    here = uncertainty_scores(model, trials, params, particles, gen, options)
    names = parameter_names(params)
    lo, hi = params.phi_box()
    cap = options.tuning.max_step * (hi - lo)
    unsaturated = count_unsaturated(trials)
    trace: list[dict] = []
    record: dict | None = None
    landing_cov: torch.Tensor | None = None
    # the last point kept: (φ, its filters, its score, the landing cov)
    kept: tuple[torch.Tensor, Filtered, dict, torch.Tensor | None] | None = None
    length = 1.0  # of the next step, as a fraction of scoring's
    for step_index in range(options.refine_iterations + 1):
        try:  # the score at θ̂ as the intervals will report it (laplace)
            at = score_at_estimate(*here.scores, torch.linalg.inv(centred_information(*here.scores)[0]), names)
        except RuntimeError:  # singular: laplace will say so
            break
        if record is None:
            if options.refine_iterations == 0 or off_maximum(at) is None:
                break
            record = {
                "from": model.spec.theta_dict(params.theta().detach()),
                "particles": particles,
                "score_statistic": [at["score_statistic"]],
                "log_likelihood": [float(here.per_trial.sum())],
                "steps": 0,
                "undone": 0,
                "reached": False,
            }
        else:
            record["score_statistic"].append(at["score_statistic"])
            record["log_likelihood"].append(float(here.per_trial.sum()))
            if (
                at["score_statistic"] < len(names) + 2 * at["score_statistic_sd"]
                and max(abs(x) for x in at["newton_step_over_se"].values()) < 2
            ):
                record["reached"] = True
                break
            assert kept is not None  # set by the step that came before (record is set)
            before = kept[1]
            if float(here.per_trial.sum()) < float(before.per_trial.sum()) - 2 * math.sqrt(
                here.variance() + before.variance()
            ):
                phi, here, at, landing_cov = kept
                params.set_phi(phi)
                record["undone"] += 1
                trace[-1]["undone"] = True
                length /= 2  # downhill: back, and shorter steps
        if step_index == options.refine_iterations:
            break
        if should_cancel is not None and should_cancel():
            raise FitCancelled("fit cancelled")
        t_it = time.monotonic()
        # The step as scoring's: far from the maximum the centred information need not be positive
        # definite, and the de-noised BHHH one bounds the steps.
        info = denoised_information(*here.scores)
        info_inv = torch.linalg.inv(info)
        g, _, spread, _, _ = score_statistic(*here.scores, info_inv)
        phi = params.phi()
        kept = (phi, here, at, landing_cov)
        params.set_phi(phi + length * (scoring_step(phi, g, info, cap, (lo, hi), unsaturated) - phi))
        landing_cov = spread @ info_inv
        here = uncertainty_scores(model, trials, params, particles, gen, options)
        record["steps"] += 1
        entry = {
            "iteration": first_iteration + len(trace),
            "phase": "refine",
            "step": record["steps"],
            "trials": trials.n,
            "log_likelihood": float(here.per_trial.sum()),
            "theta": model.spec.theta_dict(params.theta().detach()),
            **motor_fields(params.sigma()),
            "start": None,
            "particles": particles,
            "seconds": time.monotonic() - t_it,
        }
        trace.append(entry)
        if progress is not None:
            progress(entry)
    return here, record, trace, landing_cov


def off_maximum(at: dict) -> str | None:
    """The component of the largest Newton step where the score at θ̂ says θ̂ is clearly not the
    maximum (a score statistic beyond 3 per parameter plus 3 of its sds, and a Newton step over 3
    standard errors), else None."""
    steps = at["newton_step_over_se"]
    name = max(steps, key=lambda k: abs(steps[k]))
    if at["score_statistic"] > 3 * len(steps) + 3 * at["score_statistic_sd"] and abs(steps[name]) > 3:
        return name
    return None


# What the warnings that a fit's intervals are not to be trusted advise.
