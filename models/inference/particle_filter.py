"""Particle filter over the agent's observations, weighted by its action likelihood: the E-step's
posterior draws of o_{1:T} and the marginal log-likelihood ln p(a | s; θ) per trial.

    particle_filter(model, trials, θ, σ_a, L, gen)     ->  ParticleResult: log p(a | s; θ) (N,), draws of o
    boosted_particle_filter(..., boost)                ->  the same, with boost × L on the trials it loses
    sharded_particle_filter(..., boost)                ->  the same on shards of the trials, over threads

See docs/design/linearised-proposal.md and docs/design/boosted-filter.md.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch

from models.data.trials import Trials
from models.inference.policy import (
    LOG_2PI,
    PolicyModel,
    action_scale,
    by_length,
    first_rows,
    initial_pose,
    observation_std,
    policy_log_prob,
    policy_mean,
    policy_moments,
    rows_of,
    sigma_per_trial,
    sorted_parameters,
)
from models.runtime import parallel
from models.task import belief as B
from models.task.features import belief_part


class ParticleResult(NamedTuple):
    log_marginal: torch.Tensor  # (N,) estimate of ln p(a_{0:T} | s_{0:T}; θ) per trial
    obs: torch.Tensor  # (N, L, T+1, 2) draws from p(o_{1:T} | s, a; θ) by ancestor tracing
    ess: torch.Tensor  # (N, T+1) effective sample size before each resampling
    particles: torch.Tensor  # (N,) long: the particles each trial's filter ran with


def systematic_resample(log_w: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """Ancestor indices (N, L) from log weights (N, L): one uniform per trial, L evenly spaced points."""
    n, L = log_w.shape
    w = torch.softmax(log_w, -1)
    cdf = torch.cumsum(w, -1)
    cdf[:, -1] = 1.0
    u = (
        torch.rand((n, 1), generator=generator, dtype=w.dtype, device=w.device)
        + torch.arange(L, dtype=w.dtype, device=w.device)
    ) / L
    return torch.searchsorted(cdf, u).clamp_max(L - 1)


def _linearised_proposal(
    model: PolicyModel,
    belief: B.PoseBelief,
    parents: torch.Tensor,
    prev_action: torch.Tensor,
    t: int,
    theta_unit: torch.Tensor,
    params: B.AgentParams,
    obs_mean: torch.Tensor,
    obs_std: torch.Tensor,
    action: torch.Tensor,
    sigma: torch.Tensor,
    prior_model: PolicyModel | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussian approximation of p(o_t | s_t, a_t, b_{t-1}) ∝ O(o_t | s_t) π(a_t | b_t(o_t)).

    The actor's output is linearised in o_t around the prior mean o*: μ(o) ≈ μ* + J (o − o*), μ* per
    particle, J per trial at the particles' mean belief (forward-mode derivatives along the two
    observation axes in one vectorised pass). Against a J per particle: the same effective sample
    size and log-marginal noise on 100 simulated trials, and the filter at N=500, T=15, L=50 in
    2.9 s instead of 7.8 s. With o ~ N(o*, R) and a ~ N(μ(o), S), S = diag(s²) the action
    Gaussian's variance per channel (σ_a², plus an ensemble's spread at the mean belief), the posterior
    is Gaussian: Σ = (R⁻¹ + JᵀS⁻¹J)⁻¹, m = o* + Σ JᵀS⁻¹(a − μ*). Returns (mean (m, L, 2), Cholesky
    factor of Σ (m, 1, 2, 2), one per trial).

    parents (m, L): the resampled ancestor of each particle (sorted per trial, as systematic_resample
    returns them). Copies of one ancestor hold the same belief, so μ* is computed once per distinct
    ancestor: on simulated agents 76–83 % of the particles, and one per trial at t = 1. prior_model:
    the model μ* is taken from (default: model; see _proposal_model), J is always the actor's.
    """
    mu = distinct_prior_action(
        prior_model or model, belief, parents, prev_action, t, theta_unit, params, obs_mean[:, :1]
    )
    # One Jacobian per trial, at the particles' mean belief: m rows instead of m × L (the slope
    # varies little across a trial's particles; the weights stay exact anyway).
    centre = B.PoseBelief(*(x.mean(1, keepdim=True).expand(-1, 3, -1) for x in belief))  # (m, 3, ·)
    spreads = []

    def act(o: torch.Tensor) -> torch.Tensor:
        mean, spread = policy_moments(
            model, B.predict_update_pose(centre, prev_action, o, params, model.dt), t, theta_unit
        )
        spreads.append(spread)
        return mean

    J = observation_jacobian(act, obs_mean[:, :1])
    scale = action_scale(sigma, None if spreads[0] is None else spreads[0][:, :1])  # (m or 1, 1, 1 or 2)
    weight = (scale**-2).unsqueeze(-1)  # S⁻¹ per action channel, against J's rows
    prec = torch.diag_embed(obs_std**-2).expand_as(J) + J.transpose(-1, -2) @ (weight * J)
    cov = torch.linalg.inv(prec)
    resid = (action - mu).unsqueeze(-1)
    mean = obs_mean + (cov @ J.transpose(-1, -2) @ (weight * resid)).squeeze(-1)
    return mean, torch.linalg.cholesky(B.symmetrise(cov))


