"""Units: a lab's declared units to SI (m, rad, s), and back for messages in the lab's own units.

Lengths and times are divided by a power of ten (a short decimal stays short); angles are
multiplied by π/180 exactly as math.radians and np.deg2rad do, so that degrees converted here and
radians a lab converted itself agree to the last bit.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from models.data.contract import ANGLE_COLUMNS, LENGTH_COLUMNS
from models.data.declaration import Declaration

PER_METRE = {"m": 1.0, "cm": 100.0, "mm": 1000.0}
PER_SECOND = {"s": 1.0, "ms": 1000.0}
RADIANS_PER = {"rad": 1.0, "deg": math.pi / 180.0}


def to_si(col: Mapping[str, np.ndarray], declared: Declaration) -> dict[str, np.ndarray]:
    """The numeric columns in SI units; the others as they are."""
    out = dict(col)
    for c in LENGTH_COLUMNS:
        out[c] = col[c] / PER_METRE[declared.length_unit]
    for c in ANGLE_COLUMNS:
        out[c] = col[c] * RADIANS_PER[declared.angle_unit] if declared.angle_unit != "rad" else col[c]
    out["t"] = col["t"] / PER_SECOND[declared.time_unit]
    return out


def user_unit(column: str, declared: Declaration) -> tuple[float, str]:
    """The factor from SI to the user's unit of `column`, and the unit's name."""
    length = PER_METRE[declared.length_unit]
    angle = 1.0 / RADIANS_PER[declared.angle_unit]
    time = PER_SECOND[declared.time_unit]
    lu, au = declared.length_unit, declared.angle_unit
    return {
        "x": (length, lu),
        "y": (length, lu),
        "target_x": (length, lu),
        "target_y": (length, lu),
        "v": (length, f"{lu}/s"),
        "heading": (angle, au),
        "w": (angle, f"{au}/s"),
        "t": (time, declared.time_unit),
    }.get(column, (1.0, ""))
