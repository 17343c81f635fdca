"""TD3 trainer for the θ-conditioned firefly ensemble, on vectorised environments.

One readable file in the CleanRL manner: a dataclass of hyper-parameters, explicit seeding, a
replay buffer of normalised features, twin critics with clipped double-Q, target-policy
smoothing, delayed actor updates and a true terminal mask (stop or step limit; θ is resampled for
the next episode, so nothing is bootstrapped across episodes).

The agent learns as the paper's Algorithm 1 has it: the world it acts in moves by its own model θ
(θ's gains and process noise), so it is rational under that model and its policy does not depend
on the rig. Every executed action carries the motor noise that data carry (the stop included: a
noisy stop may fail to be one); the replay keeps the intended action, so the critic values an
intention under the noise that will execute it.

What keeps the learner out of the "stop at step 1" collapse: a behaviour-cloning warm
start on the scripted controller, a critic warm-up before the actor moves, a decaying fraction of
environments driven by a noisy scripted controller, the noise-free action executed whenever the
actor already wants to stop, and occasional random actions inside the stop disc.
The actor kept is the best one on a fixed evaluation set (mean subjective return over the prior).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from models.agent.controllers import ScriptedController
from models.agent.networks import Actor, Critic
from models.task.env import THETA_WORLD, Dynamics, FireflyEnv, actor_policy, rollout, sample_starts
from models.task.features import feature_dim
from models.task.spec import TaskSpec


@dataclass(frozen=True)
class TrainConfig:
    seed: int = 0
    device: str = "auto"  # "auto": CUDA when available, else CPU
    threads: int = 0  # torch CPU threads; 0 leaves torch's default
    n_envs: int = 512
    total_updates: int = 100_000
    updates_per_step: int = 4
    batch_size: int = 256
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    tau: float = 0.005
    gamma: float | None = None  # None: the task's discount
    policy_delay: int = 2
    replay_size: int = 1_000_000
    # The actor's width sets the cost of the inverse's likelihood (it runs on trials × particles ×
    # steps); the critic is used in training only. 128 × 128: the shipped default's members and the
    # held-out networks, so that `--config default` trains more networks of the same recipe.
    actor_hidden: tuple[int, ...] = (128, 128)
    critic_hidden: tuple[int, ...] = (256, 256)
    explore_noise: float = 0.1  # Gaussian std added to the actor's action
    target_noise: float = 0.05  # target-policy smoothing (small: the stop disc has radius 0.1)
    target_noise_clip: float = 0.1
    guide_fraction_start: float = 0.5  # fraction of new episodes driven by the scripted guide
    guide_fraction_end: float = 0.05
    guide_decay_updates: int = 60_000
    guide_noise: float = 0.1
    stop_explore_prob: float = 0.02  # per step: a random action inside the stop disc
    bc_updates: int = 3_000  # behaviour-cloning warm start of the actor on the guide
    critic_warmup_updates: int = 3_000  # critic-only updates before the actor moves
    learning_starts: int = 20  # vector steps collected before the first update
    eval_every: int = 5_000
    eval_episodes: int = 768
    checkpoint_every: int = 10_000
    max_minutes: float | None = None  # stop early (with the best actor so far) past this
    # "theta": the world moves by the agent's θ (the paper's Algorithm 1); "rig": by the spec's φ.
    world: str = "theta"
    motor_noise: float = 0.05  # std of the noise on every executed action (simulated data's default)

    def dynamics(self, spec: TaskSpec) -> Dynamics:
        """The world the agent trains in: THETA_WORLD or the spec's rig."""
        if self.world not in ("theta", "rig"):
            raise ValueError(f"unknown training world {self.world!r}; known: theta, rig")
        return THETA_WORLD if self.world == "theta" else spec.world

    def resolved_device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)


PRESETS: dict[str, TrainConfig] = {
    "default": TrainConfig(),
    "quick": TrainConfig(
        n_envs=64,
        total_updates=3_000,
        updates_per_step=2,
        batch_size=128,
        actor_hidden=(64, 64),
        critic_hidden=(64, 64),
        replay_size=100_000,
        guide_decay_updates=2_000,
        bc_updates=3_000,
        critic_warmup_updates=1_000,
        learning_starts=10,
        eval_every=500,
        eval_episodes=128,
        checkpoint_every=500,
    ),
}


def preset(name: str, **overrides) -> TrainConfig:
    try:
        return replace(PRESETS[name], **overrides)
    except KeyError:
        raise ValueError(f"unknown training preset {name!r}; known: {', '.join(PRESETS)}") from None


