"""The report's sections about behaviour: example trials (recorded and believed paths, actions)
and the posterior predictive check (trials simulated from θ̂ against the data)."""

from __future__ import annotations

import math

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Ellipse

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference import simulate_like
from models.inference.particle_filter import particle_filter
from models.inference.policy import PolicyModel
from models.report.common import (
    DATA_COLOUR,
    EXAMPLE_PARTICLES,
    MODEL_COLOUR,
    PPC_MAX_REPLICATES,
    PPC_MIN_SIMULATED,
    FitView,
    ecdf,
    json_safe,
    ks_2samp,
    png,
    summary,
)
from models.task import belief as B
from models.task.features import belief_features
from models.task.spec import TaskSpec


def pick_examples(trials: Trials, k: int) -> list[int]:
    """k trials spread over the range of durations (deterministic)."""
    order = torch.argsort(trials.lengths, stable=True).tolist()
    if k >= trials.n:
        return sorted(order)
    pos = np.linspace(0, trials.n - 1, k + 2)[1:-1].round().astype(int)
    return sorted({order[p] for p in pos})


@torch.no_grad()
def examples_data(
    ensemble: Ensemble, trials: Trials, fit: FitView, k: int, generator: torch.Generator, dt: float | None = None
) -> dict:
    """The EKF under θ̂ along the posterior-mean observations of the particle filter, and the actor's
    mean action at each belief, for k example trials."""
    spec = ensemble.spec
    dt = spec.world.dt if dt is None else dt
    index = pick_examples(trials, k)
    sub = trials.subset(index).trimmed()
    model = PolicyModel(spec, ensemble.actor, dt)
    theta = fit.theta_vector(spec).to(sub.states.dtype)
    pf = particle_filter(model, sub, theta, torch.tensor(fit.sigma_a), EXAMPLE_PARTICLES, generator, fit.proposal)
    obs = pf.obs.mean(1)  # (k, T+1, 2)
    theta_k = theta.expand(sub.n, -1)
    params = B.AgentParams.from_theta(spec, theta_k)
    belief = B.initial_belief(sub.states[:, 0], spec)
    means, covs, acts = [], [], []
    for t in range(sub.states.shape[1]):
        if t > 0:
            belief = B.update(B.predict(belief, sub.actions[:, t - 1], params, dt), obs[:, t], params)
        steps = torch.full((sub.n,), t)
        acts.append(ensemble.actor(belief_features(belief, steps, theta_k, spec)))
        means.append(belief.mean)
        covs.append(belief.cov)
    mean, cov, act = torch.stack(means, 1), torch.stack(covs, 1), torch.stack(acts, 1)
    out = []
    for r, i in enumerate(index):
        K = int(sub.mask[r].sum())
        out.append(
            {
                "trial": sub.ids[r],
                "index": i,
                "t": (np.arange(K) * dt),
                "recorded": {"x": sub.states[r, :K, 0], "y": sub.states[r, :K, 1]},
                "believed": {
                    "x": mean[r, :K, 0],
                    "y": mean[r, :K, 1],
                    "var_x": cov[r, :K, 0, 0],
                    "var_y": cov[r, :K, 1, 1],
                    "cov_xy": cov[r, :K, 0, 1],
                },
                "actions": {
                    "recorded_v": sub.actions[r, :K, 0],
                    "recorded_w": sub.actions[r, :K, 1],
                    "predicted_v": act[r, :K, 0],
                    "predicted_w": act[r, :K, 1],
                },
                "log_likelihood": pf.log_marginal[r],
            }
        )
    return {
        "frame": "target at the origin (m)",
        "observations": f"posterior mean of {EXAMPLE_PARTICLES} particle-filter draws under θ̂",
        "ellipses": "1 σ of the believed position",
        "sigma_a": fit.sigma_a,
        "goal_radius": fit.theta.get("goal_radius"),
        "trials": json_safe(out),
    }


