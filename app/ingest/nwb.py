"""Behaviour from an NWB file (docs/data-contract.md, "Formats"), with the optional extra
(`pip install '.[nwb]'`).

Positions, heading, velocities and joystick are series sharing one set of time stamps, cut into
trials by the trials table (a sample belongs to the trial whose [start_time, stop_time] holds its
time stamp; samples outside every trial are left out). Targets and the optional columns come from
the trials table (under the lab's names through the column mapping); subject and session, where
the table has none, from the file's subject_id and session_id. Data are multiplied by each
series' `conversion` (and `offset` added); their units are the metadata's (length_unit,
angle_unit), times are NWB's seconds. Rows are sample indices, 1-based.
"""

from __future__ import annotations

import io
import warnings
from typing import Any, Mapping

import numpy as np

from models.data.contract import DataContractError, quoted

# Where each of our columns is found. Series are looked up in every processing module (a
# "behavior" one, usually), by their interface and name.
NWB_POSITION = "position"  # a SpatialSeries (x, y) in a Position; the only one if it has another name
NWB_HEADING = "heading"  # a SpatialSeries in a CompassDirection (the only one), or a TimeSeries
NWB_PAIRS = {"velocity": ("v", "w"), "joystick": ("action_v", "action_w")}  # n × 2 TimeSeries, or one per column
NWB_TRIAL_COLUMNS = ("target_x", "target_y", "condition", "rewarded", "subject", "session")
_SERIES_KINDS = ("BehavioralTimeSeries", "TimeSeries")

Columns = tuple[dict[str, Any], np.ndarray]


