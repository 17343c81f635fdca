"""Uploads → validated SI datasets (app/ingest.py): formats, units, hashing, and every error code
raised at the row and column of a targeted corruption."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from app import ingest as I
from models.agent.bundle import load_bundle
from models.data.simulate import simulate_dataset
from models.task.spec import World
from models.data.trials import REQUIRED, from_columns


# -- data --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def ensemble():
    return load_bundle("default")


@pytest.fixture(scope="module")
def spec(ensemble):
    return ensemble.spec


def _six_digits(x: np.ndarray) -> np.ndarray:
    """Values as a lab writes them (%.6g, like SimulatedDataset.write_csv)."""
    return np.array([float(f"{v:.6g}") for v in np.asarray(x, dtype=float).tolist()])


@pytest.fixture(scope="module")
def base(ensemble) -> dict[str, np.ndarray]:
    """30 simulated trials in the lab frame, m/rad/s, six significant digits."""
    sim = simulate_dataset(ensemble, trials=30, seed=7)
    cols = {k: (np.asarray(v, dtype=np.int64) if k == "trial" else _six_digits(v)) for k, v in sim.columns.items()}
    return cols


@pytest.fixture
def lab(base) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in base.items()}


def synthetic_trial(trial, n, *, a_v=0.5, a_w=0.2, target=(2.0, 0.5), world=World(), noise=(0.0, 0.0), seed=0):
    """One trial of n rows obeying the world's dynamics exactly (float64), optionally with world noise."""
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in REQUIRED}
    x = y = h = v = w = 0.0
    for k in range(n):
        if k:
            v = world.gain_v * a_v + noise[0] * rng.standard_normal()
            w = world.gain_w * a_w + noise[1] * rng.standard_normal()
            h += w * world.dt
            x += v * math.cos(h) * world.dt
            y += v * math.sin(h) * world.dt
        for name, value in zip(REQUIRED, (trial, k * world.dt, x, y, h, v, w, a_v, a_w, *target)):
            rows[name].append(value)
    return {k: np.asarray(v, dtype=np.int64 if k == "trial" else float) for k, v in rows.items()}


def concat(*parts):
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def to_csv(cols: dict) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(list(cols))
    writer.writerows(zip(*[np.asarray(v).tolist() for v in cols.values()]))
    return buf.getvalue().encode()


def to_parquet(cols: dict) -> bytes:
    sink = io.BytesIO()
    pq.write_table(pa.table({k: np.asarray(v) for k, v in cols.items()}), sink)
    return sink.getvalue()


def to_json_records(cols: dict) -> bytes:
    names = list(cols)
    return json.dumps([dict(zip(names, row)) for row in zip(*[np.asarray(v).tolist() for v in cols.values()])]).encode()


def to_json_columns(cols: dict) -> bytes:
    return json.dumps({k: np.asarray(v).tolist() for k, v in cols.items()}).encode()


def ingest(spec, content: bytes, filename="data.csv", content_type=None, **metadata):
    md = I.DatasetMetadata(**metadata)
    return I.prepare(I.read_table(content, filename, content_type), md, spec), md


def digest(spec, content, filename="data.csv", content_type=None, **metadata) -> str:
    prepared, md = ingest(spec, content, filename, content_type, **metadata)
    return I.content_hash(prepared, md)


def raises(code: str, *, row=None, column=None, field=None):
    """Context manager: an IngestError with exactly this code/row/column/field."""
    class _Check:
        def __enter__(self):
            self.ctx = pytest.raises(I.IngestError)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            if not self.ctx.__exit__(*exc):
                return False  # another exception type: let it through
            e = self.info.value
            assert (e.code, e.row, e.column, e.field) == (code, row, column, field), str(e)
            assert "\n" not in str(e)
            return True
    return _Check()


def first_index_within(lab, position=3):
    """An index in the first trial, `position` rows after its start (so not a trial's first row)."""
    start = int(np.flatnonzero(lab["trial"] == lab["trial"][0])[0])
    return start + position


# -- the same content hashes alike -----------------------------------------------------------

