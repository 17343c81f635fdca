"""Soak benchmark of the service: the stack of benchmarks.service (a real API process over
PostgreSQL + Redis with two real workers) under steady traffic for many minutes, to find what only
time shows: memory that grows, latency that drifts, jobs lost or run twice.

    python -m benchmarks.soak [--minutes M] [--window W] [--clients C] [--interval I]
                              [--upload-every S] [--max-pending P] [--drain D] [--no-training]

The traffic, for `--minutes` (default 30): an upload of a small simulated dataset every
`--upload-every` seconds (default 5), each followed by a small fit (benchmarks.service's small
options, so fits finish) while fewer than `--max-pending` (4) submitted fits are unfinished, so the
queue stays bounded whatever the machine's speed; `--clients` clients (10) polling the lab's
datasets, fits, the latest upload, the latest fit and a finished fit's result, each with a think
time uniform in [0.5, 1.5] × `--interval` (1 s); a watcher following each unfinished job until it
ends; and one small training (the smallest real training of the tests: one network, 400 updates)
started near the beginning.

Every `--window` minutes (default 5, or a sixth of a run shorter than 30 minutes) a row: latency
p50/p95/p99 of GETs and of POSTs, requests, 5xx responses, other errors, and the resident memory
(VmRSS, MiB) of the API and of each worker, each with all its children (uvicorn workers, ingest
processes, Celery's prefork children): the last sample of the window and the window's largest
(sampled every few seconds). After the traffic the jobs get `--drain` seconds (600) to end; then
the jobs table says which submitted jobs never ended (lost) and which ran more than once
(attempts > 1: duplicated), or which were created without being submitted.

Targets: 0 lost and 0 duplicated jobs, 0 5xx, GET p99 ≤ 100 ms in every window, and each
process's RSS (its window maximum) grown by ≤ 10 % from the window containing minute 10 (the first
window, in a run shorter than 10 minutes) to the last window. Progress goes to stderr; the last line
of output is one JSON object. Needs the PostgreSQL and Redis of this machine
(IRC_TEST_POSTGRES_URL / IRC_TEST_REDIS_URL, as the tests).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import re
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import create_engine, text

from benchmarks.service import SMALL_FIT_OPTIONS, Stack, _quantiles, _small_datasets

TERMINAL = ("succeeded", "failed", "cancelled")
# The smallest training the tests run for real (tests/app/services/test_registry.py's SMALL): one
# network of the quick preset, 400 updates.
SMALL_TRAINING = {
    "name": "firefly",
    "preset": "quick",
    "members": 1,
    "overrides": {
        "n_envs": 32,
        "total_updates": 400,
        "bc_updates": 300,
        "critic_warmup_updates": 100,
        "eval_every": 100,
        "eval_episodes": 64,
        "checkpoint_every": 100,
    },
}
GROWTH_LIMIT = 0.10
GET_P99_LIMIT_MS = 100.0
_ID = re.compile(r"/[0-9a-f]{32}(?=/|$)")


def route(url: str) -> str:
    """The URL as its route: no query, ids as {id}."""
    return _ID.sub("/{id}", url.split("?", 1)[0])


def progress(message: str) -> None:
    print(f"[soak {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def tree_rss_mib(root_pid: int) -> tuple[float, int]:
    """(VmRSS in MiB summed over the process and all its children, number of processes). The
    stack starts each process in its own session, so its children are the processes of that
    session; a process that ends while it is read counts for nothing."""
    total_kb, count = 0, 0
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            stat = Path(entry.path, "stat").read_text()
            session = int(stat.rsplit(")", 1)[1].split()[3])  # after the command: state ppid pgrp session
            if session != root_pid:
                continue
            for line in Path(entry.path, "status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total_kb += int(line.split()[1])
                    count += 1
                    break
        except (OSError, ValueError, IndexError):
            continue
    return total_kb / 1024, count


def window_edges(minutes: float, window: float) -> list[float]:
    """Window boundaries in minutes from the start of the traffic: 0, W, 2W, …, minutes."""
    n = max(1, math.ceil(minutes / window - 1e-9))
    return [min(k * window, minutes) for k in range(n)] + [minutes]


def baseline_window(edges: list[float]) -> int:
    """The window containing minute 10, or the first one for a run shorter than 10 minutes."""
    for k in range(len(edges) - 1):
        if edges[k] <= 10 < edges[k + 1]:
            return k
    return 0 if edges[-1] < 10 else len(edges) - 2


class Soak:
    def __init__(self, stack: Stack, args: argparse.Namespace, uploads: list[bytes]):
        self.stack, self.args, self.uploads = stack, args, uploads
        self.admin_key = stack.new_key(admin=True)
        self.names = ["api"] + [f"worker-{k}" for k in range(1, len(stack.procs))]
        self.edges = window_edges(args.minutes, args.window)
        self.records: list[tuple[float, str, float, int | None, str | None]] = []  # t, method, s, status, error
        self.rss: list[tuple[float, dict[str, tuple[float, int]]]] = []  # t, name → (MiB, processes)
        self.rows: list[dict] = []
        self.jobs: dict[str, dict] = {}  # id → {"kind", "status", "submitted_at"}
        self.datasets: list[str] = []
        self.latest_fit: str | None = None
        self.finished_fit: str | None = None
        self.fits_skipped = 0
        self.t0 = self.drain_s = 0.0

    # -- the traffic -----------------------------------------------------------------------------

    async def call(self, client: httpx.AsyncClient, method: str, url: str, **kw: Any) -> httpx.Response | None:
        t = time.perf_counter()
        try:
            r = await client.request(method, url, **kw)
            status, error = r.status_code, None if r.status_code < 400 else f"HTTP {r.status_code}"
        except httpx.HTTPError as e:
            r, status, error = None, None, type(e).__name__
        if error is not None:
            error = f"{method} {route(url)}: {error}"
        self.records.append((time.monotonic() - self.t0, method, time.perf_counter() - t, status, error))
        return r

    def unfinished(self, kind: str) -> list[str]:
        return [j for j, v in self.jobs.items() if v["kind"] == kind and v["status"] not in TERMINAL]

    async def poller(self, client: httpx.AsyncClient, i: int, stop: float) -> None:
        think = random.Random(i)  # the same draws every run
        await asyncio.sleep(self.args.interval * i / self.args.clients)  # spread over one interval
        k = i
        while time.monotonic() < stop:
            urls = ["/v1/datasets?limit=20", "/v1/fits?limit=20"]
            urls += [f"/v1/datasets/{self.datasets[-1]}"] if self.datasets else []
            urls += [f"/v1/fits/{self.latest_fit}"] if self.latest_fit else []
            urls += [f"/v1/fits/{self.finished_fit}"] if self.finished_fit else []  # with its result
            await self.call(client, "GET", urls[k % len(urls)])
            k += 1
            await asyncio.sleep(self.args.interval * think.uniform(0.5, 1.5))

    async def uploader(self, client: httpx.AsyncClient, stop: float) -> None:
        k = 0
        while time.monotonic() < stop:
            content = self.uploads[k % len(self.uploads)]
            r = await self.call(client, "POST", "/v1/datasets", files={"file": (f"soak-{k}.csv", content, "text/csv")})
            k += 1
            if r is not None and r.status_code in (200, 201):
                self.datasets.append(r.json()["id"])
                if len(self.unfinished("fit")) < self.args.max_pending:
                    f = await self.call(
                        client, "POST", "/v1/fits", json={"dataset": self.datasets[-1], "options": SMALL_FIT_OPTIONS}
                    )
                    if f is not None and f.status_code == 202:
                        self.latest_fit = f.json()["id"]
                        self.jobs[self.latest_fit] = {"kind": "fit", "status": "queued", "submitted_at": time.time()}
                else:
                    self.fits_skipped += 1
            await asyncio.sleep(self.args.upload_every)

    async def trainer(self, client: httpx.AsyncClient) -> None:
        await asyncio.sleep(min(10.0, self.args.minutes * 60 / 20))  # near the beginning
        r = await self.call(
            client, "POST", "/v1/admin/ensembles", json=SMALL_TRAINING, headers={"X-API-Key": self.admin_key}
        )
        if r is not None and r.status_code == 202:
            self.jobs[r.json()["id"]] = {"kind": "train", "status": "queued", "submitted_at": time.time()}
            progress(f"training {r.json()['id']} submitted")

    async def watch(self, client: httpx.AsyncClient, until: Callable[[], bool]) -> None:
        """Follow every unfinished job (as a lab's script does) until until() is true."""
        while not until():
            for job_id, job in list(self.jobs.items()):
                if job["status"] in TERMINAL:
                    continue
                if job["kind"] == "train":
                    url, headers = f"/v1/admin/trainings/{job_id}", {"X-API-Key": self.admin_key}
                else:
                    url, headers = f"/v1/fits/{job_id}", {}
                r = await self.call(client, "GET", url, headers=headers)
                if r is not None and r.status_code == 200:
                    job["status"] = r.json()["status"]
                    if job["status"] in TERMINAL:
                        progress(f"{job['kind']} {job_id} {job['status']}")
                    if job["kind"] == "fit" and job["status"] == "succeeded":
                        self.finished_fit = job_id
            await asyncio.sleep(2.0)

    # -- the measurements ------------------------------------------------------------------------

    def sample_rss(self) -> dict[str, tuple[float, int]]:
        return {name: tree_rss_mib(p.pid) for name, p in zip(self.names, self.stack.procs)}

    async def sampler(self, stop: float) -> None:
        every = min(5.0, self.args.window * 60 / 4)
        while True:
            sample = await asyncio.to_thread(self.sample_rss)
            self.rss.append((time.monotonic() - self.t0, sample))
            if time.monotonic() >= stop:
                return
            await asyncio.sleep(min(every, max(0.0, stop - time.monotonic())))

    def row(self, k: int) -> dict:
        lo, hi = self.edges[k] * 60, self.edges[k + 1] * 60
        last = k == len(self.edges) - 2
        inside = [r for r in self.records if lo <= r[0] < hi or (last and r[0] >= hi)]
        samples = [s for t, s in self.rss if lo <= t < hi or (last and t >= hi)]
        rss = {
            name: {
                "end_mib": round(samples[-1][name][0], 1),
                "max_mib": round(max(s[name][0] for s in samples), 1),
                "processes": samples[-1][name][1],
            }
            for name in self.names
            if samples
        }
        return {
            "window": k,
            "from_min": round(self.edges[k], 3),
            "to_min": round(self.edges[k + 1], 3),
            "requests": len(inside),
            "5xx": sum(1 for r in inside if r[3] is not None and r[3] >= 500),
            "errors": sum(1 for r in inside if r[4] is not None),
            "get": _quantiles([r[2] for r in inside if r[1] == "GET"]),
            "post": _quantiles([r[2] for r in inside if r[1] == "POST"]),
            "rss": rss,
        }

    async def rows_as_they_close(self) -> None:
        for k in range(len(self.edges) - 1):
            await asyncio.sleep(max(0.0, self.t0 + self.edges[k + 1] * 60 - time.monotonic()))
            await asyncio.sleep(0.2)  # the window's last sample and requests
            row = self.row(k)
            get, rss = row["get"], ", ".join(f"{n} {v['max_mib']:.0f}" for n, v in row["rss"].items())
            progress(
                f"window {k} ({row['from_min']:.2f}-{row['to_min']:.2f} min): {row['requests']} requests, "
                f"{row['5xx']} 5xx, GET p99 {get.get('p99_ms', float('nan')):.1f} ms, RSS MiB {rss}"
            )

    async def run(self) -> None:
        limits = httpx.Limits(max_connections=self.args.clients + 8, max_keepalive_connections=self.args.clients + 8)
        headers = {"X-API-Key": self.stack.key}
        async with httpx.AsyncClient(base_url=self.stack.base, headers=headers, timeout=60, limits=limits) as client:
            self.t0 = time.monotonic()
            stop = self.t0 + self.args.minutes * 60
            tasks = [self.poller(client, i, stop) for i in range(self.args.clients)]
            tasks += [self.uploader(client, stop), self.sampler(stop), self.rows_as_they_close()]
            tasks += [self.watch(client, lambda: time.monotonic() >= stop)]
            if self.args.training:
                tasks.append(self.trainer(client))
            await asyncio.gather(*tasks)
            self.rows = [self.row(k) for k in range(len(self.edges) - 1)]  # every record in
            t_drain = time.monotonic()
            deadline = t_drain + self.args.drain
            progress(f"traffic over; {sum(1 for j in self.jobs.values() if j['status'] not in TERMINAL)} jobs to end")
            await self.watch(
                client,
                lambda: time.monotonic() >= deadline or all(j["status"] in TERMINAL for j in self.jobs.values()),
            )
            self.drain_s = time.monotonic() - t_drain

    # -- the verdict -----------------------------------------------------------------------------

    def job_rows(self) -> list[dict]:
        engine = create_engine(self.stack.env["IRC_DATABASE_URL"])
        try:
            with engine.connect() as c:
                rows = c.execute(
                    text(
                        "SELECT id, kind, parent_id, status, attempts, result IS NOT NULL AS has_result, error, "
                        "EXTRACT(EPOCH FROM finished_at - created_at) AS wall_s FROM jobs"
                    )
                )
                return [dict(r._mapping) for r in rows]
        finally:
            engine.dispose()

    def report(self) -> dict:
        rows = self.job_rows()
        by_id = {r["id"]: r for r in rows}
        submitted = set(self.jobs)
        ours = [r for r in rows if r["id"] in submitted or r["parent_id"] in submitted]
        lost = sorted(j for j in submitted if j not in by_id or by_id[j]["status"] not in TERMINAL)
        duplicated = sorted(r["id"] for r in ours if r["attempts"] > 1)
        unexpected = sorted(r["id"] for r in rows if r["id"] not in submitted and r["parent_id"] not in submitted)
        # A job that succeeded has its result; one that did not has none (a run that wrote twice, or
        # wrote for a run that then failed, shows here).
        mismatched = sorted(
            r["id"] for r in ours if r["kind"] in ("fit", "train") and r["has_result"] != (r["status"] == "succeeded")
        )
        statuses = [by_id[j]["status"] if j in by_id else "missing" for j in submitted]
        kinds: dict[str, dict[str, int]] = {}
        for j in submitted:
            per = kinds.setdefault(self.jobs[j]["kind"], {"submitted": 0})
            per["submitted"] += 1
            status = by_id[j]["status"] if j in by_id else "missing"
            per[status] = per.get(status, 0) + 1
        fit_walls = [by_id[j]["wall_s"] for j in submitted if j in by_id and by_id[j]["kind"] == "fit"]
        trainings = [by_id[j] for j in submitted if j in by_id and by_id[j]["kind"] == "train"]
        error_kinds: dict[str, int] = {}  # "GET /v1/fits/{id}: HTTP 503", …: what went wrong, not only how often
        for r in self.records:
            if r[4] is not None:
                error_kinds[r[4]] = error_kinds.get(r[4], 0) + 1
        gets = [r[2] for r in self.records if r[1] == "GET"]
        posts = [r[2] for r in self.records if r[1] == "POST"]
        base = baseline_window(self.edges)
        growth = {}
        for name in self.names:
            first, last = self.rows[base]["rss"].get(name), self.rows[-1]["rss"].get(name)
            growth[name] = (last["max_mib"] - first["max_mib"]) / first["max_mib"] if first and last else None
        report = {
            "requests": len(self.records),
            "5xx": sum(1 for r in self.records if r[3] is not None and r[3] >= 500),
            "errors": sum(1 for r in self.records if r[4] is not None),
            "error_kinds": error_kinds,
            "get": _quantiles(gets),
            "post": _quantiles(posts),
            "uploads": len(self.datasets),
            "fits_skipped_while_pending": self.fits_skipped,
            "windows": self.rows,
            "jobs": {
                "submitted": len(submitted),
                "finished": sum(s in TERMINAL for s in statuses),
                "succeeded": statuses.count("succeeded"),
                "failed": statuses.count("failed"),
                "cancelled": statuses.count("cancelled"),
                "lost": len(lost),
                "duplicated": len(duplicated),
                "unexpected": len(unexpected),
                "result_mismatch": len(mismatched),
                "by_kind": kinds,
            },
            "lost_jobs": lost,
            "duplicated_jobs": duplicated,
            "unexpected_jobs": unexpected,
            "failed_jobs": [
                {"id": r["id"], "kind": r["kind"], "error": (r["error"] or {}).get("detail")}
                for r in ours
                if r["status"] == "failed"
            ],
            # from submission to the end, the wait in the queue included
            "fit_turnaround_s": _seconds([float(w) for w in fit_walls if w is not None]),
            "trainings": [{"id": t["id"], "status": t["status"], "wall_s": _float(t["wall_s"])} for t in trainings],
            "drain_s": self.drain_s,
            "rss_baseline_window": base,
            "rss_growth": growth,
        }
        report["targets"] = {
            "zero_lost_or_duplicated_jobs": not (lost or duplicated or unexpected or mismatched),
            "zero_5xx": report["5xx"] == 0,
            "get_p99_le_100ms_every_window": all(
                row["get"].get("p99_ms", 0.0) <= GET_P99_LIMIT_MS for row in self.rows
            ),
            "rss_growth_le_10pct": all(g is not None and g <= GROWTH_LIMIT for g in growth.values()),
        }
        return report


def _float(x: Any) -> float | None:
    return None if x is None else float(x)


def _seconds(xs: list[float]) -> dict:
    q = _quantiles(xs)  # in ms: back to seconds
    return {k.replace("_ms", "_s"): (v / 1000 if k.endswith("_ms") else v) for k, v in q.items()}


def positive(kind: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse(value: str) -> Any:
        x = kind(value)
        if x <= 0:
            raise argparse.ArgumentTypeError(f"must be positive, not {value}")
        return x

    return parse


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=positive(float), default=30.0, help="minutes of traffic (default 30)")
    parser.add_argument(
        "--window", type=positive(float), default=None, help="minutes per row (default 5, or minutes / 6 if less)"
    )
    parser.add_argument("--clients", type=positive(int), default=10, help="polling clients")
    parser.add_argument("--interval", type=positive(float), default=1.0, help="mean think time of a client (s)")
    parser.add_argument("--upload-every", type=positive(float), default=5.0, help="seconds between uploads")
    parser.add_argument("--upload-trials", type=positive(int), default=20, help="trials of each upload")
    parser.add_argument("--max-pending", type=positive(int), default=4, help="unfinished fits before fits pause")
    parser.add_argument("--drain", type=positive(float), default=600.0, help="seconds for the jobs to end afterwards")
    parser.add_argument("--api-processes", type=positive(int), default=2, help="uvicorn worker processes of the API")
    parser.add_argument("--no-training", dest="training", action="store_false", help="no training during the soak")
    args = parser.parse_args(argv)
    if args.window is None:
        args.window = min(5.0, args.minutes / 6)
    if args.window > args.minutes:
        parser.error(f"--window ({args.window} min) is longer than --minutes ({args.minutes})")
    report: dict = {
        "benchmark": "soak",
        "minutes": args.minutes,
        "window_minutes": args.window,
        "clients": args.clients,
        "interval_s": args.interval,
        "upload_every_s": args.upload_every,
        "upload_trials": args.upload_trials,
        "max_pending_fits": args.max_pending,
        "fit_options": SMALL_FIT_OPTIONS,
        "with_training": args.training,
        "api_processes": args.api_processes,
        "workers": 2,
        "database": "postgresql",
        "broker": "redis",
        "cpus": os.cpu_count(),
        "load_average_before": os.getloadavg(),  # the machine is shared: a busy one says why numbers moved
    }
    progress("simulating the uploads")
    uploads = _small_datasets(6, args.upload_trials)
    home = Path(tempfile.mkdtemp(prefix="irc-soak-"))
    progress(f"starting the API and two workers (logs in {home / 'stack.log'})")
    stack = Stack(home, args.api_processes)
    try:
        soak = Soak(stack, args, uploads)
        n = len(soak.edges) - 1
        progress(f"traffic for {args.minutes:g} min, {n} windows of {args.window:g} min")
        asyncio.run(soak.run())
        report.update(soak.report())
    finally:
        stack.close()
    report["load_average_after"] = os.getloadavg()
    progress(f"targets: {report['targets']}")
    print(json.dumps(report, allow_nan=False))
    return report


if __name__ == "__main__":
    main()
    sys.exit(0)
