"""Hostile and bad input, and the security properties of the API.

The corpus: bad uploads and requests, built from the simulated dataset and small hand-written
bodies. Every entry must be answered with a 4xx problem+json whose `detail` names the problem, and
must leave the database (row counts) and the artifact store (file listing) as they were. It runs on
SQLite; a handful also run on PostgreSQL, where a NUL or an out-of-range number reaches a stricter
server.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import io
import json
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from tests.conftest import new_key, to_csv
from tests.test_api import PROBLEM, upload

ROOT = Path(__file__).resolve().parent.parent
UPLOAD_LIMIT = 32 * 2**20  # the corpus's upload limit: over the million-tiny-trials file, under the default
SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
POSTGRES = pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)


@pytest.fixture
def settings(tmp_path, database_url):
    """conftest's settings with a smaller upload limit (so 413 is cheap to reach) and a rate limit
    the corpus never reaches."""
    from app.settings import Settings
    return Settings(home=tmp_path / "home", database_url=database_url, lease_seconds=30, heartbeat_seconds=1,
                    reaper_interval_seconds=0.5, requeue_after_seconds=60, max_upload_bytes=UPLOAD_LIMIT,
                    rate_limit_per_minute=100_000, rate_limit_burst=10_000)


# -- building bad bodies -----------------------------------------------------------------------

@dataclass
class Ctx:
    client: object
    key: str
    columns: dict  # the simulated dataset (24 trials; trial 1 is file rows 2–12)
    csv: bytes
    dataset: str | None = None  # id of an uploaded dataset, for cases that need one

    @property
    def headers(self):
        return {"X-API-Key": self.key}


def lines(ctx: Ctx) -> list[list[str]]:
    return [line.split(",") for line in ctx.csv.decode().splitlines()]


def join(rows: list[list[str]]) -> bytes:
    return ("\n".join(",".join(r) for r in rows) + "\n").encode()


def edit(*cells: tuple[int, str, Callable[[str], str] | str]):
    """CSV content with cells changed: (file row, column, new text or f(old text))."""
    def build(ctx: Ctx) -> bytes:
        rows = lines(ctx)
        for row, column, value in cells:
            j = rows[0].index(column)
            rows[row - 1][j] = value(rows[row - 1][j]) if callable(value) else value
        return join(rows)
    return build


def edit_trial(trial: str, **values: str):
    """Every row of one trial gets these texts in these columns."""
    def build(ctx: Ctx) -> bytes:
        rows = lines(ctx)
        for column, value in values.items():
            j = rows[0].index(column)
            for r in rows[1:]:
                if r[0] == trial:
                    r[j] = value
        return join(rows)
    return build


def columns_csv(change: Callable[[dict], dict]):
    def build(ctx: Ctx) -> bytes:
        return to_csv(change({k: np.array(v) for k, v in ctx.columns.items()}))
    return build


def drop(*names):
    return columns_csv(lambda c: {k: v for k, v in c.items() if k not in names})


def add_column(name, value):
    return columns_csv(lambda c: {**c, name: np.full(len(c["trial"]), value, dtype=object)})


def shift(column: str, factor: float):
    return columns_csv(lambda c: {**c, column: c[column] * factor})


def first_rows(ctx: Ctx) -> bytes:
    """Only the first row of every trial: every trial is too short."""
    rows = lines(ctx)
    seen, kept = set(), [rows[0]]
    for r in rows[1:]:
        if r[0] not in seen:
            seen.add(r[0])
            kept.append(r)
    return join(kept)


HEADER = "trial,t,x,y,heading,v,w,action_v,action_w,target_x,target_y"


def standing_still(rows: int) -> bytes:
    """One trial of an animal that never moves: consistent with any world."""
    return (HEADER + "\n" + "".join(f"1,{k / 10:.1f},0,0,0,0,0,0,0,1,0\n" for k in range(rows))).encode()


@functools.lru_cache(maxsize=1)
def million_tiny_trials() -> bytes:
    """1,000,000 trials of one row each (about 27 MB)."""
    body = "\n".join(f"{i},0,0,0,0,0,0,0,0,1,0" for i in range(1_000_000))
    return (HEADER + "\n" + body + "\n").encode()


def records(ctx: Ctx, n: int | None = None) -> list[dict]:
    cols = ctx.columns
    keys = list(cols)
    count = len(cols["trial"]) if n is None else n
    return [{k: (int(cols[k][i]) if k == "trial" else float(cols[k][i])) for k in keys} for i in range(count)]


def json_rows(change: Callable[[list[dict]], object] | None = None, n: int | None = 30):
    def build(ctx: Ctx) -> bytes:
        rows = records(ctx, n)
        return json.dumps(change(rows) if change else rows).encode()
    return build


def set_row(i: int, **values):
    def change(rows):
        rows[i].update(values)
        return rows
    return change


def parquet(ctx: Ctx, change: Callable | None = None) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq
    table = pa.table({k: np.asarray(v) for k, v in ctx.columns.items()})
    if change:
        table = change(table)
    out = io.BytesIO()
    pq.write_table(table, out)
    return out.getvalue()


def parquet_with(change):
    return lambda ctx: parquet(ctx, change)


def x_as_timestamps(table):
    import pyarrow as pa
    i = table.column_names.index("x")
    stamps = pa.array(np.arange(table.num_rows).astype("datetime64[s]"))
    return table.set_column(i, "x", stamps)


def without_y(table):
    return table.drop_columns(["y"])


def parquet_name_not_utf8(ctx: Ctx) -> bytes:
    """A Parquet file whose footer names a column in bytes that are not UTF-8."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    out = io.BytesIO()
    pq.write_table(pa.table({k: np.asarray(v) for k, v in ctx.columns.items()}), out, store_schema=False)
    return out.getvalue().replace(b"target_y", b"target\xc3\x28")


# -- sending ---------------------------------------------------------------------------------

def up(content, filename="trials.csv", ctype="text/csv", metadata=None, **headers):
    """An upload; `content` is bytes or f(ctx) → bytes; `metadata` a dict (sent as JSON) or raw text."""
    def send(ctx: Ctx):
        body = content(ctx) if callable(content) else content
        data = None
        if metadata is not None:
            data = {"metadata": metadata if isinstance(metadata, str) else json.dumps(metadata)}
        return ctx.client.post("/v1/datasets", files={"file": (filename, body, ctype)}, data=data,
                               headers={**ctx.headers, **headers})
    return send


def good_csv(metadata=None, **headers):
    return up(lambda ctx: ctx.csv, metadata=metadata, **headers)


def raw(method: str, path: str, content=None, ctype: str | None = None, key=True, **headers):
    def send(ctx: Ctx):
        h = {**(ctx.headers if key else {}), **headers}
        if ctype:
            h["Content-Type"] = ctype
        body = content(ctx) if callable(content) else content
        return ctx.client.request(method, path, content=body, headers=h)
    return send


