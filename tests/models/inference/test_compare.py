"""Model comparison: the likelihood-ratio and Vuong tests and what they say about Monte Carlo error."""

import math

import pytest
import torch
from scipy import stats

from models.inference.compare import NotComparable, chi2_sf, compare_fits, likelihood_ratio, normal_sf, vuong


def _fit(free, ll, per_trial=None, se=1.0, sha="e1", n_trials=100):
    if per_trial is None:  # about ll / n each, varied, summing to ll
        wave = [math.sin(1.7 * i + ll) for i in range(n_trials)]
        mean_wave = sum(wave) / n_trials
        per_trial = [ll / n_trials + 0.3 * (w - mean_wave) for w in wave]
    k = len(free) + 2
    return {
        "free": list(free),
        "log_likelihood": ll,
        "log_likelihood_se": se,
        "n_parameters": k,
        "per_trial_log_likelihood": list(per_trial),
        "aic": 2 * k - 2 * ll,
        "bic": k * math.log(1000) - 2 * ll,
        "ensemble": {"sha256": sha},
        "n_trials": len(per_trial),
    }


def test_tail_probabilities_match_scipy():
    for x, df in ((0.5, 1), (3.84, 1), (11.1, 5), (30.0, 9)):
        assert chi2_sf(x, df) == pytest.approx(stats.chi2.sf(x, df), rel=1e-9)
    for z in (-2.0, 0.0, 1.96, 4.0):
        assert normal_sf(z) == pytest.approx(stats.norm.sf(z), rel=1e-9)


def test_nested_fits_get_the_likelihood_ratio_test():
    small = _fit(["gain_v"], 1000.0, se=0.5)
    big = _fit(["gain_v", "goal_radius"], 1004.0, se=0.5)
    out = compare_fits(small, big)
    assert out["nested"] and out["smaller"] == "a" and out["test"]["df"] == 1
    assert out["test"]["statistic"] == pytest.approx(8.0)
    assert out["test"]["p_value"] == pytest.approx(stats.chi2.sf(8.0, 1))
    assert out["test"]["rejects_smaller"] and out["better"] == "b"
    assert not out["test"]["decided_by_monte_carlo_error"]
    # A small gain: the smaller model stands, and is named the better (fewer parameters).
    assert compare_fits(small, _fit(["gain_v", "goal_radius"], 1000.5, se=0.1))["better"] == "a"
    # Near the critical value, two Monte Carlo standard errors change the verdict: it says so.
    close = likelihood_ratio(small, _fit(["gain_v", "goal_radius"], 1000.0 + 3.84 / 2, se=2.0))
    assert close["decided_by_monte_carlo_error"]
    # Another ensemble makes the pair non-nested, whatever its free set.
    assert not compare_fits(small, _fit(["gain_v", "goal_radius"], 1004.0, sha="e2"))["nested"]


def test_non_nested_fits_get_vuongs_test():
    gen = torch.Generator().manual_seed(0)
    n = 400
    base = torch.randn(n, generator=gen, dtype=torch.float64)
    noise = 0.5 * torch.randn(n, generator=gen, dtype=torch.float64)
    a = _fit(["gain_v"], float(base.sum() + 0.1 * n), (base + 0.1).tolist(), se=0.5, n_trials=n)
    b = _fit(["goal_radius"], float((base + noise).sum()), (base + noise).tolist(), se=0.5, n_trials=n, sha="e2")
    out = vuong(a, b)
    d = torch.tensor(a["per_trial_log_likelihood"], dtype=torch.float64) - torch.tensor(
        b["per_trial_log_likelihood"], dtype=torch.float64
    )
    z = float(d.sum()) / (math.sqrt(n) * float(d.std()))  # equal parameter counts: no correction
    assert out["statistic"] == pytest.approx(z, rel=1e-6) and out["p_value"] == pytest.approx(2 * stats.norm.sf(abs(z)))
    assert out["better"] == ("a" if z > 1.96 else "b" if z < -1.96 else "neither")
    assert compare_fits(a, b)["nested"] is False
    # Monte Carlo errors as large as the signal: the verdict is left to the noise, and it says so.
    noisy = vuong({**a, "log_likelihood_se": 40.0}, {**b, "log_likelihood_se": 40.0})
    assert noisy["decided_by_monte_carlo_error"]


def test_fits_of_different_trials_are_not_compared():
    with pytest.raises(NotComparable):
        compare_fits(_fit(["gain_v"], 10.0, n_trials=100), _fit(["gain_v"], 10.0, n_trials=90))
