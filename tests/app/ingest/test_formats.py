"""Upload formats → typed columns (app/ingest): CSV, Parquet and JSON read alike and hash alike, the
canonical form round-trips, unreadable and refused files are named, the metadata field is checked.
The rules every dataset meets are models/data's (tests/models/data/test_validation.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from app import ingest as I
from models.agent.bundle import load_bundle
from models.data.contract import ANGLE_COLUMNS, KNOWN, LENGTH_COLUMNS
from models.data.simulate import simulate_dataset
from models.data.trials import REQUIRED, from_columns
from tests.helpers.trials import (
    first_index_within,
    raises,
    six_digits,
    to_csv,
    to_json_columns,
    to_json_records,
    to_parquet,
)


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


def ingest(spec, content: bytes, filename="data.csv", content_type=None, **metadata):
    md = I.DatasetMetadata(**metadata)
    return I.prepare(I.read_table(content, filename, content_type), md, spec), md


def digest(spec, content, filename="data.csv", content_type=None, **metadata) -> str:
    prepared, md = ingest(spec, content, filename, content_type, **metadata)
    return I.content_hash(prepared)


def test_csv_parquet_json_give_the_same_hash_and_trials(spec, base):
    prepared, md = ingest(spec, to_csv(base), "a.csv", "text/csv")
    expected = I.content_hash(prepared)
    for content, name, ctype in [
        (to_parquet(base), "a.parquet", "application/vnd.apache.parquet"),
        (to_parquet(base), "a.parquet", "application/octet-stream"),
        (to_parquet(base), None, None),  # by the PAR1 magic bytes
        (to_json_records(base), "a.json", "application/json"),
        (to_json_columns(base), "b.json", None),
    ]:
        other, _ = ingest(spec, content, name, ctype)
        assert I.content_hash(other) == expected, (name, ctype)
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
    for c in LENGTH_COLUMNS:
        lab[c] = base[c] * 100.0
    for c in ANGLE_COLUMNS:
        lab[c] = np.rad2deg(base[c])
    lab["t"] = base["t"] * 1000.0
    assert digest(spec, to_csv(lab), length_unit="cm", angle_unit="deg", time_unit="ms") == expected
    mm = dict(base, **{c: base[c] * 1000.0 for c in LENGTH_COLUMNS})
    assert digest(spec, to_parquet(mm), "a.parquet", length_unit="mm") == expected
    # The other way round too: degrees recorded, radians converted by the lab (np.deg2rad).
    deg = dict(base, **{c: six_digits(np.rad2deg(base[c])) for c in ANGLE_COLUMNS})
    rad = dict(deg, **{c: np.deg2rad(deg[c]) for c in ANGLE_COLUMNS})
    assert digest(spec, to_csv(deg), angle_unit="deg") == digest(spec, to_csv(rad))


def test_canonical_round_trip_equals_prepared_trials(spec, base):
    lab = dict(base)
    lab["subject"] = np.where(base["trial"] % 2 == 0, "m1", "m,2")  # a comma needs quoting
    lab["rewarded"] = np.where(base["trial"] % 3 == 0, "true", "0")
    prepared, md = ingest(spec, to_csv(lab))
    content = I.canonical_csv(prepared)
    assert content == I.canonical_csv(prepared) and content.startswith(b"trial,t,x,y,heading,v,w,")
    back = I.load_canonical(content)
    assert list(back) == list(KNOWN[: len(REQUIRED)]) + ["subject", "rewarded"]
    trials = from_columns(back)
    for name in ("states", "actions", "mask"):
        assert torch.equal(getattr(trials, name), getattr(prepared.trials, name)), name
    assert trials.ids == prepared.trials.ids
    for k, v in prepared.columns.items():
        assert np.array_equal(back[k], v), k
    assert back["rewarded"].dtype == bool and back["subject"].tolist().count("m,2") > 0
    # Preparing the canonical form again changes nothing.
    again = I.prepare(back, I.DatasetMetadata(), spec)
    assert I.content_hash(again) == I.content_hash(prepared)
    assert prepared.summary["subjects"] == ["m,2", "m1"]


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
    for content, name in (
        (to_csv(lab), "a.csv"),
        (to_parquet(lab), "a.parquet"),
        (to_json_records(lab), "a.json"),
        (to_json_columns(lab), "a.json"),
    ):
        with raises("too-many-rows"):
            I.read_table(content, name, None, max_rows=10)
    assert len(I.read_table(to_csv(lab), "a.csv", None, max_rows=len(lab["t"]))["t"]) == len(lab["t"])


def test_ragged_csv_row(spec, lab):
    lines = to_csv(lab).split(b"\n")
    lines[5] += b",1"
    with raises("ragged-row", row=6):
        ingest(spec, b"\n".join(lines))


def test_parquet_column_names_are_the_contracts(spec, lab):
    with raises("unknown-column", column="Trial"):
        ingest(spec, to_parquet({("Trial" if k == "trial" else k): v for k, v in lab.items()}), "a.parquet")


def test_json_trial_ids_follow_the_columns_rule(spec, base):
    as_text = dict(base, trial=np.array([str(t) for t in base["trial"]], dtype=object))
    assert ingest(spec, to_json_records(as_text), "a.json")[0].trials.ids[0] == 1  # "1" is the integer 1