def distinct_prior_action(
    model: PolicyModel,
    belief: B.PoseBelief,
    parents: torch.Tensor,
    prev_action: torch.Tensor,
    t: int,
    theta_unit: torch.Tensor,
    params: B.AgentParams,
    obs: torch.Tensor,
) -> torch.Tensor:
    """μ* (m, L, 2): the actor at b_t(o) from each particle's belief (m, L, ·), one row per distinct
    parent (parents (m, L), sorted per trial); obs (m, 1, 2) and the per-trial inputs as the filter's."""
    m, L = parents.shape
    new = torch.ones_like(parents, dtype=torch.bool)
    new[:, 1:] = parents[:, 1:] != parents[:, :-1]
    trial, particle = torch.nonzero(new, as_tuple=True)  # (R,) each: one particle per distinct parent
    position = (torch.cumsum(new.reshape(-1), 0) - 1).view(m, L)  # each particle's distinct row
    distinct = B.PoseBelief(*(x[trial, particle].unsqueeze(1) for x in belief))  # (R, 1, ·)
    rows = B.AgentParams(*(rows_of(x, trial) for x in params))
    b_t = B.predict_update_pose(distinct, prev_action[trial], obs[trial], rows, model.dt)
    mu = policy_mean(model, b_t, t, rows_of(theta_unit, trial))  # (R, 1, 2)
    return mu[:, 0][position]


# Rank of the actor's hidden layers in the proposal's μ* (see _proposal_model); 0: the actor itself.
# On 500 trials simulated at three agents' θ (benchmarks.recovery, seed 7), 128 particles, one
# thread: the filter 13–19 % faster with the same effective sample size (100.4, 107.4–107.5 and
# 104.2–104.3 mean) and log-marginal (means of 4 filters within their spread). Two 256-particle
# boosted filters at two fits' θ̂: 17.1 s against 21.2 s and 9.8 s against 11.4 s, log-marginal
# 12415 ± 18 against 12386 ± 37 and 13301 ± 4 against 13300 ± 5 (mean ± sd over 6).
PROPOSAL_RANK = 32
# Below this many rows along the recorded trajectories, the proposal keeps the actor itself (its
# μ* pass is cheap there, and too few rows leave the projection's directions underdetermined).
PROPOSAL_MIN_ROWS = 512


def _proposal_model(
    model: PolicyModel,
    states: torch.Tensor,
    actions: torch.Tensor,
    running: list[int],
    params: B.AgentParams,
    theta_unit: torch.Tensor,
) -> PolicyModel:
    """The model with the actor projected (Actor.projected) on the beliefs along each trial with o_t
    the recorded velocities: the prior-mean observation the proposal's μ* is taken at, from every
    particle's belief, which spreads around this one. For μ* only: the proposal may be anything
    (the weights stay exact), and μ* is about half of the filter's actor passes (one per distinct
    parent; the weights' pass is one per particle). states, actions, params and theta_unit in the
    trials' running order (see particle_filter)."""
    rows = sum(running[1:])
    if PROPOSAL_RANK <= 0 or rows < PROPOSAL_MIN_ROWS:
        return model
    belief = initial_pose(states, model.spec)
    parts, thetas = [], []
    for t, m in enumerate(running[1:], start=1):
        if m == 0:
            break
        p_t = B.AgentParams(*(x[:m] for x in params))
        belief = B.predict_update_pose(
            first_rows(belief, m),
            actions[:m, t - 1].unsqueeze(1),
            states[:m, t, B.V : B.W + 1].unsqueeze(1),
            p_t,
            model.dt,
        )
        parts.append(belief_part(belief, t, model.spec)[:, 0])
        thetas.append(theta_unit[:m, 0] if theta_unit.shape[0] > 1 else theta_unit[0])
    theta_rows = torch.cat(thetas) if theta_unit.shape[0] > 1 else theta_unit[0]
    return model._replace(actor=model.actor.projected(torch.cat(parts), theta_rows, PROPOSAL_RANK))


