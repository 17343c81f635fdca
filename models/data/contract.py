"""The tidy data contract in code (docs/data-contract.md): its columns, the tolerances its checks
allow, and the one error a breach of it raises.

Shared by every reader of trials (the service's uploads in app/ingest, `irc fit` in models/cli.py),
so that both refuse the same files for the same reason.
"""

from __future__ import annotations

import json
from typing import Any

from models.data.trials import REQUIRED

OPTIONAL_TEXT = ("subject", "session", "condition")
OPTIONAL = OPTIONAL_TEXT + ("rewarded",)
KNOWN = REQUIRED + OPTIONAL
NUMERIC = REQUIRED[1:]  # every required column but `trial`
LENGTH_COLUMNS = ("x", "y", "target_x", "target_y", "v")
ANGLE_COLUMNS = ("heading", "w")
ACTION_COLUMNS = ("action_v", "action_w")

DEFAULT_MAX_ROWS = 2_000_000

# Tolerances of the checks (SI units).
ACTION_TOL = 1e-6
DT_STEP_REL_TOL = 0.01  # every time step equals Δt within 1 %
DT_ENSEMBLE_REL_TOL = 1e-6  # Δt equals the ensemble's Δt
VELOCITY_ABS_TOL, VELOCITY_REL_TOL = 1e-3, 1e-3
NOISE_SIGMAS = 6.0  # with world noise, velocities may stray this many σ from gain × action
INTEGRATION_ABS_TOL, INTEGRATION_REL_TOL = 1e-3, 1e-3  # heading and position steps
# Values are often written with ~6 significant digits; differences of large coordinates carry that.
MAGNITUDE_REL_TOL = 1e-5
TARGET_ABS_TOL = 1e-6
# Resampling (models/data/resample.py). Positions re-integrated by the world at the ensemble's Δt
# must stay within this distance (m) of the recorded path at every new sample time, unless the lab
# declares another `position_tolerance`. 0.1 m is a third of the smallest subjective goal radius of
# the prior box (0.3 m) and half a step at full speed (G_v Δt = 0.2 m): a wrong gain or unit puts the
# path far outside it (gain_v 10 % off is 0.3 m after 3 m), while the world's own discretisation (it
# turns at the end of each 0.1 s step, a rig every frame) kept 200 trials of the shipped ensemble's
# agent, recorded by a rig at 60-200 Hz and resampled by "hold", within 0.06 m.
DEFAULT_POSITION_TOLERANCE = 0.1
# Largest |value| accepted (SI). Beyond these the relative tolerance above swallows whole steps, so
# the kinematics check would pass anything (and the fit's float32 would overflow): far past any rig.
MAX_ABS = {"t": 1e10, "x": 1e3, "y": 1e3, "target_x": 1e3, "target_y": 1e3, "heading": 1e6, "v": 1e3, "w": 1e3}


class DataContractError(ValueError):
    """One user-facing problem with a file of trials. str(e) is a one-line message naming the row
    and column (`row 17, column v: expected …`); `code` is the problem type the service answers
    with (docs/data-contract.md lists them)."""

    def __init__(
        self,
        detail: str,
        *,
        row: int | None = None,
        column: str | None = None,
        field: str | None = None,
        code: str = "invalid-data",
    ):
        self.detail = " ".join(str(detail).split())  # one line, whatever the cause quoted
        self.row = None if row is None else int(row)
        self.column, self.field, self.code = column, field, code
        where = [f"row {self.row}"] if self.row is not None else []
        where += [f"column {column}"] if column else []
        where += [field] if field else []
        super().__init__(f"{', '.join(where)}: {self.detail}" if where else self.detail)

    def to_dict(self) -> dict[str, Any]:
        """The fields a problem-details body needs."""
        return {"code": self.code, "detail": str(self), "row": self.row, "column": self.column, "field": self.field}


def quoted(text: str, limit: int = 40) -> str:
    """A name or cell for a message: quoted, and cut at `limit` characters."""
    return repr(text if len(text) <= limit else text[:limit] + "…")


def shown(value: Any) -> str:
    """A cell for a message: text quoted, JSON values as JSON (true, [1, 2]), all kept short."""
    if isinstance(value, str):
        return quoted(value)
    try:
        text = json.dumps(value)
    except (TypeError, ValueError):
        text = repr(value)
    return text if len(text) <= 40 else text[:40] + "…"
