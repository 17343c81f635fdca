"""Uploaded trials → a validated dataset in SI units (DESIGN §7).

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

from models.simulate import parse_world
from models.task import TaskSpec, World
from models.trials import REQUIRED, Trials, from_columns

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

# To SI: lengths and times are divided by a power of ten (a short decimal stays short); angles
# are multiplied by π/180 exactly as math.radians and np.deg2rad do, so that degrees converted here
# and radians a lab converted itself agree to the last bit.
PER_METRE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
PER_SECOND = {"s": 1.0, "ms": 1000.0}
RADIANS_PER = {"rad": 1.0, "deg": math.pi / 180.0}

_WORLD_FIELDS = tuple(f.name for f in dataclasses.fields(World))
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # control characters but tab and newline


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


class DatasetMetadata(BaseModel):
    """What the lab declares about an upload. Values of `world` are in SI units (m, rad, s)."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    length_unit: Literal["m", "cm", "mm"] = "m"
    angle_unit: Literal["rad", "deg"] = "rad"
    time_unit: Literal["s", "ms"] = "s"
    dt: float | None = None  # seconds; None = inferred from the t column
    # Partial overrides of the spec's world φ (models.task.World fields). Strict: "2" or true is refused.
    world: dict[str, Annotated[float, Strict()]] | None = None

    @field_validator("name")
    @classmethod
    def _name(cls, value: str | None) -> str | None:
        if value is None:
            return None
        value = value.strip()
        if len(value) > 200:
            raise ValueError("at most 200 characters")
        if _CONTROL.search(value) or "\n" in value or "\t" in value:
            raise ValueError("no control characters")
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
}
_GENERIC_TYPES = {"", "application/octet-stream", "binary/octet-stream", "text/plain"}
_EXTENSIONS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".json": "json"}
_HOW = "send CSV (text/csv, .csv), Parquet (application/vnd.apache.parquet, .parquet) or JSON (application/json, .json)"


def detect_format(content: bytes, filename: str | None, content_type: str | None) -> str:
    """"csv", "parquet" or "json"; the content type wins over the extension, and they must agree."""
    ctype = (content_type or "").split(";")[0].strip().lower()
    suffix = PurePath(filename).suffix.lower() if filename else ""
    if ctype not in _TYPES and ctype not in _GENERIC_TYPES:
        raise IngestError(f"content type {ctype!r} is not supported; {_HOW}", code="unsupported-format")
    by_type, by_name = _TYPES.get(ctype), _EXTENSIONS.get(suffix)
    if by_type and by_name and by_type != by_name:
        raise IngestError(f"the content type says {by_type} but the file name {filename!r} says {by_name}",
                          code="unsupported-format")
    parquet_magic = content[:4] == b"PAR1"
    fmt = by_type or by_name or ("parquet" if parquet_magic else None)
    if fmt is None:
        what = f"file name {filename!r}" if suffix else "upload"
        raise IngestError(f"cannot tell the format of this {what}; {_HOW}", code="unsupported-format")
    if parquet_magic != (fmt == "parquet"):
        found = "Parquet" if parquet_magic else "not Parquet"
        raise IngestError(f"the upload was declared {fmt} but its content is {found}", code="unsupported-format")
    return fmt


def read_table(content: bytes, filename: str | None = None, content_type: str | None = None, *,
               max_rows: int = DEFAULT_MAX_ROWS) -> Table:
    """An upload as typed columns in the user's units: `trial` as int64 or str, numbers as float64,
    subject/session/condition as str, rewarded as bool. Nothing is validated beyond types here."""
    content = content.encode("utf-8") if isinstance(content, str) else bytes(content)
    if not content or content.isspace():
        raise IngestError("the file is empty", code="empty")
    fmt = detect_format(content, filename, content_type)
    raw, rows = {"csv": _read_csv, "parquet": _read_parquet, "json": _read_json}[fmt](content, max_rows)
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