# Forward-difference step of observation_jacobian, in the observations' units (m/s, rad/s).
JACOBIAN_STEP = 1e-3


def observation_jacobian(act: Callable[[torch.Tensor], torch.Tensor], obs: torch.Tensor) -> torch.Tensor:
    """∂act/∂o at obs (m, 1, 2) by forward differences: (m, 1, 2 action, 2 obs). act maps o (m, 3, 2)
    to actions (m, 3, 2) row by row, the belief it starts from held three times along dim 1: at o,
    and o moved by JACOBIAN_STEP along each axis, in one pass without gradients.

    J only shapes the proposal (the weights are exact whatever it is). Against one reverse pass
    through both rows (autograd's graph and backward over some 300 small ops a row): a filter of 150
    simulated trials at 16 particles (EM's E-step) took 0.56 s against 0.80 s, with the same
    effective sample size (13.63 of 16, mean over 3 filters); at 500 trials and 128 particles,
    where the rows are large, no faster or slower (5.8 s against 5.6 s)."""
    step = JACOBIAN_STEP * torch.eye(2, dtype=obs.dtype, device=obs.device)  # (2 axis, 2)
    out = act(torch.cat((obs, obs + step), 1))  # (m, 3, 2 action)
    return ((out[:, 1:] - out[:, :1]).transpose(1, 2) / JACOBIAN_STEP).unsqueeze(1)


def _gaussian_log_prob_chol(x: torch.Tensor, mean: torch.Tensor, chol: torch.Tensor) -> torch.Tensor:
    z = torch.linalg.solve_triangular(chol, (x - mean).unsqueeze(-1), upper=False).squeeze(-1)
    return -0.5 * (z * z).sum(-1) - torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1) - LOG_2PI


