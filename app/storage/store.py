"""Artifact store: datasets, results, reports and ensemble bundles, under keys derived from ids
(app/storage/keys.py).

Keys are built by the service from ids (`datasets/<id>/canonical.csv`), never from user input;
anything that is not a plain relative key is refused. A key names an object (a file) or a folder
(every key under `<key>/`). Two backends answer the same interface (`Store`), chosen by
IRC_STORE (app/services/stores.py):

- `LocalStore`, a folder (the embedded default; shared between hosts only as a shared folder).
  Writes go to a temporary file first and are renamed into place, so a reader never sees half a
  file.
- `PostgresStore`, rows of the service's own database (table artifact_chunks, migration 0004): an
  object is its chunks of CHUNK_BYTES, all written in one transaction, so a reader never sees half
  an object, and the API and workers on different hosts share the store through the database.

Code that needs a real file (a bundle to load, a training's checkpoint folder) asks for one:
`local_path(key)` and `local_tree(prefix)` to read, `working_tree(prefix)` and `upload_tree` to
write. LocalStore answers with its own paths; PostgresStore with copies in a per-host cache folder.
"""

from __future__ import annotations

import datetime as dt
import errno
import hashlib
import os
import re
import shutil
import tempfile
import time
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any, Iterator, Protocol

import sqlalchemy as sa
from sqlalchemy.engine import Connection, Engine

_KEY = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")
TMP = ".tmp-"  # files and folders being written: never listed, never served
CHUNK_BYTES = 8 * 2**20  # PostgresStore: one row per 8 MiB of an object, so large bundles stream


def check_key(key: str) -> str:
    if not isinstance(key, str) or not _KEY.match(key) or any(part in ("", ".", "..") for part in key.split("/")):
        raise ValueError(f"invalid artifact key {key!r}")
    return key


class Store(Protocol):
    """What the service asks of its artifact store (LocalStore and PostgresStore answer the same)."""

    def put(self, key: str, data: bytes) -> None:
        """Store an object, replacing the key's; readers see the old object or the new, whole."""
        ...

    def get(self, key: str) -> bytes:
        """The object's bytes; FileNotFoundError if there is none (IsADirectoryError: a folder)."""
        ...

    def exists(self, key: str) -> bool:
        """Whether the key is an object or a folder with anything under it."""
        ...

    def delete_prefix(self, prefix: str) -> None:
        """Remove the object or the folder (everything under it); nothing there is no error."""
        ...

    def copy_tree(self, source: Path, key: str) -> None:
        """Copy the files of a local folder in as the folder `key` (ensemble bundles), appearing
        whole; an OSError if something is at `key` already."""
        ...

    def keys_under(self, prefix: str) -> list[str]:
        """Every key under a folder key (or the key itself if it is an object), sorted."""
        ...

    def size_under(self, prefix: str) -> int:
        """Bytes stored under a folder key (or of the object): what a quota counts."""
        ...

    def list_prefix(self, prefix: str) -> list[str]:
        """The names directly inside a folder (objects and folders), sorted."""
        ...

    def modified(self, key: str) -> float:
        """When the object or folder was last written (seconds since the epoch, as time.time());
        FileNotFoundError if there is nothing at the key."""
        ...

    def local_path(self, key: str) -> Path:
        """A local file holding the object, to read (not to write): FileNotFoundError, at once
        or when opened, if there is none."""
        ...

    def local_tree(self, prefix: str) -> Path:
        """A local folder holding the folder's files at their relative paths, to read (not to
        write; a bundle to load); a path that does not exist when nothing is there."""
        ...

    def working_tree(self, prefix: str) -> AbstractContextManager[Path]:
        """A local folder, holding the folder's files, for a job to write in (a training's
        checkpoints); upload_tree(folder, prefix) stores what it wrote. It may not exist yet."""
        ...

    def upload_tree(self, folder: Path, prefix: str) -> None:
        """Store every file under `folder` as the folder `prefix`, replacing what was under it, at
        once. Nothing to do for a working_tree that is the store's own folder."""
        ...


