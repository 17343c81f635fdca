"""Vectorised firefly environment: n episodes as one batch, the agent believing θ.

Per step the agent, holding belief b_t, emits a_t. If ‖a_t‖ ≤ stop_threshold it stops: it receives
the stop reward under b_t and the episode ends (a true terminal). Otherwise the world moves, the
agent observes its velocities with its own sensory noise (θ's obs_noise) and updates b by the EKF
under θ. Every step costs c_v a_v² + c_w a_w² (subjective). Reaching max_steps ends the episode
too; the elapsed-time feature makes that a terminal of the Markov state, not a truncation.

Which world moves: a rig φ (a `World`: the experimenter's gains and process noise, as in recorded
or simulated data), or `THETA_WORLD`, the agent's own model (θ's gains and process noise). Training
uses the latter, as the paper's Algorithm 1 does ("sample s_{t+1} ~ T(s_{t+1}|s_t, a_t; θ)"): the
agent is then rational under its model and its policy depends on θ and the belief only, not on
the rig, so one ensemble serves every rig with its Δt.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Literal

import torch

from models.task import belief as B
from models.task.features import belief_features
from models.task.spec import TaskSpec, World

THETA_WORLD: Literal["theta"] = "theta"  # the world moves by the agent's own model θ
Dynamics = World | Literal["theta"]


def sample_starts(
    spec: TaskSpec, n: int, generator: torch.Generator | None = None, dtype=torch.float32, device=None
) -> torch.Tensor:
    """Initial world states (n, 5) in the firefly-centred frame: heading 0, at rest.

    The target lies uniformly 1–4 m away (spec.target_distance) at a bearing within ±40°; in the
    firefly frame the agent therefore starts at −(target offset).
    """
    u = torch.rand((n, 2), generator=generator, dtype=dtype, device=device)
    d_lo, d_hi = spec.target_distance
    distance = d_lo + (d_hi - d_lo) * u[:, 0]
    angle = spec.target_angle * (2.0 * u[:, 1] - 1.0)
    state = torch.zeros((n, 5), dtype=dtype, device=device)
    state[:, B.PX] = -distance * torch.cos(angle)
    state[:, B.PY] = -distance * torch.sin(angle)
    return state


@dataclass
class StepResult:
    reward: torch.Tensor  # (n,) subjective reward of this step
    done: torch.Tensor  # (n,) bool, episode ended at this step (stop or step limit)
    stopped: torch.Tensor  # (n,) bool, ended by a stop action


class FireflyEnv:
    """Batched episodes. Tensors: state (n, 5), belief, theta (n, D), steps (n,).

    world: a rig φ (default: the spec's) or THETA_WORLD (the agent's own model moves the world).
    Δt is always the spec's."""

    def __init__(
        self,
        spec: TaskSpec,
        n: int,
        device: str | torch.device = "cpu",
        generator: torch.Generator | None = None,
        world: Dynamics | None = None,
        dtype=torch.float32,
    ):
        self.spec, self.n, self.device, self.dtype = spec, n, torch.device(device), dtype
        self.theta_world = world == THETA_WORLD
        self.world = spec.world if world is None or self.theta_world else world
        self.generator = generator
        self.state = torch.zeros((n, 5), dtype=dtype, device=self.device)
        self.theta = spec.theta_centre(dtype).to(self.device).expand(n, -1).clone()
        self.belief = B.initial_belief(self.state, spec)
        self.steps = torch.zeros(n, dtype=torch.long, device=self.device)
        self.active = torch.zeros(n, dtype=torch.bool, device=self.device)
        i = spec.index
        self._cost_idx = (i("action_cost_v"), i("action_cost_w"))
        self._radius_idx = i("goal_radius")

    # -- episode control -------------------------------------------------------------------------
    def reset(
        self, mask: torch.Tensor | None = None, theta: torch.Tensor | None = None, start: torch.Tensor | None = None
    ) -> None:
        """Start new episodes where mask is True (all if None): new start and, unless given, new θ."""
        mask = torch.ones(self.n, dtype=torch.bool, device=self.device) if mask is None else mask
        k = int(mask.sum())
        if k == 0:
            return
        if start is None:
            start = sample_starts(self.spec, k, self.generator, self.dtype, self.device)
        if theta is None:
            theta = self.spec.sample_theta((k,), self.generator, self.dtype, self.device)
        self.state[mask] = start
        self.theta[mask] = theta
        init = B.initial_belief(start, self.spec)
        self.belief = B.Belief(
            self.belief.mean.index_put((mask,), init.mean), self.belief.cov.index_put((mask,), init.cov)
        )
        self.steps[mask] = 0
        self.active[mask] = True

    @property
    def params(self) -> B.AgentParams:
        return B.AgentParams.from_theta(self.spec, self.theta)

    def features(self) -> torch.Tensor:
        return belief_features(self.belief, self.steps, self.theta, self.spec)

    def _noise(self, std: torch.Tensor) -> torch.Tensor:
        return std * torch.randn(std.shape, generator=self.generator, dtype=self.dtype, device=self.device)

    # -- dynamics --------------------------------------------------------------------------------
    def step(self, action: torch.Tensor) -> StepResult:
        """Advance every active episode by one step with the executed action (n, 2) in [-1, 1]."""
        spec, world, theta = self.spec, self.world, self.theta
        action = action.clamp(-1.0, 1.0)
        stopped = (action.norm(dim=-1) <= spec.stop_threshold) & self.active
        cost = theta[:, self._cost_idx[0]] * action[:, 0] ** 2 + theta[:, self._cost_idx[1]] * action[:, 1] ** 2
        bonus = B.stop_reward(self.belief, theta[:, self._radius_idx], spec.reward_peak)
        reward = torch.where(self.active, -cost + torch.where(stopped, bonus, 0.0), 0.0)

        moving = self.active & ~stopped
        params = self.params
        if self.theta_world:
            gains = (params.gain_v, params.gain_w)
            eta = self._noise(torch.stack((params.proc_noise_v, params.proc_noise_w), -1))
        else:
            gains = (torch.full_like(action[:, 0], world.gain_v), torch.full_like(action[:, 0], world.gain_w))
            world_noise = torch.stack(
                (torch.full_like(action[:, 0], world.proc_noise_v), torch.full_like(action[:, 0], world.proc_noise_w)),
                -1,
            )
            eta = self._noise(world_noise) if (world.proc_noise_v > 0 or world.proc_noise_w > 0) else None
        new_state = B.transition(self.state, action, *gains, world.dt, eta)
        obs_std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
        obs = new_state[:, B.V : B.W + 1] + self._noise(obs_std)
        new_belief = B.update(B.predict(self.belief, action, params, world.dt), obs, params)

        m = moving.unsqueeze(-1)
        self.state = torch.where(m, new_state, self.state)
        self.belief = B.Belief(
            torch.where(m, new_belief.mean, self.belief.mean),
            torch.where(m.unsqueeze(-1), new_belief.cov, self.belief.cov),
        )
        self.steps = self.steps + moving.long()
        timeout = moving & (self.steps >= spec.max_steps)
        done = stopped | timeout
        self.active = self.active & ~done
        return StepResult(reward, done, stopped)