@torch.no_grad()
def particle_filter(
    model: PolicyModel,
    trials: Trials,
    theta: torch.Tensor,
    sigma_a: torch.Tensor,
    L: int,
    generator: torch.Generator | None = None,
    proposal: str = "linearised",
) -> ParticleResult:
    """Particle filter over the agent's observations, weighted by its action likelihood.

    proposal "linearised" (default): o_t from a Gaussian fitted to O(o_t | s_t) π(a_t | b_t(o_t))
    with the actor linearised in o_t, importance-weighted exactly. "prior": the bootstrap filter,
    o_t ~ O(o_t | s_t; θ) (the recorded s_t gives the true velocities) weighted by π(a_t | b_t).
    Systematic resampling at every row; the L final particles' ancestral lines are the posterior
    draws. The product of mean weights estimates the marginal likelihood. theta (D,) or (N, D),
    sigma_a () or (2,) shared, (N,) or (N, 2) per trial. Trials run longest first, so finished ones
    drop out of the batch.
    """
    if proposal not in ("linearised", "prior"):
        raise ValueError(f"unknown proposal {proposal!r}")
    n, T1 = trials.mask.shape
    dtype, device = trials.states.dtype, trials.states.device
    order, running = by_length(trials)
    states, actions = trials.states[order], trials.actions[order]
    sigma, params, theta_unit = sorted_parameters(model, theta, sigma_a, order)
    obs_std_all = observation_std(params)  # (N or 1, 1, 2)
    log_marginal = torch.zeros(n, dtype=dtype, device=device)
    obs_hist = torch.zeros((T1, n, L, 2), dtype=dtype, device=device)
    ancestors = torch.arange(L, device=device).expand(T1, n, L).clone()
    ess = torch.full((n, T1), float(L), dtype=dtype, device=device)
    log_L = math.log(L)
    # b_0 is the same for every particle: its action term is one number per trial, no resampling.
    belief = initial_pose(states, model.spec)
    log_marginal += policy_log_prob(model, belief, 0, theta_unit, actions[:, 0].unsqueeze(1), sigma)[:, 0]
    belief = B.PoseBelief(*(x.expand(n, L, x.shape[-1]) for x in belief))
    parents = torch.zeros((n, L), dtype=torch.long, device=device)  # each particle's resampled ancestor
    prior_model = (
        _proposal_model(model, states, actions, running, params, theta_unit) if proposal == "linearised" else model
    )
    for t in range(1, T1):
        m = running[t]
        if m == 0:
            break
        th, sg = theta_unit[:m], sigma[:m]
        p_t = B.AgentParams(*(x[:m] for x in params))
        obs_std = obs_std_all[:m]
        belief = first_rows(belief, m)
        action = actions[:m, t].unsqueeze(1).expand(m, L, 2)
        prev_action = actions[:m, t - 1].unsqueeze(1)
        obs_mean = states[:m, t, B.V : B.W + 1].unsqueeze(1).expand(m, L, 2).contiguous()
        noise = torch.randn((m, L, 2), generator=generator, dtype=dtype, device=device)
        if proposal == "prior":
            obs = obs_mean + obs_std * noise
            log_correction: float | torch.Tensor = 0.0
        else:
            q_mean, q_chol = _linearised_proposal(
                model, belief, parents[:m], prev_action, t, th, p_t, obs_mean, obs_std, action, sg, prior_model
            )
            obs = q_mean + (q_chol @ noise.unsqueeze(-1)).squeeze(-1)
            z = (obs - obs_mean) / obs_std
            log_prior = (-0.5 * z * z - torch.log(obs_std) - 0.5 * LOG_2PI).sum(-1)
            log_correction = log_prior - _gaussian_log_prob_chol(obs, q_mean, q_chol)
        obs_hist[t, :m] = obs
        belief = B.predict_update_pose(belief, prev_action, obs, p_t, model.dt)
        log_w = policy_log_prob(model, belief, t, th, action, sg, grouped=True) + log_correction
        log_marginal[:m] += torch.logsumexp(log_w, -1) - log_L
        w = torch.softmax(log_w, -1)
        ess[:m, t] = 1.0 / (w * w).sum(-1)
        idx = systematic_resample(log_w, generator)
        ancestors[t, :m] = idx
        parents = idx
        belief = B.PoseBelief(*(torch.gather(x, 1, idx.unsqueeze(-1).expand(m, L, x.shape[-1])) for x in belief))
    # Ancestor tracing: the final particle k descends from pre-resampling particle ancestors[T][k]
    # at T, whose parent at T-1 is ancestors[T-1][that], and so on (identity past a trial's end).
    draws = torch.zeros((n, L, T1, 2), dtype=dtype, device=device)
    k = torch.arange(L, device=device).expand(n, L)
    for t in range(T1 - 1, 0, -1):
        k = torch.gather(ancestors[t], 1, k)
        draws[:, :, t] = torch.gather(obs_hist[t], 1, k.unsqueeze(-1).expand(n, L, 2))
    inverse = torch.argsort(order)
    return ParticleResult(
        log_marginal[inverse], draws[inverse], ess[inverse], torch.full((n,), L, dtype=torch.long, device=device)
    )


def boosted_particle_filter(
    model: PolicyModel,
    trials: Trials,
    theta: torch.Tensor,
    sigma_a: torch.Tensor,
    L: int,
    generator: torch.Generator | None = None,
    proposal: str = "linearised",
    boost: int = 1,
    below: float = 13.0,
) -> ParticleResult:
    """particle_filter with L particles, run again with boost × L on the trials where some row's
    effective sample size fell below `below` particles; their draws are L of the larger filter's
    lines.

    The filter loses trials where the agent decelerates or stops: its action is a steep function of
    the believed distance there, the few particle histories that explain it carry all the weight
    (ESS of 1–5 particles out of 64 or 1024), and such a trial's log-marginal estimate falls far
    short (on a simulated agent with 500 trials, one trial was 84 below at 64 particles against
    1024; ten trials held 53–75 % of the whole shortfall). Their draws then bias the score. The
    floor is a number of particles, not a share: a trial's Monte Carlo error goes with its worst
    rows' effective sample size, whatever L. The second filter is independent of the first, so
    choosing the trials by the first biases nothing.
    The draws kept are every boost-th final line from a random offset: after the last systematic
    resampling that is systematic resampling with L points (the shapes stay (N, L, ·)).
    (Sending the trials an earlier filter at a nearby θ lost straight to boost × L does not pay:
    being lost is not persistent enough. At three simulated agents' true θ (500 trials, 128
    particles), another independent filter lost 63–71 % of the trials one filter lost, and a carried
    trial costs boost first passes against 1 + boost · p.)"""
    pf = particle_filter(model, trials, theta, sigma_a, L, generator, proposal)
    if boost <= 1:
        return pf
    min_ess = pf.ess.masked_fill(~trials.mask, math.inf).amin(1)
    hard = torch.nonzero(min_ess < below).squeeze(1)
    if len(hard) == 0:
        return pf
    sub = trials.subset(hard).trimmed()
    theta_rows, sigma_rows = _trial_parameters(theta, sigma_a, hard, trials.n)
    again = particle_filter(model, sub, theta_rows, sigma_rows, boost * L, generator, proposal)
    offset = torch.randint(boost, (len(hard), 1), generator=generator, device=hard.device)
    lines = offset + boost * torch.arange(L, device=hard.device)  # (H, L)
    T1 = sub.mask.shape[1]  # the lost trials' longest: their draws past it are zero already
    obs, ess, particles = pf.obs.clone(), pf.ess.clone(), pf.particles.clone()
    obs[hard, :, :T1] = torch.gather(again.obs, 1, lines[:, :, None, None].expand(-1, -1, T1, 2))
    ess[hard] = float(boost * L)
    ess[hard, :T1] = again.ess
    particles[hard] = boost * L
    log_marginal = pf.log_marginal.clone()
    log_marginal[hard] = again.log_marginal
    return ParticleResult(log_marginal, obs, ess, particles)


