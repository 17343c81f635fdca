"""What the stored-bytes quota costs: `app.services.quotas.stored_bytes` (the sum over a lab's
dataset and fit folders in the artifact store, docs/operations/quotas.md) timed on a synthetic lab
of D datasets (an upload and a canonical file each) and F fits (a result, a report of 9 files and
a surface of 2 each), in a fresh SQLite database and store under a temporary folder.

    python -m benchmarks.stored_bytes [--datasets D] [--fits F] [--repeats R] [--quick]

Prints each timing; the last line of output is one JSON object (bytes counted, files, seconds of
each repeat). The first repeat reads the folders from disk as the page cache has them after
writing; a server's first request after a restart may be slower.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from app.core.ids import new_id
from app.db.migrate import upgrade
from app.db.orm import Dataset, Job, Lab
from app.db.session import session_factory
from app.services.quotas import stored_bytes
from app.storage import keys
from app.storage.store import LocalStore

REPORT = ("report.html", "report.json", *(f"figure{k}.png" for k in range(7)))


def build(root: Path, datasets: int, fits: int) -> tuple[str, str, LocalStore, int, int]:
    """(database URL, lab id, store, bytes written, files written) of the synthetic lab."""
    url = f"sqlite:///{root / 'irc.db'}"
    upgrade(url)
    store = LocalStore(root / "artifacts")
    written = files = 0

    def put(key: str, size: int) -> None:
        nonlocal written, files
        path = store.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x" * size)  # no fsync: the store's own put would dominate the setup
        written, files = written + size, files + 1

    with session_factory(url)() as session:
        lab = Lab(name="bench")
        session.add(lab)
        session.flush()
        dataset_ids = []
        for i in range(datasets):
            row = Dataset(
                id=new_id(), lab_id=lab.id, name=None, filename=None, content_hash=f"{i:064d}", n_trials=1,
                n_steps=1, dt=0.1, world={}, declared={}, summary={},
            )  # fmt: skip
            session.add(row)
            dataset_ids.append(row.id)
            put(keys.dataset_upload_key(row.id), 40_000)
            put(keys.dataset_canonical_key(row.id), 60_000)
        session.flush()
        for i in range(fits):
            job = Job(id=new_id(), kind="fit", lab_id=lab.id, dataset_id=dataset_ids[i % datasets], options={})
            session.add(job)
            put(keys.fit_result_key(job.id), 20_000)
            for name in REPORT:
                put(keys.report_key(job.id, name), 30_000)
            put(keys.surface_key(job.id, "gain_v", "gain_w", 11, "json"), 5_000)
            put(keys.surface_key(job.id, "gain_v", "gain_w", 11, "png"), 30_000)
        session.commit()
        return url, lab.id, store, written, files


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", type=int, default=500)
    parser.add_argument("--fits", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="10 datasets, 50 fits")
    args = parser.parse_args(argv)
    if args.quick:
        args.datasets, args.fits = 10, 50
    with tempfile.TemporaryDirectory() as tmp:
        url, lab_id, store, written, files = build(Path(tmp), args.datasets, args.fits)
        seconds, counted = [], 0
        for _ in range(args.repeats):
            with session_factory(url)() as session:
                start = time.perf_counter()
                counted = stored_bytes(session, store, lab_id)
                seconds.append(time.perf_counter() - start)
            print(f"{args.datasets} datasets + {args.fits} fits ({files} files): {seconds[-1] * 1000:.0f} ms")
    report = {
        "datasets": args.datasets,
        "fits": args.fits,
        "files": files,
        "bytes_written": written,
        "bytes_counted": counted,
        "seconds": [round(s, 4) for s in seconds],
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