class LocalStore:
    """The store as a folder: a key is a path relative to `root`."""

    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def path(self, key: str) -> Path:
        """Local path of a key (for readers that need a folder, e.g. bundle loading)."""
        return self._path(key)

    def put(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=TMP)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    def get(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def delete_prefix(self, prefix: str) -> None:
        path = self._path(prefix)
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)

    def copy_tree(self, source: Path, key: str) -> None:
        """Copy a folder in (ensemble bundles); staged then renamed so it appears whole."""
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=dest.parent, prefix=TMP))
        try:
            for item in Path(source).iterdir():
                if item.is_file():
                    shutil.copy2(item, staging / item.name)
            os.replace(staging, dest)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise

    def keys_under(self, prefix: str) -> list[str]:
        """Every key stored under a folder key (or the key itself if it is a file), sorted; files
        still being written (.tmp-*) included: they are on disk."""
        path = self._path(prefix)
        if path.is_file():
            return [prefix]
        if not path.is_dir():
            return []
        return sorted(str(p.relative_to(self.root)) for p in path.rglob("*") if p.is_file())

    def size_under(self, prefix: str) -> int:
        """Bytes on disk under a folder key (or of the key itself): what a quota counts."""
        path = self._path(prefix)
        if path.is_file():
            return path.stat().st_size
        if not path.is_dir():
            return 0
        total = 0
        stack = [path]
        while stack:  # os.scandir: one system call per folder, the sizes from its entries
            with os.scandir(stack.pop()) as entries:
                for entry in entries:
                    if entry.is_dir(follow_symlinks=False):
                        stack.append(Path(entry.path))
                    elif entry.is_file(follow_symlinks=False):
                        total += entry.stat(follow_symlinks=False).st_size
        return total

    def list_prefix(self, prefix: str) -> list[str]:
        base = self._path(prefix)
        if not base.is_dir():
            return []
        return sorted(p.name for p in base.iterdir() if not p.name.startswith(TMP))

    def modified(self, key: str) -> float:
        return self._path(key).stat().st_mtime

    def local_path(self, key: str) -> Path:
        return self._path(key)

    def local_tree(self, prefix: str) -> Path:
        return self._path(prefix)

    @contextmanager
    def working_tree(self, prefix: str) -> Iterator[Path]:
        yield self._path(prefix)  # written in place: stored as it is written

    def upload_tree(self, folder: Path, prefix: str) -> None:
        dest = self._path(prefix)
        if Path(folder).resolve() == dest:
            return  # the store's own folder (working_tree)
        dest.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(dir=dest.parent, prefix=TMP))
        old = dest.with_name(f"{TMP}old-{dest.name}-{os.getpid()}")
        try:
            shutil.copytree(folder, staging, dirs_exist_ok=True)
            if dest.exists():
                os.replace(dest, old)
            os.replace(staging, dest)
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            if old.exists() and not dest.exists():
                os.replace(old, dest)
            raise
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink(missing_ok=True)


# -- the store in PostgreSQL -------------------------------------------------------------------------

# The table as migration 0004 makes it (its ORM class, app/db/orm.py StoredChunk, is the schema of
# record; the store layer sits beside the database layer and names only the columns it uses).
CHUNKS = sa.table(
    "artifact_chunks",
    sa.column("key", sa.String),
    sa.column("chunk", sa.Integer),
    sa.column("data", sa.LargeBinary),
    sa.column("size", sa.BigInteger),
    sa.column("created_at", sa.DateTime),
)
_LOCK_CLASS = 0x5253  # the first half of the store's advisory locks (the second: the key's hash)
GRACE_S = 120.0  # a cache entry used this recently is never evicted: a process may be reading it
WORK = ".work-"  # working trees: .work-<pid>-<random>, removed by their process (or once it is gone)


def _inside(prefix: str) -> Any:
    """Keys in the folder `prefix`: one range of the key's bytewise order ('0' follows '/')."""
    return sa.and_(CHUNKS.c.key >= prefix + "/", CHUNKS.c.key < prefix + "0")


def _at(prefix: str) -> Any:
    """The object `prefix` and every key in the folder `prefix`."""
    return sa.or_(CHUNKS.c.key == prefix, _inside(prefix))


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc).replace(tzinfo=None)  # naive UTC, as the service stores times


def _not_found(key: str) -> FileNotFoundError:
    return FileNotFoundError(errno.ENOENT, "no such artifact", key)


def _digest(*parts: object) -> str:
    return hashlib.sha256(repr(parts).encode()).hexdigest()


