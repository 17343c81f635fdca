"""`irc`: the science commands of models/ plus the service's: serve, worker, migrate, keys.

  irc serve                       embedded service: migrate, register the shipped ensembles, API + worker
  irc worker [--queues fit,train] a Celery worker (production: PostgreSQL + Redis)
  irc migrate                     apply database migrations and register the shipped ensembles
  irc keys create --lab NAME      a new API key for a lab (printed once, on the last line)
  irc keys list [--lab NAME]      the keys (status, expiry, last use; never a secret)
  irc keys rotate KEY_ID          a new key (last line); the old one valid for a grace period
  irc keys revoke KEY_ID          refused from the next request on
  irc backup --out DIR            the database and the artifact store into a new folder (docs/operations/backups.md)
  irc restore DIR [--force]       a backup into the configured (empty) database and artifact folder

and the client's, which talk to a running service over HTTP (app/client/commands.py, docs/client.md):

  irc upload FILE [--meta JSON]   upload trials; prints the dataset id
  irc fit-remote DATASET --wait   start a fit on the service, follow it, print its result
  irc result FIT [--json]         a fit's result as a table (or JSON)
  irc report FIT --out FILE       download a fit's HTML report
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import signal
import subprocess
import sys
import threading
import time
from typing import TYPE_CHECKING

from models import cli as science_cli

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from app.core.settings import Settings


def load_settings() -> Settings:
    """The settings (IRC_…) of the service commands; a refused one is one line, not a traceback."""
    from pydantic import ValidationError

    from app.core.settings import get_settings

    try:
        return get_settings()
    except ValidationError as e:
        first = e.errors()[0]
        why = str(first["msg"]).removeprefix("Value error, ")
        field = "IRC_" + "_".join(str(part) for part in first["loc"]).upper() if first["loc"] else ""
        raise science_cli.CliError(f"settings: {field + ': ' if field else ''}{why}") from None


def setup_database(settings: Settings) -> str:
    """Migrate and register the shipped ensembles. Returns what is registered, in words."""
    from app.db.migrate import upgrade
    from app.db.session import session_factory
    from app.services.registry import DEFAULT_ALIAS, SHIPPED_NAME, register_shipped, resolve
    from app.services.stores import open_store

    upgrade(settings.resolved_database_url)
    with session_factory(settings.resolved_database_url)() as session:
        rows = register_shipped(session, open_store(settings))
        default = resolve(session, f"{SHIPPED_NAME}@{DEFAULT_ALIAS}", ready_only=False).row.version
    shipped = ", ".join(f"{r.name}:{r.version}" for r in rows)
    return f"shipped {shipped} registered; {SHIPPED_NAME}@{DEFAULT_ALIAS} is {SHIPPED_NAME}:{default}"


def _redact(url: str) -> str:
    if "@" in url and "://" in url:
        scheme, rest = url.split("://", 1)
        return f"{scheme}://…@{rest.split('@', 1)[1]}"
    return url


def cmd_migrate(args: argparse.Namespace) -> int:
    settings = load_settings()
    registered = setup_database(settings)
    print(f"database at {_redact(settings.resolved_database_url)} is up to date; {registered}")
    return 0


def _rows(rows: dict[str, int]) -> str:
    return ", ".join(f"{table} {n}" for table, n in sorted(rows.items())) or "no tables"


def cmd_backup(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.services.backup import BackupError, backup

    settings = load_settings()
    try:
        manifest = backup(settings, Path(args.out))
    except BackupError as e:
        raise science_cli.CliError(str(e)) from None
    db, store = manifest["database"], manifest["artifacts"]
    print(f"backed up to {Path(args.out).resolve()}")
    print(f"  database  {db['kind']} at revision {manifest['alembic_revision']}: {_rows(manifest['rows'])}")
    if "in_database" in store:  # IRC_STORE=postgres: the artifacts are rows of the dump
        in_db = store["in_database"]
        print(f"  artifacts in the database dump: {in_db['keys']} keys, {in_db['bytes']} bytes")
    else:
        print(f"  artifacts {store['files']} files, {store['bytes']} bytes ({store['hard_linked']} hard-linked)")
    for line in manifest["missing"]:  # the live service lacks them too: not the backup's doing
        print(f"irc: warning: {line}", file=sys.stderr)
    return 0


def cmd_restore(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.services.backup import BackupError, restore

    settings = load_settings()
    try:
        done = restore(settings, Path(args.dir), force=args.force)
    except BackupError as e:
        raise science_cli.CliError(str(e)) from None
    print(f"restored {Path(args.dir).resolve()}")
    print(f"  database  {done.kind} at {_redact(settings.resolved_database_url)}: {_rows(done.rows)}")
    print(f"            revision {done.revision}, migrated to {done.migrated_to}")
    if settings.store == "postgres":
        print(f"  artifacts {done.files} keys, {done.bytes} bytes in the database (IRC_STORE=postgres)")
    else:
        print(f"  artifacts {done.files} files, {done.bytes} bytes at {settings.resolved_artifact_dir}")
    for missing in done.missing:
        print(f"irc: error: missing artifact {missing}", file=sys.stderr)
    if done.missing:
        raise science_cli.CliError(f"{len(done.missing)} artifact(s) that rows point at are missing (listed above)")
    print("  every dataset, fit and ready ensemble version has its artifacts")
    return 0


def _key_command(args: argparse.Namespace) -> int:
    """`irc keys …`: migrate (as `irc migrate` does), then run the subcommand in one session. A
    service's problem (an unknown key, a revoked one) is the CLI's one-line error."""
    from app.core.problems import Problem
    from app.db.session import session_factory

    settings = load_settings()
    setup_database(settings)
    with session_factory(settings.resolved_database_url)() as session:
        try:
            return int(args.keys_func(args, session, settings))
        except Problem as e:
            raise science_cli.CliError(e.detail or e.title) from None


def cmd_keys(args: argparse.Namespace, session: Session, settings: Settings) -> int:
    from app.services.keys import create_key

    name = args.lab.strip()
    if not name or len(name) > 200 or not name.isprintable():
        raise science_cli.CliError("--lab must be 1–200 printable characters")
    key = create_key(session, name, admin=args.admin, actor="cli")
    print(
        f"new {'admin ' if args.admin else ''}key for lab {name!r} (shown once; only its hash is stored):",
        file=sys.stderr,
    )
    print(key)
    return 0


def _when(t: dt.datetime | None) -> str:
    return t.strftime("%Y-%m-%d %H:%M") if t is not None else "-"


def cmd_keys_list(args: argparse.Namespace, session: Session, settings: Settings) -> int:
    from app.services.keys import list_keys

    keys = list_keys(session, args.lab)
    if args.json:
        print(keys.model_dump_json(indent=2))
        return 0
    rows = [("KEY ID", "LAB", "ADMIN", "STATUS", "CREATED", "LAST USED", "EXPIRES", "REPLACED BY")]
    for k in keys.items:
        rows.append(
            (
                k.key_id,
                k.lab,
                "yes" if k.admin else "no",
                k.status,
                _when(k.created_at),
                _when(k.last_used_at),
                _when(k.expires_at),
                k.replaced_by or "-",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip())
    print(f"{len(keys.items)} key(s), times in UTC", file=sys.stderr)
    return 0


def cmd_keys_revoke(args: argparse.Namespace, session: Session, settings: Settings) -> int:
    from app.services.keys import revoke

    key = revoke(session, args.key_id, actor="cli")
    print(f"revoked key {key.key_id} of lab {key.lab!r}; it is refused from the next request on")
    return 0


_GRACE_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400}


def parse_grace(text: str) -> int:
    """`--grace`: seconds, or a number with a unit (90s, 30m, 1h, 2d), within the setting's bounds."""
    from app.core.settings import MAX_KEY_ROTATION_GRACE_SECONDS

    t = text.strip().lower()
    unit = _GRACE_UNITS.get(t[-1:], None) if t else None
    number = t[:-1] if unit is not None else t
    if not number.isdigit():
        raise science_cli.CliError(f"--grace {text!r}: use seconds, or a number with s, m, h or d (e.g. 1h)")
    seconds = int(number) * (unit or 1)
    if seconds > MAX_KEY_ROTATION_GRACE_SECONDS:
        raise science_cli.CliError(f"--grace {text!r} is over the longest grace, {MAX_KEY_ROTATION_GRACE_SECONDS} s")
    return seconds


