"""Fits: the request (options, per-subject groups), the fit resource with its typed result, and
fits side by side."""

from __future__ import annotations

from typing import Any, Literal, cast

from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.schemas.common import JobFields, JobStatus, Page
from app.schemas.fit_result import FitResultOut
from models.inference import EM_ITERATIONS, PARTICLES_HELP, FitOptions


class FitOptionsIn(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"fixed": {"action_cost_w": 0.0}, "particles": 32, "starts": 2, "bootstrap": 0, "seed": 1}]
        },
    )

    fixed: dict[str, float] = Field(default_factory=dict, description="θ components held at these values")
    start: dict[str, float] | None = Field(None, description="initial θ (the rest: the prior centre)")
    starts: int = Field(
        FitOptions.starts,
        ge=1,
        le=16,
        description="multi-start: short EM runs from the prior centre (or start) and a Latin "
        "hypercube over the prior box; the best is continued, and with more "
        "than one the other sensory hypotheses are checked",
    )
    particles: int | None = Field(None, ge=4, le=512, description=PARTICLES_HELP)
    max_iterations: int | None = Field(
        None,
        ge=1,
        le=500,
        description=f"each EM run's cap (default: {EM_ITERATIONS['scoring']} under scoring, where "
        f"EM only finds the basin; {EM_ITERATIONS['adam']} under adam)",
    )
    estimator: Literal["mcem", "prior-samples"] = "mcem"
    optimizer: Literal["scoring", "adam"] | None = Field(
        None,
        description="scoring (default, mcem only): EM, then Fisher scoring on the marginal likelihood to its "
        "maximum, the configuration whose interval coverage the recovery benchmark measures; adam "
        "(the default for prior-samples): the classical EM M-step alone",
    )
    proposal: Literal["linearised", "prior"] = "linearised"
    bootstrap: int = Field(0, ge=0, le=1000, description="parametric-bootstrap replicates (0: none, else ≥ 2)")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    uncertainty: bool = True
    refine_iterations: int = Field(
        3,
        ge=0,
        le=10,
        description="scoring steps on the intervals' filters where "
        "their score puts the estimate clearly off the maximum (0: none)",
    )
    report: bool = Field(True, description="build the fit report (plots, likelihood surface) after the fit")

    @model_validator(mode="after")
    def _bootstrap_size(self) -> FitOptionsIn:
        if self.bootstrap == 1:
            raise ValueError("bootstrap needs 0 or at least 2 replicates")
        if self.optimizer == "scoring" and self.estimator == "prior-samples":
            raise ValueError("the prior-samples estimator has no posterior draws to score; use optimizer 'adam'")
        # Stored as run: the defaults that depend on other options are filled in here.
        resolved = FitOptions(
            estimator=self.estimator,
            optimizer=self.optimizer,
            particles=self.particles,
            max_iterations=self.max_iterations,
        ).resolved()
        self.optimizer = cast(Literal["scoring", "adam"], resolved.optimizer)
        self.max_iterations = resolved.max_iterations
        self.particles = resolved.particles
        return self


class FitCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"dataset": "5f0c…", "ensemble": "firefly@default", "options": {"particles": 32}}]
        },
    )

    dataset: str = Field(min_length=1, max_length=64)
    ensemble: str = Field("firefly@default", max_length=200, description="name@alias or name:version")
    options: FitOptionsIn = Field(default_factory=FitOptionsIn)
    per_subject: bool = Field(
        False,
        description="one fit per subject of the dataset (its `subject` column), in "
        "one group: 202 with the fits and the group id; compare them at "
        "/v1/fits/compare?group=<id>",
    )


ReportState = Literal["pending", "ready", "failed", "skipped"]


class FitOut(JobFields):
    """A fit: its status, progress and, once it has succeeded, its result and its report's state
    (the report is built after the fit has succeeded)."""

    kind: Literal["fit"]
    result: FitResultOut | None  # type: ignore[assignment]  # a dict, typed: what a fit's result holds
    report: ReportState | None = Field(
        None,
        description="the fit report's state once the fit has succeeded (null before): pending while the "
        'worker builds it, ready, failed (see report_error), or skipped ("report": false)',
    )
    report_error: str | None = Field(None, description="why the report could not be built (report: failed)")


class FitList(Page):
    items: list[FitOut]


class FitGroupOut(BaseModel):
    """The answer to a per-subject fit request: one queued fit per subject, sharing a group id."""

    group: str
    dataset: str
    subjects: list[str]
    fits: list[FitOut]
    links: dict[str, str]


class ParameterEstimate(BaseModel):
    subject: str | None
    fit: str
    estimate: float | None
    interval_90: tuple[float | None, float | None] | None  # None: held fixed, or no interval


class FitComparisonRow(BaseModel):
    fit: str
    subject: str | None
    status: JobStatus
    estimates: dict[str, float | None] | None  # θ̂ by name (None until the fit has succeeded)
    intervals_90: dict[str, tuple[float | None, float | None]] | None
    fixed: dict[str, float] | None
    sigma_a: float | None
    log_likelihood: float | None
    log_likelihood_se: float | None  # its Monte Carlo standard error (None without intervals)
    n_trials: int | None
    converged: bool | None
    error: dict[str, Any] | None
    links: dict[str, str]


class FitComparisonOut(BaseModel):
    """Fits side by side (a per-subject group, or the fits named): a row per fit, and the same
    numbers by parameter for plotting subjects against each other."""

    group: str | None
    parameters: list[str]
    units: dict[str, str]
    rows: list[FitComparisonRow]
    by_parameter: dict[str, list[ParameterEstimate]]