def test_csv_parquet_json_give_the_same_hash_and_trials(spec, base):
    prepared, md = ingest(spec, to_csv(base), "a.csv", "text/csv")
    expected = I.content_hash(prepared, md)
    for content, name, ctype in [(to_parquet(base), "a.parquet", "application/vnd.apache.parquet"),
                                 (to_parquet(base), "a.parquet", "application/octet-stream"),
                                 (to_parquet(base), None, None),  # by the PAR1 magic bytes
                                 (to_json_records(base), "a.json", "application/json"),
                                 (to_json_columns(base), "b.json", None)]:
        other, _ = ingest(spec, content, name, ctype)
        assert I.content_hash(other, md) == expected, (name, ctype)
        assert torch.equal(other.trials.states, prepared.trials.states)
        assert other.trials.ids == prepared.trials.ids
    # Nor does the order of the trials (rows within a trial must be in time order).
    order = np.argsort(-base["trial"], kind="stable")
    shuffled = {k: v[order] for k, v in base.items()}
    assert digest(spec, to_csv(shuffled)) == expected
    # ...but the world does: the same trials checked against another world are another dataset.
    assert digest(spec, to_csv(base), world={"proc_noise_v": 0.1}) != expected


def test_spreadsheet_csv_dialect_reads_alike(spec, base):
    expected = digest(spec, to_csv(base))
    windows = b"\xef\xbb\xbf" + to_csv(base).replace(b"\n", b"\r\n") + b"\r\n\r\n"  # BOM, CRLF, blank tail
    assert digest(spec, windows) == expected
    spaced = to_csv(base).replace(b",", b", ")  # padded cells (and header names)
    assert digest(spec, spaced) == expected


def test_cm_deg_ms_give_the_same_hash_as_m_rad_s(spec, base):
    expected = digest(spec, to_csv(base))
    lab = dict(base)
    for c in I.LENGTH_COLUMNS:
        lab[c] = base[c] * 100.0
    for c in I.ANGLE_COLUMNS:
        lab[c] = np.rad2deg(base[c])
    lab["t"] = base["t"] * 1000.0
    assert digest(spec, to_csv(lab), length_unit="cm", angle_unit="deg", time_unit="ms") == expected
    mm = dict(base, **{c: base[c] * 1000.0 for c in I.LENGTH_COLUMNS})
    assert digest(spec, to_parquet(mm), "a.parquet", length_unit="mm") == expected
    # The other way round too: degrees recorded, radians converted by the lab (np.deg2rad).
    deg = dict(base, **{c: _six_digits(np.rad2deg(base[c])) for c in I.ANGLE_COLUMNS})
    rad = dict(deg, **{c: np.deg2rad(deg[c]) for c in I.ANGLE_COLUMNS})
    assert digest(spec, to_csv(deg), angle_unit="deg") == digest(spec, to_csv(rad))


def test_canonical_round_trip_equals_prepared_trials(spec, base):
    lab = dict(base)
    lab["subject"] = np.where(base["trial"] % 2 == 0, "m1", "m,2")  # a comma needs quoting
    lab["rewarded"] = np.where(base["trial"] % 3 == 0, "true", "0")
    prepared, md = ingest(spec, to_csv(lab))
    content = I.canonical_csv(prepared)
    assert content == I.canonical_csv(prepared) and content.startswith(b"trial,t,x,y,heading,v,w,")
    back = I.load_canonical(content)
    assert list(back) == list(I.KNOWN[:len(REQUIRED)]) + ["subject", "rewarded"]
    trials = from_columns(back)
    for name in ("states", "actions", "mask"):
        assert torch.equal(getattr(trials, name), getattr(prepared.trials, name)), name
    assert trials.ids == prepared.trials.ids
    for k, v in prepared.columns.items():
        assert np.array_equal(back[k], v), k
    assert back["rewarded"].dtype == bool and back["subject"].tolist().count("m,2") > 0
    # Preparing the canonical form again changes nothing.
    again = I.prepare(back, I.DatasetMetadata(), spec)
    assert I.content_hash(again, md) == I.content_hash(prepared, md)
    assert prepared.summary["subjects"] == ["m,2", "m1"]


