"""The "firefly" task family: world parameters φ, the agent's internal model θ, and its prior.

Everything else in `models/` reads its constants from a `TaskSpec`; nothing is hard-coded
elsewhere. A spec round-trips through plain JSON (`to_dict` / `from_dict`) so that it travels in
every ensemble manifest.

Frame: firefly-centred, the target is at the origin. World state s = (p_x, p_y, h, v, w).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Mapping

import torch

STATE_NAMES = ("p_x", "p_y", "heading", "v", "w")
STATE_DIM = 5
ACTION_DIM = 2


@dataclass(frozen=True)
class ThetaComponent:
    """One component of the agent's internal model θ with its uniform (or log-uniform) prior."""

    name: str
    unit: str
    low: float
    high: float
    log: bool
    description: str

    @property
    def centre(self) -> float:
        """Centre of the prior box: geometric mean for log-uniform components."""
        if self.log:
            return math.sqrt(self.low * self.high)
        return 0.5 * (self.low + self.high)


@dataclass(frozen=True)
class World:
    """World parameters φ, known to the experimenter. Angles in rad, lengths in m, time in s."""

    dt: float = 0.1
    gain_v: float = 2.0  # m/s at full forward joystick
    gain_w: float = math.pi / 2  # rad/s (90°/s) at full angular joystick
    proc_noise_v: float = 0.0  # VR rigs usually move the animal exactly as commanded
    proc_noise_w: float = 0.0


