"""Upload formats: which format an upload is (content type, file name and content must agree), and
its readers (CSV, Parquet, JSON; NWB in app/ingest/nwb.py), each giving raw columns under our names
with the row numbers the lab sees, typed by models.data.columns' one set of rules.
"""

from __future__ import annotations

import codecs
import json
import sys
from pathlib import PurePath
from typing import Any, Mapping

import numpy as np

from app.ingest.nwb import read_nwb
from models.data.columns import INT_TEXT, Table, check_names
from models.data.contract import DEFAULT_MAX_ROWS, OPTIONAL_TEXT, DataContractError
from models.data.reading import check_not_empty, decode_utf8, read_csv_records, table_of

Columns = tuple[dict[str, Any], np.ndarray]  # raw columns under our names, and their row numbers

_TYPES = {
    "text/csv": "csv",
    "application/csv": "csv",
    "application/vnd.apache.parquet": "parquet",
    "application/x-parquet": "parquet",
    "application/parquet": "parquet",
    "application/json": "json",
    "text/json": "json",
    "application/x-nwb": "nwb",
    "application/x-hdf5": "nwb",
    "application/x-hdf": "nwb",
}
_GENERIC_TYPES = {"", "application/octet-stream", "binary/octet-stream", "text/plain"}
_EXTENSIONS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".json": "json", ".nwb": "nwb"}
_HOW = (
    "send CSV (text/csv, .csv), Parquet (application/vnd.apache.parquet, .parquet), JSON (application/json, "
    ".json) or NWB (.nwb)"
)
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"  # NWB files are HDF5 files


def detect_format(content: bytes, filename: str | None, content_type: str | None) -> str:
    """ "csv", "parquet", "json" or "nwb"; the content type wins over the extension, and they must agree."""
    ctype = (content_type or "").split(";")[0].strip().lower()
    suffix = PurePath(filename).suffix.lower() if filename else ""
    if ctype not in _TYPES and ctype not in _GENERIC_TYPES:
        raise DataContractError(f"content type {ctype!r} is not supported; {_HOW}", code="unsupported-format")
    by_type, by_name = _TYPES.get(ctype), _EXTENSIONS.get(suffix)
    if by_type and by_name and by_type != by_name:
        raise DataContractError(
            f"the content type says {by_type} but the file name {filename!r} says {by_name}", code="unsupported-format"
        )
    parquet_magic, hdf5_magic = content[:4] == b"PAR1", content[:8] == HDF5_MAGIC
    fmt = by_type or by_name or ("parquet" if parquet_magic else "nwb" if hdf5_magic else None)
    if fmt is None:
        what = f"file name {filename!r}" if suffix else "upload"
        raise DataContractError(f"cannot tell the format of this {what}; {_HOW}", code="unsupported-format")
    if parquet_magic != (fmt == "parquet"):
        found = "Parquet" if parquet_magic else "not Parquet"
        raise DataContractError(f"the upload was declared {fmt} but its content is {found}", code="unsupported-format")
    if hdf5_magic != (fmt == "nwb"):
        found = "HDF5 (NWB)" if hdf5_magic else "not HDF5, so not NWB"
        raise DataContractError(f"the upload was declared {fmt} but its content is {found}", code="unsupported-format")
    return fmt


def read_table(
    content: bytes,
    filename: str | None = None,
    content_type: str | None = None,
    *,
    max_rows: int = DEFAULT_MAX_ROWS,
    columns: Mapping[str, str | None] | None = None,
) -> Table:
    """An upload as typed columns in the user's units: `trial` as int64 or str, numbers as float64,
    subject/session/condition as str, rewarded as bool. Nothing is validated beyond types here.

    `columns` maps the file's column names to ours (DatasetMetadata.columns; None drops one); every
    name it maps must be in the file. The table comes back under our names."""
    content = content.encode("utf-8") if isinstance(content, str) else bytes(content)
    check_not_empty(content)
    fmt = detect_format(content, filename, content_type)
    mapping = dict(columns or {})
    readers = {"csv": _read_csv, "parquet": _read_parquet, "json": _read_json, "nwb": read_nwb}
    raw, rows = readers[fmt](content, max_rows, mapping)
    return table_of(raw, rows)