def fit(body, **headers):
    """POST /v1/fits; "$DATASET" anywhere in the body becomes the uploaded dataset's id."""
    def send(ctx: Ctx):
        b = body(ctx) if callable(body) else body
        text = json.dumps(b).replace('"$DATASET"', json.dumps(ctx.dataset))
        return ctx.client.post("/v1/fits", content=text.encode(),
                               headers={**ctx.headers, "Content-Type": "application/json", **headers})
    return send


def get(path, **headers):
    return raw("GET", path, **headers)


def with_key(key: str | bytes | Callable[[Ctx], str], path="/v1/datasets"):
    def send(ctx: Ctx):
        value = key(ctx) if callable(key) else key
        return ctx.client.get(path, headers={"X-API-Key": value})
    return send


def form(data: dict | None = None, files: dict | None = None):
    def send(ctx: Ctx):
        return ctx.client.post("/v1/datasets", data=data, files=files, headers=ctx.headers)
    return send


def streamed(path, chunks: int, chunk: bytes, ctype):
    def send(ctx: Ctx):
        def body():  # no Content-Length: the limit must bite while the body streams
            for _ in range(chunks):
                yield chunk
        return ctx.client.post(path, content=body(), headers={**ctx.headers, "Content-Type": ctype})
    return send


@dataclass
class Bad:
    id: str
    send: Callable[[Ctx], object]
    status: int
    says: tuple[str, ...]  # substrings the detail must contain
    slug: str | None = None
    needs_dataset: bool = False
    setup: Callable[[Ctx], None] | None = None  # runs before the snapshot
    max_seconds: float = 10.0  # for the answer


def _reuse_idempotency_key(ctx: Ctx):
    r = fit({"dataset": "$DATASET"}, **{"Idempotency-Key": "retry-7"})(ctx)
    assert r.status_code == 202, r.text


DEEP = 100_000
META_DEEP = "[" * 10_000 + "]" * 10_000
BIG_INT = "1" * 5000

