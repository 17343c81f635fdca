"""Uploaded trials → a validated dataset in SI units (see docs/data-contract.md).

Pure functions, no web or database imports: the service and the worker call them, and so can a
notebook. The pipeline is

    read_table(bytes)  → raw typed columns, in the user's units, with the row numbers they see
    prepare(columns)   → SI lab-frame columns + padded firefly-frame Trials, exclusion counts
    canonical_csv      → deterministic bytes of the kept trials (what the artifact store keeps)
    content_hash       → sha256 used to deduplicate uploads of the same content
    load_canonical     → canonical bytes back to columns (for the worker)

Every problem with the data is one IngestError naming the row and column, so the service can
answer with problem details that point at the offending cell. Validation is vectorised: the first
offender is located with np.flatnonzero, never by looping over rows.
"""

from __future__ import annotations

import codecs
import csv
import dataclasses
import hashlib
import io
import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Annotated, Any, Literal, Mapping

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Strict, ValidationError, field_validator, model_validator

from models.data.simulate import parse_world
from models.task.spec import TaskSpec, World
from models.data.trials import REQUIRED, Trials, from_columns

OPTIONAL_TEXT = ("subject", "session", "condition")
OPTIONAL = OPTIONAL_TEXT + ("rewarded",)
KNOWN = REQUIRED + OPTIONAL
NUMERIC = REQUIRED[1:]  # every required column but `trial`
LENGTH_COLUMNS = ("x", "y", "target_x", "target_y", "v")
ANGLE_COLUMNS = ("heading", "w")
ACTION_COLUMNS = ("action_v", "action_w")

DEFAULT_MAX_ROWS = 2_000_000
# Tag hashed with every dataset: bump it when the canonical form changes, so old hashes don't match.
CANONICAL_FORMAT = "irc-dataset/1"
# Canonical values keep 12 significant digits: far below any lab's measurement precision, and it
# erases the last-bit differences unit conversion leaves (cm/100 vs m), so hashes agree.
SIGNIFICANT_DIGITS = 12

# Tolerances of the checks (SI units).
ACTION_TOL = 1e-6
DT_STEP_REL_TOL = 0.01  # every time step equals Δt within 1 %
DT_ENSEMBLE_REL_TOL = 1e-6  # Δt equals the ensemble's Δt
VELOCITY_ABS_TOL, VELOCITY_REL_TOL = 1e-3, 1e-3
NOISE_SIGMAS = 6.0  # with world noise, velocities may stray this many σ from gain × action
INTEGRATION_ABS_TOL, INTEGRATION_REL_TOL = 1e-3, 1e-3  # heading and position steps
# Values are often written with ~6 significant digits; differences of large coordinates carry that.
MAGNITUDE_REL_TOL = 1e-5
TARGET_ABS_TOL = 1e-6
# Resampling (see _resample). Positions re-integrated by the world at the ensemble's Δt must stay
# within this distance (m) of the recorded path at every new sample time, unless the lab declares
# another `position_tolerance`. 0.1 m is a third of the smallest subjective goal radius of the prior
# box (0.3 m) and half a step at full speed (G_v Δt = 0.2 m): a wrong gain or unit puts the path far
# outside it (gain_v 10 % off is 0.3 m after 3 m), while the world's own discretisation (it turns at
# the end of each 0.1 s step, a rig every frame) kept 200 trials of the shipped ensemble's agent,
# recorded by a rig at 60-200 Hz and resampled by "hold", within 0.06 m.
DEFAULT_POSITION_TOLERANCE = 0.1
# Largest |value| accepted (SI). Beyond these the relative tolerance above swallows whole steps, so
# the kinematics check would pass anything (and the fit's float32 would overflow): far past any rig.
MAX_ABS = {"t": 1e10, "x": 1e3, "y": 1e3, "target_x": 1e3, "target_y": 1e3, "heading": 1e6, "v": 1e3, "w": 1e3}

# To SI: lengths and times are divided by a power of ten (a short decimal stays short); angles
# are multiplied by π/180 exactly as math.radians and np.deg2rad do, so that degrees converted here
# and radians a lab converted itself agree to the last bit.
PER_METRE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
PER_SECOND = {"s": 1.0, "ms": 1000.0}
RADIANS_PER = {"rad": 1.0, "deg": math.pi / 180.0}

_WORLD_FIELDS = tuple(f.name for f in dataclasses.fields(World))
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # control characters but tab and newline
_FORMULA_START = ("=", "+", "-", "@")  # a spreadsheet cell starting so is a formula


# -- errors and metadata -----------------------------------------------------------------------

class IngestError(ValueError):
    """One user-facing problem. str(e) is a one-line message naming the row/column."""

    def __init__(self, detail: str, *, row: int | None = None, column: str | None = None,
                 field: str | None = None, code: str = "invalid-data"):
        self.detail = " ".join(str(detail).split())  # one line, whatever the cause quoted
        self.row = None if row is None else int(row)
        self.column, self.field, self.code = column, field, code
        where = [f"row {self.row}"] if self.row is not None else []
        where += [f"column {column}"] if column else []
        where += [field] if field else []
        super().__init__(f"{', '.join(where)}: {self.detail}" if where else self.detail)

    def to_dict(self) -> dict[str, Any]:
        """The fields a problem-details body needs."""
        return {"code": self.code, "detail": str(self), "row": self.row, "column": self.column,
                "field": self.field}


StrictFloat = Annotated[float, Strict()]
FILTER_ORDER = ("too_short", "too_long", "duration", "min_target_distance", "rewarded_only", "conditions",
                "last_fraction_of_session")


class TrialFilters(BaseModel):
    """Declarative trial filters, in SI units (s, m) whatever the upload's units. Each is a test of a
    whole trial (after resampling, when asked for); a trial failing several is counted once, under
    the first of FILTER_ORDER it fails, so the counts add up to the trials excluded."""

    model_config = ConfigDict(extra="forbid")

    duration_s: tuple[StrictFloat, StrictFloat] | None = None  # [min, max] of t_last − t_first, inclusive
    min_target_distance: StrictFloat | None = None  # m, from the trial's first position to its target
    rewarded_only: Annotated[bool, Strict()] = False  # trials with `rewarded` true on any row
    # The trial's condition (its first row's) is one of these.
    conditions: list[Annotated[str, Strict()] | Annotated[int, Strict()]] | None = None
    last_fraction_of_session: StrictFloat | None = None  # the last ⌈f·n⌉ of each session's n trials

    @field_validator("duration_s")
    @classmethod
    def _duration(cls, value):
        if value is not None:
            lo, hi = value
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError("must be [min, max] seconds with 0 ≤ min ≤ max, both finite")
        return value

    @field_validator("min_target_distance")
    @classmethod
    def _distance(cls, value):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError("must be a finite number of metres ≥ 0")
        return value

    @field_validator("conditions")
    @classmethod
    def _conditions(cls, value):
        if value is None:
            return None
        if not value or len(value) > 1000:
            raise ValueError("must list 1 to 1000 conditions")
        out = []
        for c in value:
            if isinstance(c, bool):
                raise ValueError("conditions are text (or integers), not true/false")
            c = str(c).strip()
            if not c or len(c) > 200 or _CONTROL.search(c) or "\n" in c:
                raise ValueError(f"{_short(c)} is not a condition: 1 to 200 characters, no control characters")
            out.append(c)
        return sorted(set(out))  # a set: order and repeats do not change the meaning

    @field_validator("last_fraction_of_session")
    @classmethod
    def _fraction(cls, value):
        if value is not None and not (math.isfinite(value) and 0 < value <= 1):
            raise ValueError("must be a fraction f with 0 < f ≤ 1")
        return value

    def declared(self) -> dict[str, Any]:
        """The filters in use, normalised (what the content hash and the summary record)."""
        out = self.model_dump(exclude_defaults=True)
        if "duration_s" in out:
            out["duration_s"] = list(out["duration_s"])
        return out


