"""Per-trial scores from posterior draws (Fisher identity: the marginal score is the posterior mean
of the complete-data score) and what is computed from them: the score statistic, the de-noised and
the centred information (see docs/design/denoised-information.md, docs/design/laplace-intervals.md)."""

from __future__ import annotations

import math

import torch

from models.data.trials import Trials
from models.inference.likelihood import complete_log_likelihood, standardised_noise, trial_chunks
from models.inference.parameters import MOTOR_CHANNELS, MOTOR_NAMES, Parameters
from models.inference.particle_filter import ParticleResult
from models.inference.policy import PolicyModel
from models.runtime import parallel


def trial_scores(model: PolicyModel, trials: Trials, params: Parameters, obs: torch.Tensor) -> torch.Tensor:
    """Per-trial scores (N, F+2) float64 at the current parameters: the mean over the posterior
    draws obs of ∇ complete-data log-likelihood with respect to φ (the fit scale: free θ, ln θ for
    log-uniform components, and ln σ_a per action channel). The draws enter as standardised noise (see
    likelihood.standardised_noise). Every trial gets its own copy of the parameters, so one
    backward pass per chunk of trials gives all of them."""
    free = params.free_idx
    theta_hat = params.theta().detach()
    phi_hat = params.phi()[:-MOTOR_CHANNELS].to(theta_hat.dtype)
    eps = standardised_noise(model, trials, theta_hat, obs)

    # (m, F+1) for a chunk's m trials
    def chunk_scores(chunk: tuple[torch.Tensor, Trials, torch.Tensor]) -> torch.Tensor:
        idx, sub, sub_eps = chunk
        m = len(idx)
        with torch.enable_grad():
            phi = phi_hat.expand(m, -1).clone().requires_grad_(True)
            log_sigma = params.log_sigma.detach().expand(m, -1).clone().requires_grad_(True)
            theta_m = theta_hat.expand(m, -1).clone()
            theta_m[:, free] = params.free_theta(phi)
            ll = complete_log_likelihood(model, sub, theta_m, log_sigma.exp(), sub_eps, noise=True).mean(1)
            g_phi, g_sigma = torch.autograd.grad(ll.sum(), (phi, log_sigma))
        return torch.cat((g_phi, g_sigma), -1)

    return torch.cat(parallel.map(chunk_scores, trial_chunks(trials, eps))).double()


def paired_scores(
    model: PolicyModel, trials: Trials, params: Parameters, pfs: list[ParticleResult], lines: int, gen: torch.Generator
) -> list[torch.Tensor]:
    """trial_scores on each filter's draws (at most `lines` of them a trial, see score_draws), side by
    side (each filter's chunks in turn on its thread)."""
    return scores_on(model, trials, params, [score_draws(pf.obs, lines, gen) for pf in pfs])


def scores_on(model: PolicyModel, trials: Trials, params: Parameters, draws: list[torch.Tensor]) -> list[torch.Tensor]:
    """trial_scores on each set of draws, side by side."""
    return parallel.map(lambda obs: trial_scores(model, trials, params, obs), draws)


def score_draws(obs: torch.Tensor, lines: int, gen: torch.Generator | None) -> torch.Tensor:
    """`lines` of each trial's lines of a filter's draws obs (N, L, T+1, 2) (all of them where lines
    is 0 or at least L): lines ⌊(v + j) L / lines⌋ for j < lines, v uniform per trial, every
    (L / lines)-th from a random offset where that divides. The lines are the filter's last
    systematic resampling, at points (u + k) / L of its weights, so these are systematic resampling
    with `lines` points from the same weights (each line kept with probability lines / L): the
    scores' expectation is the filter's, only their Monte Carlo noise grows (and the paired scores
    measure it). See Tuning.score_lines."""
    n, L = obs.shape[:2]
    if lines <= 0 or lines >= L:
        return obs
    v = torch.rand((n, 1), generator=gen, dtype=torch.float64)
    keep = ((v + torch.arange(lines, dtype=torch.float64)) * (L / lines)).long().clamp_max(L - 1)  # (N, lines)
    return torch.gather(obs, 1, keep[:, :, None, None].expand(-1, -1, *obs.shape[2:]))


