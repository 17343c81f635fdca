"""The hierarchical group model on Gaussian cell summaries drawn from it: recovery, calibration of
the population intervals, shrinkage, the condition-effect test, and refusals."""

import math

import pytest
import torch

from models.inference.group import (
    Cell,
    GroupModel,
    check_model,
    fit_group,
    from_population_scale,
    to_population_scale,
)
from models.task.spec import default_spec

SPEC = default_spec()
NAMES = SPEC.theta_names
# Two free components (the rest fixed) keep the calibration loops fast.
TWO = GroupModel(roles={n: "fixed" for n in NAMES[2:]})


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny problems: threads only add overhead
    yield
    torch.set_num_threads(threads)


def _groups(gen, model=TWO, subjects=20, spread=0.4, conditions=(None,), effect=0.0):
    """Cells whose estimates are the truth plus Gaussian noise of a known (diagonal) covariance."""
    free = [n for n in NAMES if model.role(n) != "fixed"]
    f = len(free)
    mu = 0.5 * torch.randn(f, generator=gen, dtype=torch.float64)
    sigma = torch.tensor([0.0 if model.role(n) == "shared" else spread for n in free], dtype=torch.float64)
    shift = torch.tensor([effect if n in model.effects else 0.0 for n in free], dtype=torch.float64)
    cells, truths = [], []
    for s in range(subjects):
        b = sigma * torch.randn(f, generator=gen, dtype=torch.float64)
        for c in conditions:
            sd = 0.1 + 0.4 * torch.rand(f, generator=gen, dtype=torch.float64)
            true = mu + b + (shift if c == conditions[-1] and len(conditions) > 1 else 0.0)
            y = true + sd * torch.randn(f, generator=gen, dtype=torch.float64)
            theta = {n: from_population_scale(SPEC.theta[SPEC.index(n)], float(v)) for n, v in zip(free, y)}
            result = {"estimates": theta, "intervals_90": {}, "converged": True}
            cells.append(Cell(f"s{s}", c, tuple(free), y, torch.diag(sd**2), result))
            truths.append(true)
    return cells, mu, sigma, truths


def test_the_population_intervals_hold_about_90_percent_over_groups():
    gen = torch.Generator().manual_seed(2)
    hits_mean, hits_spread, groups = 0, 0, 40
    for _ in range(groups):
        cells, mu, sigma, _ = _groups(gen)
        fitted = fit_group(SPEC, cells, TWO)
        for j, n in enumerate(NAMES[:2]):
            low, high = fitted.population[n]["interval_90"]
            true = from_population_scale(SPEC.theta[j], float(mu[j]))
            hits_mean += low <= true <= high
        low, high = fitted.population["gain_v"]["spread_interval_90"]
        hits_spread += low <= float(sigma[0]) <= high
    # 90 % nominal: 72 of 80 and 36 of 40 expected; the bands are about ±3 binomial sd.
    assert 64 <= hits_mean <= 79
    assert 31 <= hits_spread <= 40


def test_shrunk_estimates_are_closer_to_the_truth_than_the_independent_ones():
    gen = torch.Generator().manual_seed(3)
    shrunk, independent = 0.0, 0.0
    for _ in range(5):
        cells, _, _, truths = _groups(gen, spread=0.2)
        fitted = fit_group(SPEC, cells, TWO)
        for cell, subject, true in zip(cells, fitted.subjects, truths):
            for j, n in enumerate(NAMES[:2]):
                c = SPEC.theta[j]
                shrunk += (to_population_scale(c, subject["estimates"][n])[0] - float(true[j])) ** 2
                independent += (float(cell.estimate[j]) - float(true[j])) ** 2
    assert shrunk < 0.8 * independent


def test_a_shared_component_has_no_spread_and_an_interval_from_all_subjects():
    gen = torch.Generator().manual_seed(4)
    model = TWO._replace(roles={**TWO.roles, "gain_w": "shared"})
    cells, mu, _, _ = _groups(gen, model=model, subjects=30)
    fitted = fit_group(SPEC, cells, model)
    assert "spread" not in fitted.population["gain_w"]
    assert fitted.components["gain_w"]["role"] == "shared"
    entry = fitted.population["gain_w"]
    # One value for all: each subject's shrunk gain_w is the population's.
    assert all(s["estimates"]["gain_w"] == pytest.approx(entry["mean"]) for s in fitted.subjects)
    assert abs(entry["scale_mean"] - float(mu[1])) < 4 * entry["scale_se"]


