"""Simulated agents: datasets in the tidy data contract (docs/data-contract.md).

The agent believes θ (any subset named; the rest at the prior centre), the world moves by φ, and
the executed joystick action is the actor's output plus Gaussian motor noise, clipped to [-1, 1]
(a deterministic agent would make the inverse's action likelihood degenerate).

Rows are in the lab frame: each trial starts at the origin facing +x, its target placed 1–4 m
ahead within ±40°. Row t holds the state s_t (position, heading, velocities) and the action a_t
taken there; a trial's last row holds its stop action (‖a‖ ≤ the stop threshold).
"""

from __future__ import annotations

import csv
import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from models.agent.bundle import Ensemble
from models.agent.quality import behaviour
from models.task.env import rollout, sample_starts
from models.task.spec import World

COLUMNS = ("trial", "t", "x", "y", "heading", "v", "w", "action_v", "action_w", "target_x", "target_y")


@dataclass
class SimulatedDataset:
    columns: dict[str, np.ndarray]  # one array per column of COLUMNS, one entry per row
    theta: dict[str, float]
    world: World
    dt: float
    action_noise: float
    seed: int
    stopped: np.ndarray  # (trials,) bool: the trial ended with a stop (not the step limit)
    stop_distance: np.ndarray  # (trials,) m from the target at the end
    returns: np.ndarray  # (trials,) discounted subjective return
    behaviour: dict[str, np.ndarray]  # (trials,) each: stop_distance, overshoot, duration, speed

    @property
    def n_trials(self) -> int:
        return len(self.stopped)

    def write_csv(self, path: Path) -> None:
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(COLUMNS)
            cols = [self.columns[c] for c in COLUMNS]
            for row in zip(*cols):
                writer.writerow([int(row[0])] + [f"{x:.6g}" for x in row[1:]])
        tmp.replace(path)


def parse_world(base: World, values: Mapping[str, float] | None) -> World:
    """The base world with the named fields replaced; unknown names are refused."""
    values = dict(values or {})
    known = {f.name for f in dataclasses.fields(World)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"unknown world parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    for key, value in values.items():
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not np.isfinite(value):
            raise ValueError(f"world parameter {key} must be a finite number, got {value!r}")
        if value < 0 or (key in ("dt", "gain_v", "gain_w") and value <= 0):
            raise ValueError(f"world parameter {key}={value} must be positive")
    return dataclasses.replace(base, **{k: float(v) for k, v in values.items()})


@torch.no_grad()
def simulate_dataset(
    ensemble: Ensemble,
    theta: Mapping[str, float] | None = None,
    world: Mapping[str, float] | World | None = None,
    trials: int = 100,
    seed: int = 0,
    action_noise: float = 0.05,
) -> SimulatedDataset:
    spec = ensemble.spec
    world = world if isinstance(world, World) else parse_world(spec.world, world)
    if abs(world.dt - spec.world.dt) > 1e-12:
        raise ValueError(
            f"world dt={world.dt:g} s differs from the ensemble's Δt={spec.world.dt:g} s; "
            f"the ensemble was trained at that step"
        )
    if trials < 1:
        raise ValueError("trials must be at least 1")
    if not 0 <= action_noise <= 1:
        raise ValueError("action noise must lie in [0, 1]")
    theta_vec = spec.theta_vector(theta)
    spec.check_theta(theta_vec)
    gen = torch.Generator().manual_seed(seed)
    start = sample_starts(spec, trials, gen)
    out = rollout(
        spec,
        ensemble.policy(),
        theta_vec.expand(trials, -1).clone(),
        start,
        gen,
        world=world,
        action_noise=action_noise,
        record=True,
    )
    # Rows per trial: moves made plus the final (stop) row; a trial cut by the step limit has no stop row.
    n_rows = torch.where(out.stopped, out.steps + 1, out.steps).clamp_max(out.actions.shape[0])
    target_lab = -start[:, :2]  # the agent starts at the lab origin
    trial_idx, step_idx = [], []
    for i in range(trials):
        k = int(n_rows[i])
        trial_idx.append(np.full(k, i + 1))
        step_idx.append(np.arange(k))
    trial_col, step_col = np.concatenate(trial_idx), np.concatenate(step_idx)
    states = out.states.numpy()[step_col, trial_col - 1]  # (rows, 5)
    actions = out.actions.numpy()[step_col, trial_col - 1]  # (rows, 2)
    targets = target_lab.numpy()[trial_col - 1]
    columns = {
        "trial": trial_col,
        "t": step_col * world.dt,
        "x": states[:, 0] + targets[:, 0],
        "y": states[:, 1] + targets[:, 1],
        "heading": states[:, 2],
        "v": states[:, 3],
        "w": states[:, 4],
        "action_v": actions[:, 0],
        "action_w": actions[:, 1],
        "target_x": targets[:, 0],
        "target_y": targets[:, 1],
    }
    return SimulatedDataset(
        columns,
        spec.theta_dict(theta_vec),
        world,
        world.dt,
        action_noise,
        seed,
        out.stopped.numpy(),
        out.stop_distance().numpy(),
        out.returns.numpy(),
        {k: v.numpy() for k, v in behaviour(out, world.dt).items()},
    )
