"""A whole fit: recovery, refusals, warnings, cancellation."""

import copy
import math

import pytest

from models.inference import FitCancelled, FitOptions, diagnostics, fit
from models.inference.em import Run
from tests.models.inference.common import ENS, SPEC, _quick, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_fit_recovers_a_believed_gain_and_keeps_fixed_parameters_fixed():
    true = {"gain_v": 1.5, "goal_radius": 0.6}
    trials = simulate(true, 80, seed=4)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k not in ("gain_v", "goal_radius")}
    seen = []
    res = fit(ENS, trials, _quick(fixed=fixed, seed=5), progress=seen.append)
    assert abs(res.theta["gain_v"] - 1.5) / 1.5 < 0.05
    assert abs(res.theta["goal_radius"] - 0.6) / 0.6 < 0.2
    for k, v in fixed.items():
        assert res.theta[k] == pytest.approx(v, rel=1e-6)
        assert all(e["theta"][k] == pytest.approx(v, rel=1e-6) for e in seen)
    assert res.free == ["gain_v", "goal_radius"] and set(res.intervals) == {"gain_v", "goal_radius"}
    lo, hi = res.intervals["gain_v"]
    assert lo < res.theta["gain_v"] < hi
    assert seen and seen[-1]["iteration"] == res.iterations
    assert math.isfinite(res.log_likelihood) and res.aic > -2 * res.log_likelihood
    assert res.log_likelihood_se is not None and res.log_likelihood_se > 0  # the intervals' two filters


def test_unknown_or_incompatible_options_are_refused():
    trials = simulate({}, 3, seed=6)
    with pytest.raises(ValueError, match="no posterior draws"):
        fit(ENS, trials, FitOptions(estimator="prior-samples", optimizer="scoring"))
    with pytest.raises(ValueError, match="unknown optimizer"):
        fit(ENS, trials, FitOptions(optimizer="newton"))
    with pytest.raises(ValueError, match="unknown latent"):
        fit(ENS, trials, FitOptions.of(latent="beliefs"))


def test_out_of_box_values_are_refused():
    trials = simulate({}, 3, seed=6)
    with pytest.raises(ValueError, match="outside the prior box"):
        fit(ENS, trials, _quick(fixed={"gain_v": 10.0}))
    with pytest.raises(ValueError, match="outside the prior box"):
        fit(ENS, trials, _quick(start={"goal_radius": 0.01}))
    with pytest.raises(KeyError, match="unknown θ component"):
        fit(ENS, trials, _quick(fixed={"gain": 1.0}))


def test_a_fit_that_stops_at_its_cap_says_so_in_its_warnings():
    """A fit whose optimizer spends its cap (one scoring iteration cannot land twice; one EM
    iteration cannot be calm twice) warns that it did not converge and how; a converged one and one
    whose refinement reached the maximum do not."""
    trials = simulate({"gain_v": 1.5}, 20, seed=8)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k != "gain_v"}
    scoring = fit(
        ENS, trials, _quick(fixed=fixed, optimizer="scoring", max_iterations=1, scoring_iterations=1, uncertainty=False)
    )
    em = fit(ENS, trials, _quick(fixed=fixed, max_iterations=1, uncertainty=False))
    for res, how in (
        (scoring, "scoring stopped at its cap of 1 iteration without landing on the maximum (last score statistic"),
        (em, "EM stopped at its cap of 1 iteration still gaining"),
    ):
        notes = [w for w in res.warnings if w.startswith("the fit did not converge")]
        assert not res.converged and len(notes) == 1 and how in notes[0], res.warnings
    for converged, refinement in ((True, None), (False, {"reached": True})):
        res = copy.copy(em)
        res.converged, res.refinement, res.warnings = converged, refinement, []
        diagnostics.warn_not_converged(res, "adam", Run(0.0, 1, converged, [], None))
        assert res.warnings == []


def test_fit_can_be_cancelled_between_iterations():
    trials = simulate({}, 5, seed=7)
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 2

    with pytest.raises(FitCancelled):
        fit(ENS, trials, _quick(max_iterations=10), should_cancel=cancel)
