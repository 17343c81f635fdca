"""Backup and restore: `irc backup --out DIR` and `irc restore DIR` (docs/operations/backups.md).

A backup is a folder: `manifest.json` (what is in it, with every file's size and sha256), the
database (SQLite: `database.sqlite`, by SQLite's backup API; PostgreSQL: `database.dump`, by
`pg_dump --format=custom`) and `artifacts/`, the artifact store (hard links where the filesystem
allows, else copies). It is written as DIR.partial and renamed to DIR once whole.

Why a backup of a running service is consistent: the database is taken first, then the store. The
service writes a dataset's files before its row, a fit's result and report before its row says so,
a bundle before its version is ready; so every row of the snapshot points at files that existed
when it was taken, and the store copied after it still has them. Files newer than the snapshot have
no row in it: harmless, the orphan sweep (app/services/cleanup.py) removes them after a restore.
What deletes files under a row (a purge; a training's registration, which removes its members'
bundles) may do so between the two steps: the backup checks its copy against its snapshot as a
restore does (`check_artifacts`), and starts again when a row's file is missing only from the copy.

A restore verifies every checksum before it changes anything, stages the store (and a SQLite
database) next to the target, replaces the database (PostgreSQL: `pg_restore --single-transaction`),
migrates it, swaps the store in, and checks every row's artifacts.

With the store in the database (IRC_STORE=postgres) the artifacts are rows of the dump: one
snapshot holds the rows and their artifacts together, `artifacts/` stays empty, and a restore
puts them back with the database. A backup restores only into the store it was taken from (the
manifest's `store`).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import tempfile
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy import create_engine, func, inspect, select, table, text
from sqlalchemy.engine import Connection, make_url
from sqlalchemy.orm import Session
from sqlalchemy.pool import NullPool

from app.core.settings import Settings
from app.db.migrate import upgrade
from app.db.orm import Dataset, EnsembleVersion, Job
from app.db.session import engine_for, session_factory
from app.services import jobs as job_rows
from app.services import registry
from app.services.reports import report_state
from app.services.stores import open_store
from app.storage import keys
from app.storage.store import CHUNKS, LocalStore, PostgresStore, Store
from models.agent.bundle import BundleError, code_version

FORMAT = 1  # of the manifest; a restore refuses a newer one
MANIFEST = "manifest.json"
ARTIFACTS = "artifacts"
DATABASE_FILE = {"sqlite": "database.sqlite", "postgresql": "database.dump"}
ATTEMPTS = 3  # backups taken when a row's file was deleted between the snapshot and the copy
TMP = ".tmp-"  # the store's files and folders being written (app/storage/store.py): not copied
VERSION_TABLE = "alembic_version"


class BackupError(Exception):
    """A backup or restore refused or failed; its message is one line naming what."""


@dataclass(frozen=True, order=True)
class Missing:
    """An artifact a row points at that the store lacks, or that does not verify."""

    key: str
    owner: str  # the row, in words: "dataset <id>", "fit <id>", "ensemble firefly:2"
    why: str

    def __str__(self) -> str:
        return f"{self.key} ({self.owner}): {self.why}"


@dataclass(frozen=True)
class Restored:
    """What a restore put in place, and what its check found missing (nothing, when all is well)."""

    kind: str
    revision: str | None  # the backup's
    migrated_to: str | None  # after the migrations (the code may be newer than the backup)
    rows: dict[str, int]
    files: int
    bytes: int
    missing: list[Missing]


# -- the database --------------------------------------------------------------------------------


def database_kind(url: str) -> str:
    backend = make_url(url).get_backend_name()
    if backend == "sqlite":
        if make_url(url).database in (None, "", ":memory:"):
            raise BackupError("the database is in memory: there is nothing to back up or restore into")
        return "sqlite"
    if backend == "postgresql":
        return "postgresql"
    raise BackupError(f"cannot back up or restore a {backend} database (SQLite and PostgreSQL only)")


def _sqlite_path(url: str) -> Path:
    return Path(str(make_url(url).database)).resolve()


def _kind_of(settings: Settings) -> str:
    """The configured database's kind, refusing a SQLite file inside the artifact folder (the store's
    copy would hold a live database file, and a restore's swap would move it)."""
    url = settings.resolved_database_url
    kind = database_kind(url)
    if kind == "sqlite" and _sqlite_path(url).is_relative_to(settings.resolved_artifact_dir):
        raise BackupError(f"the database {_sqlite_path(url)} lies inside the artifact folder: move one of them")
    return kind