class DatasetMetadata(BaseModel):
    """What the lab declares about an upload. Values of `world`, `filters` and `position_tolerance`
    are in SI units (m, rad, s), whatever the upload's units."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    length_unit: Literal["m", "cm", "mm"] = "m"
    angle_unit: Literal["rad", "deg"] = "rad"
    time_unit: Literal["s", "ms"] = "s"
    dt: float | None = None  # seconds; None = inferred from the t column
    # Partial overrides of the spec's world φ (models.task.World fields). Strict: "2" or true is refused.
    world: dict[str, Annotated[float, Strict()]] | None = None
    # The lab's column names → ours ({"their_name": "our_name"}); null drops a column the lab keeps
    # for itself. Names not listed must be ours already.
    columns: dict[str, str | None] | None = None
    # Resampling each trial to the ensemble's Δt: "none" refuses another step; "hold" reads each
    # recorded sample as holding until the next (a rig's control loop), "linear" as a straight line
    # between samples (a continuously recorded signal). See _resample.
    resample: Literal["none", "hold", "linear"] = "none"
    position_tolerance: StrictFloat = DEFAULT_POSITION_TOLERANCE  # m: re-integrated vs recorded, when resampling
    filters: TrialFilters | None = None

    @field_validator("name")
    @classmethod
    def _name(cls, value: str | None) -> str | None:
        if value is None:
            return None
        # Checked before stripping: a tab or CR around the name is refused, not silently dropped.
        if _CONTROL.search(value) or "\n" in value or "\t" in value:
            raise ValueError("no control characters (tab, CR, newline, …)")
        value = value.strip()
        if len(value) > 200:
            raise ValueError("at most 200 characters")
        if value[:1] in _FORMULA_START:
            # A spreadsheet opening an export would evaluate it (CSV/formula injection). Names are
            # only ever stored as data, but refusing them is simpler than neutralising every export.
            raise ValueError(f"must not start with {value[0]!r}: a name starting with one of "
                             f"{' '.join(_FORMULA_START)} would be run as a formula by spreadsheets")
        return value or None

    @field_validator("dt")
    @classmethod
    def _dt(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError("must be a finite number of seconds > 0")
        return value

    @field_validator("world")
    @classmethod
    def _world(cls, value: dict[str, float] | None) -> dict[str, float] | None:
        if value is None:
            return None
        unknown = sorted(set(value) - set(_WORLD_FIELDS))
        if unknown:
            raise ValueError(f"unknown world parameter(s) {', '.join(unknown)}; known: {', '.join(_WORLD_FIELDS)}")
        for key, x in value.items():
            if not math.isfinite(x) or x < 0 or (x == 0 and key in ("dt", "gain_v", "gain_w")):
                kind = "positive" if key in ("dt", "gain_v", "gain_w") else "non-negative"
                raise ValueError(f"{key} must be a finite {kind} number, got {x!r}")
        return value

    @field_validator("columns")
    @classmethod
    def _columns(cls, value: dict[str, str | None] | None) -> dict[str, str | None] | None:
        if value is None:
            return None
        if len(value) > 1000:
            raise ValueError("at most 1000 columns can be mapped")
        mapped_from: dict[str, str] = {}
        for theirs, ours in value.items():
            if not theirs or len(theirs) > 1000:
                raise ValueError("a mapped column name must have 1 to 1000 characters")
            if ours is None:
                continue
            if ours not in KNOWN:
                hint = f" (did you mean {ours.strip().lower()}?)" if ours.strip().lower() in KNOWN else ""
                raise ValueError(f"{_short(theirs)} is mapped to {_short(ours)}, which is not one of our "
                                 f"columns{hint}; known: {', '.join(KNOWN)}")
            if ours in mapped_from:
                raise ValueError(f"{_short(mapped_from[ours])} and {_short(theirs)} are both mapped to {ours}")
            mapped_from[ours] = theirs
        return value

    @field_validator("position_tolerance")
    @classmethod
    def _position_tolerance(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError("must be a finite number of metres > 0")
        return value

    @model_validator(mode="after")
    def _one_dt(self) -> "DatasetMetadata":
        # Δt may come as `dt` or inside `world` (a copied manifest world); it must be one value.
        if self.world and "dt" in self.world:
            world_dt = self.world.pop("dt")
            if self.dt is None:
                self.dt = world_dt
            elif abs(world_dt - self.dt) > 1e-12 * self.dt:
                raise ValueError(f"world.dt = {world_dt:g} s contradicts dt = {self.dt:g} s")
        return self


def parse_metadata(raw: Mapping | str | bytes | None) -> DatasetMetadata:
    """DatasetMetadata from a dict or JSON text; a problem is an IngestError(code="bad-metadata")."""
    try:
        if raw is None or (isinstance(raw, (str, bytes)) and not raw.strip()):
            return DatasetMetadata()
        if isinstance(raw, (str, bytes)):
            return DatasetMetadata.model_validate_json(raw)
        return DatasetMetadata.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or None
        message = first.get("msg", "invalid").removeprefix("Value error, ")
        raise IngestError(message, field=where, code="bad-metadata") from None


# -- reading -----------------------------------------------------------------------------------

class Table(dict):
    """Columns as read, plus `row_numbers`: for each entry the row number the user sees
    (CSV: the line in the file, header = line 1; JSON/Parquet: the 1-based record index)."""

    def __init__(self, columns: Mapping[str, np.ndarray], row_numbers: np.ndarray):
        super().__init__(columns)
        self.row_numbers = row_numbers


_TYPES = {
    "text/csv": "csv", "application/csv": "csv",
    "application/vnd.apache.parquet": "parquet", "application/x-parquet": "parquet",
    "application/parquet": "parquet",
    "application/json": "json", "text/json": "json",
    "application/x-nwb": "nwb", "application/x-hdf5": "nwb", "application/x-hdf": "nwb",
}
_GENERIC_TYPES = {"", "application/octet-stream", "binary/octet-stream", "text/plain"}
_EXTENSIONS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".json": "json", ".nwb": "nwb"}
_HOW = ("send CSV (text/csv, .csv), Parquet (application/vnd.apache.parquet, .parquet), JSON (application/json, "
        ".json) or NWB (.nwb)")
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"  # NWB files are HDF5 files


def detect_format(content: bytes, filename: str | None, content_type: str | None) -> str:
    """"csv", "parquet", "json" or "nwb"; the content type wins over the extension, and they must agree."""
    ctype = (content_type or "").split(";")[0].strip().lower()
    suffix = PurePath(filename).suffix.lower() if filename else ""
    if ctype not in _TYPES and ctype not in _GENERIC_TYPES:
        raise IngestError(f"content type {ctype!r} is not supported; {_HOW}", code="unsupported-format")
    by_type, by_name = _TYPES.get(ctype), _EXTENSIONS.get(suffix)
    if by_type and by_name and by_type != by_name:
        raise IngestError(f"the content type says {by_type} but the file name {filename!r} says {by_name}",
                          code="unsupported-format")
    parquet_magic, hdf5_magic = content[:4] == b"PAR1", content[:8] == HDF5_MAGIC
    fmt = by_type or by_name or ("parquet" if parquet_magic else "nwb" if hdf5_magic else None)
    if fmt is None:
        what = f"file name {filename!r}" if suffix else "upload"
        raise IngestError(f"cannot tell the format of this {what}; {_HOW}", code="unsupported-format")
    if parquet_magic != (fmt == "parquet"):
        found = "Parquet" if parquet_magic else "not Parquet"
        raise IngestError(f"the upload was declared {fmt} but its content is {found}", code="unsupported-format")
    if hdf5_magic != (fmt == "nwb"):
        found = "HDF5 (NWB)" if hdf5_magic else "not HDF5, so not NWB"
        raise IngestError(f"the upload was declared {fmt} but its content is {found}", code="unsupported-format")
    return fmt


def read_table(content: bytes, filename: str | None = None, content_type: str | None = None, *,
               max_rows: int = DEFAULT_MAX_ROWS, columns: Mapping[str, str | None] | None = None) -> Table:
    """An upload as typed columns in the user's units: `trial` as int64 or str, numbers as float64,
    subject/session/condition as str, rewarded as bool. Nothing is validated beyond types here.

    `columns` maps the file's column names to ours (DatasetMetadata.columns; None drops one); every
    name it maps must be in the file. The table comes back under our names."""
    content = content.encode("utf-8") if isinstance(content, str) else bytes(content)
    if not content or content.isspace():
        raise IngestError("the file is empty", code="empty")
    fmt = detect_format(content, filename, content_type)
    mapping = dict(columns or {})
    readers = {"csv": _read_csv, "parquet": _read_parquet, "json": _read_json, "nwb": _read_nwb}
    raw, rows = readers[fmt](content, max_rows, mapping)
    _check_names(list(raw))
    if len(rows) == 0:
        raise IngestError("the table has no data rows", code="empty")
    return Table(_typed(raw, rows), rows)


def _decode(content: bytes) -> str:
    try:
        return content.decode("utf-8-sig")  # tolerate the byte-order mark spreadsheets write
    except UnicodeDecodeError as e:
        line = content[:e.start].count(b"\n") + 1
        raise IngestError(f"line {line}: the file is not valid UTF-8 text (byte {e.start})",
                          code="unreadable-file") from None


def _read_csv(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray]:
    # Arrow parses a million rows in about a second; Python's csv module takes ten times that but
    # knows the line of every record. The fast path is taken only where its row numbers are exact
    # (one record per line) and nothing is wrong; anything else goes the exact way, whose messages
    # name the line.
    fast = _read_csv_arrow(content, max_rows, mapping)
    return fast if fast is not None else _read_csv_python(content, max_rows, mapping)


def _read_csv_arrow(content: bytes, max_rows: int,
                    mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray] | None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    body = content[len(codecs.BOM_UTF8):] if content.startswith(codecs.BOM_UTF8) else content
    body = body.rstrip(b" \t\r\n")  # trailing blank lines would only spoil the line count
    lines = body.count(b"\n") + 1
    if lines > max_rows + 1:
        return None  # the exact reader stops as soon as it has counted too many rows
    # Our text columns, under the names the file gives them.
    theirs = {ours: name for name, ours in mapping.items() if ours is not None}
    text_columns = {theirs.get(name, name): pa.string() for name in ("trial",) + OPTIONAL_TEXT
                    if name in theirs or name not in mapping}
    convert = pacsv.ConvertOptions(column_types=text_columns, null_values=[], strings_can_be_null=False,
                                   quoted_strings_can_be_null=False)
    try:
        # No Arrow threads: the service parallelises across requests, and Arrow's pool threads
        # can abort the interpreter at exit (apache/arrow#34314).
        table = pacsv.read_csv(pa.BufferReader(body), read_options=pacsv.ReadOptions(use_threads=False),
                               convert_options=convert)
    except (pa.ArrowException, ValueError):
        return None
    try:
        raw_names = table.column_names
    except UnicodeDecodeError:  # a header that is not UTF-8: the exact reader names its line
        return None
    names = [name.strip() for name in raw_names]
    if table.num_rows + 1 != lines or names != raw_names:
        return None  # blank lines or quoted newlines shift row numbers; padded names miss column_types
    ours = _check_names(names, mapping)
    try:
        columns = {name: _from_arrow(name, col, "CSV") for name, col in zip(ours, table.columns)
                   if name is not None}
    except pa.ArrowException:  # e.g. invalid UTF-8 in a text cell, found only on conversion
        return None
    return columns, np.arange(2, table.num_rows + 2, dtype=np.int64)


def _read_csv_python(content: bytes, max_rows: int,
                     mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray]:
    reader = csv.reader(io.StringIO(_decode(content), newline=""))
    try:
        header = next((rec for rec in reader if rec), None)
        if header is None:
            raise IngestError("the file is empty", code="empty")
        header = [name.strip() for name in header]
        records, lines = [], []
        previous = reader.line_num
        for rec in reader:
            start, previous = previous + 1, reader.line_num  # a quoted cell may span lines
            if not rec or (len(rec) == 1 and not rec[0].strip()):
                continue  # blank line
            if len(rec) != len(header):
                raise IngestError(f"{len(rec)} fields where the header has {len(header)}", row=start,
                                  code="ragged-row")
            records.append(rec)
            lines.append(start)
            if len(records) > max_rows:
                raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
    except csv.Error as e:
        raise IngestError(f"line {reader.line_num}: not readable as CSV ({e})", code="unreadable-file") from None
    ours = _check_names(header, mapping)  # before transposing: duplicated names would silently merge
    columns = list(zip(*records)) if records else [()] * len(header)
    return ({name: c for name, c in zip(ours, columns) if name is not None},
            np.asarray(lines, dtype=np.int64))


def _read_json(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray]:
    try:
        data = json.loads(_decode(content))
    except RecursionError:
        raise IngestError("the JSON is nested too deeply; expected a list of row objects or an object "
                          "of column arrays", code="unreadable-file") from None
    except json.JSONDecodeError as e:
        raise IngestError(f"not valid JSON at line {e.lineno}, column {e.colno}: {e.msg}",
                          code="unreadable-file") from None
    except ValueError:  # the only other ValueError: an integer literal over Python's digit limit
        raise IngestError(f"not readable JSON: a number has more than {sys.get_int_max_str_digits()} digits",
                          code="unreadable-file") from None
    if isinstance(data, list):
        columns = _json_records(data, max_rows, mapping)
    elif isinstance(data, dict):
        columns = _json_column_arrays(data, max_rows, mapping)
    else:
        raise IngestError("expected a list of row objects or an object of column arrays, found a "
                          f"{type(data).__name__}", code="unreadable-file")
    n = len(next(iter(columns.values()))) if columns else 0
    return columns, np.arange(1, n + 1, dtype=np.int64)


def _json_records(data: list, max_rows: int, mapping: Mapping[str, str | None]) -> dict[str, list]:
    if len(data) > max_rows:
        raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
    if not data:
        raise IngestError("the table has no data rows", code="empty")
    bad = next((i for i, r in enumerate(data) if not isinstance(r, dict)), None)
    if bad is not None:
        raise IngestError(f"expected an object of column values, found a {type(data[bad]).__name__}",
                          row=bad + 1, code="unreadable-file")
    keys = data[0].keys()
    ours = _check_names(list(keys), mapping)
    odd = next((i for i, r in enumerate(data) if r.keys() != keys), None)
    if odd is not None:
        missing, extra = sorted(set(keys) - set(data[odd])), sorted(set(data[odd]) - set(keys))
        if missing:
            raise IngestError("this row lacks the column(s) " + ", ".join(missing), row=odd + 1,
                              column=missing[0], code="missing-column")
        _check_names(list(keys) + extra, mapping)  # an unknown column, named as such
        raise IngestError("this row has column(s) the first row lacks: " + ", ".join(extra), row=odd + 1,
                          column=extra[0], code="missing-column")
    return {name: [r[k] for r in data] for k, name in zip(keys, ours) if name is not None}


def _json_column_arrays(data: dict, max_rows: int, mapping: Mapping[str, str | None]) -> dict[str, list]:
    ours = _check_names(list(data), mapping)
    data = {name: values for name, values in zip(ours, data.values()) if name is not None}
    for name, values in data.items():
        if not isinstance(values, list):
            raise IngestError(f"expected an array of values, found a {type(values).__name__}", column=name,
                              code="unreadable-file")
    lengths = {name: len(values) for name, values in data.items()}
    n = lengths.get("trial", max(lengths.values(), default=0))
    if n > max_rows:
        raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
    odd = next((name for name, k in lengths.items() if k != n), None)
    if odd is not None:
        raise IngestError(f"{lengths[odd]} values where column trial has {n}", column=odd, code="ragged-row")
    return data


def _read_parquet(content: bytes, max_rows: int,
                  mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray]:
    import pyarrow as pa  # imported here: only Parquet (and large CSV) uploads need it
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(pa.BufferReader(content))
        if pf.metadata.num_rows > max_rows:
            raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
        table = pf.read(use_threads=False)  # see _read_csv_arrow
        names = table.column_names  # UnicodeDecodeError for a name that is not UTF-8
    except IngestError:
        raise
    except Exception as e:  # pyarrow raises a handful of types for corrupt files; all mean the same
        raise IngestError(f"not a readable Parquet file ({type(e).__name__}: {e})", code="unreadable-file") from None
    ours = _check_names(names, mapping)
    try:
        columns = {name: _from_arrow(name, table.column(i), "Parquet") for i, name in enumerate(ours)
                   if name is not None}
    except pa.ArrowException as e:
        raise IngestError(f"not a readable Parquet file ({e})", code="unreadable-file") from None
    return columns, np.arange(1, table.num_rows + 1, dtype=np.int64)


# NWB: where each of our columns is found (see docs/data-contract.md). Series are
# looked up in every processing module (a "behavior" one, usually), by their interface and name.
NWB_POSITION = "position"  # a SpatialSeries (x, y) in a Position; the only one if it has another name
NWB_HEADING = "heading"  # a SpatialSeries in a CompassDirection (the only one), or a TimeSeries
NWB_PAIRS = {"velocity": ("v", "w"), "joystick": ("action_v", "action_w")}  # n × 2 TimeSeries, or one per column
NWB_TRIAL_COLUMNS = ("target_x", "target_y", "condition", "rewarded", "subject", "session")


def _read_nwb(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray]:
    """Behaviour from an NWB file: positions, heading, velocities and joystick as series sharing
    one set of time stamps, cut into trials by the trials table (a sample belongs to the trial whose
    [start_time, stop_time] holds its time stamp; samples outside every trial are left out). Targets
    and the optional columns come from the trials table (under the lab's names through `mapping`);
    subject and session, where the table has none, from the file's subject_id and session_id. Data
    are multiplied by each series' `conversion` (and `offset` added); their units are the metadata's
    (length_unit, angle_unit), times are NWB's seconds. Rows are sample indices, 1-based."""
    try:
        import h5py
        from pynwb import NWBHDF5IO
    except ImportError:
        raise IngestError("NWB uploads need the optional extra: pip install 'irc-lab-service[nwb]'; or send CSV, "
                          "Parquet or JSON", code="unsupported-format") from None
    import warnings
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pynwb warns about cached namespaces and the like
            with h5py.File(io.BytesIO(content), "r") as h5, NWBHDF5IO(file=h5, mode="r", load_namespaces=True) as io_:
                return _nwb_columns(io_.read(), max_rows, mapping)
    except IngestError:
        raise
    except Exception as e:  # h5py, hdmf and pynwb raise many types for files they cannot read
        raise IngestError(f"not a readable NWB file ({type(e).__name__}: {e})"[:500], code="unreadable-file") from None


def _nwb_columns(nwb, max_rows: int, mapping: Mapping[str, str | None]) -> tuple[dict[str, Any], np.ndarray]:
    found: dict[tuple[str, str], Any] = {}  # (interface type, series name) → series
    for module in nwb.processing.values():
        for interface in module.data_interfaces.values():
            kind = type(interface).__name__
            inner = getattr(interface, "spatial_series", None) or getattr(interface, "time_series", None)
            if inner is None:
                found.setdefault(("TimeSeries", interface.name), interface)
            else:
                for name, series in inner.items():
                    found.setdefault((kind, name), series)

    def one(kinds: tuple[str, ...], name: str, alone_ok: bool = False):
        for kind in kinds:
            if (kind, name) in found:
                return found[(kind, name)]
            of_kind = [v for (k, _), v in found.items() if k == kind]
            if alone_ok and len(of_kind) == 1:
                return of_kind[0]
        return None

    def values(series, width: int) -> np.ndarray:
        if series.data.shape[0] > max_rows:
            raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
        data = np.asarray(series.data[:], dtype=np.float64) * float(series.conversion or 1.0)
        data = data + float(getattr(series, "offset", 0.0) or 0.0)
        if data.ndim == 1:
            data = data[:, None]
        if data.ndim != 2 or data.shape[1] < width:
            raise IngestError(f"the NWB series {series.name!r} has shape {data.shape}; expected {width} column(s)",
                              code="unreadable-file")
        return data

    position = one(("Position",), NWB_POSITION, alone_ok=True)
    if position is None:
        raise IngestError(f"the NWB file has no Position with a SpatialSeries ({NWB_POSITION!r}) for x and y",
                          column="x", code="missing-column")
    series = {"x": (position, 0), "y": (position, 1)}
    heading = one(("CompassDirection",), NWB_HEADING, alone_ok=True) or one(("BehavioralTimeSeries", "TimeSeries"), NWB_HEADING)
    if heading is None:
        raise IngestError(f"the NWB file has no heading: a CompassDirection SpatialSeries or a TimeSeries named "
                          f"{NWB_HEADING!r}", column="heading", code="missing-column")
    series["heading"] = (heading, 0)
    for pair, names in NWB_PAIRS.items():
        both = one(("BehavioralTimeSeries", "TimeSeries"), pair)
        for k, name in enumerate(names):
            alone = one(("BehavioralTimeSeries", "TimeSeries"), name)
            if both is None and alone is None:
                raise IngestError(f"the NWB file has no {name}: a BehavioralTimeSeries TimeSeries {pair!r} "
                                  f"({', '.join(names)}) or {name!r}", column=name, code="missing-column")
            series[name] = (both, k) if both is not None else (alone, 0)
    stamps = np.asarray(position.get_timestamps(), dtype=np.float64)
    out: dict[str, Any] = {}
    for name, (s, k) in series.items():
        if s is not position and not np.array_equal(np.asarray(s.get_timestamps(), dtype=np.float64), stamps):
            raise IngestError(f"the NWB series {s.name!r} has other time stamps than {position.name!r}; the "
                              "behavioural series must share one set of time stamps", column=name,
                              code="unreadable-file")
        data = values(s, k + 1)
        if data.shape[0] != len(stamps):
            raise IngestError(f"the NWB series {s.name!r} has {data.shape[0]} samples for {len(stamps)} time stamps",
                              column=name, code="ragged-row")
        out[name] = data[:, k]

    trials = nwb.trials
    if trials is None or len(trials) == 0:
        raise IngestError("the NWB file has no trials table (start_time, stop_time, target_x, target_y)",
                          column="trial", code="missing-column")
    start, stop = np.asarray(trials["start_time"][:], float), np.asarray(trials["stop_time"][:], float)
    ids = np.asarray(trials.id[:])
    absent = [theirs for theirs in mapping if theirs not in trials.colnames]
    if absent:
        raise IngestError(f"metadata.columns maps {', '.join(_short(n) for n in absent[:10])}, but the NWB trials "
                          f"table has no such column; its columns are {', '.join(map(_short, trials.colnames))}",
                          column=absent[0][:100], field="columns", code="missing-column")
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
        raise IngestError(f"the NWB trials table lacks the column(s) {', '.join(missing)} (map a column of yours to "
                          "them with metadata.columns)", column=missing[0], code="missing-column")
    order = np.argsort(start, kind="stable")
    index = np.searchsorted(start[order], stamps, side="right") - 1
    inside = index >= 0
    index = order[np.clip(index, 0, None)]
    inside &= stamps <= stop[index]
    if not inside.any():
        raise IngestError("no sample of the NWB file lies within a trial of its trials table", code="empty")
    index, kept = index[inside], np.flatnonzero(inside)
    columns: dict[str, Any] = {"trial": ids[index].astype(np.int64), "t": stamps[kept]}
    columns.update({name: out[name][kept] for name in ("x", "y", "heading", "v", "w", "action_v", "action_w")})
    for name, cells in table.items():
        columns[name] = cells[index]
    if "subject" not in columns and nwb.subject is not None and nwb.subject.subject_id:
        columns["subject"] = [str(nwb.subject.subject_id)] * len(kept)
    if "session" not in columns and nwb.session_id:
        columns["session"] = [str(nwb.session_id)] * len(kept)
    return columns, kept.astype(np.int64) + 1


def _from_arrow(name: str, col, source: str) -> Any:
    """An Arrow column as a NumPy array where its type is plain, else as Python values for the
    typed converters below (which name the offending row)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    kind = col.type
    if pa.types.is_dictionary(kind):
        col, kind = col.cast(kind.value_type), kind.value_type
    if pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_boolean(kind):
        # to_numpy would turn a null into NaN and hide it; the converters report it by row
        return col.to_pylist() if col.null_count else col.to_numpy(zero_copy_only=False)
    if pa.types.is_string(kind) or pa.types.is_large_string(kind):
        if name == "trial" and col.null_count == 0 and len(col):
            # The rule of _trial_ids, vectorised: integers when every id is one in plain decimal.
            trimmed = pc.utf8_trim_whitespace(col)
            if pc.all(pc.match_substring_regex(trimmed, f"^{_INT_TEXT.pattern}$")).as_py():
                return pc.cast(trimmed, pa.int64()).to_numpy()
        return col.to_pylist()
    if source == "CSV":  # e.g. a date Arrow recognised: refused as text, with its row
        return pc.cast(col, pa.string()).to_pylist()
    raise IngestError(f"has {source} type {kind}; expected numbers or text", column=name, code="not-a-number")


def _check_names(names: list[str], mapping: Mapping[str, str | None] | None = None) -> list[str | None]:
    """The file's column names checked, and returned under our names (None: dropped by the mapping)."""
    seen, duplicated = set(), []
    for name in names:
        if name in seen:
            duplicated.append(name)
        seen.add(name)
    if duplicated:
        raise IngestError(f"the column {_short(duplicated[0])} appears more than once", column=duplicated[0],
                          code="duplicate-column")
    mapping = mapping or {}
    absent = [theirs for theirs in mapping if theirs not in seen]
    if absent:
        listed = ", ".join(_short(n) for n in absent[:10]) + (f" and {len(absent) - 10} more" if len(absent) > 10 else "")
        raise IngestError(f"metadata.columns maps {listed}, but the file has no such column; its columns are "
                          f"{', '.join(_short(n) for n in names[:30])}{' …' if len(names) > 30 else ''}",
                          column=absent[0][:100], field="columns", code="missing-column")
    ours = [mapping.get(name, name) for name in names]
    for name, mapped in zip(names, ours):
        if mapped is not None and mapped != name and mapped in seen and mapping.get(mapped, mapped) == mapped:
            raise IngestError(f"metadata.columns maps {_short(name)} to {mapped}, and the file has a column "
                              f"{mapped} too; drop one of them (map it to null)", column=name[:100], field="columns",
                              code="duplicate-column")
    kept = [n for n in ours if n is not None]
    seen = set(kept)
    unknown = [theirs for theirs, n in zip(names, ours) if n is not None and n not in KNOWN]
    if unknown:
        hints = [f"{_short(n)} (did you mean {n.strip().lower()}?)" if n.strip().lower() in KNOWN else _short(n)
                 for n in unknown[:10]]
        more = f" and {len(unknown) - 10} more" if len(unknown) > 10 else ""
        raise IngestError(f"unknown column(s) {', '.join(hints)}{more}; known: {', '.join(KNOWN)}; map a column "
                          'of yours to one of ours with metadata.columns ({"their_name": "x"}), or drop it '
                          '({"their_name": null})', column=unknown[0][:100], code="unknown-column")
    missing = [c for c in REQUIRED if c not in seen]
    if missing:
        raise IngestError(f"missing required column(s) {', '.join(missing)}", column=missing[0],
                          code="missing-column")
    return ours


def _short(text: str, limit: int = 40) -> str:
    return repr(text if len(text) <= limit else text[:limit] + "…")


def _shown(value: Any) -> str:
    """A cell for a message: text quoted, JSON values as JSON (true, [1, 2]), all kept short."""
    if isinstance(value, str):
        return _short(value)
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:40] + "…"