def _read_csv(content: bytes, max_rows: int) -> tuple[dict[str, Any], np.ndarray]:
    # Arrow parses a million rows in about a second; Python's csv module takes ten times that but
    # knows the line of every record. The fast path is taken only where its row numbers are exact
    # (one record per line) and nothing is wrong; anything else goes the exact way, whose messages
    # name the line.
    fast = _read_csv_arrow(content, max_rows)
    return fast if fast is not None else _read_csv_python(content, max_rows)


def _read_csv_arrow(content: bytes, max_rows: int) -> tuple[dict[str, Any], np.ndarray] | None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    body = content[len(codecs.BOM_UTF8):] if content.startswith(codecs.BOM_UTF8) else content
    body = body.rstrip(b" \t\r\n")  # trailing blank lines would only spoil the line count
    lines = body.count(b"\n") + 1
    if lines > max_rows + 1:
        return None  # the exact reader stops as soon as it has counted too many rows
    text_columns = {name: pa.string() for name in ("trial",) + OPTIONAL_TEXT}
    convert = pacsv.ConvertOptions(column_types=text_columns, null_values=[], strings_can_be_null=False,
                                   quoted_strings_can_be_null=False)
    try:
        # No Arrow threads: the service parallelises across requests, and Arrow's pool threads
        # can abort the interpreter at exit (apache/arrow#34314).
        table = pacsv.read_csv(pa.BufferReader(body), read_options=pacsv.ReadOptions(use_threads=False),
                               convert_options=convert)
    except (pa.ArrowException, ValueError):
        return None
    names = [name.strip() for name in table.column_names]
    if table.num_rows + 1 != lines or names != table.column_names:
        return None  # blank lines or quoted newlines shift row numbers; padded names miss column_types
    _check_names(names)
    try:
        columns = {name: _from_arrow(name, col, "CSV") for name, col in zip(names, table.columns)}
    except pa.ArrowException:  # e.g. invalid UTF-8 in a text cell, found only on conversion
        return None
    return columns, np.arange(2, table.num_rows + 2, dtype=np.int64)


def _read_csv_python(content: bytes, max_rows: int) -> tuple[dict[str, Any], np.ndarray]:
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
    _check_names(header)  # before transposing: duplicated names would silently merge
    columns = list(zip(*records)) if records else [()] * len(header)
    return dict(zip(header, columns)), np.asarray(lines, dtype=np.int64)


def _read_json(content: bytes, max_rows: int) -> tuple[dict[str, Any], np.ndarray]:
    try:
        data = json.loads(_decode(content))
    except RecursionError:
        raise IngestError("the JSON is nested too deeply; expected a list of row objects or an object "
                          "of column arrays", code="unreadable-file") from None
    except json.JSONDecodeError as e:
        raise IngestError(f"not valid JSON at line {e.lineno}, column {e.colno}: {e.msg}",
                          code="unreadable-file") from None
    if isinstance(data, list):
        columns = _json_records(data, max_rows)
    elif isinstance(data, dict):
        columns = _json_column_arrays(data, max_rows)
    else:
        raise IngestError("expected a list of row objects or an object of column arrays, found a "
                          f"{type(data).__name__}", code="unreadable-file")
    n = len(next(iter(columns.values()))) if columns else 0
    return columns, np.arange(1, n + 1, dtype=np.int64)