def cmd_keys_rotate(args: argparse.Namespace, session: Session, settings: Settings) -> int:
    from app.services.keys import rotate

    grace = parse_grace(args.grace) if args.grace is not None else settings.key_rotation_grace_seconds
    new = rotate(session, args.key_id, actor="cli", grace=dt.timedelta(seconds=grace))
    print(
        f"new {'admin ' if new.admin else ''}key {new.key_id} for lab {new.lab!r} (shown once; only its hash is "
        f"stored); {new.replaces.key_id} stays valid until {_when(new.replaces.expires_at)} UTC:",
        file=sys.stderr,
    )
    print(new.key)
    return 0


def worker_command(settings: Settings, queues: str, concurrency: int | None = None, name: str = "worker") -> list[str]:
    return [
        sys.executable,
        "-m",
        "celery",
        "-A",
        "worker.celery_app",
        "worker",
        "-Q",
        queues,
        "-c",
        str(concurrency or settings.worker_concurrency),
        "--pool",
        "prefork",
        "-n",
        f"{name}@%h",
        "--loglevel",
        "INFO",
        "--without-gossip",
        "--without-mingle",
    ]


def cmd_worker(args: argparse.Namespace) -> int:
    settings = load_settings()
    os.execv(sys.executable, worker_command(settings, args.queues, args.concurrency))