# -- typing of raw columns (shared by the readers and prepare) ----------------------------------

def _typed(raw: Mapping[str, Any], rows: np.ndarray) -> dict[str, np.ndarray]:
    out = {}
    for name, values in raw.items():
        if name == "trial":
            out[name] = _trial_ids(values, rows)
        elif name in NUMERIC:
            out[name] = _floats(values, name, rows)
        elif name == "rewarded":
            out[name] = _bools(values, rows)
        else:
            out[name] = _texts(values, name, rows)
    return out


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _floats(values: Any, column: str, rows: np.ndarray) -> np.ndarray:
    if isinstance(values, np.ndarray) and values.dtype.kind in "iuf":
        return values.astype(np.float64)
    values = values.tolist() if isinstance(values, np.ndarray) else list(values)
    kinds = set(map(type, values))
    if kinds <= {int, float} or kinds == {str}:
        try:
            return np.array(values, dtype=np.float64)
        except (ValueError, OverflowError):
            pass  # locate the bad cell below
    # The slow way, cell by cell: mixed types (JSON) or a bad cell to name.
    out = np.empty(len(values), dtype=np.float64)
    for i, v in enumerate(values):
        number = _one_float(v)
        if number is None:
            what = ("empty cell; a number is required" if v is None or (isinstance(v, str) and not v.strip())
                    else f"{_shown(v)} is not a number")
            raise IngestError(what, row=rows[i], column=column, code="not-a-number")
        out[i] = number
    return out


