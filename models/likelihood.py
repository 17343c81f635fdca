"""The inverse's likelihood: the agent's latent observations, its beliefs and its actions (DESIGN §5).

Complete-data log-likelihood of one trial given its observation sequence o_{1:T}:

    Σ_t [ ln O(o_t | s_t; θ) + ln π(a_t | b_t; θ) ],   b_t = EKF(b_{t-1}, a_{t-1}, o_t; θ),

with π a Gaussian of std σ_a around the actor's output, censored at the ±1 joystick bounds.
Sums are per trial over its rows; averages over particles. Everything is batched over
trials × particles, with a loop over time only.

    action_log_prob(a, mean, σ_a)                      ->  (...)
    complete_log_likelihood(model, trials, θ, σ_a, o)  ->  (N, L)
    particle_filter(model, trials, θ, σ_a, L, gen)     ->  log p(a | s; θ) (N,), posterior draws of o
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from models import belief as B
from models.features import belief_features
from models.networks import Actor
from models.task import TaskSpec
from models.trials import Trials

SATURATION = 1.0 - 1e-4  # |a| at or beyond this counts as a saturated (censored) joystick
LOG_2PI = math.log(2 * math.pi)


class PolicyModel(NamedTuple):
    spec: TaskSpec
    actor: Actor
    dt: float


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


def _obs_log_prob(obs: torch.Tensor, state: torch.Tensor, params: B.AgentParams) -> torch.Tensor:
    std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
    z = (obs - state[..., B.V:B.W + 1]) / std
    return (-0.5 * z * z - torch.log(std) - 0.5 * LOG_2PI).sum(-1)


def _broadcast_theta(theta: torch.Tensor, n: int, L: int) -> torch.Tensor:
    """θ (D,) or (N, D) → (N, L, D)."""
    if theta.dim() == 1:
        theta = theta.expand(n, -1)
    return theta.unsqueeze(1).expand(n, L, theta.shape[-1])


def _step_log_prob(model: PolicyModel, belief: B.Belief, t: int, theta: torch.Tensor, action: torch.Tensor,
                   sigma: torch.Tensor) -> torch.Tensor:
    steps = torch.full(belief.mean.shape[:-1], t, device=action.device)
    mean = model.actor(belief_features(belief, steps, theta, model.spec))
    return action_log_prob(action, mean, sigma)


def complete_log_likelihood(model: PolicyModel, trials: Trials, theta: torch.Tensor, sigma_a: torch.Tensor,
                            obs: torch.Tensor, per_step: bool = False) -> torch.Tensor:
    """Σ_t ln O(o_t|s_t;θ) + ln π(a_t|b_t;θ) per trial and observation sequence.

    obs (N, L, T+1, 2): obs[:, :, t] is o_t (index 0 unused: b_0 comes from the initial state).
    theta (D,) or (N, D). Returns (N, L), or (N, L, T+1) per row with per_step.
    """
    n, L = obs.shape[:2]
    T1 = trials.states.shape[1]
    theta_nl = _broadcast_theta(theta, n, L)
    params = B.AgentParams.from_theta(model.spec, theta_nl)
    states = trials.states.unsqueeze(1)  # (N, 1, T+1, 5)
    actions = trials.actions.unsqueeze(1).expand(n, L, T1, 2)
    present = trials.mask.unsqueeze(1).expand(n, L, T1)
    belief = B.initial_belief(states[:, :, 0].expand(n, L, 5), model.spec)
    terms = []
    for t in range(T1):
        # Rows after a trial's end are padding: their beliefs run on (finite) padding and their
        # terms are dropped; trials are contiguous, so nothing present depends on them.
        if t > 0:
            belief = B.update(B.predict(belief, actions[:, :, t - 1], params, model.dt), obs[:, :, t], params)
            obs_term = _obs_log_prob(obs[:, :, t], states[:, :, t], params)
        else:
            obs_term = torch.zeros((n, L), dtype=obs.dtype, device=obs.device)
        act_term = _step_log_prob(model, belief, t, theta_nl, actions[:, :, t], sigma_a)
        terms.append(torch.where(present[:, :, t], obs_term + act_term, torch.zeros_like(act_term)))
    out = torch.stack(terms, -1)
    return out if per_step else out.sum(-1)


class ParticleResult(NamedTuple):
    log_marginal: torch.Tensor  # (N,) estimate of ln p(a_{0:T} | s_{0:T}; θ) per trial
    obs: torch.Tensor  # (N, L, T+1, 2) draws from p(o_{1:T} | s, a; θ) by ancestor tracing
    ess: torch.Tensor  # (N, T+1) effective sample size before each resampling


def systematic_resample(log_w: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Ancestor indices (N, L) from log weights (N, L): one uniform per trial, L evenly spaced points."""
    n, L = log_w.shape
    w = torch.softmax(log_w, -1)
    cdf = torch.cumsum(w, -1)
    cdf[:, -1] = 1.0
    u = (torch.rand((n, 1), generator=generator, dtype=w.dtype, device=w.device)
         + torch.arange(L, dtype=w.dtype, device=w.device)) / L
    return torch.searchsorted(cdf, u).clamp_max(L - 1)