def test_a_condition_effect_is_detected_and_its_absence_is_not():
    gen = torch.Generator().manual_seed(5)
    model = TWO._replace(effects=("gain_v",))
    detected, false_positives, groups = 0, 0, 20
    for _ in range(groups):
        cells, _, _, _ = _groups(gen, model=model, conditions=("saline", "drug"), effect=0.4)
        effect = fit_group(SPEC, cells, model).effects["gain_v"]
        detected += effect["test"]["p_value"] < 0.10
        assert effect["reference"] == "saline" and set(effect["shifts"]) == {"drug"}
        cells, _, _, _ = _groups(gen, model=model, conditions=("saline", "drug"), effect=0.0)
        false_positives += fit_group(SPEC, cells, model).effects["gain_v"]["test"]["p_value"] < 0.10
    assert detected >= 17  # an effect of one population spread, within subjects: nearly always
    assert false_positives <= 5  # 2 expected at the 10 % level


def test_a_cell_from_a_fit_result_moves_its_covariance_to_the_population_scale():
    c = SPEC.theta[SPEC.index("goal_radius")]
    theta = 0.5 * (c.low + c.high)
    result = {
        "free": ["goal_radius", "obs_noise_v"],
        "estimates": {"goal_radius": theta, "obs_noise_v": 0.3},
        "std_errors": {"goal_radius": 0.01, "obs_noise_v": 0.2},  # fit scale: θ, and ln θ for noises
        "correlation": [[1.0, 0.5], [0.5, 1.0]],
    }
    cell = Cell.from_result(SPEC, "m1", None, result)
    slope = 1.0 / ((c.high - c.low) * 0.25)  # d logit(p)/dθ at p = ½
    assert float(cell.estimate[0]) == pytest.approx(0.0, abs=1e-12)
    assert float(cell.estimate[1]) == pytest.approx(math.log(0.3))
    assert float(cell.covariance[0, 0]) == pytest.approx((0.01 * slope) ** 2, rel=1e-6)
    assert float(cell.covariance[1, 1]) == pytest.approx(0.04, rel=1e-6)
    assert float(cell.covariance[0, 1]) == pytest.approx(0.5 * 0.01 * slope * 0.2, rel=1e-6)
    with pytest.raises(ValueError, match="no intervals"):
        Cell.from_result(SPEC, "m2", None, {**result, "std_errors": {}})


def test_the_scale_maps_invert_each_other_inside_the_box():
    for c in SPEC.theta:
        for fraction in (0.01, 0.3, 0.9):
            theta = (
                math.exp(math.log(c.low) + fraction * math.log(c.high / c.low))
                if c.log
                else c.low + fraction * (c.high - c.low)
            )
            assert from_population_scale(c, to_population_scale(c, theta)[0]) == pytest.approx(theta, rel=1e-9)


@pytest.mark.parametrize(
    ("model", "conditions", "message"),
    [
        (GroupModel(effects=("goal_radius", "goal_radius")), ["a", "b"], "named twice"),
        (GroupModel(roles={"goal_radius": "wobbly"}), [None], "not one of"),
        (GroupModel(effects=("goal_radius",)), [None], "at least two conditions"),
        (GroupModel(roles={"goal_radius": "fixed"}, effects=("goal_radius",)), ["a", "b"], "is fixed"),
        (GroupModel(effects=("goal_radius",), reference="c"), ["a", "b"], "no condition 'c'"),
        (GroupModel(roles={n: "fixed" for n in NAMES}), [None], "nothing to fit"),
    ],
)
def test_a_bad_group_model_is_refused_naming_the_problem(model, conditions, message):
    with pytest.raises(ValueError, match=message):
        check_model(SPEC, model, conditions)


def test_an_unknown_component_is_refused():
    with pytest.raises(KeyError, match="wobble"):
        check_model(SPEC, GroupModel(roles={"wobble": "random"}), [None])


def test_cells_fitted_with_other_free_components_are_refused():
    gen = torch.Generator().manual_seed(6)
    cells, _, _, _ = _groups(gen)
    with pytest.raises(ValueError, match="the group model needs"):
        fit_group(SPEC, cells, GroupModel())  # the cells have 2 free components, the model 9
