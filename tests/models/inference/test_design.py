"""Experiment design (models/inference/design.py): the trials needed to reach a variance, on
information matrices whose answer is known by hand, and the design of a tiny grid at a fit's
estimate: every interval ratio at most 1 (information never widens an interval), the best and
worst types the argmin and argmax of the ratios, a parameter whose variance lies mostly between
the networks not reachable by more trials."""

from __future__ import annotations

import math

import pytest
import torch

from models.inference.design import MAX_TRIALS, DesignOptions, design, trials_to_reach
from tests.models.inference.common import ENS, SPEC, simulate

D = torch.float64


def test_trials_to_reach_is_the_fewest_n_that_gets_there():
    information = torch.eye(2, dtype=D)
    per_trial = torch.diag(torch.tensor([1.0, 0.0], dtype=D))  # the second component: never informed
    target = torch.tensor([0.25, 0.25], dtype=D)
    # 1 / (1 + n) ≤ 0.25 first at n = 3; the second stays at 1.
    assert trials_to_reach(information, per_trial, torch.zeros(2, dtype=D), target) == [3, None]
    # A between-network sd of 0.3 leaves 0.16 for the data: 1 / (1 + n) ≤ 0.16 first at n = 6 (1/6 > 0.16).
    assert trials_to_reach(information, per_trial, torch.tensor([0.3, 0.0], dtype=D), target) == [6, None]
    # A between-network variance over the target: no number of trials reaches it.
    assert trials_to_reach(information, per_trial, torch.tensor([0.6, 0.0], dtype=D), target) == [None, None]


def test_trials_to_reach_sees_the_correlation_between_components():
    """[(I + n·1)⁻¹]_00 = (2 + n) / ((2 + n)² − 1) for I = [[2, 1], [1, 2]]: 10/99 > 0.1 at n = 8,
    11/120 ≤ 0.1 at n = 9."""
    information = torch.tensor([[2.0, 1.0], [1.0, 2.0]], dtype=D)
    got = trials_to_reach(
        information, torch.eye(2, dtype=D), torch.zeros(2, dtype=D), torch.tensor([0.1, 0.1], dtype=D)
    )
    assert got == [9, 9]
    # Past MAX_TRIALS counts as not reachable: a target only MAX_TRIALS + 1000 trials would reach.
    far = torch.tensor([1.0 / (1 + MAX_TRIALS + 1000)], dtype=D)
    assert trials_to_reach(torch.eye(1, dtype=D), torch.eye(1, dtype=D), torch.zeros(1, dtype=D), far) == [None]


THETA = {"gain_v": 1.6, "gain_w": 1.5, "goal_radius": 0.5, "obs_noise_v": 0.3, "obs_noise_w": 0.3}


def _fit_json(between: dict[str, float]) -> dict:
    theta = SPEC.theta_dict(SPEC.theta_vector(THETA))
    return {
        "estimates": theta,
        "motor_noise": {"action_v": 0.05, "action_w": 0.05},
        "free": list(SPEC.theta_names),
        "fixed": {},
        "between_network": {"errors": between},
    }


def test_a_tiny_design_ranks_its_cells_and_never_widens_an_interval():
    torch.manual_seed(0)
    trials = simulate(THETA, 8, seed=5)
    grid = DesignOptions(distances=(1.5, 3.5), bearings_deg=(-30.0, 30.0), per_candidate=4, particles=16, seed=2)
    steps = []
    plan = design(
        ENS, trials, _fit_json({"goal_radius": 10.0}), grid, progress=lambda done, of: steps.append((done, of))
    )

    assert steps == [(k, 5) for k in range(1, 6)]  # the recorded trials, then each cell
    assert plan["recorded_trials"] == 8 and plan["per_candidate"] == 4 and plan["particles"] == 16
    assert plan["grid"] == {"distances": [1.5, 3.5], "bearings_deg": [-30.0, 30.0]}
    cells = [(c["distance"], c["bearing_deg"]) for c in plan["candidates"]]
    assert cells == [(1.5, -30.0), (1.5, 30.0), (3.5, -30.0), (3.5, 30.0)]
    names = list(SPEC.theta_names)
    assert list(plan["per_parameter"]) == names and set(plan["data_std_errors"]) == set(names)
    for c in plan["candidates"]:
        assert set(c["interval_ratio"]) == set(names)
        assert all(0 < r <= 1 + 1e-9 for r in c["interval_ratio"].values()), c
    for name, per in plan["per_parameter"].items():
        ratios = {(c["distance"], c["bearing_deg"]): c["interval_ratio"][name] for c in plan["candidates"]}
        best, worst = min(ratios, key=ratios.get), max(ratios, key=ratios.get)
        assert (per["best"]["distance"], per["best"]["bearing_deg"]) == best
        assert per["best"]["interval_ratio"] == ratios[best] == min(ratios.values())
        assert (per["worst"]["distance"], per["worst"]["bearing_deg"]) == worst
        assert per["worst"]["interval_ratio"] == max(ratios.values())
        assert 0 < per["recorded_mix_interval_ratio"] <= 1 + 1e-9
        assert math.isfinite(plan["data_std_errors"][name]) and plan["data_std_errors"][name] > 0
        if name != "goal_radius":  # no between-network part: all of the variance is the data's
            assert per["between_network_share"] == 0.0
            # so where no number of trials halves it, the reason is the trials' information
            assert per["not_reachable_because"] == (
                None if per["trials_to_halve_interval"] else "too little information"
            )
    # goal_radius: a between-network sd far past the data's, so (nearly) all of its variance lies
    # between the networks; more trials cannot halve the interval and barely narrow it.
    goal = plan["per_parameter"]["goal_radius"]
    assert goal["between_network_share"] == pytest.approx(1.0, abs=0.01)
    assert goal["trials_to_halve_interval"] is None and goal["recorded_mix_trials_to_halve_interval"] is None
    assert goal["not_reachable_because"] == "between networks"
    assert goal["best"]["interval_ratio"] > 0.99