Policy = Callable[[FireflyEnv], torch.Tensor]


def actor_policy(actor: Callable[[torch.Tensor], torch.Tensor]) -> Policy:
    """A network on the belief features as a policy."""

    def policy(env: FireflyEnv) -> torch.Tensor:
        return actor(env.features())

    return policy


@dataclass
class Rollout:
    """Outcome of one batch of episodes; trajectories only when recorded."""

    returns: torch.Tensor  # (n,) discounted subjective return
    steps: torch.Tensor  # (n,) moves made before the episode ended
    stopped: torch.Tensor  # (n,) bool
    final_state: torch.Tensor  # (n, 5) true state at the end
    start: torch.Tensor  # (n, 5)
    theta: torch.Tensor  # (n, D)
    states: torch.Tensor | None = None  # (T+1, n, 5) true states, frozen after the end
    actions: torch.Tensor | None = None  # (T+1, n, 2) executed actions (the last one: the stop)
    beliefs: list[B.Belief] | None = None  # T+1 beliefs
    final_belief: B.Belief | None = None  # the agent's belief when the episode ended

    def stop_distance(self) -> torch.Tensor:
        return self.final_state[:, :2].norm(dim=-1)

    def success(self, goal_radius: torch.Tensor) -> torch.Tensor:
        """True stop within the agent's goal radius."""
        return self.stopped & (self.stop_distance() <= goal_radius)

    def progress(self) -> torch.Tensor:
        """Distance travelled towards the target / initial distance: 1 = on target, > 1 overshoot."""
        d0 = self.start[:, :2].norm(dim=-1)
        direction = -self.start[:, :2] / d0.unsqueeze(-1)
        return ((self.final_state[:, :2] - self.start[:, :2]) * direction).sum(-1) / d0


@torch.no_grad()
def rollout(
    spec: TaskSpec,
    policy: Policy,
    theta: torch.Tensor,
    start: torch.Tensor,
    generator: torch.Generator | None = None,
    world: Dynamics | None = None,
    action_noise: float | tuple[float, float] = 0.0,
    record: bool = False,
    record_beliefs: bool = False,
) -> Rollout:
    """Run episodes to their end. theta (n, D), start (n, 5). Executed action = clip(π + noise),
    the motor noise (one std, or one per action channel) on every action, the stop included (a
    noisy stop may fail to be one).

    world: a rig φ (default: the spec's) or THETA_WORLD. record keeps states and actions per step;
    record_beliefs keeps the beliefs too.
    """
    record = record or record_beliefs
    n = start.shape[0]
    env = FireflyEnv(spec, n, start.device, generator, world, start.dtype)
    env.reset(theta=theta, start=start)
    returns = torch.zeros(n, dtype=start.dtype, device=start.device)
    discount = torch.ones_like(returns)
    stopped = torch.zeros(n, dtype=torch.bool, device=start.device)
    states, actions, beliefs = [env.state.clone()], [], [env.belief]
    noise_std = torch.as_tensor(action_noise, dtype=start.dtype, device=start.device)  # () or (2,) per channel
    noisy = bool((noise_std > 0).any())
    for _ in range(spec.max_steps + 1):
        if not bool(env.active.any()):
            break
        action = policy(env)
        if noisy:
            action = action + noise_std * torch.randn(
                action.shape, generator=generator, dtype=action.dtype, device=action.device
            )
        action = torch.where(env.active.unsqueeze(-1), action.clamp(-1.0, 1.0), 0.0)
        result = env.step(action)
        returns += discount * result.reward
        discount *= spec.gamma
        stopped |= result.stopped
        if record:
            actions.append(action)
            states.append(env.state.clone())
            if record_beliefs:
                beliefs.append(env.belief)
    out = Rollout(returns, env.steps.clone(), stopped, env.state.clone(), start, theta, final_belief=env.belief)
    if record:
        # Row t pairs s_t with a_t; the state after the last action is final_state.
        out.states = torch.stack(states[: len(actions)])
        out.actions = torch.stack(actions)
        out.beliefs = beliefs[: len(actions)] if record_beliefs else None
    return out
