"""Reading a tidy CSV exactly: Python's csv module, which knows the line of every record, so a
problem names the line the lab sees in its editor (the header is line 1).

The service tries Arrow's faster reader first (app/ingest/formats.py) and falls back to this one
wherever Arrow's row numbers would not be exact or anything is wrong; `irc fit` reads its file
with this one. Both end in `table_of`, so a file means the same to either.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from models.data.columns import Table, check_names, typed_columns
from models.data.contract import DEFAULT_MAX_ROWS, DataContractError


def decode_utf8(content: bytes) -> str:
    """The file as text; a byte-order mark (spreadsheets write one) is dropped."""
    try:
        return content.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = content[: e.start].count(b"\n") + 1
        raise DataContractError(
            f"line {line}: the file is not valid UTF-8 text (byte {e.start})", code="unreadable-file"
        ) from None


def read_csv_records(
    content: bytes, max_rows: int, mapping: Mapping[str, str | None]
) -> tuple[dict[str, Any], np.ndarray]:
    """A CSV's raw text columns under our names (`mapping`: theirs → ours, None drops one), and the
    file line of each record. Blank lines are skipped; a quoted cell may span lines."""
    reader = csv.reader(io.StringIO(decode_utf8(content), newline=""))
    try:
        header = next((rec for rec in reader if rec), None)
        if header is None:
            raise DataContractError("the file is empty", code="empty")
        header = [name.strip() for name in header]
        records, lines = [], []
        previous = reader.line_num
        for rec in reader:
            start, previous = previous + 1, reader.line_num  # a quoted cell may span lines
            if not rec or (len(rec) == 1 and not rec[0].strip()):
                continue  # blank line
            if len(rec) != len(header):
                raise DataContractError(
                    f"{len(rec)} fields where the header has {len(header)}", row=start, code="ragged-row"
                )
            records.append(rec)
            lines.append(start)
            if len(records) > max_rows:
                raise DataContractError(f"more than {max_rows} rows", code="too-many-rows")
    except csv.Error as e:
        raise DataContractError(f"line {reader.line_num}: not readable as CSV ({e})", code="unreadable-file") from None
    ours = check_names(header, mapping)  # before transposing: duplicated names would silently merge
    columns = list(zip(*records)) if records else [()] * len(header)
    return ({name: c for name, c in zip(ours, columns) if name is not None}, np.asarray(lines, dtype=np.int64))


def check_not_empty(content: bytes) -> None:
    """A file with nothing but white space in it is refused before any reader sees it."""
    if not content or content.isspace():
        raise DataContractError("the file is empty", code="empty")


def table_of(raw: Mapping[str, Any], rows: np.ndarray) -> Table:
    """Raw columns under our names (any reader's) → the typed Table; no rows is an error."""
    check_names(list(raw))
    if len(rows) == 0:
        raise DataContractError("the table has no data rows", code="empty")
    return Table(typed_columns(raw, rows), rows)


def read_csv_file(path: Path, *, max_rows: int = DEFAULT_MAX_ROWS) -> Table:
    """A tidy CSV file (`irc fit FILE`) as a typed Table, by the rules an upload of it meets."""
    content = Path(path).read_bytes()
    check_not_empty(content)
    return table_of(*read_csv_records(content, max_rows, {}))