def _ellipse(x, y, vx, vy, cxy, **kw) -> Ellipse:
    evals, evecs = np.linalg.eigh(np.array([[vx, cxy], [cxy, vy]]))
    evals = np.clip(evals, 0, None)
    angle = math.degrees(math.atan2(evecs[1, 1], evecs[0, 1]))
    return Ellipse((x, y), 2 * math.sqrt(evals[1]), 2 * math.sqrt(evals[0]), angle=angle, **kw)


def examples_figure(d: dict) -> bytes:
    rows = d["trials"]
    fig = Figure(figsize=(14, 3.6 * max(1, len(rows)) + 0.4), layout="constrained")
    axes = fig.subplots(max(1, len(rows)), 3, squeeze=False, width_ratios=[1.1, 1, 1])
    s = d["sigma_a"]
    for (ax_p, ax_v, ax_w), e in zip(axes, rows):
        rec, bel, act = e["recorded"], e["believed"], e["actions"]
        if d.get("goal_radius"):
            ax_p.add_patch(Circle((0, 0), d["goal_radius"], fill=False, ls="--", ec="0.4", label="goal radius θ̂"))
        every = max(1, len(bel["x"]) // 8)
        for t in range(0, len(bel["x"]), every):
            ax_p.add_patch(
                _ellipse(
                    bel["x"][t],
                    bel["y"][t],
                    bel["var_x"][t],
                    bel["var_y"][t],
                    bel["cov_xy"][t],
                    fc=MODEL_COLOUR,
                    alpha=0.25,
                    ec=MODEL_COLOUR,
                    lw=0.8,
                )
            )
        ax_p.plot(rec["x"], rec["y"], "-", color=DATA_COLOUR, lw=2, label="recorded path")
        ax_p.plot(bel["x"], bel["y"], "--", color=MODEL_COLOUR, lw=1.5, label="believed path (1 σ ellipses)")
        ax_p.plot([rec["x"][0]], [rec["y"][0]], "o", color=DATA_COLOUR, label="start")
        ax_p.plot([0], [0], "*", color="#e7298a", ms=14, mec="k", label="target")
        ax_p.set_aspect("equal", adjustable="datalim")
        ax_p.set_xlabel("x relative to target (m)")
        ax_p.set_ylabel("y relative to target (m)")
        final_sd = math.sqrt(max(0.0, bel["var_x"][-1] + bel["var_y"][-1]))
        ax_p.set_title(f"trial {e['trial']}: path (believed position σ at the stop: {final_sd:.2g} m)", fontsize=10)
        for ax, comp, name in ((ax_v, "v", "forward"), (ax_w, "w", "angular")):
            t, pred = np.asarray(e["t"]), np.asarray(act[f"predicted_{comp}"])
            ax.fill_between(t, pred - s, pred + s, color=MODEL_COLOUR, alpha=0.2, lw=0, label="actor ± σ_a")
            ax.plot(t, pred, "-", color=MODEL_COLOUR, lw=1.5, label="actor mean under θ̂")
            ax.plot(t, act[f"recorded_{comp}"], "o-", color=DATA_COLOUR, ms=3, lw=0.8, label="recorded")
            ax.set_ylim(-1.08, 1.08)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"a_{comp} (joystick, ±1)")
            ax.set_title(f"trial {e['trial']}: {name} action", fontsize=10)
    axes[0][0].legend(fontsize=7, loc="best")
    axes[0][1].legend(fontsize=7, loc="lower left")
    fig.suptitle(
        "Example trials: recorded and believed paths, actions against the actor under θ̂", fontsize=12, x=0.01, ha="left"
    )
    return png(fig)


def trial_behaviour(trials: Trials, spec: TaskSpec, dt: float) -> dict[str, np.ndarray]:
    """Per trial: stop position (target-aligned: radial > 0 is past the target, lateral > 0 to the
    left of the start→target line), distance, duration (time of the last row), mean |v| while moving,
    and whether it ended with a stop action."""
    n = trials.n
    last = trials.lengths - 1
    rows = torch.arange(n)
    end = trials.states[rows, last, :2].double()
    start = trials.states[:, 0, :2].double()
    u = -start / start.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    moving = trials.mask.clone()
    moving[:, 0] = False
    speed = (trials.states[..., 3].abs() * moving).sum(1) / moving.sum(1).clamp_min(1)
    return {
        "radial": (end * u).sum(-1).numpy(),
        "lateral": (u[:, 0] * end[:, 1] - u[:, 1] * end[:, 0]).numpy(),
        "stop_distance": end.norm(dim=-1).numpy(),
        "duration": (last.double() * dt).numpy(),
        "speed": speed.double().numpy(),
        "stopped": (trials.actions[rows, last].norm(dim=-1) <= spec.stop_threshold).numpy(),
    }


