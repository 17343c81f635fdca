"""A fit's independent pieces of work (filter shards, gradient chunks, the filters that scoring, the
sensory check and the intervals run in pairs, the filters of a batch of EM runs) spread over CPU
threads.

torch's own intra-op threads buy a fit almost nothing (its batched ops take milliseconds each: a
whole fit of 500 trials took 628 s on two threads against 653 s on one), but whole pieces run side
by side in Python threads, torch releasing the GIL inside its kernels. On 500 simulated trials,
two threads against one: a 128-particle filter (4 shards) 7.2–7.4 s against 12.8–15.4 s, its
draws' gradient (8 chunks) 1.8 s against 3.1–3.5 s; whole fits 391–741 s (benchmarks.recovery,
agents 1–7). Where the ops are small the GIL caps it: benchmarks.likelihood's step at the paper's
size (draws sharing most of their prefixes) 0.88 s against 0.91 s.

    with parallel.threads(n):     # n threads for the pieces; torch's ops one thread each meanwhile
        parallel.map(fn, items)   # [fn(x) for x in items], in order, spread over the n threads

Which pieces there are never depends on n, so neither do the results (see
likelihood.sharded_particle_filter). The pool belongs to the context (a contextvar) that opened it:
a piece that maps again runs its items itself, and a fit in another thread of the process has none.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from contextvars import ContextVar
from typing import Callable, Iterable, Iterator, TypeVar

import torch

T = TypeVar("T")
R = TypeVar("R")

_pool: ContextVar[ThreadPoolExecutor | None] = ContextVar("irc_fit_pool", default=None)


@contextmanager
def threads(n: int) -> Iterator[None]:
    """Within: map spreads over n threads and torch runs each op on one (two levels of threads
    would oversubscribe the cores). n ≤ 1, or a pool already open here: nothing changes."""
    if n <= 1 or _pool.get() is not None:
        yield
        return
    intra_op = torch.get_num_threads()
    torch.set_num_threads(1)
    pool = ThreadPoolExecutor(n, thread_name_prefix="irc-fit")
    token = _pool.set(pool)
    try:
        yield
    finally:
        _pool.reset(token)
        pool.shutdown(wait=True, cancel_futures=True)
        torch.set_num_threads(intra_op)


def generators(gen: torch.Generator | None, count: int, device=None) -> list[torch.Generator]:
    """count generators for count pieces of work, seeded by one draw from gen (torch's default
    generator where None): each piece has its own random stream, fixed whichever thread runs it."""
    seeds = torch.randint(2**62, (count,), generator=gen, device=gen.device if gen is not None else None)
    return [torch.Generator(device=device).manual_seed(int(s)) for s in seeds]


def map(fn: Callable[[T], R], items: Iterable[T]) -> list[R]:  # noqa: A001 (parallel.map reads as meant)
    """[fn(x) for x in items] in order, over the open pool's threads where there is one."""
    items = list(items)
    pool = _pool.get()
    if pool is None or len(items) < 2:
        return [fn(x) for x in items]
    return list(pool.map(fn, items))
