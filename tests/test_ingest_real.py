"""Real-data ingestion (app/ingest.py, the upload and fit routes): the lab's column names mapped to
ours, trials resampled from their own sampling rate to the ensemble's Δt, declarative trial filters
with a count per filter, and several subjects in one dataset fitted one fit per subject and
compared."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest

from app import ingest as I
from models.agent.bundle import load_bundle
from models.task.spec import World
from models.data.trials import REQUIRED, from_columns
from tests.test_api import assert_problem, upload
from tests.test_ingest import concat, raises, synthetic_trial, to_csv, to_json_records, to_parquet


@pytest.fixture(scope="module")
def spec():
    return load_bundle("default").spec


def ingest(spec, content: bytes, filename="data.csv", content_type=None, **metadata):
    """As the upload route does it: read (under the mapping's names), then prepare."""
    md = I.DatasetMetadata(**metadata)
    return I.prepare(I.read_table(content, filename, content_type, columns=md.columns), md, spec), md


def digest(spec, content, filename="data.csv", **metadata) -> str:
    prepared, md = ingest(spec, content, filename, **metadata)
    return I.content_hash(prepared, md)


def rig_trial(trial, times, a_v, a_w, *, target=(2.0, 0.8), world=World()) -> dict[str, np.ndarray]:
    """A rig that obeys the world's dynamics at its own frame times `times` (any, even irregular):
    v_{j+1} = G_v a_j, h_{j+1} = h_j + w_{j+1} δ_j, p_{j+1} = p_j + v_{j+1}(cos, sin)(h_{j+1}) δ_j."""
    times, a_v, a_w = (np.asarray(x, dtype=float) for x in (times, a_v, a_w))
    step = np.diff(times)
    v = np.concatenate(([0.0], world.gain_v * a_v[:-1]))
    w = np.concatenate(([0.0], world.gain_w * a_w[:-1]))
    h = np.concatenate(([0.0], np.cumsum(w[1:] * step)))
    x = np.concatenate(([0.0], np.cumsum(v[1:] * np.cos(h[1:]) * step)))
    y = np.concatenate(([0.0], np.cumsum(v[1:] * np.sin(h[1:]) * step)))
    n = len(times)
    return {"trial": np.full(n, trial, dtype=np.int64), "t": times, "x": x, "y": y, "heading": h, "v": v, "w": w,
            "action_v": a_v, "action_w": a_w, "target_x": np.full(n, float(target[0])),
            "target_y": np.full(n, float(target[1]))}


def smooth_trial(trial, rate=60.0, duration=4.0, phase=0.0, jitter=0.0, seed=0, **kw):
    """A rig trial at `rate` Hz (frame times jittered by up to ±jitter of a frame) with a smoothly
    moving joystick and a released joystick (the stop) on its last frame."""
    rng = np.random.default_rng(seed)
    frames = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    frames[1:-1] += rng.uniform(-jitter, jitter, len(frames) - 2) / rate
    a_v = 0.55 + 0.3 * np.sin(2 * np.pi * frames / 3.0 + phase)
    a_w = 0.35 * np.sin(2 * np.pi * frames / 2.5 + phase)
    a_v[-1] = a_w[-1] = 0.0
    return rig_trial(trial, frames, a_v, a_w, **kw)


def rig(n=4, **kw):
    return concat(*[smooth_trial(k + 1, phase=0.7 * k, seed=k, **kw) for k in range(n)])


def held_mean(times, values, lo, hi, points=20001):
    """The mean over [lo, hi) of samples held until the next sample, by brute force on a fine grid."""
    grid = np.linspace(lo, hi, points, endpoint=False)
    return values[np.searchsorted(times, grid, side="right") - 1].mean()


# -- column mapping ------------------------------------------------------------------------------

THEIRS = {"trial": "Trial ID", "t": "time_s", "x": "pos_x", "y": "pos_y", "heading": "yaw", "v": "lin_vel",
          "w": "ang_vel", "action_v": "joy_y", "action_w": "joy_x", "target_x": "ff_x", "target_y": "ff_y"}


def renamed(cols: dict, extra: bool = True) -> dict:
    out = {THEIRS.get(k, k): v for k, v in cols.items()}
    if extra:
        out["eye_x"] = np.zeros(len(cols["t"]))  # a column of the lab's own, dropped by the mapping
    return out


@pytest.mark.parametrize("write,filename", [(to_csv, "a.csv"), (to_parquet, "a.parquet"), (to_json_records, "a.json")])
def test_column_mapping_reads_the_labs_names_and_hashes_alike(spec, write, filename):
    lab = concat(synthetic_trial(1, 12), synthetic_trial(2, 9, a_w=-0.3))
    lab["subject"] = np.array(["m1"] * len(lab["t"]), dtype=object)
    mapping = {theirs: ours for ours, theirs in THEIRS.items()} | {"eye_x": None}
    prepared, md = ingest(spec, write(renamed(lab)), filename, columns=mapping)
    assert list(prepared.columns) == list(REQUIRED) + ["subject"]
    assert I.content_hash(prepared, md) == digest(spec, to_csv(lab))  # names are not the meaning
    assert prepared.trials.ids == [1, 2]
    # Columns that come as a plain dict (a notebook) are renamed by prepare itself.
    direct = I.prepare(renamed(lab), md, spec)
    assert I.content_hash(direct, md) == I.content_hash(prepared, md)


def test_column_mapping_is_validated(spec):
    lab = synthetic_trial(1, 12)
    cases = [({"speed": "velocity"}, "not one of our columns"), ({"a": "x", "b": "x"}, "both mapped to x"),
             ({"a": "Heading"}, "did you mean heading?")]
    for mapping, says in cases:
        with raises("bad-metadata", field="columns") as info:
            I.parse_metadata({"columns": mapping})
        assert says in str(info.value)
    # A mapped name the file lacks: named, with the file's columns.
    with raises("missing-column", column="pos_x", field="columns") as info:
        ingest(spec, to_csv(lab), columns={"pos_x": "x"})
    assert "'pos_x'" in str(info.value) and "'trial'" in str(info.value)
    # A mapped name that lands on a column the file has too.
    with raises("duplicate-column", column="lin_vel", field="columns"):
        ingest(spec, to_csv(dict(lab, lin_vel=lab["v"])), columns={"lin_vel": "v"})
    assert ingest(spec, to_csv(dict(lab, lin_vel=lab["v"])), columns={"lin_vel": "v", "v": None})[0].trials.n == 1
    # Swapping two of our names is a mapping like any other.
    swapped = dict(lab, x=lab["y"], y=lab["x"])
    assert digest(spec, to_csv(swapped), columns={"x": "y", "y": "x"}) == digest(spec, to_csv(lab))
    # An unmapped unknown column says how to map it.
    with raises("unknown-column", column="eye_x") as info:
        ingest(spec, to_csv(dict(lab, eye_x=lab["x"])))
    assert "metadata.columns" in str(info.value)


# -- resampling ----------------------------------------------------------------------------------

def test_resample_none_refuses_another_step_and_suggests_resampling(spec):
    with raises("dt-mismatch", field="dt") as info:
        ingest(spec, to_csv(rig(2)))
    assert '"resample": "hold"' in str(info.value)
    with raises("dt-mismatch", row=3, column="t") as info:  # irregular frames, at no one Δt
        ingest(spec, to_csv(rig(1, jitter=0.3, rate=10.0)), dt=0.1)
    assert "resample" in str(info.value)


def test_hold_resamples_a_60_hz_rig_to_the_ensembles_step(spec):
    lab = rig(4)
    prepared, md = ingest(spec, to_csv(lab), resample="hold")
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
    assert 0 < r["max_position_deviation_m"] < I.DEFAULT_POSITION_TOLERANCE == r["position_tolerance_m"]
    assert r["max_velocity_deviation"]["v"] < 1e-9 and r["max_heading_deviation_rad"] < 1e-9
    assert prepared.summary["dt"] == dt and prepared.summary["n_rows_uploaded"] == len(lab["t"])
    json.dumps(prepared.summary)
    # The resampled dataset is a valid one at the ensemble's step: the plain checks pass on it.
    again = I.prepare(I.load_canonical(I.canonical_csv(prepared)), I.DatasetMetadata(), spec)
    assert again.trials.n == 4
    # The same trials in cm, deg and ms are the same dataset.
    cm = dict(lab, **{k: lab[k] * 100 for k in I.LENGTH_COLUMNS}, **{k: np.rad2deg(lab[k]) for k in I.ANGLE_COLUMNS},
              t=lab["t"] * 1000)
    assert digest(spec, to_csv(cm), resample="hold", length_unit="cm", angle_unit="deg", time_unit="ms") == \
        I.content_hash(prepared, md)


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
    lab = {"trial": np.ones(len(times), dtype=np.int64), "t": times, "x": x, "y": 0 * x, "heading": 0 * x,
           "v": g * a_v, "w": 0 * x, "action_v": a_v, "action_w": 0 * x, "target_x": 0 * x + 3.0,
           "target_y": 0 * x + 0.5}
    prepared, _ = ingest(spec, to_csv(lab), resample="linear")
    r = prepared.summary["resampling"]
    assert r["method"] == "linear" and r["max_position_deviation_m"] < 1e-3
    assert r["max_velocity_deviation"]["v"] < 1e-3


def test_data_already_at_the_ensembles_step_resample_to_themselves(spec):
    lab = concat(synthetic_trial(1, 20), synthetic_trial(2, 15, a_w=-0.4))
    plain, md = ingest(spec, to_csv(lab))
    held, md_held = ingest(spec, to_csv(lab), resample="hold")
    for k in REQUIRED[1:]:
        assert np.allclose(held.columns[k], plain.columns[k], atol=1e-9), k
    # The resampling is part of what the dataset means.
    assert I.content_hash(held, md_held) != I.content_hash(plain, md)


def test_resampling_that_leaves_the_recorded_path_names_the_trial(spec):
    lab = rig(3)
    bad = lab["trial"] == 2
    drift = np.where(bad, 0.2 * lab["t"] / 4.0, 0.0)  # trial 2's positions drift 0.2 m off its velocities
    lab["x"] = lab["x"] + drift * np.cos(lab["heading"] + np.pi / 2)
    lab["y"] = lab["y"] + drift * np.sin(lab["heading"] + np.pi / 2)
    with pytest.raises(I.IngestError) as info:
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
    with pytest.raises(I.IngestError) as info:
        ingest(spec, to_csv(lab), resample="hold")
    assert info.value.code == "resample-mismatch" and info.value.column == "v"
    assert "resampling trial 1" in str(info.value) and "gain_v 2 m/s" in str(info.value)
    assert ingest(spec, to_csv(lab), resample="hold", world={"gain_v": 2.6})[0].trials.n == 2
    cm = dict(rig(1), **{k: rig(1)[k] * 100 for k in I.LENGTH_COLUMNS})  # cm uploaded as metres
    with pytest.raises(I.IngestError) as info:
        ingest(spec, to_csv(cm), resample="hold")
    assert info.value.code == "resample-mismatch"


def test_resampling_metadata(spec):
    with raises("dt-mismatch", field="dt"):
        ingest(spec, to_csv(rig(1)), resample="hold", dt=1 / 60)  # a declared dt is the target's
    assert ingest(spec, to_csv(rig(1)), resample="hold", dt=0.1)[0].trials.n == 1
    for raw, where in [({"resample": "cubic"}, "resample"), ({"position_tolerance": 0}, "position_tolerance"),
                       ({"position_tolerance": "1"}, "position_tolerance")]:
        with raises("bad-metadata", field=where):
            I.parse_metadata(raw)
    # A trial shorter than one new step is one row: too short.
    short = smooth_trial(5, duration=0.05)
    prepared, _ = ingest(spec, to_csv(concat(rig(1), short)), resample="hold")
    assert prepared.summary["excluded"]["too_short"] == 1 and prepared.trials.n == 1


# -- filters -------------------------------------------------------------------------------------

def labelled(trial, n, *, session, condition, rewarded, target=(2.0, 0.5), subject="m1"):
    part = synthetic_trial(trial, n, target=target)
    rows = len(part["t"])
    part["subject"] = np.array([subject] * rows, dtype=object)
    part["session"] = np.array([session] * rows, dtype=object)
    part["condition"] = np.array([condition] * rows, dtype=object)
    part["rewarded"] = np.array([False] * (rows - 1) + [rewarded])  # marked on the last row only
    return part


@pytest.fixture(scope="module")
def sessions():
    """Two sessions: s1 trials 1-6, s2 trials 7-10, with durations, targets, rewards and conditions."""
    return concat(
        labelled(1, 8, session="s1", condition="dark", rewarded=True),
        labelled(2, 30, session="s1", condition="light", rewarded=True),  # 2.9 s: too long for duration
        labelled(3, 12, session="s1", condition="light", rewarded=True, target=(0.5, 0.2)),  # near target
        labelled(4, 12, session="s1", condition="light", rewarded=False),
        labelled(5, 12, session="s1", condition="dark", rewarded=True),
        labelled(6, 12, session="s1", condition="light", rewarded=True),
        labelled(7, 1, session="s2", condition="light", rewarded=True),  # too short
        labelled(8, 12, session="s2", condition="light", rewarded=True),
        labelled(9, 12, session="s2", condition="light", rewarded=False),
        labelled(10, 12, session="s2", condition="light", rewarded=True),
    )


ALL_FILTERS = {"duration_s": [0.5, 2.0], "min_target_distance": 1.0, "rewarded_only": True,
               "conditions": ["light"], "last_fraction_of_session": 0.5}


def test_filters_count_what_each_removed_in_their_order(spec, sessions):
    prepared, _ = ingest(spec, to_csv(sessions), filters=ALL_FILTERS)
    s = prepared.summary
    # s1 (1-6): last half = 4, 5, 6; s2 (7-10): last half = 9, 10. Each trial is counted once, under
    # the first test it fails: 7 too short; 1 (0.7 s) fine on duration, 2 too long for it; 3 near
    # its target; 4, 9 unrewarded; 1, 5 dark; 8 before the last half of s2.
    assert s["excluded"] == {"too_short": 1, "too_long": 0, "duration": 1, "min_target_distance": 1,
                             "rewarded_only": 2, "conditions": 2, "last_fraction_of_session": 1}
    assert prepared.trials.ids == [6, 10] and s["n_trials"] == 2 and s["n_trials_uploaded"] == 10
    assert sum(s["excluded"].values()) == s["n_trials_uploaded"] - s["n_trials"]
    assert s["filters"] == ALL_FILTERS
    # Alone, the last-fraction filter keeps ⌈f·n⌉ of each session's trials, in time order then id.
    alone, _ = ingest(spec, to_csv(sessions), filters={"last_fraction_of_session": 0.5})
    assert alone.trials.ids == [4, 5, 6, 9, 10] and alone.summary["excluded"]["last_fraction_of_session"] == 4


def test_filters_are_part_of_the_datasets_meaning(spec, sessions):
    plain = digest(spec, to_csv(sessions))
    assert digest(spec, to_csv(sessions), filters={}) == plain
    assert digest(spec, to_csv(sessions), filters={"rewarded_only": False}) == plain  # the default: no filter
    some = digest(spec, to_csv(sessions), filters={"conditions": ["light", "dark"]})  # removes nothing...
    assert some != plain  # ...but is another filter set
    assert digest(spec, to_csv(sessions), filters={"conditions": ["dark", "light", "dark"]}) == some


def test_a_filter_needs_its_column(spec):
    lab = synthetic_trial(1, 12)
    with raises("missing-column", column="rewarded", field="filters.rewarded_only"):
        ingest(spec, to_csv(lab), filters={"rewarded_only": True})
    with raises("missing-column", column="condition", field="filters.conditions"):
        ingest(spec, to_csv(lab), filters={"conditions": ["dark"]})


def test_filter_metadata_is_validated():
    for raw, where in [({"duration_s": [2, 1]}, "filters.duration_s"), ({"duration_s": [1]}, "filters.duration_s"),
                       ({"min_target_distance": -1}, "filters.min_target_distance"),
                       ({"rewarded_only": "yes"}, "filters.rewarded_only"), ({"conditions": []}, "filters.conditions"),
                       ({"conditions": [True]}, "filters.conditions"),
                       ({"last_fraction_of_session": 0}, "filters.last_fraction_of_session"),
                       ({"last_fraction_of_session": 1.5}, "filters.last_fraction_of_session"),
                       ({"shortest": 3}, "filters.shortest")]:
        with pytest.raises(I.IngestError) as info:
            I.parse_metadata({"filters": raw})
        assert info.value.code == "bad-metadata" and info.value.field.startswith(where), (raw, str(info.value))
    assert I.parse_metadata({"filters": {"conditions": [2, "a", 2]}}).filters.conditions == ["2", "a"]


def test_everything_filtered_out_is_an_error_naming_the_filters(spec, sessions):
    with raises("empty") as info:
        ingest(spec, to_csv(sessions), filters={"conditions": ["none"]})
    assert "conditions: 9" in str(info.value) and "loosen the filters" in str(info.value)


def test_a_trial_id_reused_by_another_subject_is_refused(spec):
    a = labelled(1, 10, session="s1", condition="c", rewarded=True, subject="m1")
    b = labelled(1, 10, session="s1", condition="c", rewarded=True, subject="m2")
    with raises("trial-id-reused", row=12, column="subject") as info:
        ingest(spec, to_csv(concat(a, b)))
    assert "unique" in str(info.value)


def test_resampled_rewards_and_labels_survive(spec):
    part = smooth_trial(1)
    rows = len(part["t"])
    part["rewarded"] = np.array([False] * (rows - 1) + [True])
    part["condition"] = np.array(["dark"] * rows, dtype=object)
    prepared, _ = ingest(spec, to_csv(part), resample="hold", filters={"rewarded_only": True, "conditions": ["dark"]})
    assert prepared.trials.n == 1 and prepared.columns["rewarded"].sum() == 1
    assert set(prepared.columns["condition"].tolist()) == {"dark"}


# -- the service -----------------------------------------------------------------------------------

# The ingestion itself does not depend on the database: these run on SQLite only.
SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)


