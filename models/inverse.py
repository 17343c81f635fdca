"""Inverse Rational Control by Monte Carlo EM (DESIGN §5).

    fit(ensemble, trials, options)  ->  FitResult

E-step: L observation sequences per trial drawn from p(o_{1:T} | s, a; θ_k) by the particle
filter (which also estimates the marginal log-likelihood for convergence and model comparison).
M-step: Adam on the sample average of the complete-data log-likelihood, the draws' standardised
observation noise held fixed (FitOptions.latent).
`estimator="prior-samples"` is the published variant (o drawn from O(o|s;θ) and redrawn every
iteration), kept so the two can be compared.

Parameters: free θ components live in an unconstrained space, θ_unit = tanh(z) mapped through
the prior box (so estimates never leave the ensemble's training support); σ_a through its log.
Uncertainty: observed information from the outer product of per-trial scores (Fisher identity:
the marginal score is the posterior mean of the complete-data score), in the natural scale of
each component (log scale for log-uniform ones); near-singular directions are reported.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from dataclasses import dataclass, field, replace
from typing import Callable, Mapping, NamedTuple

import torch

from models.allocator import retain_freed_memory
from models.bundle import Ensemble
from models import parallel
from models.likelihood import (CHUNK_ROWS, SATURATION, ParticleResult, PolicyModel, backward_in_chunks,
                               complete_log_likelihood, draw_chunks, prior_observations, sharded_particle_filter,
                               standardised_noise, trial_chunks)
from models.trials import Trials


Z90 = 1.6448536269514722  # standard normal quantile of 0.95: two-sided 90 % intervals


class FitCancelled(Exception):
    pass


@dataclass(frozen=True)
class FitOptions:
    # EM's particles (the E-step of the basin search, or the whole fit under adam). None: PARTICLES
    # by optimizer (see resolved); scoring and the intervals take multiples of it.
    particles: int | None = None
    estimator: str = "mcem"  # "mcem" or "prior-samples"
    # Particle proposal for o_t: "linearised" (the actor linearised in o_t) or "prior" (bootstrap).
    # Measured on 100 simulated trials: linearised with 20 particles reached a marginal likelihood
    # within 2 of the truth's in 118 s; the bootstrap with 50 was 24 below after 185 s.
    proposal: str = "linearised"
    # Each EM run's cap. None: EM_ITERATIONS by optimizer (under scoring EM only finds the basin;
    # under adam it is the whole fit). See resolved().
    max_iterations: int | None = None
    # "scoring" (the default, mcem only): EM until calm, then Fisher scoring on the marginal
    # likelihood with score and information from the E-step's posterior draws (see _scoring).
    # "adam": the classical M-step alone, Adam on the sample average with the draws held fixed.
    # None: scoring, or adam for the prior-samples estimator (it has no posterior draws to score).
    # Scoring is the default because its intervals are the ones whose calibration was measured
    # and holds up: on simulated agents (N = 200) adam's 90 % intervals held the truth 17–50 % of
    # the time and scoring's 70 %; with these defaults (benchmarks.recovery, seed 7, N = 500, see
    # PARTICLES) 144–158 of 180 on its 20 agents (80–88 %; 19 or 20 converged). The price: 8 ×
    # EM's particles in scoring, and a fit of 500 trials takes 1–4 minutes on two threads (70–254 s,
    # mean 127 s, median 120 s, on the seventh machine of the README; see score_lines).
    optimizer: str | None = None
    m_steps: int = 10  # Adam steps per M-step
    # What the M-step holds fixed (mcem): "noise", the posterior draws' standardised observation noise
    # ε, so that o = (v, w) + σ_obs(θ) ε moves with θ; or "observations", the draws o themselves.
    # Both are EM for the same likelihood (ε and o are two choices of missing data); they differ in
    # where EM crawls. With o fixed, the M-step can hardly move the observation noise the draws were
    # made at: on a simulated agent (500 trials, obs_noise_v 0.067, gain_v 2.70) EM from 8 starts
    # ended at obs_noise_v 0.35, gain_v 2.06, ln p̂ 1150 below the truth's, and called it converged.
    # With ε fixed, from the prior centre: obs_noise_v 0.069, gain_v 2.64 in 22 iterations (255 s).
    latent: str = "noise"
    lr: float = 0.05
    max_step: float = 0.25  # scoring: largest step per iteration, as a fraction of each box width
    # Scoring's own cap. (It had what EM left of max_iterations, at least average + 4: on four
    # simulated agents (500 trials) EM spent all 30, scoring's 8 did not land, and no fit converged.)
    scoring_iterations: int = 20
    # Particles of the scoring phase and of the final filter (None: 8 × particles, 128 at scoring's
    # 16, and × √(N/500) past N = 500 trials, see REFERENCE_TRIALS). The draws' O(1/L) bias moves
    # the root of the estimated score, and unlike the noise it does not average out over trials: on
    # 60 simulated trials the maximum found with 16 particles was 4.7 standard errors from the one
    # with 64, which was within its noise of zero. (At 4 × 16 = 64 on 500 trials, agents 1–5 of
    # benchmarks.recovery: gain_w held 1 of 5 intervals against 3 of 5 at 128, for 3 % less time.)
    scoring_particles: int | None = None
    # Particles of the two filters behind the intervals (and the reported log-likelihood; None:
    # 16 × particles, × √(N/500) past N = 500 trials, at most 2048: 256 at scoring's 16 up to 500
    # trials, 512 at adam's 32). The information is the cross-product of per-trial scores along
    # ancestral lines, which at few particles share their early history, and it comes out too high
    # in the noise directions: on a simulated agent (500 trials) the standard errors of proc_noise_w /
    # obs_noise_w were 0.011 / 0.013 from 128 particles, 0.022 / 0.015 from 512 and 0.021 / 0.021
    # from 1024 (the gains' and costs' alike at all three). Over 7 agents the noise parameters'
    # standard errors from 128 were a median 0.89–1.0 of those from 512, down to 0.47–0.64 on two
    # of them (coverage of the 90 % intervals 53 of 63 with either).
    uncertainty_particles: int | None = None
    # Scoring's and the intervals' filters run again with boost × their particles on the trials
    # where some row's effective sample size fell below boost_below particles (see
    # likelihood.boosted_particle_filter): the filter loses trials where the agent decelerates or
    # stops, and their draws bias the score. At the true θ of two simulated agents (500 trials),
    # the root of the score from two 128-particle filters was a squared distance of 32–95
    # (standard errors², 10 parameters; two repeats each) from that of two 2048-particle filters
    # (4.1–4.6 SE in gain_v on one); boosted (12–26 % of trials), 0.7–9.3, at 1.4–2.1 × the
    # filter's time. At 512 particles the floor boosts 4–10 % of trials, +29–37 %. 1 turns it off.
    boost: int = 4
    boost_below: float = 13.0
    # Draws per trial behind the scores of scoring and the intervals (every k-th of the filter's
    # lines, see _score_draws; 0: all). The scores' Monte Carlo noise comes from the filter, not
    # from how many of its lines are averaged. At points near two simulated agents' θ (500 trials),
    # two 128-particle filters' score pairs took 2.1–2.2 s from 32 lines against 4.1–4.7 s from all,
    # the statistic's noise term tr(H⁻¹C) 3.8–4.3 against 3.1–4.0; two 256-particle filters' took
    # 2.3–2.6 s against 6.9–7.9 s, and the standard errors came out the same within 3 %. Seed 7's
    # agents 1–10 of benchmarks.recovery (with ALONE_CHUNKS): mean 126 s per fit against 155 s,
    # scoring 5.2–10.6 s per iteration against 7.2–13.9 s, 81 of 90 intervals held against 82.
    score_lines: int = 32
    # Scoring steps on the intervals' filters where their score says θ̂ is clearly not the maximum
    # (see _refine); 0 turns it off.
    refine_iterations: int = 3
    average: int = 2  # scoring: landings averaged, from this many iterates in a row within reach of the maximum
    # Converged after `patience` consecutive iterations whose gain in the marginal log-likelihood is
    # below tol per trial or within two Monte Carlo standard errors of zero (the particle estimate's
    # noise, ~10 at 500 trials, is far above any useful tol, so a fixed tol alone never triggers).
    tol: float = 2e-3
    patience: int = 2
    fixed: Mapping[str, float] = field(default_factory=dict)
    start: Mapping[str, float] | None = None  # initial θ (the rest: the prior centre)
    # Multi-start: the best of this many short runs (see fit for the starts) is continued. 3, with
    # 2 iterations each: the configuration benchmarks.recovery measures (a single start sat in the
    # wrong basin on simulated agents, see _sensory_check, which needs more than one start).
    starts: int = 3
    start_iterations: int = 2  # EM iterations of each short run at most (they stop when calm)
    start_trials: int = 100  # the short runs use this many of the trials (all when fewer)
    # Under scoring, EM and the sensory check's runs (the basin search) use this many of the trials
    # (all when fewer; 0: all), scoring (after its approach, see scoring_approach) and the intervals
    # all of them: EM's M-steps were the fit's largest cost, and scoring, a Newton method, goes the
    # rest of the way in a few iterations. The subset holds the starts' one. (Under adam EM is the
    # whole fit and uses all the trials.) On agents 1–7 of benchmarks.recovery (seed 7, two
    # threads; the filter's μ* deduplicated too): mean 449 s per fit against 532 s, EM 71 s against
    # 102 s, 57 of 63 intervals held against 55 (with 250 trials; 150 with the cheaper basin search
    # of PARTICLES).
    em_trials: int = 150
    # Under scoring with em_trials fewer than the trials: scoring's climb first on EM's trials, up
    # to their maximum (the first iterate within reach, or the first that stalls, moved on by its
    # step; at most half of scoring_iterations), then on all of them. EM leaves the estimate far
    # below the maximum (scoring climbed 260 in 7 iterations from EM's end on a simulated agent),
    # and an iteration on 150 of 500 trials costs about 0.4 of one on all. On seed 7's agents 3–7 of
    # benchmarks.recovery, interleaved with it off: scoring on all the trials took 3–5 iterations
    # after the approach's 3–10, against 6–7 without, 239 against 294 s in all (with the stall stop,
    # agent 6's 10 approach iterations would have been 3), 40 against 35 of 45 intervals held. Seed
    # 7's 20 agents with it: mean 137 s per fit, median 111 s, 147 of 180 held (without it, on the
    # README's tenth machine: 153 s, 120 s, 149). Agent 13 ended 65 below its maximum with it,
    # where the score statistic understated the distance (see the README's eleventh machine).
    scoring_approach: bool = True
    # Multi-start only: after EM, short EM runs (on the starts' subset) from the other hypotheses
    # about how far the agent trusts its observations (see _sensory_check); 0 turns it off.
    sensory_check_iterations: int = 4
    sigma_a_start: float = 0.1
    seed: int = 0
    uncertainty: bool = True

    def resolved(self) -> FitOptions:
        """These options with the defaults that depend on other options filled in: the optimizer
        (see optimizer), EM's particles (see particles) and each EM run's cap (see max_iterations)."""
        optimizer = self.optimizer or ("adam" if self.estimator == "prior-samples" else "scoring")
        cap = self.max_iterations
        if cap is None:
            cap = EM_ITERATIONS.get(optimizer, EM_ITERATIONS["adam"])
        particles = self.particles
        if particles is None:
            particles = PARTICLES.get(optimizer, PARTICLES["adam"])
        return replace(self, optimizer=optimizer, max_iterations=cap, particles=particles)


# Each EM run's cap and EM's particles by optimizer (FitOptions.max_iterations and particles None).
# Under scoring EM only finds the basin (with 30 iterations, on four simulated agents EM spent them
# all still crawling before scoring started), and scoring and the intervals, on their own multiples
# of the particles, go the rest of the way. A cheaper basin search costs scoring little: on the 20
# agents of benchmarks.recovery (seed 7, two threads) 16 particles and 10 iterations (with em_trials
# 150, sensory_check_iterations 4 and average 2) took 145–391 s per fit, mean 224 s, against 441–459 s
# at 32 and 15 (em_trials 250, 6, 4), and held 153 of 180 intervals against 150, all converged. On
# seed 8's agents 1–10 (harder: 6 switched hypotheses) 256–899 s, mean 440 s, 74 of 90 held.
EM_ITERATIONS = {"scoring": 10, "adam": 40}
PARTICLES = {"scoring": 16, "adam": 32}
# Scoring's and the intervals' particles per EM particle (FitOptions.scoring_particles and
# uncertainty_particles None), before the √(N/500) growth past REFERENCE_TRIALS.
SCORING_FACTOR, UNCERTAINTY_FACTOR = 8, 16
PARTICLES_HELP = (f"EM's particles (default: {PARTICLES['scoring']} under scoring, whose own filters take "
                  f"{SCORING_FACTOR} × and the intervals' {UNCERTAINTY_FACTOR} ×; {PARTICLES['adam']} under adam)")


@dataclass
class FitResult:
    theta: dict[str, float]
    sigma_a: float
    log_likelihood: float  # particle estimate of ln p(actions | states; θ̂), summed over trials
    # Its Monte Carlo standard error, from the intervals' two independent filters (see
    # _paired_variance; None where no intervals were computed). AIC and BIC carry twice it.
    log_likelihood_se: float | None
    aic: float
    bic: float
    n_parameters: int
    iterations: int
    converged: bool
    trace: list[dict]
    per_trial_log_likelihood: list[float]
    # Wall seconds: fit_s (to θ̂), uncertainty_s, total_s, and per phase where it ran: starts_s, em_s,
    # sensory_check_s, scoring_s.
    timing: dict[str, float]
    free: list[str]
    fixed: dict[str, float]
    intervals: dict[str, tuple[float, float]] = field(default_factory=dict)  # 90 % Laplace
    std_errors: dict[str, float] = field(default_factory=dict)  # in the fit scale (log for log-uniform)
    monte_carlo_errors: dict[str, float] = field(default_factory=dict)  # their Monte Carlo share, same scale
    # Their share for the distance to the maximum that the intervals' own scores see beyond their
    # noise (see _laplace), same scale.
    off_maximum_errors: dict[str, float] = field(default_factory=dict)
    correlation: list[list[float]] | None = None
    warnings: list[str] = field(default_factory=list)
    bootstrap: dict | None = None
    sensory_check: dict | None = None  # the other observation-noise hypotheses, where tried
    # The marginal score at θ̂ on the uncertainty's two filters: how far from the maximum θ̂ is
    # (see _laplace), where intervals were computed.
    score_at_estimate: dict | None = None
    refinement: dict | None = None  # the scoring steps that moved θ̂ there, where taken (see _refine)

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}


class _Parameters:
    """Free θ components as unconstrained z, fixed ones held; σ_a as log σ_a."""

    def __init__(self, spec, fixed: Mapping[str, float], start: torch.Tensor, sigma_a: float, dtype):
        self.spec = spec
        for name in fixed:
            spec.index(name)  # unknown names raise
        self.fixed_idx = [spec.index(k) for k in fixed]
        self.free_idx = [i for i in range(spec.theta_dim) if i not in self.fixed_idx]
        base = start.clone().to(dtype)
        for k, v in fixed.items():
            base[spec.index(k)] = float(v)
        spec.check_theta(base)
        self.base = base
        unit = spec.theta_to_unit(base).clamp(-0.999, 0.999)
        self.z = torch.atanh(unit[self.free_idx]).clone().requires_grad_(True)
        self.log_sigma = torch.tensor(math.log(sigma_a), dtype=dtype, requires_grad=True)

    def theta(self, z: torch.Tensor | None = None) -> torch.Tensor:
        z = self.z if z is None else z
        unit = self.spec.theta_to_unit(self.base).detach().clone()
        unit = unit.index_put((torch.tensor(self.free_idx, dtype=torch.long),), torch.tanh(z))
        theta = self.spec.theta_from_unit(unit)
        # Fixed components exactly as given (no round trip through the unit map).
        if self.fixed_idx:
            idx = torch.tensor(self.fixed_idx, dtype=torch.long)
            theta = theta.index_put((idx,), self.base[idx])
        return theta

    def sigma(self) -> torch.Tensor:
        return self.log_sigma.exp()

    def log_components(self) -> torch.Tensor:
        """(F,) bool: which free components the fit scale φ takes the logarithm of."""
        return torch.tensor([self.spec.theta[i].log for i in self.free_idx])

    def phi(self) -> torch.Tensor:
        """(F+1,) float64: the fit scale, free θ (ln θ for log-uniform components) and ln σ_a."""
        theta = self.theta().detach().double()[self.free_idx]
        return torch.cat((torch.where(self.log_components(), theta.log(), theta),
                          self.log_sigma.detach().double().reshape(1)))

    def free_theta(self, phi: torch.Tensor) -> torch.Tensor:
        """The free θ components (…, F) from their fit scale φ (…, F)."""
        return torch.where(self.log_components(), phi.exp(), phi)

    def phi_box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(F,) bounds of the free components in the fit scale: the prior box."""
        low, high = (b[self.free_idx] for b in self.spec.theta_bounds(torch.float64))
        log = self.log_components()
        return torch.where(log, low.log(), low), torch.where(log, high.log(), high)

    def set_phi(self, phi: torch.Tensor) -> None:
        """Move to φ (clipped just inside the box, where tanh is still invertible)."""
        with torch.no_grad():
            theta = self.base.double().index_put((torch.tensor(self.free_idx, dtype=torch.long),),
                                                 self.free_theta(phi[:-1]))
            unit = self.spec.theta_to_unit(theta)[self.free_idx].clamp(-0.999, 0.999)
            self.z.copy_(torch.atanh(unit).to(self.z.dtype))
            self.log_sigma.copy_(phi[-1].to(self.log_sigma.dtype))