def _linearised_proposal(model: PolicyModel, predicted: B.Belief, t: int, theta: torch.Tensor,
                         params: B.AgentParams, obs_mean: torch.Tensor, obs_std: torch.Tensor,
                         action: torch.Tensor, sigma: torch.Tensor):
    """Gaussian approximation of p(o_t | s_t, a_t, b_{t-1}) ∝ O(o_t | s_t) π(a_t | b_t(o_t)).

    The actor's output is linearised in o_t around the prior mean o* (forward-mode derivatives
    along the two observation axes): μ(o) ≈ μ* + J (o − o*). With o ~ N(o*, R) and a ~ N(μ(o), σ²I)
    the posterior is Gaussian: Σ = (R⁻¹ + JᵀJ/σ²)⁻¹, m = o* + Σ Jᵀ (a − μ*)/σ².
    Returns (mean (..., 2), Cholesky factor (..., 2, 2)).
    """
    steps = torch.full(obs_mean.shape[:-1], t, device=obs_mean.device)

    def act(o):
        return model.actor(belief_features(B.update(predicted, o, params), steps, theta, model.spec))

    cols = []
    for k in range(2):
        tangent = torch.zeros_like(obs_mean)
        tangent[..., k] = 1.0
        mu, d_mu = torch.func.jvp(act, (obs_mean,), (tangent,))
        cols.append(d_mu)
    J = torch.stack(cols, -1)  # (..., 2 action, 2 obs)
    prec = torch.diag_embed(obs_std ** -2) + J.transpose(-1, -2) @ J / sigma ** 2
    cov = torch.linalg.inv(prec)
    # Saturated actions carry little location information: aim at the bound, not beyond it.
    resid = (action - mu).unsqueeze(-1)
    mean = obs_mean + (cov @ J.transpose(-1, -2) @ resid).squeeze(-1) / sigma ** 2
    return mean, torch.linalg.cholesky(B.symmetrise(cov))


def _gaussian_log_prob_chol(x: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    z = torch.linalg.solve_triangular(chol, (x - mean).unsqueeze(-1), upper=False).squeeze(-1)
    return -0.5 * (z * z).sum(-1) - torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1) - LOG_2PI