def _libpq(url: str) -> tuple[str, dict[str, str]]:
    """The SQLAlchemy URL as libpq reads it (postgresql+psycopg:// → postgresql://), and the
    environment with its password: PGPASSWORD, not the command line, where `ps` would show it."""
    u = make_url(url)
    env = dict(os.environ)
    if u.password is not None:
        env["PGPASSWORD"] = str(u.password)
    return u.set(drivername="postgresql", password=None).render_as_string(hide_password=False), env


def _pg_tool(name: str, args: list[str], url: str) -> None:
    exe = shutil.which(name)
    if exe is None:
        raise BackupError(f"{name} not found: install the PostgreSQL client of the server's major version")
    target, env = _libpq(url)
    done = subprocess.run([exe, *args, "--no-password", f"--dbname={target}"], env=env, capture_output=True, text=True)
    if done.returncode != 0:
        lines = [line for line in done.stderr.splitlines() if line.strip()] or [f"exit status {done.returncode}"]
        raise BackupError(f"{name} failed: {lines[-1]}")


@contextmanager
def _sqlite(path: Path, readonly: bool = True) -> Iterator[Connection]:
    """A connection to a SQLite file: read-only for a backup's copy (reading must not change it);
    not for a live database in WAL mode, whose shared-memory file a read-only one cannot create."""
    uri = f"file:{quote(str(path))}{'?mode=ro' if readonly else ''}"
    engine = create_engine("sqlite://", creator=lambda: sqlite3.connect(uri, uri=True, timeout=30), poolclass=NullPool)
    try:
        with engine.connect() as conn:
            yield conn
    finally:
        engine.dispose()


def _counts(conn: Connection) -> tuple[dict[str, int], str | None]:
    """Rows per table and the Alembic revision, as this connection sees them."""
    names = sorted(inspect(conn).get_table_names())
    rows = {n: int(conn.execute(select(func.count()).select_from(table(n))).scalar_one()) for n in names}
    revision = None
    if rows.pop(VERSION_TABLE, 0):
        revision = conn.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalar()
    return rows, revision


def _sqlite_snapshot(source: Path, dest: Path) -> None:
    """The database as of one moment, by SQLite's backup API in one step (the service goes on
    writing meanwhile: WAL), as one self-contained file."""
    if not source.is_file():
        raise BackupError(f"no database at {source}")
    src = sqlite3.connect(source, timeout=30)
    try:
        dst = sqlite3.connect(dest)
        try:
            src.backup(dst)
            dst.execute("PRAGMA journal_mode=DELETE")  # the copy carries the source's WAL flag otherwise
        finally:
            dst.close()
    finally:
        src.close()


@contextmanager
def _snapshot(settings: Settings, kind: str, staging: Path) -> Iterator[Connection]:
    """The database written into the staging folder; yields a connection that sees exactly what
    was written (SQLite: the copy; PostgreSQL: the transaction whose snapshot pg_dump used)."""
    url = settings.resolved_database_url
    if kind == "sqlite":
        db = staging / DATABASE_FILE[kind]
        _sqlite_snapshot(_sqlite_path(url), db)
        with _sqlite(db) as conn:
            yield conn
        return
    engine = create_engine(url, poolclass=NullPool, connect_args={"connect_timeout": 10})
    try:
        with engine.connect() as conn:
            conn = conn.execution_options(isolation_level="REPEATABLE READ", postgresql_readonly=True)
            # pg_dump --snapshot: the dump and this transaction see the same database.
            snapshot = conn.execute(text("SELECT pg_export_snapshot()")).scalar_one()
            _pg_tool(
                "pg_dump", ["--format=custom", f"--snapshot={snapshot}", f"--file={staging / DATABASE_FILE[kind]}"], url
            )
            yield conn
    finally:
        engine.dispose()