CORPUS = [
    # -- values ---------------------------------------------------------------------------
    Bad("nan-cell", up(edit((5, "x", "nan"))), 422, ("row 5", "column x", "not a finite number"), "not-finite"),
    Bad("inf-cell", up(edit((6, "v", "inf"))), 422, ("row 6", "column v", "not a finite number"), "not-finite"),
    Bad("minus-inf-action", up(edit((4, "action_w", "-inf"))), 422, ("row 4", "column action_w", "not a finite"),
        "not-finite"),
    Bad("overflowing-literal", up(edit((5, "y", "1e999"))), 422, ("row 5", "column y", "not a finite"),
        "not-finite"),
    Bad("nan-in-json", up(json_rows(set_row(3, heading=float("nan"))), "t.json", "application/json"), 422,
        ("row 4", "column heading", "not a finite"), "not-finite"),
    Bad("text-in-number", up(edit((5, "x", "abc"))), 422, ("row 5", "column x", "'abc' is not a number"),
        "not-a-number"),
    Bad("empty-cell", up(edit((7, "y", ""))), 422, ("row 7", "column y", "empty cell"), "not-a-number"),
    Bad("bool-in-number-json", up(json_rows(set_row(2, x=True)), "t.json", "application/json"), 422,
        ("row 3", "column x", "true is not a number"), "not-a-number"),
    Bad("object-in-number-json", up(json_rows(set_row(2, v={"$gt": 0})), "t.json", "application/json"), 422,
        ("row 3", "column v", "is not a number"), "not-a-number"),
    Bad("nested-in-text-json", up(json_rows(lambda rows: [{**r, "condition": [1, [2]]} for r in rows]),
                                  "t.json", "application/json"), 422,
        ("row 1", "column condition", "nested value"), "invalid-value"),
    Bad("fractional-trial-id-json", up(json_rows(set_row(0, trial=1.5)), "t.json", "application/json"), 422,
        ("row 1", "column trial", "1.5 is not a trial id"), "invalid-value"),
    Bad("bad-boolean", up(add_column("rewarded", "maybe")), 422, ("column rewarded", "not a boolean"),
        "invalid-value"),
    Bad("control-char-in-text", up(add_column("subject", "m\x017")), 422, ("column subject", "control characters"),
        "invalid-value"),
    Bad("huge-value-one-cell", up(edit((5, "x", "1e300"))), 422, ("row 5", "column x", "beyond ±1000 m"),
        "out-of-range"),
    # A whole trial far away is self-consistent: only a bound on magnitudes catches it.
    Bad("huge-values-whole-trial", up(edit_trial("2", x="1e300", target_x="1e300")), 422,
        ("row 13", "column x", "beyond"), "out-of-range"),
    Bad("huge-time", up(edit_trial("1", t="1e300")), 422, ("row 2", "column t", "beyond"), "out-of-range"),
    Bad("five-thousand-digit-number-csv", up(edit((5, "x", BIG_INT))), 422, ("row 5", "column x"), "not-finite"),
    Bad("five-thousand-digit-number-json",
        up(lambda ctx: b'[{"trial": ' + BIG_INT.encode() + b'}]', "t.json", "application/json"), 422,
        ("more than", "digits"), "unreadable-file"),
    # -- columns --------------------------------------------------------------------------
    Bad("missing-column", up(drop("y")), 422, ("missing required column(s) y",), "missing-column"),
    Bad("missing-columns", up(drop("target_x", "target_y", "w")), 422, ("w, target_x, target_y",),
        "missing-column"),
    Bad("extra-column", up(add_column("speed", 1.0)), 422, ("unknown column(s) 'speed'",), "unknown-column"),
    Bad("wrong-case-column", up(lambda ctx: ctx.csv.replace(b"heading", b"Heading", 1)), 422,
        ("'Heading' (did you mean heading?)",), "unknown-column"),
    Bad("duplicated-column", up(lambda ctx: ctx.csv.replace(b"target_y", b"x", 1)), 422,
        ("column 'x' appears more than once",), "duplicate-column"),
    Bad("ragged-row", up(lambda ctx: join([r if i != 4 else r[:-2] for i, r in enumerate(lines(ctx))])), 422,
        ("row 5", "9 fields where the header has 11"), "ragged-row"),
    # -- time -----------------------------------------------------------------------------
    Bad("non-monotone-time", up(edit((5, "t", "0.4"), (6, "t", "0.3"))), 422,
        ("row 6", "column t", "time must increase"), "non-monotone-time"),
    Bad("duplicated-time", up(lambda ctx: join([r if i != 5 else [r[0], lines(ctx)[4][1]] + r[2:]
                                                for i, r in enumerate(lines(ctx))])), 422,
        ("row 6", "column t", "repeats the previous row"), "non-monotone-time"),
    # 0.3 after the simulator's 0.1 + 0.2 = 0.30000000000000004: the message must show the difference.
    Bad("time-back-by-a-rounding", up(edit((6, "t", "0.3"))), 422,
        ("row 6", "time 0.3 s is before the previous row's 0.30000000000000004 s"), "non-monotone-time"),
    Bad("dt-mismatch-one-step", up(edit((6, "t", "0.45"))), 422, ("row 6", "column t", "time step"),
        "dt-mismatch"),
    Bad("dt-declared-mismatch", good_csv({"dt": 0.2}), 422, ("Δt = 0.2 s (declared)",), "dt-mismatch"),
    Bad("dt-not-the-ensembles", up(shift("t", 2.0)), 422, ("differs from the ensemble's Δt",), "dt-mismatch"),
    Bad("time-unit-wrong", good_csv({"time_unit": "ms"}), 422, ("differs from the ensemble's Δt",),
        "dt-mismatch"),
    # -- actions and kinematics -------------------------------------------------------------
    Bad("action-over-one", up(edit((5, "action_v", "1.7"))), 422, ("row 5", "column action_v", "outside [-1, 1]"),
        "action-out-of-range"),
    Bad("action-under-minus-one", up(edit((8, "action_w", "-3"))), 422,
        ("row 8", "column action_w", "-3 is outside [-1, 1]"), "action-out-of-range"),
    Bad("world-gain-inconsistent", good_csv({"world": {"gain_v": 3.0}}), 422,
        ("column v", "world gain_v 3 m/s"), "kinematics-mismatch"),
    Bad("units-inconsistent", good_csv({"length_unit": "cm"}), 422, ("check the declared world and units",),
        "kinematics-mismatch"),
    Bad("position-jump", up(edit((5, "x", lambda s: repr(float(s) + 0.5)))), 422,
        ("row 5", "column x", "previous x + v·cos(heading)·Δt"), "kinematics-mismatch"),
    Bad("heading-jump", up(edit((6, "heading", lambda s: repr(float(s) + 1.0)))), 422,
        ("row 6", "column heading"), "kinematics-mismatch"),
    Bad("target-moved", up(edit((7, "target_x", lambda s: repr(float(s) + 1.0)))), 422,
        ("row 7", "column target_x", "target moved within trial 1"), "target-moved"),
    # -- empty and degenerate ---------------------------------------------------------------
    Bad("empty-file", up(b""), 422, ("the file is empty",), "empty"),
    Bad("whitespace-file", up(b" \n\n  \n"), 422, ("the file is empty",), "empty"),
    Bad("header-only", up(HEADER.encode() + b"\n"), 422, ("no data rows",), "empty"),
    Bad("every-trial-one-row", up(first_rows), 422, ("no trial has two or more rows",), "empty"),
    Bad("every-trial-too-long", up(standing_still(70)), 422, ("all 1 trials were excluded (too long: 1)",),
        "empty"),
    # 1,000,000 one-row trials (27 MB): every trial too short, found in a couple of seconds.
    Bad("million-tiny-trials", up(lambda ctx: million_tiny_trials()), 422, ("no trial has two or more rows",),
        "empty", max_seconds=15),
    Bad("json-empty-list", up(b"[]", "t.json", "application/json"), 422, ("no data rows",), "empty"),
    # -- encodings and formats ----------------------------------------------------------------
    Bad("malformed-utf8-cell", up(lambda ctx: ctx.csv.replace(b"\n", b",\xff\xfe\n").replace(
        HEADER.encode() + b",\xff\xfe", HEADER.encode() + b",subject", 1)), 422,
        ("line 2", "not valid UTF-8"), "unreadable-file"),
    Bad("malformed-utf8-header", up(lambda ctx: b"tri\xc3\x28l" + ctx.csv[5:]), 422,
        ("line 1", "not valid UTF-8"), "unreadable-file"),
    Bad("utf16-file", up(lambda ctx: ctx.csv.decode().encode("utf-16")), 422, ("not valid UTF-8",),
        "unreadable-file"),
    Bad("zip-disguised-as-csv", up(b"PK\x03\x04\x14\x00\x08\x00\x08\x00\xa4\x8b\xf1\x56\x00"), 422,
        ("not valid UTF-8",), "unreadable-file"),
    Bad("content-type-image", up(lambda ctx: ctx.csv, "trials.png", "image/png"), 422,
        ("content type 'image/png' is not supported",), "unsupported-format"),
    Bad("content-type-html", up(b"<html><script>alert(1)</script></html>", "x.html", "text/html"), 422,
        ("content type 'text/html' is not supported",), "unsupported-format"),
    Bad("type-contradicts-extension", up(lambda ctx: ctx.csv, "trials.parquet", "text/csv"), 422,
        ("content type says csv but the file name 'trials.parquet' says parquet",), "unsupported-format"),
    Bad("parquet-declared-csv-sent", up(lambda ctx: ctx.csv, "t.parquet", "application/vnd.apache.parquet"), 422,
        ("declared parquet but its content is not Parquet",), "unsupported-format"),
    Bad("csv-declared-parquet-sent", up(parquet, "t.csv", "text/csv"), 422,
        ("declared csv but its content is Parquet",), "unsupported-format"),
    Bad("truncated-parquet", up(lambda ctx: parquet(ctx)[: len(parquet(ctx)) // 2], "t.parquet",
                                "application/octet-stream"), 422, ("not a readable Parquet file",),
        "unreadable-file"),
    Bad("parquet-magic-only", up(b"PAR1" + b"\x00" * 64 + b"PAR1", "t.parquet", "application/octet-stream"), 422,
        ("not a readable Parquet file",), "unreadable-file"),
    Bad("parquet-timestamp-column", up(parquet_with(x_as_timestamps), "t.parquet", "application/vnd.apache.parquet"),
        422, ("column x", "has Parquet type timestamp"), "not-a-number"),
    Bad("parquet-column-name-not-utf8", up(parquet_name_not_utf8, "t.parquet", "application/vnd.apache.parquet"),
        422, ("not a readable Parquet file", "UnicodeDecodeError"), "unreadable-file"),
    Bad("parquet-missing-column", up(parquet_with(without_y), "t.parquet", "application/vnd.apache.parquet"), 422,
        ("missing required column(s) y",), "missing-column"),
    Bad("unknown-extension", up(lambda ctx: ctx.csv, "trials.xlsx", "application/octet-stream"), 422,
        ("cannot tell the format of this file name 'trials.xlsx'",), "unsupported-format"),
    # -- JSON shapes and bombs ----------------------------------------------------------------
    Bad("json-nesting-bomb-arrays", up(b"[" * DEEP, "t.json", "application/json"), 422, ("nested too deeply",),
        "unreadable-file"),
    Bad("json-nesting-bomb-objects", up(b'{"a":' * DEEP, "t.json", "application/json"), 422,
        ("nested too deeply",), "unreadable-file"),
    Bad("json-scalar", up(b"42", "t.json", "application/json"), 422, ("found a int",), "unreadable-file"),
    Bad("json-truncated", up(b'{"trial": [1,', "t.json", "application/json"), 422, ("not valid JSON at line 1",),
        "unreadable-file"),
    Bad("json-rows-not-objects", up(b"[[1, 2, 3]]", "t.json", "application/json"), 422,
        ("row 1", "expected an object of column values, found a list"), "unreadable-file"),
    Bad("json-ragged-rows", up(json_rows(lambda rows: rows[:3] + [{k: v for k, v in rows[3].items() if k != "x"}]),
                               "t.json", "application/json"), 422, ("row 4", "lacks the column(s) x"),
        "missing-column"),
    Bad("json-column-not-array", up(lambda ctx: json.dumps({k: 1 for k in ctx.columns}).encode(), "t.json",
                                    "application/json"), 422, ("column trial", "expected an array of values"),
        "unreadable-file"),
    Bad("json-columns-ragged", up(lambda ctx: json.dumps({k: [0.0] * (3 if k == "x" else 4) for k in ctx.columns})
                                  .encode(), "t.json", "application/json"), 422,
        ("column x", "3 values where column trial has 4"), "ragged-row"),
    # -- metadata -------------------------------------------------------------------------------
    Bad("metadata-not-json", good_csv("{not json"), 422, ("metadata", "Invalid JSON"), "invalid-metadata"),
    Bad("metadata-a-list", good_csv("[1]"), 422, ("metadata: Input should be an object",), "invalid-metadata"),
    Bad("metadata-unknown-field", good_csv({"colour": "red"}), 422, ("metadata.colour",), "invalid-metadata"),
    Bad("metadata-bad-unit", good_csv({"angle_unit": "grad"}), 422, ("metadata.angle_unit",), "invalid-metadata"),
    Bad("metadata-negative-dt", good_csv({"dt": -0.1}), 422, ("metadata.dt", "finite number of seconds > 0"),
        "invalid-metadata"),
    Bad("metadata-nan-dt", good_csv('{"dt": NaN}'), 422, ("metadata.dt",), "invalid-metadata"),
    Bad("metadata-text-dt", good_csv({"dt": "fast"}), 422, ("metadata.dt",), "invalid-metadata"),
    Bad("metadata-unknown-world", good_csv({"world": {"gravity": 9.8}}), 422, ("unknown world parameter(s) gravity",),
        "invalid-metadata"),
    Bad("metadata-world-text", good_csv({"world": {"gain_v": "2"}}), 422, ("metadata.world.gain_v",),
        "invalid-metadata"),
    Bad("metadata-world-negative", good_csv({"world": {"proc_noise_v": -1.0}}), 422,
        ("proc_noise_v must be a finite non-negative number",), "invalid-metadata"),
    Bad("metadata-dt-contradiction", good_csv({"dt": 0.1, "world": {"dt": 0.2}}), 422,
        ("world.dt = 0.2 s contradicts dt = 0.1 s",), "invalid-metadata"),
    Bad("metadata-nesting-bomb", good_csv('{"world": ' + META_DEEP + "}"), 422, ("recursion limit",),
        "invalid-metadata"),
    Bad("metadata-huge-number", good_csv('{"dt": ' + BIG_INT + "}"), 422, ("metadata", "number out of range"),
        "invalid-metadata"),
    Bad("metadata-oversized-field", good_csv('{"name": "' + "a" * (1100 * 1024) + '"}'), 400,
        ("exceeded maximum size",), "bad-request"),
    Bad("name-too-long", good_csv({"name": "m" * 201}), 422, ("metadata.name", "at most 200 characters"),
        "invalid-metadata"),
    Bad("name-control-character", good_csv({"name": "mouse\x007"}), 422, ("metadata.name", "control characters"),
        "invalid-metadata"),
    # Formula injection: a dataset name that a spreadsheet would run if the name were ever exported.
    Bad("name-formula-equals", good_csv({"name": "=cmd|' /C calc'!A0"}), 422,
        ("metadata.name", "must not start with '='", "formula"), "invalid-metadata"),
    Bad("name-formula-plus", good_csv({"name": "+SUM(1,2)"}), 422, ("metadata.name", "must not start with '+'"),
        "invalid-metadata"),
    Bad("name-formula-minus", good_csv({"name": "-2+3+cmd|' /C calc'!A0"}), 422,
        ("metadata.name", "must not start with '-'"), "invalid-metadata"),
    Bad("name-formula-at", good_csv({"name": "@SUM(1+1)*cmd|' /C calc'!A0"}), 422,
        ("metadata.name", "must not start with '@'"), "invalid-metadata"),
    Bad("name-formula-after-spaces", good_csv({"name": "   =HYPERLINK(\"http://x\")"}), 422,
        ("metadata.name", "must not start with '='"), "invalid-metadata"),
    Bad("name-leading-tab", good_csv({"name": "\t=1+1"}), 422, ("metadata.name", "control characters"),
        "invalid-metadata"),
    Bad("name-leading-cr", good_csv({"name": "\r=1+1"}), 422, ("metadata.name", "control characters"),
        "invalid-metadata"),
    # -- the form itself ----------------------------------------------------------------------------
    Bad("no-file-field", form(data={"metadata": "{}"}), 422, ("file: Field required",), "invalid-request"),
    Bad("file-as-text-field", form(data={"file": HEADER}), 422, ("file",), "invalid-request"),
    Bad("json-body-instead-of-form", raw("POST", "/v1/datasets", b"{}", "application/json"), 422,
        ("file: Field required",), "invalid-request"),
    Bad("urlencoded-body", raw("POST", "/v1/datasets", b"file=trial%2Ct", "application/x-www-form-urlencoded"), 422,
        ("file",), "invalid-request"),
    Bad("broken-multipart", raw("POST", "/v1/datasets", b"garbage", "multipart/form-data; boundary=zz"), 400,
        ("Invalid multipart data",), "bad-request"),
    Bad("multipart-without-boundary", raw("POST", "/v1/datasets", b"garbage", "multipart/form-data"), 400,
        ("Missing boundary",), "bad-request"),
    Bad("too-many-form-fields", form(data={f"f{i}": "x" for i in range(1001)}), 400, ("Too many fields",),
        "bad-request"),
    # -- path-like file names (the name is only ever a label, but these can't be read either) -------
    Bad("traversal-file-name", up(lambda ctx: ctx.csv, "../../etc/passwd", "application/octet-stream"), 422,
        ("cannot tell the format of this upload",), "unsupported-format"),
    Bad("windows-path-file-name", up(lambda ctx: ctx.csv, "..\\..\\boot.ini", "application/octet-stream"), 422,
        ("cannot tell the format", "boot.ini"), "unsupported-format"),
    Bad("absolute-exe-file-name", up(lambda ctx: ctx.csv, "/usr/bin/evil.exe", "application/x-msdownload"), 422,
        ("content type 'application/x-msdownload' is not supported",), "unsupported-format"),
    # -- oversized bodies -----------------------------------------------------------------------------
    Bad("upload-declared-too-large", up(lambda ctx: b"0" * (UPLOAD_LIMIT + 1)), 413, ("over the limit",),
        "content-too-large"),
    Bad("upload-streamed-too-large", streamed("/v1/datasets", 33, b"x" * 2**20, "multipart/form-data; boundary=zz"),
        413, ("over the limit",), "content-too-large"),
    Bad("fit-body-too-large", fit({"dataset": "x", "pad": "a" * (2**20 + 1)}), 413, ("over the limit",),
        "content-too-large"),
    Bad("fit-body-streamed-too-large", streamed("/v1/fits", 20, b"[" * 100_000, "application/json"), 413,
        ("over the limit",), "content-too-large"),
    # -- fit requests ------------------------------------------------------------------------------
    Bad("fit-not-json", raw("POST", "/v1/fits", b"{", "application/json"), 422, ("JSON decode error",),
        "invalid-request"),
    Bad("fit-no-body", raw("POST", "/v1/fits", None, "application/json"), 422, ("body: Field required",),
        "invalid-request"),
    Bad("fit-array-body", fit([]), 422, ("valid dictionary",), "invalid-request"),
    Bad("fit-text-plain", raw("POST", "/v1/fits", b'{"dataset": "x"}', "text/plain"), 422, ("valid dictionary",),
        "invalid-request"),
    Bad("fit-json-nesting-bomb", raw("POST", "/v1/fits", b"[" * DEEP, "application/json"), 400,
        ("could not be read as JSON",), "bad-request"),
    Bad("fit-five-thousand-digit-number", raw("POST", "/v1/fits", b'{"dataset": ' + BIG_INT.encode() + b"}",
                                              "application/json"), 400, ("could not be read as JSON",),
        "bad-request"),
    Bad("fit-missing-dataset", fit({}), 422, ("dataset: Field required",), "invalid-request"),
    Bad("fit-empty-dataset", fit({"dataset": ""}), 422, ("dataset: String should have at least 1 character",),
        "invalid-request"),
    Bad("fit-long-dataset", fit({"dataset": "a" * 65}), 422, ("dataset: String should have at most 64",),
        "invalid-request"),
    Bad("fit-dataset-a-number", fit({"dataset": 5}), 422, ("dataset: Input should be a valid string",),
        "invalid-request"),
    Bad("fit-unknown-dataset", fit({"dataset": "0" * 32}), 422, ("no dataset '" + "0" * 32 + "' in your lab",),
        "unknown-dataset"),
    Bad("fit-traversal-dataset", fit({"dataset": "../../etc/passwd"}), 422, ("no dataset '../../etc/passwd'",),
        "unknown-dataset"),
    Bad("fit-nul-dataset", fit({"dataset": "\x00"}), 422, ("no dataset '\\x00' in your lab",), "unknown-dataset"),
    Bad("fit-extra-field", fit({"dataset": "$DATASET", "priority": 1}), 422,
        ("priority: Extra inputs are not permitted",), "invalid-request", needs_dataset=True),
    Bad("fit-options-not-object", fit({"dataset": "$DATASET", "options": 5}), 422, ("options",), "invalid-request",
        needs_dataset=True),
    Bad("fit-particles-text", fit({"dataset": "$DATASET", "options": {"particles": "many"}}), 422,
        ("options.particles",), "invalid-request", needs_dataset=True),
    Bad("fit-particles-huge", fit({"dataset": "$DATASET", "options": {"particles": 10**30}}), 422,
        ("options.particles", "less than or equal to 512"), "invalid-request", needs_dataset=True),
    Bad("fit-seed-negative", fit({"dataset": "$DATASET", "options": {"seed": -1}}), 422, ("options.seed",),
        "invalid-request", needs_dataset=True),
    Bad("fit-bootstrap-one", fit({"dataset": "$DATASET", "options": {"bootstrap": 1}}), 422,
        ("bootstrap needs 0 or at least 2",), "invalid-request", needs_dataset=True),
    Bad("fit-estimator-unknown", fit({"dataset": "$DATASET", "options": {"estimator": "magic"}}), 422,
        ("options.estimator",), "invalid-request", needs_dataset=True),
    Bad("fit-scoring-prior-samples", fit({"dataset": "$DATASET", "options": {"estimator": "prior-samples",
                                                                            "optimizer": "scoring"}}), 422,
        ("no posterior draws to score",), "invalid-request", needs_dataset=True),
    Bad("fit-fixed-nan", raw("POST", "/v1/fits", lambda ctx: ('{"dataset": "%s", "options": {"fixed": {"gain_v": '
                                                             'NaN}}}' % ctx.dataset).encode(), "application/json"),
        422, ("options.fixed.gain_v=nan is outside the ensemble's prior box",), needs_dataset=True),
    Bad("fit-fixed-infinity", raw("POST", "/v1/fits", lambda ctx: ('{"dataset": "%s", "options": {"start": '
                                                                  '{"goal_radius": -Infinity}}}' % ctx.dataset)
                                  .encode(), "application/json"), 422,
        ("options.start.goal_radius=-inf is outside",), "invalid-fit-options", needs_dataset=True),
    Bad("fit-fixed-huge", fit({"dataset": "$DATASET", "options": {"fixed": {"gain_w": 1e308}}}), 422,
        ("options.fixed.gain_w=1e+308 is outside",), "invalid-fit-options", needs_dataset=True),
    Bad("fit-unknown-theta", fit({"dataset": "$DATASET", "options": {"fixed": {"__class__": 1.0}}}), 422,
        ("unknown parameter '__class__'",), "invalid-fit-options", needs_dataset=True),
    Bad("fit-ensemble-traversal", fit({"dataset": "$DATASET", "ensemble": "../../etc/passwd"}), 422,
        ("'../../etc/passwd': use name@alias",), "invalid-ensemble-ref", needs_dataset=True),
    Bad("fit-ensemble-unknown", fit({"dataset": "$DATASET", "ensemble": "nope@default"}), 404,
        ("no ensemble alias nope@default",), "unknown-ensemble", needs_dataset=True),
    Bad("fit-ensemble-version-unknown", fit({"dataset": "$DATASET", "ensemble": "firefly:999999999"}), 404,
        ("no ensemble version firefly:999999999",), "unknown-ensemble", needs_dataset=True),
    # -- query parameters -------------------------------------------------------------------------
    Bad("limit-zero", get("/v1/datasets?limit=0"), 422, ("query.limit",), "invalid-request"),
    Bad("limit-too-big", get("/v1/datasets?limit=201"), 422, ("query.limit", "less than or equal to 200"),
        "invalid-request"),
    Bad("limit-text", get("/v1/datasets?limit=all"), 422, ("query.limit", "valid integer"), "invalid-request"),
    Bad("limit-float", get("/v1/fits?limit=1e3"), 422, ("query.limit",), "invalid-request"),
    Bad("offset-negative", get("/v1/datasets?offset=-1"), 422, ("query.offset",), "invalid-request"),
    Bad("offset-past-int64", get("/v1/datasets?offset=100000000000000000000"), 422,
        ("query.offset", "less than or equal to 1000000000"), "invalid-request"),
    Bad("fits-offset-past-int64", get("/v1/fits?offset=99999999999999999999999"), 422, ("query.offset",),
        "invalid-request"),
    Bad("fits-status-unknown", get("/v1/fits?status=exploded"), 422, ("query.status",), "invalid-request"),
    # -- headers -----------------------------------------------------------------------------------------
    Bad("no-api-key", get("/v1/datasets", key=False), 401, ("X-API-Key",), "unauthorized"),
    Bad("garbage-api-key", with_key("hello"), 401, ("the API key is not valid",), "unauthorized"),
    Bad("unknown-key-id", with_key("irc_0123456789abcdef_" + "s" * 43), 401, ("not valid",), "unauthorized"),
    Bad("wrong-secret", with_key(lambda ctx: "_".join(ctx.key.split("_", 2)[:2]) + "_" + "s" * 43), 401, ("not valid",),
        "unauthorized"),
    Bad("nul-in-api-key", with_key("irc_0123456789abcd\x00e_secret"), 401, ("not valid",), "unauthorized"),
    Bad("sql-in-api-key", with_key("irc_' OR 1=1 --_x"), 401, ("not valid",), "unauthorized"),
    Bad("huge-api-key", with_key("irc_" + "a" * 16 + "_" + "x" * 8000), 401, ("not valid",), "unauthorized"),
    Bad("latin1-api-key", with_key("irc_é_x".encode("latin-1")), 401, ("not valid",), "unauthorized"),
    Bad("idempotency-key-too-long", fit({"dataset": "x"}, **{"Idempotency-Key": "k" * 201}), 400,
        ("1–200 printable characters",), "invalid-idempotency-key"),
    Bad("idempotency-key-empty", fit({"dataset": "x"}, **{"Idempotency-Key": ""}), 400,
        ("1–200 printable characters",), "invalid-idempotency-key"),
    Bad("idempotency-key-control", fit({"dataset": "x"}, **{"Idempotency-Key": "a\x7fb"}), 400,
        ("printable",), "invalid-idempotency-key"),
    Bad("idempotency-key-upload-too-long", good_csv(**{"Idempotency-Key": "k" * 300}), 400, ("printable",),
        "invalid-idempotency-key"),
    Bad("idempotency-key-reused", fit({"dataset": "$DATASET", "options": {"seed": 9}}, **{"Idempotency-Key": "retry-7"}),
        422, ("used with a different request",), "idempotency-key-reused", needs_dataset=True,
        setup=_reuse_idempotency_key),
    # -- paths -------------------------------------------------------------------------------------------
    Bad("dataset-id-traversal", get("/v1/datasets/..%2F..%2Fetc%2Fpasswd"), 404, ("no route matches",),
        "not-found"),
    Bad("dataset-id-dots", get("/v1/datasets/%2e%2e"), 404, ("no dataset with that id",), "not-found"),
    Bad("dataset-id-very-long", get("/v1/datasets/" + "a" * 10_000), 404, ("no dataset with that id",),
        "not-found"),
    Bad("dataset-id-nul", get("/v1/datasets/%00"), 404, ("no dataset with that id",), "not-found"),
    Bad("delete-dataset-backslashes", raw("DELETE", "/v1/datasets/..%5C..%5Cwindows"), 404,
        ("no dataset with that id",), "not-found"),
    Bad("fit-id-very-long", get("/v1/fits/" + "f" * 10_000), 404, ("no fit with that id",), "not-found"),
    Bad("cancel-fit-id-nul", raw("POST", "/v1/fits/%00/cancel"), 404, ("no fit with that id",), "not-found"),
    Bad("ensemble-version-past-int32", get("/v1/ensembles/firefly/versions/99999999999999999999"), 422,
        ("path.version", "less than or equal to 2147483647"), "invalid-request"),
    Bad("ensemble-ref-traversal", get("/v1/ensembles/..%2F..%2Fetc"), 404, ("no route matches",), "not-found"),
    Bad("ensemble-ref-nul", get("/v1/ensembles/a%00"), 422, ("use name@alias",), "invalid-ensemble-ref"),
    Bad("method-not-allowed", raw("PUT", "/v1/datasets", b"{}", "application/json"), 405,
        ("PUT is not allowed on /v1/datasets",), "method-not-allowed"),
    Bad("unknown-route", get("/v1/../../etc/passwd"), 404, ("no route matches",), "not-found"),
]

# The handful that also run on PostgreSQL: where its stricter types and text reach further.
ON_POSTGRES = {"dataset-id-nul", "cancel-fit-id-nul", "fit-nul-dataset", "nul-in-api-key", "offset-past-int64",
               "ensemble-version-past-int32", "idempotency-key-reused", "nan-cell", "name-formula-equals",
               "dataset-id-very-long"}


def test_the_corpus_is_big_and_named_uniquely():
    ids = [c.id for c in CORPUS]
    assert len(ids) == len(set(ids)) and len(ids) >= 60
    assert ON_POSTGRES <= set(ids)


def snapshot(settings) -> dict:
    """Row counts of what a request could write, and every file in the artifact store."""
    from sqlalchemy import func, select
    from app.db import session_factory
    from app.orm import ApiKey, Dataset, EnsembleVersion, IdempotencyRecord, Job
    with session_factory(settings.resolved_database_url)() as session:
        counts = {t.__tablename__: session.scalar(select(func.count()).select_from(t))
                  for t in (Dataset, Job, IdempotencyRecord, EnsembleVersion, ApiKey)}
    root = settings.resolved_artifact_dir
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*")) if root.exists() else []
    return {"rows": counts, "files": files}


def run_case(case: Bad, service, lab_key, settings, simulated, simulated_csv):
    ctx = Ctx(service, lab_key, simulated, simulated_csv)
    if case.needs_dataset:
        r = upload(service, lab_key, simulated_csv)
        assert r.status_code == 201, r.text
        ctx.dataset = r.json()["id"]
    if case.setup:
        case.setup(ctx)
    before = snapshot(settings)
    start = time.monotonic()
    r = case.send(ctx)
    took = time.monotonic() - start
    assert r.status_code == case.status, f"{case.id}: {r.status_code} {r.text[:500]}"
    assert r.headers["content-type"].startswith(PROBLEM), r.headers["content-type"]
    body = r.json()
    assert body["status"] == case.status and body["title"], body
    if case.slug:
        assert body["type"].endswith("/" + case.slug), body["type"]
    for text in case.says:
        assert text in body.get("detail", ""), f"{case.id}: {text!r} not in {body.get('detail')!r}"
    assert snapshot(settings) == before, f"{case.id} changed the database or the store"
    assert took < case.max_seconds, f"{case.id} took {took:.1f} s"


@SQLITE
@pytest.mark.parametrize("case", CORPUS, ids=[c.id for c in CORPUS])
def test_bad_input_is_a_4xx_problem_that_changes_nothing(case, service, lab_key, settings, simulated, simulated_csv):
    run_case(case, service, lab_key, settings, simulated, simulated_csv)


@POSTGRES
@pytest.mark.parametrize("case", [c for c in CORPUS if c.id in ON_POSTGRES],
                         ids=[c.id for c in CORPUS if c.id in ON_POSTGRES])
def test_bad_input_on_postgresql(case, service, lab_key, settings, simulated, simulated_csv):
    run_case(case, service, lab_key, settings, simulated, simulated_csv)


@pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)
def test_text_the_database_cannot_store_is_a_4xx(service, lab_key, database_url):
    """A NUL reaches the database through routes that take free text (ensemble names): SQLite finds
    nothing, PostgreSQL refuses the query, and that is a 422 (app.problems), not a 500."""
    r = service.get("/v1/ensembles/%00/versions", headers={"X-API-Key": lab_key})
    assert r.headers["content-type"].startswith(PROBLEM), r.text
    assert r.status_code == (404 if database_url.startswith("sqlite") else 422), r.text
    r = service.get("/v1/fits?dataset=%00", headers={"X-API-Key": lab_key})
    assert r.status_code == 200 and r.json()["total"] == 0  # a filter nothing matches


