"""The hostile-input corpus: bad uploads and requests, built from the simulated dataset and small
hand-written bodies, each with the problem it must be answered with (tests/app/api/test_hostile_input.py
sends them)."""

from __future__ import annotations

import functools
import io
import json
from dataclasses import dataclass
from typing import Callable

import numpy as np

from tests.helpers.api import to_csv

UPLOAD_LIMIT = 32 * 2**20  # the corpus's upload limit: over the million-tiny-trials file, under the default


def hostile_settings(tmp_path, database_url):
    """conftest's settings with a smaller upload limit (so 413 is cheap to reach) and a rate limit
    the corpus never reaches."""
    from app.core.settings import Settings

    return Settings(
        home=tmp_path / "home",
        database_url=database_url,
        lease_seconds=30,
        heartbeat_seconds=1,
        reaper_interval_seconds=0.5,
        requeue_after_seconds=60,
        max_upload_bytes=UPLOAD_LIMIT,
        rate_limit_per_minute=100_000,
        rate_limit_burst=10_000,
    )


# -- building bad bodies -----------------------------------------------------------------------


@dataclass
class Ctx:
    client: object
    key: str
    columns: dict  # the simulated dataset (24 trials; trial 1 is file rows 2–12)
    csv: bytes
    dataset: str | None = None  # id of an uploaded dataset, for cases that need one
    fit: str | None = None  # id of a fit of that dataset, for cases that need one (their setup makes it)
    other_key: str | None = None  # the lab's key, for cases that act as an admin (their setup sets it)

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
        return ctx.client.post(
            "/v1/datasets", files={"file": (filename, body, ctype)}, data=data, headers={**ctx.headers, **headers}
        )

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
        return ctx.client.post(
            "/v1/fits", content=text.encode(), headers={**ctx.headers, "Content-Type": "application/json", **headers}
        )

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


def _as_admin(ctx: Ctx):
    """Send as an admin (the lab's key kept in ctx.other_key); the key is made before the snapshot."""
    from app.services.keys import create_key

    with ctx.client.app.state.sessions() as session:
        ctx.other_key, ctx.key = ctx.key, create_key(session, "hostile-admin", admin=True)


def _as_admin_with_revoked_lab_key(ctx: Ctx):
    from app.services.keys import revoke

    _as_admin(ctx)
    with ctx.client.app.state.sessions() as session:
        revoke(session, ctx.other_key.split("_", 2)[1], actor="cli")


def _lab_key_path(action: str):
    """POST /v1/admin/keys/<the lab's key id>/<action>."""

    def send(ctx: Ctx):
        key_id = ctx.other_key.split("_", 2)[1]
        return ctx.client.post(f"/v1/admin/keys/{key_id}/{action}", headers=ctx.headers)

    return send


def _reuse_idempotency_key(ctx: Ctx):
    r = fit({"dataset": "$DATASET"}, **{"Idempotency-Key": "retry-7"})(ctx)
    assert r.status_code == 202, r.text


def _fit_of_dataset(ctx: Ctx, succeeded: bool = True):
    """A fit of ctx.dataset (made before the snapshot), marked succeeded with a result as the
    worker writes one unless `succeeded` is false (then it stays queued)."""
    from app.db.orm import Job

    r = fit({"dataset": "$DATASET"})(ctx)
    assert r.status_code == 202, r.text
    ctx.fit = r.json()["id"]
    if succeeded:
        with ctx.client.app.state.sessions() as session:
            job = session.get(Job, ctx.fit)
            job.status = "succeeded"
            job.result = {"estimates": {"gain_v": 1.6}, "sigma_a": 0.05, "dataset": job.dataset_id}
            session.commit()


def _queued_fit(ctx: Ctx):
    _fit_of_dataset(ctx, succeeded=False)


def beliefs(query: str):
    """GET /v1/fits/<ctx.fit>/beliefs<query>."""

    def send(ctx: Ctx):
        return ctx.client.get(f"/v1/fits/{ctx.fit}/beliefs{query}", headers=ctx.headers)

    return send


def design(route: str, query: str):
    """GET /v1/fits/<ctx.fit>/<route><query> (route: design or design.png)."""

    def send(ctx: Ctx):
        return ctx.client.get(f"/v1/fits/{ctx.fit}/{route}{query}", headers=ctx.headers)

    return send


def export(route: str):
    """GET /v1/fits/<ctx.fit>/<route> (an export: inference-data or trials.parquet)."""

    def send(ctx: Ctx):
        return ctx.client.get(f"/v1/fits/{ctx.fit}/{route}", headers=ctx.headers)

    return send


def on_fit(route: str, body: bytes):
    """POST /v1/fits/<ctx.fit>/<route> (recovery, cross-validation) with this raw JSON body."""

    def send(ctx: Ctx):
        return ctx.client.post(
            f"/v1/fits/{ctx.fit}/{route}",
            content=body,
            headers={**ctx.headers, "Content-Type": "application/json"},
        )

    return send


def recovery(body: bytes):
    return on_fit("recovery", body)


def cross_validation(body: bytes):
    return on_fit("cross-validation", body)


def group_fit(body: bytes):
    """POST /v1/group-fits with this raw JSON body; $DATASET in it becomes ctx's dataset id."""

    def send(ctx: Ctx):
        return ctx.client.post(
            "/v1/group-fits",
            content=body.replace(b"$DATASET", (ctx.dataset or "").encode()),
            headers={**ctx.headers, "Content-Type": "application/json"},
        )

    return send


