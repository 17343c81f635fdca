"""Fisher scoring: its filters, landing rules, approach and particle budget."""

import math

import pytest
import torch

from models.inference import FitOptions, filtering, fit
from models.inference import options as fit_options
from models.inference import scoring as scoring_phase
from models.inference.parameters import Parameters
from models.inference.scores import score_statistic
from tests.models.inference.common import ENS, MODEL, SPEC, _quick, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_scoring_continues_em_and_reports_its_monte_carlo_error():
    """optimizer="scoring": EM first, then scoring; the Monte Carlo share of each standard error is
    reported and counted in it, and the score at the estimate says how far the maximum is."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k not in true}
    res = fit(ENS, trials, _quick(fixed=fixed, seed=6, max_iterations=8, optimizer="scoring"))  # EM finds the basin
    phases = [e["phase"] for e in res.trace]
    assert phases[0] == "em" and phases[-1] == "scoring"
    steps = [e["step"] for e in res.trace if e["phase"] == "scoring"]  # what the progress line counts
    assert steps == list(range(1, len(steps) + 1)) and len(steps) <= FitOptions().tuning.scoring_iterations
    assert [e["iteration"] for e in res.trace] == list(range(1, len(res.trace) + 1))
    assert abs(res.theta["gain_v"] - 1.5) / 1.5 < 0.05
    for name in true:
        assert 0 < res.monte_carlo_errors[name] < res.std_errors[name]
    # The score at the estimate: small here (θ̂ is the maximum plus the Monte Carlo error of its
    # averaged landings, a fraction of a standard error per parameter, which the statistic's own sd
    # does not count), and from an estimate left far off (one EM iteration from gain_v 2.5) large,
    # with a Newton step back towards the truth.
    far = fit(
        ENS, trials, _quick(fixed=fixed, seed=6, max_iterations=1, start={**centre, "gain_v": 2.5}, refine_iterations=0)
    )
    near, off = res.score_at_estimate, far.score_at_estimate
    assert res.refinement is None and far.refinement is None  # at its maximum; refinement off
    assert set(near["newton_step"]) == {"gain_v", "obs_noise_w", "log sigma_v", "log sigma_w"}
    assert near["particles"] == 16 * 16  # the intervals' filters: 16 × particles by default
    assert near["score_statistic"] < 3 * len(near["newton_step"]) + 3 * near["score_statistic_sd"]
    # The Newton step has Monte Carlo noise of its own: over seeds 0–9 of this fit its largest
    # component was 0.5–3.4 standard errors (mean 1.7).
    assert max(abs(x) for x in near["newton_step_over_se"].values()) < 4
    assert far.theta["gain_v"] > 2.0 and off["score_statistic"] > 10 * max(1.0, off["score_statistic_sd"])
    assert off["score_statistic"] > 5 * near["score_statistic"]
    assert off["newton_step"]["gain_v"] < 0  # short (far off, the information is inflated by the misfit)
    assert any("not at the maximum" in w for w in far.warnings)
    assert not any("not at the maximum" in w for w in res.warnings)
    # With the refinement on (the default) the same fit goes on by scoring steps on the intervals'
    # filters (_refine; too far off here to land in 3) and reports them.
    refined = fit(ENS, trials, _quick(fixed=fixed, seed=6, max_iterations=1, start={**centre, "gain_v": 2.5}))
    record = refined.refinement
    assert record["from"] == far.theta and record["steps"] == 3 and not record["reached"]
    assert any("did not reach the maximum" in w or "not at the maximum" in w for w in refined.warnings)
    assert [e["phase"] for e in refined.trace] == [e["phase"] for e in far.trace] + ["refine"] * record["steps"]
    assert [e["iteration"] for e in refined.trace] == list(range(1, refined.iterations + 1))
    assert refined.trace[-1]["theta"] == refined.theta
    assert record["score_statistic"][-1] == refined.score_at_estimate["score_statistic"]
    assert record["log_likelihood"][-1] == refined.log_likelihood


def test_scoring_takes_the_filter_at_its_start_as_its_first(monkeypatch):
    """Given the sensory check's filter at the point it starts from, scoring's first iteration runs
    one filter (not two) and averages the given one's log-likelihood with it; the next iteration
    runs two of its own."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k not in true}
    calls, own = [], filtering.run_filter

    def spy(*args, **kwargs):  # every filter of scoring, alone or one of a pair (see run_filters)
        calls.append(own(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(scoring_phase, "run_filter", spy)
    monkeypatch.setattr(filtering, "run_filter", spy)
    params = Parameters(SPEC, fixed, SPEC.theta_vector(true), 0.05, torch.float32)
    options = _quick(fixed=fixed, seed=6, optimizer="scoring")
    given = own(
        MODEL, trials, params.theta().detach(), params.sigma().detach(), 64, torch.Generator().manual_seed(8), options
    )
    run = scoring_phase.scoring(
        MODEL, trials, params, options, torch.Generator().manual_seed(9), 2, None, None, None, first_filter=given
    )
    assert run.iterations == 2 and len(calls) == 3
    assert run.trace[0]["log_likelihood"] == pytest.approx(
        0.5 * float(given.log_marginal.sum() + calls[0].log_marginal.sum())
    )
    assert run.trace[1]["log_likelihood"] == pytest.approx(
        0.5 * float(calls[1].log_marginal.sum() + calls[2].log_marginal.sum())
    )


def _scripted_scoring(monkeypatch, reach: list[bool], sds: list[float] | None = None):
    """Scoring on 30 simulated trials (gain_v and obs_noise_w free, from gain_v 1.6) with the real
    filters and steps, each iterate's reach scripted by `reach` (consumed in order, True: within
    reach; which iterates a filter's noise puts within reach differs between machines) and its
    steps recorded. The statistic's sd is scripted too, by `sds` (consumed in order; None: 1 at
    every iterate, so that no iterate's noise spikes, see _noise_spiked). The filters'
    log-likelihoods are flat (every gain 0, so none is beyond reach, see _gained_beyond_reach).
    Returns (trials, parameters, options, the steps)."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k not in true}
    params = Parameters(SPEC, fixed, SPEC.theta_vector({**true, "gain_v": 1.6}), 0.05, torch.float32)
    steps, own_statistic, own_step = [], scoring_phase.score_statistic, scoring_phase.scoring_step

    def scripted_statistic(*args):
        g, noise_g, spread, _, _ = own_statistic(*args)
        return g, noise_g, spread, 0.0 if reach.pop(0) else 1e3, sds.pop(0) if sds is not None else 1.0

    def recorded_step(*args):
        steps.append(own_step(*args))
        return steps[-1]

    def flat_filters(*args):
        return [pf._replace(log_marginal=torch.zeros_like(pf.log_marginal)) for pf in own_filters(*args)]

    own_filters = scoring_phase.run_filters
    monkeypatch.setattr(scoring_phase, "score_statistic", scripted_statistic)
    monkeypatch.setattr(scoring_phase, "scoring_step", recorded_step)
    monkeypatch.setattr(scoring_phase, "run_filters", flat_filters)
    return trials, params, _quick(fixed=fixed, seed=6, optimizer="scoring"), steps


def _climbing_filters(monkeypatch):
    """Each pair of scoring's filters 100 higher in summed log-likelihood than the last pair (a
    climb far beyond the filters' noise on 30 trials); returns the filters it replaced."""
    own_filters, climbed = scoring_phase.run_filters, []

    def climbing_filters(model, trials, *rest):
        climbed.append(100.0 * len(climbed) / trials.n)
        return [pf._replace(log_marginal=pf.log_marginal + climbed[-1]) for pf in own_filters(model, trials, *rest)]

    monkeypatch.setattr(scoring_phase, "run_filters", climbing_filters)
    return own_filters


def test_an_iterate_one_noisy_newton_step_from_the_maximum_is_within_reach():
    """Per-trial scores of a quadratic log-likelihood (N trials, 10 parameters) with Monte Carlo
    noise on each of two sets (tr(H⁻¹C) about 4, as on 500 simulated trials at 128 particles): from
    an iterate at the maximum a Newton step lands off it by its own noise, H⁻¹δg. The next iterate
    is then as close as the noise allows, and _within_reach (given the landing's noise) takes
    nearly all of them; the bare 1 + 2 sd (a first landing's test) took about two thirds. An iterate 40
    squared standard errors away is out of reach."""
    gen = torch.Generator().manual_seed(3)
    n, p, noise = 400, 10, 0.9
    u = torch.randn((n, p), generator=gen, dtype=torch.float64)
    u -= u.mean(0)  # the per-trial scores at the maximum: Σ u_n = 0
    info = u.T @ u
    info_inv = torch.linalg.inv(info)

    def iterate(delta):  # statistic, sd and tr(H⁻¹C) at φ* + δ, from two noisy score sets
        pair = [
            u - (info @ delta) / n + noise * torch.randn((n, p), generator=gen, dtype=torch.float64) for _ in range(2)
        ]
        g, _, spread, statistic, sd = score_statistic(*pair, info_inv)
        return g, statistic, sd, float(spread.trace())

    taken, bare = 0, 0
    for _ in range(300):
        g, statistic, sd, spread = iterate(torch.zeros(p, dtype=torch.float64))
        landing = info_inv @ g  # the step from the maximum: its Monte Carlo error alone
        _, next_statistic, next_sd, _ = iterate(landing)
        taken += scoring_phase.is_within_reach(next_statistic, next_sd, (spread, sd))
        bare += scoring_phase.is_within_reach(next_statistic, next_sd, None)
    assert taken > 0.85 * 300 and bare < 0.7 * 300, (taken, bare)
    far = torch.linalg.cholesky(info_inv) @ torch.full((p,), math.sqrt(40.0 / p), dtype=torch.float64)
    assert sum(scoring_phase.is_within_reach(*iterate(far)[1:3], (spread, sd)) for _ in range(100)) < 5


def test_scoring_lands_from_the_first_iterates_in_a_row_within_reach(monkeypatch):
    """Scoring ends on the mean of the landings from `average` consecutive iterates within reach of
    the maximum (see _within_reach): the first such run, its first iterate's landing included;
    an iterate out of reach drops the landings so far. Reach scripted (out, in, out, in, in)."""
    trials, params, options, steps = _scripted_scoring(monkeypatch, [False, True, False, True, True, True, True, True])
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 8, None, None, None)
    assert options.tuning.average == 2 and run.converged and run.iterations == 5  # not at the first in reach, the 2nd
    assert [e["score_statistic"] for e in run.trace] == [1e3, 0.0, 1e3, 0.0, 0.0]
    assert torch.allclose(params.phi(), 0.5 * (steps[3] + steps[4]).double(), atol=1e-5)
    assert run.monte_carlo_cov is not None and abs(float(params.theta().detach()[SPEC.index("gain_v")]) - 1.5) < 0.2


def test_scoring_allows_for_a_landings_noise_only_right_after_it(monkeypatch):
    """Reach scripted (out, in, out, in, in): _within_reach gets the last iterate's score noise and
    statistic sd only where that iterate landed, None for the first iterate and after one out of
    reach; in the approach (no landings) always None."""
    trials, params, options, steps = _scripted_scoring(monkeypatch, [False, True, False, True, True] * 2)
    asked = []

    def recorded_reach(statistic, sd, landing):
        asked.append(landing)
        return statistic < 1.0

    monkeypatch.setattr(scoring_phase, "is_within_reach", recorded_reach)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 8, None, None, None)
    assert run.converged and run.iterations == 5
    noise = [(e["score_noise"], e["score_statistic_sd"]) for e in run.trace]
    assert asked == [None, None, noise[1], None, noise[3]]
    asked.clear()
    run = scoring_phase.scoring(
        MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None, approach=True
    )
    assert asked == [None] * run.iterations