def test_trial_ids_kept_as_given(spec, base):
    lab = dict(base, trial=np.array([f"a{t}" for t in base["trial"]], dtype=object))
    prepared, _ = ingest(spec, to_csv(lab))
    assert all(isinstance(i, str) and i.startswith("a") for i in prepared.trials.ids)
    padded = dict(base, trial=np.array([f"{t:03d}" for t in base["trial"]], dtype=object))
    assert ingest(spec, to_csv(padded))[0].trials.ids[0] == "001"  # "001" stays text
    as_text = dict(base, trial=np.array([str(t) for t in base["trial"]], dtype=object))
    assert ingest(spec, to_json_records(as_text), "a.json")[0].trials.ids[0] == 1  # "1" is the integer 1


# -- summary and exclusions --------------------------------------------------------------------

def test_summary_counts_excluded_trials(spec, base):
    world = spec.world
    short = synthetic_trial(1001, 1, world=world)
    long = synthetic_trial(1002, spec.max_steps + 2, a_v=0.2, a_w=0.05, world=world)
    longest_kept = synthetic_trial(1003, spec.max_steps + 1, a_v=0.2, a_w=0.05, world=world)
    lab = concat(base, short, long, longest_kept)
    prepared, _ = ingest(spec, to_csv(lab))
    s = prepared.summary
    n_base = len(np.unique(base["trial"]))
    assert s["excluded"] == {"too_short": 1, "too_long": 1, "duration": 0, "min_target_distance": 0,
                             "rewarded_only": 0, "conditions": 0, "last_fraction_of_session": 0}
    assert list(s["excluded"]) == list(I.FILTER_ORDER)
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
    lab["heading"][i:i + 2] += 2 * np.pi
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


# -- errors at the row and column ----------------------------------------------------------------

@pytest.mark.parametrize("column,value,code", [("x", "nan", "not-finite"), ("v", "inf", "not-finite"),
                                               ("y", "abc", "not-a-number"), ("w", "", "not-a-number")])
def test_bad_cell_named_by_row_and_column(spec, lab, column, value, code):
    i = first_index_within(lab)
    lab[column] = lab[column].astype(object)
    lab[column][i] = value
    with raises(code, row=i + 2, column=column):  # CSV rows are file lines; the header is line 1
        ingest(spec, to_csv(lab))


def test_not_finite_in_json_and_parquet_rows_are_record_indices(spec, lab):
    i = first_index_within(lab)
    lab["x"][i] = np.nan
    with raises("not-finite", row=i + 1, column="x"):
        ingest(spec, to_parquet(lab), "a.parquet")
    with raises("not-finite", row=i + 1, column="x"):
        ingest(spec, to_json_records(lab), "a.json")  # json.dumps writes NaN


def test_row_numbers_are_file_lines_despite_blank_lines(spec, lab):
    i = first_index_within(lab)
    lab["heading"] = lab["heading"].astype(object)
    lab["heading"][i] = "x"
    lines = to_csv(lab).split(b"\n")
    content = b"\n".join(lines[:2] + [b""] + lines[2:])  # a blank line after the first data row
    with raises("not-a-number", row=i + 3, column="heading"):
        ingest(spec, content)


def test_missing_and_unknown_columns(spec, lab):
    with raises("missing-column", column="w"):
        ingest(spec, to_csv({k: v for k, v in lab.items() if k != "w"}))
    with raises("unknown-column", column="speed") as info:
        ingest(spec, to_csv(dict(lab, speed=lab["v"])))
    assert "speed" in str(info.value)
    with raises("unknown-column", column="Trial"):
        ingest(spec, to_parquet({("Trial" if k == "trial" else k): v for k, v in lab.items()}), "a.parquet")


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
    cm = dict(lab, **{c: lab[c] * 100 for c in I.LENGTH_COLUMNS})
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


