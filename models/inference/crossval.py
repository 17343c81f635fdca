"""k-fold cross-validated log-likelihood: how well a model predicts trials it was not fitted to.

Trials are split into k folds by a seeded shuffle (the split seed, so that two models are scored on
the same folds); fold j is fitted on the other folds and its own trials are scored at that fit's θ̂
by two independent particle filters (the intervals' particle count). The sum over folds compares
models without penalising parameters by formula, each fold can run as its own job, and two models'
per-trial held-out log-likelihoods are compared pairwise (`compare_cross_validated`).

    cv_fold(ensemble, trials, options, folds, j, split_seed)  ->  {"fold", "trials", "log_likelihood", ...}
    summarise_folds([...])                                    ->  {"log_likelihood", "monte_carlo_se", ...}
    compare_cross_validated(a, b, level)                      ->  {"better", "statistic", ...}

Example (two folds of a small dataset, with the quick options of the tests)::

    folds = [cv_fold(ensemble, trials, options, 2, j, split_seed=0) for j in range(2)]
    summary = summarise_folds(folds)   # summary["log_likelihood"], summary["monte_carlo_se"]
"""

from __future__ import annotations

import math
from typing import Any, Callable, Mapping

import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference.compare import NotComparable, paired_test
from models.inference.filtering import paired_variance, run_filters
from models.inference.options import FitOptions, uncertainty_particle_count
from models.inference.pipeline import fit
from models.inference.policy import PolicyModel

MAX_FOLDS = 20


def fold_of(n_trials: int, folds: int, seed: int) -> torch.Tensor:
    """(N,) each trial's fold, 0..folds−1, as even as a seeded shuffle makes them."""
    if not 2 <= folds <= min(MAX_FOLDS, n_trials):
        raise ValueError(
            f"folds must be between 2 and {min(MAX_FOLDS, n_trials)} (the trials, at most {MAX_FOLDS}), got {folds}"
        )
    order = torch.randperm(n_trials, generator=torch.Generator().manual_seed(seed))
    out = torch.empty(n_trials, dtype=torch.long)
    out[order] = torch.arange(n_trials) % folds
    return out


def cv_fold(
    ensemble: Ensemble,
    trials: Trials,
    options: FitOptions,
    folds: int,
    j: int,
    split_seed: int,
    progress: Callable[[dict], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    on_phase: Callable[[dict], None] | None = None,
) -> dict[str, Any]:
    """Fold j of `folds`: fit on the other folds' trials (the options as given, seed + j, without
    intervals), then the held-out trials' log-likelihoods at its θ̂ from two independent filters
    (their mean, and its Monte Carlo variance from their disagreement).

    Parameters:
        ensemble, trials, options: as for `fit`; options.fixed holds for the fold's fit too.
        folds, j: the number of folds and this fold's number (0-based).
        split_seed: the seed of the trials' shuffle into folds: the same for every model compared.
        progress, should_cancel, on_phase: passed to the fold's fit (a job's progress and cancel).
    """
    which = fold_of(trials.n, folds, split_seed)
    held = torch.nonzero(which == j).squeeze(1)
    train = torch.nonzero(which != j).squeeze(1)
    result = fit(
        ensemble,
        trials.subset(train).trimmed(),
        options.replaced(uncertainty=False, seed=options.seed + j),
        progress=progress,
        should_cancel=should_cancel,
        on_phase=on_phase,
    )
    test = trials.subset(held).trimmed()
    spec = ensemble.spec
    theta = spec.theta_vector(result.theta, test.states.dtype)
    sigma = torch.tensor([result.motor_noise["action_v"], result.motor_noise["action_w"]], dtype=test.states.dtype)
    model = PolicyModel(spec, ensemble.actor, spec.world.dt)
    gen = torch.Generator().manual_seed(options.seed * 7919 + j)
    particles = uncertainty_particle_count(options.resolved(), trials.n)
    first, second = run_filters(model, test, [(theta, sigma)] * 2, particles, gen, options.resolved())
    per_trial = 0.5 * (first.log_marginal.double() + second.log_marginal.double())
    return {
        "fold": j,
        "folds": folds,
        "split_seed": split_seed,
        "trials": [test.ids[i] for i in range(test.n)],
        "per_trial_log_likelihood": per_trial.tolist(),
        "log_likelihood": float(per_trial.sum()),
        # the mean of two filters: half one filter's variance
        "monte_carlo_variance": 0.5 * paired_variance(first.log_marginal, second.log_marginal),
        "theta": result.theta,
        "converged": result.converged,
        "fitted_trials": int(train.numel()),
    }


def summarise_folds(folds: list[dict]) -> dict[str, Any]:
    """The cross-validated log-likelihood over all folds: the sum, its Monte Carlo error, per fold,
    and every trial's held-out log-likelihood (in trial-id order) for a paired comparison."""
    ordered = sorted(folds, key=lambda f: f["fold"])
    per_trial = sorted((trial, ll) for f in ordered for trial, ll in zip(f["trials"], f["per_trial_log_likelihood"]))
    variance = sum(f["monte_carlo_variance"] for f in ordered)
    return {
        "folds": len(ordered),
        "split_seed": ordered[0]["split_seed"] if ordered else None,
        "log_likelihood": sum(f["log_likelihood"] for f in ordered),
        "monte_carlo_se": math.sqrt(variance),
        "per_fold": [
            {
                "fold": f["fold"],
                "log_likelihood": f["log_likelihood"],
                "trials": len(f["trials"]),
                "monte_carlo_se": math.sqrt(f["monte_carlo_variance"]),
                "estimates": f["theta"],
                "converged": f["converged"],
            }
            for f in ordered
        ],
        "trials": [trial for trial, _ in per_trial],
        "per_trial_log_likelihood": [ll for _, ll in per_trial],
    }


def compare_cross_validated(a: Mapping, b: Mapping, level: float = 0.05) -> dict[str, Any]:
    """Which of two models predicts held-out trials better: the normal test on the per-trial
    differences of their cross-validated log-likelihoods (positive statistic: a predicts better).
    Held-out scoring already charges a model for what it overfits, so there is no parameter
    correction. a, b: `summarise_folds` outputs on the same folds of the same trials, else
    NotComparable."""
    if (a["folds"], a["split_seed"]) != (b["folds"], b["split_seed"]):
        raise NotComparable(
            f"the cross-validations used other folds ({a['folds']} folds, split seed {a['split_seed']} "
            f"against {b['folds']}, {b['split_seed']}): cross-validate both fits with the same folds and seed",
            "fits",
        )
    if list(a["trials"]) != list(b["trials"]):
        raise NotComparable("the cross-validations scored different trials", "fits")
    la = torch.tensor(a["per_trial_log_likelihood"], dtype=torch.float64)
    lb = torch.tensor(b["per_trial_log_likelihood"], dtype=torch.float64)
    mc = math.hypot(a["monte_carlo_se"], b["monte_carlo_se"])
    return {
        "test": "cross-validated",
        "folds": a["folds"],
        "split_seed": a["split_seed"],
        "log_likelihood": {"a": a["log_likelihood"], "b": b["log_likelihood"]},
        "log_likelihood_difference": a["log_likelihood"] - b["log_likelihood"],
        "monte_carlo_se_of_difference": mc,
        **paired_test(la - lb, 0.0, mc, level),
    }