@dataclass
class TrainProgress:
    updates: int
    total_updates: int
    env_steps: int
    episodes: int
    mean_return: float  # recent training episodes (exploration included)
    success_rate: float  # recent training episodes
    eval_return: float | None  # last evaluation: mean return over the prior, deterministic actor
    best_eval_return: float | None
    elapsed_s: float
    eta_s: float | None


@dataclass
class TrainResult:
    actor: Actor
    critic: Critic
    config: TrainConfig
    updates: int
    env_steps: int
    episodes: int
    wall_s: float
    history: list[dict] = field(default_factory=list)  # evaluations: updates, eval_return, success


class ReplayBuffer:
    """Ring buffer of (features, action, reward, next features, done) on the training device."""

    def __init__(self, capacity: int, feat_dim: int, device: torch.device):
        self.capacity, self.size, self.pos = capacity, 0, 0
        self.obs = torch.zeros((capacity, feat_dim), device=device)
        self.next_obs = torch.zeros((capacity, feat_dim), device=device)
        self.action = torch.zeros((capacity, 2), device=device)
        self.reward = torch.zeros(capacity, device=device)
        self.done = torch.zeros(capacity, device=device)

    def add(self, obs, action, reward, next_obs, done) -> None:
        n = obs.shape[0]
        idx = (torch.arange(n, device=obs.device) + self.pos) % self.capacity
        self.obs[idx], self.action[idx], self.reward[idx] = obs, action, reward
        self.next_obs[idx], self.done[idx] = next_obs, done.float()
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int, generator: torch.Generator):
        idx = torch.randint(0, self.size, (batch,), generator=generator, device=self.obs.device)
        return self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.done[idx]


def _random_guides(n: int, gen: torch.Generator, device) -> ScriptedController:
    """Noisy scripted drivers: random speed, random stop distance, random turn gain per episode."""
    u = torch.rand((n, 3), generator=gen, device=device)
    return ScriptedController(speed=0.4 + 0.6 * u[:, 0], stop_distance=0.4 * u[:, 1], turn_gain=0.5 + 0.5 * u[:, 2])


class EvalSet:
    """Fixed starts, θ draws from the prior and noise for model selection, in the training world."""

    def __init__(
        self, spec: TaskSpec, n: int, seed: int, device, world: Dynamics | None = None, motor_noise: float = 0.0
    ):
        gen = torch.Generator(device=device).manual_seed(seed + 7919)
        self.spec, self.seed, self.device = spec, seed, device
        self.world, self.motor_noise = world, motor_noise
        self.start = sample_starts(spec, n, gen, device=device)
        self.theta = spec.sample_theta((n,), gen, device=device)

    def evaluate(self, actor: Actor) -> tuple[float, float]:
        gen = torch.Generator(device=self.device).manual_seed(self.seed + 104729)
        out = rollout(
            self.spec, actor_policy(actor), self.theta, self.start, gen, world=self.world, action_noise=self.motor_noise
        )
        radius = self.theta[:, self.spec.index("goal_radius")]
        return float(out.returns.mean()), float(out.success(radius).float().mean())