@SQLITE
def test_upload_maps_resamples_and_filters(service, lab_key):
    lab = rig(4)
    lab["rewarded"] = np.array([(tid % 2 == 1) for tid in lab["trial"].tolist()])
    mapping = {theirs: ours for ours, theirs in THEIRS.items()} | {"eye_x": None}
    metadata = {"name": "monkey B", "columns": mapping, "resample": "hold", "filters": {"rewarded_only": True}}
    r = upload(service, lab_key, to_csv(renamed(lab)), metadata=metadata)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["n_trials"] == 2 and body["dt"] == pytest.approx(0.1)
    assert body["summary"]["excluded"]["rewarded_only"] == 2
    assert body["summary"]["resampling"]["method"] == "hold"
    assert body["summary"]["filters"] == {"rewarded_only": True}
    # Another filter set is another dataset; the same one again is the same.
    assert upload(service, lab_key, to_csv(renamed(lab)), metadata=metadata).json()["id"] == body["id"]
    other = upload(service, lab_key, to_csv(renamed(lab)), metadata={**metadata, "filters": None})
    assert other.status_code == 201 and other.json()["n_trials"] == 4
    # Problems name the column and the field.
    bad = assert_problem(upload(service, lab_key, to_csv(renamed(lab)), metadata={**metadata, "columns": {"pos_z": "x"}}),
                         422, "missing-column")
    assert bad["column"] == "pos_z" and bad["field"] == "columns" and "pos_z" in bad["detail"]
    bad = assert_problem(upload(service, lab_key, to_csv(lab), metadata={"columns": {"a": "speed"}}), 422,
                         "invalid-metadata")
    assert bad["errors"][0]["field"] == "metadata.columns"
    bad = assert_problem(upload(service, lab_key, to_csv(lab)), 422, "dt-mismatch")
    assert "resample" in bad["detail"]