def _check_trials(ensemble: Ensemble, trials: Trials) -> None:
    if trials.n == 0:
        raise ValueError("no trials to fit")
    if not bool(trials.mask[:, 0].all()):
        raise ValueError("every trial needs its first row")
    if bool((trials.actions.abs() > 1 + 1e-6).any()):
        raise ValueError("actions must lie within [-1, 1]")


def fit(ensemble: Ensemble, trials: Trials, options: FitOptions = FitOptions(),
        progress: Callable[[dict], None] | None = None, should_cancel: Callable[[], bool] | None = None,
        dt: float | None = None) -> FitResult:
    """Maximum-likelihood θ (and σ_a) for the recorded trials, by MCEM from one or several starts.

    It uses as many CPU threads as torch has (torch.set_num_threads), for its filters' shards and
    its gradients' chunks (see models.parallel); the result does not depend on how many. progress
    and should_cancel are called from the calling thread only."""
    with parallel.threads(torch.get_num_threads()):
        return _fit(ensemble, trials, options, progress, should_cancel, dt)


def _fit(ensemble: Ensemble, trials: Trials, options: FitOptions, progress, should_cancel, dt) -> FitResult:
    spec = ensemble.spec
    if options.estimator not in ("mcem", "prior-samples"):
        raise ValueError(f"unknown estimator {options.estimator!r}; use 'mcem' or 'prior-samples'")
    options = options.resolved()
    optimizer = options.optimizer
    if optimizer not in ("scoring", "adam"):
        raise ValueError(f"unknown optimizer {optimizer!r}; use 'scoring' or 'adam'")
    if optimizer == "scoring" and options.estimator != "mcem":
        raise ValueError("the prior-samples estimator has no posterior draws to score; use optimizer='adam'")
    if options.latent not in ("noise", "observations"):
        raise ValueError(f"unknown latent {options.latent!r}; use 'noise' or 'observations'")
    if options.particles < 2:
        raise ValueError("particles must be at least 2")
    _check_trials(ensemble, trials)
    retain_freed_memory()  # the filter and the likelihood reallocate the same buffers all fit long
    dt = spec.world.dt if dt is None else dt
    model = PolicyModel(spec, ensemble.actor, dt)
    dtype = trials.states.dtype
    trials = trials.to(dtype=dtype)
    gen = torch.Generator().manual_seed(options.seed)
    t0 = time.monotonic()

    # The given θ or the prior centre, and for multi-start a Latin hypercube over the prior box (it
    # spans every component's range, which a few plain prior draws often do not).
    starts = [spec.theta_vector(options.start, dtype)]
    if options.start is not None:
        spec.check_theta(starts[0])
    if options.starts > 1:
        starts.extend(spec.stratified_theta(options.starts - 1, gen, dtype).unbind(0))
    trace: list[dict] = []
    timing: dict[str, float] = {}  # wall seconds per phase (a batch's runs share their iterations' seconds)
    # The basin search's subsets: the first trials of one random order (drawn only where one is taken).
    sizes = ([options.start_trials] if len(starts) > 1 else []) + ([options.em_trials] if optimizer == "scoring" else [])
    order = torch.randperm(trials.n, generator=gen) if any(trials.n > k > 0 for k in sizes) else None
    em_trials = _first_trials(trials, order, options.em_trials) if optimizer == "scoring" else trials
    if len(starts) > 1:
        # Multi-start: a few EM iterations from each on a subset of the trials (the choice of basin
        # needs far fewer trials than the final estimate), continue the best by marginal likelihood.
        subset = _first_trials(trials, order, options.start_trials)
        start_params = [_Parameters(spec, options.fixed, s, options.sigma_a_start, dtype) for s in starts]
        short_runs = _em_runs(model, subset, start_params, options, parallel.generators(gen, len(starts)),
                              options.start_iterations, None, should_cancel, list(range(len(starts))))
        candidates = list(zip(short_runs, start_params))
        for run, _ in candidates:  # each numbered from 1, as its start says, and reported after
            for e in run.trace:
                trace.append(e)
                if progress is not None:
                    progress(e)
        params = max(candidates, key=lambda c: c[0].log_likelihood)[1]
        timing["starts_s"] = time.monotonic() - t0
    else:
        params = _Parameters(spec, options.fixed, starts[0], options.sigma_a_start, dtype)
    # EM until its gains are lost in the Monte Carlo noise (it reaches the basin robustly), then
    # scoring from there to the maximum itself. A bootstrap refit (one explicit start at θ̂) is in
    # the basin already and goes straight to scoring.
    iterations, run, check, start_filter = 0, None, None, None
    searched = optimizer == "adam" or options.start is None or options.starts > 1  # not from θ̂ (bootstrap)
    approach = searched and optimizer == "scoring" and options.scoring_approach and em_trials.n < trials.n
    if searched:
        t = time.monotonic()
        run = _em(model, em_trials, params, options, gen, options.max_iterations, progress, should_cancel,
                  start_index=None)
        trace.extend(run.trace)
        iterations = run.iterations
        timing["em_s"] = time.monotonic() - t
        if options.starts > 1 and options.sensory_check_iterations > 0:
            t = time.monotonic()
            check, check_trace, chosen, chosen_run, start_filter = _sensory_check(
                model, em_trials if approach else trials, em_trials, subset, params, run, options, gen, progress,
                should_cancel, iterations + 1)
            trace.extend(check_trace)
            iterations += len(check_trace)
            if chosen is not None:  # another hypothesis (or the estimate after more EM) to go on from
                params, run = chosen, chosen_run
            timing["sensory_check_s"] = time.monotonic() - t
    if optimizer == "scoring":
        t = time.monotonic()
        steps = 0
        if approach:  # the sensory check's filter (start_filter) ran on EM's trials too
            climb = _scoring(model, em_trials, params, options, gen, options.scoring_iterations // 2, progress,
                             should_cancel, start_index=None, first_iteration=iterations + 1,
                             first_filter=start_filter, approach=True)
            trace.extend(climb.trace)
            iterations += climb.iterations
            steps, start_filter = climb.iterations, None  # the filter was at the approach's start
            timing["approach_s"] = time.monotonic() - t
            t = time.monotonic()
        run = _scoring(model, trials, params, options, gen, options.scoring_iterations - steps,
                       progress, should_cancel, start_index=None, first_iteration=iterations + 1,
                       first_filter=start_filter, first_step=steps + 1)
        trace.extend(run.trace)
        iterations += run.iterations
        timing["scoring_s"] = time.monotonic() - t
    converged = run.converged
    t_fit = time.monotonic() - t0

    uncertain = options.uncertainty and bool(params.free_idx)
    t1 = time.monotonic()
    refinement, refine_cov, log_likelihood_se = None, None, None
    if uncertain:  # the refinement may move θ̂ (and σ_a): read them after it
        uncertainty_particles = _uncertainty_particles(options, trials.n)
        at_estimate, refinement, refine_trace, refine_cov = _refine(
            model, trials, params, options, gen, uncertainty_particles, progress, should_cancel, iterations + 1)
        per_trial, scores = at_estimate.per_trial, at_estimate.scores
        log_likelihood_se = math.sqrt(at_estimate.variance())
        trace.extend(refine_trace)
        iterations += len(refine_trace)
    else:
        final_particles = _scoring_particles(options, trials.n) if optimizer == "scoring" else options.particles
        per_trial = _filter(model, trials, params.theta().detach(), params.sigma().detach(), final_particles, gen,
                            options).log_marginal
    theta = params.theta().detach()
    sigma_a = float(params.sigma().detach())
    k = len(params.free_idx) + 1
    n_obs = int(trials.mask.sum())
    total = float(per_trial.sum())
    result = FitResult(
        theta=spec.theta_dict(theta), sigma_a=sigma_a, log_likelihood=total, log_likelihood_se=log_likelihood_se,
        aic=2 * k - 2 * total, bic=k * math.log(n_obs) - 2 * total, n_parameters=k,
        iterations=iterations, converged=converged, trace=trace, per_trial_log_likelihood=per_trial.tolist(),
        timing={**timing, "fit_s": t_fit}, free=[spec.theta_names[i] for i in params.free_idx],
        fixed={spec.theta_names[i]: float(theta[i]) for i in params.fixed_idx}, sensory_check=check,
        refinement=refinement)
    _warn_not_converged(result, optimizer, run)
    if uncertain:
        # A refined θ̂ is one Newton landing: its Monte Carlo error replaces the optimizer's.
        _laplace(model, params, scores, result, run.monte_carlo_cov if refine_cov is None else refine_cov)
        result.score_at_estimate["particles"] = uncertainty_particles
        _warn_off_maximum(result)
        result.timing["uncertainty_s"] = time.monotonic() - t1
    result.timing["total_s"] = time.monotonic() - t0
    return result


