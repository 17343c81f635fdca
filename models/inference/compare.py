"""Model comparison of two fits of the same dataset.

- Nested models (one fixes components the other fits, same ensemble): the likelihood-ratio test,
  2 (ℓ_big − ℓ_small) against χ² with the difference in free parameters as degrees of freedom.
- Non-nested models (other ensembles, other fixed sets): Vuong's test on the per-trial
  log-likelihoods, with the Schwarz correction for the number of parameters (Vuong 1989,
  Econometrica 57(2):307–333).

Both carry the Monte Carlo error of the particle estimates of ℓ and say when that error, not the
data, decides the answer (the verdict changes within two Monte Carlo standard errors).

    compare_fits(a, b, level=0.05)  ->  dict   # a, b: FitResult.to_json() dicts
"""

from __future__ import annotations

import math
from typing import Mapping

import torch


class NotComparable(ValueError):
    """Two fits that cannot be compared: `field` names what differs."""

    def __init__(self, message: str, field: str):
        super().__init__(message)
        self.field = field


def chi2_sf(x: float, df: int) -> float:
    """P(χ²_df > x)."""
    if x <= 0:
        return 1.0
    return float(
        torch.special.gammaincc(torch.tensor(df / 2, dtype=torch.float64), torch.tensor(x / 2, dtype=torch.float64))
    )


def normal_sf(z: float) -> float:
    """P(Z > z) for a standard normal Z."""
    return 0.5 * math.erfc(z / math.sqrt(2.0))


def _free(fit: Mapping) -> set[str]:
    return set(fit["free"])


def nested(a: Mapping, b: Mapping) -> tuple[Mapping, Mapping] | None:
    """(smaller, bigger) where one fit's free components are a strict subset of the other's with the
    same ensemble (the smaller fixes what the bigger fits), else None."""
    if a.get("ensemble", {}).get("sha256") != b.get("ensemble", {}).get("sha256"):
        return None
    if _free(a) < _free(b):
        return a, b
    if _free(b) < _free(a):
        return b, a
    return None


def likelihood_ratio(small: Mapping, big: Mapping, level: float = 0.05) -> dict:
    """The likelihood-ratio test of the smaller model against the bigger."""
    df = big["n_parameters"] - small["n_parameters"]
    statistic = 2.0 * (big["log_likelihood"] - small["log_likelihood"])
    mc = 2.0 * math.hypot(small.get("log_likelihood_se") or 0.0, big.get("log_likelihood_se") or 0.0)
    p = chi2_sf(statistic, df)
    rejects = p < level
    # Within two Monte Carlo standard errors, would the verdict change?
    p_low, p_high = chi2_sf(statistic + 2 * mc, df), chi2_sf(statistic - 2 * mc, df)
    decided_by_noise = (p_low < level) != (p_high < level)
    return {
        "test": "likelihood-ratio",
        "statistic": statistic,
        "df": df,
        "p_value": p,
        "monte_carlo_se": mc,
        "p_value_range": [p_low, p_high],
        "level": level,
        "rejects_smaller": rejects,
        "decided_by_monte_carlo_error": decided_by_noise,
    }


def vuong(a: Mapping, b: Mapping, level: float = 0.05) -> dict:
    """Vuong's test of a against b on the per-trial log-likelihoods (positive z: a is closer to the
    truth), with the Schwarz correction (k_a − k_b) ln(N) / 2 on the summed difference."""
    la = torch.tensor(a["per_trial_log_likelihood"], dtype=torch.float64)
    lb = torch.tensor(b["per_trial_log_likelihood"], dtype=torch.float64)
    correction = 0.5 * (a["n_parameters"] - b["n_parameters"]) * math.log(len(la))
    mc = math.hypot(a.get("log_likelihood_se") or 0.0, b.get("log_likelihood_se") or 0.0)
    return {"test": "vuong", **paired_test(la - lb, correction, mc, level)}


def paired_test(d: torch.Tensor, correction: float, monte_carlo_se: float, level: float) -> dict:
    """The normal test on per-trial differences d = ℓ_a − ℓ_b (N,): z = (Σ d − correction) / (√N sd),
    two-sided at `level`; `monte_carlo_se` is that of Σ d, and the verdict is said to be decided by
    it when it changes within two of its standard errors. Vuong's test and the cross-validated
    comparison (models/inference/crossval.py) share it."""
    n = len(d)
    sd = float(d.std(correction=1)) if n > 1 else 0.0
    if sd == 0.0:
        raise NotComparable("the two fits give every trial the same log-likelihood", "fits")
    scale = math.sqrt(n) * sd
    z = (float(d.sum()) - correction) / scale
    mc = monte_carlo_se / scale
    p = 2.0 * normal_sf(abs(z))
    z_low, z_high = z - 2 * mc, z + 2 * mc
    crit = -_normal_quantile(level / 2)
    verdict = lambda x: "a" if x > crit else "b" if x < -crit else "neither"
    return {
        "statistic": z,
        "p_value": p,
        "monte_carlo_se": mc,
        "level": level,
        "trials": n,
        "correction": correction,
        "better": verdict(z),
        "decided_by_monte_carlo_error": verdict(z_low) != verdict(z_high),
    }


def _normal_quantile(p: float) -> float:
    return float(torch.special.ndtri(torch.tensor(p, dtype=torch.float64)))


def compare_fits(a: Mapping, b: Mapping, level: float = 0.05) -> dict:
    """Which of two fits of one dataset explains it better, and by how much (see the module)."""
    if a.get("n_trials") != b.get("n_trials") or len(a["per_trial_log_likelihood"]) != len(
        b["per_trial_log_likelihood"]
    ):
        raise NotComparable("the fits have different trials: compare fits of the same dataset", "fits")
    pair = nested(a, b)
    difference = a["log_likelihood"] - b["log_likelihood"]
    out = {
        "log_likelihood_difference": difference,
        "monte_carlo_se": math.hypot(a.get("log_likelihood_se") or 0.0, b.get("log_likelihood_se") or 0.0),
        "aic_difference": a["aic"] - b["aic"],
        "bic_difference": a["bic"] - b["bic"],
    }
    if pair is not None:
        small, big = pair
        test = likelihood_ratio(small, big, level)
        better = ("a" if big is a else "b") if test["rejects_smaller"] else ("a" if small is a else "b")
        out.update({"nested": True, "smaller": "a" if small is a else "b", "test": test, "better": better})
    else:
        test = vuong(a, b, level)
        out.update({"nested": False, "test": test, "better": test["better"]})
    return out