def test_a_step_that_gains_more_than_the_statistic_said_was_left_is_not_a_landing():
    """Half the last statistic is what a quadratic log-likelihood has left to gain: a step that
    gains beyond it by more than twice the noise of the two is a sign that the statistic
    understated the distance (agent 13's numbers), a Newton step's gain of half the statistic is not."""
    assert scoring_phase.gained_beyond_reach({"gain": 37.0, "gain_se": 5.7}, 7.8, 7.2)
    assert not scoring_phase.gained_beyond_reach({"gain": 3.9, "gain_se": 5.7}, 7.8, 7.2)
    assert not scoring_phase.gained_beyond_reach({"gain": 15.0, "gain_se": 5.7}, 7.8, 7.2)  # within the noise
    assert not scoring_phase.gained_beyond_reach({"log_likelihood": 1.0}, 7.8, 7.2)  # a first iterate: no gain


def test_scoring_does_not_land_where_the_last_step_gained_beyond_reach(monkeypatch):
    """Reach scripted in throughout (statistic 0), each iterate's filters 100 higher than the
    last's: every step gains beyond what the statistic said was left, so no iterate after the first
    is within reach and scoring does not converge; with flat ones it lands on the first two."""
    trials, params, options, steps = _scripted_scoring(monkeypatch, [True] * 8)
    own_filters = _climbing_filters(monkeypatch)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 4, None, None, None)
    assert not run.converged and run.iterations == 4
    assert [bool(e.get("gained_beyond_reach")) for e in run.trace] == [False, True, True, True]
    monkeypatch.setattr(scoring_phase, "run_filters", own_filters)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 4, None, None, None)
    assert run.converged and run.iterations == 2 and not any(e.get("gained_beyond_reach") for e in run.trace)