class WorkerSupervisor:
    """Runs the embedded Celery worker as a child process group and restarts it when it dies;
    gives up loudly (and stops the server) after `max_restarts` deaths within `window_s`."""

    def __init__(self, settings: Settings, max_restarts: int = 5, window_s: float = 120.0):
        self.settings, self.max_restarts, self.window_s = settings, max_restarts, window_s
        self.proc: subprocess.Popen | None = None
        self.deaths: list[float] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="irc-worker-supervisor", daemon=True)

    def _spawn(self) -> subprocess.Popen[bytes]:
        self.proc = subprocess.Popen(
            worker_command(self.settings, "fit,train", name="embedded"), start_new_session=True
        )
        print(f"irc serve: worker started (pid {self.proc.pid})", file=sys.stderr, flush=True)
        return self.proc

    def _kill_group(self) -> None:
        if self.proc is not None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # its pool children too: no orphan keeps running
            except ProcessLookupError:
                pass

    def _run(self) -> None:
        proc = self._spawn()
        while not self._stop.is_set():
            code = proc.poll()
            if code is None:
                self._stop.wait(0.5)
                continue
            self._kill_group()
            if self._stop.is_set():
                return
            now = time.monotonic()
            self.deaths = [t for t in self.deaths if now - t < self.window_s] + [now]
            if len(self.deaths) > self.max_restarts:
                print(
                    f"irc serve: the worker died {len(self.deaths)} times in {self.window_s:.0f} s "
                    f"(last exit {code}); stopping the server",
                    file=sys.stderr,
                    flush=True,
                )
                os.kill(os.getpid(), signal.SIGTERM)
                return
            print(f"irc serve: worker exited ({code}); restarting", file=sys.stderr, flush=True)
            proc = self._spawn()

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)  # warm shutdown: the running task's lease lapses
                self.proc.wait(timeout=10)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                self._kill_group()
                self.proc.wait(timeout=10)  # reaped here, not left to whoever adopts it


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.main import create_app

    if args.workers > 1 and not args.no_worker:
        raise science_cli.CliError(
            "--workers > 1 runs API processes only: add --no-worker and run `irc worker` for the jobs"
        )
    if args.workers < 1:
        raise science_cli.CliError("--workers must be at least 1")
    settings = load_settings()
    setup_database(settings)
    companions = () if args.no_worker else (WorkerSupervisor(settings),)
    host, port = args.host or settings.host, args.port or settings.port
    mode = "embedded (SQLite, filesystem broker, local artifacts)" if settings.embedded else "production"
    artifacts = (
        f"in the database (IRC_STORE=postgres; cache {settings.resolved_store_cache_dir})"
        if settings.store == "postgres"
        else str(settings.resolved_artifact_dir)
    )
    print(
        f"IRC Lab Service, {mode}\n"
        f"  database  {_redact(settings.resolved_database_url)}\n  artifacts {artifacts}\n"
        f"  results   http://{host}:{port}/ui  (the results page: paste your key)\n"
        f"  API       http://{host}:{port}/docs  (OpenAPI at /openapi.json)\n"
        f"  next      create a key: .venv/bin/irc keys create --lab mylab\n"
        f"            then upload trials: curl -H 'X-API-Key: KEY' -F file=@trials.csv http://{host}:{port}/v1/datasets",
        file=sys.stderr,
        flush=True,
    )
    if args.workers > 1:
        # Several API processes: a slow request (an upload being validated) no longer stalls the others.
        uvicorn.run("app.main:create_app", factory=True, host=host, port=port, log_level="info", workers=args.workers)
        return 0
    uvicorn.run(create_app(settings, companions=companions), host=host, port=port, log_level="info")
    return 0