def _target_rows(settings: Settings, kind: str) -> dict[str, int]:
    """Rows per table of the configured database ({} where there is none yet)."""
    url = settings.resolved_database_url
    if kind == "sqlite":
        path = _sqlite_path(url)
        if not path.is_file() or path.stat().st_size == 0:
            return {}
        with _sqlite(path, readonly=False) as conn:
            return _counts(conn)[0]
    engine = create_engine(url, poolclass=NullPool, connect_args={"connect_timeout": 10})
    try:
        with engine.connect() as conn:
            return _counts(conn)[0]
    finally:
        engine.dispose()


# -- the artifact store ----------------------------------------------------------------------------


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _store_files(root: Path) -> Iterator[tuple[Path, str]]:
    """Every file of the store (path, key), sorted; those being written and links left out."""
    if not root.is_dir():
        return
    for folder, dirs, files in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith(TMP))
        for name in sorted(files):
            path = Path(folder) / name
            if not name.startswith(TMP) and not path.is_symlink():
                yield path, path.relative_to(root).as_posix()


def _copy_store(root: Path, dest: Path) -> tuple[list[dict[str, Any]], int]:
    """The store copied into dest (hard links where the filesystem allows: the store never changes
    a file in place, it writes a new one and renames it); its entries for the manifest, with the
    checksums of the copies, and how many files were linked."""
    entries, linked, link = [], 0, True
    dest.mkdir(parents=True, exist_ok=True)
    for path, key in _store_files(root):
        target = dest / key
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            if link:
                try:
                    os.link(path, target)
                    linked += 1
                except FileNotFoundError:
                    raise
                except OSError:  # another filesystem, or no hard links: copies from here on
                    link = False
            if not link:
                shutil.copy2(path, target)
        except FileNotFoundError:
            continue  # deleted since listed; if a row of the snapshot needed it, check_artifacts says so
        entries.append({"path": key, "size": target.stat().st_size, "sha256": sha256_file(target)})
    return entries, linked


# -- rows against artifacts ------------------------------------------------------------------------


def check_artifacts(session: Session, store: Store) -> list[Missing]:
    """The artifacts rows point at that the store lacks or that do not verify: every dataset's
    canonical file; every succeeded fit's result.json (worker/fit.py writes it before the fit
    succeeds), and its report's files once the report is ready; every succeeded group fit's result and
    figure; every ready ensemble version's bundle
    (its weights against the registry's sha256); the member bundles of a training still to be joined."""
    missing: list[Missing] = []
    for dataset_id in session.scalars(select(Dataset.id).order_by(Dataset.id)):
        key = keys.dataset_canonical_key(dataset_id)
        if not store.exists(key):
            missing.append(Missing(key, f"dataset {dataset_id}", "missing"))
    fits = session.scalars(select(Job).where(Job.kind == "fit", Job.status == "succeeded").order_by(Job.id))
    for fit in fits:
        key = keys.fit_result_key(fit.id)
        if not store.exists(key):
            missing.append(Missing(key, f"fit {fit.id}", "missing"))
        else:
            try:
                json.loads(store.get(key))
            except ValueError as e:
                missing.append(Missing(key, f"fit {fit.id}", f"not JSON ({e})"))
        if report_state(fit)[0] == "ready":
            figures = ((fit.result or {}).get("report") or {}).get("figures") or {}
            for name in ["report.html", "report.json", *(f"{f}.png" for f in sorted(figures))]:
                if not store.exists(keys.report_key(fit.id, name)):
                    missing.append(Missing(keys.report_key(fit.id, name), f"report of fit {fit.id}", "missing"))
    groups = session.scalars(select(Job).where(Job.kind == "group-fit", Job.status == "succeeded").order_by(Job.id))
    for group in groups:  # worker/group.py writes both before the group fit succeeds
        for name in ("result.json", "plot.png"):
            if not store.exists(keys.group_fit_key(group.id, name)):
                missing.append(Missing(keys.group_fit_key(group.id, name), f"group fit {group.id}", "missing"))
    for row in session.scalars(
        select(EnsembleVersion).where(EnsembleVersion.status == "ready").order_by(EnsembleVersion.id)
    ):
        owner = f"ensemble {row.name}:{row.version}"
        try:
            registry.load_ensemble(store, row.location, row.sha256)
        except (BundleError, OSError, ValueError) as e:
            missing.append(Missing(row.location or keys.bundle_key(row.name, row.version), owner, str(e)))
    members = session.scalars(select(Job).where(Job.kind == "train-member", Job.status == "succeeded").order_by(Job.id))
    for member in members:
        training = session.get(Job, member.parent_id) if member.parent_id else None
        ensemble, number = member.ensemble_name, member.ensemble_version
        version = registry.version(session, ensemble, number) if ensemble and number else None
        if training is None or training.status in job_rows.TERMINAL or version is None or version.status != "training":
            continue  # joined (its members are in the bundle now), or never to be
        key = keys.member_bundle_key(version.name, version.version, int(member.options["member"]))
        try:
            registry.load_stored_bundle(store, key)
        except (BundleError, OSError, ValueError) as e:
            missing.append(Missing(key, f"member {member.options['member']} of {ensemble}:{number}", str(e)))
    return sorted(missing)