def _first_trials(trials: Trials, order: torch.Tensor | None, n: int) -> Trials:
    """The first n trials in `order` (all of them when there are no more than n, or n is 0)."""
    return trials.subset(order[:n]).trimmed() if trials.n > n > 0 and order is not None else trials


class _Run(NamedTuple):
    log_likelihood: float  # the last particle estimate of the marginal log-likelihood
    iterations: int
    converged: bool
    trace: list[dict]
    monte_carlo_cov: torch.Tensor | None  # (F+1, F+1) of the returned estimate, where known


OBS_NOISE = ("obs_noise_v", "obs_noise_w")
TWIN_UNIT = 0.75  # the other hypotheses start three quarters of the way out in their half of the range


def _sensory_twins(spec, params: _Parameters, options: FitOptions) -> list[_Parameters]:
    """The current estimate with the free observation-noise components moved into every other
    combination of halves of their prior ranges (unit coordinates ±0.75), everything else as
    estimated: with both free, the three regimes (low, high), (high, low), (high, high) around an
    estimate in the (low, low) one; none when both are fixed."""
    moved = [i for i in (spec.index(n) for n in OBS_NOISE) if i in params.free_idx]
    unit = spec.theta_to_unit(params.theta().detach())
    own = tuple(float(unit[i]) > 0 for i in moved)
    twins = []
    for halves in itertools.product((False, True), repeat=len(moved)):
        if halves == own:
            continue
        u = unit.clone()
        for i, high in zip(moved, halves):
            u[i] = TWIN_UNIT if high else -TWIN_UNIT
        twins.append(_Parameters(spec, options.fixed, spec.theta_from_unit(u), float(params.sigma().detach()),
                                 u.dtype))
    return twins


def _sensory_check(model, comparison_trials: Trials, em_trials: Trials, subset: Trials, params: _Parameters,
                   estimate_run: _Run, options: FitOptions, gen, progress, should_cancel, first_iteration: int):
    """Try the other hypotheses about the agent's trust in its observations; keep the best.

    Behaviour can often be explained two ways: the agent trusts its observations (low observation
    noise) with one set of believed gains, or it ignores them and relies on its internal model (high
    observation noise) with another. Between the two lies a valley of the likelihood that EM does not
    cross: on a simulated agent (500 trials, obs_noise_v 0.82, obs_noise_w 0.44, gain_v 1.89) EM
    from 3 starts ended at obs_noise_v 0.07, gain_v 1.80, ln p̂ 1680 below the truth's (its 90 %
    interval 104 standard errors off). The two components need not agree, so each other
    combination of halves is tried (_sensory_twins): a short EM run on the multi-start subset from
    there, then one particle filter on EM's trials (em_trials) at its end. The best of them goes on
    by EM on those (up to max_iterations), and replaces the estimate when its marginal
    log-likelihood on comparison_trials and the scoring particles (boosted, see _filter) is higher
    by more than twice the Monte Carlo standard error of the difference. comparison_trials are the
    trials the fit goes on with, so that the winner's filter is scoring's first: EM's under
    scoring's approach (the comparison on all 500 of a simulated agent's trials took 6 s of the
    check's 35, and the approach used 150 of them), else all of them. Where the estimate's own EM
    run (estimate_run) had not converged, it goes on by as many iterations, in one batch with the
    hypothesis's run (see _em_runs), before the two are compared: on another simulated agent a
    hypothesis won only by its extra iterations (135 above an estimate EM's 15 had left short), and
    the fit that followed it held 2 of 9 intervals, 9 of 9 without. (It went on only where the
    hypothesis had won against the estimate as it was, then the two were compared again: on seed
    8's agents 1–5 of benchmarks.recovery that was every time, one EM run after the other and a
    third filter.) The hypothesis's continued run goes on to max_iterations even when calm: at EM's
    16 particles two calm iterations are no sign of a maximum. On seed 7's agent 16 of
    benchmarks.recovery (the agent below) it fell calm after 4 (gains 21 and −7, se 12) and lost by
    149; run on, its iterations gained 75, 161, −210, 27, −35 and 194 (the se is far below their
    real spread), it won by 181, and the fit held 8 of 9 intervals against 2 (ln p̂ 11603 against
    11329; the truth's 11592–11600 by two 256-particle boosted filters).

    Why not compare the short runs themselves: on a simulated agent (500 trials, gain_w 1.08,
    proc_noise_w 0.72, obs_noise_w 0.10) EM ended at 1.54, 0.21, 0.28, 170 below the truth's
    log-likelihood on 128 particles. The short run from the low-noise half was the best hypothesis
    but still 740 below the estimate (at 128 particles; 1170 at EM's 32, whose bias differs between
    the two regimes by hundreds), and it took EM on all the trials to end 120 above it, next to the
    truth. Returns (the outcome, or None where both observation noises are fixed; the runs' trace;
    the parameters and EM run to continue from, the hypothesis's or the continued estimate's, or
    None, None where the estimate stands as it was; and the scoring-particle filter at the point the
    fit goes on from, which _scoring takes as its first)."""
    spec = model.spec
    twins = _sensory_twins(spec, params, options)
    if not twins:
        return None, [], None, None, None

    starts = [spec.theta_dict(twin.theta().detach()) for twin in twins]
    run_gens = parallel.generators(gen, len(twins))
    shorts = _em_runs(model, subset, twins, options, run_gens, options.sensory_check_iterations, None,
                      should_cancel, [None] * len(twins), phases=["sensory check"] * len(twins))

    def end_filter(j: int) -> float:  # each hypothesis's marginal log-likelihood on EM's trials
        pf = sharded_particle_filter(model, em_trials, twins[j].theta().detach(), twins[j].sigma().detach(),
                                     options.particles, run_gens[j], options.proposal)
        return float(pf.log_marginal.sum())

    ends = parallel.map(end_filter, range(len(twins)))
    trace, tried = [], []

    def number_on(entries: list[dict]) -> None:
        """Side-by-side runs' entries: numbered on from the fit's trace, then reported."""
        for e in entries:
            e["iteration"] = first_iteration + len(trace)
            trace.append(e)
            if progress is not None:
                progress(e)

    for j, short in enumerate(shorts):
        for e in short.trace:
            e["hypothesis"] = j
        number_on(short.trace)
        tried.append({"start": starts[j], "end": spec.theta_dict(twins[j].theta().detach()),
                      "log_likelihood": ends[j]})
    best = max(range(len(twins)), key=lambda j: tried[j]["log_likelihood"])
    ours_run = None
    if estimate_run.converged:  # the hypothesis's run alone, numbered and reported as it goes
        run = _em(model, em_trials, twins[best], options, gen, options.max_iterations, progress, should_cancel,
                  start_index=None, first_iteration=first_iteration + len(trace), phase="sensory check",
                  stop_when_calm=False)
        trace.extend(run.trace)
    else:  # the hypothesis's run and the estimate's (the caller's params) in one batch
        run, ours_run = _em_runs(model, em_trials, [twins[best], params], options, parallel.generators(gen, 2),
                                 options.max_iterations, None, should_cancel, [None, None],
                                 phases=["sensory check", "em"], stop_when_calm=[False, True])
    for e in run.trace:
        e["hypothesis"], e["continued"] = best, True
    if ours_run is not None:
        number_on(run.trace + ours_run.trace)
    particles = _scoring_particles(options, comparison_trials.n)

    points = [(p.theta().detach(), p.sigma().detach()) for p in (params, twins[best])]
    ours_pf, theirs_pf = _filters(model, comparison_trials, points, particles, gen, options)
    (ours, ours_variance), (theirs, theirs_variance) = (
        (float(pf.log_marginal.sum()), _log_marginal_variance(pf, comparison_trials)) for pf in (ours_pf, theirs_pf))
    difference_se = math.sqrt(ours_variance + theirs_variance)
    continued = {"hypothesis": best, "iterations": run.iterations, "converged": run.converged,
                 "end": spec.theta_dict(twins[best].theta().detach()), "particles": particles,
                 "trials": comparison_trials.n,
                 "log_likelihood": theirs, "estimate_log_likelihood": ours, "difference_se": difference_se}
    if ours_run is not None:
        continued["estimate_continued"] = {"iterations": ours_run.iterations, "converged": ours_run.converged}
    switched = theirs > ours + 2.0 * difference_se
    outcome = {"hypotheses": tried, "best": best, "continued": continued, "switched": switched}
    if switched:
        return outcome, trace, twins[best], run, theirs_pf
    if ours_run is not None:
        return outcome, trace, params, ours_run, ours_pf
    return outcome, trace, None, None, ours_pf