def _read_csv(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> Columns:
    # Arrow parses a million rows in about a second; Python's csv module takes ten times that but
    # knows the line of every record. The fast path is taken only where its row numbers are exact
    # (one record per line) and nothing is wrong; anything else goes the exact way, whose messages
    # name the line.
    fast = _read_csv_arrow(content, max_rows, mapping)
    return fast if fast is not None else read_csv_records(content, max_rows, mapping)


def _read_csv_arrow(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> Columns | None:
    import pyarrow as pa
    import pyarrow.csv as pacsv

    body = content[len(codecs.BOM_UTF8) :] if content.startswith(codecs.BOM_UTF8) else content
    body = body.rstrip(b" \t\r\n")  # trailing blank lines would only spoil the line count
    lines = body.count(b"\n") + 1
    if lines > max_rows + 1:
        return None  # the exact reader stops as soon as it has counted too many rows
    # Our text columns, under the names the file gives them.
    theirs = {ours: name for name, ours in mapping.items() if ours is not None}
    text_columns = {
        theirs.get(name, name): pa.string()
        for name in ("trial",) + OPTIONAL_TEXT
        if name in theirs or name not in mapping
    }
    convert = pacsv.ConvertOptions(
        column_types=text_columns, null_values=[], strings_can_be_null=False, quoted_strings_can_be_null=False
    )
    try:
        # No Arrow threads: the service parallelises across requests, and Arrow's pool threads
        # can abort the interpreter at exit (apache/arrow#34314).
        table = pacsv.read_csv(
            pa.BufferReader(body), read_options=pacsv.ReadOptions(use_threads=False), convert_options=convert
        )
    except (pa.ArrowException, ValueError):
        return None
    try:
        raw_names = table.column_names
    except UnicodeDecodeError:  # a header that is not UTF-8: the exact reader names its line
        return None
    names = [name.strip() for name in raw_names]
    if table.num_rows + 1 != lines or names != raw_names:
        return None  # blank lines or quoted newlines shift row numbers; padded names miss column_types
    ours = check_names(names, mapping)
    try:
        columns = {name: _from_arrow(name, col, "CSV") for name, col in zip(ours, table.columns) if name is not None}
    except pa.ArrowException:  # e.g. invalid UTF-8 in a text cell, found only on conversion
        return None
    return columns, np.arange(2, table.num_rows + 2, dtype=np.int64)


def _read_json(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> Columns:
    try:
        data = json.loads(decode_utf8(content))
    except RecursionError:
        raise DataContractError(
            "the JSON is nested too deeply; expected a list of row objects or an object of column arrays",
            code="unreadable-file",
        ) from None
    except json.JSONDecodeError as e:
        raise DataContractError(
            f"not valid JSON at line {e.lineno}, column {e.colno}: {e.msg}", code="unreadable-file"
        ) from None
    except ValueError:  # the only other ValueError: an integer literal over Python's digit limit
        raise DataContractError(
            f"not readable JSON: a number has more than {sys.get_int_max_str_digits()} digits", code="unreadable-file"
        ) from None
    if isinstance(data, list):
        columns = _json_records(data, max_rows, mapping)
    elif isinstance(data, dict):
        columns = _json_column_arrays(data, max_rows, mapping)
    else:
        raise DataContractError(
            f"expected a list of row objects or an object of column arrays, found a {type(data).__name__}",
            code="unreadable-file",
        )
    n = len(next(iter(columns.values()))) if columns else 0
    return columns, np.arange(1, n + 1, dtype=np.int64)


def _json_records(data: list[Any], max_rows: int, mapping: Mapping[str, str | None]) -> dict[str, list[Any]]:
    if len(data) > max_rows:
        raise DataContractError(f"more than {max_rows} rows", code="too-many-rows")
    if not data:
        raise DataContractError("the table has no data rows", code="empty")
    bad = next((i for i, r in enumerate(data) if not isinstance(r, dict)), None)
    if bad is not None:
        raise DataContractError(
            f"expected an object of column values, found a {type(data[bad]).__name__}",
            row=bad + 1,
            code="unreadable-file",
        )
    keys = data[0].keys()
    ours = check_names(list(keys), mapping)
    odd = next((i for i, r in enumerate(data) if r.keys() != keys), None)
    if odd is not None:
        missing, extra = sorted(set(keys) - set(data[odd])), sorted(set(data[odd]) - set(keys))
        if missing:
            raise DataContractError(
                "this row lacks the column(s) " + ", ".join(missing),
                row=odd + 1,
                column=missing[0],
                code="missing-column",
            )
        check_names(list(keys) + extra, mapping)  # an unknown column, named as such
        raise DataContractError(
            "this row has column(s) the first row lacks: " + ", ".join(extra),
            row=odd + 1,
            column=extra[0],
            code="missing-column",
        )
    return {name: [r[k] for r in data] for k, name in zip(keys, ours) if name is not None}


def _json_column_arrays(data: dict[str, Any], max_rows: int, mapping: Mapping[str, str | None]) -> dict[str, list[Any]]:
    ours = check_names(list(data), mapping)
    data = {name: values for name, values in zip(ours, data.values()) if name is not None}
    for name, values in data.items():
        if not isinstance(values, list):
            raise DataContractError(
                f"expected an array of values, found a {type(values).__name__}", column=name, code="unreadable-file"
            )
    lengths = {name: len(values) for name, values in data.items()}
    n = lengths.get("trial", max(lengths.values(), default=0))
    if n > max_rows:
        raise DataContractError(f"more than {max_rows} rows", code="too-many-rows")
    odd = next((name for name, k in lengths.items() if k != n), None)
    if odd is not None:
        raise DataContractError(f"{lengths[odd]} values where column trial has {n}", column=odd, code="ragged-row")
    return data


def _read_parquet(content: bytes, max_rows: int, mapping: Mapping[str, str | None]) -> Columns:
    import pyarrow as pa  # imported here: only Parquet (and large CSV) uploads need it
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(pa.BufferReader(content))
        if pf.metadata.num_rows > max_rows:
            raise DataContractError(f"more than {max_rows} rows", code="too-many-rows")
        table = pf.read(use_threads=False)  # see _read_csv_arrow
        names = table.column_names  # UnicodeDecodeError for a name that is not UTF-8
    except DataContractError:
        raise
    except Exception as e:  # pyarrow raises a handful of types for corrupt files; all mean the same
        raise DataContractError(
            f"not a readable Parquet file ({type(e).__name__}: {e})", code="unreadable-file"
        ) from None
    ours = check_names(names, mapping)
    try:
        columns = {
            name: _from_arrow(name, table.column(i), "Parquet") for i, name in enumerate(ours) if name is not None
        }
    except pa.ArrowException as e:
        raise DataContractError(f"not a readable Parquet file ({e})", code="unreadable-file") from None
    return columns, np.arange(1, table.num_rows + 1, dtype=np.int64)


def _from_arrow(name: str, col: Any, source: str) -> Any:
    """An Arrow column as a NumPy array where its type is plain, else as Python values for the
    typed converters of models.data.columns (which name the offending row)."""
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
            # The rule of models.data.columns.trial_ids, vectorised: integers when every id is one in plain decimal.
            trimmed = pc.utf8_trim_whitespace(col)
            if pc.all(pc.match_substring_regex(trimmed, f"^{INT_TEXT.pattern}$")).as_py():
                return pc.cast(trimmed, pa.int64()).to_numpy()
        return col.to_pylist()
    if source == "CSV":  # e.g. a date Arrow recognised: refused as text, with its row
        return pc.cast(col, pa.string()).to_pylist()
    raise DataContractError(f"has {source} type {kind}; expected numbers or text", column=name, code="not-a-number")
