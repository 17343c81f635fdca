"""A k-fold cross-validation of a fit's model: the request, and the cross-validation as a job whose
result is the held-out log-likelihood of every trial, summed over the folds."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobFields, Page

MAX_FOLDS = 20  # fold fits one cross-validation may queue (models.inference.crossval's bound too)


class CrossValidationCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"folds": 5, "seed": 0}]})

    folds: int = Field(
        5,
        ge=2,
        le=MAX_FOLDS,
        description="the trials are split into this many folds; each fold is fitted on the others as its own "
        "job (as long as the lab's fit on a (k−1)/k share of the trials) and scored on its own trials",
    )
    seed: int = Field(
        0,
        ge=0,
        le=2**31 - 1,
        description="the seed of the split into folds: cross-validate the fits you will compare with the "
        "same folds and seed, so that each trial is scored by models fitted without it",
    )


class CrossValidationFold(BaseModel):
    fold: int
    log_likelihood: float | None = Field(description="the fold's held-out trials' summed log-likelihood")
    trials: int
    monte_carlo_se: float | None
    estimates: dict[str, float] = Field(description="θ̂ of the fit on the other folds")
    converged: bool


class CrossValidationResult(BaseModel):
    fit: str
    folds: int
    split_seed: int
    log_likelihood: float | None = Field(description="the held-out log-likelihood summed over every trial")
    monte_carlo_se: float | None = Field(description="of that sum (the particle filters' error)")
    per_fold: list[CrossValidationFold]
    trials: list[int | str] = Field(description="the trial ids, in order")
    per_trial_log_likelihood: list[float | None] = Field(description="each trial's held-out log-likelihood")


class CrossValidationOut(JobFields):
    kind: Literal["crossval"]
    fit: str
    result: CrossValidationResult | None  # type: ignore[assignment]  # typed here


class CrossValidationList(Page):
    items: list[CrossValidationOut]