def test_scoring_does_not_land_where_the_statistics_noise_spikes(monkeypatch):
    """Reach scripted (out, out, in, in, in) with statistic sds (1, 1, 10, 1, 1): the third
    iterate's sd is 10 times the run's median, its reach test vacuous, so it does not land, and
    scoring lands on the fourth and fifth; with the sds all 1 it lands on the third and fourth."""
    reach = [False, False, True, True, True]
    trials, params, options, steps = _scripted_scoring(monkeypatch, list(reach), [1.0, 1.0, 10.0, 1.0, 1.0])
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None)
    assert run.converged and run.iterations == 5
    assert [bool(e.get("noise_spiked")) for e in run.trace] == [False, False, True, False, False]
    assert torch.allclose(params.phi(), 0.5 * (steps[3] + steps[4]).double(), atol=1e-5)
    monkeypatch.undo()  # the first script's patches, before the second's wrap them
    trials, params, options, steps = _scripted_scoring(monkeypatch, list(reach))
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None)
    assert run.converged and run.iterations == 4 and not any(e.get("noise_spiked") for e in run.trace)


def test_scoring_approach_stops_at_its_first_iterate_within_reach_or_stalled(monkeypatch):
    """approach=True: scoring stops at the first iterate within reach (see _within_reach),
    moved on by that iterate's step, and reports it reached; its entries are marked and numbered
    from first_step. Reach scripted (out, out, in: statistics 10³, 10³, 0), and each iterate's filters
    100 higher than the last's (a climb, not a stall, and within the 500 the statistic left). Then,
    out of reach throughout with every gain within its noise, it stops at the first iterate with a
    gain, not reached."""
    reach = [False, False, True, True, True]
    trials, params, options, steps = _scripted_scoring(monkeypatch, reach)
    _climbing_filters(monkeypatch)
    run = scoring_phase.scoring(
        MODEL,
        trials,
        params,
        options,
        torch.Generator().manual_seed(9),
        5,
        None,
        None,
        None,
        approach=True,
        first_step=4,
    )
    assert run.converged and run.iterations == 3 and run.monte_carlo_cov is None
    assert [e["step"] for e in run.trace] == [4, 5, 6] and all(e["approach"] for e in run.trace)
    assert torch.allclose(params.phi(), steps[2].double(), atol=1e-5)  # the third iterate's step, not a mean
    # The gains' noise scripted far above the 100: the second iterate, the first with a gain, is the
    # last, moved on by its step.
    reach[:] = [False] * 5
    monkeypatch.setattr(scoring_phase, "paired_variance", lambda a, b: 1e12)
    steps.clear()
    run = scoring_phase.scoring(
        MODEL, trials, params, options, torch.Generator().manual_seed(10), 5, None, None, None, approach=True
    )
    assert not run.converged and run.iterations == 2 and run.trace[-1]["gain_se"] == pytest.approx(1e6)
    assert torch.allclose(params.phi(), steps[1].double(), atol=1e-5)