def _scoring(model, trials: Trials, params: _Parameters, options: FitOptions, gen, max_iterations, progress,
             should_cancel, start_index, first_iteration: int = 1, first_filter: ParticleResult | None = None,
             approach: bool = False, first_step: int = 1) -> _Run:
    """Fisher scoring on the marginal log-likelihood ℓ(φ) = Σ_n ln p(a_n | s_n; φ).

    Each iteration: the particle filter at φ_k gives ℓ̂(φ_k) and posterior draws; the per-trial
    scores s_n (Fisher identity: ∇ℓ_n is the posterior mean of the complete-data score) give the
    gradient g = Σ s_n and the BHHH information H = Σ s_n s_nᵀ; φ_{k+1} = φ_k + H⁻¹g.

    Why not EM's M-step alone: EM moves each direction by a fraction of the remaining distance per
    iteration (rate = the fraction of missing information, largest along the observation noise,
    most of all with the draws o held fixed: their complete-data information is that of N·T observed
    draws) and its gains fall under the Monte Carlo noise before the maximum: fits stopped 1–10 %
    off along flat directions. Scoring uses the observed information, so near the maximum it converges
    in a few iterations whatever the missing information. (Far from it the BHHH information is
    inflated by the misfit: the basin search runs EM first, see fit.)

    Monte Carlo noise: each iteration runs two independent filters of L particles; g is the mean of
    their scores and H is the noise-free cross-product of the two sets, kept within [0.3, 1] of the
    plain Σ ŝ_n ŝ_nᵀ of the mean scores (see _denoised_information). The plain one, inflated by each
    ŝ_n's Monte Carlo variance, shortened both the steps and the statistic by the Monte Carlo share:
    on 60 trials a fit "converged" while still drifting 2 standard errors short of the maximum. The
    two sets' difference estimates the Monte Carlo covariance of g, C = ¼ Σ (ŝ¹_n − ŝ²_n)(…)ᵀ, so
    the score statistic gᵀH⁻¹g − tr(H⁻¹C) measures the remaining distance (in squared standard
    errors, ~0 at the maximum), and H⁻¹CH⁻¹ is the Monte Carlo covariance of each step's landing.
    Given first_filter (the sensory check's filter of L particles at this very φ), the first
    iteration takes it as one of its two: one filter fewer. Each iterate's gain in ℓ̂ over the last
    is judged against the Monte Carlo error the two filters' per-trial disagreement gives
    (_paired_variance; the weights' own estimate is 1.4–10 × too small): on benchmarks.recovery's
    seed 7 and 8 (20 agents each) 152 and 154 of 180 intervals held against 148 and 153 with the
    weights', in a mean 56.6 and 53.1 s per fit against 57.7 and 59.6 s (fewer gains taken for
    more than the statistic said was left, see _gained_beyond_reach). Of the 15 fits it changed
    (seed 7's agent 13 aside, see _noise_spiked), ln p̂ at the estimate rose by 6.5–24 on seven,
    fell by 9 and 17 on two and by 108 on seed 8's agent 6 (7 of 9 held against 8), and moved by
    less than 5 on the rest (a filter's own error there is 5–10).

    σ_a (a nuisance) takes the exact EM update for a Gaussian instead, σ² ← σ² (1 + g_σ / n_a) with
    g_σ the score of ln σ_a and n_a the unsaturated action components: BHHH's step in a scale
    parameter shrinks by the squared misfit, so a start with σ_a far below the residuals would crawl,
    and with it every θ step (they scale with σ_a²).

    Each θ step is capped at max_step of the box width per coordinate. The fit lands on the mean of
    the steps' results from `average` consecutive iterates within reach (statistic below 1 plus
    twice its own Monte Carlo standard deviation: about one standard error from the maximum as far
    as the noise can tell; after a landing, beyond where its own Monte Carlo error puts the next
    iterate, see _within_reach; not where the step into it gained more than the last statistic
    said was left, see _gained_beyond_reach; nor where that sd is far above the run's, see
    _noise_spiked); an iterate out of reach drops the landings so far.
    Near the maximum each step lands on it plus Monte Carlo noise, and their mean shrinks that
    noise. (Landing at statistic < number of parameters averaged iterates still drifting along the
    weakest direction: on 60 trials that ended 2 standard errors short of the maximum; < 1 alone
    was rarely met twice, the statistic's noise being about ±3 there. The landings used to begin
    one iterate later, at the second in a row within reach: on seed 8's agents 1–3 of
    benchmarks.recovery 6, 6 and 10 scoring iterations against 5, 5 and 9 now, and 36 of 45
    intervals held on agents 1–5 either way.)

    approach: stop at the first iterate within reach (by the same tests), moved on by its step (a
    subset's maximum, see FitOptions.scoring_approach), converged then meaning reached; or, not
    converged, at the first that gained no more than twice the Monte Carlo standard error of its
    gain, moved on as well: on a simulated agent's 150 trials the statistic sat at 7–13 with an sd
    of 0.3–0.8 for 8 iterations gaining −6 to 4 (a maximum the box cuts off does not come within
    reach), while all 500 trials came within reach in two steps. Entries are numbered from
    first_step and marked "approach"."""
    lo, hi = params.phi_box()
    cap = options.max_step * (hi - lo)
    unsaturated = _unsaturated(trials)
    # All of it on the scoring particles. (An approach on EM's 32 with a switch once within reach
    # was no cheaper: Monte Carlo noise inflates the plain information that bounds the steps, and on
    # a simulated agent with 500 trials it took 12 iterations to get within reach against 6.)
    particles = _scoring_particles(options, trials.n)
    trace: list[dict] = []
    landed: list[tuple[torch.Tensor, torch.Tensor]] = []  # (φ landed on, its Monte Carlo covariance)
    previous = None  # (ℓ̂, its Monte Carlo variance, score statistic, its sd) of the last iterate
    landing_noise = None  # (tr(H⁻¹C), the statistic's sd) of the last iterate where it landed: see _within_reach
    sds: list[float] = []  # the score statistic's Monte Carlo sd at each iterate so far: see _noise_spiked
    ll, it = -math.inf, 0
    for it in range(1, max_iterations + 1):
        if should_cancel is not None and should_cancel():
            raise FitCancelled("fit cancelled")
        t_it = time.monotonic()
        theta, sigma = params.theta().detach(), params.sigma().detach()
        if it == 1 and first_filter is not None:  # one filter to run: its shards side by side
            pfs = [first_filter, _filter(model, trials, theta, sigma, particles, gen, options)]
        else:
            pfs = _filters(model, trials, [(theta, sigma)] * 2, particles, gen, options)
        ll = 0.5 * sum(float(pf.log_marginal.sum()) for pf in pfs)
        noise = 0.5 * _paired_variance(pfs[0].log_marginal, pfs[1].log_marginal)  # of the two filters' mean
        phi = params.phi()
        s1, s2 = _paired_scores(model, trials, params, pfs, options.score_lines, gen)  # (N, F+1) each
        info = _denoised_information(s1, s2)
        info_inv = torch.linalg.inv(info)
        g, _, spread, statistic, statistic_sd = _score_statistic(s1, s2, info_inv)
        new = _scoring_step(phi, g, info, cap, (lo, hi), unsaturated)
        # score_noise: tr(H⁻¹C), what the statistic subtracts for the noise in g; it is also the
        # expected statistic one Newton step on (where the landing's own error H⁻¹CH⁻¹ puts it).
        entry = {"iteration": first_iteration + it - 1, "phase": "scoring", "step": first_step + it - 1,
                 "trials": trials.n, "log_likelihood": ll, "theta": model.spec.theta_dict(theta),
                 "sigma_a": float(sigma), "start": start_index,
                 "ess_min": min(float(pf.ess[trials.mask].min()) for pf in pfs),
                 "score_statistic": statistic, "score_statistic_sd": statistic_sd,
                 "score_noise": float(spread.trace()), "particles": particles, "seconds": time.monotonic() - t_it,
                 **({"approach": True} if approach else {})}
        if previous is not None:
            entry["gain"], entry["gain_se"] = ll - previous[0], math.sqrt(noise + previous[1])
        within_reach = _within_reach(statistic, statistic_sd, landing_noise)
        if within_reach and previous is not None and _gained_beyond_reach(entry, *previous[2:]):
            within_reach = False
            entry["gained_beyond_reach"] = True  # before progress sees the entry
        sds.append(statistic_sd)
        if within_reach and _noise_spiked(sds):
            within_reach = False
            entry["noise_spiked"] = True
        trace.append(entry)
        if progress is not None:
            progress(entry)
        previous = (ll, noise, statistic, statistic_sd)
        if approach:
            params.set_phi(new)
            stalled = "gain" in entry and entry["gain"] < 2.0 * entry["gain_se"]  # see the docstring
            if within_reach or stalled:
                return _Run(ll, it, within_reach, trace, None)
            continue
        if within_reach:
            landed.append((new, spread @ info_inv))  # H⁻¹CH⁻¹
            landing_noise = (entry["score_noise"], statistic_sd)
        else:
            landed.clear()  # out of reach (or thrown out by a filter's bad draw): land again from within
            landing_noise = None
        if len(landed) >= options.average:
            break
        params.set_phi(new)
    converged = len(landed) >= options.average
    monte_carlo_cov = None
    if landed:
        params.set_phi(torch.stack([x for x, _ in landed]).mean(0))
        # Mean of k landings, each the maximum plus its own (independent) Monte Carlo error.
        monte_carlo_cov = torch.stack([c for _, c in landed]).mean(0) / len(landed)
    return _Run(ll, it, converged, trace, monte_carlo_cov)