def _one_float(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        return None
    try:
        return float(v)
    except (ValueError, OverflowError):
        return None


_INT_TEXT = re.compile(r"-?(0|[1-9][0-9]{0,17})")


def _trial_ids(values: Any, rows: np.ndarray) -> np.ndarray:
    """Trial ids as int64 when every id is an integer (or its plain decimal text), else as str.

    The rule is applied to the column as a whole, so "7" from a CSV and 7 from JSON are the same
    trial, while ids like "007" or "a7" keep their text."""
    if isinstance(values, np.ndarray) and values.dtype.kind in "iu":
        return values.astype(np.int64)
    values = values.tolist() if isinstance(values, np.ndarray) else list(values)
    kinds = set(map(type, values))
    if kinds <= {int}:
        try:
            return np.array(values, dtype=np.int64)
        except OverflowError:
            pass
    texts = []
    for i, v in enumerate(values):
        if isinstance(v, str) and v.strip():
            texts.append(v.strip())
        elif isinstance(v, float) and math.isfinite(v) and v == int(v):
            texts.append(str(int(v)))
        elif _is_number(v) and isinstance(v, int):
            texts.append(str(v))
        else:
            what = "empty trial id" if v is None or isinstance(v, str) else f"{_shown(v)} is not a trial id"
            raise IngestError(f"{what}; trial ids are integers or text", row=rows[i], column="trial",
                              code="invalid-value")
    if all(_INT_TEXT.fullmatch(t) for t in set(texts)):
        return np.array(texts, dtype=np.int64)
    return np.array(texts, dtype=object)  # object, not a fixed-width str array: one long id won't blow it up


_BOOL_TEXT = {"1": True, "0": False, "true": True, "false": False, "1.0": True, "0.0": False}


def _bools(values: Any, rows: np.ndarray) -> np.ndarray:
    if isinstance(values, np.ndarray) and values.dtype.kind == "b":
        return values.astype(bool)
    values = values.tolist() if isinstance(values, np.ndarray) else list(values)

    def parse(v):
        if isinstance(v, bool):
            return v
        if _is_number(v) and v in (0, 1):
            return bool(v)
        if isinstance(v, str):
            return _BOOL_TEXT.get(v.strip().lower())
        return None

    try:  # parse the few distinct values once rather than every cell
        meaning = {v: parse(v) for v in set(values)}
        out = [meaning[v] for v in values]
    except TypeError:  # an unhashable (nested) value: cell by cell
        out = [parse(v) for v in values]
    bad = next((i for i, b in enumerate(out) if b is None), None)
    if bad is not None:
        v = values[bad]
        shown = "empty cell" if v is None or (isinstance(v, str) and not v.strip()) else _short(str(v))
        raise IngestError(f"{shown} is not a boolean; use true/false or 1/0", row=rows[bad], column="rewarded",
                          code="invalid-value")
    return np.array(out, dtype=bool)


def _texts(values: Any, column: str, rows: np.ndarray) -> np.ndarray:
    values = values.tolist() if isinstance(values, np.ndarray) else list(values)
    out = []
    for i, v in enumerate(values):
        if v is None:
            out.append("")
        elif isinstance(v, str):
            out.append(v.strip())
        elif isinstance(v, bool) or _is_number(v):
            out.append(str(v))
        else:
            raise IngestError(f"a nested value ({type(v).__name__}) where text is expected", row=rows[i],
                              column=column, code="invalid-value")
    bad = next((s for s in set(out) if _CONTROL.search(s) or "\n" in s), None)
    if bad is not None:
        i = out.index(bad)
        raise IngestError("text contains control characters", row=rows[i], column=column, code="invalid-value")
    return np.array(out, dtype=object)


# -- preparing ---------------------------------------------------------------------------------

@dataclass
class PreparedDataset:
    columns: dict[str, np.ndarray]  # kept trials, SI units, lab frame, ordered by trial then t
    trials: Trials  # the same, padded in the firefly frame (float32)
    dt: float  # s, the ensemble's Δt (the data matched it)
    world: dict[str, float]  # the world φ the data was checked against (SI)
    summary: dict[str, Any]
    resample: str = "none"  # DatasetMetadata.resample: the method the trials were resampled by
    filters: dict[str, Any] = field(default_factory=dict)  # TrialFilters.declared(): the filters applied
    _canonical: bytes | None = field(default=None, repr=False, compare=False)


def prepare(columns: Mapping[str, np.ndarray], metadata: DatasetMetadata, spec: TaskSpec) -> PreparedDataset:
    """Validate an upload against the data contract and the ensemble's task; convert to SI."""
    raw, rows = _normalise(columns, metadata)
    _check_finite(raw, rows)
    col = _to_si(raw, metadata)
    _check_magnitudes(col, rows, metadata)
    # Group rows by trial, keeping file order inside a trial (a stable sort): time must increase in
    # the order the lab wrote the rows. Trials come out sorted by id, as models.data.trials orders them.
    ids, codes, counts = np.unique(col["trial"], return_inverse=True, return_counts=True)
    order = np.argsort(codes, kind="stable")
    col = {k: v[order] for k, v in col.items()}
    rows, codes = rows[order], codes[order]
    same = codes[1:] == codes[:-1]  # step k (row k → k+1) lies within one trial
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))

    ctx = _Context(col, rows, same, metadata)
    _check_trial_identity(ctx)
    resampling = metadata.resample != "none"
    dt = _check_resample_time(ctx, spec) if resampling else _check_time(ctx, spec)
    _check_actions(ctx)
    world = _resolve_world(spec, metadata, dt)
    _check_targets(ctx)
    if resampling:
        # Kinematics are checked by the resampling itself (velocities and the re-integrated path).
        col, counts, check = _resample(ctx, world, starts, counts)
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        codes = np.repeat(np.arange(len(counts)), counts)
    else:
        _check_kinematics(ctx, world)
        col["heading"] = _unwrap_heading(col, same, starts, counts, world.dt)

    filters = metadata.filters or TrialFilters()
    keep_trial, excluded = _exclusions(col, counts, starts, spec, filters)
    # A resampled trial that fails its checks is an error if it is kept: the checks are about the
    # trials fitted (a trial past the step limit drifts further, and is not used anyway).
    resampled = check.report(keep_trial, metadata) if resampling else {"method": "none"}
    if not keep_trial.any():
        reasons = ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in excluded.items() if v)
        structural = excluded["too_short"] + excluded["too_long"]
        why = ([f"trials need 2 to {spec.max_steps + 1} rows"] if structural else []) + \
            (["loosen the filters"] if sum(excluded.values()) > structural else [])
        raise IngestError(f"all {len(ids)} trials were excluded ({reasons}); {'; '.join(why)}", code="empty")
    keep = keep_trial[codes]
    out = {k: (_round_significant(v[keep]) if k in NUMERIC else v[keep])
           for k, v in col.items()}
    out = {k: out[k] for k in KNOWN if k in out}  # a fixed column order
    trials = from_columns(out, dtype=torch.float32)
    world_dict = dataclasses.asdict(world)
    summary = _summary(out, trials, ids, len(rows), excluded, world_dict, metadata)
    summary["resampling"] = resampled
    summary["filters"] = filters.declared()
    return PreparedDataset(out, trials, world.dt, world_dict, summary, resample=metadata.resample,
                           filters=filters.declared())


