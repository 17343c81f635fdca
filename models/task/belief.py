"""Firefly dynamics and the agent's extended Kalman filter belief (docs/science/task.md, docs/science/belief.md).

Small pure functions, batched over any leading shape `...`:

    transition(s, a, gain_v, gain_w, dt, eta)  ->  s'            (..., 5)
    jacobians(s, a, gain_v, gain_w, dt)        ->  F, L          (..., 5, 5), (..., 5, 2)
    predict(belief, a, params, dt)             ->  belief⁻
    update(belief⁻, o, params)                 ->  belief
    predict_update(belief, a, o, params, dt)   ->  belief   (the two at once, in closed form)
    predict_update_pose(pose_belief, a, o, …)  ->  pose_belief (the same on the reduced belief)
    stop_reward(belief, goal_radius, peak)     ->  (...)

The prediction is noise-free, the noise Jacobian L carries velocity noise into heading and
position (so velocity observations update position), the innovation is taken against the
noise-free predicted observation, and the covariance update is Joseph-form and symmetrised.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from models.task.spec import TaskSpec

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


def transition(
    state: torch.Tensor,
    action: torch.Tensor,
    gain_v: torch.Tensor,
    gain_w: torch.Tensor,
    dt: float,
    eta: torch.Tensor | None = None,
) -> torch.Tensor:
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


def jacobians(
    state: torch.Tensor, action: torch.Tensor, gain_v: torch.Tensor, gain_w: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """F = ∂f/∂s (..., 5, 5) and L = ∂f/∂η (..., 5, 2), both at η = 0."""
    v = gain_v * action[..., 0]
    h = state[..., H] + gain_w * action[..., 1] * dt
    c, s = torch.cos(h), torch.sin(h)
    zero, one = torch.zeros_like(v), torch.ones_like(v)
    # v' and w' do not depend on s (they are set by the action), hence the zero rows.
    F = torch.stack(
        (
            torch.stack((one, zero, -v * s * dt, zero, zero), -1),
            torch.stack((zero, one, v * c * dt, zero, zero), -1),
            torch.stack((zero, zero, one, zero, zero), -1),
            torch.stack((zero, zero, zero, zero, zero), -1),
            torch.stack((zero, zero, zero, zero, zero), -1),
        ),
        -2,
    )
    dt2 = dt * dt
    L = torch.stack(
        (
            torch.stack((c * dt, -v * s * dt2), -1),
            torch.stack((s * dt, v * c * dt2), -1),
            torch.stack((zero, one * dt), -1),
            torch.stack((one, zero), -1),
            torch.stack((zero, one), -1),
        ),
        -2,
    )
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
    PHt = P[..., :, V : W + 1]  # P Hᵀ, H selects (v, w): (..., 5, 2)
    S = PHt[..., V : W + 1, :] + torch.diag_embed(r)  # (..., 2, 2)
    K = torch.linalg.solve(S, PHt.transpose(-1, -2)).transpose(-1, -2)  # P Hᵀ S⁻¹, S symmetric
    innovation = obs - belief.mean[..., V : W + 1]
    mean = belief.mean + (K @ innovation.unsqueeze(-1)).squeeze(-1)
    eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
    KH = torch.cat((torch.zeros_like(P[..., :, :V]), K), dim=-1)  # H selects the last two states
    IKH = eye - KH
    cov = IKH @ P @ IKH.transpose(-1, -2) + (K * r.unsqueeze(-2)) @ K.transpose(-1, -2)
    return Belief(mean, symmetrise(cov))


class PoseBelief(NamedTuple):
    """The belief reduced to what the policy and the next prediction use (see predict_update).

    pose (..., 6): covariance of (p_x, p_y, h) as (xx, xy, xh, yy, yh, hh); vel (..., 2): variances
    of v and w. The pose–velocity cross-covariances never feed back (F has zero columns for v, w),
    and the features do not read them, so the likelihood carries 13 numbers instead of 30.
    """

    mean: torch.Tensor  # (..., 5)
    pose: torch.Tensor  # (..., 6)
    vel: torch.Tensor  # (..., 2)

    @classmethod
    def from_belief(cls, belief: Belief) -> "PoseBelief":
        P = belief.cov
        pose = torch.stack(
            (P[..., PX, PX], P[..., PX, PY], P[..., PX, H], P[..., PY, PY], P[..., PY, H], P[..., H, H]), -1
        )
        return cls(belief.mean, pose, torch.stack((P[..., V, V], P[..., W, W]), -1))


def _closed_form_step(
    mean: torch.Tensor, pose: torch.Tensor, action: torch.Tensor, obs: torch.Tensor, params: AgentParams, dt: float
):
    """The shared algebra of predict_update: (posterior mean, pose entries, κ_v, κ_w, l_v, l_w)."""
    v = params.gain_v * action[..., 0]
    w = params.gain_w * action[..., 1]
    h = mean[..., H] + w * dt
    c, s = torch.cos(h), torch.sin(h)
    ax, ay = -v * s * dt, v * c * dt  # ∂(p_x, p_y)'/∂h, the off-diagonal of A
    xx, xy, xh, yy, yh, hh = pose.unbind(-1)
    qv, qw = params.proc_noise_v**2, params.proc_noise_w**2
    rv, rw = params.obs_noise_v**2, params.obs_noise_w**2
    kv, kw = qv * rv / (qv + rv), qw * rw / (qw + rw)
    lvx, lvy = c * dt, s * dt  # l_v = (c dt, s dt, 0, 1, 0)
    lwx, lwy = ax * dt, ay * dt  # l_w = (−v s dt², v c dt², dt, 0, 1)
    entries = (
        xx + ax * (2 * xh + ax * hh) + kv * lvx * lvx + kw * lwx * lwx,
        xy + ax * yh + ay * xh + ax * ay * hh + kv * lvx * lvy + kw * lwx * lwy,
        xh + ax * hh + kw * lwx * dt,
        yy + ay * (2 * yh + ay * hh) + kv * lvy * lvy + kw * lwy * lwy,
        yh + ay * hh + kw * lwy * dt,
        hh + kw * dt * dt,
    )
    gv = qv / (qv + rv) * (obs[..., 0] - v)  # Kalman gain times innovation, along l_v
    gw = qw / (qw + rw) * (obs[..., 1] - w)
    posterior = torch.stack(
        (
            mean[..., PX] + v * c * dt + gv * lvx + gw * lwx,
            mean[..., PY] + v * s * dt + gv * lvy + gw * lwy,
            h + gw * dt,
            v + gv,
            w + gw,
        ),
        -1,
    )
    return posterior, entries, kv, kw, (lvx, lvy), (lwx, lwy)


def predict_update_pose(
    belief: PoseBelief, action: torch.Tensor, obs: torch.Tensor, params: AgentParams, dt: float
) -> PoseBelief:
    """update(predict(belief, a), o) in closed form on the reduced belief, elementwise.

    The model's structure makes the step rank two: v' and w' are set by the action, so F has zero
    rows and columns for (v, w) and F P Fᵀ only propagates the pose block through
    A = [[1, 0, −v s dt], [0, 1, v c dt], [0, 0, 1]]; the process noise enters along the columns
    l_v, l_w of L, and the predicted (v, w) covariance diag(q) makes S = diag(q + r). Then

        P = blockdiag(A P_pose Aᵀ, 0) + κ_v l_v l_vᵀ + κ_w l_w l_wᵀ,   κ = q r / (q + r),
        m = f(m, a) + l_v (q_v/S_v)(o_v − v) + l_w (q_w/S_w)(o_w − w),

    equal to the Joseph-form predict → update (tested to float64 rounding) at a fraction of the
    cost of batched 5×5 products; it is what the likelihood and the particle filter run on.
    """
    mean, entries, kv, kw, _, _ = _closed_form_step(belief.mean, belief.pose, action, obs, params, dt)
    # The covariance depends on the observations only through the heading; at the first step it
    # is the same for every particle: broadcast it to the mean's shape.
    shape = mean.shape[:-1]
    pose = torch.stack(torch.broadcast_tensors(*entries), -1).expand(*shape, 6)
    return PoseBelief(mean, pose, torch.stack(torch.broadcast_tensors(kv, kw), -1).expand(*shape, 2))


def predict_update(belief: Belief, action: torch.Tensor, obs: torch.Tensor, params: AgentParams, dt: float) -> Belief:
    """predict_update_pose with the full 5×5 posterior covariance (cross-covariances included)."""
    pose = PoseBelief.from_belief(belief).pose
    mean, (xx, xy, xh, yy, yh, hh), kv, kw, (lvx, lvy), (lwx, lwy) = _closed_form_step(
        belief.mean, pose, action, obs, params, dt
    )
    kv, kw = kv.expand_as(xx), kw.expand_as(xx)
    zero = torch.zeros_like(xx)
    hw = kw * dt
    cov = torch.stack(
        (
            torch.stack((xx, xy, xh, kv * lvx, kw * lwx), -1),
            torch.stack((xy, yy, yh, kv * lvy, kw * lwy), -1),
            torch.stack((xh, yh, hh, zero, hw), -1),
            torch.stack((kv * lvx, kv * lvy, zero, kv, zero), -1),
            torch.stack((kw * lwx, kw * lwy, hw, zero, kw), -1),
        ),
        -2,
    )
    return Belief(mean, cov)


def initial_belief(state: torch.Tensor, spec: TaskSpec) -> Belief:
    """Mean = true initial state, small diagonal covariance (spec.initial_std)."""
    std = torch.tensor(spec.initial_std, dtype=state.dtype, device=state.device)
    cov = torch.diag_embed((std**2).expand_as(state)).clone()
    return Belief(state.clone(), cov)


def stop_reward(belief: Belief, goal_radius: torch.Tensor, peak: float) -> torch.Tensor:
    """Expected value of a Gaussian bump of std r/2 at the target under the position belief.

    peak · sqrt(det R / det(P + R)) · exp(−½ μᵀ (P + R)⁻¹ μ), R = (r/2)² I, μ = believed position
    (the target is at the origin). Closed-form 2×2 algebra, stable for any positive P.
    """
    mu = belief.mean[..., PX : PY + 1]
    rr = (0.5 * goal_radius) ** 2
    a = belief.cov[..., PX, PX] + rr
    d = belief.cov[..., PY, PY] + rr
    b = belief.cov[..., PX, PY]
    det = a * d - b * b
    quad = (d * mu[..., 0] ** 2 - 2 * b * mu[..., 0] * mu[..., 1] + a * mu[..., 1] ** 2) / det
    return peak * (rr / torch.sqrt(det)) * torch.exp(-0.5 * quad)
