"""The upload's metadata field (app/ingest/metadata.py): checked field by field, column names
mapped (in every format, hashing alike), resampling and filters part of what a dataset means,
and all of it through the API."""

from __future__ import annotations

import numpy as np
import pytest

from app import ingest as I
from models.agent.bundle import load_bundle
from models.data.trials import REQUIRED
from tests.helpers.api import assert_problem, upload
from tests.helpers.trials import (
    THEIRS,
    concat,
    raises,
    renamed,
    rig,
    smooth_trial,
    synthetic_trial,
    to_csv,
    to_json_records,
    to_parquet,
    two_sessions,
)


@pytest.fixture(scope="module")
def spec():
    return load_bundle("default").spec


@pytest.fixture(scope="module")
def sessions():
    return two_sessions()


def ingest(spec, content: bytes, filename="data.csv", content_type=None, **metadata):
    """As the upload route does it: read (under the mapping's names), then prepare."""
    md = I.DatasetMetadata(**metadata)
    return I.prepare(I.read_table(content, filename, content_type, columns=md.columns), md, spec), md


def digest(spec, content, filename="data.csv", **metadata) -> str:
    prepared, md = ingest(spec, content, filename, **metadata)
    return I.content_hash(prepared)


def test_metadata_validation():
    assert I.parse_metadata(None) == I.DatasetMetadata()
    md = I.parse_metadata('{"name": "  mouse 3  ", "length_unit": "cm", "world": {"gain_v": 150, "dt": 0.1}}')
    assert md.name == "mouse 3" and md.dt == 0.1 and md.world == {"gain_v": 150.0}
    for raw, where in [
        ({"world": {"gain_q": 1.0}}, "world"),
        ({"world": {"gain_v": 0}}, "world"),
        ({"world": {"gain_v": "2"}}, "world.gain_v"),
        ({"dt": -0.1}, "dt"),
        ({"dt": float("nan")}, "dt"),
        ({"length_unit": "km"}, "length_unit"),
        ({"colour": "red"}, "colour"),
        ({"name": "a\x00b"}, "name"),
        ({"name": "x" * 201}, "name"),
        ({"dt": 0.1, "world": {"dt": 0.2}}, None),
    ]:
        with raises("bad-metadata", field=where):
            I.parse_metadata(raw)


@pytest.mark.parametrize("write,filename", [(to_csv, "a.csv"), (to_parquet, "a.parquet"), (to_json_records, "a.json")])
def test_column_mapping_reads_the_labs_names_and_hashes_alike(spec, write, filename):
    lab = concat(synthetic_trial(1, 12), synthetic_trial(2, 9, a_w=-0.3))
    lab["subject"] = np.array(["m1"] * len(lab["t"]), dtype=object)
    mapping = {theirs: ours for ours, theirs in THEIRS.items()} | {"eye_x": None}
    prepared, md = ingest(spec, write(renamed(lab)), filename, columns=mapping)
    assert list(prepared.columns) == list(REQUIRED) + ["subject"]
    assert I.content_hash(prepared) == digest(spec, to_csv(lab))  # names are not the meaning
    assert prepared.trials.ids == [1, 2]
    # Columns that come as a plain dict (a notebook) are renamed by prepare itself.
    direct = I.prepare(renamed(lab), md, spec)
    assert I.content_hash(direct) == I.content_hash(prepared)


def test_column_mapping_is_validated(spec):
    lab = synthetic_trial(1, 12)
    cases = [
        ({"speed": "velocity"}, "not one of our columns"),
        ({"a": "x", "b": "x"}, "both mapped to x"),
        ({"a": "Heading"}, "did you mean heading?"),
    ]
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


def test_data_already_at_the_ensembles_step_resample_to_themselves(spec):
    lab = concat(synthetic_trial(1, 20), synthetic_trial(2, 15, a_w=-0.4))
    plain, md = ingest(spec, to_csv(lab))
    held, md_held = ingest(spec, to_csv(lab), resample="hold")
    for k in REQUIRED[1:]:
        assert np.allclose(held.columns[k], plain.columns[k], atol=1e-9), k
    # The resampling is part of what the dataset means.
    assert I.content_hash(held) != I.content_hash(plain)


def test_resampling_metadata(spec):
    with raises("dt-mismatch", field="dt"):
        ingest(spec, to_csv(rig(1)), resample="hold", dt=1 / 60)  # a declared dt is the target's
    assert ingest(spec, to_csv(rig(1)), resample="hold", dt=0.1)[0].trials.n == 1
    for raw, where in [
        ({"resample": "cubic"}, "resample"),
        ({"position_tolerance": 0}, "position_tolerance"),
        ({"position_tolerance": "1"}, "position_tolerance"),
    ]:
        with raises("bad-metadata", field=where):
            I.parse_metadata(raw)
    # A trial shorter than one new step is one row: too short.
    short = smooth_trial(5, duration=0.05)
    prepared, _ = ingest(spec, to_csv(concat(rig(1), short)), resample="hold")
    assert prepared.summary["excluded"]["too_short"] == 1 and prepared.trials.n == 1


def test_filter_metadata_is_validated():
    for raw, where in [
        ({"duration_s": [2, 1]}, "filters.duration_s"),
        ({"duration_s": [1]}, "filters.duration_s"),
        ({"min_target_distance": -1}, "filters.min_target_distance"),
        ({"rewarded_only": "yes"}, "filters.rewarded_only"),
        ({"conditions": []}, "filters.conditions"),
        ({"conditions": [True]}, "filters.conditions"),
        ({"last_fraction_of_session": 0}, "filters.last_fraction_of_session"),
        ({"last_fraction_of_session": 1.5}, "filters.last_fraction_of_session"),
        ({"shortest": 3}, "filters.shortest"),
    ]:
        with pytest.raises(I.DataContractError) as info:
            I.parse_metadata({"filters": raw})
        assert info.value.code == "bad-metadata" and info.value.field.startswith(where), (raw, str(info.value))
    assert I.parse_metadata({"filters": {"conditions": [2, "a", 2]}}).filters.conditions == ["2", "a"]


def test_filters_are_part_of_the_datasets_meaning(spec, sessions):
    plain = digest(spec, to_csv(sessions))
    assert digest(spec, to_csv(sessions), filters={}) == plain
    assert digest(spec, to_csv(sessions), filters={"rewarded_only": False}) == plain  # the default: no filter
    some = digest(spec, to_csv(sessions), filters={"conditions": ["light", "dark"]})  # removes nothing...
    assert some != plain  # ...but is another filter set
    assert digest(spec, to_csv(sessions), filters={"conditions": ["dark", "light", "dark"]}) == some


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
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
    bad = assert_problem(
        upload(service, lab_key, to_csv(renamed(lab)), metadata={**metadata, "columns": {"pos_z": "x"}}),
        422,
        "missing-column",
    )
    assert bad["column"] == "pos_z" and bad["field"] == "columns" and "pos_z" in bad["detail"]
    bad = assert_problem(
        upload(service, lab_key, to_csv(lab), metadata={"columns": {"a": "speed"}}), 422, "invalid-metadata"
    )
    assert bad["errors"][0]["field"] == "metadata.columns"
    bad = assert_problem(upload(service, lab_key, to_csv(lab)), 422, "dt-mismatch")
    assert "resample" in bad["detail"]