def _normalise(columns: Mapping[str, np.ndarray], md: DatasetMetadata) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Typed columns and user row numbers, whether they come from read_table (under our names
    already: pass it the mapping) or elsewhere (renamed here by the metadata's mapping)."""
    if md.columns and not isinstance(columns, Table):
        ours = _check_names(list(columns), md.columns)
        columns = {name: values for name, values in zip(ours, columns.values()) if name is not None}
    _check_names(list(columns))
    lengths = {k: len(v) for k, v in columns.items()}
    n = lengths["trial"]
    odd = next((k for k, m in lengths.items() if m != n), None)
    if odd is not None:
        raise IngestError(f"{lengths[odd]} values where column trial has {n}", column=odd, code="ragged-row")
    if n == 0:
        raise IngestError("the table has no data rows", code="empty")
    if isinstance(columns, Table):  # typed by read_table already
        return dict(columns), np.asarray(columns.row_numbers, dtype=np.int64)
    rows = np.arange(1, n + 1, dtype=np.int64)
    return _typed(columns, rows), rows


def _check_finite(col: Mapping[str, np.ndarray], rows: np.ndarray) -> None:
    hits = []
    for c in NUMERIC:
        bad = np.flatnonzero(~np.isfinite(col[c]))
        if bad.size:
            hits.append((rows[bad[0]], c, bad[0]))
    if hits:
        row, c, i = min(hits, key=lambda h: (h[0], NUMERIC.index(h[1])))
        raise IngestError(f"{col[c][i]} is not a finite number", row=row, column=c, code="not-finite")


def _check_magnitudes(col: Mapping[str, np.ndarray], rows: np.ndarray, md: DatasetMetadata) -> None:
    hits = []
    for c, limit in MAX_ABS.items():
        bad = np.flatnonzero(np.abs(col[c]) > limit)
        if bad.size:
            hits.append((rows[bad[0]], NUMERIC.index(c), c, bad[0]))
    if hits:
        row, _, c, i = min(hits)
        factor, unit = _unit(c, md)
        raise IngestError(f"{col[c][i] * factor:.6g} {unit} is beyond ±{MAX_ABS[c] * factor:g} {unit}, larger than "
                          "any rig; check the units", row=row, column=c, code="out-of-range")


def _to_si(col: Mapping[str, np.ndarray], md: DatasetMetadata) -> dict[str, np.ndarray]:
    out = dict(col)
    for c in LENGTH_COLUMNS:
        out[c] = col[c] / PER_METRE[md.length_unit]
    for c in ANGLE_COLUMNS:
        out[c] = col[c] * RADIANS_PER[md.angle_unit] if md.angle_unit != "rad" else col[c]
    out["t"] = col["t"] / PER_SECOND[md.time_unit]
    return out


def _unit(column: str, md: DatasetMetadata) -> tuple[float, str]:
    """The factor from SI to the user's unit, and its name, for messages in the user's own units."""
    length, angle, time = PER_METRE[md.length_unit], 1.0 / RADIANS_PER[md.angle_unit], PER_SECOND[md.time_unit]
    return {"x": (length, md.length_unit), "y": (length, md.length_unit),
            "target_x": (length, md.length_unit), "target_y": (length, md.length_unit),
            "v": (length, f"{md.length_unit}/s"), "heading": (angle, md.angle_unit),
            "w": (angle, f"{md.angle_unit}/s"), "t": (time, md.time_unit)}.get(column, (1.0, ""))


@dataclass
class _Context:
    col: dict[str, np.ndarray]  # SI, grouped by trial
    rows: np.ndarray  # user row numbers, same order
    same: np.ndarray  # (n-1,) step within a trial
    md: DatasetMetadata

    def show(self, value: float, column: str, exact: bool = False) -> str:
        """`value` (SI) in the user's unit, to 6 digits; `exact`: every digit (repr)."""
        factor, unit = _unit(column, self.md)
        shown = repr(float(value * factor)) if exact else f"{value * factor:.6g}"
        return f"{shown} {unit}".strip()

    def first_step(self, bad: np.ndarray) -> int | None:
        """Index (into the grouped rows) of the earliest file row where step mask `bad` holds."""
        return self.first_row(np.concatenate(([False], bad)))

    def first_row(self, bad: np.ndarray) -> int | None:
        idx = np.flatnonzero(bad)
        return None if idx.size == 0 else int(idx[np.argmin(self.rows[idx])])

    def trial(self, i: int):
        return self.col["trial"][i].item()


def _earliest(ctx: _Context, checks: list[tuple[str, np.ndarray]]) -> tuple[str, int] | None:
    """Of several (column, row mask) checks, the earliest offending row in the file (ties: list order)."""
    hits = [(ctx.rows[i], k, column, i) for k, (column, bad) in enumerate(checks)
            if (i := ctx.first_row(bad)) is not None]
    if not hits:
        return None
    _, _, column, i = min(hits)
    return column, i


def _check_monotone(ctx: _Context) -> None:
    """Time strictly increases within each trial."""
    t, same = ctx.col["t"], ctx.same
    steps = np.diff(t)
    i = ctx.first_step(same & (steps <= 0))
    if i is not None:
        if steps[i - 1] == 0:
            what = f"time {ctx.show(t[i], 't')} repeats the previous row of trial {ctx.trial(i)}"
        else:
            # Apart by less than 6 digits show (0.3 after 0.1 + 0.2): show them all.
            exact = ctx.show(t[i], "t") == ctx.show(t[i - 1], "t")
            what = (f"time {ctx.show(t[i], 't', exact)} is before the previous row's "
                    f"{ctx.show(t[i - 1], 't', exact)} in trial {ctx.trial(i)}; time must increase within a trial")
        raise IngestError(what, row=ctx.rows[i], column="t", code="non-monotone-time")


def _check_time(ctx: _Context, spec: TaskSpec) -> float:
    """Strictly increasing time at one Δt that is the ensemble's; returns the ensemble's Δt."""
    _check_monotone(ctx)
    t, same = ctx.col["t"], ctx.same
    steps = np.diff(t)
    within = steps[same]
    if ctx.md.dt is not None:
        dt, source = float(ctx.md.dt), "declared"
    elif within.size:
        dt, source = float(np.median(within)), "inferred from the t column"
    else:
        raise IngestError("no trial has two or more rows, so no trial can be used", code="empty")
    i = ctx.first_step(same & (np.abs(steps - dt) > DT_STEP_REL_TOL * dt))
    if i is not None:
        raise IngestError(f"the time step from the previous row is {ctx.show(steps[i - 1], 't')}, not "
                          f"Δt = {ctx.show(dt, 't')} ({source}) within 1 %; for trials sampled irregularly, "
                          f'declare "resample": "hold" (or "linear") in the metadata', row=ctx.rows[i], column="t",
                          code="dt-mismatch")
    expected = spec.world.dt
    if abs(dt - expected) > DT_ENSEMBLE_REL_TOL * expected:
        hint = "" if ctx.md.dt is not None else "; if the time stamps jitter, declare dt in the metadata"
        raise IngestError(f"Δt = {dt:.6g} s ({source}) differs from the ensemble's Δt = {expected:g} s; declare "
                          f'"resample": "hold" (or "linear") in the metadata to resample each trial to the '
                          f"ensemble's step{hint}", field="dt", code="dt-mismatch")
    return float(expected)


def _check_resample_time(ctx: _Context, spec: TaskSpec) -> float:
    """Resampling: time increases within each trial, at any steps; a declared Δt is the target's."""
    _check_monotone(ctx)
    expected = spec.world.dt
    if ctx.md.dt is not None and abs(ctx.md.dt - expected) > DT_ENSEMBLE_REL_TOL * expected:
        raise IngestError(f"resampling is to the ensemble's Δt = {expected:g} s, but dt = {ctx.md.dt:.6g} s was "
                          "declared; leave dt out (each trial's own time stamps are used)", field="dt",
                          code="dt-mismatch")
    return float(expected)


def _check_trial_identity(ctx: _Context) -> None:
    """subject and session are the same on every row of a trial: a trial id used again under another
    subject or session would otherwise merge two trials into one."""
    hit = _earliest(ctx, [(c, np.concatenate(([False], ctx.same & (ctx.col[c][1:] != ctx.col[c][:-1]))))
                          for c in ("subject", "session") if c in ctx.col])
    if hit:
        c, i = hit
        raise IngestError(f"trial {ctx.trial(i)} has rows of {c} {_short(ctx.col[c][i - 1])} and {_short(ctx.col[c][i])}; "
                          "trial ids must be unique in a dataset (number the trials of each subject and session "
                          "apart, e.g. m2-17)", row=ctx.rows[i], column=c, code="trial-id-reused")


def _check_actions(ctx: _Context) -> None:
    hit = _earliest(ctx, [(c, np.abs(ctx.col[c]) > 1.0 + ACTION_TOL) for c in ACTION_COLUMNS])
    if hit:
        c, i = hit
        raise IngestError(f"{ctx.col[c][i]:.6g} is outside [-1, 1]", row=ctx.rows[i], column=c,
                          code="action-out-of-range")
    for c in ACTION_COLUMNS:  # values within the tolerance are rounding: bring them inside
        ctx.col[c] = np.clip(ctx.col[c], -1.0, 1.0)


def _resolve_world(spec: TaskSpec, md: DatasetMetadata, dt: float) -> World:
    overrides = {k: v for k, v in (md.world or {}).items() if k != "dt"}
    try:
        world = parse_world(spec.world, overrides)
    except ValueError as e:
        raise IngestError(str(e), field="world", code="bad-metadata") from None
    return dataclasses.replace(world, dt=dt)


def _check_targets(ctx: _Context) -> None:
    checks = []
    for c in ("target_x", "target_y"):
        moved = ctx.same & (np.abs(np.diff(ctx.col[c])) > TARGET_ABS_TOL)
        checks.append((c, np.concatenate(([False], moved))))
    hit = _earliest(ctx, checks)
    if hit:
        c, i = hit
        raise IngestError(f"the target moved within trial {ctx.trial(i)}: {ctx.show(ctx.col[c][i - 1], c)} on "
                          f"the previous row, {ctx.show(ctx.col[c][i], c)} here; it must stay put in a trial",
                          row=ctx.rows[i], column=c, code="target-moved")


def _wrap(angle: np.ndarray) -> np.ndarray:
    return angle - 2 * np.pi * np.round(angle / (2 * np.pi))


def _check_kinematics(ctx: _Context, world: World) -> None:
    """Each step obeys the world's dynamics (docs/science/task.md), checked step by step (no accumulation):
    v' = G_v a_v (+ noise), w' = G_w a_w (+ noise), h' = h + w' Δt, p' = p + v' (cos h', sin h') Δt.
    Headings may be wrapped (±2π jumps are accepted)."""
    c, same, dt = ctx.col, ctx.same, world.dt
    v1, w1, h0, h1 = c["v"][1:], c["w"][1:], c["heading"][:-1], c["heading"][1:]
    expected = {
        "v": world.gain_v * c["action_v"][:-1],
        "w": world.gain_w * c["action_w"][:-1],
        "heading": h0 + w1 * dt,
        "x": c["x"][:-1] + v1 * np.cos(h1) * dt,
        "y": c["y"][:-1] + v1 * np.sin(h1) * dt,
    }
    noise = {"v": world.proc_noise_v, "w": world.proc_noise_w}
    checks, tolerance = [], {}
    for name, exp in expected.items():
        found = c[name][1:]
        if name in noise:
            tol = VELOCITY_ABS_TOL + VELOCITY_REL_TOL * np.abs(exp) + NOISE_SIGMAS * noise[name]
            error = found - exp
        else:
            step = np.abs(w1 * dt) if name == "heading" else np.abs(v1 * dt)
            scale = np.maximum(np.abs(found), np.abs(c[name][:-1]))
            tol = INTEGRATION_ABS_TOL + INTEGRATION_REL_TOL * step + MAGNITUDE_REL_TOL * scale
            error = _wrap(found - exp) if name == "heading" else found - exp
        tolerance[name] = tol
        checks.append((name, np.concatenate(([False], same & (np.abs(error) > tol)))))
    hit = _earliest(ctx, checks)
    if hit is None:
        return
    name, i = hit
    found, exp, tol = c[name][i], expected[name][i - 1], tolerance[name][i - 1]
    if name == "heading":
        exp = found - _wrap(np.array(found - exp))  # the expected value on the lab's own wrapping
    why = {
        "v": f"world gain_v {world.gain_v:g} m/s × action_v {c['action_v'][i - 1]:.6g} on the previous row",
        "w": f"world gain_w {world.gain_w:g} rad/s × action_w {c['action_w'][i - 1]:.6g} on the previous row",
        "heading": "previous heading + w × Δt",
        "x": "previous x + v·cos(heading)·Δt",
        "y": "previous y + v·sin(heading)·Δt",
    }[name]
    raise IngestError(f"expected {ctx.show(float(exp), name)} (= {why}), found {ctx.show(float(found), name)}; "
                      f"tolerance {ctx.show(float(tol), name)}; check the declared world and units",
                      row=ctx.rows[i], column=name, code="kinematics-mismatch")


def _unwrap_heading(col: Mapping[str, np.ndarray], same: np.ndarray, starts: np.ndarray, counts: np.ndarray,
                    dt: float) -> np.ndarray:
    """Undo ±2π wrapping so that h' = h + w' Δt holds literally; unchanged (bit for bit) if unwrapped."""
    h, w = col["heading"], col["w"]
    turns = np.where(same, np.round((np.diff(h) - w[1:] * dt) / (2 * np.pi)), 0.0)
    if not turns.any():
        return h
    cumulative = np.concatenate(([0.0], np.cumsum(turns)))
    cumulative -= np.repeat(cumulative[starts], counts)  # restart the count at each trial
    return h - 2 * np.pi * cumulative


def _resample(ctx: _Context, world: World, starts: np.ndarray,
              counts: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, Any]]:
    """Each trial resampled from its own time stamps to the world's Δt (the ensemble's), docs/science/task.md.

    New sample times t0, t0 + Δt, t0 + 2Δt, … within the trial's span [t0, t_last]. Each recorded
    signal is read as a function of time: with "hold", a joystick sample holds until the next sample
    (a rig's control loop applies a command for one frame) and a velocity sample holds over the
    frame that ends at it (v_{j+1} = G_v a_j); with "linear", both are straight lines between
    samples. Then, on each new step [t_k, t_k + Δt):

    - action a_k = the mean of the joystick over the step, not the joystick held at t_k. The mean is
      what makes the world's v_{k+1} = G_v a_k hold: G_v times the mean joystick is the mean speed
      over the step, so v_{k+1} Δt is the distance the animal actually covered in it (for a rig
      obeying the world at its own frame rate, exactly). A sample held at t_k would ignore every
      other frame of the step: a joystick moving within a step would put the re-integrated path off
      the recorded one by the difference, and the velocity check below would fail on good data.
    - velocities v_{k+1} = G_v a_k, w_{k+1} = G_w a_k (the world's dynamics; with declared world
      process noise, the recorded mean velocity over the step instead, so the noise the world added
      is kept), checked against the recorded velocities averaged over the same step, within the
      velocity tolerance of the plain check plus the gain times the joystick's largest change
      between two samples in the step or a step next to it (a one-frame difference in how a rig
      stamps its velocities, or a step straddling a jump of the joystick;
      with "linear", the first step also allows for the ramp from the velocity before the first
      action, weighted by the share of the step that first frame takes);
    - heading and position re-integrated by the world, h' = h + w'Δt, p' = p + v'(cos h', sin h')Δt,
      from the trial's first recorded state, and compared with the recorded path interpolated
      linearly at the new times: more than `position_tolerance` (m) anywhere is an error naming the
      trial and its worst deviation, if the trial is kept (a trial excluded anyway, e.g. past the
      step limit where the path drifts further, is not held against the upload);
    - the last row keeps the trial's last recorded action (the stop); text columns are held from the
      sample at or before each new time; `rewarded` is true on a new row if any sample of its step is.

    Returns the new columns (grouped by trial, SI), the new row counts, and the checks' results."""
    c, md, dt = ctx.col, ctx.md, world.dt
    linear = md.resample == "linear"
    gains = {"v": world.gain_v, "w": world.gain_w}
    noise = {"v": world.proc_noise_v, "w": world.proc_noise_w}
    numeric = {k: [] for k in NUMERIC}
    take, rewarded = [], []
    check = _Resampled(len(counts), dt)
    for i, (s, n) in enumerate(zip(starts.tolist(), counts.tolist())):
        sl = slice(s, s + n)
        t = c["t"][sl]
        K = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) if n > 1 else 0
        if n > 1:
            check.rate[i] = 1.0 / float(np.median(np.diff(t)))
        if K == 0:  # shorter than one step: one row, counted as too short
            for k in NUMERIC:
                numeric[k].append(c[k][s:s + 1])
            take.append(np.array([s]))
            if "rewarded" in c:
                rewarded.append(np.array([bool(c["rewarded"][sl].any())]))
            continue
        tau = t[0] + dt * np.arange(K + 1)
        mean = {}
        for comp in ("v", "w"):
            action, recorded = c[f"action_{comp}"][sl], c[comp][sl]
            a = np.diff(_integral(t, action if linear else action[:-1], tau, linear)) / dt
            measured = np.diff(_integral(t, recorded if linear else recorded[1:], tau, linear)) / dt
            model = gains[comp] * a
            # The joystick's largest change between two samples within the step or a step next to it.
            change = np.zeros(K)
            np.maximum.at(change, np.clip(np.floor((t[:-1] - t[0]) / dt + 1e-9).astype(np.int64), 0, K - 1),
                          np.abs(np.diff(action)))
            change = np.maximum(change, np.maximum(np.concatenate(([0.0], change[:-1])),
                                                   np.concatenate((change[1:], [0.0]))))
            tol = (VELOCITY_ABS_TOL + VELOCITY_REL_TOL * np.abs(model) + NOISE_SIGMAS * noise[comp]
                   + gains[comp] * change)
            if linear:  # the first recorded velocity is the state before the first action: its frame
                tol[0] += abs(recorded[1] - recorded[0]) * min(1.0, (t[1] - t[0]) / dt)  # may ramp to it
            error = np.abs(measured - model)
            k = int(np.argmax(error - tol))
            check.deviation[comp][i] = float(error.max())
            if error[k] > tol[k]:
                j = s + min(int(np.searchsorted(t, tau[k + 1], side="left")), n - 1)
                why = (f"the world's gain_{comp} {gains[comp]:g} {'m/s' if comp == 'v' else 'rad/s'} × the mean "
                       f"action_{comp} {a[k]:.4g} over the step from t = {ctx.show(tau[k], 't')} gives "
                       f"{ctx.show(model[k], comp)}, but the recorded {comp} averages {ctx.show(measured[k], comp)} "
                       f"over it; tolerance {ctx.show(tol[k], comp)}")
                check.failures.append((i, ctx.rows[s], ctx.rows[j], comp, f"resampling trial {ctx.trial(s)}: {why}; "
                                       "check the declared world and units"))
            mean[comp] = (a, model if noise[comp] == 0 else measured)
        v = np.concatenate(([c["v"][s]], mean["v"][1]))
        w = np.concatenate(([c["w"][s]], mean["w"][1]))
        # The recorded heading unwrapped (±2π jumps undone), so that it interpolates.
        h_rec = c["heading"][sl]
        turns = np.round((np.diff(h_rec) - c["w"][sl][1:] * np.diff(t)) / (2 * np.pi))
        h_rec = h_rec - 2 * np.pi * np.concatenate(([0.0], np.cumsum(turns)))
        heading = h_rec[0] + dt * np.concatenate(([0.0], np.cumsum(w[1:])))
        x = c["x"][s] + dt * np.concatenate(([0.0], np.cumsum(v[1:] * np.cos(heading[1:]))))
        y = c["y"][s] + dt * np.concatenate(([0.0], np.cumsum(v[1:] * np.sin(heading[1:]))))
        dx, dy = x - np.interp(tau, t, c["x"][sl]), y - np.interp(tau, t, c["y"][sl])
        deviation = np.hypot(dx, dy)
        k = int(np.argmax(deviation))
        check.deviation["position"][i] = float(deviation[k])
        check.deviation["heading"][i] = float(np.abs(heading - np.interp(tau, t, h_rec)).max())
        if deviation[k] > md.position_tolerance:
            j = s + min(int(np.searchsorted(t, tau[k], side="left")), n - 1)
            check.failures.append((i, ctx.rows[s], ctx.rows[j], "x" if abs(dx[k]) >= abs(dy[k]) else "y",
                             f"resampled trial {ctx.trial(s)} leaves its recorded path by up to {deviation[k]:.3g} m "
                             f"(at t = {ctx.show(tau[k], 't')}): its positions, re-integrated by the world "
                             f"(Δt = {dt:g} s, gain_v {world.gain_v:g} m/s, gain_w {world.gain_w:g} rad/s) from "
                             f"its first row, must stay within position_tolerance = {md.position_tolerance:g} m of "
                             "the recorded ones; check the declared world and units, or declare a larger "
                             "position_tolerance"))
        numeric["t"].append(tau)
        for name, values in (("x", x), ("y", y), ("heading", heading), ("v", v), ("w", w)):
            numeric[name].append(values)
        for comp in ("v", "w"):
            numeric[f"action_{comp}"].append(np.concatenate((mean[comp][0], c[f"action_{comp}"][s + n - 1:s + n])))
        for name in ("target_x", "target_y"):
            numeric[name].append(np.full(K + 1, c[name][s]))
        held = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, n - 1)
        held[-1] = n - 1
        take.append(s + held)
        if "rewarded" in c:
            step = np.clip(np.floor((t - t[0]) / dt + 1e-9).astype(np.int64), 0, K)
            flags = np.zeros(K + 1, dtype=bool)
            np.logical_or.at(flags, step, c["rewarded"][sl])
            rewarded.append(flags)
    index = np.concatenate(take)
    out = {k: np.concatenate(v) for k, v in numeric.items()}
    for k, v in c.items():
        if k not in out:
            out[k] = np.concatenate(rewarded) if k == "rewarded" else v[index]
    out = {k: out[k] for k in c}  # the upload's column order
    new_counts = np.array([len(i) for i in take], dtype=np.int64)
    return out, new_counts, check