@dataclass(frozen=True)
class TaskSpec:
    """Everything that defines the firefly task family and the agent's θ-space."""

    world: World = field(default_factory=World)
    theta: tuple[ThetaComponent, ...] = ()
    name: str = "firefly"
    version: int = 1
    max_steps: int = 60  # episode step limit; the stop is the regular end
    target_distance: tuple[float, float] = (1.0, 4.0)  # m, uniform
    target_angle: float = math.radians(40.0)  # |bearing| of the target at the start, uniform
    stop_threshold: float = 0.1  # ‖a‖ ≤ this is a stop (the published code's rule)
    reward_peak: float = 10.0  # height of the stop-reward bump
    gamma: float = 0.97  # discount per step
    initial_std: tuple[float, ...] = (1e-3, 1e-3, 1e-3, 1e-3, 1e-3)  # initial belief std per state
    # Normalisation of the network's belief features.
    feature_log_var_range: tuple[float, float] = (-14.0, 2.0)

    # -- θ helpers ---------------------------------------------------------------------------
    @property
    def theta_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.theta)

    @property
    def theta_dim(self) -> int:
        return len(self.theta)

    def index(self, name: str) -> int:
        try:
            return self.theta_names.index(name)
        except ValueError:
            raise KeyError(f"unknown θ component {name!r}; known: {', '.join(self.theta_names)}") from None

    def theta_bounds(self, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
        low = torch.tensor([c.low for c in self.theta], dtype=dtype)
        high = torch.tensor([c.high for c in self.theta], dtype=dtype)
        return low, high

    def theta_centre(self, dtype=torch.float32) -> torch.Tensor:
        return torch.tensor([c.centre for c in self.theta], dtype=dtype)

    def theta_vector(self, values: Mapping[str, float] | None = None, dtype=torch.float32) -> torch.Tensor:
        """θ as a vector; components not named take the prior centre. Unknown names are refused."""
        theta = self.theta_centre(dtype)
        for name, value in (values or {}).items():
            theta[self.index(name)] = float(value)
        return theta

    def theta_dict(self, theta: torch.Tensor) -> dict[str, float]:
        return {name: float(v) for name, v in zip(self.theta_names, theta.tolist())}

    def theta_at_world(self, dtype=torch.float32) -> torch.Tensor:
        """θ = φ where θ has a world counterpart (the gains); the prior centre elsewhere."""
        return self.theta_vector({"gain_v": self.world.gain_v, "gain_w": self.world.gain_w}, dtype)

    def theta_to_unit(self, theta: torch.Tensor) -> torch.Tensor:
        """Map θ (..., D) into [-1, 1] through the prior box (log scale for log-uniform parts)."""
        log_mask, lo, hi = self._box(theta)
        x = torch.where(log_mask, torch.log(theta.clamp_min(1e-12)), theta)
        return 2.0 * (x - lo) / (hi - lo) - 1.0

    def theta_from_unit(self, u: torch.Tensor) -> torch.Tensor:
        log_mask, lo, hi = self._box(u)
        x = lo + 0.5 * (u + 1.0) * (hi - lo)
        return torch.where(log_mask, torch.exp(x), x)

    def sample_theta(
        self, shape: tuple[int, ...], generator: torch.Generator | None = None, dtype=torch.float32, device=None
    ) -> torch.Tensor:
        """Draws from the prior: shape (*shape, D)."""
        u = torch.rand((*shape, self.theta_dim), generator=generator, dtype=dtype, device=device)
        return self.theta_from_unit(2.0 * u - 1.0)

    def stratified_theta(self, n: int, generator: torch.Generator | None = None, dtype=torch.float32) -> torch.Tensor:
        """n draws from the prior (n, D) as a Latin hypercube: each component's range is cut into n
        equal strata (in the fit scale) and every stratum holds exactly one draw, so even a few
        starts span each component's range instead of clustering by chance."""
        strata = torch.argsort(torch.rand((self.theta_dim, n), generator=generator), dim=1).T  # (n, D)
        u = (strata + torch.rand((n, self.theta_dim), generator=generator)) / n
        return self.theta_from_unit((2.0 * u - 1.0).to(dtype))

    def check_theta(self, theta: torch.Tensor) -> None:
        """Refuse θ outside the prior box, naming the offending component."""
        low, high = self.theta_bounds(theta.dtype)
        flat = theta.reshape(-1, self.theta_dim).cpu()
        for i, c in enumerate(self.theta):
            bad = (flat[:, i] < low[i] * (1 - 1e-6) - 1e-9) | (flat[:, i] > high[i] * (1 + 1e-6) + 1e-9)
            if bool(bad.any()):
                value = float(flat[bad.nonzero()[0, 0], i])
                raise ValueError(
                    f"θ component {c.name}={value:g} is outside the prior box [{c.low:g}, {c.high:g}] {c.unit}"
                )

    def _box(self, like: torch.Tensor):
        log_mask = torch.tensor([c.log for c in self.theta], device=like.device)
        lo = torch.tensor(
            [math.log(c.low) if c.log else c.low for c in self.theta], dtype=like.dtype, device=like.device
        )
        hi = torch.tensor(
            [math.log(c.high) if c.log else c.high for c in self.theta], dtype=like.dtype, device=like.device
        )
        return log_mask, lo, hi

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["theta"] = [asdict(c) for c in self.theta]
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> "TaskSpec":
        d = dict(d)
        d["world"] = World(**d["world"])
        d["theta"] = tuple(ThetaComponent(**c) for c in d["theta"])
        for key in ("target_distance", "initial_std", "feature_log_var_range"):
            d[key] = tuple(d[key])
        return cls(**d)

    def with_world(self, **changes) -> "TaskSpec":
        return replace(self, world=replace(self.world, **changes))


def default_theta_prior(world: World) -> tuple[ThetaComponent, ...]:
    """The default θ prior box, chosen so that every component matters to a rational agent.

    Noise stds reach levels where the agent's position uncertainty after path integration is
    comparable to the reward width (posterior velocity std ~1 m/s over ~25 steps of 0.1 s gives
    ~0.5 m), and action costs reach the range where they trade against the discounted stop reward
    (full speed stops being optimal near 0.2 per step at γ = 0.97).
    """
    return (
        ThetaComponent(
            "gain_v",
            "m/s",
            0.5 * world.gain_v,
            1.5 * world.gain_v,
            False,
            "believed forward gain (speed at full joystick)",
        ),
        ThetaComponent(
            "gain_w",
            "rad/s",
            0.5 * world.gain_w,
            1.5 * world.gain_w,
            False,
            "believed angular gain (turn rate at full joystick)",
        ),
        ThetaComponent("proc_noise_v", "m/s", 0.03, 1.5, True, "believed process noise std, forward"),
        ThetaComponent("proc_noise_w", "rad/s", 0.02, 1.0, True, "believed process noise std, angular"),
        ThetaComponent("obs_noise_v", "m/s", 0.03, 1.5, True, "optic-flow observation noise std, forward"),
        ThetaComponent("obs_noise_w", "rad/s", 0.02, 1.0, True, "optic-flow observation noise std, angular"),
        ThetaComponent("goal_radius", "m", 0.3, 1.0, False, "subjective reward radius"),
        ThetaComponent("action_cost_v", "1/step", 0.0, 0.3, False, "subjective cost on a_v² per step"),
        ThetaComponent("action_cost_w", "1/step", 0.0, 0.3, False, "subjective cost on a_w² per step"),
    )


def default_spec(world: World | None = None) -> TaskSpec:
    """The monkey VR rig: 2 m/s, 90°/s, Δt = 0.1 s, targets 1–4 m away within ±40°."""
    world = world or World()
    return TaskSpec(world=world, theta=default_theta_prior(world))
