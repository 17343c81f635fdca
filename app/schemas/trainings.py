"""Trainings (admin): the request (preset, overrides, prior, world), and the training job."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from app.schemas.common import JobFields, Page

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


MAX_MEMBERS = 16


class TrainingCreate(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {"name": "firefly", "preset": "quick", "members": 2},
                {
                    "name": "firefly",
                    "preset": "default",
                    "overrides": {"total_updates": 50000},
                    "seed": 3,
                    "prior": {"goal_radius": [0.4, 0.8]},
                    "parent_version": 1,
                },
                {"name": "firefly", "preset": "quick", "members": 1},
            ]
        },
    )

    name: EnsembleName = "firefly"
    preset: Literal["quick", "default"] = "default"
    overrides: TrainOverridesIn = Field(default_factory=TrainOverridesIn)
    prior: dict[str, tuple[Finite, Finite]] | None = Field(
        None, description="θ component → [low, high]: replaces that component's prior box"
    )
    world: WorldIn | None = None
    seed: int = Field(0, ge=0, le=2**31 - 1, description="the first member's; member k trains with seed + k")
    parent_version: int | None = Field(
        None,
        ge=1,
        le=2**31 - 1,
        description="fine-tune this version's actor (same name); member k starts "
        "from the parent's member k (modulo its size)",
    )
    members: int = Field(
        4,
        ge=1,
        le=MAX_MEMBERS,
        description="networks of this recipe, trained in parallel as child jobs with seeds seed, "
        "seed + 1, …, then joined into one ensemble version (format irc-ensemble/2); "
        "1 trains one network (format irc-ensemble/1)",
    )


class TrainingOut(JobFields):
    """A training job: status, progress (updates, episodes, return, success, ETA; for K members their
    sums, `members_done` of `members_total`, and each member's own progress in `members`) and, once
    it has succeeded, what was registered."""

    kind: Literal["train"]
    result: dict[str, Any] | None


class TrainingList(Page):
    items: list[TrainingOut]
