"""Polish a trained actor by the exact gradient of its expected subjective return.

TD3 follows its critic's estimate of ∂Q/∂a, and where the return is nearly flat in some action
direction (turning, the exact stopping point) that estimate is mostly the critic's error: two
networks of one recipe end in different places of the plateau. The task is known and
differentiable (the world under θ, the agent's EKF, the stop reward's closed form), so the
expected return can be differentiated through the whole episode (backpropagation through time),
with every noise reparameterised. The one discrete event, the stop (‖a + ε‖ ≤ 0.1 with motor noise
ε), enters through its probability given the intended action, computed exactly by quadrature over
the stop disc; the episode's value is the sum over steps of the probability of being still on the
way times that step's expected reward.

    actor = polish(spec, actor, PolishConfig(iterations=2000), seed=s)

See docs/design/theta-world-training.md.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import Callable

import torch

from models.agent.networks import Actor
from models.task import belief as B
from models.task.env import THETA_WORLD, sample_starts
from models.task.features import belief_features
from models.task.spec import TaskSpec


@dataclass(frozen=True)
class PolishConfig:
    iterations: int = 2000
    batch: int = 512  # episodes per gradient step, θ from the prior
    lr: float = 3e-5
    grad_clip: float = 1.0
    motor_noise: float = 0.05
    eval_every: int = 100
    eval_episodes: int = 768
    disc_radii: int = 6  # quadrature of the stop disc: radial × angular points
    disc_angles: int = 12
    max_minutes: float | None = None


def stop_probability(action: torch.Tensor, radius: float, sigma: float, radii: int, angles: int) -> torch.Tensor:
    """P(‖a + ε‖ ≤ radius) for ε ~ N(0, σ² I), action (..., 2): the Gaussian integrated over the disc by
    a midpoint rule in polar coordinates (radii × angles points)."""
    r = (torch.arange(radii, dtype=action.dtype, device=action.device) + 0.5) / radii * radius
    phi = (torch.arange(angles, dtype=action.dtype, device=action.device) + 0.5) / angles * 2 * math.pi
    x = (r[:, None] * torch.cos(phi)[None, :]).reshape(-1)
    y = (r[:, None] * torch.sin(phi)[None, :]).reshape(-1)
    area = (r * (radius / radii) * (2 * math.pi / angles)).repeat_interleave(angles)  # r dr dφ per point
    dx = x - action[..., :1]
    dy = y - action[..., 1:]
    density = torch.exp(-(dx * dx + dy * dy) / (2 * sigma * sigma)) / (2 * math.pi * sigma * sigma)
    return (density * area).sum(-1).clamp(0.0, 1.0)


def expected_return(
    spec: TaskSpec,
    actor: Actor,
    theta: torch.Tensor,
    start: torch.Tensor,
    cfg: PolishConfig,
    generator: torch.Generator,
) -> torch.Tensor:
    """(n,) each episode's expected discounted subjective return under the relaxed stop, differentiable
    in the actor's parameters. The world moves by θ (the agent's own model), the executed action is
    clip(a + ε) when the agent goes on."""
    n = start.shape[0]
    params = B.AgentParams.from_theta(spec, theta)
    cost_v, cost_w = theta[:, spec.index("action_cost_v")], theta[:, spec.index("action_cost_w")]
    radius = theta[:, spec.index("goal_radius")]
    state, belief = start, B.initial_belief(start, spec)
    alive = torch.ones(n, dtype=start.dtype)
    discount, total = 1.0, torch.zeros(n, dtype=start.dtype)
    sigma = cfg.motor_noise
    for t in range(spec.max_steps + 1):
        steps = torch.full((n,), t, dtype=torch.long)
        action = actor(belief_features(belief, steps, theta, spec))
        q = stop_probability(action, spec.stop_threshold, sigma, cfg.disc_radii, cfg.disc_angles)
        if t == spec.max_steps:
            q = torch.zeros_like(q)  # the step limit ends the episode without a stop reward
        cost = cost_v * (action[:, 0] ** 2 + sigma**2) + cost_w * (action[:, 1] ** 2 + sigma**2)
        total = total + discount * alive * (-cost + q * B.stop_reward(belief, radius, spec.reward_peak))
        alive = alive * (1.0 - q)
        if t == spec.max_steps:
            break
        noise = torch.randn((n, 2), generator=generator, dtype=start.dtype)
        executed = (action + sigma * noise).clamp(-1.0, 1.0)
        eta = torch.randn((n, 2), generator=generator, dtype=start.dtype) * torch.stack(
            (params.proc_noise_v, params.proc_noise_w), -1
        )
        state = B.transition(state, executed, params.gain_v, params.gain_w, spec.world.dt, eta)
        obs_std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
        obs = state[:, B.V : B.W + 1] + obs_std * torch.randn((n, 2), generator=generator, dtype=start.dtype)
        belief = B.predict_update(belief, executed, obs, params, spec.world.dt)
        discount *= spec.gamma
    return total


def polish(
    spec: TaskSpec,
    actor: Actor,
    cfg: PolishConfig = PolishConfig(),
    seed: int = 0,
    evaluate: Callable[[Actor], float] | None = None,
    callback: Callable[[dict], None] | None = None,
) -> tuple[Actor, list[dict]]:
    """Adam on −E[return] from the given actor; the actor kept is the best by `evaluate` (default: the
    mean subjective return of a fixed set of episodes in the real, discrete task under θ with the
    motor noise), checked every eval_every steps. Returns (that actor, the evaluations)."""
    from models.agent.td3 import EvalSet

    gen = torch.Generator().manual_seed(seed + 31)
    if evaluate is None:
        eval_set = EvalSet(spec, cfg.eval_episodes, seed, "cpu", THETA_WORLD, cfg.motor_noise)

        def evaluate(a: Actor) -> float:
            return eval_set.evaluate(a)[0]

    work = copy.deepcopy(actor).train()
    for p in work.parameters():
        p.requires_grad_(True)
    best, best_value = copy.deepcopy(actor), evaluate(actor)
    history = [{"iteration": 0, "eval_return": best_value}]
    opt = torch.optim.Adam(work.parameters(), lr=cfg.lr)
    t0 = time.monotonic()
    for it in range(1, cfg.iterations + 1):
        theta = spec.sample_theta((cfg.batch,), gen)
        start = sample_starts(spec, cfg.batch, gen)
        value = expected_return(spec, work, theta, start, cfg, gen).mean()
        opt.zero_grad(set_to_none=True)
        (-value).backward()
        torch.nn.utils.clip_grad_norm_(work.parameters(), cfg.grad_clip)
        opt.step()
        if it % cfg.eval_every == 0 or it == cfg.iterations:
            with torch.no_grad():
                score = evaluate(work)
            history.append(
                {
                    "iteration": it,
                    "relaxed_return": float(value.detach()),
                    "eval_return": score,
                    "elapsed_s": time.monotonic() - t0,
                }
            )
            if score > best_value:
                best_value, best = score, copy.deepcopy(work)
            if callback is not None:
                callback(history[-1])
        if cfg.max_minutes is not None and time.monotonic() - t0 > 60 * cfg.max_minutes:
            break
    best.eval()
    for p in best.parameters():
        p.requires_grad_(False)
    return best, history