def _json_records(data: list, max_rows: int) -> dict[str, list]:
    if len(data) > max_rows:
        raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
    if not data:
        raise IngestError("the table has no data rows", code="empty")
    bad = next((i for i, r in enumerate(data) if not isinstance(r, dict)), None)
    if bad is not None:
        raise IngestError(f"expected an object of column values, found a {type(data[bad]).__name__}",
                          row=bad + 1, code="unreadable-file")
    keys = data[0].keys()
    _check_names(list(keys))
    odd = next((i for i, r in enumerate(data) if r.keys() != keys), None)
    if odd is not None:
        missing, extra = sorted(set(keys) - set(data[odd])), sorted(set(data[odd]) - set(keys))
        if missing:
            raise IngestError("this row lacks the column(s) " + ", ".join(missing), row=odd + 1,
                              column=missing[0], code="missing-column")
        _check_names(list(keys) + extra)  # an unknown column, named as such
        raise IngestError("this row has column(s) the first row lacks: " + ", ".join(extra), row=odd + 1,
                          column=extra[0], code="missing-column")
    return {k: [r[k] for r in data] for k in keys}


def _json_column_arrays(data: dict, max_rows: int) -> dict[str, list]:
    _check_names(list(data))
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


def _read_parquet(content: bytes, max_rows: int) -> tuple[dict[str, Any], np.ndarray]:
    import pyarrow as pa  # imported here: only Parquet (and large CSV) uploads need it
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(pa.BufferReader(content))
        if pf.metadata.num_rows > max_rows:
            raise IngestError(f"more than {max_rows} rows", code="too-many-rows")
        table = pf.read(use_threads=False)  # see _read_csv_arrow
    except IngestError:
        raise
    except Exception as e:  # pyarrow raises a handful of types for corrupt files; all mean the same
        raise IngestError(f"not a readable Parquet file ({type(e).__name__}: {e})", code="unreadable-file") from None
    _check_names(table.column_names)
    try:
        columns = {name: _from_arrow(name, table.column(name), "Parquet") for name in table.column_names}
    except pa.ArrowException as e:
        raise IngestError(f"not a readable Parquet file ({e})", code="unreadable-file") from None
    return columns, np.arange(1, table.num_rows + 1, dtype=np.int64)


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


def _check_names(names: list[str]) -> None:
    seen, duplicated = set(), []
    for name in names:
        if name in seen:
            duplicated.append(name)
        seen.add(name)
    if duplicated:
        raise IngestError(f"the column {_short(duplicated[0])} appears more than once", column=duplicated[0],
                          code="duplicate-column")
    unknown = [n for n in names if n not in KNOWN]
    if unknown:
        hints = [f"{_short(n)} (did you mean {n.strip().lower()}?)" if n.strip().lower() in KNOWN else _short(n)
                 for n in unknown[:10]]
        more = f" and {len(unknown) - 10} more" if len(unknown) > 10 else ""
        raise IngestError(f"unknown column(s) {', '.join(hints)}{more}; known: {', '.join(KNOWN)}",
                          column=unknown[0][:100], code="unknown-column")
    missing = [c for c in REQUIRED if c not in seen]
    if missing:
        raise IngestError(f"missing required column(s) {', '.join(missing)}", column=missing[0],
                          code="missing-column")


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
    _canonical: bytes | None = field(default=None, repr=False, compare=False)


def prepare(columns: Mapping[str, np.ndarray], metadata: DatasetMetadata, spec: TaskSpec) -> PreparedDataset:
    """Validate an upload against the data contract and the ensemble's task; convert to SI."""
    raw, rows = _normalise(columns)
    _check_finite(raw, rows)
    col = _to_si(raw, metadata)
    # Group rows by trial, keeping file order inside a trial (a stable sort): time must increase in
    # the order the lab wrote the rows. Trials come out sorted by id, as models.trials orders them.
    ids, codes, counts = np.unique(col["trial"], return_inverse=True, return_counts=True)
    order = np.argsort(codes, kind="stable")
    col = {k: v[order] for k, v in col.items()}
    rows, codes = rows[order], codes[order]
    same = codes[1:] == codes[:-1]  # step k (row k → k+1) lies within one trial
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))

    ctx = _Context(col, rows, same, metadata)
    dt = _check_time(ctx, spec)
    _check_actions(ctx)
    world = _resolve_world(spec, metadata, dt)
    _check_targets(ctx)
    _check_kinematics(ctx, world)
    col["heading"] = _unwrap_heading(col, same, starts, counts, world.dt)

    keep_trial, excluded = _exclusions(counts, spec)
    if not keep_trial.any():
        reasons = ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in excluded.items() if v)
        raise IngestError(f"all {len(ids)} trials were excluded ({reasons}); trials need 2 to "
                          f"{spec.max_steps + 1} rows", code="empty")
    keep = keep_trial[codes]
    out = {k: (_round_significant(v[keep]) if k in NUMERIC else v[keep])
           for k, v in col.items()}
    out = {k: out[k] for k in KNOWN if k in out}  # a fixed column order
    trials = from_columns(out, dtype=torch.float32)
    world_dict = dataclasses.asdict(world)
    summary = _summary(out, trials, ids, len(rows), excluded, world_dict, metadata)
    return PreparedDataset(out, trials, world.dt, world_dict, summary)


