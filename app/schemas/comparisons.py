"""Comparisons: which of two fits of one dataset explains it better (POST /v1/comparisons), by the
likelihood-ratio test for nested fits and Vuong's test otherwise (models/inference/compare.py),
and, where both fits were cross-validated on the same folds, which predicts held-out trials better
(models/inference/crossval.py).

The answer is compare_fits' dict with the two fit ids, their dataset and links: `a` is the first
fit named, `b` the second, and `better`/`smaller` say which. Numbers JSON cannot hold (NaN,
infinities) are null, as in a fit's result.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Number = float | None  # JSON has no NaN or infinity: they are null
FitId = Annotated[str, Field(min_length=1, max_length=64)]
Which = Literal["a", "b"]


class ComparisonCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"fits": ["9f2c4b0a1d3e4f5a8b7c6d5e4f3a2b1c", "0a1b2c3d4e5f46a7b8c9d0e1f2a3b4c5"], "level": 0.05}
            ]
        },
    )

    fits: list[FitId] = Field(
        min_length=2, max_length=2, description="two succeeded fits of the same dataset: `a` and `b` in the answer"
    )
    level: float = Field(0.05, gt=0, lt=1, description="the test's significance level")

    @field_validator("fits")
    @classmethod
    def _two_fits(cls, fits: list[str]) -> list[str]:
        if fits[0] == fits[1]:
            raise ValueError("name two different fits")
        return fits


class LikelihoodRatioTest(BaseModel):
    """2 (ℓ_bigger − ℓ_smaller) against χ² with `df` degrees of freedom (nested fits)."""

    test: Literal["likelihood-ratio"]
    statistic: Number
    df: int
    p_value: Number
    monte_carlo_se: Number = Field(description="of the statistic")
    p_value_range: tuple[Number, Number] = Field(description="the p-value with the statistic ± 2 Monte Carlo se")
    level: float
    rejects_smaller: bool = Field(description="the bigger fit explains the data significantly better")
    decided_by_monte_carlo_error: bool = Field(description="the verdict changes within 2 Monte Carlo se")


class VuongTest(BaseModel):
    """Vuong's z on the per-trial log-likelihoods with the Schwarz correction (non-nested fits):
    positive favours `a`."""

    test: Literal["vuong"]
    statistic: Number
    p_value: Number = Field(description="two-sided")
    monte_carlo_se: Number = Field(description="of the statistic")
    level: float
    trials: int
    correction: Number = Field(description="(k_a − k_b) ln(N) / 2, taken off the summed difference")
    better: Literal["a", "b", "neither"]
    decided_by_monte_carlo_error: bool = Field(description="the verdict changes within 2 Monte Carlo se")


class CrossValidatedTest(BaseModel):
    """The two fits' models scored on held-out trials (their cross-validations with the same folds
    and seed): the normal test on the per-trial differences, positive favouring `a`. No parameter
    correction: a model is charged for what it overfits by the trials it did not see."""

    test: Literal["cross-validated"]
    folds: int
    split_seed: int
    cross_validations: tuple[str, str] = Field(description="the cross-validations of `a` and `b` compared")
    log_likelihood: dict[Which, Number] = Field(description="each model's held-out log-likelihood over every trial")
    log_likelihood_difference: Number = Field(description="ℓ_a − ℓ_b on held-out trials")
    monte_carlo_se_of_difference: Number
    statistic: Number
    p_value: Number = Field(description="two-sided")
    monte_carlo_se: Number = Field(description="of the statistic")
    level: float
    trials: int
    better: Literal["a", "b", "neither"]
    decided_by_monte_carlo_error: bool = Field(description="the verdict changes within 2 Monte Carlo se")


class ComparisonOut(BaseModel):
    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "fits": ["9f2c4b0a1d3e4f5a8b7c6d5e4f3a2b1c", "0a1b2c3d4e5f46a7b8c9d0e1f2a3b4c5"],
                    "dataset": "5f0c1e2d3c4b4a59687766554433221a",
                    "level": 0.05,
                    "log_likelihood_difference": 6.2,
                    "monte_carlo_se": 0.35,
                    "aic_difference": -10.4,
                    "bic_difference": -6.1,
                    "nested": True,
                    "smaller": "b",
                    "better": "a",
                    "test": {
                        "test": "likelihood-ratio",
                        "statistic": 12.4,
                        "df": 1,
                        "p_value": 0.00043,
                        "monte_carlo_se": 0.71,
                        "p_value_range": [0.0002, 0.00092],
                        "level": 0.05,
                        "rejects_smaller": True,
                        "decided_by_monte_carlo_error": False,
                    },
                    "links": {
                        "a": "/v1/fits/9f2c4b0a1d3e4f5a8b7c6d5e4f3a2b1c",
                        "b": "/v1/fits/0a1b2c3d4e5f46a7b8c9d0e1f2a3b4c5",
                        "dataset": "/v1/datasets/5f0c1e2d3c4b4a59687766554433221a",
                    },
                }
            ]
        }
    )

    fits: tuple[str, str] = Field(description="`a` and `b`, as named")
    dataset: str
    level: float
    log_likelihood_difference: Number = Field(description="ℓ_a − ℓ_b")
    monte_carlo_se: Number = Field(description="of that difference")
    aic_difference: Number = Field(description="AIC_a − AIC_b (negative favours a)")
    bic_difference: Number = Field(description="BIC_a − BIC_b (negative favours a)")
    nested: bool = Field(description="one fit fixes components the other fits, with the same ensemble")
    smaller: Which | None = Field(None, description="the nested fit with fewer free components")
    better: Literal["a", "b", "neither"] = Field(
        description="nested: the bigger fit where the test rejects the "
        "smaller, else the smaller; Vuong: neither within the level"
    )
    test: LikelihoodRatioTest | VuongTest = Field(discriminator="test")
    cross_validated: CrossValidatedTest | None = Field(
        None,
        description="when both fits have a succeeded cross-validation with the same folds and seed "
        "(POST /v1/fits/{id}/cross-validation; the newest such pair): the models compared on held-out trials",
    )
    links: dict[str, str]