@pytest.fixture
def two_subjects(service, lab_key, simulated):
    cols = dict(simulated)
    cols["subject"] = np.where(np.asarray(simulated["trial"]) % 2 == 0, "m2", "m1")
    r = upload(service, lab_key, _csv(cols))
    assert r.status_code == 201, r.text
    return r.json()


def _csv(cols):
    from tests.conftest import to_csv as conftest_csv
    return conftest_csv(cols)


def _finish(settings, fit_id: str, theta: dict, low: float):
    """Mark a fit succeeded with a result shaped like the worker's."""
    from app.db import session_factory
    from app.orm import Job
    with session_factory(settings.resolved_database_url)() as session:
        job = session.get(Job, fit_id)
        job.status = "succeeded"
        job.result = {"estimates": theta, "intervals_90": {k: [v - low, v + low] for k, v in theta.items()},
                      "fixed": {}, "sigma_a": 0.05, "log_likelihood": -12.5, "n_trials": 12, "converged": True,
                      "units": {"gain_v": "m/s", "goal_radius": "m"}, "subject": job.options["subject"]}
        session.commit()


def test_per_subject_fits_in_one_request_and_their_comparison(service, settings, lab_key, other_key, two_subjects):
    key = {"X-API-Key": lab_key}
    request = {"dataset": two_subjects["id"], "per_subject": True, "options": {"max_iterations": 3}}
    r = service.post("/v1/fits", json=request, headers={**key, "Idempotency-Key": "group-1"})
    assert r.status_code == 202, r.text
    group = r.json()
    assert group["subjects"] == ["m1", "m2"] and len(group["fits"]) == 2
    assert r.headers["location"] == group["links"]["compare"] == f"/v1/fits/compare?group={group['group']}"
    for fit, subject in zip(group["fits"], ["m1", "m2"]):
        assert fit["status"] == "queued" and fit["options"]["subject"] == subject
        assert fit["options"]["group"] == group["group"] and fit["options"]["max_iterations"] == 3
    # A retry answers the same group; nothing new is queued.
    again = service.post("/v1/fits", json=request, headers={**key, "Idempotency-Key": "group-1"})
    assert again.json() == group and service.get("/v1/fits", headers=key).json()["total"] == 2

    table = service.get(group["links"]["compare"], headers=key).json()
    assert [row["subject"] for row in table["rows"]] == ["m1", "m2"]
    assert all(row["status"] == "queued" and row["estimates"] is None for row in table["rows"])
    ids = [f["id"] for f in group["fits"]]
    _finish(settings, ids[0], {"gain_v": 1.6, "goal_radius": 0.5}, 0.1)
    _finish(settings, ids[1], {"gain_v": 2.2, "goal_radius": 0.7}, 0.2)
    table = service.get(group["links"]["compare"], headers=key).json()
    assert table["group"] == group["group"] and table["parameters"] == ["gain_v", "goal_radius"]
    assert table["units"] == {"gain_v": "m/s", "goal_radius": "m"}
    m1, m2 = table["rows"]
    assert m1["estimates"]["gain_v"] == 1.6 and m2["intervals_90"]["goal_radius"] == pytest.approx([0.5, 0.9])
    assert m1["sigma_a"] == 0.05 and m1["log_likelihood"] == -12.5 and m1["status"] == "succeeded"
    assert [(e["subject"], e["estimate"]) for e in table["by_parameter"]["gain_v"]] == [("m1", 1.6), ("m2", 2.2)]
    by_ids = service.get(f"/v1/fits/compare?ids={ids[1]},{ids[0]}", headers=key).json()
    assert [row["fit"] for row in by_ids["rows"]] == [ids[1], ids[0]] and by_ids["group"] is None

    # Lab-scoped: another lab gets what a made-up id gets.
    other = {"X-API-Key": other_key}
    from app.orm import new_id
    for url in (group["links"]["compare"], f"/v1/fits/compare?ids={ids[0]}"):
        theirs = assert_problem(service.get(url, headers=other), 404)
        made_up = assert_problem(service.get(url.replace(ids[0], new_id()).replace(group["group"], new_id()),
                                             headers=key), 404)
        assert theirs["detail"] == made_up["detail"]
    assert_problem(service.get("/v1/fits/compare", headers=key), 422)
    assert_problem(service.get("/v1/fits/compare?group=x&ids=y", headers=key), 422)


