"""NWB uploads (the optional extra, app/ingest/nwb.py): behaviour series cut into trials by the trials
table, resampled and filtered like any upload, and the same dataset as the same behaviour in CSV;
what an NWB file lacks is named."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app import ingest as I
from models.agent.bundle import load_bundle
from tests.conftest import REQUIRE_SERVICES
from tests.helpers.api import upload
from tests.helpers.trials import concat, raises, smooth_trial, to_csv


@pytest.fixture(scope="module")
def spec():
    return load_bundle("default").spec


def ingest(spec, content: bytes, filename="data.csv", content_type=None, **metadata):
    """As the upload route does it: read (under the mapping's names), then prepare."""
    md = I.DatasetMetadata(**metadata)
    return I.prepare(I.read_table(content, filename, content_type, columns=md.columns), md, spec), md


def _pynwb():
    try:
        import pynwb
    except ImportError:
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
    nwb = pynwb.NWBFile(
        session_description="catching fireflies",
        identifier="firefly-test",
        session_start_time=dt.datetime(2024, 5, 1, tzinfo=dt.timezone.utc),
        session_id=session,
        subject=Subject(subject_id=subject, species="Macaca mulatta"),
    )
    behaviour = nwb.create_processing_module("behavior", "joystick navigation")
    behaviour.add(
        Position(
            spatial_series=SpatialSeries(
                name="position",
                data=np.c_[col["x"], col["y"]] * 100,
                timestamps=t,
                reference_frame="arena",
                unit="cm",
                conversion=0.01,
            )
        )
    )  # stored in cm, converted to metres by NWB's conversion
    behaviour.add(
        CompassDirection(
            spatial_series=SpatialSeries(
                name="heading", data=col["heading"], timestamps=t, reference_frame="arena", unit="radians"
            )
        )
    )
    series = BehavioralTimeSeries(name="BehavioralTimeSeries")
    series.add_timeseries(
        pynwb.TimeSeries(name="velocity", data=np.c_[col["v"], col["w"]], timestamps=t, unit="m/s, rad/s")
    )
    if joystick_as_pair:
        series.add_timeseries(
            pynwb.TimeSeries(name="joystick", data=np.c_[col["action_v"], col["action_w"]], timestamps=t, unit="1")
        )
    else:
        for name in ("action_v", "action_w"):
            series.add_timeseries(pynwb.TimeSeries(name=name, data=col[name], timestamps=t, unit="1"))
    behaviour.add(series)
    nwb.add_trial_column("ff_x", "target x (m)")
    nwb.add_trial_column("ff_y", "target y (m)")
    nwb.add_trial_column("rewarded", "reward delivered")
    nwb.add_trial_column("density", "firefly density (ignored)")
    for k, (p, o) in enumerate(zip(trials, offsets)):
        nwb.add_trial(
            start_time=o,
            stop_time=o + float(p["t"][-1]),
            ff_x=float(p["target_x"][0]),
            ff_y=float(p["target_y"][0]),
            rewarded=k % 2 == 0,
            density=0.1,
        )
    with pynwb.NWBHDF5IO(str(path), "w") as io_:
        io_.write(nwb)
    return path.read_bytes()


NWB_METADATA = {"columns": {"ff_x": "target_x", "ff_y": "target_y"}, "resample": "hold"}


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_nwb_upload_is_read_resampled_and_filtered(service, lab_key, tmp_path):
    _pynwb()
    parts = [smooth_trial(k + 1, duration=3.0, phase=k) for k in range(3)]
    content = nwb_file(tmp_path / "session.nwb", parts)
    r = service.post(
        "/v1/datasets",
        files={"file": ("session.nwb", content, "application/octet-stream")},
        data={"metadata": json.dumps({**NWB_METADATA, "filters": {"rewarded_only": True}})},
        headers={"X-API-Key": lab_key},
    )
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
        csv_parts.append(
            dict(
                p,
                trial=np.full(rows, k),
                t=p["t"] + o,
                subject=np.array(["monkey-b"] * rows, dtype=object),
                session=np.array(["s7"] * rows, dtype=object),
                rewarded=np.full(rows, k % 2 == 0),
            )
        )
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