def read_nwb(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> Columns:
    """Raw columns under our names and their row numbers (sample indices), from an NWB file."""
    try:
        import h5py
        from pynwb import NWBHDF5IO
    except ImportError:
        raise DataContractError(
            "NWB uploads need the optional extra: pip install 'irc-lab-service[nwb]'; or send CSV, Parquet or JSON",
            code="unsupported-format",
        ) from None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pynwb warns about cached namespaces and the like
            with h5py.File(io.BytesIO(content), "r") as h5, NWBHDF5IO(file=h5, mode="r", load_namespaces=True) as io_:
                return _nwb_columns(io_.read(), max_rows, mapping)
    except DataContractError:
        raise
    except Exception as e:  # h5py, hdmf and pynwb raise many types for files they cannot read
        raise DataContractError(
            f"not a readable NWB file ({type(e).__name__}: {e})"[:500], code="unreadable-file"
        ) from None


def _nwb_columns(nwb: Any, max_rows: int, mapping: Mapping[str, str | None]) -> Columns:
    samples, stamps = _behaviour(_series_by_kind(nwb), max_rows)
    table, start, stop, ids = _trials_table(nwb, mapping)
    # The trial each sample falls in: the last trial starting at or before it, if it has not stopped.
    order = np.argsort(start, kind="stable")
    index = np.searchsorted(start[order], stamps, side="right") - 1
    inside = index >= 0
    index = order[np.clip(index, 0, None)]
    inside &= stamps <= stop[index]
    if not inside.any():
        raise DataContractError("no sample of the NWB file lies within a trial of its trials table", code="empty")
    index, kept = index[inside], np.flatnonzero(inside)
    columns: dict[str, Any] = {"trial": ids[index].astype(np.int64), "t": stamps[kept]}
    columns.update({name: samples[name][kept] for name in ("x", "y", "heading", "v", "w", "action_v", "action_w")})
    for name, cells in table.items():
        columns[name] = cells[index]
    if "subject" not in columns and nwb.subject is not None and nwb.subject.subject_id:
        columns["subject"] = [str(nwb.subject.subject_id)] * len(kept)
    if "session" not in columns and nwb.session_id:
        columns["session"] = [str(nwb.session_id)] * len(kept)
    return columns, kept.astype(np.int64) + 1


def _series_by_kind(nwb: Any) -> dict[tuple[str, str], Any]:
    """Every series of the file's processing modules: (interface type, series name) → series."""
    found: dict[tuple[str, str], Any] = {}
    for module in nwb.processing.values():
        for interface in module.data_interfaces.values():
            kind = type(interface).__name__
            inner = getattr(interface, "spatial_series", None) or getattr(interface, "time_series", None)
            if inner is None:
                found.setdefault(("TimeSeries", interface.name), interface)
            else:
                for name, series in inner.items():
                    found.setdefault((kind, name), series)
    return found


def _one(found: dict[tuple[str, str], Any], kinds: tuple[str, ...], name: str, alone_ok: bool = False) -> Any:
    """The series `name` of the first of `kinds` that has it (or, with `alone_ok`, that kind's only series)."""
    for kind in kinds:
        if (kind, name) in found:
            return found[(kind, name)]
        of_kind = [v for (k, _), v in found.items() if k == kind]
        if alone_ok and len(of_kind) == 1:
            return of_kind[0]
    return None


def _behaviour(found: dict[tuple[str, str], Any], max_rows: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Our numeric columns (all but t) per sample, and the samples' shared time stamps."""
    position = _one(found, ("Position",), NWB_POSITION, alone_ok=True)
    if position is None:
        raise DataContractError(
            f"the NWB file has no Position with a SpatialSeries ({NWB_POSITION!r}) for x and y",
            column="x",
            code="missing-column",
        )
    series = {"x": (position, 0), "y": (position, 1)}
    heading = _one(found, ("CompassDirection",), NWB_HEADING, alone_ok=True) or _one(found, _SERIES_KINDS, NWB_HEADING)
    if heading is None:
        raise DataContractError(
            f"the NWB file has no heading: a CompassDirection SpatialSeries or a TimeSeries named {NWB_HEADING!r}",
            column="heading",
            code="missing-column",
        )
    series["heading"] = (heading, 0)
    for pair, names in NWB_PAIRS.items():
        both = _one(found, _SERIES_KINDS, pair)
        for k, name in enumerate(names):
            alone = _one(found, _SERIES_KINDS, name)
            if both is None and alone is None:
                raise DataContractError(
                    f"the NWB file has no {name}: a BehavioralTimeSeries TimeSeries {pair!r} "
                    f"({', '.join(names)}) or {name!r}",
                    column=name,
                    code="missing-column",
                )
            series[name] = (both, k) if both is not None else (alone, 0)
    stamps = np.asarray(position.get_timestamps(), dtype=np.float64)
    out: dict[str, np.ndarray] = {}
    for name, (s, k) in series.items():
        if s is not position and not np.array_equal(np.asarray(s.get_timestamps(), dtype=np.float64), stamps):
            raise DataContractError(
                f"the NWB series {s.name!r} has other time stamps than {position.name!r}; the "
                "behavioural series must share one set of time stamps",
                column=name,
                code="unreadable-file",
            )
        data = _values(s, k + 1, max_rows)
        if data.shape[0] != len(stamps):
            raise DataContractError(
                f"the NWB series {s.name!r} has {data.shape[0]} samples for {len(stamps)} time stamps",
                column=name,
                code="ragged-row",
            )
        out[name] = data[:, k]
    return out, stamps


def _values(series: Any, width: int, max_rows: int) -> np.ndarray:
    """A series' data as (samples, columns) float64, converted by its conversion and offset."""
    if series.data.shape[0] > max_rows:
        raise DataContractError(f"more than {max_rows} rows", code="too-many-rows")
    data = np.asarray(series.data[:], dtype=np.float64) * float(series.conversion or 1.0)
    data = data + float(getattr(series, "offset", 0.0) or 0.0)
    if data.ndim == 1:
        data = data[:, None]
    if data.ndim != 2 or data.shape[1] < width:
        raise DataContractError(
            f"the NWB series {series.name!r} has shape {data.shape}; expected {width} column(s)", code="unreadable-file"
        )
    return data


def _trials_table(
    nwb: Any, mapping: Mapping[str, str | None]
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """The trials table's columns of ours (by the mapping), its start and stop times, and its ids."""
    trials = nwb.trials
    if trials is None or len(trials) == 0:
        raise DataContractError(
            "the NWB file has no trials table (start_time, stop_time, target_x, target_y)",
            column="trial",
            code="missing-column",
        )
    start, stop = np.asarray(trials["start_time"][:], float), np.asarray(trials["stop_time"][:], float)
    ids = np.asarray(trials.id[:])
    absent = [theirs for theirs in mapping if theirs not in trials.colnames]
    if absent:
        raise DataContractError(
            f"metadata.columns maps {', '.join(quoted(n) for n in absent[:10])}, but the NWB "
            f"trials table has no such column; its columns are "
            f"{', '.join(map(quoted, trials.colnames))}",
            column=absent[0][:100],
            field="columns",
            code="missing-column",
        )
    table = {}
    for name in trials.colnames:
        ours = mapping.get(name, name)
        if ours in NWB_TRIAL_COLUMNS:
            cells = np.asarray(trials[name][:])
            if cells.dtype.kind in "SUO":  # text (h5py may give bytes)
                cells = np.array([v.decode() if isinstance(v, bytes) else v for v in cells.tolist()], dtype=object)
            table[ours] = cells
    missing = [c for c in ("target_x", "target_y") if c not in table]
    if missing:
        raise DataContractError(
            f"the NWB trials table lacks the column(s) {', '.join(missing)} (map a column of "
            "yours to them with metadata.columns)",
            column=missing[0],
            code="missing-column",
        )
    return table, start, stop, ids