# -- request rate --------------------------------------------------------------------------------

@SQLITE
def test_rate_limit_per_key_answers_429_with_retry_after(settings, lab_key, other_key):
    from fastapi.testclient import TestClient
    from app.main import create_app
    limited = settings.model_copy(update={"rate_limit_per_minute": 60, "rate_limit_burst": 3})
    with TestClient(create_app(limited, run_reaper=False)) as client:
        key = {"X-API-Key": lab_key}
        assert [client.get("/v1/datasets", headers=key).status_code for _ in range(3)] == [200] * 3
        r = client.get("/v1/datasets", headers=key)
        assert r.status_code == 429 and r.headers["content-type"].startswith(PROBLEM)
        assert int(r.headers["retry-after"]) >= 1
        assert "60 requests a minute" in r.json()["detail"] and r.json()["type"].endswith("/rate-limited")
        # Probes and scrapers are exempt; another key has its own bucket.
        assert all(client.get(p).status_code == 200 for p in ("/healthz", "/readyz", "/metrics") * 3)
        assert client.get("/v1/datasets", headers={"X-API-Key": other_key}).status_code == 200
        # Without a (well-formed) key, the client's address is the bucket: three, then 429.
        statuses = [client.get("/v1/datasets", headers={"X-API-Key": "junk"}).status_code for _ in range(4)]
        assert statuses == [401, 401, 401, 429]


