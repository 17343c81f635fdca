"""Quality checks of an ensemble (stored as metrics in its manifest).

- success rate (true stop within the agent's goal radius), stop error and mean discounted
  subjective return at the prior centre (where the believed gains equal the world's: θ = φ) and
  averaged over the prior (θ ≠ φ), in the world and with the motor noise the agent trained in;
- the same return for the best scripted reference controller on the same starts, chosen per θ
  from a grid of speeds, stop distances and turn gains: a rational ensemble matches or beats it;
- a behaviour-sensitivity table: each θ component swept over its prior with the others at the
  centre and the world fixed, through the whole agent and through the network's θ input alone,
  with the reference controllers' response to the same sweep for the direction check.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from models.agent.controllers import ScriptedController, reference_grid
from models.agent.ensemble import ActorEnsemble
from models.agent.networks import Actor
from models.task import belief as B
from models.task.env import Dynamics, FireflyEnv, Policy, Rollout, actor_policy, rollout, sample_starts
from models.task.features import belief_features
from models.task.spec import TaskSpec

BEHAVIOUR = ("stop_distance", "overshoot", "duration", "speed")
INCONSEQUENTIAL = 0.02  # relative change of the value at stake below which not reacting is rational
UNITS = {"stop_distance": "m", "overshoot": "progress / target distance", "duration": "s", "speed": "m/s"}


@dataclass(frozen=True)
class QualityTargets:
    min_success_centre: float = 0.8
    max_return_shortfall_prior: float = 0.05  # relative to the best reference


def theta_input_policy(actor: Actor, theta_input: torch.Tensor) -> Policy:
    """The actor told θ_input while its belief runs under the environment's θ."""

    def policy(env: FireflyEnv) -> torch.Tensor:
        return actor(belief_features(env.belief, env.steps, theta_input, env.spec))

    return policy


def behaviour(out: Rollout, dt: float) -> dict[str, torch.Tensor]:
    """Per-episode behaviour (n,): stop distance, overshoot, duration, mean speed while moving."""
    steps = out.steps.to(out.returns.dtype)
    rows = torch.arange(out.states.shape[0], device=steps.device).unsqueeze(-1)  # (T+1, 1)
    moving = (rows >= 1) & (rows <= out.steps)  # rows holding a velocity the agent drove with
    speed = (out.states[..., 3].abs() * moving).sum(0) / moving.sum(0).clamp_min(1)
    return {"stop_distance": out.stop_distance(), "overshoot": out.progress(), "duration": steps * dt, "speed": speed}


def value_at_target(out: Rollout, spec: TaskSpec) -> torch.Tensor:
    """(n,) the stop reward the agent could expect at the end if it stood exactly where it believes
    the target is: peak · sqrt(det R / det(P + R)). It measures what the agent's uncertainty costs
    it, i.e. how much a rational agent has at stake when a component changes that uncertainty."""
    b = out.final_belief
    centred = B.Belief(torch.zeros_like(b.mean), b.cov)
    return B.stop_reward(centred, out.theta[:, spec.index("goal_radius")], spec.reward_peak)


def _tile_controllers(grid: list[ScriptedController], n: int, device) -> ScriptedController:
    def col(attr):
        return torch.tensor([getattr(c, attr) for c in grid], device=device).repeat_interleave(n)

    return ScriptedController(speed=col("speed"), stop_distance=col("stop_distance"), turn_gain=col("turn_gain"))


def best_reference(
    spec: TaskSpec,
    theta: torch.Tensor,
    start: torch.Tensor,
    group: torch.Tensor,
    seed: int,
    record: bool = False,
    world: Dynamics | None = None,
    motor_noise: float = 0.0,
) -> tuple[Rollout, torch.Tensor]:
    """Rollout of the best grid controller per θ group, on the given starts.

    theta (n, D), start (n, 5), group (n,) integer ids of episodes that share θ. All grid
    controllers run as one batch; the best per group is the one with the highest mean return.
    Returns the rollout restricted to those controllers (n episodes) and the grid index per group.
    world and motor_noise as in `rollout`.
    """
    grid = reference_grid()
    G, n = len(grid), start.shape[0]
    gen = torch.Generator(device=start.device).manual_seed(seed)
    out = rollout(
        spec,
        _tile_controllers(grid, n, start.device),
        theta.repeat(G, 1),
        start.repeat(G, 1),
        gen,
        record=record,
        world=world,
        action_noise=motor_noise,
    )
    returns = out.returns.view(G, n)
    n_groups = int(group.max()) + 1
    sums = torch.zeros((G, n_groups), dtype=returns.dtype, device=returns.device)
    sums.index_add_(1, group, returns)
    best = sums.argmax(0)  # (n_groups,)
    pick = best[group] * n + torch.arange(n, device=start.device)  # flat index into the G·n batch
    sel = Rollout(
        out.returns[pick],
        out.steps[pick],
        out.stopped[pick],
        out.final_state[pick],
        start,
        theta,
        out.states[:, pick] if record else None,
        out.actions[:, pick] if record else None,
    )
    return sel, best


