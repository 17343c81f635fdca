"""Request and response bodies (the OpenAPI contract)."""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from models.inference import EM_ITERATIONS, PARTICLES_HELP, FitOptions

JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class DatasetOut(BaseModel):
    id: str
    name: str | None
    filename: str | None
    content_hash: str
    n_trials: int
    n_steps: int
    dt: float
    world: dict[str, float]
    summary: dict[str, Any]
    created_at: dt.datetime
    links: dict[str, str]


class Page(BaseModel):
    total: int
    limit: int
    offset: int


class DatasetList(Page):
    items: list[DatasetOut]


class FitOptionsIn(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"fixed": {"action_cost_w": 0.0}, "particles": 32, "starts": 2, "bootstrap": 0, "seed": 1}]})

    fixed: dict[str, float] = Field(default_factory=dict, description="θ components held at these values")
    start: dict[str, float] | None = Field(None, description="initial θ (the rest: the prior centre)")
    starts: int = Field(FitOptions.starts, ge=1, le=16, description="multi-start: short EM runs from the prior centre (or start) and a Latin "
                                                  "hypercube over the prior box; the best is continued, and with more "
                                                  "than one the other sensory hypotheses are checked")
    particles: int | None = Field(None, ge=4, le=512, description=PARTICLES_HELP)
    max_iterations: int | None = Field(
        None, ge=1, le=500, description=f"each EM run's cap (default: {EM_ITERATIONS['scoring']} under scoring, where "
                                        f"EM only finds the basin; {EM_ITERATIONS['adam']} under adam)")
    estimator: Literal["mcem", "prior-samples"] = "mcem"
    optimizer: Literal["scoring", "adam"] | None = Field(
        None, description="scoring (default, mcem only): EM, then Fisher scoring on the marginal likelihood to its "
                          "maximum, the configuration whose interval coverage the recovery benchmark measures; adam "
                          "(the default for prior-samples): the classical EM M-step alone")
    proposal: Literal["linearised", "prior"] = "linearised"
    bootstrap: int = Field(0, ge=0, le=1000, description="parametric-bootstrap replicates (0: none, else ≥ 2)")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    uncertainty: bool = True
    refine_iterations: int = Field(3, ge=0, le=10, description="scoring steps on the intervals' filters where "
                                   "their score puts the estimate clearly off the maximum (0: none)")
    report: bool = Field(True, description="build the fit report (plots, likelihood surface) after the fit")

    @model_validator(mode="after")
    def _bootstrap_size(self):
        if self.bootstrap == 1:
            raise ValueError("bootstrap needs 0 or at least 2 replicates")
        if self.optimizer == "scoring" and self.estimator == "prior-samples":
            raise ValueError("the prior-samples estimator has no posterior draws to score; use optimizer 'adam'")
        # Stored as run: the defaults that depend on other options are filled in here.
        resolved = FitOptions(estimator=self.estimator, optimizer=self.optimizer, particles=self.particles,
                              max_iterations=self.max_iterations).resolved()
        self.optimizer, self.max_iterations = resolved.optimizer, resolved.max_iterations
        self.particles = resolved.particles
        return self


class FitCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"dataset": "5f0c…", "ensemble": "firefly@default", "options": {"particles": 32}}]})

    dataset: str = Field(min_length=1, max_length=64)
    ensemble: str = Field("firefly@default", max_length=200, description="name@alias or name:version")
    options: FitOptionsIn = Field(default_factory=FitOptionsIn)
    per_subject: bool = Field(False, description="one fit per subject of the dataset (its `subject` column), in "
                              "one group: 202 with the fits and the group id; compare them at "
                              "/v1/fits/compare?group=<id>")


class EnsembleRef(BaseModel):
    ref: str | None
    name: str | None
    version: int | None
    sha256: str | None


class JobOut(BaseModel):
    id: str
    kind: Literal["fit", "train"]
    status: JobStatus
    dataset: str | None
    ensemble: EnsembleRef
    options: dict[str, Any]
    attempts: int
    cancel_requested: bool
    progress: dict[str, Any] | None
    result: dict[str, Any] | None
    error: dict[str, Any] | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    links: dict[str, str]


class JobList(Page):
    items: list[JobOut]


class FitGroupOut(BaseModel):
    """The answer to a per-subject fit request: one queued fit per subject, sharing a group id."""
    group: str
    dataset: str
    subjects: list[str]
    fits: list[JobOut]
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


class EnsembleVersionOut(BaseModel):
    name: str
    version: int
    task: str
    status: str
    sha256: str | None
    passed_quality: bool | None
    seed: int | None
    parent_version: int | None
    code_version: str | None
    created_by: str | None
    created_at: dt.datetime
    aliases: list[str]
    metrics: dict[str, Any] | None = None
    manifest: dict[str, Any] | None = None