def test_rate_limit_bucket_refills_and_stays_bounded():
    from app.limits import RateLimit
    now = [0.0]
    limiter = RateLimit(None, per_minute=60, burst=2, max_buckets=3, clock=lambda: now[0])
    assert [limiter.take(b"a") for _ in range(2)] == [0.0, 0.0]
    assert limiter.take(b"a") == pytest.approx(1.0)  # one token a second
    now[0] += 0.5
    assert limiter.take(b"a") == pytest.approx(0.5)
    now[0] += 0.5
    assert limiter.take(b"a") == 0.0
    now[0] += 3600
    assert [limiter.take(b"a") for _ in range(3)] == [0.0, 0.0, pytest.approx(1.0)]  # the burst, no more
    for who in (b"b", b"c", b"d", b"e"):
        limiter.take(who)
    assert len(limiter.buckets) == 3 and b"a" not in limiter.buckets  # least recently used went first


# -- security ------------------------------------------------------------------------------------

@SQLITE
def test_unknown_key_id_and_wrong_secret_look_the_same(service, lab_key, monkeypatch):
    import app.security as security
    compared = []
    real = security.hmac.compare_digest
    monkeypatch.setattr(security.hmac, "compare_digest", lambda a, b: compared.append(1) or real(a, b))
    key_id = lab_key.split("_")[1]
    unknown = service.get("/v1/datasets", headers={"X-API-Key": f"irc_{'0' * 16}_{'s' * 43}"})
    wrong = service.get("/v1/datasets", headers={"X-API-Key": f"irc_{key_id}_{'s' * 43}"})
    assert unknown.status_code == wrong.status_code == 401
    assert unknown.json() == wrong.json() and unknown.headers["www-authenticate"] == wrong.headers["www-authenticate"]
    assert len(compared) == 2  # compared in constant time, even when no key had that id
    assert service.get("/v1/datasets", headers={"X-API-Key": lab_key}).status_code == 200


