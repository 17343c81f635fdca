"""The intervals: two independent filters at θ̂, their per-trial scores, and 90 % Laplace intervals
from the centred cross-product information (see docs/design/laplace-intervals.md)."""

from __future__ import annotations

import math
from typing import NamedTuple, cast

import torch

from models.agent.ensemble import ActorEnsemble, spread_factor
from models.data.trials import Trials
from models.inference.filtering import paired_variance, run_filters
from models.inference.options import Z90, FitOptions
from models.inference.parameters import MOTOR_CHANNELS, Parameters
from models.inference.policy import PolicyModel
from models.inference.result import FitResult
from models.inference.scores import (
    centred_information,
    parameter_names,
    score_at_estimate,
    score_draws,
    scores_on,
    trial_scores,
)
from models.runtime import parallel

UNCERTAINTY_ROWS = 500 * 512  # trials × particles per filter of the uncertainty: bounded memory


class Filtered(NamedTuple):
    """The intervals' two independent filters at one point (see uncertainty_scores)."""

    per_trial: torch.Tensor  # (N,) the first filter's log-likelihoods
    second: torch.Tensor  # (N,) the second's
    scores: tuple[torch.Tensor, torch.Tensor]  # (N, F+1) each: the two filters' per-trial scores
    # The first filter's draws behind its scores, per chunk of trials: (trial indices, those trials,
    # their draws). What each member's score at this point is computed on (see member_scores).
    draws: tuple[tuple[torch.Tensor, Trials, torch.Tensor], ...] = ()

    def variance(self) -> float:
        """Monte Carlo variance of per_trial's sum (see paired_variance)."""
        return paired_variance(self.per_trial, self.second)


