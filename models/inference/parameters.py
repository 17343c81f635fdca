"""The fit's parameters: free θ components in an unconstrained space (θ_unit = tanh(z) through the
prior box, so estimates never leave the ensemble's training support), fixed ones held, and the
motor noise σ_a per action channel (forward, angular) through its logarithm; and the fit scale φ
that scores and intervals use: the free θ (ln θ for log-uniform components), ln σ_v, ln σ_w."""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch

from models.task.spec import TaskSpec

MOTOR_CHANNELS = 2  # σ_a per action channel: the fit scale's last two entries
MOTOR_NAMES = ("log sigma_v", "log sigma_w")


def motor_fields(sigma: torch.Tensor) -> dict:
    """The motor noise as the trace and the result report it: per channel (`motor_noise`), and as one
    number (`sigma_a`, their root mean square: what a reader of a single σ_a expects)."""
    v, w = (float(x) for x in sigma.detach().reshape(-1).expand(MOTOR_CHANNELS))
    return {"sigma_a": math.sqrt(0.5 * (v * v + w * w)), "motor_noise": {"action_v": v, "action_w": w}}


class Parameters:
    """Free θ components as unconstrained z, fixed ones held; σ_a as log σ_a."""

    def __init__(
        self,
        spec: TaskSpec,
        fixed: Mapping[str, float],
        start: torch.Tensor,
        sigma_a: float | Sequence[float] | torch.Tensor,
        dtype: torch.dtype,
    ) -> None:
        self.spec = spec
        for name in fixed:
            spec.index(name)  # unknown names raise
        self.fixed_idx = [spec.index(k) for k in fixed]
        self.free_idx = [i for i in range(spec.theta_dim) if i not in self.fixed_idx]
        base = start.clone().to(dtype)
        for k, v in fixed.items():
            base[spec.index(k)] = float(v)
        spec.check_theta(base)
        self.base = base
        unit = spec.theta_to_unit(base).clamp(-0.999, 0.999)
        self.z = torch.atanh(unit[self.free_idx]).clone().requires_grad_(True)
        sigma = torch.as_tensor(sigma_a, dtype=torch.float64).reshape(-1).expand(MOTOR_CHANNELS)
        self.log_sigma = sigma.log().to(dtype).clone().requires_grad_(True)  # (2,): forward, angular

    def copy(self) -> "Parameters":
        """The same parameters as new leaves (a phase moves its own copy, not its caller's)."""
        other = Parameters.__new__(Parameters)
        other.__dict__.update(self.__dict__)
        other.z = self.z.detach().clone().requires_grad_(True)
        other.log_sigma = self.log_sigma.detach().clone().requires_grad_(True)
        return other

    def theta(self, z: torch.Tensor | None = None) -> torch.Tensor:
        z = self.z if z is None else z
        unit = self.spec.theta_to_unit(self.base).detach().clone()
        unit = unit.index_put((torch.tensor(self.free_idx, dtype=torch.long),), torch.tanh(z))
        theta = self.spec.theta_from_unit(unit)
        # Fixed components exactly as given (no round trip through the unit map).
        if self.fixed_idx:
            idx = torch.tensor(self.fixed_idx, dtype=torch.long)
            theta = theta.index_put((idx,), self.base[idx])
        return theta

    def sigma(self) -> torch.Tensor:
        """(2,) the motor noise std of the forward and the angular action."""
        return self.log_sigma.exp()

    def log_components(self) -> torch.Tensor:
        """(F,) bool: which free components the fit scale φ takes the logarithm of."""
        return torch.tensor([self.spec.theta[i].log for i in self.free_idx])

    def phi(self) -> torch.Tensor:
        """(F+2,) float64: the fit scale, free θ (ln θ for log-uniform components), ln σ_v, ln σ_w."""
        theta = self.theta().detach().double()[self.free_idx]
        return torch.cat((torch.where(self.log_components(), theta.log(), theta), self.log_sigma.detach().double()))

    def free_theta(self, phi: torch.Tensor) -> torch.Tensor:
        """The free θ components (…, F) from their fit scale φ (…, F)."""
        return torch.where(self.log_components(), phi.exp(), phi)

    def phi_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(F,) bounds of the free components in the fit scale: the prior box."""
        low, high = (b[self.free_idx] for b in self.spec.theta_bounds(torch.float64))
        log = self.log_components()
        return torch.where(log, low.log(), low), torch.where(log, high.log(), high)

    def set_phi(self, phi: torch.Tensor) -> None:
        """Move to φ (clipped just inside the box, where tanh is still invertible)."""
        with torch.no_grad():
            theta = self.base.double().index_put(
                (torch.tensor(self.free_idx, dtype=torch.long),), self.free_theta(phi[:-MOTOR_CHANNELS])
            )
            unit = self.spec.theta_to_unit(theta)[self.free_idx].clamp(-0.999, 0.999)
            self.z.copy_(torch.atanh(unit).to(self.z.dtype))
            self.log_sigma.copy_(phi[-MOTOR_CHANNELS:].to(self.log_sigma.dtype))
