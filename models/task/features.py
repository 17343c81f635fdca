"""Belief features: the normalised network input computed from (belief, elapsed steps, θ).

Layout (feature_dim = 14 + θ dim), every entry roughly within [-1, 1]:
  0  believed distance to the target, scaled by the farthest initial target
  1  believed bearing of the target relative to the believed heading, / π
  12 believed target position ahead of the agent, scaled like the distance (continuous where
  13 believed target position to its left         the bearing is not: on top of the target)
  2  believed v / largest believed forward gain
  3  believed w / largest believed angular gain
  4  elapsed steps, mapped from [0, max_steps] to [-1, 1]
  5  log variance of position along the believed heading      (log-variance scale below)
  6  log variance of position across the believed heading
  7  correlation of those two
  8  log variance of heading
  9  correlation of lateral position and heading
  10 log variance of v
  11 log variance of w
  14… θ mapped to [-1, 1] through its prior box
The position covariance is rotated into the heading frame so that the features (and so the
policy) do not depend on the orientation of the lab frame.
"""

from __future__ import annotations

import math

import torch

from models.task.belief import PX, PY, Belief, H, PoseBelief, V, W
from models.task.spec import TaskSpec

BELIEF_FEATURES = 14


def feature_dim(spec: TaskSpec) -> int:
    return BELIEF_FEATURES + spec.theta_dim


def wrap_angle(x: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(x), torch.cos(x))


def target_geometry(belief: Belief) -> tuple[torch.Tensor, torch.Tensor]:
    """Believed distance (m) and bearing (rad, positive = target to the left) of the target."""
    px, py, h = belief.mean[..., PX], belief.mean[..., PY], belief.mean[..., H]
    distance = torch.sqrt(px * px + py * py)
    bearing = wrap_angle(torch.atan2(-py, -px) - h)
    return distance, bearing


def _covariance_entries(belief: Belief | PoseBelief):
    """(xx, yy, xy, xh, yh, hh, vv, ww) of the belief covariance, from either representation."""
    if isinstance(belief, PoseBelief):
        xx, xy, xh, yy, yh, hh = belief.pose.unbind(-1)
        vv, ww = belief.vel.unbind(-1)
        return xx, yy, xy, xh, yh, hh, vv, ww
    P = belief.cov
    return (
        P[..., PX, PX],
        P[..., PY, PY],
        P[..., PX, PY],
        P[..., PX, H],
        P[..., PY, H],
        P[..., H, H],
        P[..., V, V],
        P[..., W, W],
    )


def belief_features(
    belief: Belief | PoseBelief, steps: torch.Tensor, theta: torch.Tensor, spec: TaskSpec
) -> torch.Tensor:
    """(..., feature_dim) normalised features; steps (...) is the elapsed step count."""
    return torch.cat((belief_part(belief, steps, spec), spec.theta_to_unit(theta)), -1)


def belief_part(belief: Belief | PoseBelief, steps: torch.Tensor | int, spec: TaskSpec) -> torch.Tensor:
    """The first BELIEF_FEATURES entries (..., 14); steps (...) or one count for the whole batch."""
    lo, hi = spec.feature_log_var_range
    max_gain_v = spec.theta[spec.index("gain_v")].high
    max_gain_w = spec.theta[spec.index("gain_w")].high
    distance, bearing = target_geometry(belief)
    h = belief.mean[..., H]
    c, s = torch.cos(h), torch.sin(h)
    pxx, pyy, pxy, pxh, pyh, phh, pvv, pww = _covariance_entries(belief)
    # Position covariance in the heading frame (forward f, lateral l).
    pff = c * c * pxx + 2 * c * s * pxy + s * s * pyy
    pll = s * s * pxx - 2 * c * s * pxy + c * c * pyy
    pfl = (c * c - s * s) * pxy + c * s * (pyy - pxx)
    plh = -s * pxh + c * pyh
    tiny = 1e-12
    if isinstance(steps, torch.Tensor):
        elapsed = 2.0 * steps.to(distance.dtype) / spec.max_steps - 1.0
    else:
        elapsed = torch.full_like(distance, 2.0 * steps / spec.max_steps - 1.0)

    def log_var(x):
        return 2.0 * (torch.log(x.clamp_min(tiny)) - lo) / (hi - lo) - 1.0

    def corr(xy, xx, yy):
        return xy / torch.sqrt((xx * yy).clamp_min(tiny))

    parts = [
        2.0 * distance / spec.target_distance[1] - 1.0,
        bearing / math.pi,
        belief.mean[..., V] / max_gain_v,
        belief.mean[..., W] / max_gain_w,
        elapsed,
        log_var(pff),
        log_var(pll),
        corr(pfl, pff, pll),
        log_var(phh),
        corr(plh, pll, phh),
        log_var(pvv),
        log_var(pww),
        distance * torch.cos(bearing) / spec.target_distance[1],
        distance * torch.sin(bearing) / spec.target_distance[1],
    ]
    return torch.stack(parts, -1)
