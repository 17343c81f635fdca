"""Firefly dynamics and the agent's extended Kalman filter belief (DESIGN §2–3).

Small pure functions, batched over any leading shape `...`:

    transition(s, a, gain_v, gain_w, dt, eta)  ->  s'            (..., 5)
    jacobians(s, a, gain_v, gain_w, dt)        ->  F, L          (..., 5, 5), (..., 5, 2)
    predict(belief, a, params, dt)             ->  belief⁻
    update(belief⁻, o, params)                 ->  belief
    stop_reward(belief, goal_radius, peak)     ->  (...)

The prediction is noise-free, the noise Jacobian L carries velocity noise into heading and
position (so velocity observations update position), the innovation is taken against the
noise-free predicted observation, and the covariance update is Joseph-form and symmetrised.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from models.task import TaskSpec

# Indices into the state vector (p_x, p_y, heading, v, w).
PX, PY, H, V, W = range(5)


class Belief(NamedTuple):
    mean: torch.Tensor  # (..., 5)
    cov: torch.Tensor  # (..., 5, 5)


class AgentParams(NamedTuple):
    """The parts of θ the filter needs, each of shape (...)."""

    gain_v: torch.Tensor
    gain_w: torch.Tensor
    proc_noise_v: torch.Tensor
    proc_noise_w: torch.Tensor
    obs_noise_v: torch.Tensor
    obs_noise_w: torch.Tensor

    @classmethod
    def from_theta(cls, spec: TaskSpec, theta: torch.Tensor) -> "AgentParams":
        return cls(*(theta[..., spec.index(name)] for name in cls._fields))


def transition(state: torch.Tensor, action: torch.Tensor, gain_v: torch.Tensor, gain_w: torch.Tensor,
               dt: float, eta: torch.Tensor | None = None) -> torch.Tensor:
    """s' = f(s, a, η): velocities are set by the joystick, heading and position integrate them.

    state (..., 5), action (..., 2), gains (...), eta (..., 2) or None (noise-free).
    """
    v = gain_v * action[..., 0]
    w = gain_w * action[..., 1]
    if eta is not None:
        v = v + eta[..., 0]
        w = w + eta[..., 1]
    h = state[..., H] + w * dt
    px = state[..., PX] + v * torch.cos(h) * dt
    py = state[..., PY] + v * torch.sin(h) * dt
    return torch.stack((px, py, h, v, w), dim=-1)


def jacobians(state: torch.Tensor, action: torch.Tensor, gain_v: torch.Tensor, gain_w: torch.Tensor,
              dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """F = ∂f/∂s (..., 5, 5) and L = ∂f/∂η (..., 5, 2), both at η = 0."""
    v = gain_v * action[..., 0]
    h = state[..., H] + gain_w * action[..., 1] * dt
    c, s = torch.cos(h), torch.sin(h)
    zero, one = torch.zeros_like(v), torch.ones_like(v)
    # v' and w' do not depend on s (they are set by the action), hence the zero rows.
    F = torch.stack((
        torch.stack((one, zero, -v * s * dt, zero, zero), -1),
        torch.stack((zero, one, v * c * dt, zero, zero), -1),
        torch.stack((zero, zero, one, zero, zero), -1),
        torch.stack((zero, zero, zero, zero, zero), -1),
        torch.stack((zero, zero, zero, zero, zero), -1),
    ), -2)
    dt2 = dt * dt
    L = torch.stack((
        torch.stack((c * dt, -v * s * dt2), -1),
        torch.stack((s * dt, v * c * dt2), -1),
        torch.stack((zero, one * dt), -1),
        torch.stack((one, zero), -1),
        torch.stack((zero, one), -1),
    ), -2)
    return F, L


def symmetrise(P: torch.Tensor) -> torch.Tensor:
    return 0.5 * (P + P.transpose(-1, -2))


def predict(belief: Belief, action: torch.Tensor, params: AgentParams, dt: float) -> Belief:
    """m⁻ = f(m, a; θ), P⁻ = F P Fᵀ + L Q Lᵀ with Q = diag(proc_noise²)."""
    mean = transition(belief.mean, action, params.gain_v, params.gain_w, dt)
    F, L = jacobians(belief.mean, action, params.gain_v, params.gain_w, dt)
    q = torch.stack((params.proc_noise_v, params.proc_noise_w), -1) ** 2  # (..., 2)
    cov = F @ belief.cov @ F.transpose(-1, -2) + (L * q.unsqueeze(-2)) @ L.transpose(-1, -2)
    return Belief(mean, symmetrise(cov))


def update(belief: Belief, obs: torch.Tensor, params: AgentParams) -> Belief:
    """Kalman update with the velocity observation o = (v, w) + N(0, diag(obs_noise²))."""
    P = belief.cov
    r = torch.stack((params.obs_noise_v, params.obs_noise_w), -1) ** 2  # (..., 2)
    PHt = P[..., :, V:W + 1]  # P Hᵀ, H selects (v, w): (..., 5, 2)
    S = PHt[..., V:W + 1, :] + torch.diag_embed(r)  # (..., 2, 2)
    K = torch.linalg.solve(S, PHt.transpose(-1, -2)).transpose(-1, -2)  # P Hᵀ S⁻¹, S symmetric
    innovation = obs - belief.mean[..., V:W + 1]
    mean = belief.mean + (K @ innovation.unsqueeze(-1)).squeeze(-1)
    eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
    KH = torch.cat((torch.zeros_like(P[..., :, :V]), K), dim=-1)  # H selects the last two states
    IKH = eye - KH
    cov = IKH @ P @ IKH.transpose(-1, -2) + (K * r.unsqueeze(-2)) @ K.transpose(-1, -2)
    return Belief(mean, symmetrise(cov))


def initial_belief(state: torch.Tensor, spec: TaskSpec) -> Belief:
    """Mean = true initial state, small diagonal covariance (spec.initial_std)."""
    std = torch.tensor(spec.initial_std, dtype=state.dtype, device=state.device)
    cov = torch.diag_embed((std ** 2).expand_as(state)).clone()
    return Belief(state.clone(), cov)


def stop_reward(belief: Belief, goal_radius: torch.Tensor, peak: float) -> torch.Tensor:
    """Expected value of a Gaussian bump of std r/2 at the target under the position belief.

    peak · sqrt(det R / det(P + R)) · exp(−½ μᵀ (P + R)⁻¹ μ), R = (r/2)² I, μ = believed position
    (the target is at the origin). Closed-form 2×2 algebra, stable for any positive P.
    """
    mu = belief.mean[..., PX:PY + 1]
    rr = (0.5 * goal_radius) ** 2
    a = belief.cov[..., PX, PX] + rr
    d = belief.cov[..., PY, PY] + rr
    b = belief.cov[..., PX, PY]
    det = a * d - b * b
    quad = (d * mu[..., 0] ** 2 - 2 * b * mu[..., 0] * mu[..., 1] + a * mu[..., 1] ** 2) / det
    return peak * (rr / torch.sqrt(det)) * torch.exp(-0.5 * quad)