class EnsembleOut(BaseModel):
    name: str
    versions: int
    aliases: dict[str, int]


class Health(BaseModel):
    status: str
    checks: dict[str, str] = Field(default_factory=dict)


# -- admin: training and aliases ---------------------------------------------------------------

EnsembleName = Annotated[str, Field(pattern=r"^[a-z][a-z0-9-]{0,99}$", description="lower-case, e.g. firefly")]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Hidden = Annotated[list[Annotated[int, Field(ge=8, le=1024)]], Field(min_length=1, max_length=4)]


class TrainOverridesIn(BaseModel):
    """Hyper-parameters of models.agent.td3.TrainConfig an admin may set; everything else comes from the
    preset. The discount is the task's; device and threads are the worker's."""
    model_config = ConfigDict(extra="forbid")

    n_envs: int | None = Field(None, ge=1, le=4096, description="vectorised environments")
    total_updates: int | None = Field(None, ge=1, le=2_000_000)
    updates_per_step: int | None = Field(None, ge=1, le=32)
    batch_size: int | None = Field(None, ge=8, le=4096)
    actor_lr: float | None = Field(None, gt=0, le=0.01)
    critic_lr: float | None = Field(None, gt=0, le=0.01)
    tau: float | None = Field(None, gt=0, le=1)
    policy_delay: int | None = Field(None, ge=1, le=10)
    replay_size: int | None = Field(None, ge=1_000, le=2_000_000)
    actor_hidden: Hidden | None = None
    critic_hidden: Hidden | None = None
    explore_noise: float | None = Field(None, ge=0, le=1)
    target_noise: float | None = Field(None, ge=0, le=1)
    target_noise_clip: float | None = Field(None, ge=0, le=1)
    guide_fraction_start: float | None = Field(None, ge=0, le=1)
    guide_fraction_end: float | None = Field(None, ge=0, le=1)
    guide_decay_updates: int | None = Field(None, ge=0, le=2_000_000)
    guide_noise: float | None = Field(None, ge=0, le=1)
    stop_explore_prob: float | None = Field(None, ge=0, le=1)
    bc_updates: int | None = Field(None, ge=0, le=100_000)
    critic_warmup_updates: int | None = Field(None, ge=0, le=2_000_000)
    learning_starts: int | None = Field(None, ge=1, le=10_000)
    eval_every: int | None = Field(None, ge=1, le=2_000_000)
    eval_episodes: int | None = Field(None, ge=8, le=8192)
    checkpoint_every: int | None = Field(None, ge=1, le=2_000_000)
    max_minutes: float | None = Field(None, gt=0, le=48 * 60, description="stop early with the best actor so far")

    def given(self) -> dict[str, Any]:
        """The overrides actually set, hidden sizes as tuples (TrainConfig's type)."""
        out = self.model_dump(exclude_none=True)
        for key in ("actor_hidden", "critic_hidden"):
            if key in out:
                out[key] = tuple(out[key])
        return out


class WorldIn(BaseModel):
    """World φ the ensemble is trained for (unset fields: the default rig)."""
    model_config = ConfigDict(extra="forbid")

    dt: float | None = Field(None, gt=0, le=1, description="s")
    gain_v: float | None = Field(None, gt=0, le=100, description="m/s at full forward joystick")
    gain_w: float | None = Field(None, gt=0, le=100, description="rad/s at full angular joystick")
    proc_noise_v: float | None = Field(None, ge=0, le=10)
    proc_noise_w: float | None = Field(None, ge=0, le=10)


class TrainingCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"name": "firefly", "preset": "quick"},
        {"name": "firefly", "preset": "default", "overrides": {"total_updates": 50000}, "seed": 3,
         "prior": {"goal_radius": [0.4, 0.8]}, "parent_version": 1}]})

    name: EnsembleName = "firefly"
    preset: Literal["quick", "default"] = "default"
    overrides: TrainOverridesIn = Field(default_factory=TrainOverridesIn)
    prior: dict[str, tuple[Finite, Finite]] | None = Field(
        None, description="θ component → [low, high]: replaces that component's prior box")
    world: WorldIn | None = None
    seed: int = Field(0, ge=0, le=2**31 - 1)
    parent_version: int | None = Field(None, ge=1, le=2**31 - 1, description="fine-tune this version's actor (same name)")


class AliasMove(BaseModel):
    model_config = ConfigDict(extra="forbid")

    version: int = Field(ge=1, le=2**31 - 1)
    force: bool = Field(False, description="point the alias at a version that failed its quality checks")


class AliasOut(BaseModel):
    name: str
    alias: str
    version: int
    previous_version: int | None
    forced: bool
    moved: bool  # false when the alias already pointed there (no audit row then)
    actor: str | None
    at: dt.datetime
