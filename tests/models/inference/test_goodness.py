"""The goodness-of-fit warnings (models/inference/goodness.py): a misfit beyond MISFIT_Z and each
estimate on an edge of the prior box, also when the fit simulated no replicates and its report
holds only the edges."""

from models.inference.goodness import MISFIT_Z, goodness_warnings

EDGE = {"name": "goal_radius", "edge": "upper", "value": 0.999, "box": [0.3, 1.0]}


def test_an_estimate_on_the_edge_is_told_without_simulated_replicates():
    warnings = goodness_warnings({"at_box_edge": [EDGE]}, [EDGE])
    assert len(warnings) == 1 and warnings[0].startswith("goal_radius = 0.999 sits on the upper edge")


def test_a_misfit_is_told_with_its_worst_trials_and_a_fit_within_reach_is_not():
    report = {"z": -MISFIT_Z - 1, "difference": -120.0, "trials_below": 2, "worst_trials": [{"trial": 7}, {"trial": 9}]}
    (misfit,) = goodness_warnings(report, [])
    assert "explains these data worse" in misfit and "(worst: 7, 9)" in misfit and "ln p̂ is 120 below" in misfit
    assert "refit from more starts (options.starts)" in misfit
    assert goodness_warnings({**report, "z": -MISFIT_Z + 0.5}, []) == []