class _Resampled:
    """What the resampling found, per trial: its source rate, its largest deviations, and the
    checks it failed (trial index, first row, row, column, message)."""

    def __init__(self, n: int, dt: float):
        self.dt = dt
        self.rate = np.full(n, np.nan)
        self.deviation = {name: np.zeros(n) for name in ("position", "heading", "v", "w")}
        self.failures: list[tuple[int, int, int, str, str]] = []

    def report(self, keep: np.ndarray, md: DatasetMetadata) -> dict[str, Any]:
        """The summary's record over the trials kept; the earliest failure of a kept trial is raised."""
        failed = [f for f in self.failures if keep[f[0]]]
        if failed:
            _, _, row, column, message = min(failed, key=lambda f: (f[1], f[2]))
            raise IngestError(message, row=row, column=column, code="resample-mismatch")
        rates = self.rate[keep & np.isfinite(self.rate)]
        worst = {name: float(d[keep].max()) for name, d in self.deviation.items()}
        return {"method": md.resample, "target_dt": self.dt,
                "source_rate_hz": ({"min": float(rates.min()), "median": float(np.median(rates)),
                                    "max": float(rates.max())} if rates.size else None),
                "position_tolerance_m": md.position_tolerance,
                "max_position_deviation_m": worst["position"], "max_heading_deviation_rad": worst["heading"],
                "max_velocity_deviation": {"v": worst["v"], "w": worst["w"]}}