@SQLITE
def test_per_subject_needs_subjects(service, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()
    body = assert_problem(service.post("/v1/fits", json={"dataset": ds["id"], "per_subject": True},
                                       headers={"X-API-Key": lab_key}), 422, "invalid-fit-options")
    assert body["field"] == "per_subject" and "subject column" in body["detail"]


def test_the_worker_fits_only_its_subjects_trials(spec, simulated):
    from app.ingest import subject_rows
    cols = {k: np.asarray(v) for k, v in simulated.items()}
    cols["subject"] = np.where(cols["trial"] % 2 == 0, "m2", "m1").astype(object)
    prepared, _ = ingest(spec, to_csv(cols))
    columns = I.load_canonical(I.canonical_csv(prepared))
    m2 = from_columns(subject_rows(columns, "m2"))
    assert m2.ids == [i for i in prepared.trials.ids if i % 2 == 0] and m2.n > 0
    assert from_columns(subject_rows(columns, None)).n == prepared.trials.n
    with pytest.raises(ValueError, match="no trials of subject 'm3'"):
        subject_rows(columns, "m3")
    assert math.isfinite(float(m2.states.sum()))


# -- NWB (the optional extra) ----------------------------------------------------------------------

def _pynwb():
    try:
        import pynwb
    except ImportError:
        from tests.conftest import REQUIRE_SERVICES
        if REQUIRE_SERVICES:
            pytest.fail("pynwb is not installed (pip install -e '.[dev]'); IRC_REQUIRE_SERVICES=1 makes this a failure")
        pytest.skip("pynwb is not installed (the nwb extra)")
    return pynwb


def nwb_file(path, trials: list[dict], *, joystick_as_pair=True, subject="monkey-b", session="s7") -> bytes:
    """An NWB file as a lab writes one: behaviour series on one session clock, a trials table."""
    import datetime as dt
    pynwb = _pynwb()
    from pynwb.behavior import BehavioralTimeSeries, CompassDirection, Position, SpatialSeries
    from pynwb.file import Subject
    offsets = np.cumsum([0.0] + [float(p["t"][-1]) + 1.0 for p in trials[:-1]])  # a second between trials
    t = np.concatenate([p["t"] + o for p, o in zip(trials, offsets)])
    col = {k: np.concatenate([p[k] for p in trials]) for k in trials[0]}
    nwb = pynwb.NWBFile(session_description="catching fireflies", identifier="firefly-test",
                        session_start_time=dt.datetime(2024, 5, 1, tzinfo=dt.timezone.utc), session_id=session,
                        subject=Subject(subject_id=subject, species="Macaca mulatta"))
    behaviour = nwb.create_processing_module("behavior", "joystick navigation")
    behaviour.add(Position(spatial_series=SpatialSeries(
        name="position", data=np.c_[col["x"], col["y"]] * 100, timestamps=t, reference_frame="arena", unit="cm",
        conversion=0.01)))  # stored in cm, converted to metres by NWB's conversion
    behaviour.add(CompassDirection(spatial_series=SpatialSeries(
        name="heading", data=col["heading"], timestamps=t, reference_frame="arena", unit="radians")))
    series = BehavioralTimeSeries(name="BehavioralTimeSeries")
    series.add_timeseries(pynwb.TimeSeries(name="velocity", data=np.c_[col["v"], col["w"]], timestamps=t,
                                           unit="m/s, rad/s"))
    if joystick_as_pair:
        series.add_timeseries(pynwb.TimeSeries(name="joystick", data=np.c_[col["action_v"], col["action_w"]],
                                               timestamps=t, unit="1"))
    else:
        for name in ("action_v", "action_w"):
            series.add_timeseries(pynwb.TimeSeries(name=name, data=col[name], timestamps=t, unit="1"))
    behaviour.add(series)
    nwb.add_trial_column("ff_x", "target x (m)")
    nwb.add_trial_column("ff_y", "target y (m)")
    nwb.add_trial_column("rewarded", "reward delivered")
    nwb.add_trial_column("density", "firefly density (ignored)")
    for k, (p, o) in enumerate(zip(trials, offsets)):
        nwb.add_trial(start_time=o, stop_time=o + float(p["t"][-1]), ff_x=float(p["target_x"][0]),
                      ff_y=float(p["target_y"][0]), rewarded=k % 2 == 0, density=0.1)
    with pynwb.NWBHDF5IO(str(path), "w") as io_:
        io_.write(nwb)
    return path.read_bytes()


NWB_METADATA = {"columns": {"ff_x": "target_x", "ff_y": "target_y"}, "resample": "hold"}


@SQLITE
def test_nwb_upload_is_read_resampled_and_filtered(service, lab_key, tmp_path):
    _pynwb()
    parts = [smooth_trial(k + 1, duration=3.0, phase=k) for k in range(3)]
    content = nwb_file(tmp_path / "session.nwb", parts)
    r = service.post("/v1/datasets", files={"file": ("session.nwb", content, "application/octet-stream")},
                     data={"metadata": json.dumps({**NWB_METADATA, "filters": {"rewarded_only": True}})},
                     headers={"X-API-Key": lab_key})
    assert r.status_code == 201, r.text
    body = r.json()
    s = body["summary"]
    assert body["n_trials"] == 2 and s["excluded"]["rewarded_only"] == 1  # trials 0 and 2 (NWB ids) rewarded
    assert s["subjects"] == ["monkey-b"] and s["resampling"]["source_rate_hz"]["median"] == pytest.approx(60.0)
    assert s["resampling"]["max_position_deviation_m"] < 0.1
    # The same behaviour as CSV (the same trials, ids and session clock) is the same dataset.
    offsets = np.cumsum([0.0] + [float(p["t"][-1]) + 1.0 for p in parts[:-1]])
    csv_parts = []
    for k, (p, o) in enumerate(zip(parts, offsets)):
        rows = len(p["t"])
        csv_parts.append(dict(p, trial=np.full(rows, k), t=p["t"] + o,
                              subject=np.array(["monkey-b"] * rows, dtype=object),
                              session=np.array(["s7"] * rows, dtype=object),
                              rewarded=np.full(rows, k % 2 == 0)))
    cols = concat(*csv_parts)
    cols["x"], cols["y"] = cols["x"] * 100 * 0.01, cols["y"] * 100 * 0.01  # as NWB's conversion computes them
    again = upload(service, lab_key, to_csv(cols), metadata={"resample": "hold", "filters": {"rewarded_only": True}})
    assert again.status_code == 200 and again.json()["id"] == body["id"], again.text


def test_nwb_problems_are_named(spec, tmp_path):
    _pynwb()
    parts = [smooth_trial(1, duration=1.0)]
    content = nwb_file(tmp_path / "a.nwb", parts, joystick_as_pair=False)
    prepared, _ = ingest(spec, content, "a.nwb", **NWB_METADATA)  # action_v and action_w one series each
    assert prepared.trials.n == 1 and prepared.trials.ids == [0]
    with raises("missing-column", column="target_x"):
        ingest(spec, content, "a.nwb", resample="hold")  # the lab's names, unmapped
    with raises("missing-column", column="ff_z", field="columns"):
        ingest(spec, content, "a.nwb", resample="hold", columns={"ff_z": "target_x"})
    with raises("unsupported-format"):
        ingest(spec, content, "a.csv")  # HDF5 bytes sent as CSV
    with raises("unreadable-file"):
        ingest(spec, content[: len(content) // 3], "a.nwb")


@SQLITE
def test_a_per_subject_fit_fits_its_subjects_trials_only(service, settings, lab_key, two_subjects):
    """run_fit in-process on one fit of a group (the worker's code, without its process)."""
    from app.db import session_factory
    from app.jobs import claim
    from app.store import LocalStore
    from worker.fit import run_fit
    options = {"particles": 4, "max_iterations": 1, "seed": 1, "report": False, "uncertainty": False,
               "optimizer": "adam", "starts": 1}
    group = service.post("/v1/fits", json={"dataset": two_subjects["id"], "per_subject": True, "options": options},
                         headers={"X-API-Key": lab_key}).json()
    m2 = group["fits"][1]
    sessions = session_factory(settings.resolved_database_url)
    with sessions() as session:
        job = claim(session, m2["id"], "test-worker", 60)
        session.expunge(job)

    class Lease:
        owner = "test-worker"

        @staticmethod
        def should_stop():
            return False

    result = run_fit(job, Lease, sessions, LocalStore(settings.resolved_artifact_dir))
    n_m2 = sum(1 for t in range(1, 25) if t % 2 == 0)  # the simulated dataset's even trials
    assert result["subject"] == "m2" and result["n_trials"] == n_m2 < two_subjects["n_trials"]