PPC_METRICS = {
    "stop_distance": "stop distance from target (m)",
    "radial": "radial stop error (m, + = past)",
    "duration": "trial duration (s)",
    "speed": "mean speed while moving (m/s)",
}


def ppc_data(
    ensemble: Ensemble, trials: Trials, fit: FitView, generator: torch.Generator, dt: float | None = None
) -> dict:
    spec = ensemble.spec
    dt = spec.world.dt if dt is None else dt
    reps = int(min(PPC_MAX_REPLICATES, max(1, math.ceil(PPC_MIN_SIMULATED / trials.n))))
    starts = trials.subset(torch.arange(trials.n).repeat(reps))
    sim = simulate_like(ensemble, starts, fit.theta_vector(spec).to(trials.states.dtype), fit.sigma_a, generator)
    data, model = trial_behaviour(trials, spec, dt), trial_behaviour(sim, spec, dt)
    metrics = {}
    for key, label in PPC_METRICS.items():
        D, p = ks_2samp(data[key], model[key])
        metrics[key] = {
            "label": label,
            "data": summary(data[key]),
            "simulated": summary(model[key]),
            "ks_statistic": D,
            "ks_p_value": p,
        }
    return {
        "replicates": reps,
        "simulated_trials": sim.n,
        "data_trials": trials.n,
        "metrics": metrics,
        "stopped_fraction": {"data": float(data["stopped"].mean()), "simulated": float(model["stopped"].mean())},
        "values": {"data": {k: v for k, v in data.items()}, "simulated": {k: v for k, v in model.items()}},
        "goal_radius": fit.theta.get("goal_radius"),
        "sigma_a": fit.sigma_a,
    }


def ppc_figure(d: dict) -> bytes:
    fig = Figure(figsize=(16, 4.2), layout="constrained")
    ax_s, *axes = fig.subplots(1, 4)
    data, sim = d["values"]["data"], d["values"]["simulated"]
    ax_s.scatter(
        sim["lateral"],
        sim["radial"],
        s=6,
        color=MODEL_COLOUR,
        alpha=0.35,
        label=f"simulated from θ̂ ({d['simulated_trials']})",
    )
    ax_s.scatter(data["lateral"], data["radial"], s=12, color=DATA_COLOUR, label=f"data ({d['data_trials']})")
    if d.get("goal_radius"):
        ax_s.add_patch(Circle((0, 0), d["goal_radius"], fill=False, ls="--", ec="0.4", label="goal radius θ̂"))
    ax_s.plot([0], [0], "*", color="#e7298a", ms=12, mec="k")
    ax_s.set_aspect("equal", adjustable="datalim")
    ax_s.set_xlabel("lateral stop position (m, + = left)")
    ax_s.set_ylabel("radial stop position (m, + = past target)")
    ax_s.set_title("stop positions relative to the target", fontsize=10)
    ax_s.legend(fontsize=7, loc="best")
    for ax, key in zip(axes, ("stop_distance", "duration", "speed")):
        m = d["metrics"][key]
        ecdf(ax, sim[key], color=MODEL_COLOUR, lw=1.8, label="simulated from θ̂")
        ecdf(ax, data[key], color=DATA_COLOUR, lw=1.8, label="data")
        ax.set_xlabel(m["label"])
        ax.set_ylabel("cumulative fraction of trials")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{key.replace('_', ' ')}: KS D = {m['ks_statistic']:.2f}, p = {m['ks_p_value']:.2g}", fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(
        "Posterior predictive check: trials simulated from θ̂ with the dataset's starts", fontsize=12, x=0.01, ha="left"
    )
    return png(fig)
