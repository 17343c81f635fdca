"""The agent's policy as the likelihood sees it: π(a_t | b_t; θ), a Gaussian around the actor's
output, censored at the ±1 joystick bounds, and the per-trial plumbing the likelihood and the
particle filter share (θ and σ_a per trial, trials ordered by length, the initial belief).

With one network the Gaussian's std is the motor noise σ_a. With an ensemble of K networks
(models.agent.ensemble) it is centred on the members' mean action and its variance per channel is
σ_a² + (1 + 1/K) s², s² the members' variance: the spread of another network's action around the
mean (see docs/design/ensemble-likelihood.md).

    action_log_prob(a, mean, σ)                          ->  (...)
    policy_moments(model, belief, t, θ_unit)             ->  mean (..., 2), spread (..., 2) or None
    policy_log_prob(model, belief, t, θ_unit, a, σ)      ->  ln π(a_t | b_t; θ)  (...)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from models.agent.ensemble import ActorEnsemble, action_moments
from models.agent.networks import Actor
from models.data.trials import Trials
from models.task import belief as B
from models.task.features import belief_part
from models.task.spec import TaskSpec

SATURATION = 1.0 - 1e-4  # |a| at or beyond this counts as a saturated (censored) joystick
LOG_2PI = math.log(2 * math.pi)


class PolicyModel(NamedTuple):
    spec: TaskSpec
    actor: Actor | ActorEnsemble
    dt: float
    # With an ensemble: None, the members' mean; k, member k's action with the ensemble's spread
    # (what one network alone would say, for the between-network share of docs/design/between-network.md).
    member: int | None = None


def action_log_prob(action: torch.Tensor, mean: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """ln π(a | mean, σ) per component summed over the 2 action components, (…, 2) → (…).

    Interior values: Gaussian density. Values at a bound: the probability mass the Gaussian puts
    beyond it (the recorded joystick saturates), so clipped data do not look impossible.
    """
    z = (action - mean) / sigma
    density = -0.5 * z * z - torch.log(sigma) - 0.5 * LOG_2PI
    upper = torch.special.log_ndtr((mean - 1.0) / sigma)  # P(a* ≥ 1)
    lower = torch.special.log_ndtr((-1.0 - mean) / sigma)  # P(a* ≤ -1)
    out = torch.where(action >= SATURATION, upper, torch.where(action <= -SATURATION, lower, density))
    return out.sum(-1)


def observation_std(params: B.AgentParams) -> torch.Tensor:
    return torch.stack((params.obs_noise_v, params.obs_noise_w), -1)


def observation_std_per_trial(model: PolicyModel, theta: torch.Tensor, n: int) -> torch.Tensor:
    """σ_obs for θ (D,) or (N, D), shaped (N or 1, 1, 1, 2) against draws (N, L, T+1, 2)."""
    return observation_std(B.AgentParams.from_theta(model.spec, per_trial(theta, n, 1))).unsqueeze(2)


def observation_log_prob(obs: torch.Tensor, state: torch.Tensor, params: B.AgentParams) -> torch.Tensor:
    std = observation_std(params)
    z = (obs - state[..., B.V : B.W + 1]) / std
    return (-0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI).sum(-1)


def per_trial(x: torch.Tensor, n: int, trailing: int) -> torch.Tensor:
    """θ (D,) or (N, D) → (N or 1, 1, D): broadcastable over (trials, particles) and sliceable by the
    running trials."""
    x = x.reshape(-1, *x.shape[x.dim() - trailing :]) if trailing else x.reshape(-1)
    if x.shape[0] not in (1, n):
        raise ValueError(f"expected 1 or {n} rows, got {x.shape[0]}")
    return x.unsqueeze(1) if trailing else x.view(-1, 1, 1)


def sigma_per_trial(sigma_a: torch.Tensor, n: int) -> bool:
    """Whether σ_a has a row per trial: (N, 2), or (N,) one for both channels (N ≠ 2). Shared: ()
    for both channels or (2,) per channel."""
    return (sigma_a.dim() == 2 and sigma_a.shape[0] == n) or (sigma_a.dim() == 1 and sigma_a.shape[0] == n != 2)


def motor_noise_per_trial(sigma_a: torch.Tensor, n: int) -> torch.Tensor:
    """σ_a () or (2,) shared, (N,) or (N, 2) per trial → (N or 1, 1, 1 or 2), against actions
    (N, L, 2): one std for both channels, or one per channel."""
    if sigma_a.dim() == 0:
        return sigma_a.view(1, 1, 1)
    if sigma_per_trial(sigma_a, n):
        return sigma_a.reshape(n, 1, -1)
    if sigma_a.shape == (2,):
        return sigma_a.view(1, 1, 2)
    raise ValueError(f"σ_a of shape {tuple(sigma_a.shape)} fits neither 2 channels nor {n} trials")


def by_length(trials: Trials) -> tuple[torch.Tensor, list[int]]:
    """Order putting the longest trials first, and how many trials are still running at each row.

    Trials are contiguous (present rows, then padding), so after sorting the running ones at row t
    are the first n_t: the batch shrinks with time instead of computing padding."""
    lengths = trials.lengths
    order = torch.argsort(lengths, descending=True, stable=True)
    T1 = trials.mask.shape[1]
    running = (lengths.unsqueeze(1) > torch.arange(T1, device=lengths.device)).sum(0).tolist()
    return order, running


def sorted_parameters(
    model: PolicyModel, theta: torch.Tensor, sigma_a: torch.Tensor, order: torch.Tensor
) -> tuple[torch.Tensor, B.AgentParams, torch.Tensor]:
    """σ_a in the trials' running order, shaped (N or 1, 1, 1); the filter's parameters and θ in the
    unit box (the actor's input), each (N or 1, 1, ·) in the same order."""
    n = len(order)
    theta = per_trial(theta, n, 1)
    sigma = motor_noise_per_trial(sigma_a, n)
    if theta.shape[0] == n:
        theta = theta[order]
    if sigma.shape[0] == n:
        sigma = sigma[order]
    params = B.AgentParams.from_theta(model.spec, theta)  # each (N or 1, 1)
    return sigma, params, model.spec.theta_to_unit(theta)


def policy_log_prob(
    model: PolicyModel,
    belief: B.PoseBelief,
    t: int | torch.Tensor,
    theta_unit: torch.Tensor,
    action: torch.Tensor,
    sigma: torch.Tensor,
    grouped: bool = False,
) -> torch.Tensor:
    """ln π(a_t | b_t; θ) for a belief batch (…); theta_unit (θ through the prior box) broadcastable.
    grouped: the batch is (m, L) with each trial's L particles close together (see policy_moments)."""
    mean, spread = policy_moments(model, belief, t, theta_unit, grouped)
    return action_log_prob(action, mean, action_scale(sigma, spread))


def action_scale(sigma: torch.Tensor, spread: torch.Tensor | None) -> torch.Tensor:
    """The action Gaussian's std: σ_a alone (one network), or √(σ_a² + spread) per channel."""
    return sigma if spread is None else torch.sqrt(sigma * sigma + spread)


# Particles per trial from which the filter's weights take Actor.forward_grouped (a trial's
# particles at one step as a group). Its per-group work pays off only over enough rows: on the
# filter's weight rows of a simulated agent (500 trials, one thread, an AMD Zen 3) it took 0.49 ×
# forward_split's time at 128 particles, 0.81 × at 64, 1.4 × at 32 and 2.3 × at 16. The whole
# filter of 500 trials × 128 particles (boosted): 4.38–4.45 s against 4.92–5.35 s (min and median
# of 4, interleaved), its log-marginal 13285 ± 14 against 13286 ± 12 (mean ± sd over the 4 seeds).
GROUPED_PARTICLES = 64


def policy_moments(
    model: PolicyModel, belief: B.PoseBelief, t: int | torch.Tensor, theta_unit: torch.Tensor, grouped: bool = False
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """The policy's mean action (..., 2) at a belief batch, and with an ensemble the variance of
    another network's action around it (..., 2) (None for one network). With `model.member` set,
    the mean is that member's."""
    part = belief_part(belief, t, model.spec)
    if grouped and part.dim() == 3 and part.shape[1] >= GROUPED_PARTICLES:
        out = model.actor.forward_grouped(part, theta_unit)
    else:
        out = model.actor.forward_split(part, theta_unit)
    if not isinstance(model.actor, ActorEnsemble):
        return out, None
    mean, spread = action_moments(out)
    return (mean if model.member is None else out[model.member]), spread


def policy_mean(
    model: PolicyModel, belief: B.PoseBelief, t: int, theta_unit: torch.Tensor, grouped: bool = False
) -> torch.Tensor:
    """The policy's mean action (..., 2) (see policy_moments)."""
    return policy_moments(model, belief, t, theta_unit, grouped)[0]


def initial_pose(states: torch.Tensor, spec: TaskSpec) -> B.PoseBelief:
    """b_0 for each trial (states (N, T+1, 5)), one particle wide (N, 1): the same for every particle."""
    return B.PoseBelief.from_belief(B.initial_belief(states[:, 0].unsqueeze(1), spec))


def first_rows(belief: B.PoseBelief, n: int) -> B.PoseBelief:
    return B.PoseBelief(belief.mean[:n], belief.pose[:n], belief.vel[:n])


def rows_of(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Per-trial values (N or 1, ...) for the rows whose trials are `index` (shared ones as they are)."""
    return x if x.shape[0] == 1 else x[index]