def _live_missing(settings: Settings) -> set[Missing]:
    with session_factory(settings.resolved_database_url)() as session:
        return set(check_artifacts(session, open_store(settings)))


def _in_database(conn: Connection) -> dict[str, int]:
    """The objects of the store in the database (IRC_STORE=postgres) as this connection sees them."""
    keys_, size = conn.execute(
        select(func.count(CHUNKS.c.key.distinct()), func.coalesce(func.sum(CHUNKS.c.size), 0))
    ).one()
    return {"keys": int(keys_), "bytes": int(size)}


# -- backup ----------------------------------------------------------------------------------------


def backup(settings: Settings, out: Path, attempts: int = ATTEMPTS) -> dict[str, Any]:
    """Back the service up into the new folder `out` (refused if it exists and is not empty): the
    database first, then the store (why that order: this module's docstring). Returns the manifest.

    Rows of the snapshot whose files are missing from the copy (a purge between the two steps) make
    it start again, up to `attempts` times; missing files the live service lacks as well are not
    the backup's doing: they are kept in the manifest's `missing`, and a restore reports them."""
    out = Path(out).resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise BackupError(f"{out} exists and is not empty: back up into a new folder")
    kind = _kind_of(settings)
    staging = out.with_name(out.name + ".partial")  # left by an interrupted backup: not a backup
    try:
        for attempt in range(1, attempts + 1):
            shutil.rmtree(staging, ignore_errors=True)
            staging.mkdir(parents=True)
            started = dt.datetime.now(dt.timezone.utc)
            in_database: dict[str, int] | None = None
            files: list[dict[str, Any]]
            with _snapshot(settings, kind, staging) as conn:
                rows, revision = _counts(conn)
                if settings.store == "postgres":  # the artifacts are rows of the dump, of its snapshot
                    files, linked, in_database = [], 0, _in_database(conn)
                    with tempfile.TemporaryDirectory(prefix="irc-backup-") as cache, Session(bind=conn) as session:
                        missing = check_artifacts(session, PostgresStore(conn, Path(cache)))
                else:
                    files, linked = _copy_store(settings.resolved_artifact_dir, staging / ARTIFACTS)
                    with Session(bind=conn) as session:
                        missing = check_artifacts(session, LocalStore(staging / ARTIFACTS))
            if missing and attempt < attempts and not set(missing) <= _live_missing(settings):
                continue  # something was deleted between the snapshot and the copy: again
            db = staging / DATABASE_FILE[kind]
            manifest = {
                "format": FORMAT,
                "created_at": started.isoformat(),
                "code_version": code_version(),
                "alembic_revision": revision,
                "database": {
                    "kind": kind,
                    "file": db.name,
                    "size": db.stat().st_size,
                    "sha256": sha256_file(db),
                },
                "rows": rows,
                "store": settings.store,
                "artifacts": {
                    "files": len(files),
                    "bytes": sum(f["size"] for f in files),
                    "hard_linked": linked,
                    **({"in_database": in_database} if in_database is not None else {}),
                },
                "missing": [str(m) for m in missing],
                "attempts": attempt,
                "files": files,
            }
            _write_synced(staging / MANIFEST, json.dumps(manifest, indent=1).encode())
            os.replace(staging, out)  # an empty `out` is replaced too
            return manifest
        raise AssertionError("unreachable: the last attempt returns")
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


