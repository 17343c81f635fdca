"""Trials as padded tensors in the firefly-centred frame, from the tidy data contract (docs/data-contract.md).

A trial has rows t = 0..K: the world state s_t and the action a_t taken there (the last row's
action is the stop, or the action at the step limit). Trials of different lengths are batched
with a row mask.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

REQUIRED = ("trial", "t", "x", "y", "heading", "v", "w", "action_v", "action_w", "target_x", "target_y")


@dataclass
class Trials:
    states: torch.Tensor  # (N, T+1, 5) firefly-centred (target at the origin), zero-padded
    actions: torch.Tensor  # (N, T+1, 2), zero-padded
    mask: torch.Tensor  # (N, T+1) bool, row present
    ids: list  # the lab's trial ids, in order

    @property
    def n(self) -> int:
        return self.states.shape[0]

    @property
    def lengths(self) -> torch.Tensor:
        return self.mask.sum(1)

    def to(self, dtype=None, device=None) -> "Trials":
        return Trials(
            self.states.to(device=device, dtype=dtype),
            self.actions.to(device=device, dtype=dtype),
            self.mask.to(device=device),
            self.ids,
        )

    def trimmed(self) -> "Trials":
        """The same trials without the padding columns past the longest one."""
        T1 = int(self.lengths.max())
        return Trials(self.states[:, :T1], self.actions[:, :T1], self.mask[:, :T1], self.ids)

    def subset(self, index) -> "Trials":
        index = torch.as_tensor(index, dtype=torch.long)
        return Trials(self.states[index], self.actions[index], self.mask[index], [self.ids[i] for i in index.tolist()])


def from_columns(columns: Mapping[str, np.ndarray], dtype=torch.float32) -> Trials:
    """Tidy columns (lab frame, SI units) → padded firefly-frame trials, ordered by trial then t."""
    missing = [c for c in REQUIRED if c not in columns]
    if missing:
        raise ValueError(f"missing column(s): {', '.join(missing)}")
    trial = np.asarray(columns["trial"])
    order = np.lexsort((np.asarray(columns["t"], dtype=float), trial))
    col = {k: np.asarray(columns[k])[order] for k in REQUIRED}
    ids, starts, counts = np.unique(col["trial"], return_index=True, return_counts=True)
    first = np.argsort(starts)
    ids, starts, counts = ids[first], starts[first], counts[first]
    n, T1 = len(ids), int(counts.max())
    states = np.zeros((n, T1, 5))
    actions = np.zeros((n, T1, 2))
    mask = np.zeros((n, T1), dtype=bool)
    for i, (s, k) in enumerate(zip(starts, counts)):
        rows = slice(s, s + k)
        states[i, :k, 0] = col["x"][rows].astype(float) - col["target_x"][rows].astype(float)
        states[i, :k, 1] = col["y"][rows].astype(float) - col["target_y"][rows].astype(float)
        states[i, :k, 2] = col["heading"][rows]
        states[i, :k, 3] = col["v"][rows]
        states[i, :k, 4] = col["w"][rows]
        actions[i, :k, 0] = col["action_v"][rows]
        actions[i, :k, 1] = col["action_w"][rows]
        mask[i, :k] = True
    return Trials(
        torch.tensor(states, dtype=dtype), torch.tensor(actions, dtype=dtype), torch.tensor(mask), ids.tolist()
    )


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """A tidy CSV as float columns (`trial` kept as given); a bad cell is named by row and column."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            raise ValueError(f"{path}: empty file")
        missing = [c for c in REQUIRED if c not in reader.fieldnames]
        if missing:
            raise ValueError(f"{path}: missing column(s): {', '.join(missing)}")
        values: dict[str, list] = {c: [] for c in REQUIRED}
        for line, row in enumerate(reader, start=2):
            for c in REQUIRED:
                cell = row[c]
                if c == "trial":
                    values[c].append(cell)
                    continue
                try:
                    x = float(cell)
                except (TypeError, ValueError):
                    raise ValueError(f"{path}: row {line}, column {c}: {cell!r} is not a number") from None
                if not np.isfinite(x):
                    raise ValueError(f"{path}: row {line}, column {c}: value is not finite")
                values[c].append(x)
    if not values["t"]:
        raise ValueError(f"{path}: no rows")
    out = {c: np.asarray(v, dtype=float) for c, v in values.items() if c != "trial"}
    trial = values["trial"]
    try:
        out["trial"] = np.asarray([int(x) for x in trial])
    except ValueError:
        out["trial"] = np.asarray(trial)
    return out


def infer_dt(columns: Mapping[str, np.ndarray]) -> float:
    """Δt from the `t` column: the median step within trials."""
    trial, t = np.asarray(columns["trial"]), np.asarray(columns["t"], dtype=float)
    same = trial[1:] == trial[:-1]
    steps = np.diff(t)[same]
    if steps.size == 0:
        raise ValueError("cannot infer Δt: no trial has two rows")
    return float(np.median(steps))


def from_rollout(
    states: torch.Tensor, actions: torch.Tensor, steps: torch.Tensor, stopped: torch.Tensor, ids: list | None = None
) -> Trials:
    """Recorded rollout rows (T+1, n, 5) and (T+1, n, 2) → Trials: a stopped trial keeps its stop row,
    one cut by the step limit ends with its last move."""
    n_rows = torch.where(stopped, steps + 1, steps).clamp(1, states.shape[0])
    T1 = int(n_rows.max())
    mask = torch.arange(T1, device=steps.device).unsqueeze(0) < n_rows.unsqueeze(1)  # (n, T+1)
    s = states[:T1].transpose(0, 1) * mask.unsqueeze(-1)
    a = actions[:T1].transpose(0, 1) * mask.unsqueeze(-1)
    return Trials(s.contiguous(), a.contiguous(), mask, ids if ids is not None else list(range(1, len(steps) + 1)))