def uncertainty_scores(
    model: PolicyModel,
    trials: Trials,
    params: Parameters,
    particles: int,
    gen: torch.Generator | None,
    options: FitOptions,
) -> Filtered:
    """Two independent filters of `particles` at the current parameters: their per-trial
    log-likelihoods and per-trial scores (see laplace), run over chunks of trials so that memory
    stays bounded whatever the number of trials."""
    theta, sigma = params.theta().detach(), params.sigma().detach()
    per_trial, second, s1, s2, draws = [], [], [], [], []
    for idx in torch.split(torch.arange(trials.n), max(1, UNCERTAINTY_ROWS // particles)):
        sub = trials.subset(idx).trimmed()
        first, other = run_filters(model, sub, [(theta, sigma)] * 2, particles, gen, options)
        per_trial.append(first.log_marginal)
        second.append(other.log_marginal)
        lines = [score_draws(pf.obs, options.tuning.score_lines, gen) for pf in (first, other)]
        first_scores, second_scores = scores_on(model, sub, params, lines)
        s1.append(first_scores)
        s2.append(second_scores)
        draws.append((idx, sub, lines[0]))
    return Filtered(torch.cat(per_trial), torch.cat(second), (torch.cat(s1), torch.cat(s2)), tuple(draws))


def between_network_cov(members: torch.Tensor, info_inv: torch.Tensor) -> torch.Tensor:
    """The between-network covariance of θ̂ (P, P), from the members' summed scores at θ̂ (K, P):
    member k alone would move θ̂ by about H⁻¹ S_k (one Newton step), so the spread of those steps
    is the spread of the estimates K networks would give, and another network (the data's) lies
    (1 + 1/K) times that far (Rubin's rules: see docs/design/between-network.md)."""
    k = members.shape[0]
    steps = members.double() @ info_inv.T  # (K, P): H⁻¹ S_k
    centred = steps - steps.mean(0)
    return spread_factor(k) * centred.T @ centred / (k - 1)


def student_t_quantile(p: float, df: float) -> float:
    """The p-quantile (p > 0.5) of Student's t with `df` degrees of freedom: bisection on its CDF,
    integrated by Simpson's rule in float64 (accurate to about 1e-9 for df ≥ 1; the normal
    quantile beyond df = 1e6). Why not scipy: one quantile does not justify the dependency."""
    if df > 1e6:
        return float(torch.special.ndtri(torch.tensor(p, dtype=torch.float64)))
    log_norm = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)

    def upper_tail_from(x: float) -> float:  # P(0 < T < x), by Simpson on 4096 intervals
        grid = torch.linspace(0.0, x, 4097, dtype=torch.float64)
        density = torch.exp(log_norm - (df + 1) / 2 * torch.log1p(grid**2 / df))
        weights = torch.ones(4097, dtype=torch.float64)
        weights[1:-1:2], weights[2:-1:2] = 4.0, 2.0
        return float((weights * density).sum()) * x / (3 * 4096)

    lo, hi = 0.0, 1.0
    while 0.5 + upper_tail_from(hi) < p:
        lo, hi = hi, 2 * hi
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if 0.5 + upper_tail_from(mid) < p else (lo, mid)
    return (lo + hi) / 2


def rubin_degrees_of_freedom(within: torch.Tensor, between: torch.Tensor, members: int) -> torch.Tensor:
    """Rubin's degrees of freedom per parameter, ν = (K − 1)(1 + 1/r)² with r = between / within
    (`between` already carries the (1 + 1/K) factor): the t distribution the interval's pivot
    follows when its variance is estimated in part from only K networks (Rubin 1987, Multiple
    Imputation for Nonresponse in Surveys, eq. 3.1.6). ν → ∞ as the between part vanishes; ν → K − 1
    when it dominates (see docs/design/between-network.md)."""
    ratio = between.double() / within.double().clamp_min(1e-300)
    return (members - 1) * (1 + 1 / ratio.clamp_min(1e-12)) ** 2


def member_scores(model: PolicyModel, params: Parameters, at: Filtered) -> torch.Tensor | None:
    """(K, F+1) float64: each member's marginal score at θ̂, summed over the trials, on the first
    filter's draws: the score of the data under member k's action with the ensemble's spread (see
    docs/design/between-network.md). None for a one-network model, and for a model already under
    one member (a fit's `member`: it answers for that network, no spread is left to measure)."""
    if not isinstance(model.actor, ActorEnsemble) or model.member is not None:
        return None

    def one(k: int) -> torch.Tensor:
        view = model._replace(member=k)
        # at.draws holds at least one chunk: a tensor, not sum's start 0
        return cast(torch.Tensor, sum(trial_scores(view, sub, params, obs).sum(0) for _, sub, obs in at.draws))

    return torch.stack(parallel.map(one, range(model.actor.size)))


def laplace(
    model: PolicyModel,
    params: Parameters,
    scores: tuple[torch.Tensor, torch.Tensor],
    result: FitResult,
    monte_carlo_cov: torch.Tensor | None = None,
    members: torch.Tensor | None = None,
) -> None:
    """90 % intervals from the observed information, estimated from per-trial scores s_n (Fisher
    identity: the marginal score is the posterior mean of the complete-data score). With K networks
    (`members`: their scores at θ̂) the between-network covariance is added and each interval takes
    the t quantile of Rubin's degrees of freedom instead of the normal one (see
    rubin_degrees_of_freedom).

    The plain estimate Σ_n s_n s_nᵀ is biased upwards twice over, which made intervals too narrow:
    the Monte Carlo noise of each ŝ_n adds its variance, and away from the exact maximum the mean
    score adds N s̄ s̄ᵀ. So the scores are computed on two independent sets of posterior draws and
    the information is the symmetrised cross-product of the centred scores,
    N/(N−1) · ½ Σ_n (ŝ¹_n − s̄¹)(ŝ²_n − s̄²)ᵀ + transpose, whose expectation is free of both.
    Fit scale φ: θ itself, or ln θ for log-uniform components; plus ln σ_a (a nuisance).

    monte_carlo_cov (F+1, F+1): the Monte Carlo covariance of θ̂ itself (the estimate is an average
    of noisy iterates), added to the inverse information so the intervals carry both errors.

    And where these scores put the maximum further from θ̂ than their own Monte Carlo noise
    explains, that distance: per component the Newton step δ_j to the maximum and its Monte Carlo
    sd σ_j (score_at_estimate), b_j² = max(δ_j² − σ_j², 0) (E δ_j² = b_j² + σ_j² for a true distance
    b_j) is added to the variance (off_maximum_errors: b_j). A N(b, s²) error lies within
    ±1.645 √(s² + b²) 90 % of the time or more whatever b (89.998 % at its least, b = 0.37 s).
    Why: scoring's information is bounded below by 0.3 of the scores' plain outer product
    (denoised_information), and along the direction where the Monte Carlo share is largest
    (mostly obs_noise_w and proc_noise_w) its own eigenvalue was 0.015–0.17 at a simulated agent's
    θ (its sampling sd 0.14–0.2, so not to be trusted lower): scoring moves about a fifth of the way
    to the maximum per step along it, the
    statistic weighs what is left there by the same fifth, and fits land short of the maximum
    where the landings' Monte Carlo error does not say so. On seed 7's 20 agents of
    benchmarks.recovery (the same scores): 153 of 180 intervals held against 146, obs_noise_w 16
    of 20 against 12, the median interval 0–5 % wider (docs/design/laplace-intervals.md). (Moving
    θ̂ by the step instead adds its noise, a median 0.4–0.5 standard errors in those components at
    256 particles and up to 2.4, to every fit.)"""
    spec = model.spec
    free = params.free_idx
    phi_hat = params.phi()[:-MOTOR_CHANNELS]
    s1, s2 = scores
    info, noise_free = centred_information(s1, s2)
    if not noise_free:
        result.warnings.append(
            "the information estimate is dominated by Monte Carlo noise (too few trials or "
            "particles); intervals may be too narrow"
        )
    names = parameter_names(params)
    try:
        cov = torch.linalg.inv(info)
    except RuntimeError:
        cov = torch.linalg.pinv(info)
        result.warnings.append("the information matrix is singular; intervals use its pseudo-inverse")
    info_inv = cov
    at = result.score_at_estimate = score_at_estimate(s1, s2, cov, names)
    if monte_carlo_cov is not None:
        result.monte_carlo_errors = {
            spec.theta_names[i]: float(monte_carlo_cov[j, j].clamp_min(0).sqrt()) for j, i in enumerate(free)
        }
        cov = cov + monte_carlo_cov
    off = torch.tensor(
        [max(at["newton_step"][n] ** 2 - at["newton_step_sd"][n] ** 2, 0.0) for n in names], dtype=cov.dtype
    )  # (F+1,) b_j²: see the docstring
    result.off_maximum_errors = {spec.theta_names[i]: math.sqrt(float(off[j])) for j, i in enumerate(free)}
    cov = cov + torch.diag(off)
    quantile = [Z90] * len(free)
    if members is not None:
        between = between_network_cov(members, info_inv)
        within = cov.diagonal().clone()
        cov = cov + between
        share = between.diagonal() / cov.diagonal().clamp_min(1e-300)
        df = rubin_degrees_of_freedom(within, between.diagonal().clamp_min(0), members.shape[0])
        quantile = [student_t_quantile(0.95, float(df[j])) for j in range(len(free))]
        result.between_network = {
            "members": members.shape[0],
            "errors": {spec.theta_names[i]: float(between[j, j].clamp_min(0).sqrt()) for j, i in enumerate(free)},
            "share": {spec.theta_names[i]: float(share[j]) for j, i in enumerate(free)},
            "degrees_of_freedom": {spec.theta_names[i]: float(df[j]) for j, i in enumerate(free)},
        }
    se = cov.diagonal().clamp_min(0).sqrt()
    d = se.clamp_min(1e-300)
    corr = cov / d.unsqueeze(0) / d.unsqueeze(1)
    for j, i in enumerate(free):
        c = spec.theta[i]
        lo, hi = float(phi_hat[j] - quantile[j] * se[j]), float(phi_hat[j] + quantile[j] * se[j])
        if c.log:  # clipped to the box before exp: a barely identified noise can have se ≫ 700
            lo, hi = math.exp(max(lo, math.log(c.low))), math.exp(min(hi, math.log(c.high)))
        result.intervals[c.name] = (max(lo, c.low), min(hi, c.high))
        result.std_errors[c.name] = float(se[j])
    result.correlation = corr[: len(free), : len(free)].tolist()
    # Identifiability: near-singular directions of the correlation-normalised information matrix.
    scale = info.diagonal().clamp_min(1e-300).sqrt()
    norm_info = info / scale.unsqueeze(0) / scale.unsqueeze(1)
    evals, evecs = torch.linalg.eigh(norm_info)
    for k in range(len(evals)):
        if float(evals[k]) < 1e-3 * float(evals[-1]):
            v = evecs[:, k]
            parts = [
                f"{v[j]:+.2f}·{names[j]}"
                for j in torch.argsort(v.abs(), descending=True)[:3].tolist()
                if abs(float(v[j])) > 0.2
            ]
            result.warnings.append(
                f"weakly identified direction (relative information {float(evals[k]) / float(evals[-1]):.1e}): "
                + " ".join(parts)
            )
