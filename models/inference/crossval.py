"""k-fold cross-validated log-likelihood: how well a model predicts trials it was not fitted to.

Trials are split into k folds by a seeded shuffle; fold j is fitted on the other folds and its own
trials are scored at that fit's θ̂ by the particle filter (the intervals' particles). The sum over
folds compares models without penalising parameters by formula, and each fold can run as its own
job.

    cv_fold(ensemble, trials, options, folds, j)  ->  {"fold", "trials", "log_likelihood", ...}
    summarise_folds([...])                        ->  {"log_likelihood", "monte_carlo_se", ...}
"""

from __future__ import annotations

import math

import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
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


def cv_fold(ensemble: Ensemble, trials: Trials, options: FitOptions, folds: int, j: int) -> dict:
    """Fold j: fit on the other folds' trials (the options as given, without intervals), then the
    held-out trials' log-likelihoods at its θ̂ from two independent filters (their mean, and its
    Monte Carlo variance from their disagreement)."""
    which = fold_of(trials.n, folds, options.seed)
    held = torch.nonzero(which == j).squeeze(1)
    train = torch.nonzero(which != j).squeeze(1)
    result = fit(ensemble, trials.subset(train).trimmed(), options.replaced(uncertainty=False, seed=options.seed + j))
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
        "trials": [test.ids[i] for i in range(test.n)],
        "per_trial_log_likelihood": per_trial.tolist(),
        "log_likelihood": float(per_trial.sum()),
        # the mean of two filters: half one filter's variance
        "monte_carlo_variance": 0.5 * paired_variance(first.log_marginal, second.log_marginal),
        "theta": result.theta,
        "fitted_trials": int(train.numel()),
    }


def summarise_folds(folds: list[dict]) -> dict:
    """The cross-validated log-likelihood over all folds: the sum, its Monte Carlo error, per fold."""
    total = sum(f["log_likelihood"] for f in folds)
    variance = sum(f["monte_carlo_variance"] for f in folds)
    return {
        "folds": len(folds),
        "log_likelihood": total,
        "monte_carlo_se": math.sqrt(variance),
        "per_fold": [
            {"fold": f["fold"], "log_likelihood": f["log_likelihood"], "trials": len(f["trials"])}
            for f in sorted(folds, key=lambda f: f["fold"])
        ],
    }
