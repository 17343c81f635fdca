"""The agent's beliefs per time step under θ̂: what a lab regresses against neural data.

The agent's observations are unobserved, so its belief at each step is uncertain too. The particle
filter at θ̂ draws the observation sequences from their posterior given the recorded states and
actions; along each draw the agent's own EKF gives its belief. Per trial and step the table holds
the belief averaged over those draws (believed position relative to the target, heading, speeds,
the agent's own variances, believed distance and bearing to the target), the spread of the
believed position, heading and speeds across the draws (how well the data pin the belief down),
the predicted mean action and the recorded action's residual from it.

    table = posterior_beliefs(model, trials, θ̂, σ̂, particles=128, generator=gen)   # columns
    table = beliefs_of_fit(ensemble, trials, result, particles=128, seed=0)      # at a stored fit

The ensembles have no critic (their bundles hold the actor alone), so the table has no value column.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import numpy as np
import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference.particle_filter import sharded_particle_filter
from models.inference.policy import PolicyModel, initial_pose, policy_mean
from models.task import belief as B
from models.task.features import wrap_angle
from models.task.spec import TaskSpec

# Columns of the table, in order (SI units, angles in rad; positions relative to the target).
BELIEF_COLUMNS = (
    "trial",
    "step",
    "believed_px",
    "believed_py",
    "believed_heading",
    "believed_v",
    "believed_w",
    "var_px",
    "var_py",
    "cov_pxpy",
    "var_heading",
    "var_v",
    "var_w",
    "believed_distance",
    "believed_bearing",
    "spread_px",
    "spread_py",
    "spread_heading",
    "spread_v",
    "spread_w",
    "predicted_action_v",
    "predicted_action_w",
    "residual_action_v",
    "residual_action_w",
)
# What each column holds (the NWB export describes its columns with these; docs/science/belief.md).
BELIEF_DESCRIPTIONS = {
    "trial": "the trial's id in the dataset",
    "step": "the time step within the trial: 0 is its first recorded row, step k is k Δt later",
    "believed_px": "believed position relative to the target, x (m): the mean over the posterior draws",
    "believed_py": "believed position relative to the target, y (m): the mean over the posterior draws",
    "believed_heading": "believed heading (rad): the circular mean over the posterior draws",
    "believed_v": "believed forward speed (m/s): the mean over the posterior draws",
    "believed_w": "believed angular speed (rad/s): the mean over the posterior draws",
    "var_px": "the agent's own variance of its believed x (m²), averaged over the draws",
    "var_py": "the agent's own variance of its believed y (m²), averaged over the draws",
    "cov_pxpy": "the agent's own covariance of its believed x and y (m²), averaged over the draws",
    "var_heading": "the agent's own variance of its believed heading (rad²), averaged over the draws",
    "var_v": "the agent's own variance of its believed forward speed ((m/s)²), averaged over the draws",
    "var_w": "the agent's own variance of its believed angular speed ((rad/s)²), averaged over the draws",
    "believed_distance": "believed distance to the target (m): the mean over the posterior draws",
    "believed_bearing": "believed bearing of the target from the heading (rad): the circular mean over the draws",
    "spread_px": "std of believed x across the posterior draws (m): how well the data pin it down",
    "spread_py": "std of believed y across the posterior draws (m)",
    "spread_heading": "circular spread of believed heading across the posterior draws (rad)",
    "spread_v": "std of believed forward speed across the posterior draws (m/s)",
    "spread_w": "std of believed angular speed across the posterior draws (rad/s)",
    "predicted_action_v": "the actor's mean forward action at the belief, averaged over the draws",
    "predicted_action_w": "the actor's mean angular action at the belief, averaged over the draws",
    "residual_action_v": "the recorded forward action minus the predicted one",
    "residual_action_w": "the recorded angular action minus the predicted one",
}


@torch.no_grad()
def posterior_beliefs(
    model: PolicyModel,
    trials: Trials,
    theta: torch.Tensor,
    sigma_a: torch.Tensor,
    particles: int = 128,
    generator: torch.Generator | None = None,
    boost: int = 4,
    progress: Callable[[int, int], None] | None = None,
    proposal: str = "linearised",
) -> dict[str, np.ndarray]:
    """The belief table (BELIEF_COLUMNS, one row per trial and recorded step) at θ (D,) and σ_a.

    particles: the filter's (the trials it loses are filtered again with boost × as many, as the
    fit's own filters are); proposal: its proposal, as the fit's. progress(done, of) is called per
    step of the EKF pass."""
    pf = sharded_particle_filter(model, trials, theta, sigma_a, particles, generator, proposal, boost=boost)
    obs = pf.obs  # (N, L, T+1, 2): posterior draws of each trial's observations
    n, L, T1 = obs.shape[:3]
    params = B.AgentParams.from_theta(model.spec, theta.reshape(1, 1, -1))
    theta_unit = model.spec.theta_to_unit(theta).reshape(1, 1, -1)
    belief = initial_pose(trials.states, model.spec)
    belief = B.PoseBelief(*(x.expand(n, L, x.shape[-1]) for x in belief))
    rows: list[dict[str, torch.Tensor]] = []
    for t in range(T1):
        if t > 0:
            belief = B.predict_update_pose(
                belief, trials.actions[:, t - 1].unsqueeze(1), obs[:, :, t], params, model.dt
            )
        predicted = policy_mean(model, belief, t, theta_unit)  # (N, L, 2)
        rows.append(_summarise(belief, predicted, trials.actions[:, t]))
        if progress is not None:
            progress(t + 1, T1)
    mask = trials.mask  # (N, T+1): the recorded rows
    table = {name: torch.stack([r[name] for r in rows], 1)[mask].double().numpy() for name in rows[0]}
    trial_ids = np.asarray(trials.ids, dtype=object)
    step = torch.arange(T1).expand(n, T1)[mask].numpy()
    trial_index = torch.arange(n).unsqueeze(1).expand(n, T1)[mask].numpy()
    out = {"trial": trial_ids[trial_index], "step": step}
    out.update({name: table[name] for name in BELIEF_COLUMNS if name in table})
    return out


def fit_parameters(spec: TaskSpec, result: Mapping[str, Any], dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """θ̂ (D,) and σ_a of a fit's stored result (FitResult.to_json): the motor noise per action
    channel where the result has it (`motor_noise`), else its one `sigma_a` for both."""
    theta = spec.theta_vector(result["estimates"], dtype)
    motor = result.get("motor_noise")
    if motor:
        return theta, torch.tensor([float(motor["action_v"]), float(motor["action_w"])], dtype=dtype)
    return theta, torch.tensor(float(result["sigma_a"]), dtype=dtype)


def beliefs_of_fit(
    ensemble: Ensemble,
    trials: Trials,
    result: Mapping[str, Any],
    particles: int,
    seed: int,
    proposal: str = "linearised",
    chunk_trials: int = 100,
    progress: Callable[[int, int, int], None] | None = None,
) -> dict[str, np.ndarray]:
    """The belief table of a fit (its stored result: θ̂ and its motor noise) on its trials, with the
    model the fit itself runs (the ensemble's actor at the task's Δt). The trials go through
    posterior_beliefs in chunks of `chunk_trials` (each chunk trimmed to its longest trial), one
    generator seeded by `seed` across them; the rows come out in the trials' order.
    progress(chunks done, chunks, trials done) after each chunk: a job reports there and stops
    there when asked to (by raising)."""
    if chunk_trials < 1:
        raise ValueError("chunk_trials must be at least 1")
    spec = ensemble.spec
    model = PolicyModel(spec, ensemble.actor, spec.world.dt)
    theta, sigma = fit_parameters(spec, result, trials.states.dtype)
    gen = torch.Generator().manual_seed(int(seed))
    starts = list(range(0, trials.n, chunk_trials))
    parts: list[dict[str, np.ndarray]] = []
    for k, start in enumerate(starts):
        chunk = trials.subset(range(start, min(start + chunk_trials, trials.n))).trimmed()
        parts.append(posterior_beliefs(model, chunk, theta, sigma, particles, gen, proposal=proposal))
        if progress is not None:
            progress(k + 1, len(starts), start + chunk.n)
    return {name: np.concatenate([p[name] for p in parts]) for name in BELIEF_COLUMNS}


def _summarise(belief: B.PoseBelief, predicted: torch.Tensor, action: torch.Tensor) -> dict[str, torch.Tensor]:
    """One step's columns from the L draws' beliefs (N, L, ·), predicted actions (N, L, 2) and the
    recorded action (N, 2): each (N,)."""
    mean, pose, vel = belief
    centre = mean.mean(1)
    heading = _circular_mean(mean[..., B.H])
    spread = mean.std(1, correction=0)
    spread_heading = wrap_angle(mean[..., B.H] - heading.unsqueeze(1)).pow(2).mean(1).sqrt()
    px, py = mean[..., B.PX], mean[..., B.PY]
    distance = torch.sqrt(px * px + py * py)
    bearing = wrap_angle(torch.atan2(-py, -px) - mean[..., B.H])
    predicted_mean = predicted.mean(1)
    return {
        "believed_px": centre[:, B.PX],
        "believed_py": centre[:, B.PY],
        "believed_heading": heading,
        "believed_v": centre[:, B.V],
        "believed_w": centre[:, B.W],
        # The agent's own uncertainty, averaged over the draws (xx, xy, xh, yy, yh, hh; v, w).
        "var_px": pose[..., 0].mean(1),
        "var_py": pose[..., 3].mean(1),
        "cov_pxpy": pose[..., 1].mean(1),
        "var_heading": pose[..., 5].mean(1),
        "var_v": vel[..., 0].mean(1),
        "var_w": vel[..., 1].mean(1),
        "believed_distance": distance.mean(1),
        "believed_bearing": _circular_mean(bearing),
        "spread_px": spread[:, B.PX],
        "spread_py": spread[:, B.PY],
        "spread_heading": spread_heading,
        "spread_v": spread[:, B.V],
        "spread_w": spread[:, B.W],
        "predicted_action_v": predicted_mean[:, 0],
        "predicted_action_w": predicted_mean[:, 1],
        "residual_action_v": action[:, 0] - predicted_mean[:, 0],
        "residual_action_w": action[:, 1] - predicted_mean[:, 1],
    }


def _circular_mean(angle: torch.Tensor) -> torch.Tensor:
    """The mean direction over the last dimension (angles wrap: the mean of −π + ε and π − ε is π)."""
    return torch.atan2(angle.sin().mean(-1), angle.cos().mean(-1))
