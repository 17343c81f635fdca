"""Group fits: the request (a dataset, the group model, the values of its fixed components, the fit
options of its cells), and the group fit as a job whose result is the population, the condition
effects and each subject's shrunk estimates (models.inference.group)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobFields, Page
from app.schemas.fits import FitOptionsIn

Role = Literal["random", "shared", "fixed"]
Pair = list[float | None]  # an interval: JSON has no NaN, the science core's NaN is null


class GroupModelIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    roles: dict[str, Role] = Field(
        default_factory=dict,
        description="per θ component: random (the default: each subject its own value, drawn from the "
        "population), shared (one value for every subject) or fixed (held in every cell's fit)",
    )
    effects: list[str] = Field(
        default_factory=list,
        max_length=32,
        description="components whose population median shifts with the condition (the dataset's "
        "`condition` column); random or shared ones",
    )
    reference: str | None = Field(
        None,
        max_length=200,
        description="the condition the shifts are relative to (default: the first condition in sorted order)",
    )


class GroupFitCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "dataset": "5f0c…",
                    "model": {"roles": {"action_cost_v": "fixed", "gain_w": "shared"}, "effects": ["goal_radius"]},
                    "fixed": {"action_cost_v": 0.1},
                    "options": {"particles": 32},
                }
            ]
        },
    )

    dataset: str = Field(min_length=1, max_length=64)
    ensemble: str = Field("firefly@default", max_length=200, description="name@alias or name:version")
    model: GroupModelIn = Field(default_factory=GroupModelIn)
    fixed: dict[str, float] = Field(
        default_factory=dict,
        description="the values of the fixed components (a fixed component without one: its prior box's centre)",
    )
    condition_column: bool | None = Field(
        None,
        description="a cell per subject and condition (the dataset's `condition` column), else one per "
        "subject (default: by condition exactly when `model.effects` names components)",
    )
    options: FitOptionsIn = Field(
        default_factory=FitOptionsIn,
        description="each cell's fit options, as a fit's; intervals are always on, no cell builds a "
        "report, and the fixed values are `fixed` (not options.fixed)",
    )


class GroupModelOut(BaseModel):
    roles: dict[str, str]
    effects: list[str]
    reference: str | None


class GroupComponent(BaseModel):
    role: str
    scale: str = Field(description="the population scale: logit of the prior box, or log for log-uniform components")


class PopulationComponent(BaseModel):
    mean: float | None = Field(description="the population's median animal (θ scale; the reference condition's)")
    interval_90: Pair
    scale_mean: float | None = Field(description="the median on the population scale")
    scale_se: float | None
    spread: float | None = Field(None, description="random components: the spread σ between subjects, population scale")
    spread_interval_90: Pair | None = Field(None, description="its 90 % profile-likelihood interval")


class ConditionShift(BaseModel):
    shift: float | None = Field(description="the condition's shift of the median, population scale")
    interval_90: Pair
    se: float | None
    median: float | None = Field(description="the population's median in this condition, θ scale")


class EffectTest(BaseModel):
    statistic: float | None
    df: int
    p_value: float | None


class GroupEffect(BaseModel):
    reference: str | None
    shifts: dict[str, ConditionShift]
    test: EffectTest = Field(description='the likelihood-ratio test of "no shift in any condition"')


class IndependentFit(BaseModel):
    estimates: dict[str, float | None]
    intervals_90: dict[str, Pair | None]
    converged: bool | None


class SubjectEstimate(BaseModel):
    subject: str
    condition: str | None
    estimates: dict[str, float | None] = Field(description="the shrunk estimate: the cell given the population")
    intervals_90: dict[str, Pair]
    independent: IndependentFit = Field(description="the cell's own fit")


class CellFit(BaseModel):
    cell: int
    subject: str
    condition: str | None
    job: str
    n_trials: int | None
    estimates: dict[str, float | None]
    intervals_90: dict[str, Pair | None]
    std_errors: dict[str, float | None] | None
    converged: bool | None
    warnings: list[str]


class GroupFitResult(BaseModel):
    dataset: str
    model: GroupModelOut
    components: dict[str, GroupComponent]
    fixed: dict[str, float] = Field(description="the values the fixed components were held at")
    population: dict[str, PopulationComponent]
    effects: dict[str, GroupEffect]
    subjects: list[SubjectEstimate]
    conditions: list[str | None] = Field(description="the reference condition first (null: cells by subject only)")
    log_likelihood: float | None = Field(description="the restricted log-likelihood at the estimate")
    warnings: list[str]
    cells: list[CellFit] = Field(description="each cell's own fit, trimmed")


class GroupFitOut(JobFields):
    kind: Literal["group-fit"]
    result: GroupFitResult | None  # type: ignore[assignment]  # typed here


class GroupFitList(Page):
    items: list[GroupFitOut]