def _operations(client, prefix: str = "/") -> list[tuple[str, str]]:
    """(METHOD, path template) of every operation the app publishes."""
    paths = client.get("/openapi.json").json()["paths"]
    return [(method.upper(), path) for path, ops in paths.items() if path.startswith(prefix) for method in ops]


@SQLITE
def test_another_labs_ids_answer_404_on_every_route(service, settings, lab_key, simulated_csv):
    """Every route with a lab-owned id: another lab gets exactly the answer a made-up id gets."""
    from app.db import session_factory
    from app.orm import Job, new_id
    ds = upload(service, lab_key, simulated_csv).json()["id"]
    fit = service.post("/v1/fits", json={"dataset": ds}, headers={"X-API-Key": lab_key}).json()["id"]
    with session_factory(settings.resolved_database_url)() as session:  # a training of lab A (admin work)
        lab_a = session.get(Job, fit).lab_id
        training = new_id()
        session.add(Job(id=training, kind="train", lab_id=lab_a, options={}, ensemble_name="firefly"))
        session.commit()
    owned = {"dataset_id": ds, "fit_id": fit, "training_id": training}
    global_names = {"ref", "name", "version", "alias"}  # the ensemble registry is shared by all labs
    within = {"name": "estimates"}  # a part of a lab's resource (a report figure)
    other = new_key(settings, "lab-b", admin=True)  # an admin of another lab: admin routes are in reach too
    checked = []
    for method, path in _operations(service):
        if "{" not in path:
            continue
        params = set(re.findall(r"\{(\w+)\}", path))
        if params <= global_names:
            continue
        unknown = params - owned.keys() - within.keys()
        assert not unknown, f"{method} {path}: new id parameter(s) {unknown}; add them to this test"
        theirs = path.format(**owned, **within)
        made_up = path.format(**{k: new_id() for k in owned}, **within)
        r = service.request(method, theirs, headers={"X-API-Key": other})
        r_made_up = service.request(method, made_up, headers={"X-API-Key": other})
        assert r.status_code == 404 and r.headers["content-type"].startswith(PROBLEM), f"{method} {theirs}: {r.text}"
        assert {k: v for k, v in r.json().items() if k != "instance"} == \
            {k: v for k, v in r_made_up.json().items() if k != "instance"}
        checked.append(f"{method} {path}")
    assert {"GET /v1/datasets/{dataset_id}", "DELETE /v1/datasets/{dataset_id}", "GET /v1/fits/{fit_id}",
            "POST /v1/fits/{fit_id}/cancel"} <= set(checked)
    other_h = {"X-API-Key": other}
    assert service.get(f"/v1/fits?dataset={ds}", headers=other_h).json()["total"] == 0
    assert service.post("/v1/fits", json={"dataset": ds}, headers=other_h).json()["detail"] == \
        f"no dataset {ds!r} in your lab"
    # Lab A's things are untouched by all that.
    mine = {"X-API-Key": lab_key}
    assert service.get(f"/v1/datasets/{ds}", headers=mine).status_code == 200
    assert service.get(f"/v1/fits/{fit}", headers=mine).json()["status"] == "queued"


