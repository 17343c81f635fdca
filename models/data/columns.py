"""Columns as a file gives them → typed columns under the contract's names, with the row numbers
the lab sees.

Every reader (CSV, Parquet, JSON, NWB in app/ingest; the CSV of `irc fit`) hands its raw columns
here: the column names are checked and mapped (`check_names`), then each column is typed by one
rule (`typed_columns`): `trial` as int64 when every id is an integer, else text; the numeric columns
as float64; `rewarded` as bool; the other optional columns as text. A cell that breaks a rule is a
DataContractError naming its row and column.
"""

from __future__ import annotations

import math
import re
from typing import Any, Mapping

import numpy as np

from models.data.contract import KNOWN, NUMERIC, DataContractError, quoted, shown
from models.data.trials import REQUIRED

CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f]")  # control characters but tab and newline
INT_TEXT = re.compile(r"-?(0|[1-9][0-9]{0,17})")  # a trial id written as a plain decimal integer
_BOOL_TEXT = {"1": True, "0": False, "true": True, "false": False, "1.0": True, "0.0": False}


class Table(dict):
    """Columns as read, plus `row_numbers`: for each entry the row number the user sees
    (CSV: the line in the file, header = line 1; JSON/Parquet: the 1-based record index)."""

    def __init__(self, columns: Mapping[str, np.ndarray], row_numbers: np.ndarray):
        super().__init__(columns)
        self.row_numbers = row_numbers


def check_names(names: list[str], mapping: Mapping[str, str | None] | None = None) -> list[str | None]:
    """The file's column names checked, and returned under our names (None: dropped by the mapping)."""
    seen: set[str] = set()
    duplicated = []
    for name in names:
        if name in seen:
            duplicated.append(name)
        seen.add(name)
    if duplicated:
        raise DataContractError(
            f"the column {quoted(duplicated[0])} appears more than once", column=duplicated[0], code="duplicate-column"
        )
    mapping = mapping or {}
    absent = [theirs for theirs in mapping if theirs not in seen]
    if absent:
        listed = ", ".join(quoted(n) for n in absent[:10]) + (
            f" and {len(absent) - 10} more" if len(absent) > 10 else ""
        )
        raise DataContractError(
            f"metadata.columns maps {listed}, but the file has no such column; its columns are "
            f"{', '.join(quoted(n) for n in names[:30])}{' …' if len(names) > 30 else ''}",
            column=absent[0][:100],
            field="columns",
            code="missing-column",
        )
    ours = [mapping.get(name, name) for name in names]
    for name, mapped in zip(names, ours):
        if mapped is not None and mapped != name and mapped in seen and mapping.get(mapped, mapped) == mapped:
            raise DataContractError(
                f"metadata.columns maps {quoted(name)} to {mapped}, and the file has a column "
                f"{mapped} too; drop one of them (map it to null)",
                column=name[:100],
                field="columns",
                code="duplicate-column",
            )
    kept = {n for n in ours if n is not None}
    unknown = [theirs for theirs, n in zip(names, ours) if n is not None and n not in KNOWN]
    if unknown:
        hints = [
            f"{quoted(n)} (did you mean {n.strip().lower()}?)" if n.strip().lower() in KNOWN else quoted(n)
            for n in unknown[:10]
        ]
        more = f" and {len(unknown) - 10} more" if len(unknown) > 10 else ""
        raise DataContractError(
            f"unknown column(s) {', '.join(hints)}{more}; known: {', '.join(KNOWN)}; map a "
            'column of yours to one of ours with metadata.columns ({"their_name": "x"}), or drop '
            'it ({"their_name": null})',
            column=unknown[0][:100],
            code="unknown-column",
        )
    missing = [c for c in REQUIRED if c not in kept]
    if missing:
        raise DataContractError(
            f"missing required column(s) {', '.join(missing)}", column=missing[0], code="missing-column"
        )
    return ours


def typed_columns(raw: Mapping[str, Any], rows: np.ndarray) -> dict[str, np.ndarray]:
    """Each raw column (a NumPy array or a list of Python values) typed by the contract's rule."""
    out = {}
    for name, values in raw.items():
        if name == "trial":
            out[name] = trial_ids(values, rows)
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
            what = (
                "empty cell; a number is required"
                if v is None or (isinstance(v, str) and not v.strip())
                else f"{shown(v)} is not a number"
            )
            raise DataContractError(what, row=rows[i], column=column, code="not-a-number")
        out[i] = number
    return out


def _one_float(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        return None
    try:
        return float(v)
    except (ValueError, OverflowError):
        return None


def trial_ids(values: Any, rows: np.ndarray) -> np.ndarray:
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
            what = "empty trial id" if v is None or isinstance(v, str) else f"{shown(v)} is not a trial id"
            raise DataContractError(
                f"{what}; trial ids are integers or text", row=rows[i], column="trial", code="invalid-value"
            )
    if all(INT_TEXT.fullmatch(t) for t in set(texts)):
        return np.array(texts, dtype=np.int64)
    return np.array(texts, dtype=object)  # object, not a fixed-width str array: one long id won't blow it up


def _bools(values: Any, rows: np.ndarray) -> np.ndarray:
    if isinstance(values, np.ndarray) and values.dtype.kind == "b":
        return values.astype(bool)
    values = values.tolist() if isinstance(values, np.ndarray) else list(values)

    def parse(v: Any) -> bool | None:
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
        what = "empty cell" if v is None or (isinstance(v, str) and not v.strip()) else quoted(str(v))
        raise DataContractError(
            f"{what} is not a boolean; use true/false or 1/0", row=rows[bad], column="rewarded", code="invalid-value"
        )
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
            raise DataContractError(
                f"a nested value ({type(v).__name__}) where text is expected",
                row=rows[i],
                column=column,
                code="invalid-value",
            )
    bad = next((s for s in set(out) if CONTROL.search(s) or "\n" in s), None)
    if bad is not None:
        i = out.index(bad)
        raise DataContractError("text contains control characters", row=rows[i], column=column, code="invalid-value")
    return np.array(out, dtype=object)