def _integral(t: np.ndarray, y: np.ndarray, tau: np.ndarray, linear: bool) -> np.ndarray:
    """∫ from t[0] to each tau of the signal y(t) sampled at t: with `linear`, y (one value per
    sample) is a straight line between samples; else y (one value per interval t[j]..t[j+1]) is
    constant on each interval. tau within [t[0], t[-1]]."""
    step = np.diff(t)
    area = (y[:-1] + y[1:]) / 2 * step if linear else y * step
    cumulative = np.concatenate(([0.0], np.cumsum(area)))
    j = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, len(t) - 2)
    into = tau - t[j]
    if linear:
        slope = (y[j + 1] - y[j]) / step[j]
        return cumulative[j] + y[j] * into + 0.5 * slope * into * into
    return cumulative[j] + y[j] * into


def _exclusions(col: Mapping[str, np.ndarray], counts: np.ndarray, starts: np.ndarray, spec: TaskSpec,
                filters: TrialFilters) -> tuple[np.ndarray, dict[str, int]]:
    """Which trials are kept, and how many each test excluded. Every test is a property of the
    trial (as resampled, when it was); a trial failing several is counted under the first of
    FILTER_ORDER, so the counts add up to the trials excluded. Every test is counted (0 if unused)."""
    first, last = starts, starts + counts - 1
    fails = {"too_short": counts < 2, "too_long": counts > spec.max_steps + 1}
    if filters.duration_s is not None:
        lo, hi = filters.duration_s
        duration = col["t"][last] - col["t"][first]
        fails["duration"] = (duration < lo - 1e-9) | (duration > hi + 1e-9)
    if filters.min_target_distance is not None:
        distance = np.hypot(col["target_x"][first] - col["x"][first], col["target_y"][first] - col["y"][first])
        fails["min_target_distance"] = distance < filters.min_target_distance - 1e-12
    for name, column in (("rewarded_only", "rewarded"), ("conditions", "condition")):
        if getattr(filters, name) and column not in col:
            raise IngestError(f"the filter {name} needs a {column} column, which the upload lacks",
                              column=column, field=f"filters.{name}", code="missing-column")
    if filters.rewarded_only:
        fails["rewarded_only"] = ~np.logical_or.reduceat(col["rewarded"], starts)
    if filters.conditions is not None:
        wanted = set(filters.conditions)
        fails["conditions"] = np.array([c not in wanted for c in col["condition"][first].tolist()], dtype=bool)
    if filters.last_fraction_of_session is not None:
        fails["last_fraction_of_session"] = _before_last_fraction(col, first, filters.last_fraction_of_session)
    removed = np.zeros(len(counts), dtype=bool)
    excluded = {}
    for name in FILTER_ORDER:
        fail = fails.get(name)
        excluded[name] = 0 if fail is None else int((fail & ~removed).sum())
        if fail is not None:
            removed |= fail
    return ~removed, excluded


