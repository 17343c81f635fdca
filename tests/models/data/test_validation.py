"""The rules every dataset meets (models/data: validation, units, filters), on tidy CSV read the
exact way `irc fit` reads it: every error code raised at the row and column of a targeted
corruption, summaries and exclusions, units in messages, world noise, wrapped headings."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from models.agent.bundle import load_bundle
from models.data.columns import trial_ids
from models.data.contract import LENGTH_COLUMNS
from models.data.filters import FILTER_ORDER
from models.data.simulate import simulate_dataset
from tests.helpers.trials import concat, first_index_within, raises, six_digits, synthetic_trial, to_csv
from tests.helpers.trials import prepare_csv as ingest


@pytest.fixture(scope="module")
def ensemble():
    return load_bundle("default")


@pytest.fixture(scope="module")
def spec(ensemble):
    return ensemble.spec


@pytest.fixture(scope="module")
def base(ensemble) -> dict[str, np.ndarray]:
    """30 simulated trials in the lab frame, m/rad/s, six significant digits."""
    sim = simulate_dataset(ensemble, trials=30, seed=7)
    cols = {k: (np.asarray(v, dtype=np.int64) if k == "trial" else six_digits(v)) for k, v in sim.columns.items()}
    return cols


@pytest.fixture
def lab(base) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in base.items()}


def test_trial_ids_kept_as_given(spec, base):
    lab = dict(base, trial=np.array([f"a{t}" for t in base["trial"]], dtype=object))
    prepared, _ = ingest(spec, to_csv(lab))
    assert all(isinstance(i, str) and i.startswith("a") for i in prepared.trials.ids)
    padded = dict(base, trial=np.array([f"{t:03d}" for t in base["trial"]], dtype=object))
    assert ingest(spec, to_csv(padded))[0].trials.ids[0] == "001"  # "001" stays text
    # The rule is the column's: "1" (a CSV's, or text in JSON) and 1 (a number in JSON) are one trial.
    rows = np.arange(1, 4)
    assert trial_ids(["1", 2, "3"], rows).tolist() == [1, 2, 3]
    assert trial_ids(np.array([7, 8, 9]), rows).dtype == np.int64
    assert trial_ids(["1", "b", 3], rows).tolist() == ["1", "b", "3"]


def test_summary_counts_excluded_trials(spec, base):
    world = spec.world
    short = synthetic_trial(1001, 1, world=world)
    long = synthetic_trial(1002, spec.max_steps + 2, a_v=0.2, a_w=0.05, world=world)
    longest_kept = synthetic_trial(1003, spec.max_steps + 1, a_v=0.2, a_w=0.05, world=world)
    lab = concat(base, short, long, longest_kept)
    prepared, _ = ingest(spec, to_csv(lab))
    s = prepared.summary
    n_base = len(np.unique(base["trial"]))
    assert s["excluded"] == {
        "too_short": 1,
        "too_long": 1,
        "duration": 0,
        "min_target_distance": 0,
        "rewarded_only": 0,
        "conditions": 0,
        "last_fraction_of_session": 0,
    }
    assert list(s["excluded"]) == list(FILTER_ORDER)
    assert s["filters"] == {} and s["resampling"] == {"method": "none"}
    assert s["n_trials_uploaded"] == n_base + 3 and s["n_trials"] == n_base + 1 == prepared.trials.n
    assert s["n_steps"] == len(base["t"]) + spec.max_steps + 1 == int(prepared.trials.mask.sum())
    assert s["n_rows_uploaded"] == len(lab["t"])
    assert s["dt"] == prepared.dt == world.dt and s["world"]["gain_v"] == world.gain_v
    assert s["units"] == {"length": "m", "angle": "rad", "time": "s"}
    assert math.isclose(s["duration_s"]["max"], spec.max_steps * world.dt)
    assert s["duration_s"]["min"] <= s["duration_s"]["median"] <= s["duration_s"]["max"]
    assert 1001 not in prepared.trials.ids and 1003 in prepared.trials.ids
    json.dumps(s)  # the service stores it as JSON


def test_every_trial_excluded_is_empty(spec):
    lab = concat(synthetic_trial(1, 1), synthetic_trial(2, 1))
    with raises("empty"):
        ingest(spec, to_csv(lab), dt=0.1)
    with raises("empty"):
        ingest(spec, to_csv(synthetic_trial(1, spec.max_steps + 5)))


def test_wrapped_heading_is_accepted_and_unwrapped(spec, base):
    lab = dict(base, heading=np.angle(np.exp(1j * (base["heading"] + 3.0))) - 3.0)  # wrapped, shifted
    i = first_index_within(lab)
    lab["heading"][i : i + 2] += 2 * np.pi
    prepared, _ = ingest(spec, to_csv(lab))
    reference, _ = ingest(spec, to_csv(base))
    h, h0 = prepared.columns["heading"], reference.columns["heading"]
    # Unwrapping restores each trial's heading up to one constant multiple of 2π per trial.
    turns = (h - h0) / (2 * np.pi)
    assert np.allclose(turns, np.round(turns), atol=1e-9)
    assert np.allclose(np.diff(turns)[np.diff(base["trial"]) == 0], 0, atol=1e-9)


def test_world_noise_widens_the_velocity_check(spec):
    noisy = synthetic_trial(1, 20, world=spec.world, noise=(0.05, 0.0), seed=3)
    with raises("kinematics-mismatch", row=3, column="v"):
        ingest(spec, to_csv(noisy))
    prepared, _ = ingest(spec, to_csv(noisy), world={"proc_noise_v": 0.05})
    assert prepared.world["proc_noise_v"] == 0.05


@pytest.mark.parametrize(
    "column,value,code",
    [("x", "nan", "not-finite"), ("v", "inf", "not-finite"), ("y", "abc", "not-a-number"), ("w", "", "not-a-number")],
)
def test_bad_cell_named_by_row_and_column(spec, lab, column, value, code):
    i = first_index_within(lab)
    lab[column] = lab[column].astype(object)
    lab[column][i] = value
    with raises(code, row=i + 2, column=column):  # CSV rows are file lines; the header is line 1
        ingest(spec, to_csv(lab))


def test_missing_and_unknown_columns(spec, lab):
    with raises("missing-column", column="w"):
        ingest(spec, to_csv({k: v for k, v in lab.items() if k != "w"}))
    with raises("unknown-column", column="speed") as info:
        ingest(spec, to_csv(dict(lab, speed=lab["v"])))
    assert "speed" in str(info.value)
    with raises("unknown-column", column="Trial"):
        ingest(spec, to_csv({("Trial" if k == "trial" else k): v for k, v in lab.items()}))


def test_time_must_increase_within_a_trial(spec, lab):
    i = first_index_within(lab)
    repeated = dict(lab, t=lab["t"].copy())
    repeated["t"][i] = repeated["t"][i - 1]
    with raises("non-monotone-time", row=i + 2, column="t") as info:
        ingest(spec, to_csv(repeated))
    assert "repeats" in str(info.value)
    backwards = dict(lab, t=lab["t"].copy())
    backwards["t"][i] = backwards["t"][i - 1] - 0.05
    with raises("non-monotone-time", row=i + 2, column="t"):
        ingest(spec, to_csv(backwards))


def test_time_step_must_be_the_declared_dt(spec, lab):
    i = first_index_within(lab)
    jitter = dict(lab, t=lab["t"].copy())
    jitter["t"][i] += 0.03
    with raises("dt-mismatch", row=i + 2, column="t"):
        ingest(spec, to_csv(jitter))
    start = int(np.flatnonzero(lab["trial"] == lab["trial"][0])[0])
    with raises("dt-mismatch", row=start + 3, column="t"):  # declared 0.05 s, data at 0.1 s
        ingest(spec, to_csv(lab), dt=0.05)


def test_dt_must_be_the_ensembles(spec, lab):
    slow = dict(lab, t=lab["t"] * 2)
    with raises("dt-mismatch", field="dt") as info:
        ingest(spec, to_csv(slow))
    assert "0.2" in str(info.value) and "0.1" in str(info.value)


def test_action_out_of_range(spec, lab):
    i = first_index_within(lab, 2)
    lab["action_v"][i] = 1.5
    with raises("action-out-of-range", row=i + 2, column="action_v") as info:
        ingest(spec, to_csv(lab))
    assert str(info.value) == f"row {i + 2}, column action_v: 1.5 is outside [-1, 1]"
    lab["action_v"][i] = 1.0 + 1e-7  # rounding: accepted and clipped
    lab["v"][i + 1] = spec.world.gain_v * 1.0
    prepared, _ = ingest(spec, to_csv(lab))
    assert prepared.columns["action_v"].max() == 1.0


def test_kinematics_inconsistent_with_declared_gain(spec, lab):
    moving = np.flatnonzero((np.diff(lab["trial"]) == 0) & (np.abs(lab["action_v"][:-1]) > 0.01))
    row = int(moving[0]) + 1 + 2  # the row after the first move, as a file line
    with raises("kinematics-mismatch", row=row, column="v") as info:
        ingest(spec, to_csv(lab), world={"gain_v": 3.0})
    assert "expected" in str(info.value) and "found" in str(info.value)
    # In the lab's units: a cm upload is told about cm/s.
    cm = dict(lab, **{c: lab[c] * 100 for c in LENGTH_COLUMNS})
    with raises("kinematics-mismatch", row=row, column="v") as info:
        ingest(spec, to_csv(cm), length_unit="cm", world={"gain_v": 3.0})
    assert "cm/s" in str(info.value)


def test_kinematics_position_jump(spec, lab):
    i = first_index_within(lab)
    lab["x"][i] += 0.05
    with raises("kinematics-mismatch", row=i + 2, column="x"):
        ingest(spec, to_csv(lab))


def test_target_must_stay_put(spec, lab):
    i = first_index_within(lab)
    lab["target_y"][i:] += 0.5
    with raises("target-moved", row=i + 2, column="target_y"):
        ingest(spec, to_csv(lab))


def test_optional_columns_are_validated(spec, lab):
    lab["rewarded"] = np.array(["yes"] + ["1"] * (len(lab["t"]) - 1), dtype=object)
    with raises("invalid-value", row=2, column="rewarded"):
        ingest(spec, to_csv(lab))


def test_declared_world_is_applied(spec, lab):
    with raises("kinematics-mismatch", row=3, column="w"):
        ingest(spec, to_csv(lab), world={"gain_w": 1.0})