def _summary(out: Rollout, spec: TaskSpec) -> dict:
    radius = out.theta[:, spec.index("goal_radius")]
    return {
        "success_rate": float(out.success(radius).float().mean()),
        "stop_rate": float(out.stopped.float().mean()),
        "stop_error_m": float(out.stop_distance().mean()),
        "mean_return": float(out.returns.mean()),
        "mean_steps": float(out.steps.float().mean()),
    }


def _config(c: ScriptedController) -> dict:
    return {"speed": c.speed, "stop_distance": c.stop_distance, "turn_gain": c.turn_gain}


@torch.no_grad()
def performance(
    spec: TaskSpec,
    actor: Actor | ActorEnsemble,
    seed: int = 0,
    n_centre: int = 1024,
    n_thetas: int = 128,
    starts_per_theta: int = 16,
    world: Dynamics | None = None,
    motor_noise: float = 0.0,
) -> dict:
    """Ensemble vs best scripted reference at the prior centre (θ = φ) and over the prior, both in
    `world` with `motor_noise` (the conditions the agent is to be rational in)."""
    device = next(actor.parameters()).device
    gen = torch.Generator(device=device).manual_seed(seed)
    grid = reference_grid()
    result = {}
    cases = {
        "centre": (
            spec.theta_at_world().to(device).expand(n_centre, -1).clone(),
            torch.zeros(n_centre, dtype=torch.long, device=device),
        ),
        "prior": (
            spec.sample_theta((n_thetas,), gen, device=device).repeat_interleave(starts_per_theta, 0),
            torch.arange(n_thetas, device=device).repeat_interleave(starts_per_theta),
        ),
    }
    for name, (theta, group) in cases.items():
        start = sample_starts(spec, theta.shape[0], gen, device=device)
        ens = rollout(
            spec,
            actor_policy(actor),
            theta,
            start,
            torch.Generator(device=device).manual_seed(seed + 1),
            world=world,
            action_noise=motor_noise,
        )
        ref, best = best_reference(spec, theta, start, group, seed + 2, world=world, motor_noise=motor_noise)
        entry = {"ensemble": _summary(ens, spec), "reference": _summary(ref, spec)}
        if name == "centre":
            entry["theta"] = spec.theta_dict(theta[0].cpu())
            entry["reference"]["controller"] = _config(grid[int(best[0])])
        else:
            entry["n_thetas"], entry["starts_per_theta"] = n_thetas, starts_per_theta
        r_e, r_r = entry["ensemble"]["mean_return"], entry["reference"]["mean_return"]
        entry["return_ratio"] = r_e / r_r if r_r > 0 else float("nan")
        result[name] = entry
    return result


def _linspace_prior(c, k: int) -> list[float]:
    if c.log:
        return [math.exp(math.log(c.low) + (math.log(c.high) - math.log(c.low)) * i / (k - 1)) for i in range(k)]
    return [c.low + (c.high - c.low) * i / (k - 1) for i in range(k)]


