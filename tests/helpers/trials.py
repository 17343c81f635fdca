"""Hand-built trials for the data tests: a synthetic trial obeying the world exactly, rigs recording
at their own frame rates, the files they are written to (CSV, Parquet, JSON), and `raises`, which
checks a DataContractError's code, row, column and field."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from models.data.contract import DEFAULT_MAX_ROWS, DataContractError
from models.data.declaration import Declaration
from models.data.filters import TrialFilters
from models.data.reading import read_csv_records, table_of
from models.data.trials import REQUIRED
from models.data.validation import PreparedDataset, prepare
from models.task.spec import World


def six_digits(x: np.ndarray) -> np.ndarray:
    """Values as a lab writes them (%.6g, like SimulatedDataset.write_csv)."""
    return np.array([float(f"{v:.6g}") for v in np.asarray(x, dtype=float).tolist()])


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


def raises(code: str, *, row=None, column=None, field=None):
    """Context manager: a DataContractError with exactly this code/row/column/field."""

    class _Check:
        def __enter__(self):
            self.ctx = pytest.raises(DataContractError)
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
    return {
        "trial": np.full(n, trial, dtype=np.int64),
        "t": times,
        "x": x,
        "y": y,
        "heading": h,
        "v": v,
        "w": w,
        "action_v": a_v,
        "action_w": a_w,
        "target_x": np.full(n, float(target[0])),
        "target_y": np.full(n, float(target[1])),
    }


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


THEIRS = {
    "trial": "Trial ID",
    "t": "time_s",
    "x": "pos_x",
    "y": "pos_y",
    "heading": "yaw",
    "v": "lin_vel",
    "w": "ang_vel",
    "action_v": "joy_y",
    "action_w": "joy_x",
    "target_x": "ff_x",
    "target_y": "ff_y",
}


def renamed(cols: dict, extra: bool = True) -> dict:
    out = {THEIRS.get(k, k): v for k, v in cols.items()}
    if extra:
        out["eye_x"] = np.zeros(len(cols["t"]))  # a column of the lab's own, dropped by the mapping
    return out


def declaration(**declared) -> Declaration:
    """A Declaration from metadata-like keywords (filters as a dict, lists for pairs)."""
    filters = declared.pop("filters", None) or {}
    filters = {
        k: tuple(sorted(set(map(str, v)))) if k == "conditions" else tuple(v) if isinstance(v, list) else v
        for k, v in filters.items()
    }
    return Declaration(**declared, filters=TrialFilters(**filters))


def prepare_csv(spec, content: bytes, **declared) -> tuple[PreparedDataset, Declaration]:
    """A tidy CSV read exactly (as `irc fit` reads it) and prepared under the declaration: the rules
    of models/data alone, without the service's formats or metadata."""
    table = table_of(*read_csv_records(content, DEFAULT_MAX_ROWS, declared.get("columns") or {}))
    d = declaration(**declared)
    return prepare(table, d, spec), d


def labelled(trial, n, *, session, condition, rewarded, target=(2.0, 0.5), subject="m1"):
    part = synthetic_trial(trial, n, target=target)
    rows = len(part["t"])
    part["subject"] = np.array([subject] * rows, dtype=object)
    part["session"] = np.array([session] * rows, dtype=object)
    part["condition"] = np.array([condition] * rows, dtype=object)
    part["rewarded"] = np.array([False] * (rows - 1) + [rewarded])  # marked on the last row only
    return part


def two_sessions():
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
