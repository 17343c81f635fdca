"""The rows of an upload grouped by trial, as the checks see them: SI columns, the row numbers the
lab sees, and how a message shows a value in the lab's own units.

The checks are vectorised: each builds a mask of offending rows, and the earliest offender in the
file (not in the grouped order) is the one named, found with np.flatnonzero, never by a loop.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from models.data.declaration import Declaration
from models.data.units import user_unit


@dataclass
class GroupedRows:
    col: dict[str, np.ndarray]  # SI, grouped by trial (file order within a trial)
    rows: np.ndarray  # user row numbers, same order
    same: np.ndarray  # (n-1,) step k (row k → k+1) lies within one trial
    declared: Declaration

    def show(self, value: float, column: str, exact: bool = False) -> str:
        """`value` (SI) in the user's unit, to 6 digits; `exact`: every digit (repr)."""
        factor, unit = user_unit(column, self.declared)
        text = repr(float(value * factor)) if exact else f"{value * factor:.6g}"
        return f"{text} {unit}".strip()

    def first_step(self, bad: np.ndarray) -> int | None:
        """Index (into the grouped rows) of the earliest file row where step mask `bad` holds."""
        return self.first_row(np.concatenate(([False], bad)))

    def first_row(self, bad: np.ndarray) -> int | None:
        idx = np.flatnonzero(bad)
        return None if idx.size == 0 else int(idx[np.argmin(self.rows[idx])])

    def earliest(self, checks: list[tuple[str, np.ndarray]]) -> tuple[str, int] | None:
        """Of several (column, row mask) checks, the earliest offending row in the file (ties: list order)."""
        hits = [
            (self.rows[i], k, column, i)
            for k, (column, bad) in enumerate(checks)
            if (i := self.first_row(bad)) is not None
        ]
        if not hits:
            return None
        _, _, column, i = min(hits)
        return column, i

    def trial(self, i: int) -> Any:
        return self.col["trial"][i].item()
