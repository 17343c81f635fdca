"""What a fit does: FitOptions, with the defaults the calibration measured, and the particle budget
that follows from them (see docs/design/particle-budget.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping, cast

Z90 = 1.6448536269514722  # standard normal quantile of 0.95: two-sided 90 % intervals


class FitCancelled(Exception):
    pass


@dataclass(frozen=True)
class Tuning:
    """The inverse's internal constants: what the calibration was measured with. A lab has no reason
    to change them; tests and benchmarks do (FitOptions.of takes them by name)."""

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
    # lines, see score_draws; 0: all). The scores' Monte Carlo noise comes from the filter, not
    # from how many of its lines are averaged. At points near two simulated agents' θ (500 trials),
    # two 128-particle filters' score pairs took 2.1–2.2 s from 32 lines against 4.1–4.7 s from all,
    # the statistic's noise term tr(H⁻¹C) 3.8–4.3 against 3.1–4.0; two 256-particle filters' took
    # 2.3–2.6 s against 6.9–7.9 s, and the standard errors came out the same within 3 %. Seed 7's
    # agents 1–10 of benchmarks.recovery (with ALONE_CHUNKS): mean 126 s per fit against 155 s,
    # scoring 5.2–10.6 s per iteration against 7.2–13.9 s, 81 of 90 intervals held against 82.
    score_lines: int = 32
    average: int = 2  # scoring: landings averaged, from this many iterates in a row within reach of the maximum
    # Converged after `patience` consecutive iterations whose gain in the marginal log-likelihood is
    # below tol per trial or within two Monte Carlo standard errors of zero (the particle estimate's
    # noise, ~10 at 500 trials, is far above any useful tol, so a fixed tol alone never triggers).
    tol: float = 2e-3
    patience: int = 2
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
    # same machine: 153 s, 120 s, 149; docs/history/measurements.md). Agent 13 ended 65 below its maximum with it,
    # where the score statistic understated the distance (see docs/design/scoring.md).
    scoring_approach: bool = True
    # Multi-start only: after EM, short EM runs (on the starts' subset) from the other hypotheses
    # about how far the agent trusts its observations (see sensory_check); 0 turns it off.
    sensory_check_iterations: int = 4
    # Replicates simulated at θ̂ for the goodness-of-fit check (see models.inference.goodness; 0: off).
    goodness_replicates: int = 2
    sigma_a_start: float | tuple[float, float] = 0.1  # both channels, or (forward, angular)


@dataclass(frozen=True)
class FitOptions:
    """What a user chooses about a fit (the API's and the CLI's options); the rest is `tuning`."""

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
    # likelihood with score and information from the E-step's posterior draws (see scoring).
    # "adam": the classical M-step alone, Adam on the sample average with the draws held fixed.
    # None: scoring, or adam for the prior-samples estimator (it has no posterior draws to score).
    # Scoring is the default because its intervals are the ones whose calibration was measured
    # and holds up: on simulated agents (N = 200) adam's 90 % intervals held the truth 17–50 % of
    # the time and scoring's 70 %; with these defaults (benchmarks.recovery, seed 7, N = 500, see
    # PARTICLES) 144–158 of 180 on its 20 agents (80–88 %; 19 or 20 converged). The price: 8 ×
    # EM's particles in scoring, and a fit of 500 trials takes 1–4 minutes on two threads (70–254 s,
    # mean 127 s, median 120 s, on 2 AMD EPYC cores; see score_lines).
    optimizer: str | None = None
    # Scoring steps on the intervals' filters where their score says θ̂ is clearly not the maximum
    # (see refine); 0 turns it off.
    refine_iterations: int = 3
    fixed: Mapping[str, float] = field(default_factory=dict)
    start: Mapping[str, float] | None = None  # initial θ (the rest: the prior centre)
    # Multi-start: the best of this many short runs (see fit for the starts) is continued. 3, with
    # 2 iterations each: the configuration benchmarks.recovery measures (a single start sat in the
    # wrong basin on simulated agents, see sensory_check, which needs more than one start).
    starts: int = 3
    seed: int = 0
    uncertainty: bool = True
    tuning: Tuning = field(default_factory=lambda: Tuning())

    @classmethod
    def of(cls, **values: Any) -> FitOptions:
        """FitOptions from flat keyword values, Tuning's fields among them routed to the tuning."""
        return cls().replaced(**values)

    def flat(self) -> dict:
        """Every field, FitOptions' and Tuning's, in one mapping (what a benchmark records)."""
        out = {f.name: getattr(self, f.name) for f in fields(FitOptions) if f.name != "tuning"}
        return {**out, **{f.name: getattr(self.tuning, f.name) for f in fields(Tuning)}}

    def replaced(self, **values: Any) -> FitOptions:
        """These options with the named fields (FitOptions' or Tuning's) replaced; unknown names raise."""
        own = {f.name for f in fields(FitOptions)} - {"tuning"}
        tuned = {f.name for f in fields(Tuning)}
        unknown = sorted(set(values) - own - tuned)
        if unknown:
            raise TypeError(f"unknown fit option(s): {', '.join(unknown)}")
        tuning = replace(self.tuning, **{k: v for k, v in values.items() if k in tuned})
        return replace(self, tuning=tuning, **{k: v for k, v in values.items() if k in own})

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
# Scoring's and the intervals' particles per EM particle (Tuning.scoring_particles and
# uncertainty_particles None), before the √(N/500) growth past REFERENCE_TRIALS.
SCORING_FACTOR, UNCERTAINTY_FACTOR = 8, 16
PARTICLES_HELP = (
    f"EM's particles (default: {PARTICLES['scoring']} under scoring, whose own filters take "
    f"{SCORING_FACTOR} × and the intervals' {UNCERTAINTY_FACTOR} ×; {PARTICLES['adam']} under adam)"
)


# The draws' O(1/L) bias per trial adds up over the N trials (O(N/L) in the summed score) while the
# standard errors shrink like 1/√N, so at a fixed L the bias moves θ̂ by O(√N/L) standard errors. Past
# this many trials the scoring and the intervals' particles grow like √N, which keeps that share where
# it is at this N. On 3 simulated agents at N = 1000 (128 / 512 particles against 181 / 724): 16
# against 17 of 27 intervals held, one more refinement reached the maximum, 26 % more wall time.
REFERENCE_TRIALS = 500


def trials_factor(n_trials: int) -> float:
    return max(1.0, math.sqrt(n_trials / REFERENCE_TRIALS))


def scoring_particle_count(options: FitOptions, n_trials: int) -> int:
    # options.particles: set where it is read (resolved options, see FitOptions.resolved)
    return options.tuning.scoring_particles or round(
        SCORING_FACTOR * cast(int, options.particles) * trials_factor(n_trials)
    )


def uncertainty_particle_count(options: FitOptions, n_trials: int) -> int:
    # options.particles: set where it is read (resolved options, see FitOptions.resolved)
    return options.tuning.uncertainty_particles or min(
        round(UNCERTAINTY_FACTOR * cast(int, options.particles) * trials_factor(n_trials)), 2048
    )
