"""Trial filters and exclusions: which trials of a dataset are fitted, and how many each test
removed (docs/data-contract.md, "Filters and exclusions").

Each test is a property of a whole trial (as resampled, when it was). A trial failing several is
counted once, under the first of FILTER_ORDER it fails, so the counts add up to the trials excluded;
every test is counted, 0 when unused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from models.data.contract import DataContractError
from models.task.spec import TaskSpec

FILTER_ORDER = (
    "too_short",
    "too_long",
    "duration",
    "min_target_distance",
    "rewarded_only",
    "conditions",
    "last_fraction_of_session",
)


@dataclass(frozen=True)
class TrialFilters:
    """Declarative trial filters, in SI units (s, m) whatever the upload's units. The values are
    taken as given: the service checks them where it parses the metadata (app/ingest/metadata.py)."""

    duration_s: tuple[float, float] | None = None  # [min, max] of t_last − t_first, inclusive
    min_target_distance: float | None = None  # m, from the trial's first position to its target
    rewarded_only: bool = False  # trials with `rewarded` true on any row
    conditions: tuple[str, ...] | None = None  # the trial's condition (its first row's) is one of these
    last_fraction_of_session: float | None = None  # the last ⌈f·n⌉ of each session's n trials

    def declared(self) -> dict[str, Any]:
        """The filters in use (what the content hash and the dataset summary record)."""
        out: dict[str, Any] = {}
        if self.duration_s is not None:
            out["duration_s"] = list(self.duration_s)
        if self.min_target_distance is not None:
            out["min_target_distance"] = self.min_target_distance
        if self.rewarded_only:
            out["rewarded_only"] = True
        if self.conditions is not None:
            out["conditions"] = list(self.conditions)
        if self.last_fraction_of_session is not None:
            out["last_fraction_of_session"] = self.last_fraction_of_session
        return out


def exclusions(
    col: Mapping[str, np.ndarray], counts: np.ndarray, starts: np.ndarray, spec: TaskSpec, filters: TrialFilters
) -> tuple[np.ndarray, dict[str, int]]:
    """Which trials are kept (a mask over trials), and how many each test excluded. `col` holds the
    SI columns grouped by trial; trial i has rows starts[i] .. starts[i] + counts[i] - 1."""
    first, last = starts, starts + counts - 1
    fails = {"too_short": counts < 2, "too_long": counts > spec.max_steps + 1}
    if filters.duration_s is not None:
        lo, hi = filters.duration_s
        duration = col["t"][last] - col["t"][first]
        fails["duration"] = (duration < lo - 1e-9) | (duration > hi + 1e-9)
    if filters.min_target_distance is not None:
        distance = np.hypot(col["target_x"][first] - col["x"][first], col["target_y"][first] - col["y"][first])
        fails["min_target_distance"] = distance < filters.min_target_distance - 1e-12
    for name, column in (("rewarded_only", "rewarded"), ("conditions", "condition")):
        if getattr(filters, name) and column not in col:
            raise DataContractError(
                f"the filter {name} needs a {column} column, which the upload lacks",
                column=column,
                field=f"filters.{name}",
                code="missing-column",
            )
    if filters.rewarded_only:
        fails["rewarded_only"] = ~np.logical_or.reduceat(col["rewarded"], starts)
    if filters.conditions is not None:
        wanted = set(filters.conditions)
        fails["conditions"] = np.array([c not in wanted for c in col["condition"][first].tolist()], dtype=bool)
    if filters.last_fraction_of_session is not None:
        fails["last_fraction_of_session"] = _before_last_fraction(col, first, filters.last_fraction_of_session)
    removed = np.zeros(len(counts), dtype=bool)
    excluded = {}
    for name in FILTER_ORDER:
        fail = fails.get(name)
        excluded[name] = 0 if fail is None else int((fail & ~removed).sum())
        if fail is not None:
            removed |= fail
    return ~removed, excluded


def _before_last_fraction(col: Mapping[str, np.ndarray], first: np.ndarray, fraction: float) -> np.ndarray:
    """Per trial: not among the last ⌈fraction·n⌉ of the n trials of its session. A session is a
    (subject, session) pair (the whole upload where neither column exists); its trials in order of
    their first time stamp, then of their id."""
    n = len(first)
    code = np.zeros(n, dtype=np.int64)
    for name in ("subject", "session"):
        if name in col:
            _, inverse = np.unique(col[name][first], return_inverse=True)
            code = code * (int(inverse.max()) + 1) + inverse.reshape(-1)
    order = np.lexsort((np.arange(n), col["t"][first], code))
    sorted_code = code[order]
    group_start = np.flatnonzero(np.concatenate(([True], sorted_code[1:] != sorted_code[:-1])))
    sizes = np.diff(np.concatenate((group_start, [n])))
    rank = np.arange(n) - np.repeat(group_start, sizes)
    keep = np.ceil(fraction * sizes - 1e-9).astype(np.int64)
    out = np.empty(n, dtype=bool)
    out[order] = rank < np.repeat(sizes - keep, sizes)
    return out