def _before_last_fraction(col: Mapping[str, np.ndarray], first: np.ndarray, fraction: float) -> np.ndarray:
    """Per trial: not among the last ⌈fraction·n⌉ of the n trials of its session. A session is a
    (subject, session) pair (the whole upload where neither column exists); its trials in order of
    their first time stamp, then of their id."""
    n = len(first)
    code = np.zeros(n, dtype=np.int64)
    for name in ("subject", "session"):
        if name in col:
            _, inverse = np.unique(col[name][first], return_inverse=True)
            code = code * (int(inverse.max()) + 1) + inverse.reshape(-1)
    order = np.lexsort((np.arange(n), col["t"][first], code))
    sorted_code = code[order]
    group_start = np.flatnonzero(np.concatenate(([True], sorted_code[1:] != sorted_code[:-1])))
    sizes = np.diff(np.concatenate((group_start, [n])))
    rank = np.arange(n) - np.repeat(group_start, sizes)
    keep = np.ceil(fraction * sizes - 1e-9).astype(np.int64)
    out = np.empty(n, dtype=bool)
    out[order] = rank < np.repeat(sizes - keep, sizes)
    return out


def _round_significant(x: np.ndarray) -> np.ndarray:
    """x at SIGNIFICANT_DIGITS significant digits, as the nearest double (vectorised %.12g)."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore"):
        exponent = np.floor(np.log10(np.abs(x)))
    exponent = np.where(np.isfinite(exponent), exponent, 0.0)
    # The clip keeps 10**decimals finite; values below 1e-289 come out as 0, as they should.
    decimals = np.clip(SIGNIFICANT_DIGITS - 1 - exponent, -300, 300).astype(np.int64)
    # Scale by an exact power of ten and divide (or multiply) by one again, so the last step is a
    # single correctly rounded operation on exact operands.
    up = decimals >= 0
    power = 10.0 ** np.abs(decimals)
    digits = np.round(np.where(up, x * power, x / power))
    return np.where(up, digits / power, digits * power) + 0.0  # + 0.0 turns -0.0 into 0.0


def _summary(out: dict[str, np.ndarray], trials: Trials, ids: np.ndarray, n_rows: int,
             excluded: dict[str, int], world: dict[str, float], md: DatasetMetadata) -> dict[str, Any]:
    t, trial = out["t"], out["trial"]
    first = np.flatnonzero(np.concatenate(([True], trial[1:] != trial[:-1])))
    last = np.concatenate((first[1:] - 1, [len(t) - 1]))
    duration = t[last] - t[first]
    summary = {
        "n_trials": trials.n,
        "n_steps": int(len(t)),
        "n_trials_uploaded": int(len(ids)),
        "n_rows_uploaded": int(n_rows),
        "excluded": excluded,
        "dt": world["dt"],
        "units": {"length": md.length_unit, "angle": md.angle_unit, "time": md.time_unit},
        "world": world,
        "duration_s": {"min": float(duration.min()), "median": float(np.median(duration)),
                       "max": float(duration.max())},
        "columns": list(out),
    }
    if "subject" in out:
        summary["subjects"] = sorted(set(out["subject"].tolist()))
    return summary


# -- canonical form ----------------------------------------------------------------------------

def canonical_csv(prepared: PreparedDataset) -> bytes:
    """The kept trials as tidy CSV: SI units, lab frame, REQUIRED then optional columns present,
    rows by trial then t, floats as repr (the shortest text that reads back to the same double;
    they were rounded to 12 significant digits), rewarded as 1/0, "\n" line ends."""
    if prepared._canonical is None:
        names = [k for k in KNOWN if k in prepared.columns]
        cells = [_cells(k, prepared.columns[k]) for k in names]
        lines = [",".join(names)] + list(map(",".join, zip(*cells)))
        prepared._canonical = ("\n".join(lines) + "\n").encode("utf-8")
    return prepared._canonical


def _cells(name: str, values: np.ndarray) -> list[str]:
    """One column as CSV fields. Formatting is most of the cost (a million rows: seconds), so each
    distinct value is formatted once where values repeat (t, targets, trial ids, subjects)."""
    if name == "rewarded":
        return np.where(values, "1", "0").tolist()
    unique, inverse = np.unique(values, return_inverse=True)
    if values.dtype.kind == "f":
        text = list(map(float.__repr__, unique.tolist()))
    elif values.dtype.kind in "iu":
        text = list(map(str, unique.tolist()))
    else:
        text = [_quote(v) for v in unique.tolist()]
    return np.asarray(text, dtype=object)[inverse.reshape(-1)].tolist()


def _quote(text: str) -> str:
    """csv.QUOTE_MINIMAL's rule, for the text columns."""
    if any(ch in text for ch in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def content_hash(prepared: PreparedDataset, metadata: DatasetMetadata | None = None) -> str:
    """sha256 of what the dataset means: the canonical CSV plus the Δt and world it was checked
    against, the resampling method and the trial filters. Units, column names and format are already
    applied, so the same trials as CSV, Parquet or JSON, in m or cm, hash alike; the same upload with
    another filter set is another dataset. `metadata` is accepted for the call's symmetry; its
    meaningful parts are in `prepared` already, resolved, and its name does not change the meaning."""
    meaning = {"format": CANONICAL_FORMAT, "dt": prepared.dt, "world": prepared.world}
    # Only when used, so that the hashes of plain uploads stay what they were.
    if prepared.resample != "none":
        meaning["resample"] = prepared.resample
    if prepared.filters:
        meaning["filters"] = prepared.filters
    meaning = json.dumps(meaning, sort_keys=True, separators=(",", ":"))
    h = hashlib.sha256(meaning.encode("utf-8"))
    h.update(b"\n")
    h.update(canonical_csv(prepared))
    return h.hexdigest()


def load_canonical(content: bytes) -> dict[str, np.ndarray]:
    """canonical_csv bytes back to columns (SI, lab frame), exactly: floats round-trip through repr."""
    return dict(read_table(content, "canonical.csv", "text/csv", max_rows=sys.maxsize))


def subject_rows(columns: dict, subject: str | None) -> dict:
    """The canonical columns of one subject's trials (a per-subject fit's options["subject"]), or all."""
    if subject is None:
        return columns
    keep = columns["subject"] == subject if "subject" in columns else None
    if keep is None or not keep.any():
        raise ValueError(f"the dataset has no trials of subject {subject!r}")
    return {k: v[keep] for k, v in columns.items()}
