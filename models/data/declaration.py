"""What a lab declares about a file of trials besides its rows: units, Δt, the world φ, its own
column names, resampling and filters (docs/data-contract.md, "Metadata").

A plain value object: the service builds it from the upload's `metadata` field after checking it
(app/ingest/metadata.py), `irc fit` from its defaults and `--world`. Values of `world`, `filters`
and `position_tolerance` are in SI units whatever the file's units.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Mapping

from models.data.contract import DEFAULT_POSITION_TOLERANCE
from models.data.filters import TrialFilters

ResampleMethod = Literal["none", "hold", "linear"]


@dataclass(frozen=True)
class Declaration:
    length_unit: Literal["m", "cm", "mm"] = "m"
    angle_unit: Literal["rad", "deg"] = "rad"
    time_unit: Literal["s", "ms"] = "s"
    dt: float | None = None  # seconds; None = inferred from the t column
    world: Mapping[str, float] | None = None  # partial overrides of the spec's world φ (not dt)
    # The lab's column names → ours; None drops a column. Applied by `prepare` to plain column
    # dicts; a Table from a reader is under our names already.
    columns: Mapping[str, str | None] | None = None
    # "none" refuses another step than the ensemble's; "hold" and "linear" resample each trial to
    # it (models/data/resample.py).
    resample: ResampleMethod = "none"
    position_tolerance: float = DEFAULT_POSITION_TOLERANCE  # m: re-integrated vs recorded, when resampling
    filters: TrialFilters = field(default_factory=TrialFilters)