@SQLITE
def test_admin_routes_refuse_lab_keys(service, lab_key):
    admin_routes = _operations(service, "/v1/admin")
    assert admin_routes, "no admin routes are mounted"
    values = {"name": "firefly", "alias": "default", "version": "1"}
    for method, path in admin_routes:
        params = set(re.findall(r"\{(\w+)\}", path))
        url = path.format(**{p: values.get(p, "0" * 32) for p in params})
        r = service.request(method, url, json={} if method == "POST" else None, headers={"X-API-Key": lab_key})
        assert r.status_code == 403 and r.headers["content-type"].startswith(PROBLEM), f"{method} {url}: {r.text}"
        assert r.json()["detail"] == "this route needs an admin key"


@pytest.mark.parametrize("key", ["../x", "/abs", "a//b", "a/../b", "a/./b", "", ".", "..", "a\\b", "x\x00",
                                 "datasets/", "~/x", "a/b/../../../etc"])
def test_store_keys_refuse_traversal(tmp_path, key):
    from app.store import LocalStore
    store = LocalStore(tmp_path / "store")
    with pytest.raises(ValueError, match="invalid artifact key"):
        store._path(key)
    with pytest.raises(ValueError):
        store.put(key, b"x")
    assert not any((tmp_path / "store").iterdir()) and sorted(p.name for p in tmp_path.iterdir()) == ["store"]