def score_statistic(
    s1: torch.Tensor, s2: torch.Tensor, info_inv: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float, float]:
    """From per-trial scores (N, P) on two independent sets of draws and an inverse information
    (P, P): the gradient g = Σ of the mean scores, the Monte Carlo covariance C of g, H⁻¹C, the score
    statistic gᵀH⁻¹g − tr(H⁻¹C) (~0 at the maximum) and its own Monte Carlo sd there, √(2 tr((H⁻¹C)²))."""
    g = 0.5 * (s1 + s2).sum(0)
    d = s1 - s2
    noise_g = 0.25 * d.T @ d
    spread = info_inv @ noise_g
    statistic = float(g @ info_inv @ g - spread.trace())
    statistic_sd = math.sqrt(max(2.0 * float((spread @ spread).trace()), 0.0))
    return g, noise_g, spread, statistic, statistic_sd


def denoised_information(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
    """Information from per-trial scores (N, P) on two independent sets of draws.

    The cross-product ½ Σ (ŝ¹ŝ²ᵀ + ŝ²ŝ¹ᵀ) has no Monte Carlo inflation but is itself noisy, and can
    be near-singular in weak directions (one inverted step jumped to the box edge). So it is taken
    relative to the plain Σ ŝŝᵀ of the mean scores M (positive definite, inflated): with M = R Rᵀ,
    the eigenvalues of R⁻¹ (cross) R⁻ᵀ (1 − each direction's Monte Carlo share) are kept in
    [0.3, 1], so no step is more than 3.3 times M's, nor shorter (with 10 times, a 60-trial fit
    overshot the weakest direction by 80 % and took 6 iterations to come back)."""
    mean = 0.5 * (s1 + s2)
    plain = mean.T @ mean
    plain = plain + (1e-9 * float(plain.diagonal().mean()) + 1e-12) * torch.eye(plain.shape[0], dtype=plain.dtype)
    R = torch.linalg.cholesky(plain)
    cross = 0.5 * (s1.T @ s2 + s2.T @ s1)
    rel = torch.linalg.solve_triangular(R, torch.linalg.solve_triangular(R, cross, upper=False).T, upper=False)
    evals, evecs = torch.linalg.eigh(0.5 * (rel + rel.T))
    rel = evecs @ torch.diag(evals.clamp(0.3, 1.0)) @ evecs.T
    return R @ rel @ R.T


def centred_information(s1: torch.Tensor, s2: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """The observed information from per-trial scores (N, P) on two independent sets of draws: the
    symmetrised cross-product of the centred scores (see laplace), and True; or, where too few
    trials make that not positive definite, the pooled scores' (narrow-side) estimate and False."""
    n = s1.shape[0]
    c1, c2 = s1 - s1.mean(0), s2 - s2.mean(0)
    unbiased = n / max(n - 1, 1)
    info = 0.5 * (c1.T @ c2 + c2.T @ c1) * unbiased
    if n >= 2 and float(torch.linalg.eigvalsh(info).min()) > 0:
        return info, True
    c = 0.5 * (c1 + c2)
    return (c.T @ c * unbiased if n > 1 else (0.5 * (s1 + s2)).T @ (0.5 * (s1 + s2))), False


def parameter_names(params: Parameters) -> list[str]:
    return [params.spec.theta_names[i] for i in params.free_idx] + list(MOTOR_NAMES)


def score_at_estimate(s1: torch.Tensor, s2: torch.Tensor, cov: torch.Tensor, names: list[str]) -> dict:
    """How far θ̂ is from the maximum, from per-trial scores (N, P) on two independent sets of draws
    and the inverse information cov (P, P): the Newton step I⁻¹g to the maximum, in the fit scale and
    in standard errors, with its Monte Carlo standard deviation (from C, the Monte Carlo covariance
    of g, as in scoring), and the score statistic gᵀI⁻¹g − tr(I⁻¹C) (~0 ± its sd at the maximum)."""
    g, noise_g, _, statistic, statistic_sd = score_statistic(s1, s2, cov)
    step = cov @ g
    step_sd = (cov @ noise_g @ cov).diagonal().clamp_min(0).sqrt()
    se = cov.diagonal().clamp_min(1e-300).sqrt()
    return {
        "score_statistic": statistic,
        "score_statistic_sd": statistic_sd,
        "newton_step": dict(zip(names, step.tolist())),
        "newton_step_sd": dict(zip(names, step_sd.tolist())),
        "newton_step_over_se": dict(zip(names, (step / se).tolist())),
    }