# -- restore ---------------------------------------------------------------------------------------


def read_manifest(source: Path) -> dict[str, Any]:
    path = Path(source) / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise BackupError(f"{path} is missing: {source} is not a backup (or not a whole one)") from None
    except (ValueError, OSError) as e:
        raise BackupError(f"{path} is damaged: {e}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("format"), int):
        raise BackupError(f"{path} is not a backup manifest")
    if manifest["format"] > FORMAT:
        raise BackupError(f"{path} is of format {manifest['format']}; this code reads up to {FORMAT}: use newer code")
    return manifest


def _copy_verified(source: Path, dest: Path, size: int, sha256: str) -> None:
    """Copy one file of the backup, refusing it unless it is the manifest's (size and sha256)."""
    h = hashlib.sha256()
    try:
        with open(source, "rb") as f, open(dest, "wb") as g:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
                g.write(chunk)
            g.flush()
            os.fsync(g.fileno())
    except FileNotFoundError:
        raise BackupError(f"{source} is missing from the backup") from None
    if dest.stat().st_size != size or h.hexdigest() != sha256:
        raise BackupError(f"{source} is damaged: its sha256 is not the manifest's")
    shutil.copystat(source, dest)


def _stage_store(source: Path, manifest: dict[str, Any], staged: Path) -> tuple[int, int]:
    """The backup's artifacts copied into `staged`, each verified; refused if one is missing or
    damaged, or if the backup holds a file its manifest does not list. Returns (files, bytes)."""
    listed = {f["path"]: f for f in manifest["files"]}
    for _, key in _store_files(source / ARTIFACTS):
        if key not in listed:
            raise BackupError(f"{source / ARTIFACTS / key} is not in the backup's manifest")
    for key, entry in sorted(listed.items()):
        path = source / ARTIFACTS / key
        dest = staged / key
        if not (dest.resolve().is_relative_to(staged.resolve()) and path.resolve().is_relative_to(source.resolve())):
            raise BackupError(f"{source / MANIFEST} names a file outside the backup: {key!r}")
        dest.parent.mkdir(parents=True, exist_ok=True)
        _copy_verified(path, dest, int(entry["size"]), str(entry["sha256"]))
    return len(listed), sum(int(f["size"]) for f in listed.values())


def _swap_store(root: Path, staged: Path) -> None:
    """The staged store (a folder inside root, so that renames suffice even where root is a mount
    point) takes the place of root's contents; the old contents are removed once it has."""
    old = root / f"{TMP}replaced-{uuid.uuid4().hex[:8]}"
    old.mkdir()
    moved: list[str] = []
    placed: list[str] = []
    try:
        for entry in sorted(root.iterdir()):
            if entry not in (staged, old):
                os.replace(entry, old / entry.name)
                moved.append(entry.name)
        for entry in sorted(staged.iterdir()):
            os.replace(entry, root / entry.name)
            placed.append(entry.name)
    except BaseException:  # put back what was there
        for name in placed:
            os.replace(root / name, staged / name)
        for name in moved:
            os.replace(old / name, root / name)
        raise
    shutil.rmtree(old, ignore_errors=True)
    staged.rmdir()


def restore(settings: Settings, source: Path, force: bool = False) -> Restored:
    """Restore the backup in `source` into the configured database and artifact folder (the service
    stopped). Refused, before anything changes: a backup whose checksums do not verify, a database
    of another kind, and a database or store with anything in it unless `force`. Then the database
    is replaced, migrated (the code may be newer than the backup), the store swapped in, and every
    row's artifacts checked: `missing` lists what they lack."""
    source = Path(source).resolve()
    manifest = read_manifest(source)
    url = settings.resolved_database_url
    kind, backed_up = _kind_of(settings), manifest["database"]["kind"]
    if kind != backed_up:
        raise BackupError(f"{source} holds a {backed_up} database; the configured database is {kind}")
    store = manifest.get("store", "local")
    if store != settings.store:
        raise BackupError(
            f"{source} holds the artifacts of IRC_STORE={store}; this service has IRC_STORE={settings.store}"
        )
    in_db = store == "postgres"  # the artifacts come back with the database; the folder is not touched
    root = settings.resolved_artifact_dir
    present = _target_rows(settings, kind)
    if not force:
        if any(present.values()):
            raise BackupError("the configured database is not empty: restore into an empty one, or add --force")
        if not in_db and next(_store_files(root), None) is not None:
            raise BackupError(f"the artifact folder {root} is not empty: restore into an empty one, or add --force")
    extra = sorted(set(present) - set(manifest["rows"]) - {VERSION_TABLE})
    if kind == "postgresql" and extra:  # pg_restore --clean drops only what the dump holds
        raise BackupError(f"the configured database has tables the backup lacks ({', '.join(extra)}): use an empty one")

    created = not in_db and not root.exists()
    if not in_db:
        root.mkdir(parents=True, exist_ok=True)
    staged = root / f"{TMP}restore-{uuid.uuid4().hex[:8]}"
    db_file = source / manifest["database"]["file"]
    staged_db: Path | None = None
    try:
        if in_db:
            in_database = manifest["artifacts"].get("in_database") or {}
            files, size = int(in_database.get("keys", 0)), int(in_database.get("bytes", 0))
        else:
            staged.mkdir()
            files, size = _stage_store(source, manifest, staged)
        if kind == "sqlite":
            target = _sqlite_path(url)
            target.parent.mkdir(parents=True, exist_ok=True)
            staged_db = target.with_name(f"{target.name}.restore-partial")
            _copy_verified(db_file, staged_db, manifest["database"]["size"], manifest["database"]["sha256"])
            with _sqlite(staged_db) as conn:
                _check_counts(_counts(conn)[0], manifest, db_file)
            engine_for(url).dispose()  # no pooled connection to the file being replaced
            for suffix in ("-wal", "-shm", "-journal"):  # the old database's: they would apply to the new one
                target.with_name(target.name + suffix).unlink(missing_ok=True)
            os.replace(staged_db, target)
        else:
            if not db_file.is_file():
                raise BackupError(f"{db_file} is missing from the backup")
            if (
                db_file.stat().st_size != manifest["database"]["size"]
                or sha256_file(db_file) != manifest["database"]["sha256"]
            ):
                raise BackupError(f"{db_file} is damaged: its sha256 is not the manifest's")
            engine_for(url).dispose()
            # One transaction: the database is the backup's or, if pg_restore fails, what it was.
            _pg_tool(
                "pg_restore",
                ["--clean", "--if-exists", "--no-owner", "--no-acl", "--single-transaction", str(db_file)],
                url,
            )
            _check_counts(_target_rows(settings, kind), manifest, db_file)
        upgrade(url)
        if not in_db:
            _swap_store(root, staged)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        if staged_db is not None:
            staged_db.unlink(missing_ok=True)
        if created and root.is_dir() and not any(root.iterdir()):
            root.rmdir()
        raise
    engine_for(url).dispose()
    with session_factory(url)() as session:
        missing = check_artifacts(session, open_store(settings) if in_db else LocalStore(root))
        revision = session.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalar()
    return Restored(kind, manifest.get("alembic_revision"), revision, dict(manifest["rows"]), files, size, missing)


def _check_counts(rows: dict[str, int], manifest: dict[str, Any], db_file: Path) -> None:
    if rows != manifest["rows"]:
        differ = sorted(t for t in set(rows) | set(manifest["rows"]) if rows.get(t) != manifest["rows"].get(t))
        raise BackupError(f"{db_file} restored other row counts than the manifest's (tables {', '.join(differ)})")
