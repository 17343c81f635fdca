"""Load benchmark of the service: a real API process over PostgreSQL + Redis with two real workers;
C concurrent clients poll fits and list datasets and fits while two long fits run and uploads
arrive; a 500-trial upload is timed; small fits submitted during the load must all complete.

    python -m benchmarks.service [--quick] [--clients C] [--seconds S] [--interval I] [--lockstep]
                                 [--upload-trials N] [--store local|postgres]

Each client polls like a lab's script or the results page does: a request, then a think time
drawn uniformly from [0.5, 1.5] × `--interval` (mean 0.5 s by default, so 50 clients offer up to
100 requests/s); the clients start spread over one interval, as independent labs do. `--lockstep`
starts them all at once with a fixed think time instead: then every request of a wave queues
behind the others of its wave until the waves drift apart (several seconds on 2 cores), which
measures burst handling, not the steady state. `--interval 0` makes a closed loop that measures
capacity instead (every latency is then queueing behind 49 others, by construction). Uploads
during the load have `--upload-trials` trials (default 20; 500 makes each about 1.2 MB).

Needs the PostgreSQL and Redis of this machine (IRC_TEST_POSTGRES_URL / IRC_TEST_REDIS_URL, as
the tests). Reports p50/p95/p99 latency per endpoint, throughput, errors, jobs completed and lost.
Targets (this 2-core machine): p99 ≤ 100 ms for GETs at 50 clients while 2 fits run, zero errors,
zero lost jobs, a 500-trial upload accepted in ≤ 1 s. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import create_engine, text

from app.core.settings import Settings

IRC = str(Path(sys.executable).parent / "irc")
POSTGRES = os.environ.get("IRC_TEST_POSTGRES_URL", "postgresql+psycopg://127.0.0.1:5432/test")
REDIS = os.environ.get("IRC_TEST_REDIS_URL", "redis://127.0.0.1:6379/14")
# The small fits submitted during the load: a few particles and iterations, so that they finish.
SMALL_FIT_OPTIONS = {"particles": 8, "max_iterations": 2, "uncertainty": False}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _csv(columns: dict) -> bytes:
    names = list(columns)
    rows = [",".join(names)]
    for row in zip(*(columns[n] for n in names)):
        rows.append(",".join(repr(float(v)) if isinstance(v, (float, np.floating)) else str(v) for v in row))
    return ("\n".join(rows) + "\n").encode()


def _small_datasets(n_small: int, small_trials: int = 20) -> list[bytes]:
    """n_small CSV uploads of the shipped ensemble's agent, seeds 100, 101, …"""
    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset

    ens = load_bundle("default")
    return [_csv(simulate_dataset(ens, trials=small_trials, seed=100 + k).columns) for k in range(n_small)]


def _datasets(n_small: int, small_trials: int = 20):
    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset

    small = _small_datasets(n_small, small_trials)
    big = _csv(simulate_dataset(load_bundle("default"), trials=500, seed=7).columns)
    return small, big


