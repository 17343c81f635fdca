"""k-fold cross-validation (models/inference/crossval.py): the folds partition the trials, every
trial is scored once at a fit that did not see it, and the paired comparison of two models'
held-out log-likelihoods names the better one and rejects at about its level when neither is."""

import math

import pytest
import torch

from models.inference.compare import NotComparable
from models.inference.crossval import MAX_FOLDS, compare_cross_validated, cv_fold, fold_of, summarise_folds
from tests.models.inference.common import ENS, SPEC, _quick, simulate


def test_folds_partition_the_trials_evenly_and_depend_only_on_the_seed():
    which = fold_of(23, 5, seed=3)
    assert sorted(torch.bincount(which).tolist()) == [4, 4, 5, 5, 5]
    assert torch.equal(which, fold_of(23, 5, seed=3)) and not torch.equal(which, fold_of(23, 5, seed=4))
    for folds, n in ((1, 10), (11, 10), (MAX_FOLDS + 1, 100)):
        with pytest.raises(ValueError, match="folds must be between 2"):
            fold_of(n, folds, 0)


@pytest.mark.integration
def test_each_trial_is_scored_once_by_a_fit_of_the_other_folds():
    trials = simulate({"gain_v": 1.6}, 7, seed=21)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    options = _quick(fixed={k: v for k, v in centre.items() if k != "gain_v"}, seed=4, max_iterations=1)
    folds = [cv_fold(ENS, trials, options, 2, j, split_seed=7) for j in range(2)]
    which = fold_of(7, 2, 7)
    for j, f in enumerate(folds):
        assert f["trials"] == [trials.ids[i] for i in torch.nonzero(which == j).squeeze(1).tolist()]
        assert f["fitted_trials"] == 7 - len(f["trials"]) and f["theta"]["gain_v"] != centre["gain_v"]
        assert f["monte_carlo_variance"] >= 0 and math.isfinite(f["log_likelihood"])
    summary = summarise_folds(list(reversed(folds)))
    assert summary["trials"] == sorted(trials.ids) and summary["folds"] == 2 and summary["split_seed"] == 7
    assert summary["log_likelihood"] == pytest.approx(sum(summary["per_trial_log_likelihood"]))
    assert [p["fold"] for p in summary["per_fold"]] == [0, 1]


def _summary(per_trial: torch.Tensor, folds: int = 5, split_seed: int = 0, se: float = 0.0) -> dict:
    return {
        "folds": folds,
        "split_seed": split_seed,
        "trials": list(range(len(per_trial))),
        "per_trial_log_likelihood": per_trial.tolist(),
        "log_likelihood": float(per_trial.sum()),
        "monte_carlo_se": se,
    }


def test_the_better_predictor_is_named_and_a_tie_rejects_at_about_the_level():
    gen = torch.Generator().manual_seed(0)
    base = torch.randn(200, generator=gen, dtype=torch.float64) * 3 - 20
    better = base + 0.5 + 0.3 * torch.randn(200, generator=gen, dtype=torch.float64)
    out = compare_cross_validated(_summary(better), _summary(base))
    assert (out["test"], out["better"], out["trials"]) == ("cross-validated", "a", 200)
    assert out["log_likelihood_difference"] == pytest.approx(float((better - base).sum()))
    assert compare_cross_validated(_summary(base), _summary(better))["better"] == "b"
    # A Monte Carlo error as large as the difference leaves the verdict to the noise.
    noisy = compare_cross_validated(_summary(better, se=60.0), _summary(base, se=60.0))
    assert noisy["decided_by_monte_carlo_error"] and not out["decided_by_monte_carlo_error"]
    # Two equally good models: the test names one at a rate near its level (0.05 ± 3 binomial SE).
    rejected = 0
    for _ in range(2000):
        a = base + torch.randn(200, generator=gen, dtype=torch.float64)
        b = base + torch.randn(200, generator=gen, dtype=torch.float64)
        rejected += compare_cross_validated(_summary(a), _summary(b))["better"] != "neither"
    assert abs(rejected / 2000 - 0.05) < 3 * math.sqrt(0.05 * 0.95 / 2000)


def test_cross_validations_on_other_folds_are_not_compared():
    x = torch.zeros(10, dtype=torch.float64)
    with pytest.raises(NotComparable, match="other folds"):
        compare_cross_validated(_summary(x, folds=5), _summary(x, folds=4))
    with pytest.raises(NotComparable, match="other folds"):
        compare_cross_validated(_summary(x, split_seed=1), _summary(x, split_seed=2))
    shorter = _summary(x)
    shorter["trials"] = shorter["trials"][1:]
    with pytest.raises(NotComparable, match="different trials"):
        compare_cross_validated(_summary(x), shorter)