@torch.no_grad()
def sensitivity(
    spec: TaskSpec, actor: Actor | ActorEnsemble, seed: int = 0, points: int = 5, n_starts: int = 256
) -> dict:
    """Behaviour as each θ component sweeps its prior (others at the centre, world fixed).

    Per component: the sweep values; mean behaviour of the ensemble, of the ensemble with only its
    θ input swept, and of the best reference controller per point; the paired effect end-to-end
    (last point − first) with its z-score over the common starts; whether the ensemble's and the
    reference's directions agree where the reference responds visibly.
    """
    device = next(actor.parameters()).device
    gen = torch.Generator(device=device).manual_seed(seed + 11)
    start = sample_starts(spec, n_starts, gen, device=device)
    centre = spec.theta_centre().to(device)
    dt = spec.world.dt
    table = {}
    for k, comp in enumerate(spec.theta):
        values = _linspace_prior(comp, points)
        theta = centre.repeat(points * n_starts, 1)
        theta[:, k] = torch.tensor(values, device=device).repeat_interleave(n_starts)
        starts = start.repeat(points, 1)
        roll_gen = torch.Generator(device=device).manual_seed(seed + 13)
        full_out = rollout(spec, actor_policy(actor), theta, starts, roll_gen, record=True)
        full = behaviour(full_out, dt)
        stake = value_at_target(full_out, spec).view(points, n_starts).mean(1)
        roll_gen = torch.Generator(device=device).manual_seed(seed + 13)
        only = behaviour(
            rollout(
                spec,
                theta_input_policy(actor, theta),
                centre.repeat(points * n_starts, 1),
                starts,
                roll_gen,
                record=True,
            ),
            dt,
        )
        group = torch.arange(points, device=device).repeat_interleave(n_starts)
        ref_out, _ = best_reference(spec, theta, starts, group, seed + 17, record=True)
        ref = behaviour(ref_out, dt)
        entry = {"values": values, "unit": comp.unit}
        for label, stats in (("ensemble", full), ("theta_input_only", only), ("reference", ref)):
            entry[label] = {m: stats[m].view(points, n_starts).mean(1).tolist() for m in BEHAVIOUR}
            entry[label + "_effect"] = {m: _paired_effect(stats[m].view(points, n_starts)) for m in BEHAVIOUR}
        visible = {m: abs(entry["ensemble_effect"][m]["z"]) >= 3.0 for m in BEHAVIOUR}
        entry["visible"] = any(visible.values())
        entry["visible_in"] = [m for m, v in visible.items() if v]
        # A component that barely changes what the agent can expect to earn gives a rational
        # agent no reason to act differently: report how much is at stake.
        entry["value_at_target"] = stake.tolist()
        entry["value_at_target_relative_change"] = float((stake[-1] - stake[0]) / stake.mean())
        entry["inconsequential"] = (
            not entry["visible"] and abs(entry["value_at_target_relative_change"]) < INCONSEQUENTIAL
        )
        agree = {}
        for m in BEHAVIOUR:
            ref_eff = entry["reference_effect"][m]
            if abs(ref_eff["z"]) >= 3.0:
                agree[m] = math.copysign(1, ref_eff["delta"]) == math.copysign(1, entry["ensemble_effect"][m]["delta"])
        entry["direction_agrees_with_reference"] = agree
        table[comp.name] = entry
    return table


def _paired_effect(x: torch.Tensor) -> dict:
    """x (points, n) over common starts: mean(last − first) and its z-score."""
    diff = x[-1] - x[0]
    se = diff.std() / math.sqrt(diff.numel())
    delta = float(diff.mean())
    return {"delta": delta, "z": delta / float(se) if float(se) > 0 else (0.0 if delta == 0 else math.inf)}


def quality_checks(
    spec: TaskSpec,
    actor: Actor,
    seed: int = 0,
    quick: bool = False,
    targets: QualityTargets = QualityTargets(),
    world: Dynamics | None = None,
    motor_noise: float = 0.0,
) -> dict:
    """Performance against the references (in the training world, with its motor noise), the
    behaviour-sensitivity table (in the rig, noise-free) and pass/fail flags against the targets."""
    if quick:
        perf = performance(
            spec, actor, seed, n_centre=128, n_thetas=16, starts_per_theta=8, world=world, motor_noise=motor_noise
        )
        sens = sensitivity(spec, actor, seed, points=3, n_starts=32)
    else:
        perf = performance(spec, actor, seed, world=world, motor_noise=motor_noise)
        sens = sensitivity(spec, actor, seed)
    c, p = perf["centre"], perf["prior"]
    checks = {
        "success_centre": c["ensemble"]["success_rate"] >= targets.min_success_centre,
        "return_centre_vs_reference": c["ensemble"]["mean_return"] >= c["reference"]["mean_return"],
        "return_prior_vs_reference": p["ensemble"]["mean_return"]
        >= (1 - targets.max_return_shortfall_prior) * p["reference"]["mean_return"],
        "every_component_visible": all(e["visible"] for e in sens.values()),
    }
    return {
        "performance": perf,
        "sensitivity": sens,
        "checks": checks,
        "passed": all(checks.values()),
        "targets": {
            "min_success_centre": targets.min_success_centre,
            "max_return_shortfall_prior": targets.max_return_shortfall_prior,
        },
    }


