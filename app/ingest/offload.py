"""Upload ingestion in separate processes, so that it does not stall the API's other requests.

Reading and checking an upload (app.ingest.pipeline) is CPU-bound Python that holds the GIL for as
long as it runs; run in the API process, every GET served by that process waits behind it. An
IngestPool runs it in `processes` worker processes instead, at a lower CPU priority, while the
request's thread waits on the result without holding the GIL. `processes=0` runs it inline, in the
calling thread.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, TypeVar

T = TypeVar("T")

# What a pool process has loaded before it is forked: the first upload then pays no imports.
PRELOAD = ["app.ingest.pipeline", "pyarrow.csv", "pandas"]


class IngestUnavailable(RuntimeError):
    """The process checking an upload died before answering (killed, out of memory)."""


def _init(nice: int, api_pid: int) -> None:
    os.nice(nice)  # the API's own requests win the CPU over an upload being checked
    import torch

    torch.set_num_threads(1)  # uploads are parallel across processes; no intra-op pool per process
    threading.Thread(target=_exit_with, args=(api_pid,), daemon=True, name="irc-ingest-watchdog").start()


def _exit_with(api_pid: int) -> None:
    # Nothing else tells a pool process that the API died (SIGKILL, out of memory): it would wait for
    # work forever, and keep the forkserver alive with it.
    while True:
        time.sleep(1.0)
        try:
            os.kill(api_pid, 0)
        except OSError:  # no such process (or the pid now belongs to another user's)
            os._exit(1)


def _context() -> Any:
    # Not "fork": the API process has threads (the reaper, the request pool) and database connections
    # that a forked copy would inherit mid-use. A forkserver imports the ingestion code once and forks
    # each pool process from that clean state, so replacing a dead one takes milliseconds, not the
    # seconds a "spawn" (a fresh interpreter importing torch) takes.
    if "forkserver" in multiprocessing.get_all_start_methods():
        context = multiprocessing.get_context("forkserver")
        context.set_forkserver_preload(PRELOAD)
        return context
    return multiprocessing.get_context("spawn")


def _warm() -> int:
    return os.getpid()


class IngestPool:
    """`run(fn, *args)` = fn(*args), in one of `processes` worker processes (inline when 0). A pool
    whose process died is replaced: the call in flight gets IngestUnavailable, the next one works."""

    def __init__(self, processes: int, nice: int = 0):
        self.processes, self.nice = processes, nice
        self._executor: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        """Start the forkserver and a first process now (else at the first upload), so that no upload
        waits for the imports; further processes are forked (milliseconds) when uploads overlap."""
        if self.processes:
            self._current().submit(_warm).result()

    def stop(self) -> None:
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    def pids(self) -> list[int]:
        """The pool processes' ids (for tests and diagnostics)."""
        executor = self._executor
        return list(getattr(executor, "_processes", None) or {}) if executor else []

    def run(self, fn: Callable[..., T], *args: Any) -> T:
        if not self.processes:
            return fn(*args)
        executor = self._current()
        try:
            # Waiting on the future releases the GIL: the API's other threads run meanwhile.
            return executor.submit(fn, *args).result()
        except BrokenProcessPool as e:
            # An executor that lost a process refuses all further work: drop it for a fresh one.
            with self._lock:
                if self._executor is executor:
                    self._executor = None
            executor.shutdown(wait=False, cancel_futures=True)
            raise IngestUnavailable("the process checking the upload stopped before it finished") from e

    def _current(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._executor is None:
                self._executor = ProcessPoolExecutor(
                    self.processes, mp_context=_context(), initializer=_init, initargs=(self.nice, os.getpid())
                )
            return self._executor