class PostgresStore:
    """The store as rows of artifact_chunks in PostgreSQL: (key, chunk, data, size, created_at),
    an object being its chunks 0…n-1 of at most `chunk_bytes`. Every write is one transaction (a
    reader sees an object, a copied bundle or an uploaded tree whole or not at all), serialised
    per key by an advisory lock. Files for code that needs them are materialised under `cache`
    (per host; copies are named by the rows' keys, sizes and times, so a changed object is fetched
    again), which is kept under `cache_bytes` by removing the least recently used copies.

    `bind`: the service's engine; or a connection inside a transaction, to read what it sees
    (a backup checks its database snapshot so), which cannot write."""

    def __init__(
        self,
        bind: Engine | Connection,
        cache: Path,
        cache_bytes: int = 4 * 2**30,
        chunk_bytes: int = CHUNK_BYTES,
    ):
        if chunk_bytes < 1:
            raise ValueError("chunk_bytes must be positive")
        self.bind, self.chunk_bytes, self.cache_bytes = bind, chunk_bytes, cache_bytes
        self.root = Path(cache).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    # -- connections ---------------------------------------------------------------------------------

    @contextmanager
    def _read(self, snapshot: bool = False) -> Iterator[Connection]:
        """A connection to read; `snapshot`: all its statements see one snapshot of the table."""
        if isinstance(self.bind, Connection):
            yield self.bind
            return
        with self.bind.connect() as conn:
            if snapshot:
                conn.execution_options(isolation_level="REPEATABLE READ")
            with conn.begin():
                yield conn

    @contextmanager
    def _write(self, key: str) -> Iterator[Connection]:
        """One transaction holding the key's advisory lock (writers of one key take turns)."""
        if isinstance(self.bind, Connection):
            raise TypeError("this store reads through a connection: it cannot write")
        with self.bind.begin() as conn:
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:c, hashtext(:k))"), {"c": _LOCK_CLASS, "k": key})
            yield conn

    @staticmethod
    def _any(conn: Connection, where: Any) -> bool:
        return conn.execute(sa.select(CHUNKS.c.key).where(where).limit(1)).first() is not None

    def _refuse_conflicts(self, conn: Connection, key: str, folder: bool) -> None:
        """As a folder would: no object where a folder of the key's path is, and (for an object) no
        folder at the key."""
        parts = key.split("/")
        parents = ["/".join(parts[:i]) for i in range(1, len(parts))]
        if parents and self._any(conn, CHUNKS.c.key.in_(parents)):
            raise NotADirectoryError(errno.ENOTDIR, "an object is where a folder of the key would be", key)
        if not folder and self._any(conn, _inside(key)):
            raise IsADirectoryError(errno.EISDIR, "a folder is at the key", key)

    def _insert(self, conn: Connection, key: str, pieces: Iterator[bytes], at: dt.datetime) -> None:
        n = 0
        for n, piece in enumerate(pieces, start=1):
            conn.execute(sa.insert(CHUNKS).values(key=key, chunk=n - 1, data=piece, size=len(piece), created_at=at))
        if n == 0:  # an empty object is one empty chunk: it exists
            conn.execute(sa.insert(CHUNKS).values(key=key, chunk=0, data=b"", size=0, created_at=at))

    def _file_pieces(self, path: Path) -> Iterator[bytes]:
        with open(path, "rb") as f:
            yield from iter(lambda: f.read(self.chunk_bytes), b"")

    def _insert_tree(self, conn: Connection, folder: Path, prefix: str, recursive: bool, at: dt.datetime) -> None:
        folder = Path(folder)
        found = folder.rglob("*") if recursive else folder.iterdir()
        files = sorted(p for p in found if p.is_file() and not p.is_symlink())
        for path in files:
            rel = path.relative_to(folder).as_posix()
            if any(part.startswith(TMP) for part in rel.split("/")):
                continue  # being written
            self._insert(conn, check_key(f"{prefix}/{rel}"), self._file_pieces(path), at)

    # -- the interface -------------------------------------------------------------------------------

    def put(self, key: str, data: bytes) -> None:
        check_key(key)
        view = memoryview(data)
        pieces = (bytes(view[i : i + self.chunk_bytes]) for i in range(0, len(view), self.chunk_bytes))
        with self._write(key) as conn:
            self._refuse_conflicts(conn, key, folder=False)
            conn.execute(sa.delete(CHUNKS).where(CHUNKS.c.key == key))
            self._insert(conn, key, pieces, _now())

    def get(self, key: str) -> bytes:
        check_key(key)
        with self._read() as conn:  # one statement: one snapshot, the object whole
            pieces = conn.execute(
                sa.select(CHUNKS.c.data).where(CHUNKS.c.key == key).order_by(CHUNKS.c.chunk)
            ).scalars()
            data = b"".join(pieces)
            if data or self._any(conn, CHUNKS.c.key == key):
                return data
            if self._any(conn, _inside(key)):
                raise IsADirectoryError(errno.EISDIR, "a folder, not an object", key)
        raise _not_found(key)

    def exists(self, key: str) -> bool:
        check_key(key)
        with self._read() as conn:
            return self._any(conn, _at(key))

    def delete_prefix(self, prefix: str) -> None:
        check_key(prefix)
        with self._write(prefix) as conn:
            deleted = set(conn.execute(sa.delete(CHUNKS).where(_at(prefix)).returning(CHUNKS.c.key)).scalars())
        self._forget(prefix, deleted)

    def _forget(self, prefix: str, deleted: set[str]) -> None:
        """This host's cached copies of what was deleted go with it (a purge leaves no copy here):
        the objects' and those of every folder holding one of them. (Other hosts' copies of an
        object go when their cache evicts them; only the API reads datasets through the cache.)"""
        parts = prefix.split("/")
        folders = {"/".join(parts[:i]) for i in range(1, len(parts) + 1)}
        for key in deleted:
            pieces = key.split("/")
            folders.update("/".join(pieces[:i]) for i in range(1, len(pieces)))
        names = {_digest(False, key)[:24] for key in deleted} | {_digest(True, f)[:24] for f in folders}
        for entry in self.root.iterdir():
            if entry.name.split("-", 1)[0] in names:
                shutil.rmtree(entry, ignore_errors=True)

    def copy_tree(self, source: Path, key: str) -> None:
        check_key(key)
        with self._write(key) as conn:
            if self._any(conn, _at(key)):
                raise FileExistsError(errno.EEXIST, "something is stored at the key already", key)
            self._refuse_conflicts(conn, key, folder=True)
            self._insert_tree(conn, Path(source), key, recursive=False, at=_now())

    def keys_under(self, prefix: str) -> list[str]:
        check_key(prefix)
        with self._read() as conn:
            return sorted(set(conn.execute(sa.select(CHUNKS.c.key).where(_at(prefix)).distinct()).scalars()))

    def size_under(self, prefix: str) -> int:
        check_key(prefix)
        with self._read() as conn:
            return int(
                conn.execute(sa.select(sa.func.coalesce(sa.func.sum(CHUNKS.c.size), 0)).where(_at(prefix))).scalar_one()
            )

    def list_prefix(self, prefix: str) -> list[str]:
        check_key(prefix)
        name = sa.func.split_part(sa.func.substr(CHUNKS.c.key, len(prefix) + 2), "/", 1)
        with self._read() as conn:
            names = conn.execute(sa.select(name).where(_inside(prefix)).distinct()).scalars()
            return sorted(n for n in names if not n.startswith(TMP))

    def modified(self, key: str) -> float:
        check_key(key)
        with self._read() as conn:
            at = conn.execute(sa.select(sa.func.max(CHUNKS.c.created_at)).where(_at(key))).scalar()
        if at is None:
            raise _not_found(key)
        return float(at.replace(tzinfo=dt.timezone.utc).timestamp())

    # -- local files ---------------------------------------------------------------------------------

    def _download(self, conn: Connection, where: Any, rel: Any, dest: Path) -> None:
        """The rows `where` written under dest at rel(key), chunk after chunk (streamed: one
        chunk in memory at a time)."""
        rows = conn.execute(
            sa.select(CHUNKS.c.key, CHUNKS.c.data).where(where).order_by(CHUNKS.c.key, CHUNKS.c.chunk),
            execution_options={"stream_results": True, "yield_per": 2},
        )
        current, out = None, None
        try:
            for key, data in rows:
                if key != current:
                    if out is not None:
                        out.close()
                    path = dest / rel(key)
                    path.parent.mkdir(parents=True, exist_ok=True)
                    current, out = key, open(path, "wb")
                assert out is not None
                out.write(data)
        finally:
            if out is not None:
                out.close()

    def _cached(self, key: str, tree: bool) -> Path | None:
        """The cache's copy of the object (tree=False: a folder holding its file) or of the
        folder (tree=True), fetched if it has none of the rows as they are now; None: nothing there."""
        where = _inside(key) if tree else CHUNKS.c.key == key
        with self._read(snapshot=True) as conn:  # the listing and the download see the same rows
            listing = conn.execute(
                sa.select(CHUNKS.c.key, CHUNKS.c.chunk, CHUNKS.c.size, CHUNKS.c.created_at)
                .where(where)
                .order_by(CHUNKS.c.key, CHUNKS.c.chunk)
            ).all()
            if not listing:
                return None
            entry = self.root / f"{_digest(tree, key)[:24]}-{_digest(*map(tuple, listing))[:16]}"
            if entry.is_dir():
                os.utime(entry)  # used: the last to be evicted
                return entry
            staging = Path(tempfile.mkdtemp(dir=self.root, prefix=TMP))
            try:
                start = len(key) + 1
                self._download(
                    conn, where, (lambda k: k[start:]) if tree else (lambda k: k.rsplit("/", 1)[-1]), staging
                )
                try:
                    os.replace(staging, entry)
                except OSError:  # another process of this host fetched it first
                    if not entry.is_dir():
                        raise
                    shutil.rmtree(staging, ignore_errors=True)
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                raise
        self._evict(keep=entry)
        return entry

    def local_path(self, key: str) -> Path:
        check_key(key)
        entry = self._cached(key, tree=False)
        if entry is None:
            if self.exists(key):
                raise IsADirectoryError(errno.EISDIR, "a folder, not an object", key)
            raise _not_found(key)
        return entry / key.rsplit("/", 1)[-1]

    def local_tree(self, prefix: str) -> Path:
        check_key(prefix)
        entry = self._cached(prefix, tree=True)
        if entry is not None:
            return entry
        if self.exists(prefix):  # an object, not a folder: its file, as a folder store would give
            return self.local_path(prefix)
        return self.root / f"{_digest(True, prefix)[:24]}-absent"  # never made: nothing is there

    @contextmanager
    def working_tree(self, prefix: str) -> Iterator[Path]:
        check_key(prefix)
        work = Path(tempfile.mkdtemp(dir=self.root, prefix=f"{WORK}{os.getpid()}-"))
        tree = work / "tree"
        try:
            with self._read(snapshot=True) as conn:
                if self._any(conn, _inside(prefix)):
                    tree.mkdir()
                    start = len(prefix) + 1
                    self._download(conn, _inside(prefix), lambda k: k[start:], tree)
            yield tree
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def upload_tree(self, folder: Path, prefix: str) -> None:
        check_key(prefix)
        with self._write(prefix) as conn:
            self._refuse_conflicts(conn, prefix, folder=True)
            conn.execute(sa.delete(CHUNKS).where(_at(prefix)))
            if Path(folder).is_dir():
                self._insert_tree(conn, Path(folder), prefix, recursive=True, at=_now())

    # -- the cache's size ----------------------------------------------------------------------------

    def _evict(self, keep: Path) -> None:
        """Keep the cache under cache_bytes: remove the least recently used copies (never `keep`,
        nor one used within GRACE_S), older copies of a key, and what dead processes left."""
        now = time.time()
        entries: list[tuple[float, int, Path]] = []
        latest: dict[str, float] = {}
        for entry in self.root.iterdir():
            try:
                age = now - entry.stat().st_mtime
            except FileNotFoundError:
                continue
            if entry.name.startswith(WORK):
                pid = entry.name[len(WORK) :].split("-", 1)[0]
                if pid.isdigit() and not _alive(int(pid)):
                    shutil.rmtree(entry, ignore_errors=True)
                continue
            if entry.name.startswith(TMP):
                if age > 3600:  # a fetch that died
                    shutil.rmtree(entry, ignore_errors=True)
                continue
            size = sum(p.stat().st_size for p in entry.rglob("*") if p.is_file())
            entries.append((entry.stat().st_mtime, size, entry))
            name = entry.name.split("-", 1)[0]
            latest[name] = max(latest.get(name, 0.0), entry.stat().st_mtime)
        total = sum(size for _, size, _ in entries)
        for mtime, size, entry in sorted(entries, key=lambda e: e[0]):
            stale = mtime < latest[entry.name.split("-", 1)[0]]  # a newer copy of the same key exists
            if entry == keep or now - mtime < GRACE_S or not (stale or total > self.cache_bytes):
                continue
            shutil.rmtree(entry, ignore_errors=True)
            total -= size


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