def test_unreadable_files(spec, lab):
    i = first_index_within(lab)
    lines = to_csv(lab).split(b"\n")
    lines[i + 1] = lines[i + 1].replace(b",", b",\xff", 1)
    with raises("unreadable-file") as info:
        ingest(spec, b"\n".join(lines))
    assert f"line {i + 2}" in str(info.value)
    parquet = to_parquet(lab)
    with raises("unreadable-file"):
        ingest(spec, parquet[: len(parquet) // 2], "a.parquet")
    with raises("unreadable-file"):
        ingest(spec, parquet[:-12] + b"\0" * 8 + parquet[-4:], "a.parquet")  # corrupt footer


def test_json_shapes(spec, lab):
    with raises("unreadable-file"):
        ingest(spec, b"[" * 100000, "bomb.json")
    with raises("unreadable-file"):
        ingest(spec, b'{"trial": ' + b"[" * 100000 + b"]" * 100000 + b"}", "bomb.json")
    with raises("unreadable-file"):
        ingest(spec, b'[{"trial": 1', "bad.json")
    with raises("unreadable-file"):
        ingest(spec, b"42", "scalar.json")
    records = json.loads(to_json_records(lab))
    records[4]["x"] = [1.0, 2.0]
    with raises("not-a-number", row=5, column="x"):
        ingest(spec, json.dumps(records).encode(), "a.json")
    del records[6]["y"]
    with raises("missing-column", row=7, column="y"):
        ingest(spec, json.dumps(records).encode(), "a.json")
    columns = json.loads(to_json_columns(lab))
    columns["v"] = columns["v"][:-1]
    with raises("ragged-row", column="v"):
        ingest(spec, json.dumps(columns).encode(), "a.json")


def test_empty_uploads(spec, lab):
    for content in (b"", b"  \n\n", ",".join(lab).encode() + b"\n"):
        with raises("empty"):
            ingest(spec, content)
    with raises("empty"):
        ingest(spec, b"[]", "a.json")
    with raises("empty"):
        ingest(spec, to_parquet({k: v[:0] for k, v in lab.items()}), "a.parquet")


def test_formats_refused(spec, lab):
    with raises("unsupported-format"):
        ingest(spec, to_csv(lab), "data.xlsx", "application/octet-stream")
    with raises("unsupported-format"):
        ingest(spec, to_csv(lab), "data.csv", "application/json")  # type and name disagree
    with raises("unsupported-format"):
        ingest(spec, to_parquet(lab), "data.csv", "text/csv")  # Parquet bytes sent as CSV
    with raises("unsupported-format"):
        ingest(spec, to_csv(lab), None, "image/png")
    # Generic types defer to the file name, and parameters of the type are ignored.
    assert ingest(spec, to_csv(lab), "data.csv", "text/plain")[0].trials.n > 0
    assert ingest(spec, to_csv(lab), None, "text/csv; charset=utf-8")[0].trials.n > 0


def test_row_limit(lab):
    for content, name in ((to_csv(lab), "a.csv"), (to_parquet(lab), "a.parquet"), (to_json_records(lab), "a.json"),
                          (to_json_columns(lab), "a.json")):
        with raises("too-many-rows"):
            I.read_table(content, name, None, max_rows=10)
    assert len(I.read_table(to_csv(lab), "a.csv", None, max_rows=len(lab["t"]))["t"]) == len(lab["t"])


def test_ragged_csv_row(spec, lab):
    lines = to_csv(lab).split(b"\n")
    lines[5] += b",1"
    with raises("ragged-row", row=6):
        ingest(spec, b"\n".join(lines))


def test_optional_columns_are_validated(spec, lab):
    lab["rewarded"] = np.array(["yes"] + ["1"] * (len(lab["t"]) - 1), dtype=object)
    with raises("invalid-value", row=2, column="rewarded"):
        ingest(spec, to_csv(lab))


def test_metadata_validation():
    assert I.parse_metadata(None) == I.DatasetMetadata()
    md = I.parse_metadata('{"name": "  mouse 3  ", "length_unit": "cm", "world": {"gain_v": 150, "dt": 0.1}}')
    assert md.name == "mouse 3" and md.dt == 0.1 and md.world == {"gain_v": 150.0}
    for raw, where in [({"world": {"gain_q": 1.0}}, "world"), ({"world": {"gain_v": 0}}, "world"),
                       ({"world": {"gain_v": "2"}}, "world.gain_v"), ({"dt": -0.1}, "dt"),
                       ({"dt": float("nan")}, "dt"), ({"length_unit": "km"}, "length_unit"),
                       ({"colour": "red"}, "colour"), ({"name": "a\x00b"}, "name"), ({"name": "x" * 201}, "name"),
                       ({"dt": 0.1, "world": {"dt": 0.2}}, None)]:
        with raises("bad-metadata", field=where):
            I.parse_metadata(raw)


def test_declared_world_is_applied(spec, lab):
    with raises("kinematics-mismatch", row=3, column="w"):
        ingest(spec, to_csv(lab), world={"gain_w": 1.0})