def _within_reach(statistic: float, statistic_sd: float, landing: tuple[float, float] | None) -> bool:
    """Whether an iterate of _scoring is within reach of the maximum: its score statistic below
    1 + 2 sd; or, right after a landing (the last iterate's tr(H⁻¹C) and statistic sd, else None),
    below 1 + tr(H⁻¹C)_last + 2 √(sd² + sd_last²).

    A Newton step from next to the maximum lands on it plus the step's Monte Carlo error H⁻¹δg
    (δg ~ N(0, C)), so the next iterate's distance, which its statistic estimates, is the last
    tr(H⁻¹C) on average, spread by about the last sd. With the bare 1 + 2 sd a third or more of the
    iterates one step from a landing are out of reach by that noise alone (34–40 % for a quadratic
    log-likelihood of 10 parameters with tr(H⁻¹C) 4), each dropping the landing: on seed 7's agents
    1–9 of benchmarks.recovery 3 of the 12 iterates after one within reach (statistics 3.2, 9.4 and
    5.0 with sds of 0.9, 3.8 and 1.3 after floors of 1.1, 4.4 and 2.7), which cost 2, 4 and 2 more
    iterations on all the trials; with the allowance 38 iterations on all the trials against 46 and
    72 of 81 intervals held against 74 (seed 7's 20 agents: mean 116 s per fit, 146 of 180 held, see
    the README's twelfth machine). The first landing keeps the bare test: with the allowance
    everywhere (the statistic's sd is 4–7 on 500 trials at 128 particles, so it was 10–20) scoring
    and the approach stopped from iterates still far out (agent 7 landed from a statistic of 14.6),
    and agents 1–9 held 67 of 81 intervals."""
    if landing is None:
        return statistic < 1.0 + 2.0 * statistic_sd
    landing_noise, landing_sd = landing
    return statistic < 1.0 + landing_noise + 2.0 * math.sqrt(statistic_sd ** 2 + landing_sd ** 2)


def _gained_beyond_reach(entry: dict, last_statistic: float, last_sd: float) -> bool:
    """Whether the step into this iterate of _scoring (its entry's gain and gain_se) gained more
    log-likelihood than the last iterate's score statistic said was left to gain: half the statistic
    (ℓ(φ*) − ℓ(φ) = ½ gᵀH⁻¹g for a quadratic log-likelihood), beyond twice the Monte Carlo sd of the
    two (√(gain_se² + (½ sd)²)).

    The statistic uses the scores' outer product as the curvature, and far from the maximum that
    overstates it (it carries the spread of the trials' own curvatures), so the statistic
    understates the distance: on seed 7's agent 13 of benchmarks.recovery an iterate at statistic
    7.8 ± 7.2 (within reach: a landing) was followed by a gain of 37 ± 6 to one at 17 ± 4 (within
    reach after a landing), and scoring stopped there, about 70 below the maximum, holding 2 of 9
    intervals. The gains are measured by the filters' marginal likelihoods, which do not depend on
    that curvature. On seed 7's 20 agents 6 fits then ended 5–22 higher in log-likelihood, for 112
    scoring iterations on all the trials against 93 (the README's thirteenth machine); agent 13's
    own filters lose trials at every iterate, and it ended where it had."""
    if "gain" not in entry:
        return False
    return entry["gain"] - 0.5 * last_statistic > 2.0 * math.sqrt(entry["gain_se"] ** 2 + 0.25 * last_sd ** 2)


# How many times the median of a scoring run's statistic sds an iterate's may be and still land.
NOISE_SPIKE = 3.0


def _noise_spiked(sds: list[float]) -> bool:
    """Whether the last of a scoring run's score-statistic sds (one per iterate so far) is more than
    NOISE_SPIKE times their median: the two filters then disagree on a few lost trials' scores far
    beyond the rest, C is their disagreement, and the reach test, statistic < 1 + 2 sd, is vacuous.
    Such an iterate does not land. On seed 7's agent 13 of benchmarks.recovery scoring landed from
    an iterate at 45.0 ± 25.7 (the run's median sd 6.4; its tr(H⁻¹C) 22.7 against 5–12) and ended
    157 below the truth in ln p̂ by 2048-particle filters, holding 1 of 9 intervals, and said it had
    converged. With this test it spends scoring's cap and says it did not converge (115 s against
    103; ln p̂ 13 795 against 13 692; 4 of 9 held). The next largest ratios over those 20 agents'
    168 iterates and seed 8's 20 were 2.2–2.7, so no other fit of the 40 changed. (Those were
    iterates within reach too: 2.6 and 2.7 where scoring landed, on fits that held 8 and 7 of 9,
    2.2–2.5 where an approach stopped; at 2 the test would have changed four fits that mostly
    did well.)"""
    return sds[-1] > NOISE_SPIKE * statistics.median(sds)


def _unsaturated(trials: Trials) -> int:
    """How many recorded action components are inside the joystick's bounds (σ_a's data)."""
    return int(((trials.actions.abs() < SATURATION) & trials.mask.unsqueeze(-1)).sum())


def _scoring_step(phi: torch.Tensor, g: torch.Tensor, info: torch.Tensor, cap: torch.Tensor,
                  box: tuple[torch.Tensor, torch.Tensor], unsaturated: int) -> torch.Tensor:
    """One step of _scoring from φ (F+1,) with score g and information (F+1, F+1): Newton in θ,
    each coordinate capped at cap and the result kept in the box; the EM update for ln σ_a."""
    step_theta = g[:0]
    if len(g) > 1:
        step_theta = torch.linalg.solve(info[:-1, :-1], g[:-1])
        step_theta = step_theta * min(1.0, float((cap / step_theta.abs().clamp_min(1e-300)).min()))
    step_sigma = 0.5 * math.log(min(4.0, max(0.25, 1.0 + float(g[-1]) / max(unsaturated, 1))))
    new = phi + torch.cat((step_theta, torch.tensor([step_sigma], dtype=phi.dtype)))
    new[:-1] = torch.maximum(torch.minimum(new[:-1], box[1]), box[0])
    return new


def _score_statistic(s1: torch.Tensor, s2: torch.Tensor, info_inv: torch.Tensor):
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


def _denoised_information(s1: torch.Tensor, s2: torch.Tensor) -> torch.Tensor:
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


# The draws' O(1/L) bias per trial adds up over the N trials (O(N/L) in the summed score) while the
# standard errors shrink like 1/√N, so at a fixed L the bias moves θ̂ by O(√N/L) standard errors. Past
# this many trials the scoring and the intervals' particles grow like √N, which keeps that share where
# it is at this N. On 3 simulated agents at N = 1000 (128 / 512 particles against 181 / 724): 16
# against 17 of 27 intervals held, one more refinement reached the maximum, 26 % more wall time.
REFERENCE_TRIALS = 500


def _trials_factor(n_trials: int) -> float:
    return max(1.0, math.sqrt(n_trials / REFERENCE_TRIALS))


def _scoring_particles(options: FitOptions, n_trials: int) -> int:
    return options.scoring_particles or round(SCORING_FACTOR * options.particles * _trials_factor(n_trials))


def _uncertainty_particles(options: FitOptions, n_trials: int) -> int:
    return options.uncertainty_particles or min(round(UNCERTAINTY_FACTOR * options.particles * _trials_factor(n_trials)), 2048)


def _em(model, trials, params: _Parameters, options: FitOptions, gen, max_iterations, progress, should_cancel,
        start_index, first_iteration: int = 1, phase: str = "em", stop_when_calm: bool = True) -> _Run:
    """EM from params (moved in place) on trials, with the threads to itself: _em_runs of one run."""
    return _em_runs(model, trials, [params], options, [gen], max_iterations, progress, should_cancel,
                    [start_index], first_iteration, [phase], [stop_when_calm])[0]