def _behaviour_clone(actor: Actor, spec: TaskSpec, cfg: TrainConfig, gen: torch.Generator, device) -> None:
    """Warm start by DAgger: regress the actor on a plain scripted controller, over the states
    visited first by noisy scripted drivers and then by the actor itself (so it learns to recover
    from its own mistakes, stops included)."""
    guide = ScriptedController(speed=1.0, stop_distance=0.1, turn_gain=1.0)
    n = min(cfg.n_envs * 2, 2048)
    world = cfg.dynamics(spec)
    label_env = FireflyEnv(spec, n, device, world=world)
    xs, ys = [], []
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    rounds = 3
    for round_ in range(rounds):
        theta = spec.sample_theta((n,), gen, device=device)
        start = sample_starts(spec, n, gen, device=device)
        driver = _random_guides(n, gen, device) if round_ == 0 else actor_policy(actor)
        out = rollout(
            spec, driver, theta, start, gen, world=world, action_noise=max(0.1, cfg.motor_noise), record_beliefs=True
        )
        for t, b in enumerate(out.beliefs):
            alive = out.steps >= t  # rows at or before each episode's end
            label_env.belief, label_env.theta = b, theta
            label_env.steps = torch.full((n,), t, dtype=torch.long, device=device)
            xs.append(label_env.features()[alive])
            ys.append(guide(label_env)[alive])
        x, y = torch.cat(xs), torch.cat(ys)
        stop = y.norm(dim=-1) <= spec.stop_threshold
        for _ in range(cfg.bc_updates // rounds):
            idx = torch.randint(0, x.shape[0], (min(1024, x.shape[0]),), generator=gen, device=device)
            # Stopping is a decision: a classification loss on the gate makes it crisp; the move
            # head is regressed where the guide moves.
            move, gate_logit = actor.parts(x[idx])
            moving = (~stop[idx]).float()
            gate_loss = torch.nn.functional.binary_cross_entropy_with_logits(gate_logit, moving)
            move_loss = (((move - y[idx]) ** 2).sum(-1) * moving).sum() / moving.sum().clamp_min(1.0)
            loss = gate_loss + move_loss
            opt.zero_grad()
            loss.backward()
            opt.step()


def executed_action(intended: torch.Tensor, motor_noise: float, gen: torch.Generator) -> torch.Tensor:
    """What the world executes of an intended action (n, 2): clip(a + N(0, motor_noise²)) on every
    action, the stop included, as simulated data carry it. The replay keeps the intended one."""
    if motor_noise <= 0:
        return intended
    noise = motor_noise * torch.randn(intended.shape, generator=gen, device=intended.device, dtype=intended.dtype)
    return (intended + noise).clamp(-1.0, 1.0)


def td3_target(
    reward: torch.Tensor, done: torch.Tensor, q1_next: torch.Tensor, q2_next: torch.Tensor, gamma: float
) -> torch.Tensor:
    """Clipped double-Q target; a terminal (stop or step limit) bootstraps nothing: the next
    episode has another θ and another start."""
    return reward + gamma * (1.0 - done) * torch.min(q1_next, q2_next)


# -- checkpoints -------------------------------------------------------------------------------


def _flatten_optimizer(prefix: str, opt: torch.optim.Optimizer) -> dict[str, torch.Tensor]:
    out = {}
    for idx, state in opt.state_dict()["state"].items():
        for key, value in state.items():
            out[f"{prefix}.{idx}.{key}"] = torch.as_tensor(value).clone()
    return out


def _restore_optimizer(prefix: str, opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for name, value in tensors.items():
        if name.startswith(prefix + "."):
            _, idx, key = name.split(".", 2)
            state.setdefault(int(idx), {})[key] = value
    sd["state"] = state
    opt.load_state_dict(sd)


def save_checkpoint(
    path: Path,
    nets: dict[str, torch.nn.Module],
    opts: dict[str, torch.optim.Optimizer],
    counters: dict,
    gen: torch.Generator,
) -> None:
    """Weights, optimiser moments and RNG state as safetensors with the counters in its metadata:
    one file renamed into place, so a kill at any moment leaves the previous or the new checkpoint."""
    path.mkdir(parents=True, exist_ok=True)
    tensors = {
        f"{name}.{k}": v.detach().clone().contiguous()
        for name, net in nets.items()
        for k, v in net.state_dict().items()
    }
    for name, opt in opts.items():
        tensors.update(_flatten_optimizer(f"opt_{name}", opt))
    tensors["rng_state"] = gen.get_state().clone()
    tmp = path / "checkpoint.safetensors.tmp"
    save_file({k: v.cpu() for k, v in tensors.items()}, str(tmp), metadata={"counters": json.dumps(counters)})
    tmp.replace(path / "checkpoint.safetensors")


def checkpoint_counters(path: Path) -> dict | None:
    """The counters (updates, env steps, …) of the checkpoint in path, None when there is none."""
    weights = Path(path) / "checkpoint.safetensors"
    if not weights.is_file():
        return None
    with safe_open(str(weights), framework="pt") as f:
        return json.loads(f.metadata()["counters"])


def load_checkpoint(
    path: Path, nets: dict[str, torch.nn.Module], opts: dict[str, torch.optim.Optimizer], gen: torch.Generator, device
) -> dict | None:
    counters = checkpoint_counters(path)
    if counters is None:
        return None
    tensors = load_file(str(path / "checkpoint.safetensors"), device=str(device))
    for name, net in nets.items():
        net.load_state_dict({k[len(name) + 1 :]: v for k, v in tensors.items() if k.startswith(name + ".")})
    for name, opt in opts.items():
        _restore_optimizer(f"opt_{name}", opt, tensors)
    gen.set_state(tensors["rng_state"].cpu())
    return counters


# -- training ----------------------------------------------------------------------------------


def train(
    spec: TaskSpec,
    cfg: TrainConfig,
    checkpoint_dir: Path | None = None,
    callback: Callable[[TrainProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    init_actor: dict[str, torch.Tensor] | None = None,
) -> TrainResult:
    """Train an actor/critic pair over the whole prior box. Resumes from checkpoint_dir if present.

    `init_actor` (a state dict of an Actor with cfg.actor_hidden) fine-tunes an existing actor: it
    replaces the behaviour-cloning warm start, and the critic, which bundles do not keep, learns
    from scratch during the critic warm-up before the actor moves. A checkpoint wins over it.
    """
    device = cfg.resolved_device()
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator(device=device).manual_seed(cfg.seed)
    gamma = spec.gamma if cfg.gamma is None else cfg.gamma
    fdim = feature_dim(spec)

    actor, actor_target, best_actor = (Actor(fdim, cfg.actor_hidden).to(device) for _ in range(3))
    critic, critic_target = (Critic(fdim, cfg.critic_hidden).to(device) for _ in range(2))
    actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
    nets = {
        "actor": actor,
        "critic": critic,
        "actor_target": actor_target,
        "critic_target": critic_target,
        "best_actor": best_actor,
    }
    opts = {"actor": actor_opt, "critic": critic_opt}

    t_start = time.monotonic()  # the warm start counts as training time
    counters = {"updates": 0, "env_steps": 0, "episodes": 0, "best_eval_return": None, "history": [], "wall_s": 0.0}
    resumed = load_checkpoint(checkpoint_dir, nets, opts, gen, device) if checkpoint_dir else None
    if resumed is not None:
        counters = resumed
        t_start -= counters["wall_s"]
    else:
        if init_actor is not None:
            actor.load_state_dict(init_actor)
        else:
            _behaviour_clone(actor, spec, cfg, gen, device)
        actor_target.load_state_dict(actor.state_dict())
        critic_target.load_state_dict(critic.state_dict())
        best_actor.load_state_dict(actor.state_dict())

    world = cfg.dynamics(spec)
    eval_set = EvalSet(spec, cfg.eval_episodes, cfg.seed, device, world, cfg.motor_noise)
    replay = ReplayBuffer(cfg.replay_size, fdim, device)
    env = FireflyEnv(spec, cfg.n_envs, device, gen, world=world)
    env.reset()
    guided = torch.zeros(cfg.n_envs, dtype=torch.bool, device=device)
    guides = _random_guides(cfg.n_envs, gen, device)
    ep_return = torch.zeros(cfg.n_envs, device=device)
    ep_discount = torch.ones(cfg.n_envs, device=device)
    recent_returns: list[float] = []
    recent_success: list[float] = []
    radius_idx = spec.index("goal_radius")
    online_params = list(actor.parameters()) + list(critic.parameters())
    target_params = list(actor_target.parameters()) + list(critic_target.parameters())
    vector_steps = 0
    last_eval = None

    def guide_fraction() -> float:
        frac = min(1.0, counters["updates"] / max(1, cfg.guide_decay_updates))
        return cfg.guide_fraction_start + frac * (cfg.guide_fraction_end - cfg.guide_fraction_start)

    def evaluate_and_keep_best() -> None:
        nonlocal last_eval
        ret, succ = eval_set.evaluate(actor)
        last_eval = ret
        counters["history"].append({"updates": counters["updates"], "eval_return": ret, "eval_success": succ})
        if counters["best_eval_return"] is None or ret > counters["best_eval_return"]:
            counters["best_eval_return"] = ret
            best_actor.load_state_dict(actor.state_dict())

    def td3_update(step_actor: bool) -> None:
        obs, act, rew, next_obs, done = replay.sample(cfg.batch_size, gen)
        with torch.no_grad():
            smooth = (cfg.target_noise * torch.randn(act.shape, generator=gen, device=device)).clamp(
                -cfg.target_noise_clip, cfg.target_noise_clip
            )
            next_act = (actor_target(next_obs) + smooth).clamp(-1.0, 1.0)
            y = td3_target(rew, done, *critic_target(next_obs, next_act), gamma=gamma)
        q1, q2 = critic(obs, act)
        critic_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        if step_actor:
            actor_loss = -critic.q1_only(obs, actor(obs)).mean()
            actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            actor_opt.step()
        if step_actor or counters["updates"] < cfg.critic_warmup_updates:
            with torch.no_grad():
                torch._foreach_lerp_(target_params, online_params, cfg.tau)

    if resumed is None:
        evaluate_and_keep_best()  # the warm-started actor is the first candidate
    while counters["updates"] < cfg.total_updates:
        if should_stop is not None and should_stop():
            break
        if cfg.max_minutes is not None and time.monotonic() - t_start > 60 * cfg.max_minutes:
            break
        # -- act in the environments --
        obs = env.features()
        with torch.no_grad():
            a_actor = actor(obs)
        wants_stop = a_actor.norm(dim=-1) <= spec.stop_threshold
        noise = cfg.explore_noise * torch.randn(a_actor.shape, generator=gen, device=device)
        action = torch.where(wants_stop.unsqueeze(-1), a_actor, a_actor + noise)
        # A random action inside the stop disc now and then, so stopping is explored everywhere.
        in_disc = torch.rand(cfg.n_envs, generator=gen, device=device) < cfg.stop_explore_prob
        r = spec.stop_threshold * torch.sqrt(torch.rand(cfg.n_envs, generator=gen, device=device))
        phi = 2 * math.pi * torch.rand(cfg.n_envs, generator=gen, device=device)
        action = torch.where(in_disc.unsqueeze(-1), torch.stack((r * phi.cos(), r * phi.sin()), -1), action)
        if bool(guided.any()):
            g_action = guides(env)
            g_stop = g_action.norm(dim=-1) <= spec.stop_threshold
            g_noise = cfg.guide_noise * torch.randn(g_action.shape, generator=gen, device=device)
            g_action = torch.where(g_stop.unsqueeze(-1), g_action, g_action + g_noise)
            action = torch.where(guided.unsqueeze(-1), g_action, action)
        action = action.clamp(-1.0, 1.0)
        result = env.step(executed_action(action, cfg.motor_noise, gen))
        next_obs = env.features()
        replay.add(obs, action, result.reward, next_obs, result.done)
        counters["env_steps"] += cfg.n_envs
        vector_steps += 1

        ep_return += ep_discount * result.reward
        ep_discount *= gamma
        done = result.done
        if bool(done.any()):
            success = result.stopped & (env.state[:, :2].norm(dim=-1) <= env.theta[:, radius_idx])
            recent_returns.extend(ep_return[done & ~guided].tolist())
            recent_success.extend(success[done & ~guided].float().tolist())
            del recent_returns[:-2000], recent_success[:-2000]
            counters["episodes"] += int(done.sum())
            env.reset(done)
            ep_return[done], ep_discount[done] = 0.0, 1.0
            new_guided = torch.rand(cfg.n_envs, generator=gen, device=device) < guide_fraction()
            guided = torch.where(done, new_guided, guided)
            fresh = _random_guides(cfg.n_envs, gen, device)
            guides = ScriptedController(
                speed=torch.where(done, fresh.speed, guides.speed),
                stop_distance=torch.where(done, fresh.stop_distance, guides.stop_distance),
                turn_gain=torch.where(done, fresh.turn_gain, guides.turn_gain),
            )

        # -- learn --
        if vector_steps < cfg.learning_starts:
            continue
        for _ in range(cfg.updates_per_step):
            u = counters["updates"]
            td3_update(step_actor=u >= cfg.critic_warmup_updates and u % cfg.policy_delay == 0)
            counters["updates"] = u + 1
            if counters["updates"] % cfg.eval_every == 0:
                evaluate_and_keep_best()
            if checkpoint_dir is not None and counters["updates"] % cfg.checkpoint_every == 0:
                counters["wall_s"] = time.monotonic() - t_start
                save_checkpoint(checkpoint_dir, nets, opts, counters, gen)
        if callback is not None:
            elapsed = time.monotonic() - t_start
            rate = counters["updates"] / max(elapsed, 1e-9)
            callback(
                TrainProgress(
                    updates=counters["updates"],
                    total_updates=cfg.total_updates,
                    env_steps=counters["env_steps"],
                    episodes=counters["episodes"],
                    mean_return=sum(recent_returns) / len(recent_returns) if recent_returns else float("nan"),
                    success_rate=sum(recent_success) / len(recent_success) if recent_success else float("nan"),
                    eval_return=last_eval,
                    best_eval_return=counters["best_eval_return"],
                    elapsed_s=elapsed,
                    eta_s=(cfg.total_updates - counters["updates"]) / rate if rate > 0 else None,
                )
            )

    evaluate_and_keep_best()
    counters["wall_s"] = time.monotonic() - t_start
    if checkpoint_dir is not None:
        save_checkpoint(checkpoint_dir, nets, opts, counters, gen)
    return TrainResult(
        best_actor,
        critic,
        cfg,
        counters["updates"],
        counters["env_steps"],
        counters["episodes"],
        counters["wall_s"],
        counters["history"],
    )


def config_to_dict(cfg: TrainConfig) -> dict:
    return asdict(cfg)


def config_from_dict(d: dict) -> TrainConfig:
    d = dict(d)
    d["actor_hidden"], d["critic_hidden"] = tuple(d["actor_hidden"]), tuple(d["critic_hidden"])
    return TrainConfig(**d)