def test_scoring_climbs_on_em_trials_first_then_on_all_of_them():
    """With em_trials fewer than the trials, scoring's approach runs on EM's trials and stops once
    within reach (or stalled); scoring goes on from there on all the trials, its steps numbered on;
    the sensory check compares its hypotheses on EM's trials, where the approach goes on; a refit
    from θ̂ (the bootstrap's: no EM) has no approach."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k not in true}
    options = _quick(
        fixed=fixed,
        seed=6,
        max_iterations=4,
        optimizer="scoring",
        em_trials=12,
        uncertainty=False,
        starts=2,
        start_trials=12,
        start_iterations=1,
        sensory_check_iterations=1,
    )
    res = fit(ENS, trials, options)
    assert res.sensory_check["continued"]["trials"] == 12
    scoring = [e for e in res.trace if e["phase"] == "scoring"]
    approach = [e for e in scoring if e.get("approach")]
    assert approach and scoring[: len(approach)] == approach and len(approach) <= options.tuning.scoring_iterations // 2
    assert {e["trials"] for e in approach} == {12} and {e["trials"] for e in scoring[len(approach) :]} == {30}
    # It stops at the first iterate within reach (no landings in it; not where the statistic's noise
    # spiked), or the first that stalls, or at its cap.
    stops = [
        (
            scoring_phase.is_within_reach(e["score_statistic"], e["score_statistic_sd"], None)
            and not e.get("noise_spiked")
        )
        or e.get("gain", math.inf) < 2 * e.get("gain_se", 0)
        for e in approach
    ]
    assert not any(stops[:-1]) and (stops[-1] or len(approach) == options.tuning.scoring_iterations // 2)
    assert [e["step"] for e in scoring] == list(range(1, len(scoring) + 1))
    assert len(scoring) <= options.tuning.scoring_iterations and res.timing["approach_s"] > 0
    refit = fit(ENS, trials, options.replaced(start=res.theta, sigma_a_start=res.sigma_a, starts=1))
    assert refit.trace and not any(e.get("approach") for e in refit.trace) and refit.trace[0]["phase"] == "scoring"
    # Without the approach the check compares on all the trials, where scoring goes on.
    whole = fit(ENS, trials, options.replaced(scoring_approach=False))
    assert whole.sensory_check["continued"]["trials"] == 30 and not any(e.get("approach") for e in whole.trace)


def test_scoring_and_interval_particles_grow_like_the_root_of_the_trials_past_500():
    """The draws' bias in the summed score grows like N / L and the standard errors shrink like 1/√N:
    past 500 trials L grows like √N; set counts and the intervals' cap of 2048 win."""
    o = FitOptions().resolved()  # scoring, 16 particles
    assert o.particles == 16
    assert fit_options.scoring_particle_count(o, 60) == fit_options.scoring_particle_count(o, 500) == 128
    assert fit_options.scoring_particle_count(o, 2000) == 256 and fit_options.uncertainty_particle_count(o, 2000) == 512
    assert (
        fit_options.uncertainty_particle_count(o, 500) == 256
        and fit_options.uncertainty_particle_count(o, 10**6) == 2048
    )
    adam = FitOptions(optimizer="adam").resolved()  # the classical fit keeps its 32
    assert adam.particles == 32 and fit_options.uncertainty_particle_count(adam, 500) == 512
    set_counts = FitOptions.of(scoring_particles=64, uncertainty_particles=300)
    assert (
        fit_options.scoring_particle_count(set_counts, 2000) == 64
        and fit_options.uncertainty_particle_count(set_counts, 2000) == 300
    )