@SQLITE
def test_a_path_like_file_name_is_only_a_label(service, lab_key, settings, simulated_csv, tmp_path):
    before = sorted(p.name for p in tmp_path.iterdir())
    r = upload(service, lab_key, simulated_csv, filename="../../../../../../tmp/..\\evil.csv")
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["filename"] == "evil.csv"
    root = settings.resolved_artifact_dir
    stored = sorted(str(p.relative_to(root / "datasets")) for p in (root / "datasets").rglob("*"))
    assert stored == [body["id"], f"{body['id']}/canonical.csv", f"{body['id']}/upload"]
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_nothing_unpickles(tmp_path):
    """No module of the service, the worker or the science core can unpickle: no pickle-family import,
    no torch.load; the broker speaks JSON only."""
    forbidden_modules = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}
    offenders = []
    for path in sorted(p for d in ("app", "worker", "models") for p in (ROOT / d).rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module.split(".")[0]]
            if forbidden_modules & set(names):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {names}")
            if isinstance(node, ast.Attribute) and node.attr == "load" and \
                    isinstance(node.value, ast.Name) and node.value.id == "torch":
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} calls torch.load")
    assert not offenders, offenders
    from app.broker import make_celery
    from app.settings import Settings
    conf = make_celery(Settings(home=tmp_path)).conf
    assert list(conf.accept_content) == ["json"] and conf.task_serializer == "json"
    assert conf.result_serializer in (None, "json")


def test_bundles_load_only_through_the_checked_loader():
    """The service and the worker load bundles only with app.registry.load_ensemble, which checks the
    weights against the manifest's sha256 and that against the registry's (next test)."""
    callers = [f"{path.relative_to(ROOT)}:{node.lineno}"
               for path in sorted(p for d in ("app", "worker") for p in (ROOT / d).rglob("*.py"))
               for node in ast.walk(ast.parse(path.read_text()))
               if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None))
               in ("load_bundle", "load_file")]
    assert callers and all(c.startswith("app/registry.py:") for c in callers), callers


def test_bundle_sha256_is_checked_at_load(tmp_path):
    from app.registry import load_ensemble
    from app.store import LocalStore
    from models.agent.bundle import BundleError, read_manifest, shipped_path
    store = LocalStore(tmp_path / "store")
    store.copy_tree(shipped_path("default"), "ensembles/firefly/1")
    folder = store.path("ensembles/firefly/1")
    sha = read_manifest(folder)["weights_sha256"]
    assert load_ensemble(store, "ensembles/firefly/1", sha).sha256 == sha
    with pytest.raises(BundleError):  # the registry recorded another digest: a swapped bundle
        load_ensemble(store, "ensembles/firefly/1", "0" * 64)
    weights = folder / "weights.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(BundleError):  # weights changed on disk
        load_ensemble(store, "ensembles/firefly/1", sha)
    # ... and a manifest rewritten to match them is still not the registry's.
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["weights_sha256"] = hashlib.sha256(bytes(data)).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError):
        load_ensemble(store, "ensembles/firefly/1", sha)
    shutil.rmtree(folder)


@SQLITE
def test_openapi_documents_every_problem(service):
    """Every error an operation can answer is in its OpenAPI responses, as problem+json with the
    Problem schema (what schemathesis checks the live answers against)."""
    spec = service.get("/openapi.json").json()
    assert "HTTPValidationError" not in spec["components"]["schemas"]  # FastAPI's 422 body is never sent
    for path, operations in spec["paths"].items():
        for method, op in operations.items():
            errors = {code: r for code, r in op["responses"].items() if int(code) >= 400}
            for code, r in errors.items():
                assert r["content"] == {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}}, (path, code)
            if path not in ("/healthz", "/readyz", "/metrics"):
                assert {"401", "429"} <= set(errors), (method, path, sorted(errors))
                assert "Retry-After" in errors["429"]["headers"]