def _quantiles(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1000
    return {
        "n": len(xs),
        "p50_ms": float(np.percentile(a, 50)),
        "p95_ms": float(np.percentile(a, 95)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


class Stack:
    """API + two workers on a fresh PostgreSQL database and a Redis database."""

    def __init__(self, home: Path, api_processes: int, store: str = "local"):
        self.db = f"irc_bench_{uuid.uuid4().hex[:8]}"
        self.admin = create_engine(POSTGRES, isolation_level="AUTOCOMMIT")
        with self.admin.connect() as c:
            c.execute(text(f'CREATE DATABASE "{self.db}"'))
        import redis

        redis.Redis.from_url(REDIS).flushdb()
        self.port = _free_port()
        self.env = {
            **os.environ,
            "IRC_HOME": str(home),
            "IRC_DATABASE_URL": POSTGRES.rsplit("/", 1)[0] + "/" + self.db,
            "IRC_BROKER_URL": REDIS,
            "IRC_STORE": store,  # local: the folder under IRC_HOME; postgres: the artifacts in the database
            "IRC_PORT": str(self.port),
            "OMP_NUM_THREADS": "1",
            "IRC_RATE_LIMIT_PER_MINUTE": "1000000",
            "IRC_RATE_LIMIT_BURST": "100000",
        }
        subprocess.run([IRC, "migrate"], env=self.env, check=True, capture_output=True)
        self.key = self.new_key()
        self.log = open(home / "stack.log", "wb")
        self.procs = [
            subprocess.Popen(
                [IRC, "serve", "--no-worker", "--workers", str(api_processes)],
                env=self.env,
                stdout=self.log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        ]
        for k in range(2):
            self.procs.append(
                subprocess.Popen(
                    [IRC, "worker", "--concurrency", "1"],
                    env=self.env,
                    stdout=self.log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            )
        self.base = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.base + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        self.close()  # its processes stopped, not left to take the next run's messages
        raise RuntimeError("the API did not become ready")

    def new_key(self, admin: bool = False) -> str:
        """A new key of the lab "bench" (`irc keys create`), an admin key with `admin`."""
        command = [IRC, "keys", "create", "--lab", "bench", *(["--admin"] if admin else [])]
        out = subprocess.run(command, env=self.env, check=True, capture_output=True, text=True)
        return out.stdout.strip().splitlines()[-1]

    def close(self):
        for p in self.procs:
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        self.log.close()
        with self.admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{self.db}" WITH (FORCE)'))


async def _load(
    stack: Stack,
    clients: int,
    seconds: float,
    interval: float,
    dataset_id: str,
    long_fits: list[str],
    uploads: list[bytes],
    lockstep: bool = False,
) -> tuple[dict, int, dict, int, list[str]]:
    headers = {"X-API-Key": stack.key}
    latencies: dict[str, list[float]] = {}
    errors = 0
    error_kinds: dict[str, int] = {}  # "HTTP 503", "ReadError", …: what went wrong, not only how often
    requests = 0
    small_fits: list[str] = []
    stop = time.monotonic() + seconds
    limits = httpx.Limits(max_connections=clients + 4, max_keepalive_connections=clients + 4)

    async with httpx.AsyncClient(base_url=stack.base, headers=headers, timeout=30, limits=limits) as client:

        async def call(name, method, url, **kw):
            nonlocal errors, requests
            t0 = time.perf_counter()
            try:
                r = await client.request(method, url, **kw)
                ok, kind = r.status_code < 400, f"{name}: HTTP {r.status_code}"
            except httpx.HTTPError as e:
                r, ok, kind = None, False, f"{name}: {type(e).__name__}"
            latencies.setdefault(name, []).append(time.perf_counter() - t0)
            requests += 1
            if not ok:
                errors += 1
                error_kinds[kind] = error_kinds.get(kind, 0) + 1
            return r

        async def poller(i: int):
            endpoints = (
                [("GET /v1/fits/{id}", lambda: f"/v1/fits/{long_fits[i % len(long_fits)]}")] if long_fits else []
            )
            endpoints += [
                ("GET /v1/fits", lambda: "/v1/fits?limit=20"),
                ("GET /v1/datasets", lambda: "/v1/datasets?limit=20"),
                ("GET /v1/datasets/{id}", lambda: f"/v1/datasets/{dataset_id}"),
            ]
            k = i
            think = random.Random(i)  # the same draws every run
            if interval and not lockstep:
                await asyncio.sleep(interval * i / clients)
            while time.monotonic() < stop:
                name, url = endpoints[k % len(endpoints)]
                await call(name, "GET", url())
                k += 1
                if interval:
                    await asyncio.sleep(interval if lockstep else interval * think.uniform(0.5, 1.5))

        async def uploader():
            for content in uploads:
                if time.monotonic() >= stop:
                    break
                r = await call(
                    "POST /v1/datasets", "POST", "/v1/datasets", files={"file": ("sim.csv", content, "text/csv")}
                )
                if r is not None and r.status_code in (200, 201):
                    f = await call(
                        "POST /v1/fits",
                        "POST",
                        "/v1/fits",
                        json={"dataset": r.json()["id"], "options": SMALL_FIT_OPTIONS},
                    )
                    if f is not None and f.status_code == 202:
                        small_fits.append(f.json()["id"])
                await asyncio.sleep(seconds / (len(uploads) + 1))

        await asyncio.gather(*(poller(i) for i in range(clients)), uploader())
    return latencies, errors, error_kinds, requests, small_fits


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--clients", type=int, default=None)
    parser.add_argument("--seconds", type=float, default=None)
    parser.add_argument("--interval", type=float, default=0.5, help="mean think time per client between requests (s)")
    parser.add_argument(
        "--lockstep", action="store_true", help="all clients start at once and think exactly --interval (a burst test)"
    )
    parser.add_argument("--upload-trials", type=int, default=20, help="trials of each upload during the load")
    parser.add_argument("--api-processes", type=int, default=2, help="uvicorn worker processes of the API")
    parser.add_argument("--long-fits", type=int, default=2, help="fits kept running during the load (0: a control)")
    parser.add_argument(
        "--store", choices=("local", "postgres"), default="local", help="the artifact store (IRC_STORE) of the stack"
    )
    args = parser.parse_args(argv)
    load_before = os.getloadavg()  # the machine is shared: a busy one says why numbers moved
    clients = args.clients or (10 if args.quick else 50)
    seconds = args.seconds or (8.0 if args.quick else 30.0)
    small, big = _datasets(3 if args.quick else 6, args.upload_trials)
    report: dict = {
        "benchmark": "service",
        "quick": args.quick,
        "clients": clients,
        "seconds": seconds,
        "interval_s": args.interval,
        "lockstep": args.lockstep,
        "upload_trials": args.upload_trials,
        "api_processes": args.api_processes,
        "long_fits": args.long_fits,
        "workers": 2,
        "database": "postgresql",
        "broker": "redis",
        "store": args.store,
        # IRC_INGEST_PROCESSES=0 in the environment measures uploads checked inline
        "ingest_processes": Settings().ingest_processes,
        "load_average_before": load_before,
    }
    # Started last before the try: nothing that can raise may come between (an unclosed stack's
    # workers would go on taking the next run's messages from the shared Redis database).
    stack = Stack(Path(tempfile.mkdtemp(prefix="irc-bench-")), args.api_processes, args.store)
    try:
        headers = {"X-API-Key": stack.key}
        with httpx.Client(base_url=stack.base, headers=headers, timeout=60) as client:
            t0 = time.perf_counter()
            r = client.post("/v1/datasets", files={"file": ("big.csv", big, "text/csv")})
            report["upload_500_trials_s"] = time.perf_counter() - t0
            report["upload_500_trials_status"] = r.status_code
            report["upload_500_trials_bytes"] = len(big)
            dataset_id = r.json()["id"]
            long_fits = [
                client.post(
                    "/v1/fits",
                    json={
                        "dataset": dataset_id,
                        "options": {"max_iterations": 500, "seed": s, "uncertainty": False, "report": False},
                    },
                ).json()["id"]
                for s in range(args.long_fits)
            ]
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not all(
                client.get(f"/v1/fits/{f}").json()["status"] == "running" for f in long_fits
            ):
                time.sleep(0.5)
            report["long_fits_running"] = [client.get(f"/v1/fits/{f}").json()["status"] for f in long_fits]
        t_load = time.perf_counter()
        latencies, errors, error_kinds, requests, small_fits = asyncio.run(
            _load(stack, clients, seconds, args.interval, dataset_id, long_fits, small, args.lockstep)
        )
        wall = time.perf_counter() - t_load
        with httpx.Client(base_url=stack.base, headers=headers, timeout=60) as client:
            for f in long_fits:  # free the workers for the small fits
                client.post(f"/v1/fits/{f}/cancel")
            deadline = time.monotonic() + 300
            statuses = {}
            while time.monotonic() < deadline:
                statuses = {f: client.get(f"/v1/fits/{f}").json()["status"] for f in small_fits}
                if all(s in ("succeeded", "failed", "cancelled") for s in statuses.values()):
                    break
                time.sleep(1)
        gets = [x for name, xs in latencies.items() if name.startswith("GET") for x in xs]
        report.update(
            {
                "requests": requests,
                "errors": errors,
                "error_kinds": error_kinds,
                "throughput_rps": requests / wall,
                "latency": {name: _quantiles(xs) for name, xs in sorted(latencies.items())},
                "get_p99_ms": _quantiles(gets).get("p99_ms"),
                "get_p50_ms": _quantiles(gets).get("p50_ms"),
                "jobs_submitted_during_load": len(small_fits),
                "jobs_completed": sum(s == "succeeded" for s in statuses.values()),
                "jobs_lost": sum(s not in ("succeeded", "failed", "cancelled") for s in statuses.values()),
                "jobs_failed": sum(s == "failed" for s in statuses.values()),
            }
        )
        report["targets"] = {
            "get_p99_le_100ms": (report["get_p99_ms"] or 1e9) <= 100,
            "zero_errors": errors == 0,
            "zero_lost_jobs": report["jobs_lost"] == 0,
            "upload_500_le_1s": report["upload_500_trials_s"] <= 1.0,
        }
    finally:
        stack.close()
    print(json.dumps(report, allow_nan=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
