"""Resampling to the ensemble's Δt (models/data/resample.py): a 60 Hz rig, irregular frames, linear
recordings, the re-integrated path checked against the recorded one, wrong gains or units refused."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from models.agent.bundle import load_bundle
from models.data.contract import ANGLE_COLUMNS, DEFAULT_POSITION_TOLERANCE, LENGTH_COLUMNS, DataContractError
from models.data.declaration import Declaration
from models.data.validation import prepare
from models.task.spec import World
from tests.helpers.trials import concat, held_mean, raises, rig, rig_trial, smooth_trial, to_csv
from tests.helpers.trials import prepare_csv as ingest


@pytest.fixture(scope="module")
def spec():
    return load_bundle("default").spec


def test_resample_none_refuses_another_step_and_suggests_resampling(spec):
    with raises("dt-mismatch", field="dt") as info:
        ingest(spec, to_csv(rig(2)))
    assert '"resample": "hold"' in str(info.value)
    with raises("dt-mismatch", row=3, column="t") as info:  # irregular frames, at no one Δt
        ingest(spec, to_csv(rig(1, jitter=0.3, rate=10.0)), dt=0.1)
    assert "resample" in str(info.value)


def test_hold_resamples_a_60_hz_rig_to_the_ensembles_step(spec):
    lab = rig(4)
    prepared, _ = ingest(spec, to_csv(lab), resample="hold")
    c, dt, world = prepared.columns, prepared.dt, spec.world
    assert dt == world.dt and prepared.trials.n == 4
    first = c["trial"] == 1
    t, source = c["t"][first], lab["trial"] == 1
    assert np.allclose(t, np.arange(len(t)) * dt) and t[-1] <= 4.0 + 1e-9 and len(t) == 41
    # Actions: the mean of the held joystick over each new step; the last row keeps the stop.
    for k in (0, 7, 23, 39):
        expected = held_mean(lab["t"][source], lab["action_v"][source], t[k], t[k + 1])
        assert c["action_v"][first][k] == pytest.approx(expected, abs=2e-4)
    assert c["action_v"][first][-1] == 0.0 and c["action_w"][first][-1] == 0.0
    # Velocities by the world from those actions; the rig's own velocities agree exactly.
    assert np.allclose(c["v"][first][1:], world.gain_v * c["action_v"][first][:-1], rtol=1e-10, atol=1e-12)
    r = prepared.summary["resampling"]
    assert r["method"] == "hold" and r["target_dt"] == dt
    assert r["source_rate_hz"]["median"] == pytest.approx(60.0)
    assert 0 < r["max_position_deviation_m"] < DEFAULT_POSITION_TOLERANCE == r["position_tolerance_m"]
    assert r["max_velocity_deviation"]["v"] < 1e-9 and r["max_heading_deviation_rad"] < 1e-9
    assert prepared.summary["dt"] == dt and prepared.summary["n_rows_uploaded"] == len(lab["t"])
    json.dumps(prepared.summary)
    # The resampled dataset is a valid one at the ensemble's step: the plain checks pass on it.
    again = prepare(prepared.columns, Declaration(), spec)
    assert again.trials.n == 4
    # The same trials in cm, deg and ms are the same trials (the content hash: tests/app/ingest).
    cm = dict(
        lab,
        **{k: lab[k] * 100 for k in LENGTH_COLUMNS},
        **{k: np.rad2deg(lab[k]) for k in ANGLE_COLUMNS},
        t=lab["t"] * 1000,
    )
    in_cm, _ = ingest(spec, to_csv(cm), resample="hold", length_unit="cm", angle_unit="deg", time_unit="ms")
    assert all(np.array_equal(in_cm.columns[k], prepared.columns[k]) for k in prepared.columns)


def test_hold_is_exact_for_a_joystick_that_changes_on_the_new_steps(spec):
    coarse = np.array([0.8, 0.8, 0.3, -0.2, 0.5, 0.5, 0.0])  # one action per 0.1 s step
    frames = np.arange(0, 0.6 + 1e-9, 0.02)  # 50 Hz
    held = coarse[np.minimum(np.floor(frames / 0.1 + 1e-9).astype(int), len(coarse) - 1)]
    prepared, _ = ingest(spec, to_csv(rig_trial(1, frames, held, 0.5 * held)), resample="hold")
    assert np.allclose(prepared.columns["action_v"], coarse, atol=1e-12)
    assert np.allclose(prepared.columns["action_w"], 0.5 * coarse, atol=1e-12)


def test_irregular_frames_are_fine_when_resampling(spec):
    lab = concat(rig(3, jitter=0.45), smooth_trial(9, rate=83.0, jitter=0.3))  # two rigs' rates in one upload
    prepared, _ = ingest(spec, to_csv(lab), resample="hold")
    r = prepared.summary["resampling"]
    assert prepared.trials.n == 4 and r["max_position_deviation_m"] < 0.1
    assert r["source_rate_hz"]["min"] == pytest.approx(60.0, rel=0.05)  # the median frame of each trial
    assert r["source_rate_hz"]["max"] == pytest.approx(83.0, rel=0.05)


def test_linear_resamples_continuously_recorded_signals(spec):
    # An analog recording: v(t) = G_v a(t) at every instant (no frame lag), sampled at 100 Hz.
    times = np.arange(0, 3.0 + 1e-9, 0.01)
    a_v = 0.5 + 0.3 * np.sin(times)
    g = spec.world.gain_v
    x = g * (0.5 * times + 0.3 * (1 - np.cos(times)))  # ∫ G_v a dt, a straight path
    lab = {
        "trial": np.ones(len(times), dtype=np.int64),
        "t": times,
        "x": x,
        "y": 0 * x,
        "heading": 0 * x,
        "v": g * a_v,
        "w": 0 * x,
        "action_v": a_v,
        "action_w": 0 * x,
        "target_x": 0 * x + 3.0,
        "target_y": 0 * x + 0.5,
    }
    prepared, _ = ingest(spec, to_csv(lab), resample="linear")
    r = prepared.summary["resampling"]
    assert r["method"] == "linear" and r["max_position_deviation_m"] < 1e-3
    assert r["max_velocity_deviation"]["v"] < 1e-3


def test_resampling_that_leaves_the_recorded_path_names_the_trial(spec):
    lab = rig(3)
    bad = lab["trial"] == 2
    drift = np.where(bad, 0.2 * lab["t"] / 4.0, 0.0)  # trial 2's positions drift 0.2 m off its velocities
    lab["x"] = lab["x"] + drift * np.cos(lab["heading"] + np.pi / 2)
    lab["y"] = lab["y"] + drift * np.sin(lab["heading"] + np.pi / 2)
    with pytest.raises(DataContractError) as info:
        ingest(spec, to_csv(lab), resample="hold")
    e = info.value
    assert e.code == "resample-mismatch" and e.column in ("x", "y")
    assert re.search(r"trial 2 leaves its recorded path by up to 0\.1[5-9]\d* m", str(e)), str(e)
    assert "position_tolerance = 0.1 m" in str(e)
    first_row_of_trial_2 = int(np.flatnonzero(bad)[0]) + 2
    assert e.row > first_row_of_trial_2  # the file line nearest its worst deviation
    prepared, _ = ingest(spec, to_csv(lab), resample="hold", position_tolerance=0.3)
    assert 0.15 < prepared.summary["resampling"]["max_position_deviation_m"] < 0.2
    # A trial the filters exclude is not held against the upload (nor in the summary's deviations).
    lab["rewarded"] = ~bad
    prepared, _ = ingest(spec, to_csv(lab), resample="hold", filters={"rewarded_only": True})
    assert prepared.trials.ids == [1, 3] and prepared.summary["excluded"]["rewarded_only"] == 1
    assert prepared.summary["resampling"]["max_position_deviation_m"] < 0.1
    # Nor is a trial past the step limit, which drifts the most.
    long = smooth_trial(4, duration=9.0, world=World(gain_v=2.3))
    prepared, _ = ingest(spec, to_csv(concat(rig(2), long)), resample="hold")
    assert prepared.summary["excluded"]["too_long"] == 1 and prepared.trials.n == 2


def test_resampling_with_a_wrong_gain_or_unit_is_refused(spec):
    lab = rig(2, world=World(gain_v=2.6))
    with pytest.raises(DataContractError) as info:
        ingest(spec, to_csv(lab), resample="hold")
    assert info.value.code == "resample-mismatch" and info.value.column == "v"
    assert "resampling trial 1" in str(info.value) and "gain_v 2 m/s" in str(info.value)
    assert ingest(spec, to_csv(lab), resample="hold", world={"gain_v": 2.6})[0].trials.n == 2
    cm = dict(rig(1), **{k: rig(1)[k] * 100 for k in LENGTH_COLUMNS})  # cm uploaded as metres
    with pytest.raises(DataContractError) as info:
        ingest(spec, to_csv(cm), resample="hold")
    assert info.value.code == "resample-mismatch"


def test_resampled_rewards_and_labels_survive(spec):
    part = smooth_trial(1)
    rows = len(part["t"])
    part["rewarded"] = np.array([False] * (rows - 1) + [True])
    part["condition"] = np.array(["dark"] * rows, dtype=object)
    prepared, _ = ingest(spec, to_csv(part), resample="hold", filters={"rewarded_only": True, "conditions": ["dark"]})
    assert prepared.trials.n == 1 and prepared.columns["rewarded"].sum() == 1
    assert set(prepared.columns["condition"].tolist()) == {"dark"}