def _em_runs(model, trials, runs: list[_Parameters], options: FitOptions, gens: list[torch.Generator],
             max_iterations, progress, should_cancel, start_indices: list[int | None], first_iteration: int = 1,
             phases: list[str] | None = None, stop_when_calm: list[bool] | None = None) -> list[_Run]:
    """EM from each of runs (moved in place) on the same trials, each run as it would go alone (its
    own generator, Adam, trace and stop) but their M-steps in one batch: θ and σ_a a row per trial.
    stop_when_calm (default all True): per run, whether it stops once converged (see FitOptions.tol)
    or goes on to max_iterations, its converged flag then telling whether it was calm at the end.

    The multi-start's and the sensory check's short runs and its continued pair are independent
    fits of the same trials. Side by side, one a thread, the small ops of each held the GIL part of
    the time; batched, every gradient evaluation is one set of larger ops for all of them, in at
    least ALONE_CHUNKS chunks. Three short runs (100 simulated trials, 16 particles, a filter and 10
    M-step gradients each) took 2.76–3.33 s side by side on two threads and 2.19–2.23 s batched.
    Adam is elementwise, so one optimizer per run is the same as one over their stacked parameters;
    a run that has converged leaves the batch (unless it goes on, see stop_when_calm). Each
    iteration's filters (one per run, its own generator) run side by side. Entries report the
    iteration's seconds, shared by the batch."""
    phases = phases or ["em"] * len(runs)
    stop_when_calm = stop_when_calm or [True] * len(runs)
    opts = [torch.optim.Adam([p.z, p.log_sigma], lr=options.lr) for p in runs]
    mcem = options.estimator == "mcem"
    non_centred = mcem and options.latent == "noise"
    n = trials.n
    tol = options.tol * n
    traces: list[list[dict]] = [[] for _ in runs]
    last: list[tuple[float, float] | None] = [None] * len(runs)
    calm = [0] * len(runs)
    ll = [-math.inf] * len(runs)
    converged = [False] * len(runs)
    batch_trials, batch_of = None, None
    for it in range(1, max_iterations + 1):
        active = [r for r in range(len(runs)) if not (converged[r] and stop_when_calm[r])]
        if not active:
            break
        if should_cancel is not None and should_cancel():
            raise FitCancelled("fit cancelled")
        t_it = time.monotonic()
        thetas = [runs[r].theta().detach() for r in active]
        sigmas = [runs[r].sigma().detach() for r in active]

        def e_step(k: int) -> tuple[ParticleResult, torch.Tensor]:
            r = active[k]
            pf = sharded_particle_filter(model, trials, thetas[k], sigmas[k], options.particles, gens[r],
                                         options.proposal)
            if not mcem:
                return pf, prior_observations(model, trials, thetas[k], options.particles, gens[r])
            return pf, standardised_noise(model, trials, thetas[k], pf.obs) if non_centred else pf.obs

        steps = parallel.map(e_step, range(len(active)))
        if batch_of != active:  # the runs' trials one after the other (each run's draws are its own)
            batch_trials = trials if len(active) == 1 else trials.subset(torch.arange(n).repeat(len(active)))
            batch_of = active
        # The M-step's draws are fixed: their tree is built once.
        chunks = draw_chunks(batch_trials, torch.cat([obs for _, obs in steps]),
                             _em_chunk_rows(batch_trials.n, options.particles))
        if len(active) == 1:
            theta_fn, sigma_fn = runs[active[0]].theta, runs[active[0]].sigma
        else:
            def theta_fn() -> torch.Tensor:  # (R·n, D)
                return torch.cat([runs[r].theta().expand(n, -1) for r in active])

            def sigma_fn() -> torch.Tensor:  # (R·n,)
                return torch.cat([runs[r].sigma().expand(n) for r in active])
        for _ in range(options.m_steps):
            for r in active:
                opts[r].zero_grad(set_to_none=True)
            backward_in_chunks(model, chunks, theta_fn, sigma_fn, -1.0 / n, noise=non_centred)  # ascend Q / n
            for r in active:
                opts[r].step()
        seconds = time.monotonic() - t_it
        for k, r in enumerate(active):
            pf = steps[k][0]
            ll[r] = float(pf.log_marginal.sum())
            noise = _log_marginal_variance(pf, trials)
            entry = {"iteration": first_iteration + it - 1, "phase": phases[r], "trials": n,
                     "log_likelihood": ll[r], "theta": model.spec.theta_dict(thetas[k]),
                     "sigma_a": float(sigmas[k]), "start": start_indices[r],
                     "ess_min": float(pf.ess[trials.mask].min()), "seconds": seconds}
            if last[r] is not None:
                gain = ll[r] - last[r][0]
                se = math.sqrt(noise + last[r][1])  # the two estimates are independent
                entry["gain"], entry["gain_se"] = gain, se
                # Calm: no gain beyond the noise, and no loss far beyond it either (a fixed number of
                # Adam steps can overshoot: after a switch to another sensory hypothesis one M-step
                # lost 2500, and counting that as calm stopped EM there). Losses of 2–3 se are common
                # near the maximum (the variance estimate is on the low side): 5 se, or a run never
                # settles.
                calm[r] = calm[r] + 1 if -(tol + 5.0 * se) <= gain <= max(tol, 2.0 * se) else 0
            traces[r].append(entry)
            if progress is not None:
                progress(entry)
            converged[r] = calm[r] >= options.patience
            last[r] = (ll[r], noise)
    return [_Run(ll[r], len(traces[r]), converged[r], traces[r], None) for r in range(len(runs))]


# M-step chunks of an EM batch (_em_runs), at least: on EM's 150 trials × 16 particles CHUNK_ROWS
# makes one, and one thread sat idle through EM and the sensory check's continued run. With two,
# an EM iteration on 150 simulated trials took 1.50–1.57 s against 1.78–1.96 s on two threads
# (three runs of 6 iterations each, interleaved; the filter's shards did not pay there, small ops:
# 0.33–0.35 s against 0.29–0.32 s). A constant, not the number of threads, so that the results do
# not depend on it.
ALONE_CHUNKS = 2


