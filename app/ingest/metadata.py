"""The upload's `metadata` form field: parsed, checked (each problem names its field), and turned
into models.data's Declaration (docs/data-contract.md, "Metadata").

Values of `world`, `filters` and `position_tolerance` are in SI units (m, rad, s), whatever the
upload's units.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated, Any, Literal, Mapping

from pydantic import BaseModel, ConfigDict, Strict, ValidationError, field_validator, model_validator

from app.ingest.problems import metadata_problem
from models.data.columns import CONTROL
from models.data.contract import DEFAULT_POSITION_TOLERANCE, KNOWN, DataContractError, quoted
from models.data.declaration import Declaration
from models.data.filters import TrialFilters
from models.task.spec import World

StrictFloat = Annotated[float, Strict()]
_WORLD_FIELDS = tuple(f.name for f in dataclasses.fields(World))
_FORMULA_START = ("=", "+", "-", "@")  # a spreadsheet cell starting so is a formula


class TrialFiltersIn(BaseModel):
    """Declarative trial filters, in SI units (s, m) whatever the upload's units (models.data.filters
    applies them)."""

    model_config = ConfigDict(extra="forbid")

    duration_s: tuple[StrictFloat, StrictFloat] | None = None  # [min, max] of t_last − t_first, inclusive
    min_target_distance: StrictFloat | None = None  # m, from the trial's first position to its target
    rewarded_only: Annotated[bool, Strict()] = False  # trials with `rewarded` true on any row
    # The trial's condition (its first row's) is one of these.
    conditions: list[Annotated[str, Strict()] | Annotated[int, Strict()]] | None = None
    last_fraction_of_session: StrictFloat | None = None  # the last ⌈f·n⌉ of each session's n trials

    @field_validator("duration_s")
    @classmethod
    def _duration(cls, value: tuple[float, float] | None) -> tuple[float, float] | None:
        if value is not None:
            lo, hi = value
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError("must be [min, max] seconds with 0 ≤ min ≤ max, both finite")
        return value

    @field_validator("min_target_distance")
    @classmethod
    def _distance(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError("must be a finite number of metres ≥ 0")
        return value

    @field_validator("conditions")
    @classmethod
    def _conditions(cls, value: list[str | int] | None) -> list[str] | None:
        if value is None:
            return None
        if not value or len(value) > 1000:
            raise ValueError("must list 1 to 1000 conditions")
        out = []
        for c in value:
            if isinstance(c, bool):
                raise ValueError("conditions are text (or integers), not true/false")
            c = str(c).strip()
            if not c or len(c) > 200 or CONTROL.search(c) or "\n" in c:
                raise ValueError(f"{quoted(c)} is not a condition: 1 to 200 characters, no control characters")
            out.append(c)
        return sorted(set(out))  # a set: order and repeats do not change the meaning

    @field_validator("last_fraction_of_session")
    @classmethod
    def _fraction(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and 0 < value <= 1):
            raise ValueError("must be a fraction f with 0 < f ≤ 1")
        return value

    def filters(self) -> TrialFilters:
        """The filters as models.data applies them."""
        return TrialFilters(
            duration_s=self.duration_s,
            min_target_distance=self.min_target_distance,
            rewarded_only=self.rewarded_only,
            conditions=None if self.conditions is None else tuple(str(c) for c in self.conditions),
            last_fraction_of_session=self.last_fraction_of_session,
        )


class DatasetMetadata(BaseModel):
    """What the lab declares about an upload."""

    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    length_unit: Literal["m", "cm", "mm"] = "m"
    angle_unit: Literal["rad", "deg"] = "rad"
    time_unit: Literal["s", "ms"] = "s"
    dt: float | None = None  # seconds; None = inferred from the t column
    # Partial overrides of the spec's world φ (models.task.World fields). Strict: "2" or true is refused.
    world: dict[str, StrictFloat] | None = None
    # The lab's column names → ours ({"their_name": "our_name"}); null drops a column the lab keeps
    # for itself. Names not listed must be ours already.
    columns: dict[str, str | None] | None = None
    # Resampling each trial to the ensemble's Δt: "none" refuses another step; "hold" reads each
    # recorded sample as holding until the next (a rig's control loop), "linear" as a straight line
    # between samples (a continuously recorded signal). See models/data/resample.py.
    resample: Literal["none", "hold", "linear"] = "none"
    position_tolerance: StrictFloat = DEFAULT_POSITION_TOLERANCE  # m: re-integrated vs recorded, when resampling
    filters: TrialFiltersIn | None = None

    @field_validator("name")
    @classmethod
    def _name(cls, value: str | None) -> str | None:
        if value is None:
            return None
        # Checked before stripping: a tab or CR around the name is refused, not silently dropped.
        if CONTROL.search(value) or "\n" in value or "\t" in value:
            raise ValueError("no control characters (tab, CR, newline, …)")
        value = value.strip()
        if len(value) > 200:
            raise ValueError("at most 200 characters")
        if value[:1] in _FORMULA_START:
            # A spreadsheet opening an export would evaluate it (CSV/formula injection). Names are
            # only ever stored as data, but refusing them is simpler than neutralising every export.
            raise ValueError(
                f"must not start with {value[0]!r}: a name starting with one of "
                f"{' '.join(_FORMULA_START)} would be run as a formula by spreadsheets"
            )
        return value or None

    @field_validator("dt")
    @classmethod
    def _dt(cls, value: float | None) -> float | None:
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ValueError("must be a finite number of seconds > 0")
        return value

    @field_validator("world")
    @classmethod
    def _world(cls, value: dict[str, float] | None) -> dict[str, float] | None:
        if value is None:
            return None
        unknown = sorted(set(value) - set(_WORLD_FIELDS))
        if unknown:
            raise ValueError(f"unknown world parameter(s) {', '.join(unknown)}; known: {', '.join(_WORLD_FIELDS)}")
        for key, x in value.items():
            if not math.isfinite(x) or x < 0 or (x == 0 and key in ("dt", "gain_v", "gain_w")):
                kind = "positive" if key in ("dt", "gain_v", "gain_w") else "non-negative"
                raise ValueError(f"{key} must be a finite {kind} number, got {x!r}")
        return value

    @field_validator("columns")
    @classmethod
    def _columns(cls, value: dict[str, str | None] | None) -> dict[str, str | None] | None:
        if value is None:
            return None
        if len(value) > 1000:
            raise ValueError("at most 1000 columns can be mapped")
        mapped_from: dict[str, str] = {}
        for theirs, ours in value.items():
            if not theirs or len(theirs) > 1000:
                raise ValueError("a mapped column name must have 1 to 1000 characters")
            if ours is None:
                continue
            if ours not in KNOWN:
                hint = f" (did you mean {ours.strip().lower()}?)" if ours.strip().lower() in KNOWN else ""
                raise ValueError(
                    f"{quoted(theirs)} is mapped to {quoted(ours)}, which is not one of our "
                    f"columns{hint}; known: {', '.join(KNOWN)}"
                )
            if ours in mapped_from:
                raise ValueError(f"{quoted(mapped_from[ours])} and {quoted(theirs)} are both mapped to {ours}")
            mapped_from[ours] = theirs
        return value

    @field_validator("position_tolerance")
    @classmethod
    def _position_tolerance(cls, value: float) -> float:
        if not (math.isfinite(value) and value > 0):
            raise ValueError("must be a finite number of metres > 0")
        return value

    @model_validator(mode="after")
    def _one_dt(self) -> DatasetMetadata:
        # Δt may come as `dt` or inside `world` (a copied manifest world); it must be one value.
        if self.world and "dt" in self.world:
            world_dt = self.world.pop("dt")
            if self.dt is None:
                self.dt = world_dt
            elif abs(world_dt - self.dt) > 1e-12 * self.dt:
                raise ValueError(f"world.dt = {world_dt:g} s contradicts dt = {self.dt:g} s")
        return self

    def declaration(self) -> Declaration:
        """The metadata as models.data's validation reads it."""
        return Declaration(
            length_unit=self.length_unit,
            angle_unit=self.angle_unit,
            time_unit=self.time_unit,
            dt=self.dt,
            world=self.world,
            columns=self.columns,
            resample=self.resample,
            position_tolerance=self.position_tolerance,
            filters=self.filters.filters() if self.filters is not None else TrialFilters(),
        )


def parse_metadata(raw: Mapping[str, Any] | str | bytes | None) -> DatasetMetadata:
    """DatasetMetadata from a dict or JSON text; a problem is a DataContractError(code="bad-metadata")."""
    try:
        if raw is None or (isinstance(raw, (str, bytes)) and not raw.strip()):
            return DatasetMetadata()
        if isinstance(raw, (str, bytes)):
            return DatasetMetadata.model_validate_json(raw)
        return DatasetMetadata.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or None
        message = first.get("msg", "invalid").removeprefix("Value error, ")
        raise DataContractError(message, field=where, code="bad-metadata") from None


def metadata_from_form(text: str | None) -> DatasetMetadata:
    """The upload's metadata form field; absent, empty or JSON null: nothing declared. A problem is
    a 422 naming the fields (app/ingest/problems.py)."""
    if text is None or text.strip() in ("", "null"):
        return DatasetMetadata()
    try:
        return DatasetMetadata.model_validate_json(text)
    except ValidationError as e:
        raise metadata_problem(e) from None