def _normalise(columns: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Typed columns and user row numbers, whether they come from read_table or elsewhere."""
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

    def show(self, value: float, column: str) -> str:
        factor, unit = _unit(column, self.md)
        return f"{value * factor:.6g} {unit}".strip()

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


def _check_time(ctx: _Context, spec: TaskSpec) -> float:
    """Strictly increasing time at one Δt that is the ensemble's; returns the ensemble's Δt."""
    t, same = ctx.col["t"], ctx.same
    steps = np.diff(t)
    i = ctx.first_step(same & (steps <= 0))
    if i is not None:
        if steps[i - 1] == 0:
            what = f"time {ctx.show(t[i], 't')} repeats the previous row of trial {ctx.trial(i)}"
        else:
            what = (f"time {ctx.show(t[i], 't')} is before the previous row's {ctx.show(t[i - 1], 't')} "
                    f"in trial {ctx.trial(i)}; time must increase within a trial")
        raise IngestError(what, row=ctx.rows[i], column="t", code="non-monotone-time")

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
                          f"Δt = {ctx.show(dt, 't')} ({source}) within 1 %", row=ctx.rows[i], column="t",
                          code="dt-mismatch")
    expected = spec.world.dt
    if abs(dt - expected) > DT_ENSEMBLE_REL_TOL * expected:
        hint = "" if ctx.md.dt is not None else "; if the time stamps jitter, declare dt in the metadata"
        raise IngestError(f"Δt = {dt:.6g} s ({source}) differs from the ensemble's Δt = {expected:g} s; "
                          f"resampling to the ensemble's step is not supported yet{hint}",
                          field="dt", code="dt-mismatch")
    return float(expected)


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
    """Each step obeys the world's dynamics (DESIGN §2), checked step by step (no accumulation):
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


def _exclusions(counts: np.ndarray, spec: TaskSpec) -> tuple[np.ndarray, dict[str, int]]:
    too_short = counts < 2
    too_long = counts > spec.max_steps + 1
    excluded = {"too_short": int(too_short.sum()), "too_long": int(too_long.sum())}
    return ~(too_short | too_long), excluded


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
    against. Units and format are already applied, so the same trials as CSV, Parquet or JSON, in m
    or cm, hash alike. `metadata` is accepted for the call's symmetry; its meaningful parts (units,
    dt, world) are in `prepared` already, resolved, and its name does not change the meaning."""
    meaning = json.dumps({"format": CANONICAL_FORMAT, "dt": prepared.dt, "world": prepared.world},
                         sort_keys=True, separators=(",", ":"))
    h = hashlib.sha256(meaning.encode("utf-8"))
    h.update(b"\n")
    h.update(canonical_csv(prepared))
    return h.hexdigest()


def load_canonical(content: bytes) -> dict[str, np.ndarray]:
    """canonical_csv bytes back to columns (SI, lab frame), exactly: floats round-trip through repr."""
    return dict(read_table(content, "canonical.csv", "text/csv", max_rows=sys.maxsize))
