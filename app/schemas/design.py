"""The answers of GET /v1/fits/{id}/design: the design (200) and the job computing it (202)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field


class DesignPending(BaseModel):
    """The job computing the fit's design: poll the same URL (Location) after Retry-After."""

    status: Literal["queued", "running"]
    progress: dict[str, Any] | None  # {"phase": "design", "step": j, "steps": m}: m = the grid's cells + 1
    fit: str
    job: str


class DesignGrid(BaseModel):
    distances: list[float] = Field(description="target distances (m)")
    bearings_deg: list[float] = Field(description="target bearings at the start (degrees, + to the left)")


class DesignCandidate(BaseModel):
    """One trial type of the grid."""

    distance: float
    bearing_deg: float
    interval_ratio: dict[str, float] = Field(
        description="per parameter: the 90 % interval's width after as many more trials of this type as were "
        "recorded, over its width now (lower is better)"
    )


class DesignCell(BaseModel):
    distance: float
    bearing_deg: float
    interval_ratio: float


class DesignParameter(BaseModel):
    """What more trials would do for one free parameter."""

    best: DesignCell
    worst: DesignCell
    recorded_mix_interval_ratio: float = Field(description="the ratio for more trials like the recorded ones")
    trials_to_halve_interval: int | None = Field(
        description="more trials of the best type that would halve the interval; null: no number of trials does"
    )
    recorded_mix_trials_to_halve_interval: int | None
    not_reachable_because: Literal["between networks", "too little information"] | None = Field(
        None,
        description="where no number of trials halves the interval, why: the between-network part alone is "
        "over half its width, or the best type's trials carry too little information about the parameter",
    )
    between_network_share: float | None = Field(
        description="the share of the interval's variance that lies between the ensemble's networks, which more "
        "trials do not shrink"
    )


class DesignOut(BaseModel):
    """Which trials to run next, at the fit's estimate (docs/design/experiment-design.md)."""

    fit: str
    estimates: dict[str, float]
    recorded_trials: int
    grid: DesignGrid
    per_candidate: int = Field(description="trials simulated per candidate type")
    particles: int
    data_std_errors: dict[str, float | None] = Field(description="the data's part of each standard error (fit scale)")
    candidates: list[DesignCandidate]
    per_parameter: dict[str, DesignParameter]
    links: dict[str, str]
