"""Scripted reference controllers acting on the agent's belief.

"Turn to the believed target, drive at a constant speed, stop at the believed target": the
yardstick a trained ensemble must match or beat on subjective return (a policy that earns less
than this is not rational), and the guide that drives part of the environments during training.
Parameters may be floats or per-episode tensors of shape (n,).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from models.task.env import FireflyEnv
from models.task.features import target_geometry


@dataclass(frozen=True)
class ScriptedController:
    speed: float | torch.Tensor = 1.0  # a_v while driving
    stop_distance: float | torch.Tensor = 0.1  # m: stop once the believed distance is below
    turn_gain: float | torch.Tensor = 1.0  # fraction of the believed bearing turned per step
    drive_bearing: float = 0.35  # rad: drive at full `speed` only when the bearing is below this

    def __call__(self, env: FireflyEnv) -> torch.Tensor:
        spec, params = env.spec, env.params
        dt = env.world.dt
        distance, bearing = target_geometry(env.belief)
        a_w = (self.turn_gain * bearing / (params.gain_w * dt)).clamp(-1.0, 1.0)
        creep = 1.5 * spec.stop_threshold
        # Land on the believed target rather than overshoot it: the last step is shortened.
        a_v = torch.minimum(
            torch.as_tensor(self.speed, dtype=distance.dtype, device=distance.device), distance / (params.gain_v * dt)
        )
        a_v = torch.where(bearing.abs() < self.drive_bearing, a_v, torch.zeros_like(a_v))
        a_v = a_v.clamp_min(creep)  # never stop by accident while moving
        stop = distance < self.stop_distance
        action = torch.stack((a_v, a_w), -1)
        return torch.where(stop.unsqueeze(-1), torch.zeros_like(action), action)


def reference_grid() -> list[ScriptedController]:
    """The family searched for the best reference: speeds × stop distances × turn gains."""
    return [
        ScriptedController(speed=u, stop_distance=m, turn_gain=k)
        for u in (0.4, 0.55, 0.7, 0.85, 1.0)
        for m in (0.03, 0.1, 0.2, 0.3)
        for k in (0.5, 1.0)
    ]
