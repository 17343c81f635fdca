"""Artifact store: datasets, results, reports and ensemble bundles, under keys derived from ids
(app/storage/keys.py).

Keys are built by the service from ids (`datasets/<id>/canonical.csv`), never from user input;
`_path` refuses anything that is not a plain relative key. Writes go to a temporary file first and
are renamed into place, so a reader never sees half a file.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from pathlib import Path

_KEY = re.compile(r"^[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*$")


class LocalStore:
    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        if not _KEY.match(key) or any(part in ("", ".", "..") for part in key.split("/")):
            raise ValueError(f"invalid artifact key {key!r}")
        return self.root / key

    def path(self, key: str) -> Path:
        """Local path of a key (for readers that need a folder, e.g. bundle loading)."""
        return self._path(key)

    def put(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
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
        staging = Path(tempfile.mkdtemp(dir=dest.parent, prefix=".tmp-"))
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
        return sorted(p.name for p in base.iterdir() if not p.name.startswith(".tmp-"))