@torch.no_grad()
def particle_filter(model: PolicyModel, trials: Trials, theta: torch.Tensor, sigma_a: torch.Tensor, L: int,
                    generator: torch.Generator | None = None, proposal: str = "linearised") -> ParticleResult:
    """Particle filter over the agent's observations, weighted by its action likelihood.

    proposal "linearised" (default): o_t from a Gaussian fitted to O(o_t | s_t) π(a_t | b_t(o_t))
    with the actor linearised in o_t, importance-weighted exactly. "prior": the bootstrap filter,
    o_t ~ O(o_t | s_t; θ) (the recorded s_t gives the true velocities) weighted by π(a_t | b_t).
    Systematic resampling at every present row; the L final particles' ancestral lines are the
    posterior draws. The product of mean weights estimates the marginal likelihood.
    """
    if proposal not in ("linearised", "prior"):
        raise ValueError(f"unknown proposal {proposal!r}")
    n, T1 = trials.mask.shape
    dtype, device = trials.states.dtype, trials.states.device
    theta_nl = _broadcast_theta(theta, n, L)
    params = B.AgentParams.from_theta(model.spec, theta_nl)
    obs_std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
    belief = B.initial_belief(trials.states[:, 0].unsqueeze(1).expand(n, L, 5), model.spec)
    log_marginal = torch.zeros(n, dtype=dtype, device=device)
    obs_hist = torch.zeros((T1, n, L, 2), dtype=dtype, device=device)
    ancestors = torch.arange(L, device=device).expand(T1, n, L).clone()
    ess = torch.full((n, T1), float(L), dtype=dtype, device=device)
    log_L = math.log(L)
    for t in range(T1):
        present = trials.mask[:, t]  # (N,)
        action = trials.actions[:, t].unsqueeze(1).expand(n, L, 2)
        log_correction = 0.0
        if t > 0:
            obs_mean = trials.states[:, t, B.V:B.W + 1].unsqueeze(1).expand(n, L, 2).contiguous()
            predicted = B.predict(belief, trials.actions[:, t - 1].unsqueeze(1).expand(n, L, 2), params, model.dt)
            noise = torch.randn((n, L, 2), generator=generator, dtype=dtype, device=device)
            if proposal == "prior":
                obs = obs_mean + obs_std * noise
            else:
                q_mean, q_chol = _linearised_proposal(model, predicted, t, theta_nl, params, obs_mean, obs_std,
                                                      action, sigma_a)
                obs = q_mean + (q_chol @ noise.unsqueeze(-1)).squeeze(-1)
                z = (obs - obs_mean) / obs_std
                log_prior = (-0.5 * z * z - torch.log(obs_std) - 0.5 * LOG_2PI).sum(-1)
                log_correction = log_prior - _gaussian_log_prob_chol(obs, q_mean, q_chol)
            obs_hist[t] = obs
            belief = B.update(predicted, obs, params)
        log_w = _step_log_prob(model, belief, t, theta_nl, action, sigma_a) + log_correction
        log_w = torch.where(present.unsqueeze(-1), log_w, torch.zeros_like(log_w))
        log_marginal += torch.where(present, torch.logsumexp(log_w, -1) - log_L, torch.zeros_like(log_marginal))
        w = torch.softmax(log_w, -1)
        ess[:, t] = 1.0 / (w * w).sum(-1)
        if t > 0:  # b_0 is the same for every particle: nothing to resample
            idx = systematic_resample(log_w, generator)
            idx = torch.where(present.unsqueeze(-1), idx, torch.arange(L, device=device))
            ancestors[t] = idx
            belief = B.Belief(torch.gather(belief.mean, 1, idx.unsqueeze(-1).expand(n, L, 5)),
                              torch.gather(belief.cov, 1, idx.view(n, L, 1, 1).expand(n, L, 5, 5)))
    # Ancestor tracing: the final particle k descends from pre-resampling particle ancestors[T][k]
    # at T, whose parent at T-1 is ancestors[T-1][that], and so on.
    draws = torch.zeros((n, L, T1, 2), dtype=dtype, device=device)
    k = torch.arange(L, device=device).expand(n, L)
    for t in range(T1 - 1, 0, -1):
        k = torch.gather(ancestors[t], 1, k)
        draws[:, :, t] = torch.gather(obs_hist[t], 1, k.unsqueeze(-1).expand(n, L, 2))
    return ParticleResult(log_marginal, draws, ess)


def prior_observations(model: PolicyModel, trials: Trials, theta: torch.Tensor, L: int,
                       generator: torch.Generator | None = None) -> torch.Tensor:
    """o_t ~ O(o_t | s_t; θ) independently (the published estimator's samples): (N, L, T+1, 2)."""
    n, T1 = trials.mask.shape
    params = B.AgentParams.from_theta(model.spec, _broadcast_theta(theta, n, L))
    std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1).unsqueeze(2)
    noise = torch.randn((n, L, T1, 2), generator=generator, dtype=trials.states.dtype, device=trials.states.device)
    return trials.states[:, :, B.V:B.W + 1].unsqueeze(1) + std * noise