@torch.no_grad()
def agreement(
    spec: TaskSpec,
    ensemble: ActorEnsemble,
    seed: int = 0,
    n: int = 512,
    world: Dynamics | None = None,
    motor_noise: float = 0.0,
) -> dict:
    """How far the members' actions lie apart where the ensemble's mean policy goes: at every step
    of n episodes over the prior, each channel's members' standard deviation (median and 90th
    percentile), and the share of steps where it exceeds twice the motor noise (there a recorded
    action tells little about θ; see docs/design/ensemble-likelihood.md)."""
    device = next(ensemble.parameters()).device
    gen = torch.Generator(device=device).manual_seed(seed + 23)
    theta = spec.sample_theta((n,), gen, device=device)
    out = rollout(
        spec,
        actor_policy(ensemble),
        theta,
        sample_starts(spec, n, gen, device=device),
        gen,
        world=world,
        action_noise=motor_noise,
        record_beliefs=True,
    )
    sds = []
    for t, b in enumerate(out.beliefs):
        alive = out.steps >= t
        if not bool(alive.any()):
            break
        steps = torch.full((n,), t, dtype=torch.long, device=device)
        sds.append(ensemble.members_forward(belief_features(b, steps, theta, spec)).std(0, correction=1)[alive])
    sd = torch.cat(sds)  # (steps, 2)
    out_stats = {}
    for j, channel in enumerate(("action_v", "action_w")):
        col = sd[:, j]
        entry = {"median_sd": float(col.median()), "p90_sd": float(torch.quantile(col, 0.9))}
        if motor_noise > 0:
            entry["share_above_twice_motor_noise"] = float((col > 2 * motor_noise).float().mean())
        out_stats[channel] = entry
    return {"members": ensemble.size, "steps": int(sd.shape[0]), "motor_noise": motor_noise, **out_stats}


def ensemble_checks(
    spec: TaskSpec,
    ensemble: ActorEnsemble,
    member_metrics: list[dict],
    seed: int = 0,
    quick: bool = False,
    targets: QualityTargets = QualityTargets(),
    world: Dynamics | None = None,
    motor_noise: float = 0.0,
) -> dict:
    """The set's checks. Each member must reach the target success and match or beat the references
    on return (its own checks of those); the members' mean action, as a policy, must do the same and
    show every θ component in its behaviour (a single member may miss a component's z ≥ 3 by
    chance of its seed, as a weak one can; the mean is what the inverse reads). With how far the
    members disagree (agreement)."""
    sizes = dict(n_centre=128, n_thetas=16, starts_per_theta=8) if quick else {}
    perf = performance(spec, ensemble, seed, world=world, motor_noise=motor_noise, **sizes)
    sens = sensitivity(spec, ensemble, seed, points=3, n_starts=32) if quick else sensitivity(spec, ensemble, seed)
    c, p = perf["centre"], perf["prior"]
    performing = ("success_centre", "return_centre_vs_reference", "return_prior_vs_reference")
    checks = {
        "every_member_performs": all(
            all(m.get("checks", {}).get(k, False) for k in performing) for m in member_metrics
        ),
        "mean_policy_success_centre": c["ensemble"]["success_rate"] >= targets.min_success_centre,
        "mean_policy_return_centre_vs_reference": c["ensemble"]["mean_return"] >= c["reference"]["mean_return"],
        "mean_policy_return_prior_vs_reference": p["ensemble"]["mean_return"]
        >= (1 - targets.max_return_shortfall_prior) * p["reference"]["mean_return"],
        "every_component_visible": all(e["visible"] for e in sens.values()),
    }
    return {
        "performance": perf,
        "sensitivity": sens,
        "agreement": agreement(spec, ensemble, seed, 128 if quick else 512, world, motor_noise),
        "checks": checks,
        "passed": all(checks.values()),
        "members_passed": [bool(m.get("passed")) for m in member_metrics],
        "targets": {
            "min_success_centre": targets.min_success_centre,
            "max_return_shortfall_prior": targets.max_return_shortfall_prior,
        },
    }