def _trial_parameters(
    theta: torch.Tensor, sigma_a: torch.Tensor, idx: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """θ (D,) or (N, D) and σ_a (see motor_noise_per_trial) for the trials idx of n (shared ones as
    they are)."""
    return (
        theta[idx] if theta.dim() == 2 and theta.shape[0] == n else theta,
        sigma_a[idx] if sigma_per_trial(sigma_a, n) else sigma_a,
    )


# Trials per shard of sharded_particle_filter: 4 shards of 500 trials, enough to keep two threads
# busy while trials of every length go to each (one shard below 250 trials).
SHARD_TRIALS = 125


def sharded_particle_filter(
    model: PolicyModel,
    trials: Trials,
    theta: torch.Tensor,
    sigma_a: torch.Tensor,
    L: int,
    generator: torch.Generator | None = None,
    proposal: str = "linearised",
    boost: int = 1,
    below: float = 13.0,
    shard_trials: int | None = None,
) -> ParticleResult:
    """boosted_particle_filter (boost 1: particle_filter) on n // shard_trials shards of the trials,
    over parallel.map's threads; the same ParticleResult, in the trials' order.

    The trials' filters are independent of each other, so shards change nothing but the random
    numbers: shard k takes every k-th trial by length (each gets trials of every length, so they
    take about as long) and its own generator, seeded from `generator`. The shards depend on the
    trials alone, so the result does not depend on the number of threads. With one shard the
    filter runs on `generator` itself. shard_trials None: SHARD_TRIALS."""
    n = trials.n
    shards = n // (shard_trials or SHARD_TRIALS)
    if shards <= 1:
        return boosted_particle_filter(model, trials, theta, sigma_a, L, generator, proposal, boost, below)
    device = trials.states.device
    by_length = torch.argsort(trials.lengths, descending=True, stable=True)
    groups = [by_length[k::shards] for k in range(shards)]
    shard_gens = parallel.generators(generator, shards, device)

    def run(k: int) -> ParticleResult:
        theta_rows, sigma_rows = _trial_parameters(theta, sigma_a, groups[k], n)
        return boosted_particle_filter(
            model, trials.subset(groups[k]).trimmed(), theta_rows, sigma_rows, L, shard_gens[k], proposal, boost, below
        )

    results = parallel.map(run, range(shards))
    T1 = trials.mask.shape[1]
    log_marginal = torch.empty(n, dtype=trials.states.dtype, device=device)
    obs = torch.zeros((n, L, T1, 2), dtype=trials.states.dtype, device=device)
    ess = torch.empty((n, T1), dtype=trials.states.dtype, device=device)
    particles = torch.empty(n, dtype=torch.long, device=device)
    for idx, r in zip(groups, results):
        t1 = r.ess.shape[1]  # the shard's longest trial: past it, its rows are padding
        log_marginal[idx] = r.log_marginal
        obs[idx, :, :t1] = r.obs
        ess[idx] = r.particles.unsqueeze(1).to(ess.dtype)  # padding rows, as the filter leaves them
        ess[idx, :t1] = r.ess
        particles[idx] = r.particles
    return ParticleResult(log_marginal, obs, ess, particles)
