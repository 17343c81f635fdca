"""The sensory check: the other observation-noise hypotheses."""

import pytest
import torch

from models.inference import FitOptions
from models.inference.em import Run
from models.inference.parameters import Parameters
from models.inference.sensory import sensory_check, sensory_twins
from tests.models.inference.common import MODEL, SPEC, _quick, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_sensory_twins_cover_every_other_regime_of_the_free_observation_noises():
    theta = SPEC.theta_vector({"obs_noise_v": 0.05, "obs_noise_w": 0.5, "gain_v": 2.4})
    iv, iw = SPEC.index("obs_noise_v"), SPEC.index("obs_noise_w")
    unit = SPEC.theta_to_unit(theta)
    assert float(unit[iv]) < 0 < float(unit[iw])  # the estimate's regime: (low, high)
    others = [i for i in range(SPEC.theta_dim) if i not in (iv, iw)]

    def twins(fixed):
        options = FitOptions(fixed=fixed)
        params = Parameters(SPEC, options.fixed, theta, 0.1, torch.float32)
        return [SPEC.theta_to_unit(t.theta().detach()) for t in sensory_twins(SPEC, params, options)]

    regimes = set()
    for u in twins({}):
        assert torch.allclose(u[others], unit[others], atol=1e-4)
        assert abs(float(u[iv])) == pytest.approx(0.75, abs=1e-4) and abs(float(u[iw])) == pytest.approx(0.75, abs=1e-4)
        regimes.add((float(u[iv]) > 0, float(u[iw]) > 0))
    assert regimes == {(False, False), (True, False), (True, True)}
    (only_w,) = twins({"obs_noise_v": 0.05})
    assert float(SPEC.theta_from_unit(only_w)[iv]) == pytest.approx(0.05, rel=1e-5)
    assert float(only_w[iw]) == pytest.approx(-0.75, abs=1e-4)
    assert twins({"obs_noise_v": 0.05, "obs_noise_w": 0.5}) == []


def test_sensory_check_runs_the_hypothesis_to_the_cap_when_calm_and_the_estimate_to_its_stop():
    """A tolerance so loose that every iteration with a gain is calm: the estimate's continued run
    stops at its second iteration, the hypothesis's goes on to max_iterations (and says it was calm)."""
    trials = simulate({"obs_noise_v": 0.8}, 24, seed=32)
    options = _quick(
        seed=3, sensory_check_iterations=2, max_iterations=4, tol=1e9, patience=1, fixed={"obs_noise_w": 0.5}
    )
    params = Parameters(SPEC, options.fixed, SPEC.theta_vector({"obs_noise_v": 0.067}), 0.05, torch.float32)
    outcome, trace, *_ = sensory_check(
        MODEL,
        trials,
        trials,
        trials,
        params,
        Run(0.0, 1, False, [], None),
        options,
        torch.Generator().manual_seed(5),
        None,
        None,
        1,
    )
    assert outcome["continued"]["iterations"] == 4 and outcome["continued"]["converged"]
    assert outcome["continued"]["estimate_continued"] == {"iterations": 2, "converged": True}
    assert sum(bool(e.get("continued")) for e in trace) == 4 and [e["phase"] for e in trace].count("em") == 2


def test_sensory_check_takes_another_hypothesis_only_when_it_explains_the_actions_better():
    """An agent that ignores its observations (high observation noise). From an estimate that has
    it trusting them, the check's run from the other half wins; from the truth, it does not.
    (obs_noise_w is fixed: one other hypothesis each, to keep the test short.)"""
    true = {"gain_v": 1.9, "obs_noise_v": 0.8, "obs_noise_w": 0.5}
    trials = simulate(true, 40, seed=31)
    options = _quick(seed=3, sensory_check_iterations=3, fixed={"obs_noise_w": 0.5})
    outcomes = {}
    for name, start in (("trusting", {**true, "gain_v": 1.6, "obs_noise_v": 0.067}), ("truth", true)):
        params = Parameters(SPEC, options.fixed, SPEC.theta_vector(start), 0.05, torch.float32)
        # (From 4 the run from the other half ended 3 short: 40 trials, 8 iterations.)
        gen = torch.Generator().manual_seed(5)
        # The trusting estimate's EM had not converged: it gets as much EM as the hypothesis before
        # the two are compared.
        estimate_run = Run(0.0, 1, name == "truth", [], None)
        outcome, trace, chosen, run, start_filter = sensory_check(
            MODEL, trials, trials, trials, params, estimate_run, options, gen, None, None, 5
        )
        assert [e["iteration"] for e in trace] == list(range(5, 5 + len(trace)))
        assert len(outcome["hypotheses"]) == 1
        # the short run, the best hypothesis's continued EM run, and (trusting) the estimate's
        continued = outcome["continued"]
        assert [(e["phase"], bool(e.get("continued"))) for e in trace][: 3 + continued["iterations"]] == [
            ("sensory check", False)
        ] * 3 + [("sensory check", True)] * continued["iterations"]
        assert continued["particles"] == options.tuning.scoring_particles and continued["hypothesis"] == 0
        # The hypothesis's run goes on to the cap, calm or not (EM's calm is no sign of a maximum).
        assert continued["iterations"] == options.max_iterations
        assert (chosen is not None) == (run is not None)
        assert start_filter.obs.shape[1] == options.tuning.scoring_particles
        outcomes[name] = (outcome, trace, chosen, run, float(start_filter.log_marginal.sum()))
    outcome, trace, twin, run, start_ll = outcomes["trusting"]
    continued, again = outcome["continued"], outcome["continued"]["estimate_continued"]
    assert [e["phase"] for e in trace[-again["iterations"] :]] == ["em"] * again["iterations"]
    assert again["iterations"] >= 1  # beside the hypothesis's run, and compared after it
    assert (
        outcome["switched"]
        and continued["log_likelihood"] > continued["estimate_log_likelihood"] + 2 * continued["difference_se"]
    )
    # In the half of the range it started from (unit 0.75), the agent ignoring its observations (0.28 here, 0.8 true).
    assert SPEC.theta_to_unit(twin.theta().detach())[SPEC.index("obs_noise_v")] > 0
    assert continued["end"] == SPEC.theta_dict(twin.theta().detach())
    assert run.iterations == continued["iterations"]
    assert start_ll == continued["log_likelihood"]  # the filter scoring goes on from is the winner's
    outcome, trace, chosen, run, start_ll = outcomes["truth"]
    assert not outcome["switched"] and chosen is None and "estimate_continued" not in outcome["continued"], outcome
    assert start_ll == outcome["continued"]["estimate_log_likelihood"]
