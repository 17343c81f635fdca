"""Resumable benchmark logs: a JSON-lines file of finished units (fits, replicates, cells) that a
run appends to and a later run continues from, so that a figure of many hour-long fits need not be
measured in one sitting. Each line carries its key (fields the benchmark names) and the commit and
CPU it ran on; benchmarks/results/ holds the logs behind the figures in docs/history/measurements.md.

    log = RunLog(Path("benchmarks/results/x.jsonl"), key=("replicate", "trials"))
    line = log.get({"replicate": 3, "trials": 150}) or run_it_and(log.append)
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path
from typing import Any, Iterable

import torch


def machine() -> dict[str, Any]:
    """The commit, CPU model, cores and torch threads of this run."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
        ).stdout.strip()
    except OSError:
        commit = ""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.partition(":")[2].strip()
                break
    except OSError:
        pass
    return {"commit": commit or None, "cpu": cpu, "cores": os.cpu_count(), "threads": torch.get_num_threads()}


def read_lines(paths: Iterable[Path]) -> list[dict]:
    """The JSON objects of the files' lines (other lines, such as progress on stderr, skipped)."""
    return [json.loads(x) for p in paths for x in Path(p).read_text().splitlines() if x.startswith("{")]


class RunLog:
    """Finished units by key, read from `path` (if it exists) and appended to it."""

    def __init__(self, path: Path, key: tuple[str, ...]):
        self.path, self.key = Path(path), key
        self.machine = machine()
        self.lines: dict[tuple, dict] = {}
        if self.path.exists():
            for line in read_lines([self.path]):
                self.lines[self._key(line)] = line

    def _key(self, line: dict) -> tuple:
        # JSON has no tuples: lists in keys compare as tuples.
        return tuple(tuple(v) if isinstance(v, list) else v for v in (line.get(k) for k in self.key))

    def get(self, key: dict) -> dict | None:
        return self.lines.get(self._key(key))

    def append(self, line: dict) -> None:
        """Record a finished unit (its key's fields among its own), with the machine it ran on."""
        line.update({k: v for k, v in self.machine.items() if k not in line})
        self.lines[self._key(line)] = line
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # One write to a file opened for appending: several processes can share one log.
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, (json.dumps(line) + "\n").encode())
        finally:
            os.close(fd)