def _em_chunk_rows(n_trials: int, particles: int) -> int:
    """Trials × particles per M-step chunk of an EM batch: at least ALONE_CHUNKS chunks."""
    return min(CHUNK_ROWS, -(-n_trials // ALONE_CHUNKS) * particles)


def _filter(model, trials: Trials, theta: torch.Tensor, sigma: torch.Tensor, particles: int, gen,
            options: FitOptions, shard_trials: int | None = None) -> ParticleResult:
    """The filter of scoring, the intervals and the final log-likelihood: `particles`, and
    options.boost × as many on the trials it loses. (EM and the sensory check, which look for the
    basin, keep the plain filter: at EM's 16 or 32 particles the floor would boost most trials.)
    shard_trials: as sharded_particle_filter's."""
    return sharded_particle_filter(model, trials, theta, sigma, particles, gen, options.proposal, options.boost,
                                   options.boost_below, shard_trials)


def _filters(model, trials: Trials, points: list[tuple[torch.Tensor, torch.Tensor]], particles: int, gen,
             options: FitOptions) -> list[ParticleResult]:
    """_filter at each (θ, σ_a) of points, the filters side by side over parallel.map's threads:
    each filter is one piece on all the trials, with its own generator (seeded from gen), so the
    results do not depend on the threads. Scoring, the sensory check's comparison and the intervals
    run their filters in pairs. A filter's shards pay its per-row overhead (about a thousand small ops
    a row) once each: on 500 simulated trials at 128 particles one filter took 4.5–5.0 s on one
    thread and its 4 shards 5.4–6.8 s, and two filters side by side 6.6–7.7 s on two threads against
    8.2–9.1 s for the two sharded filters one after the other."""
    gens = parallel.generators(gen, len(points))
    return parallel.map(lambda k: _filter(model, trials, *points[k], particles, gens[k], options,
                                          shard_trials=trials.n), range(len(points)))


def _paired_variance(a: torch.Tensor, b: torch.Tensor) -> float:
    """Monte Carlo variance of one filter's summed log-likelihood from two independent filters'
    per-trial ones a, b (N,): ½ Σ_n (a_n − b_n)² (the trials' filters are independent).

    The weights' own estimate (_log_marginal_variance) misses the variance that resampling carries
    along the ancestral lines. At 20 simulated agents' estimates (benchmarks.recovery, seed 7, two
    256-particle filters) this one's standard error was 1.4–3.0 × the weights' on the 16 whose
    filters kept their trials (median 1.8) and 3.5–9.8 × on three that lost some; over 30 pairs of
    16-particle filters on 40 trials it matched the sums' variance across filters (0.86 and 1.16 of
    it, on two seeds) where the weights' gave 0.8–1 %. Scoring's gains and the refinement's undo
    read it (EM and the sensory check, which run one filter per point, read the weights')."""
    return 0.5 * float(((a.double() - b.double()) ** 2).sum())


def _log_marginal_variance(pf, trials: Trials) -> float:
    """Monte Carlo variance of the summed log-marginal estimate, from the filter's own weights.

    With resampling at every row, the mean weight at row t has relative variance (L/ESS_t − 1)/L,
    so Var ln Ẑ_n ≈ Σ_t (1/ESS_t − 1/L) (L: the trial's own particles, boosted or not); trials are
    independent, so the variances add."""
    L = pf.particles.double().unsqueeze(1).expand_as(pf.ess)[trials.mask]
    ess = pf.ess.double()[trials.mask]
    return float((1.0 / ess - 1.0 / L).clamp_min(0).sum())


def _scores(model, trials: Trials, params: _Parameters, obs: torch.Tensor) -> torch.Tensor:
    """Per-trial scores (N, F+1) float64 at the current parameters: the mean over the posterior
    draws obs of ∇ complete-data log-likelihood with respect to φ (the fit scale: free θ, ln θ for
    log-uniform components, and ln σ_a). The draws enter as standardised noise (see
    likelihood.standardised_noise). Every trial gets its own copy of the parameters, so one
    backward pass per chunk of trials gives all of them."""
    free = params.free_idx
    theta_hat = params.theta().detach()
    phi_hat = params.phi()[:-1].to(theta_hat.dtype)
    eps = standardised_noise(model, trials, theta_hat, obs)

    def chunk_scores(chunk) -> torch.Tensor:  # (m, F+1) for a chunk's m trials
        idx, sub, sub_eps = chunk
        m = len(idx)
        with torch.enable_grad():
            phi = phi_hat.expand(m, -1).clone().requires_grad_(True)
            log_sigma = params.log_sigma.detach().expand(m).clone().requires_grad_(True)
            theta_m = theta_hat.expand(m, -1).clone()
            theta_m[:, free] = params.free_theta(phi)
            ll = complete_log_likelihood(model, sub, theta_m, log_sigma.exp(), sub_eps, noise=True).mean(1)
            g_phi, g_sigma = torch.autograd.grad(ll.sum(), (phi, log_sigma))
        return torch.cat((g_phi, g_sigma.unsqueeze(-1)), -1)

    return torch.cat(parallel.map(chunk_scores, trial_chunks(trials, eps))).double()


def _paired_scores(model, trials: Trials, params: _Parameters, pfs: list[ParticleResult], lines: int,
                   gen: torch.Generator) -> list[torch.Tensor]:
    """_scores on each filter's draws (at most `lines` of them a trial, see _score_draws), side by
    side (each filter's chunks in turn on its thread)."""
    draws = [_score_draws(pf.obs, lines, gen) for pf in pfs]
    return parallel.map(lambda obs: _scores(model, trials, params, obs), draws)


def _score_draws(obs: torch.Tensor, lines: int, gen: torch.Generator) -> torch.Tensor:
    """`lines` of each trial's lines of a filter's draws obs (N, L, T+1, 2) (all of them where lines
    is 0 or at least L): lines ⌊(v + j) L / lines⌋ for j < lines, v uniform per trial, every
    (L / lines)-th from a random offset where that divides. The lines are the filter's last
    systematic resampling, at points (u + k) / L of its weights, so these are systematic resampling
    with `lines` points from the same weights (each line kept with probability lines / L): the
    scores' expectation is the filter's, only their Monte Carlo noise grows (and the paired scores
    measure it). See FitOptions.score_lines."""
    n, L = obs.shape[:2]
    if lines <= 0 or lines >= L:
        return obs
    v = torch.rand((n, 1), generator=gen, dtype=torch.float64)
    keep = ((v + torch.arange(lines, dtype=torch.float64)) * (L / lines)).long().clamp_max(L - 1)  # (N, lines)
    return torch.gather(obs, 1, keep[:, :, None, None].expand(-1, -1, *obs.shape[2:]))


UNCERTAINTY_ROWS = 500 * 512  # trials × particles per filter of the uncertainty: bounded memory


class _Filtered(NamedTuple):
    """The intervals' two independent filters at one point (see _uncertainty_scores)."""
    per_trial: torch.Tensor  # (N,) the first filter's log-likelihoods
    second: torch.Tensor  # (N,) the second's
    scores: tuple[torch.Tensor, torch.Tensor]  # (N, F+1) each: the two filters' per-trial scores

    def variance(self) -> float:
        """Monte Carlo variance of per_trial's sum (see _paired_variance)."""
        return _paired_variance(self.per_trial, self.second)


def _uncertainty_scores(model, trials: Trials, params: _Parameters, particles: int, gen,
                        options: FitOptions) -> _Filtered:
    """Two independent filters of `particles` at the current parameters: their per-trial
    log-likelihoods and per-trial scores (see _laplace), run over chunks of trials so that memory
    stays bounded whatever the number of trials."""
    theta, sigma = params.theta().detach(), params.sigma().detach()
    per_trial, second, s1, s2 = [], [], [], []
    for idx in torch.split(torch.arange(trials.n), max(1, UNCERTAINTY_ROWS // particles)):
        sub = trials.subset(idx).trimmed()
        first, other = _filters(model, sub, [(theta, sigma)] * 2, particles, gen, options)
        per_trial.append(first.log_marginal)
        second.append(other.log_marginal)
        first_scores, second_scores = _paired_scores(model, sub, params, [first, other], options.score_lines, gen)
        s1.append(first_scores)
        s2.append(second_scores)
    return _Filtered(torch.cat(per_trial), torch.cat(second), (torch.cat(s1), torch.cat(s2)))


def _laplace(model, params: _Parameters, scores: tuple[torch.Tensor, torch.Tensor],
             result: FitResult, monte_carlo_cov: torch.Tensor | None = None) -> None:
    """90 % intervals from the observed information, estimated from per-trial scores s_n (Fisher
    identity: the marginal score is the posterior mean of the complete-data score).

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
    (_denoised_information), and along the direction where the Monte Carlo share is largest
    (mostly obs_noise_w and proc_noise_w) its own eigenvalue was 0.015–0.17 at a simulated agent's
    θ (its sampling sd 0.14–0.2, so not to be trusted lower): scoring moves about a fifth of the way to the maximum per step along it, the
    statistic weighs what is left there by the same fifth, and fits land short of the maximum
    where the landings' Monte Carlo error does not say so. On seed 7's 20 agents of
    benchmarks.recovery (the same scores): 153 of 180 intervals held against 146, obs_noise_w 16
    of 20 against 12, the median interval 0–5 % wider (the README's fourteenth machine). (Moving
    θ̂ by the step instead adds its noise, a median 0.4–0.5 standard errors in those components at
    256 particles and up to 2.4, to every fit.)"""
    spec = model.spec
    free = params.free_idx
    phi_hat = params.phi()[:-1]
    s1, s2 = scores
    info, noise_free = _centred_information(s1, s2)
    if not noise_free:
        result.warnings.append("the information estimate is dominated by Monte Carlo noise (too few trials or "
                               "particles); intervals may be too narrow")
    names = _names(params)
    try:
        cov = torch.linalg.inv(info)
    except RuntimeError:
        cov = torch.linalg.pinv(info)
        result.warnings.append("the information matrix is singular; intervals use its pseudo-inverse")
    at = result.score_at_estimate = _score_at_estimate(s1, s2, cov, names)
    if monte_carlo_cov is not None:
        result.monte_carlo_errors = {spec.theta_names[i]: float(monte_carlo_cov[j, j].clamp_min(0).sqrt())
                                     for j, i in enumerate(free)}
        cov = cov + monte_carlo_cov
    off = torch.tensor([max(at["newton_step"][n] ** 2 - at["newton_step_sd"][n] ** 2, 0.0) for n in names],
                       dtype=cov.dtype)  # (F+1,) b_j²: see the docstring
    result.off_maximum_errors = {spec.theta_names[i]: math.sqrt(float(off[j])) for j, i in enumerate(free)}
    cov = cov + torch.diag(off)
    se = cov.diagonal().clamp_min(0).sqrt()
    d = se.clamp_min(1e-300)
    corr = cov / d.unsqueeze(0) / d.unsqueeze(1)
    for j, i in enumerate(free):
        c = spec.theta[i]
        lo, hi = float(phi_hat[j] - Z90 * se[j]), float(phi_hat[j] + Z90 * se[j])
        if c.log:
            lo, hi = math.exp(lo), math.exp(hi)
        result.intervals[c.name] = (max(lo, c.low), min(hi, c.high))
        result.std_errors[c.name] = float(se[j])
    result.correlation = corr[:len(free), :len(free)].tolist()
    # Identifiability: near-singular directions of the correlation-normalised information matrix.
    scale = info.diagonal().clamp_min(1e-300).sqrt()
    norm_info = info / scale.unsqueeze(0) / scale.unsqueeze(1)
    evals, evecs = torch.linalg.eigh(norm_info)
    for k in range(len(evals)):
        if float(evals[k]) < 1e-3 * float(evals[-1]):
            v = evecs[:, k]
            parts = [f"{v[j]:+.2f}·{names[j]}" for j in torch.argsort(v.abs(), descending=True)[:3].tolist()
                     if abs(float(v[j])) > 0.2]
            result.warnings.append(f"weakly identified direction (relative information {float(evals[k]) / float(evals[-1]):.1e}): "
                                   + " ".join(parts))


def _centred_information(s1: torch.Tensor, s2: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """The observed information from per-trial scores (N, P) on two independent sets of draws: the
    symmetrised cross-product of the centred scores (see _laplace), and True; or, where too few
    trials make that not positive definite, the pooled scores' (narrow-side) estimate and False."""
    n = s1.shape[0]
    c1, c2 = s1 - s1.mean(0), s2 - s2.mean(0)
    unbiased = n / max(n - 1, 1)
    info = 0.5 * (c1.T @ c2 + c2.T @ c1) * unbiased
    if n >= 2 and float(torch.linalg.eigvalsh(info).min()) > 0:
        return info, True
    c = 0.5 * (c1 + c2)
    return (c.T @ c * unbiased if n > 1 else (0.5 * (s1 + s2)).T @ (0.5 * (s1 + s2))), False


def _names(params: _Parameters) -> list[str]:
    return [params.spec.theta_names[i] for i in params.free_idx] + ["log sigma_a"]


def _refine(model, trials: Trials, params: _Parameters, options: FitOptions, gen, particles: int, progress,
            should_cancel, first_iteration: int):
    """The intervals' scores at θ̂, after scoring steps on them where they say θ̂ is clearly not
    the maximum (_off_maximum).

    The fit's own filters (scoring's 8 × particles) lose trials where the agent stops, and their
    maximum then is not the likelihood's; the intervals' filters (16 ×) see it closer. On 20
    simulated agents (500 trials each) 4 fits ended 7–13 standard errors from that maximum and held
    26 of the 48 misses of the 90 % intervals. So from such a θ̂: steps as scoring's (_scoring_step)
    on the intervals' scores, until the score statistic is within 1 per parameter plus 2 sd of zero
    and no Newton step is over 2 standard errors, or refine_iterations steps are spent. It is a local
    method: far from the maximum the scores' information is inflated by the misfit and the steps are
    short. A step whose log-likelihood is lower than where it started by more than twice the Monte
    Carlo standard error of the difference (Newton overshoots where the information understates the
    curvature) is undone, and the steps after it are half as long. (Not by the score statistic: on a
    simulated agent a step raised it 35 → 63 while the log-likelihood rose by 36.) A fit already at
    its maximum pays nothing. Returns (the two filters at the final θ̂, as _uncertainty_scores; the
    refinement's record or None; its trace; the Monte Carlo covariance of the last landing kept,
    H⁻¹CH⁻¹, or None)."""
    here = _uncertainty_scores(model, trials, params, particles, gen, options)
    names = _names(params)
    lo, hi = params.phi_box()
    cap = options.max_step * (hi - lo)
    unsaturated = _unsaturated(trials)
    trace: list[dict] = []
    record, landing_cov = None, None
    kept = None  # the last point kept: (φ, its filters, its score, the landing cov)
    length = 1.0  # of the next step, as a fraction of scoring's
    for step_index in range(options.refine_iterations + 1):
        try:  # the score at θ̂ as the intervals will report it (_laplace)
            at = _score_at_estimate(*here.scores, torch.linalg.inv(_centred_information(*here.scores)[0]), names)
        except RuntimeError:  # singular: _laplace will say so
            break
        if record is None:
            if options.refine_iterations == 0 or _off_maximum(at) is None:
                break
            record = {"from": model.spec.theta_dict(params.theta().detach()), "particles": particles,
                      "score_statistic": [at["score_statistic"]], "log_likelihood": [float(here.per_trial.sum())],
                      "steps": 0, "undone": 0, "reached": False}
        else:
            record["score_statistic"].append(at["score_statistic"])
            record["log_likelihood"].append(float(here.per_trial.sum()))
            if (at["score_statistic"] < len(names) + 2 * at["score_statistic_sd"]
                    and max(abs(x) for x in at["newton_step_over_se"].values()) < 2):
                record["reached"] = True
                break
            before = kept[1]
            if float(here.per_trial.sum()) < float(before.per_trial.sum()) - 2 * math.sqrt(here.variance()
                                                                                          + before.variance()):
                phi, here, at, landing_cov = kept
                params.set_phi(phi)
                record["undone"] += 1
                trace[-1]["undone"] = True
                length /= 2  # downhill: back, and shorter steps
        if step_index == options.refine_iterations:
            break
        if should_cancel is not None and should_cancel():
            raise FitCancelled("fit cancelled")
        t_it = time.monotonic()
        # The step as scoring's: far from the maximum the centred information need not be positive
        # definite, and the de-noised BHHH one bounds the steps.
        info = _denoised_information(*here.scores)
        info_inv = torch.linalg.inv(info)
        g, _, spread, _, _ = _score_statistic(*here.scores, info_inv)
        phi = params.phi()
        kept = (phi, here, at, landing_cov)
        params.set_phi(phi + length * (_scoring_step(phi, g, info, cap, (lo, hi), unsaturated) - phi))
        landing_cov = spread @ info_inv
        here = _uncertainty_scores(model, trials, params, particles, gen, options)
        record["steps"] += 1
        entry = {"iteration": first_iteration + len(trace), "phase": "refine", "step": record["steps"],
                 "trials": trials.n, "log_likelihood": float(here.per_trial.sum()),
                 "theta": model.spec.theta_dict(params.theta().detach()),
                 "sigma_a": float(params.sigma().detach()), "start": None, "particles": particles,
                 "seconds": time.monotonic() - t_it}
        trace.append(entry)
        if progress is not None:
            progress(entry)
    return here, record, trace, landing_cov


def _off_maximum(at: dict) -> str | None:
    """The component of the largest Newton step where the score at θ̂ says θ̂ is clearly not the
    maximum (a score statistic beyond 3 per parameter plus 3 of its sds, and a Newton step over 3
    standard errors), else None."""
    steps = at["newton_step_over_se"]
    name = max(steps, key=lambda k: abs(steps[k]))
    if at["score_statistic"] > 3 * len(steps) + 3 * at["score_statistic_sd"] and abs(steps[name]) > 3:
        return name
    return None


# What the warnings that a fit's intervals are not to be trusted advise.
_REFIT_ADVICE = "refit with more iterations or particles, or check them with the parametric bootstrap"


def _warn_off_maximum(result: FitResult) -> None:
    """Warn where, after _refine, the score at θ̂ still says it is not the maximum of the likelihood
    as the intervals' filters (more particles than the fit's own) estimate it (_off_maximum), or a
    refinement stopped before it reached that maximum. On 20 simulated agents (500 trials each,
    before _refine existed) the 4 fits past that held 26 of the 48 misses of the 90 % intervals
    (statistic 89–218, steps 7–13 SE; the other 16 at most 18 and 3.4, and 85 % of their intervals
    held)."""
    at, refined = result.score_at_estimate, result.refinement
    name = _off_maximum(at)
    if name is not None:
        steps = at["newton_step_over_se"]
        result.warnings.append(
            f"the estimate is not at the maximum of the likelihood as {at['particles']} particles estimate it "
            f"(score statistic {at['score_statistic']:.0f} ± {at['score_statistic_sd']:.0f}, a Newton step of "
            f"{steps[name]:+.1f} standard errors in {name}): its intervals are not to be trusted; {_REFIT_ADVICE}")
    elif refined is not None and not refined["reached"]:
        # Below the threshold that started the refinement is not at the maximum: on a simulated
        # agent the statistic went 74 → 35 in 3 steps and 2 of its 9 intervals held.
        result.warnings.append(
            f"the estimate was refined in {refined['steps']} steps on {at['particles']} particles but did not "
            f"reach the maximum (score statistic {refined['score_statistic'][0]:.0f} → {at['score_statistic']:.0f} "
            f"± {at['score_statistic_sd']:.0f}): its intervals are not to be trusted; {_REFIT_ADVICE}")


def _warn_not_converged(result: FitResult, optimizer: str, run: _Run) -> None:
    """Warn where the optimizer's last run (scoring's on all the trials, or EM's under adam) stopped at
    its cap instead of at the maximum, unless the refinement reached the maximum the intervals'
    filters see. Such an estimate is not a maximum by the fit's own test, and its intervals assume
    one; the result said so only in its converged flag (benchmarks.recovery's other condition, seed
    8: 13 of 20 fits did not converge)."""
    if result.converged or (result.refinement is not None and result.refinement["reached"]):
        return
    cap = f"{run.iterations} iteration{'' if run.iterations == 1 else 's'}"
    if optimizer == "scoring":
        last = run.trace[-1] if run.trace else {}
        where = (f" (last score statistic {last['score_statistic']:.0f} ± {last['score_statistic_sd']:.0f})"
                 if "score_statistic" in last else "")
        how = f"scoring stopped at its cap of {cap} without landing on the maximum{where}"
    else:
        how = f"EM stopped at its cap of {cap} still gaining beyond its Monte Carlo noise"
    result.warnings.append(f"the fit did not converge: {how}; the estimate may be off the maximum and its intervals "
                           f"are not to be trusted; {_REFIT_ADVICE}")


def _score_at_estimate(s1: torch.Tensor, s2: torch.Tensor, cov: torch.Tensor, names: list[str]) -> dict:
    """How far θ̂ is from the maximum, from per-trial scores (N, P) on two independent sets of draws
    and the inverse information cov (P, P): the Newton step I⁻¹g to the maximum, in the fit scale and
    in standard errors, with its Monte Carlo standard deviation (from C, the Monte Carlo covariance
    of g, as in _scoring), and the score statistic gᵀI⁻¹g − tr(I⁻¹C) (~0 ± its sd at the maximum)."""
    g, noise_g, _, statistic, statistic_sd = _score_statistic(s1, s2, cov)
    step = cov @ g
    step_sd = (cov @ noise_g @ cov).diagonal().clamp_min(0).sqrt()
    se = cov.diagonal().clamp_min(1e-300).sqrt()
    return {"score_statistic": statistic, "score_statistic_sd": statistic_sd,
            "newton_step": dict(zip(names, step.tolist())), "newton_step_sd": dict(zip(names, step_sd.tolist())),
            "newton_step_over_se": dict(zip(names, (step / se).tolist()))}


def simulate_like(ensemble: Ensemble, trials: Trials, theta: torch.Tensor, sigma_a: float,
                  generator: torch.Generator) -> Trials:
    """New trials from θ with the recorded trials' starts (and so their targets), motor noise σ_a."""
    from models.env import rollout
    from models.trials import from_rollout
    start = trials.states[:, 0].clone()
    out = rollout(ensemble.spec, ensemble.policy(), theta.expand(trials.n, -1).clone().to(start.dtype), start,
                  generator, action_noise=sigma_a, record=True)
    return from_rollout(out.states, out.actions, out.steps, out.stopped, trials.ids)


def parametric_bootstrap(ensemble: Ensemble, trials: Trials, result: FitResult, replicates: int,
                         options: FitOptions = FitOptions(), progress: Callable[[dict], None] | None = None,
                         should_cancel: Callable[[], bool] | None = None, workers: int = 1) -> dict:
    """Simulate from θ̂ with the same starts, refit from θ̂, B times: 90 % percentile intervals.

    The refits start at θ̂ (the question is the estimator's spread, not its search) with the same
    fixed components; each replicate has its own seed, so replicates can run anywhere in any order
    and the result does not depend on `workers` (processes, one torch thread each; 1: in this one,
    over its torch threads as fit spreads them, which gives the same bits).
    """
    spec = ensemble.spec
    if replicates < 2:
        raise ValueError("bootstrap needs at least 2 replicates")
    if workers < 1:
        raise ValueError("workers must be at least 1")
    theta_hat = spec.theta_vector(result.theta)
    estimates: dict[int, dict] = {}
    t0 = time.monotonic()

    def done(b: int, estimate: dict) -> None:
        estimates[b] = estimate
        if progress is not None:
            progress({"bootstrap_replicate": len(estimates), "of": replicates})

    if workers == 1:
        for b in range(replicates):
            if should_cancel is not None and should_cancel():
                raise FitCancelled("fit cancelled")
            done(b, bootstrap_replicate(ensemble, trials, result, b, options))
    else:
        _bootstrap_in_processes(ensemble, trials, result, replicates, options, workers, done, should_cancel)
    est = torch.tensor([[estimates[b][name] for name in result.free] for b in range(replicates)],
                       dtype=torch.float64)
    lo = torch.quantile(est, 0.05, dim=0)
    hi = torch.quantile(est, 0.95, dim=0)
    return {"replicates": replicates, "intervals": {n: (float(lo[j]), float(hi[j])) for j, n in enumerate(result.free)},
            "std": {n: float(est[:, j].std()) for j, n in enumerate(result.free)},
            "bias": {n: float(est[:, j].mean() - theta_hat[spec.index(n)]) for j, n in enumerate(result.free)},
            "wall_s": time.monotonic() - t0, "workers": workers}


def _one_thread() -> None:
    torch.set_num_threads(1)


def _bootstrap_in_processes(ensemble, trials, result, replicates, options, workers, done, should_cancel) -> None:
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    import multiprocessing

    # spawn: a fresh interpreter per worker (forking a process that holds torch threads is unsafe).
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_one_thread)
    try:
        pending = {pool.submit(bootstrap_replicate, ensemble, trials, result, b, options): b
                   for b in range(replicates)}
        while pending:
            finished, _ = wait(pending, timeout=1.0, return_when=FIRST_COMPLETED)
            for future in finished:
                done(pending.pop(future), future.result())
            if pending and should_cancel is not None and should_cancel():
                raise FitCancelled("fit cancelled")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def bootstrap_replicate(ensemble: Ensemble, trials: Trials, result: FitResult, b: int, options: FitOptions) -> dict:
    """One replicate: simulate from θ̂, refit from θ̂. Returns the refitted θ (named)."""
    spec = ensemble.spec
    gen = torch.Generator().manual_seed(options.seed * 100_003 + b + 1)
    sim = simulate_like(ensemble, trials, spec.theta_vector(result.theta), result.sigma_a, gen)
    refit = fit(ensemble, sim, FitOptions(**{**options.__dict__, "start": result.theta, "starts": 1,
                                             "fixed": result.fixed, "uncertainty": False,
                                             "seed": options.seed * 100_003 + b + 1,
                                             "sigma_a_start": result.sigma_a}))
    return refit.theta
