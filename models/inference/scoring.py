"""Fisher scoring on the marginal log-likelihood, from the E-step's posterior draws (see
docs/design/scoring.md and docs/design/landing-rules.md)."""

from __future__ import annotations

import math
import statistics
import time
from typing import Callable

import torch

from models.data.trials import Trials
from models.inference.em import Run
from models.inference.filtering import paired_variance, run_filter, run_filters
from models.inference.options import FitCancelled, FitOptions, scoring_particle_count
from models.inference.parameters import MOTOR_CHANNELS, Parameters, motor_fields
from models.inference.particle_filter import ParticleResult
from models.inference.policy import SATURATION, PolicyModel
from models.inference.scores import denoised_information, paired_scores, score_statistic


def scoring(
    model: PolicyModel,
    trials: Trials,
    params: Parameters,
    options: FitOptions,
    gen: torch.Generator,
    max_iterations: int,
    progress: Callable[[dict], None] | None,
    should_cancel: Callable[[], bool] | None,
    start_index: int | None,
    first_iteration: int = 1,
    first_filter: ParticleResult | None = None,
    approach: bool = False,
    first_step: int = 1,
) -> Run:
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
    plain Σ ŝ_n ŝ_nᵀ of the mean scores (see denoised_information). The plain one, inflated by each
    ŝ_n's Monte Carlo variance, shortened both the steps and the statistic by the Monte Carlo share:
    on 60 trials a fit "converged" while still drifting 2 standard errors short of the maximum. The
    two sets' difference estimates the Monte Carlo covariance of g, C = ¼ Σ (ŝ¹_n − ŝ²_n)(…)ᵀ, so
    the score statistic gᵀH⁻¹g − tr(H⁻¹C) measures the remaining distance (in squared standard
    errors, ~0 at the maximum), and H⁻¹CH⁻¹ is the Monte Carlo covariance of each step's landing.
    Given first_filter (the sensory check's filter of L particles at this very φ), the first
    iteration takes it as one of its two: one filter fewer. Each iterate's gain in ℓ̂ over the last
    is judged against the Monte Carlo error the two filters' per-trial disagreement gives
    (paired_variance; the weights' own estimate is 1.4–10 × too small): on benchmarks.recovery's
    seed 7 and 8 (20 agents each) 152 and 154 of 180 intervals held against 148 and 153 with the
    weights', in a mean 56.6 and 53.1 s per fit against 57.7 and 59.6 s (fewer gains taken for
    more than the statistic said was left, see gained_beyond_reach). Of the 15 fits it changed
    (seed 7's agent 13 aside, see noise_spiked), ln p̂ at the estimate rose by 6.5–24 on seven,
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
    iterate, see is_within_reach; not where the step into it gained more than the last statistic
    said was left, see gained_beyond_reach; nor where that sd is far above the run's, see
    noise_spiked); an iterate out of reach drops the landings so far.
    Near the maximum each step lands on it plus Monte Carlo noise, and their mean shrinks that
    noise. (Landing at statistic < number of parameters averaged iterates still drifting along the
    weakest direction: on 60 trials that ended 2 standard errors short of the maximum; < 1 alone
    was rarely met twice, the statistic's noise being about ±3 there. The landings used to begin
    one iterate later, at the second in a row within reach: on seed 8's agents 1–3 of
    benchmarks.recovery 6, 6 and 10 scoring iterations against 5, 5 and 9 now, and 36 of 45
    intervals held on agents 1–5 either way.)

    approach: stop at the first iterate within reach (by the same tests), moved on by its step (a
    subset's maximum, see Tuning.scoring_approach), converged then meaning reached; or, not
    converged, at the first that gained no more than twice the Monte Carlo standard error of its
    gain, moved on as well: on a simulated agent's 150 trials the statistic sat at 7–13 with an sd
    of 0.3–0.8 for 8 iterations gaining −6 to 4 (a maximum the box cuts off does not come within
    reach), while all 500 trials came within reach in two steps. Entries are numbered from
    first_step and marked "approach"."""
    lo, hi = params.phi_box()
    cap = options.tuning.max_step * (hi - lo)
    unsaturated = count_unsaturated(trials)
    # All of it on the scoring particles. (An approach on EM's 32 with a switch once within reach
    # was no cheaper: Monte Carlo noise inflates the plain information that bounds the steps, and on
    # a simulated agent with 500 trials it took 12 iterations to get within reach against 6.)
    particles = scoring_particle_count(options, trials.n)
    trace: list[dict] = []
    landed: list[tuple[torch.Tensor, torch.Tensor]] = []  # (φ landed on, its Monte Carlo covariance)
    previous = None  # (ℓ̂, its Monte Carlo variance, score statistic, its sd) of the last iterate
    landing_noise = None  # (tr(H⁻¹C), the statistic's sd) of the last iterate where it landed: see is_within_reach
    sds: list[float] = []  # the score statistic's Monte Carlo sd at each iterate so far: see noise_spiked
    ll, it = -math.inf, 0
    for it in range(1, max_iterations + 1):
        if should_cancel is not None and should_cancel():
            raise FitCancelled("fit cancelled")
        t_it = time.monotonic()
        theta, sigma = params.theta().detach(), params.sigma().detach()
        if it == 1 and first_filter is not None:  # one filter to run: its shards side by side
            pfs = [first_filter, run_filter(model, trials, theta, sigma, particles, gen, options)]
        else:
            pfs = run_filters(model, trials, [(theta, sigma)] * 2, particles, gen, options)
        ll = 0.5 * sum(float(pf.log_marginal.sum()) for pf in pfs)
        noise = 0.5 * paired_variance(pfs[0].log_marginal, pfs[1].log_marginal)  # of the two filters' mean
        phi = params.phi()
        s1, s2 = paired_scores(model, trials, params, pfs, options.tuning.score_lines, gen)  # (N, F+1) each
        info = denoised_information(s1, s2)
        info_inv = torch.linalg.inv(info)
        g, _, spread, statistic, statistic_sd = score_statistic(s1, s2, info_inv)
        new = scoring_step(phi, g, info, cap, (lo, hi), unsaturated)
        # score_noise: tr(H⁻¹C), what the statistic subtracts for the noise in g; it is also the
        # expected statistic one Newton step on (where the landing's own error H⁻¹CH⁻¹ puts it).
        entry = {
            "iteration": first_iteration + it - 1,
            "phase": "scoring",
            "step": first_step + it - 1,
            "trials": trials.n,
            "log_likelihood": ll,
            "theta": model.spec.theta_dict(theta),
            **motor_fields(sigma),
            "start": start_index,
            "ess_min": min(float(pf.ess[trials.mask].min()) for pf in pfs),
            "score_statistic": statistic,
            "score_statistic_sd": statistic_sd,
            "score_noise": float(spread.trace()),
            "particles": particles,
            "seconds": time.monotonic() - t_it,
            **({"approach": True} if approach else {}),
        }
        if previous is not None:
            entry["gain"], entry["gain_se"] = ll - previous[0], math.sqrt(noise + previous[1])
        within_reach = is_within_reach(statistic, statistic_sd, landing_noise)
        if within_reach and previous is not None and gained_beyond_reach(entry, *previous[2:]):
            within_reach = False
            entry["gained_beyond_reach"] = True  # before progress sees the entry
        sds.append(statistic_sd)
        if within_reach and noise_spiked(sds):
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
                return Run(ll, it, within_reach, trace, None)
            continue
        if within_reach:
            landed.append((new, spread @ info_inv))  # H⁻¹CH⁻¹
            landing_noise = (entry["score_noise"], statistic_sd)
        else:
            landed.clear()  # out of reach (or thrown out by a filter's bad draw): land again from within
            landing_noise = None
        if len(landed) >= options.tuning.average:
            break
        params.set_phi(new)
    converged = len(landed) >= options.tuning.average
    monte_carlo_cov = None
    if landed:
        params.set_phi(torch.stack([x for x, _ in landed]).mean(0))
        # Mean of k landings, each the maximum plus its own (independent) Monte Carlo error.
        monte_carlo_cov = torch.stack([c for _, c in landed]).mean(0) / len(landed)
    return Run(ll, it, converged, trace, monte_carlo_cov)


def is_within_reach(statistic: float, statistic_sd: float, landing: tuple[float, float] | None) -> bool:
    """Whether an iterate of scoring is within reach of the maximum: its score statistic below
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
    docs/history/measurements.md). The first landing keeps the bare test: with the allowance
    everywhere (the statistic's sd is 4–7 on 500 trials at 128 particles, so it was 10–20) scoring
    and the approach stopped from iterates still far out (agent 7 landed from a statistic of 14.6),
    and agents 1–9 held 67 of 81 intervals."""
    if landing is None:
        return statistic < 1.0 + 2.0 * statistic_sd
    landing_noise, landing_sd = landing
    return statistic < 1.0 + landing_noise + 2.0 * math.sqrt(statistic_sd**2 + landing_sd**2)


def gained_beyond_reach(entry: dict, last_statistic: float, last_sd: float) -> bool:
    """Whether the step into this iterate of scoring (its entry's gain and gain_se) gained more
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
    scoring iterations on all the trials against 93 (docs/history/measurements.md); agent 13's
    own filters lose trials at every iterate, and it ended where it had."""
    if "gain" not in entry:
        return False
    return entry["gain"] - 0.5 * last_statistic > 2.0 * math.sqrt(entry["gain_se"] ** 2 + 0.25 * last_sd**2)


# How many times the median of a scoring run's statistic sds an iterate's may be and still land.
NOISE_SPIKE = 3.0


def noise_spiked(sds: list[float]) -> bool:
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


def count_unsaturated(trials: Trials) -> torch.Tensor:
    """(2,) how many recorded actions of each channel are inside the joystick's bounds (σ_a's data)."""
    return ((trials.actions.abs() < SATURATION) & trials.mask.unsqueeze(-1)).sum((0, 1))


def scoring_step(
    phi: torch.Tensor,
    g: torch.Tensor,
    info: torch.Tensor,
    cap: torch.Tensor,
    box: tuple[torch.Tensor, torch.Tensor],
    unsaturated: torch.Tensor,
) -> torch.Tensor:
    """One step of scoring from φ (F+2,) with score g and information (F+2, F+2): Newton in θ,
    each coordinate capped at cap and the result kept in the box; the EM update for ln σ_a per
    action channel (unsaturated (2,): each channel's unsaturated actions)."""
    k = MOTOR_CHANNELS
    step_theta = g[:0]
    if len(g) > k:
        step_theta = torch.linalg.solve(info[:-k, :-k], g[:-k])
        step_theta = step_theta * min(1.0, float((cap / step_theta.abs().clamp_min(1e-300)).min()))
    ratio = 1.0 + g[-k:] / unsaturated.to(g.dtype).clamp_min(1.0)
    step_sigma = 0.5 * ratio.clamp(0.25, 4.0).log()
    new = phi + torch.cat((step_theta, step_sigma.to(phi.dtype)))
    new[:-k] = torch.maximum(torch.minimum(new[:-k], box[1]), box[0])
    return new