def _group_dataset(ctx: Ctx):
    """ctx.dataset: the simulated trials as two subjects in two conditions (uploaded before the snapshot)."""
    trial = np.asarray(ctx.columns["trial"])
    columns = {
        **{k: np.asarray(v) for k, v in ctx.columns.items()},
        "subject": np.where(trial % 2 == 0, "m2", "m1").astype(object),
        "condition": np.where((trial // 2) % 2 == 0, "dark", "light").astype(object),
    }
    r = ctx.client.post("/v1/datasets", files={"file": ("group.csv", to_csv(columns), "text/csv")}, headers=ctx.headers)
    assert r.status_code == 201, r.text
    ctx.dataset = r.json()["id"]


def _running_fit(ctx: Ctx):
    """A fit of ctx.dataset claimed by a worker (running, its lease live): a purge must wait."""
    from app.services import jobs as job_rows

    _fit_of_dataset(ctx, succeeded=False)
    with ctx.client.app.state.sessions() as session:
        assert job_rows.claim(session, ctx.fit, "hostile-worker", 300) is not None


def delete(path: str):
    """DELETE of a path in which $DATASET and $FIT are ctx's dataset and fit."""

    def send(ctx: Ctx):
        filled = path.replace("$DATASET", ctx.dataset or "").replace("$FIT", ctx.fit or "")
        return ctx.client.delete(filled, headers=ctx.headers)

    return send


def put_quotas(lab: str, body: bytes):
    return raw("PUT", f"/v1/admin/labs/{lab}/quotas", body, "application/json")


DEEP = 100_000
META_DEEP = "[" * 10_000 + "]" * 10_000
BIG_INT = "1" * 5000

CORPUS = [
    # -- values ---------------------------------------------------------------------------
    Bad("nan-cell", up(edit((5, "x", "nan"))), 422, ("row 5", "column x", "not a finite number"), "not-finite"),
    Bad("inf-cell", up(edit((6, "v", "inf"))), 422, ("row 6", "column v", "not a finite number"), "not-finite"),
    Bad(
        "minus-inf-action",
        up(edit((4, "action_w", "-inf"))),
        422,
        ("row 4", "column action_w", "not a finite"),
        "not-finite",
    ),
    Bad("overflowing-literal", up(edit((5, "y", "1e999"))), 422, ("row 5", "column y", "not a finite"), "not-finite"),
    Bad(
        "nan-in-json",
        up(json_rows(set_row(3, heading=float("nan"))), "t.json", "application/json"),
        422,
        ("row 4", "column heading", "not a finite"),
        "not-finite",
    ),
    Bad(
        "text-in-number", up(edit((5, "x", "abc"))), 422, ("row 5", "column x", "'abc' is not a number"), "not-a-number"
    ),
    Bad("empty-cell", up(edit((7, "y", ""))), 422, ("row 7", "column y", "empty cell"), "not-a-number"),
    Bad(
        "bool-in-number-json",
        up(json_rows(set_row(2, x=True)), "t.json", "application/json"),
        422,
        ("row 3", "column x", "true is not a number"),
        "not-a-number",
    ),
    Bad(
        "object-in-number-json",
        up(json_rows(set_row(2, v={"$gt": 0})), "t.json", "application/json"),
        422,
        ("row 3", "column v", "is not a number"),
        "not-a-number",
    ),
    Bad(
        "nested-in-text-json",
        up(json_rows(lambda rows: [{**r, "condition": [1, [2]]} for r in rows]), "t.json", "application/json"),
        422,
        ("row 1", "column condition", "nested value"),
        "invalid-value",
    ),
    Bad(
        "fractional-trial-id-json",
        up(json_rows(set_row(0, trial=1.5)), "t.json", "application/json"),
        422,
        ("row 1", "column trial", "1.5 is not a trial id"),
        "invalid-value",
    ),
    Bad("bad-boolean", up(add_column("rewarded", "maybe")), 422, ("column rewarded", "not a boolean"), "invalid-value"),
    Bad(
        "control-char-in-text",
        up(add_column("subject", "m\x017")),
        422,
        ("column subject", "control characters"),
        "invalid-value",
    ),
    Bad(
        "huge-value-one-cell", up(edit((5, "x", "1e300"))), 422, ("row 5", "column x", "beyond ±1000 m"), "out-of-range"
    ),
    # A whole trial far away is self-consistent: only a bound on magnitudes catches it.
    Bad(
        "huge-values-whole-trial",
        up(edit_trial("2", x="1e300", target_x="1e300")),
        422,
        ("row 13", "column x", "beyond"),
        "out-of-range",
    ),
    Bad("huge-time", up(edit_trial("1", t="1e300")), 422, ("row 2", "column t", "beyond"), "out-of-range"),
    Bad("five-thousand-digit-number-csv", up(edit((5, "x", BIG_INT))), 422, ("row 5", "column x"), "not-finite"),
    Bad(
        "five-thousand-digit-number-json",
        up(lambda ctx: b'[{"trial": ' + BIG_INT.encode() + b"}]", "t.json", "application/json"),
        422,
        ("more than", "digits"),
        "unreadable-file",
    ),
    # -- columns --------------------------------------------------------------------------
    Bad("missing-column", up(drop("y")), 422, ("missing required column(s) y",), "missing-column"),
    Bad("missing-columns", up(drop("target_x", "target_y", "w")), 422, ("w, target_x, target_y",), "missing-column"),
    Bad("extra-column", up(add_column("speed", 1.0)), 422, ("unknown column(s) 'speed'",), "unknown-column"),
    Bad(
        "wrong-case-column",
        up(lambda ctx: ctx.csv.replace(b"heading", b"Heading", 1)),
        422,
        ("'Heading' (did you mean heading?)",),
        "unknown-column",
    ),
    Bad(
        "duplicated-column",
        up(lambda ctx: ctx.csv.replace(b"target_y", b"x", 1)),
        422,
        ("column 'x' appears more than once",),
        "duplicate-column",
    ),
    Bad(
        "ragged-row",
        up(lambda ctx: join([r if i != 4 else r[:-2] for i, r in enumerate(lines(ctx))])),
        422,
        ("row 5", "9 fields where the header has 11"),
        "ragged-row",
    ),
    # -- time -----------------------------------------------------------------------------
    Bad(
        "non-monotone-time",
        up(edit((5, "t", "0.4"), (6, "t", "0.3"))),
        422,
        ("row 6", "column t", "time must increase"),
        "non-monotone-time",
    ),
    Bad(
        "duplicated-time",
        up(lambda ctx: join([r if i != 5 else [r[0], lines(ctx)[4][1]] + r[2:] for i, r in enumerate(lines(ctx))])),
        422,
        ("row 6", "column t", "repeats the previous row"),
        "non-monotone-time",
    ),
    # 0.3 after the simulator's 0.1 + 0.2 = 0.30000000000000004: the message must show the difference.
    Bad(
        "time-back-by-a-rounding",
        up(edit((6, "t", "0.3"))),
        422,
        ("row 6", "time 0.3 s is before the previous row's 0.30000000000000004 s"),
        "non-monotone-time",
    ),
    Bad("dt-mismatch-one-step", up(edit((6, "t", "0.45"))), 422, ("row 6", "column t", "time step"), "dt-mismatch"),
    Bad("dt-declared-mismatch", good_csv({"dt": 0.2}), 422, ("Δt = 0.2 s (declared)",), "dt-mismatch"),
    Bad("dt-not-the-ensembles", up(shift("t", 2.0)), 422, ("differs from the ensemble's Δt",), "dt-mismatch"),
    Bad("time-unit-wrong", good_csv({"time_unit": "ms"}), 422, ("differs from the ensemble's Δt",), "dt-mismatch"),
    # -- actions and kinematics -------------------------------------------------------------
    Bad(
        "action-over-one",
        up(edit((5, "action_v", "1.7"))),
        422,
        ("row 5", "column action_v", "outside [-1, 1]"),
        "action-out-of-range",
    ),
    Bad(
        "action-under-minus-one",
        up(edit((8, "action_w", "-3"))),
        422,
        ("row 8", "column action_w", "-3 is outside [-1, 1]"),
        "action-out-of-range",
    ),
    Bad(
        "world-gain-inconsistent",
        good_csv({"world": {"gain_v": 3.0}}),
        422,
        ("column v", "world gain_v 3 m/s"),
        "kinematics-mismatch",
    ),
    Bad(
        "units-inconsistent",
        good_csv({"length_unit": "cm"}),
        422,
        ("check the declared world and units",),
        "kinematics-mismatch",
    ),
    Bad(
        "position-jump",
        up(edit((5, "x", lambda s: repr(float(s) + 0.5)))),
        422,
        ("row 5", "column x", "previous x + v·cos(heading)·Δt"),
        "kinematics-mismatch",
    ),
    Bad(
        "heading-jump",
        up(edit((6, "heading", lambda s: repr(float(s) + 1.0)))),
        422,
        ("row 6", "column heading"),
        "kinematics-mismatch",
    ),
    Bad(
        "target-moved",
        up(edit((7, "target_x", lambda s: repr(float(s) + 1.0)))),
        422,
        ("row 7", "column target_x", "target moved within trial 1"),
        "target-moved",
    ),
    # -- empty and degenerate ---------------------------------------------------------------
    Bad("empty-file", up(b""), 422, ("the file is empty",), "empty"),
    Bad("whitespace-file", up(b" \n\n  \n"), 422, ("the file is empty",), "empty"),
    Bad("header-only", up(HEADER.encode() + b"\n"), 422, ("no data rows",), "empty"),
    Bad("every-trial-one-row", up(first_rows), 422, ("no trial has two or more rows",), "empty"),
    Bad("every-trial-too-long", up(standing_still(70)), 422, ("all 1 trials were excluded (too long: 1)",), "empty"),
    # 1,000,000 one-row trials (27 MB): every trial too short, found in a couple of seconds.
    Bad(
        "million-tiny-trials",
        up(lambda ctx: million_tiny_trials()),
        422,
        ("no trial has two or more rows",),
        "empty",
        max_seconds=15,
    ),
    Bad("json-empty-list", up(b"[]", "t.json", "application/json"), 422, ("no data rows",), "empty"),
    # -- encodings and formats ----------------------------------------------------------------
    Bad(
        "malformed-utf8-cell",
        up(
            lambda ctx: ctx.csv.replace(b"\n", b",\xff\xfe\n").replace(
                HEADER.encode() + b",\xff\xfe", HEADER.encode() + b",subject", 1
            )
        ),
        422,
        ("line 2", "not valid UTF-8"),
        "unreadable-file",
    ),
    Bad(
        "malformed-utf8-header",
        up(lambda ctx: b"tri\xc3\x28l" + ctx.csv[5:]),
        422,
        ("line 1", "not valid UTF-8"),
        "unreadable-file",
    ),
    Bad("utf16-file", up(lambda ctx: ctx.csv.decode().encode("utf-16")), 422, ("not valid UTF-8",), "unreadable-file"),
    Bad(
        "zip-disguised-as-csv",
        up(b"PK\x03\x04\x14\x00\x08\x00\x08\x00\xa4\x8b\xf1\x56\x00"),
        422,
        ("not valid UTF-8",),
        "unreadable-file",
    ),
    Bad(
        "content-type-image",
        up(lambda ctx: ctx.csv, "trials.png", "image/png"),
        422,
        ("content type 'image/png' is not supported",),
        "unsupported-format",
    ),
    Bad(
        "content-type-html",
        up(b"<html><script>alert(1)</script></html>", "x.html", "text/html"),
        422,
        ("content type 'text/html' is not supported",),
        "unsupported-format",
    ),
    Bad(
        "type-contradicts-extension",
        up(lambda ctx: ctx.csv, "trials.parquet", "text/csv"),
        422,
        ("content type says csv but the file name 'trials.parquet' says parquet",),
        "unsupported-format",
    ),
    Bad(
        "parquet-declared-csv-sent",
        up(lambda ctx: ctx.csv, "t.parquet", "application/vnd.apache.parquet"),
        422,
        ("declared parquet but its content is not Parquet",),
        "unsupported-format",
    ),
    Bad(
        "csv-declared-parquet-sent",
        up(parquet, "t.csv", "text/csv"),
        422,
        ("declared csv but its content is Parquet",),
        "unsupported-format",
    ),
    Bad(
        "truncated-parquet",
        up(lambda ctx: parquet(ctx)[: len(parquet(ctx)) // 2], "t.parquet", "application/octet-stream"),
        422,
        ("not a readable Parquet file",),
        "unreadable-file",
    ),
    Bad(
        "parquet-magic-only",
        up(b"PAR1" + b"\x00" * 64 + b"PAR1", "t.parquet", "application/octet-stream"),
        422,
        ("not a readable Parquet file",),
        "unreadable-file",
    ),
    Bad(
        "parquet-timestamp-column",
        up(parquet_with(x_as_timestamps), "t.parquet", "application/vnd.apache.parquet"),
        422,
        ("column x", "has Parquet type timestamp"),
        "not-a-number",
    ),
    Bad(
        "parquet-column-name-not-utf8",
        up(parquet_name_not_utf8, "t.parquet", "application/vnd.apache.parquet"),
        422,
        ("not a readable Parquet file", "UnicodeDecodeError"),
        "unreadable-file",
    ),
    Bad(
        "parquet-missing-column",
        up(parquet_with(without_y), "t.parquet", "application/vnd.apache.parquet"),
        422,
        ("missing required column(s) y",),
        "missing-column",
    ),
    Bad(
        "unknown-extension",
        up(lambda ctx: ctx.csv, "trials.xlsx", "application/octet-stream"),
        422,
        ("cannot tell the format of this file name 'trials.xlsx'",),
        "unsupported-format",
    ),
    # -- JSON shapes and bombs ----------------------------------------------------------------
    Bad(
        "json-nesting-bomb-arrays",
        up(b"[" * DEEP, "t.json", "application/json"),
        422,
        ("nested too deeply",),
        "unreadable-file",
    ),
    Bad(
        "json-nesting-bomb-objects",
        up(b'{"a":' * DEEP, "t.json", "application/json"),
        422,
        ("nested too deeply",),
        "unreadable-file",
    ),
    Bad("json-scalar", up(b"42", "t.json", "application/json"), 422, ("found a int",), "unreadable-file"),
    Bad(
        "json-truncated",
        up(b'{"trial": [1,', "t.json", "application/json"),
        422,
        ("not valid JSON at line 1",),
        "unreadable-file",
    ),
    Bad(
        "json-rows-not-objects",
        up(b"[[1, 2, 3]]", "t.json", "application/json"),
        422,
        ("row 1", "expected an object of column values, found a list"),
        "unreadable-file",
    ),
    Bad(
        "json-ragged-rows",
        up(
            json_rows(lambda rows: rows[:3] + [{k: v for k, v in rows[3].items() if k != "x"}]),
            "t.json",
            "application/json",
        ),
        422,
        ("row 4", "lacks the column(s) x"),
        "missing-column",
    ),
    Bad(
        "json-column-not-array",
        up(lambda ctx: json.dumps({k: 1 for k in ctx.columns}).encode(), "t.json", "application/json"),
        422,
        ("column trial", "expected an array of values"),
        "unreadable-file",
    ),
    Bad(
        "json-columns-ragged",
        up(
            lambda ctx: json.dumps({k: [0.0] * (3 if k == "x" else 4) for k in ctx.columns}).encode(),
            "t.json",
            "application/json",
        ),
        422,
        ("column x", "3 values where column trial has 4"),
        "ragged-row",
    ),
    # -- metadata -------------------------------------------------------------------------------
    Bad("metadata-not-json", good_csv("{not json"), 422, ("metadata", "Invalid JSON"), "invalid-metadata"),
    Bad("metadata-a-list", good_csv("[1]"), 422, ("metadata: Input should be an object",), "invalid-metadata"),
    Bad("metadata-unknown-field", good_csv({"colour": "red"}), 422, ("metadata.colour",), "invalid-metadata"),
    Bad("metadata-bad-unit", good_csv({"angle_unit": "grad"}), 422, ("metadata.angle_unit",), "invalid-metadata"),
    Bad(
        "metadata-negative-dt",
        good_csv({"dt": -0.1}),
        422,
        ("metadata.dt", "finite number of seconds > 0"),
        "invalid-metadata",
    ),
    Bad("metadata-nan-dt", good_csv('{"dt": NaN}'), 422, ("metadata.dt",), "invalid-metadata"),
    Bad("metadata-text-dt", good_csv({"dt": "fast"}), 422, ("metadata.dt",), "invalid-metadata"),
    Bad(
        "metadata-unknown-world",
        good_csv({"world": {"gravity": 9.8}}),
        422,
        ("unknown world parameter(s) gravity",),
        "invalid-metadata",
    ),
    Bad(
        "metadata-world-text", good_csv({"world": {"gain_v": "2"}}), 422, ("metadata.world.gain_v",), "invalid-metadata"
    ),
    Bad(
        "metadata-world-negative",
        good_csv({"world": {"proc_noise_v": -1.0}}),
        422,
        ("proc_noise_v must be a finite non-negative number",),
        "invalid-metadata",
    ),
    Bad(
        "metadata-dt-contradiction",
        good_csv({"dt": 0.1, "world": {"dt": 0.2}}),
        422,
        ("world.dt = 0.2 s contradicts dt = 0.1 s",),
        "invalid-metadata",
    ),
    Bad(
        "metadata-nesting-bomb", good_csv('{"world": ' + META_DEEP + "}"), 422, ("recursion limit",), "invalid-metadata"
    ),
    Bad(
        "metadata-huge-number",
        good_csv('{"dt": ' + BIG_INT + "}"),
        422,
        ("metadata", "number out of range"),
        "invalid-metadata",
    ),
    Bad(
        "metadata-oversized-field",
        good_csv('{"name": "' + "a" * (1100 * 1024) + '"}'),
        400,
        ("exceeded maximum size",),
        "bad-request",
    ),
    Bad(
        "name-too-long",
        good_csv({"name": "m" * 201}),
        422,
        ("metadata.name", "at most 200 characters"),
        "invalid-metadata",
    ),
    Bad(
        "name-control-character",
        good_csv({"name": "mouse\x007"}),
        422,
        ("metadata.name", "control characters"),
        "invalid-metadata",
    ),
    # Formula injection: a dataset name that a spreadsheet would run if the name were ever exported.
    Bad(
        "name-formula-equals",
        good_csv({"name": "=cmd|' /C calc'!A0"}),
        422,
        ("metadata.name", "must not start with '='", "formula"),
        "invalid-metadata",
    ),
    Bad(
        "name-formula-plus",
        good_csv({"name": "+SUM(1,2)"}),
        422,
        ("metadata.name", "must not start with '+'"),
        "invalid-metadata",
    ),
    Bad(
        "name-formula-minus",
        good_csv({"name": "-2+3+cmd|' /C calc'!A0"}),
        422,
        ("metadata.name", "must not start with '-'"),
        "invalid-metadata",
    ),
    Bad(
        "name-formula-at",
        good_csv({"name": "@SUM(1+1)*cmd|' /C calc'!A0"}),
        422,
        ("metadata.name", "must not start with '@'"),
        "invalid-metadata",
    ),
    Bad(
        "name-formula-after-spaces",
        good_csv({"name": '   =HYPERLINK("http://x")'}),
        422,
        ("metadata.name", "must not start with '='"),
        "invalid-metadata",
    ),
    Bad(
        "name-leading-tab",
        good_csv({"name": "\t=1+1"}),
        422,
        ("metadata.name", "control characters"),
        "invalid-metadata",
    ),
    Bad(
        "name-leading-cr",
        good_csv({"name": "\r=1+1"}),
        422,
        ("metadata.name", "control characters"),
        "invalid-metadata",
    ),
    # -- the form itself ----------------------------------------------------------------------------
    Bad("no-file-field", form(data={"metadata": "{}"}), 422, ("file: Field required",), "invalid-request"),
    Bad("file-as-text-field", form(data={"file": HEADER}), 422, ("file",), "invalid-request"),
    Bad(
        "json-body-instead-of-form",
        raw("POST", "/v1/datasets", b"{}", "application/json"),
        422,
        ("file: Field required",),
        "invalid-request",
    ),
    Bad(
        "urlencoded-body",
        raw("POST", "/v1/datasets", b"file=trial%2Ct", "application/x-www-form-urlencoded"),
        422,
        ("file",),
        "invalid-request",
    ),
    Bad(
        "broken-multipart",
        raw("POST", "/v1/datasets", b"garbage", "multipart/form-data; boundary=zz"),
        400,
        ("Invalid multipart data",),
        "bad-request",
    ),
    Bad(
        "multipart-without-boundary",
        raw("POST", "/v1/datasets", b"garbage", "multipart/form-data"),
        400,
        ("Missing boundary",),
        "bad-request",
    ),
    Bad(
        "too-many-form-fields", form(data={f"f{i}": "x" for i in range(1001)}), 400, ("Too many fields",), "bad-request"
    ),
    # -- path-like file names (the name is only ever a label, but these can't be read either) -------
    Bad(
        "traversal-file-name",
        up(lambda ctx: ctx.csv, "../../etc/passwd", "application/octet-stream"),
        422,
        ("cannot tell the format of this upload",),
        "unsupported-format",
    ),
    Bad(
        "windows-path-file-name",
        up(lambda ctx: ctx.csv, "..\\..\\boot.ini", "application/octet-stream"),
        422,
        ("cannot tell the format", "boot.ini"),
        "unsupported-format",
    ),
    Bad(
        "absolute-exe-file-name",
        up(lambda ctx: ctx.csv, "/usr/bin/evil.exe", "application/x-msdownload"),
        422,
        ("content type 'application/x-msdownload' is not supported",),
        "unsupported-format",
    ),
    # -- oversized bodies -----------------------------------------------------------------------------
    Bad(
        "upload-declared-too-large",
        up(lambda ctx: b"0" * (UPLOAD_LIMIT + 1)),
        413,
        ("over the limit",),
        "content-too-large",
    ),
    Bad(
        "upload-streamed-too-large",
        streamed("/v1/datasets", 33, b"x" * 2**20, "multipart/form-data; boundary=zz"),
        413,
        ("over the limit",),
        "content-too-large",
    ),
    Bad(
        "fit-body-too-large",
        fit({"dataset": "x", "pad": "a" * (2**20 + 1)}),
        413,
        ("over the limit",),
        "content-too-large",
    ),
    Bad(
        "fit-body-streamed-too-large",
        streamed("/v1/fits", 20, b"[" * 100_000, "application/json"),
        413,
        ("over the limit",),
        "content-too-large",
    ),
    # -- fit requests ------------------------------------------------------------------------------
    Bad(
        "fit-not-json",
        raw("POST", "/v1/fits", b"{", "application/json"),
        422,
        ("JSON decode error",),
        "invalid-request",
    ),
    Bad(
        "fit-no-body",
        raw("POST", "/v1/fits", None, "application/json"),
        422,
        ("body: Field required",),
        "invalid-request",
    ),
    Bad("fit-array-body", fit([]), 422, ("valid dictionary",), "invalid-request"),
    Bad(
        "fit-text-plain",
        raw("POST", "/v1/fits", b'{"dataset": "x"}', "text/plain"),
        422,
        ("valid dictionary",),
        "invalid-request",
    ),
    Bad(
        "fit-json-nesting-bomb",
        raw("POST", "/v1/fits", b"[" * DEEP, "application/json"),
        400,
        ("could not be read as JSON",),
        "bad-request",
    ),
    Bad(
        "fit-five-thousand-digit-number",
        raw("POST", "/v1/fits", b'{"dataset": ' + BIG_INT.encode() + b"}", "application/json"),
        400,
        ("could not be read as JSON",),
        "bad-request",
    ),
    Bad("fit-missing-dataset", fit({}), 422, ("dataset: Field required",), "invalid-request"),
    Bad(
        "fit-empty-dataset",
        fit({"dataset": ""}),
        422,
        ("dataset: String should have at least 1 character",),
        "invalid-request",
    ),
    Bad(
        "fit-long-dataset",
        fit({"dataset": "a" * 65}),
        422,
        ("dataset: String should have at most 64",),
        "invalid-request",
    ),
    Bad(
        "fit-dataset-a-number",
        fit({"dataset": 5}),
        422,
        ("dataset: Input should be a valid string",),
        "invalid-request",
    ),
    Bad(
        "fit-unknown-dataset",
        fit({"dataset": "0" * 32}),
        422,
        ("no dataset '" + "0" * 32 + "' in your lab",),
        "unknown-dataset",
    ),
    Bad(
        "fit-traversal-dataset",
        fit({"dataset": "../../etc/passwd"}),
        422,
        ("no dataset '../../etc/passwd'",),
        "unknown-dataset",
    ),
    Bad("fit-nul-dataset", fit({"dataset": "\x00"}), 422, ("no dataset '\\x00' in your lab",), "unknown-dataset"),
    Bad(
        "fit-extra-field",
        fit({"dataset": "$DATASET", "priority": 1}),
        422,
        ("priority: Extra inputs are not permitted",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-options-not-object",
        fit({"dataset": "$DATASET", "options": 5}),
        422,
        ("options",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-particles-text",
        fit({"dataset": "$DATASET", "options": {"particles": "many"}}),
        422,
        ("options.particles",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-particles-huge",
        fit({"dataset": "$DATASET", "options": {"particles": 10**30}}),
        422,
        ("options.particles", "less than or equal to 512"),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-seed-negative",
        fit({"dataset": "$DATASET", "options": {"seed": -1}}),
        422,
        ("options.seed",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-bootstrap-one",
        fit({"dataset": "$DATASET", "options": {"bootstrap": 1}}),
        422,
        ("bootstrap needs 0 or at least 2",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-estimator-unknown",
        fit({"dataset": "$DATASET", "options": {"estimator": "magic"}}),
        422,
        ("options.estimator",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-scoring-prior-samples",
        fit({"dataset": "$DATASET", "options": {"estimator": "prior-samples", "optimizer": "scoring"}}),
        422,
        ("no posterior draws to score",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "fit-fixed-nan",
        raw(
            "POST",
            "/v1/fits",
            lambda ctx: ('{"dataset": "%s", "options": {"fixed": {"gain_v": NaN}}}' % ctx.dataset).encode(),
            "application/json",
        ),
        422,
        ("options.fixed.gain_v=nan is outside the ensemble's prior box",),
        needs_dataset=True,
    ),
    Bad(
        "fit-fixed-infinity",
        raw(
            "POST",
            "/v1/fits",
            lambda ctx: ('{"dataset": "%s", "options": {"start": {"goal_radius": -Infinity}}}' % ctx.dataset).encode(),
            "application/json",
        ),
        422,
        ("options.start.goal_radius=-inf is outside",),
        "invalid-fit-options",
        needs_dataset=True,
    ),
    Bad(
        "fit-fixed-huge",
        fit({"dataset": "$DATASET", "options": {"fixed": {"gain_w": 1e308}}}),
        422,
        ("options.fixed.gain_w=1e+308 is outside",),
        "invalid-fit-options",
        needs_dataset=True,
    ),
    Bad(
        "fit-unknown-theta",
        fit({"dataset": "$DATASET", "options": {"fixed": {"__class__": 1.0}}}),
        422,
        ("unknown parameter '__class__'",),
        "invalid-fit-options",
        needs_dataset=True,
    ),
    Bad(
        "fit-ensemble-traversal",
        fit({"dataset": "$DATASET", "ensemble": "../../etc/passwd"}),
        422,
        ("'../../etc/passwd': use name@alias",),
        "invalid-ensemble-ref",
        needs_dataset=True,
    ),
    Bad(
        "fit-ensemble-unknown",
        fit({"dataset": "$DATASET", "ensemble": "nope@default"}),
        404,
        ("no ensemble alias nope@default",),
        "unknown-ensemble",
        needs_dataset=True,
    ),
    Bad(
        "fit-ensemble-version-unknown",
        fit({"dataset": "$DATASET", "ensemble": "firefly:999999999"}),
        404,
        ("no ensemble version firefly:999999999",),
        "unknown-ensemble",
        needs_dataset=True,
    ),
    # -- query parameters -------------------------------------------------------------------------
    Bad("limit-zero", get("/v1/datasets?limit=0"), 422, ("query.limit",), "invalid-request"),
    Bad(
        "limit-too-big",
        get("/v1/datasets?limit=201"),
        422,
        ("query.limit", "less than or equal to 200"),
        "invalid-request",
    ),
    Bad("limit-text", get("/v1/datasets?limit=all"), 422, ("query.limit", "valid integer"), "invalid-request"),
    Bad("limit-float", get("/v1/fits?limit=1e3"), 422, ("query.limit",), "invalid-request"),
    Bad("offset-negative", get("/v1/datasets?offset=-1"), 422, ("query.offset",), "invalid-request"),
    Bad(
        "offset-past-int64",
        get("/v1/datasets?offset=100000000000000000000"),
        422,
        ("query.offset", "less than or equal to 1000000000"),
        "invalid-request",
    ),
    Bad(
        "fits-offset-past-int64",
        get("/v1/fits?offset=99999999999999999999999"),
        422,
        ("query.offset",),
        "invalid-request",
    ),
    Bad("fits-status-unknown", get("/v1/fits?status=exploded"), 422, ("query.status",), "invalid-request"),
    # -- headers -----------------------------------------------------------------------------------------
    Bad("no-api-key", get("/v1/datasets", key=False), 401, ("X-API-Key",), "unauthorized"),
    Bad("garbage-api-key", with_key("hello"), 401, ("the API key is not valid",), "unauthorized"),
    Bad("unknown-key-id", with_key("irc_0123456789abcdef_" + "s" * 43), 401, ("not valid",), "unauthorized"),
    Bad(
        "wrong-secret",
        with_key(lambda ctx: "_".join(ctx.key.split("_", 2)[:2]) + "_" + "s" * 43),
        401,
        ("not valid",),
        "unauthorized",
    ),
    Bad("nul-in-api-key", with_key("irc_0123456789abcd\x00e_secret"), 401, ("not valid",), "unauthorized"),
    Bad("sql-in-api-key", with_key("irc_' OR 1=1 --_x"), 401, ("not valid",), "unauthorized"),
    Bad("huge-api-key", with_key("irc_" + "a" * 16 + "_" + "x" * 8000), 401, ("not valid",), "unauthorized"),
    Bad("latin1-api-key", with_key("irc_é_x".encode("latin-1")), 401, ("not valid",), "unauthorized"),
    Bad(
        "idempotency-key-too-long",
        fit({"dataset": "x"}, **{"Idempotency-Key": "k" * 201}),
        400,
        ("1–200 printable characters",),
        "invalid-idempotency-key",
    ),
    Bad(
        "idempotency-key-empty",
        fit({"dataset": "x"}, **{"Idempotency-Key": ""}),
        400,
        ("1–200 printable characters",),
        "invalid-idempotency-key",
    ),
    Bad(
        "idempotency-key-control",
        fit({"dataset": "x"}, **{"Idempotency-Key": "a\x7fb"}),
        400,
        ("printable",),
        "invalid-idempotency-key",
    ),
    Bad(
        "idempotency-key-upload-too-long",
        good_csv(**{"Idempotency-Key": "k" * 300}),
        400,
        ("printable",),
        "invalid-idempotency-key",
    ),
    Bad(
        "idempotency-key-reused",
        fit({"dataset": "$DATASET", "options": {"seed": 9}}, **{"Idempotency-Key": "retry-7"}),
        422,
        ("used with a different request",),
        "idempotency-key-reused",
        needs_dataset=True,
        setup=_reuse_idempotency_key,
    ),
    # -- paths -------------------------------------------------------------------------------------------
    Bad("dataset-id-traversal", get("/v1/datasets/..%2F..%2Fetc%2Fpasswd"), 404, ("no route matches",), "not-found"),
    Bad("dataset-id-dots", get("/v1/datasets/%2e%2e"), 404, ("no dataset with that id",), "not-found"),
    Bad("dataset-id-very-long", get("/v1/datasets/" + "a" * 10_000), 404, ("no dataset with that id",), "not-found"),
    Bad("dataset-id-nul", get("/v1/datasets/%00"), 404, ("no dataset with that id",), "not-found"),
    Bad(
        "delete-dataset-backslashes",
        raw("DELETE", "/v1/datasets/..%5C..%5Cwindows"),
        404,
        ("no dataset with that id",),
        "not-found",
    ),
    Bad("fit-id-very-long", get("/v1/fits/" + "f" * 10_000), 404, ("no fit with that id",), "not-found"),
    Bad("cancel-fit-id-nul", raw("POST", "/v1/fits/%00/cancel"), 404, ("no fit with that id",), "not-found"),
    Bad(
        "ensemble-version-past-int32",
        get("/v1/ensembles/firefly/versions/99999999999999999999"),
        422,
        ("path.version", "less than or equal to 2147483647"),
        "invalid-request",
    ),
    Bad("ensemble-ref-traversal", get("/v1/ensembles/..%2F..%2Fetc"), 404, ("no route matches",), "not-found"),
    Bad("ensemble-ref-nul", get("/v1/ensembles/a%00"), 422, ("use name@alias",), "invalid-ensemble-ref"),
    Bad(
        "method-not-allowed",
        raw("PUT", "/v1/datasets", b"{}", "application/json"),
        405,
        ("PUT is not allowed on /v1/datasets",),
        "method-not-allowed",
    ),
    Bad("unknown-route", get("/v1/../../etc/passwd"), 404, ("no route matches",), "not-found"),
    # -- a fit's beliefs: the query, checked before anything is computed ------------------------------
    *(
        Bad(f"beliefs-{name}", beliefs(query), 422, says, slug, needs_dataset=True, setup=_fit_of_dataset)
        for name, query, says, slug in (
            ("format-unknown", "?format=xlsx", ("query.format",), "invalid-request"),
            ("retry-not-a-bool", "?retry=maybe", ("query.retry",), "invalid-request"),
            ("trials-empty-item", "?trials=1,,2", ("without empty items",), "invalid-beliefs-request"),
            ("trials-empty", "?trials=", ("without empty items",), "invalid-beliefs-request"),
            ("trials-nul", "?trials=1,%00", ("printable",), "invalid-beliefs-request"),
            ("trial-id-very-long", "?trials=" + "7" * 101, ("1–100 printable",), "invalid-beliefs-request"),
            ("trials-too-many", "?trials=" + ",".join(["1"] * 1001), ("at most 1000",), "invalid-beliefs-request"),
            ("trials-too-long", "?trials=" + "1" * 8001, ("query.trials", "at most 8000"), "invalid-request"),
            ("trial-unknown", "?trials=1,9999", ("no trial 9999",), "invalid-beliefs-request"),
            ("trial-traversal", "?trials=..%2F..%2Fetc", ("no trial ../../etc",), "invalid-beliefs-request"),
            ("nwb-not-offered", "?format=nwb", ("nwb not offered",), "invalid-beliefs-request"),
        )
    ),
    Bad(
        "beliefs-fit-not-succeeded",
        beliefs("?format=csv"),
        409,
        ("the fit is queued",),
        "fit-not-succeeded",
        needs_dataset=True,
        setup=_queued_fit,
    ),
    Bad("beliefs-fit-id-nul", get("/v1/fits/%00/beliefs"), 404, ("no fit with that id",), "not-found"),
    # -- a fit's experiment design: the grid, checked against the fit's task before anything starts ----
    *(
        Bad(f"{route}-{name}", design(route, query), 422, says, slug, needs_dataset=True, setup=_fit_of_dataset)
        for route in ("design", "design.png")
        for name, query, says, slug in (
            ("distances-empty-item", "?distances=1,,2", ("without empty items",), "invalid-design-request"),
            ("distances-not-numbers", "?distances=1,two", ("'two' is not a number",), "invalid-design-request"),
            ("distances-nul", "?distances=1,%00", ("is not a number",), "invalid-design-request"),
            ("bearings-infinite", "?bearings=-inf", ("not a finite number",), "invalid-design-request"),
            ("distances-outside", "?distances=0.2", ("0.2 m is outside the task's targets",), "invalid-design-request"),
            ("bearings-outside", "?bearings=-90,0", ("-90° is outside",), "invalid-design-request"),
            (
                "too-many-cells",
                "?distances=1,2,3&bearings=" + ",".join(map(str, range(-30, 36, 3))),
                ("66 cells",),
                "invalid-design-request",
            ),
            ("too-many-values", "?bearings=" + ",".join(["0"] * 65), ("at most 64 values",), "invalid-design-request"),
            ("list-too-long", "?distances=" + "1" * 1001, ("query.distances", "at most 1000"), "invalid-request"),
            ("per-candidate-low", "?per_candidate=3", ("query.per_candidate",), "invalid-request"),
            ("per-candidate-text", "?per_candidate=many", ("query.per_candidate",), "invalid-request"),
            ("retry-not-a-bool", "?retry=maybe", ("query.retry",), "invalid-request"),
        )
    ),
    Bad(
        "design-fit-not-succeeded",
        design("design", ""),
        409,
        ("the fit is queued",),
        "fit-not-succeeded",
        needs_dataset=True,
        setup=_queued_fit,
    ),
    Bad(
        "design.png-fit-without-intervals",
        design("design.png", "?distances=1,4"),
        409,
        ("the fit has no intervals",),
        "fit-without-intervals",
        needs_dataset=True,
        setup=_fit_of_dataset,
    ),
    Bad("design-fit-id-nul", get("/v1/fits/%00/design"), 404, ("no fit with that id",), "not-found"),
    Bad(
        "design.png-fit-id-unknown", get(f"/v1/fits/{'0' * 32}/design.png"), 404, ("no fit with that id",), "not-found"
    ),
    Bad("design-fit-id-traversal", get("/v1/fits/..%2F..%2Fdatasets/design"), 404, ("no route matches",), "not-found"),
    # -- a fit's exports (inference data, trials table): the id, the fit's state, what its result has --
    *(
        case
        for route in ("inference-data", "trials.parquet")
        for case in (
            Bad(f"{route}-fit-id-nul", get(f"/v1/fits/%00/{route}"), 404, ("no fit with that id",), "not-found"),
            Bad(f"{route}-fit-id-dots", get(f"/v1/fits/%2e%2e/{route}"), 404, ("no fit with that id",), "not-found"),
            Bad(
                f"{route}-fit-id-unknown",
                get(f"/v1/fits/{'0' * 32}/{route}"),
                404,
                ("no fit with that id",),
                "not-found",
            ),
            Bad(
                f"{route}-fit-id-very-long",
                get(f"/v1/fits/{'f' * 10_000}/{route}"),
                404,
                ("no fit with that id",),
                "not-found",
            ),
            Bad(
                f"{route}-fit-id-traversal",
                get(f"/v1/fits/..%2F..%2Fdatasets/{route}"),
                404,
                ("no route matches",),
                "not-found",
            ),
            Bad(
                f"{route}-fit-not-succeeded",
                export(route),
                409,
                ("the fit is queued",),
                "fit-not-succeeded",
                needs_dataset=True,
                setup=_queued_fit,
            ),
            Bad(
                f"{route}-nothing-to-export",  # a result without per-trial log-likelihoods
                export(route),
                404,
                ("no per-trial log-likelihoods",),
                "export-unavailable",
                needs_dataset=True,
                setup=_fit_of_dataset,
            ),
        )
    ),
    # -- a recovery check of a fit: the replicates bounded, the fit succeeded -------------------------
    *(
        Bad(f"recovery-{name}", recovery(body), 422, says, slug, needs_dataset=True, setup=_fit_of_dataset)
        for name, body, says, slug in (
            ("one-replicate", b'{"replicates": 1}', ("replicates", "greater than or equal to 2"), "invalid-request"),
            ("too-many", b'{"replicates": 101}', ("replicates", "less than or equal to 100"), "invalid-request"),
            ("replicates-huge", b'{"replicates": 1e308}', ("replicates",), "invalid-request"),
            ("replicates-text", b'{"replicates": "many"}', ("replicates",), "invalid-request"),
            ("replicates-null", b'{"replicates": null}', ("replicates",), "invalid-request"),
            ("unknown-field", b'{"replicates": 2, "seed": 1}', ("seed", "Extra inputs are not permitted"), None),
            ("not-json", b'{"replicates": ', ("JSON",), None),
            ("a-list", b"[20]", ("object",), None),
        )
    ),
    Bad(
        "recovery-fit-not-succeeded",
        recovery(b'{"replicates": 2}'),
        409,
        ("the fit is queued",),
        "fit-not-succeeded",
        needs_dataset=True,
        setup=_queued_fit,
    ),
    Bad("recovery-fit-id-nul", raw("POST", "/v1/fits/%00/recovery"), 404, ("no fit with that id",), "not-found"),
    Bad("recovery-id-traversal", get("/v1/recoveries/..%2F..%2Fetc"), 404, (), None),
    Bad("recovery-id-very-long", get("/v1/recoveries/" + "r" * 10_000), 404, ("no recovery with",), "not-found"),
    Bad("recovery-plot-unknown", get("/v1/recoveries/" + "0" * 32 + "/plot"), 404, ("no recovery",), "not-found"),
    Bad("recovery-cancel-unknown", raw("POST", "/v1/recoveries/%00/cancel"), 404, ("no recovery",), "not-found"),
    Bad("recoveries-limit-zero", get("/v1/recoveries?limit=0"), 422, ("query.limit",), "invalid-request"),
    Bad("recoveries-status-unknown", get("/v1/recoveries?status=lost"), 422, ("query.status",), "invalid-request"),
    # -- a cross-validation of a fit: the folds bounded (by the fit's trials too), the fit succeeded -----
    *(
        Bad(f"crossval-{name}", cross_validation(body), 422, says, slug, needs_dataset=True, setup=_fit_of_dataset)
        for name, body, says, slug in (
            ("one-fold", b'{"folds": 1}', ("folds", "greater than or equal to 2"), "invalid-request"),
            ("too-many", b'{"folds": 21}', ("folds", "less than or equal to 20"), "invalid-request"),
            ("folds-huge", b'{"folds": 1e308}', ("folds",), "invalid-request"),
            ("folds-text", b'{"folds": "many"}', ("folds",), "invalid-request"),
            ("seed-negative", b'{"folds": 2, "seed": -1}', ("seed",), "invalid-request"),
            ("unknown-field", b'{"folds": 2, "replicates": 1}', ("replicates", "Extra inputs are not permitted"), None),
            ("not-json", b'{"folds": ', ("JSON",), None),
            ("a-list", b"[5]", ("object",), None),
        )
    ),
    Bad(
        "crossval-fit-not-succeeded",
        cross_validation(b'{"folds": 2}'),
        409,
        ("the fit is queued",),
        "fit-not-succeeded",
        needs_dataset=True,
        setup=_queued_fit,
    ),
    Bad(
        "crossval-fit-id-nul", raw("POST", "/v1/fits/%00/cross-validation"), 404, ("no fit with that id",), "not-found"
    ),
    Bad(
        "crossval-id-very-long",
        get("/v1/cross-validations/" + "c" * 10_000),
        404,
        ("no cross-validation with",),
        "not-found",
    ),
    Bad(
        "crossval-cancel-unknown",
        raw("POST", "/v1/cross-validations/%00/cancel"),
        404,
        ("no cross-validation",),
        "not-found",
    ),
    Bad("crossvals-limit-zero", get("/v1/cross-validations?limit=0"), 422, ("query.limit",), "invalid-request"),
    # -- a group fit of a dataset's subjects: the model, the fixed values and the data checked ------------
    *(
        Bad(f"group-fit-{name}", group_fit(body), 422, says, slug, needs_dataset=True)
        for name, body, says, slug in (
            (
                "one-subject",
                b'{"dataset": "$DATASET"}',
                ("at least two subjects", "no subject column"),
                "invalid-group-fit",
            ),
            ("unknown-dataset", b'{"dataset": "' + b"0" * 32 + b'"}', ("no dataset",), "unknown-dataset"),
            ("no-dataset", b'{"model": {}}', ("dataset: Field required",), "invalid-request"),
            (
                "role-unknown",
                b'{"dataset": "$DATASET", "model": {"roles": {"gain_v": "wobbly"}}}',
                ("model.roles.gain_v",),
                "invalid-request",
            ),
            (
                "component-unknown",
                b'{"dataset": "$DATASET", "model": {"roles": {"__class__": "fixed"}}}',
                ("model.roles.__class__: unknown component '__class__'",),
                "invalid-group-fit",
            ),
            (
                "effects-not-a-list",
                b'{"dataset": "$DATASET", "model": {"effects": "gain_v"}}',
                ("model.effects",),
                "invalid-request",
            ),
            (
                "fixed-nan",
                b'{"dataset": "$DATASET", "model": {"roles": {"gain_w": "fixed"}}, "fixed": {"gain_w": NaN}}',
                ("fixed.gain_w=nan is outside the ensemble's prior box",),
                "invalid-group-fit",
            ),
            (
                "fixed-not-fixed",
                b'{"dataset": "$DATASET", "fixed": {"gain_w": 1.5}}',
                ("gain_w is random",),
                "invalid-group-fit",
            ),
            (
                "options-fixed",
                b'{"dataset": "$DATASET", "options": {"fixed": {"gain_w": 1.5}}}',
                ("options.fixed",),
                "invalid-group-fit",
            ),
            (
                "unknown-field",
                b'{"dataset": "$DATASET", "shrink": true}',
                ("shrink", "Extra inputs are not permitted"),
                None,
            ),
            ("not-json", b'{"dataset": ', ("JSON",), None),
            ("a-list", b'["$DATASET"]', ("object",), None),
        )
    ),
    *(
        Bad(f"group-fit-{name}", group_fit(body), 422, says, "invalid-group-fit", setup=_group_dataset)
        for name, body, says in (
            (
                "effects-twice",
                b'{"dataset": "$DATASET", "model": {"effects": ["gain_v", "gain_v"]}}',
                ("effects: a component is named twice",),
            ),
            (
                "effect-fixed",
                b'{"dataset": "$DATASET", "model": {"roles": {"gain_v": "fixed"}, "effects": ["gain_v"]}}',
                ("gain_v is fixed",),
            ),
            (
                "reference-unknown",
                b'{"dataset": "$DATASET", "model": {"effects": ["gain_v"], "reference": "dusk"}}',
                ("no condition 'dusk'",),
            ),
            (
                "effects-by-subject",
                b'{"dataset": "$DATASET", "model": {"effects": ["gain_v"]}, "condition_column": false}',
                ("condition_column is false",),
            ),
            (
                "fixed-outside-box",
                b'{"dataset": "$DATASET", "model": {"roles": {"goal_radius": "fixed"}}, '
                b'"fixed": {"goal_radius": 1e308}}',
                ("fixed.goal_radius=1e+308 is outside",),
            ),
            ("no-intervals", b'{"dataset": "$DATASET", "options": {"uncertainty": false}}', ("options.uncertainty",)),
        )
    ),
    Bad("group-fit-id-traversal", get("/v1/group-fits/..%2F..%2Fetc"), 404, (), None),
    Bad("group-fit-id-very-long", get("/v1/group-fits/" + "g" * 10_000), 404, ("no group fit with",), "not-found"),
    Bad("group-fit-plot-unknown", get("/v1/group-fits/" + "0" * 32 + "/plot"), 404, ("no group fit",), "not-found"),
    Bad("group-fit-cancel-nul", raw("POST", "/v1/group-fits/%00/cancel"), 404, ("no group fit",), "not-found"),
    Bad("group-fits-limit-zero", get("/v1/group-fits?limit=0"), 422, ("query.limit",), "invalid-request"),
    Bad("group-fits-status-unknown", get("/v1/group-fits?status=lost"), 422, ("query.status",), "invalid-request"),
    # -- admin: keys and the audit trail ---------------------------------------------------------------
    Bad("admin-keys-lab-key", get("/v1/admin/keys"), 403, ("needs an admin key",), "forbidden"),
    Bad(
        "admin-create-key-lab-key",
        raw("POST", "/v1/admin/keys", b'{"lab": "mine", "admin": true}', "application/json"),
        403,
        ("needs an admin key",),
        "forbidden",
    ),
    Bad("admin-revoke-lab-key", raw("POST", "/v1/admin/keys/0123456789abcdef/revoke"), 403, ("admin",), "forbidden"),
    Bad("admin-audit-no-key", get("/v1/admin/audit", key=False), 401, ("X-API-Key",), "unauthorized"),
    Bad(
        "admin-revoke-unknown",
        raw("POST", "/v1/admin/keys/0123456789abcdef/revoke"),
        404,
        ("no API key '0123456789abcdef'",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-revoke-nul",
        raw("POST", "/v1/admin/keys/%00/revoke"),
        404,
        ("no API key",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-rotate-very-long-id",
        raw("POST", "/v1/admin/keys/" + "f" * 10_000 + "/rotate"),
        404,
        ("no API key",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-revoke-twice",
        _lab_key_path("revoke"),
        409,
        ("already revoked",),
        "key-revoked",
        setup=_as_admin_with_revoked_lab_key,
    ),
    Bad(
        "admin-rotate-revoked",
        _lab_key_path("rotate"),
        409,
        ("is revoked",),
        "key-revoked",
        setup=_as_admin_with_revoked_lab_key,
    ),
    Bad(
        "admin-rotate-grace-negative",
        raw("POST", "/v1/admin/keys/0123456789abcdef/rotate", b'{"grace_seconds": -1}', "application/json"),
        422,
        ("grace_seconds", "greater than or equal to 0"),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-rotate-grace-past-int64",
        raw(
            "POST",
            "/v1/admin/keys/0123456789abcdef/rotate",
            b'{"grace_seconds": 1' + b"0" * 30 + b"}",
            "application/json",
        ),
        422,
        ("grace_seconds",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-rotate-grace-text",
        raw("POST", "/v1/admin/keys/0123456789abcdef/rotate", b'{"grace_seconds": "1h"}', "application/json"),
        422,
        ("grace_seconds",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-rotate-unknown-field",
        raw("POST", "/v1/admin/keys/0123456789abcdef/rotate", b'{"secret": "mine"}', "application/json"),
        422,
        ("secret",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-create-key-no-lab",
        raw("POST", "/v1/admin/keys", b"{}", "application/json"),
        422,
        ("lab",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-create-key-blank-lab",
        raw("POST", "/v1/admin/keys", b'{"lab": "   "}', "application/json"),
        422,
        ("1–200 printable characters",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-create-key-nul-lab",
        raw("POST", "/v1/admin/keys", b'{"lab": "a\\u0000b"}', "application/json"),
        422,
        ("1–200 printable characters",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-create-key-long-lab",
        raw("POST", "/v1/admin/keys", ('{"lab": "%s"}' % ("l" * 201)).encode(), "application/json"),
        422,
        ("lab", "at most 200 characters"),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-create-key-admin-text",
        raw("POST", "/v1/admin/keys", b'{"lab": "x", "admin": "sure"}', "application/json"),
        422,
        ("admin",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-create-key-not-json",
        raw("POST", "/v1/admin/keys", b"lab=x", "application/json"),
        422,
        ("JSON decode error",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-keys-lab-nul",
        get("/v1/admin/keys?lab=%00"),
        404,
        ("no lab named",),
        "not-found",
        setup=_as_admin,
    ),
    Bad("admin-keys-lab-empty", get("/v1/admin/keys?lab="), 422, ("query.lab",), "invalid-request", setup=_as_admin),
    Bad(
        "admin-audit-action-nul",
        get("/v1/admin/audit?action=key%00"),
        422,
        ("query.action",),
        "invalid-request",
        setup=_as_admin,
    ),
    Bad(
        "admin-audit-unknown-lab",
        get("/v1/admin/audit?lab=nobody"),
        404,
        ("no lab named 'nobody'",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-audit-offset-past-int64",
        get("/v1/admin/audit?offset=99999999999999999999"),
        422,
        ("query.offset",),
        "invalid-request",
        setup=_as_admin,
    ),
    # -- purge (DELETE …?purge=true) -----------------------------------------------------------------
    Bad(
        "purge-not-a-bool",
        delete("/v1/datasets/$DATASET?purge=soon"),
        422,
        ("query.purge",),
        "invalid-request",
        needs_dataset=True,
    ),
    Bad(
        "purge-fit-not-a-bool",
        delete("/v1/fits/$FIT?purge=2"),
        422,
        ("query.purge",),
        "invalid-request",
        needs_dataset=True,
        setup=_queued_fit,
    ),
    Bad(
        "purge-dataset-unknown",
        delete("/v1/datasets/0123456789abcdef0123456789abcdef?purge=true"),
        404,
        ("no dataset with that id",),
        "not-found",
    ),
    Bad("purge-dataset-nul", delete("/v1/datasets/%00?purge=true"), 404, ("no dataset with that id",), "not-found"),
    Bad("purge-dataset-dots", delete("/v1/datasets/%2e%2e?purge=true"), 404, ("no dataset with that id",), "not-found"),
    Bad(
        "purge-dataset-traversal",
        delete("/v1/datasets/..%2F..%2Fartifacts?purge=true"),
        404,
        ("no route matches",),
        "not-found",
    ),
    Bad("purge-fit-very-long", delete("/v1/fits/" + "f" * 10_000 + "?purge=true"), 404, ("no fit",), "not-found"),
    Bad("purge-fit-nul", delete("/v1/fits/%00?purge=true"), 404, ("no fit with that id",), "not-found"),
    Bad(
        "purge-dataset-as-fit",
        delete("/v1/fits/$DATASET?purge=true"),
        404,
        ("no fit with that id",),
        "not-found",
        needs_dataset=True,
    ),
    Bad(
        "purge-running-fit-waits",
        delete("/v1/datasets/$DATASET?purge=true"),
        409,
        ("still hold a worker", "send the same request again"),
        "purge-waits",
        needs_dataset=True,
        setup=_running_fit,
    ),
    Bad(
        "purge-running-fit-itself-waits",
        delete("/v1/fits/$FIT?purge=true"),
        409,
        ("still hold a worker",),
        "purge-waits",
        needs_dataset=True,
        setup=_running_fit,
    ),
    # -- quotas ---------------------------------------------------------------------------------------
    Bad("quotas-no-key", raw("GET", "/v1/quotas", key=False), 401, ("X-API-Key",), "unauthorized"),
    Bad("admin-quotas-lab-key", get("/v1/admin/labs/lab-a/quotas"), 403, ("needs an admin key",), "forbidden"),
    Bad(
        "admin-set-quotas-lab-key",
        put_quotas("lab-a", b'{"max_active_jobs": 1000000}'),
        403,
        ("needs an admin key",),
        "forbidden",
    ),
    Bad(
        "admin-quotas-unknown-lab",
        get("/v1/admin/labs/nobody/quotas"),
        404,
        ("no lab named 'nobody'",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-quotas-lab-nul",
        get("/v1/admin/labs/lab%00a/quotas"),
        404,
        ("no lab with that name or id",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-quotas-lab-very-long",
        get("/v1/admin/labs/" + "l" * 10_000 + "/quotas"),
        404,
        ("no lab with that name or id",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-quotas-lab-traversal",
        get("/v1/admin/labs/..%2F..%2Fkeys/quotas"),
        404,
        ("no route matches",),
        "not-found",
        setup=_as_admin,
    ),
    Bad(
        "admin-set-quotas-unknown-lab",
        put_quotas("nobody", b"{}"),
        404,
        ("no lab named 'nobody'",),
        "not-found",
        setup=_as_admin,
    ),
    *(
        Bad(f"admin-set-quotas-{name}", put_quotas("lab-a", body), 422, says, slug, setup=_as_admin)
        for name, body, says, slug in (
            ("negative", b'{"max_active_jobs": -1}', ("max_active_jobs", "greater than or equal to 0"), None),
            ("past-bound", b'{"max_stored_bytes": 1152921504606846976}', ("max_stored_bytes", "less than"), None),
            ("text", b'{"max_running_jobs": "many"}', ("max_running_jobs", "valid integer"), None),
            ("numeric-text", b'{"max_running_jobs": "3"}', ("max_running_jobs", "valid integer"), None),
            ("bool", b'{"max_running_jobs": true}', ("max_running_jobs", "valid integer"), None),
            ("float", b'{"max_active_jobs": 2.5}', ("max_active_jobs", "valid integer"), None),
            ("unknown-quota", b'{"max_jobs": 3}', ("max_jobs", "Extra inputs"), None),
            ("not-an-object", b"[1, 2]", ("body",), None),
            ("nul-key", b'{"max_active_jobs\\u0000": 1}', ("Extra inputs",), None),
        )
    ),
    Bad(
        "admin-set-quotas-five-thousand-digits",
        put_quotas("lab-a", b'{"max_active_jobs": ' + BIG_INT.encode() + b"}"),
        400,
        ("could not be read as JSON", "too many digits"),
        setup=_as_admin,
    ),
]

# The handful that also run on PostgreSQL: where its stricter types and text reach further.
ON_POSTGRES = {
    "purge-dataset-nul",
    "purge-running-fit-waits",
    "admin-quotas-lab-nul",
    "admin-set-quotas-past-bound",
    "beliefs-trials-nul",
    "design-distances-nul",
    "inference-data-fit-id-nul",
    "trials.parquet-fit-id-unknown",
    "dataset-id-nul",
    "cancel-fit-id-nul",
    "fit-nul-dataset",
    "nul-in-api-key",
    "offset-past-int64",
    "ensemble-version-past-int32",
    "idempotency-key-reused",
    "nan-cell",
    "name-formula-equals",
    "dataset-id-very-long",
    "admin-revoke-nul",
    "admin-create-key-nul-lab",
    "admin-keys-lab-nul",
    "admin-audit-action-nul",
    "admin-revoke-twice",
}
