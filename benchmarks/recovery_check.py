"""Recovery-check benchmark: the wall time of POST /v1/fits/{id}/recovery through the service, its
replicates spread over W worker processes, against the lab's own fit; with --bootstrap B, also a
fit with a B-replicate bootstrap, whose replicates are jobs on the same workers.

    python -m benchmarks.recovery_check [--quick] [--replicates R] [--workers W] [--trials N]
                                        [--seed S] [--options JSON] [--bootstrap B]

A real `irc serve` (embedded: SQLite, the filesystem broker, its worker with W processes of one
torch thread each) on a fresh home; N trials (100; --quick 24) of the shipped default ensemble's
own agent at a θ drawn from the prior are uploaded and fitted with the service's default options
(or --options), then checked with R replicates (20; --quick 2). Reports the fit's wall time, the
check's, the replicates' mean fit time (their `wall_s`) and the check's wall time against R fits
run one after another (`speedup_vs_serial`, the replicates' summed time over the check's wall
time; W at best). With --bootstrap: the bootstrapped fit's wall time, its bootstrap's part
(`bootstrap_s`: that time less the plain fit's) and the replicates' summed refit time over it
(`bootstrap_speedup_vs_serial`). The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import torch

from benchmarks.runlog import machine
from benchmarks.service import _csv, _free_port
from models.agent.bundle import load_bundle
from models.data.simulate import simulate_dataset

IRC = str(Path(sys.executable).with_name("irc"))
MOTOR_NOISE = 0.05


def _dataset_csv(n: int, seed: int) -> tuple[bytes, dict[str, float]]:
    """N trials of the shipped default ensemble's agent at a θ drawn from the prior, as CSV."""
    ensemble = load_bundle("default")
    theta = ensemble.spec.theta_dict(ensemble.spec.sample_theta((), torch.Generator().manual_seed(seed)))
    data = simulate_dataset(ensemble, theta=theta, trials=n, seed=seed, action_noise=MOTOR_NOISE)
    return _csv(data.columns), theta


@contextmanager
def embedded_service(workers: int, prefix: str) -> Iterator[tuple[str, str, Path]]:
    """(URL, a lab key, its scratch folder) of a real `irc serve` on a fresh home (SQLite, the
    filesystem broker, its worker with `workers` processes of one torch thread each), stopped after."""
    home = Path(tempfile.mkdtemp(prefix=prefix))
    port = _free_port()
    env = {
        **os.environ,
        "IRC_HOME": str(home / "var"),
        "IRC_PORT": str(port),
        "IRC_WORKER_CONCURRENCY": str(workers),
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
    }
    for name in ("IRC_DATABASE_URL", "IRC_BROKER_URL", "IRC_URL", "IRC_API_KEY"):
        env.pop(name, None)
    log = home / "serve.log"
    with open(log, "wb") as out:
        server = subprocess.Popen([IRC, "serve"], env=env, stdout=out, stderr=subprocess.STDOUT, cwd=home)
    try:
        deadline = time.monotonic() + 180
        while "Uvicorn running" not in log.read_text():
            if server.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the server did not start:\n{log.read_text()[-2000:]}")
            time.sleep(0.5)
        made = subprocess.run(
            [IRC, "keys", "create", "--lab", "bench"], env=env, capture_output=True, text=True, cwd=home, check=True
        )
        yield f"http://127.0.0.1:{port}", made.stdout.strip().splitlines()[-1], home
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=60)
        except subprocess.TimeoutExpired:
            server.kill()


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recovery_check")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--replicates", type=int, default=None)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--options", default=None, help="the fit's options as JSON (default: the service's)")
    parser.add_argument(
        "--bootstrap", type=int, default=0, metavar="B", help="also time a fit with a B-replicate bootstrap"
    )
    args = parser.parse_args(argv)
    if args.bootstrap == 1 or args.bootstrap < 0:
        parser.error("--bootstrap takes 0 or at least 2 replicates")
    from app.client import Client

    replicates = args.replicates or (2 if args.quick else 20)
    n = args.trials or (24 if args.quick else 100)
    options = json.loads(args.options) if args.options else {}
    if args.quick and not args.options:
        options = {"particles": 8, "max_iterations": 1, "refine_iterations": 0, "optimizer": "adam", "starts": 1}
    content, truth = _dataset_csv(n, args.seed)
    with embedded_service(args.workers, "irc-recovery-check-") as (url, key, home):
        path = home / "trials.csv"
        path.write_bytes(content)
        with Client(url, key, max_poll_interval=2.0) as client:
            dataset = client.upload(path)
            t0 = time.monotonic()
            fit = client.wait(client.fit(dataset, **options), report=False)
            fit_s = time.monotonic() - t0
            t0 = time.monotonic()
            check = client.recovery(fit, replicates=replicates)
            check_s = time.monotonic() - t0
            boot: dict = {}
            if args.bootstrap:
                t0 = time.monotonic()
                bootstrapped = client.wait(client.fit(dataset, **options, bootstrap=args.bootstrap), report=False)
                boot_fit_s = time.monotonic() - t0
                summed = float((client.result(bootstrapped).bootstrap or {}).get("wall_s") or 0.0)
                boot_s = max(boot_fit_s - fit_s, 1e-9)
                boot = {
                    "bootstrap": args.bootstrap,
                    "bootstrapped_fit_s": round(boot_fit_s, 1),
                    "bootstrap_s": round(boot_s, 1),
                    "bootstrap_speedup_vs_serial": round(summed / boot_s, 2),
                }
    times = [float(f["wall_s"]) for f in (check.result or {}).get("fits", []) if f.get("wall_s") is not None]
    per = check.per_parameter
    report = {
        "benchmark": "recovery_check",
        "trials": n,
        "replicates": replicates,
        "workers": args.workers,
        "options": options,
        "fit_s": round(fit_s, 1),
        "check_s": round(check_s, 1),
        "check_over_fit": round(check_s / fit_s, 2),
        "replicate_mean_s": round(sum(times) / len(times), 1) if times else None,
        "speedup_vs_serial": round(sum(times) / check_s, 2) if times else None,
        "converged": (check.result or {}).get("converged"),
        "coverage_90": {k: p["coverage_90"] for k, p in per.items()},
        "relative_spread": {k: p["relative_spread"] for k, p in per.items()},
        **boot,
        "truth": truth,
        "cpu": machine()["cpu"],
        "cores": os.cpu_count(),
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