def extend(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("serve", help="run the service (embedded default: API and worker together)")
    p.add_argument("--host", default=None)
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--no-worker", action="store_true", help="API only (workers run elsewhere)")
    p.add_argument("--workers", type=int, default=1, help="API processes (with --no-worker)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run a Celery worker for the fit and train queues")
    p.add_argument("--queues", default="fit,train")
    p.add_argument("--concurrency", type=int, default=None)
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("migrate", help="apply database migrations; register the shipped ensembles")
    p.set_defaults(func=cmd_migrate)

    p = sub.add_parser("backup", help="back up the database and the artifact store (the service may run)")
    p.add_argument("--out", required=True, metavar="DIR", help="a new (or empty) folder")
    p.set_defaults(func=cmd_backup)

    p = sub.add_parser("restore", help="restore a backup into the configured database and artifact folder")
    p.add_argument("dir", metavar="DIR", help="a folder written by irc backup")
    p.add_argument("--force", action="store_true", help="replace a database or artifact folder that is not empty")
    p.set_defaults(func=cmd_restore)

    p = sub.add_parser("keys", help="API keys")
    keys = p.add_subparsers(dest="keys_command", required=True)
    k = keys.add_parser("create", help="create a key for a lab (printed once, on the last line)")
    k.add_argument("--lab", required=True)
    k.add_argument("--admin", action="store_true", help="an admin key (admin routes)")
    k.set_defaults(func=_key_command, keys_func=cmd_keys)
    k = keys.add_parser("list", help="the keys: lab, status, expiry, rotation, last use (never a secret)")
    k.add_argument("--lab", default=None, help="only this lab's")
    k.add_argument("--json", action="store_true", help="as JSON")
    k.set_defaults(func=_key_command, keys_func=cmd_keys_list)
    k = keys.add_parser("revoke", help="revoke a key: refused from the next request on")
    k.add_argument("key_id", metavar="KEY_ID")
    k.set_defaults(func=_key_command, keys_func=cmd_keys_revoke)
    k = keys.add_parser("rotate", help="a new key for the same lab (last line); the old one valid for a grace period")
    k.add_argument("key_id", metavar="KEY_ID")
    k.add_argument(
        "--grace", default=None, help="how long the old key stays valid: seconds, or 30m, 1h, 2d (default a day)"
    )
    k.set_defaults(func=_key_command, keys_func=cmd_keys_rotate)

    from app.client.commands import add_commands

    add_commands(sub)


def main(argv: list[str] | None = None) -> int:
    try:
        return science_cli.main(argv, extend=extend)
    except Exception as e:  # e.g. the database is unreachable: one line, not a traceback
        from sqlalchemy.exc import SQLAlchemyError

        if isinstance(e, SQLAlchemyError):
            print(f"irc: error: database: {str(e).splitlines()[0]}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
