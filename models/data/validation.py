"""Typed columns → a validated dataset in SI units (docs/data-contract.md, "Validation").

    prepare(columns, declaration, spec)  → PreparedDataset: SI lab-frame columns of the kept trials,
                                           padded firefly-frame Trials, the world, a summary

Pure numpy and torch: the service (app/ingest) and `irc fit` (models/cli.py) both call it, so a
file one refuses the other refuses too, for the same reason. Every problem is one
DataContractError naming the row and column the lab sees. Validation is vectorised: the first
offender is located with np.flatnonzero, never by looping over rows.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
import torch

from models.data.columns import Table, check_names, typed_columns
from models.data.contract import (
    ACTION_COLUMNS,
    ACTION_TOL,
    DT_ENSEMBLE_REL_TOL,
    DT_STEP_REL_TOL,
    INTEGRATION_ABS_TOL,
    INTEGRATION_REL_TOL,
    KNOWN,
    MAGNITUDE_REL_TOL,
    MAX_ABS,
    NOISE_SIGMAS,
    NUMERIC,
    TARGET_ABS_TOL,
    VELOCITY_ABS_TOL,
    VELOCITY_REL_TOL,
    DataContractError,
    quoted,
)
from models.data.declaration import Declaration
from models.data.filters import exclusions
from models.data.grouped import GroupedRows
from models.data.resample import resample
from models.data.simulate import parse_world
from models.data.trials import Trials, from_columns
from models.data.units import to_si, user_unit
from models.task.spec import TaskSpec, World

# Kept values have 12 significant digits: far below any lab's measurement precision, and it erases
# the last-bit differences unit conversion leaves (cm/100 vs m), so that the canonical form (and the
# content hash) of the same trials agree whatever the units they came in.
SIGNIFICANT_DIGITS = 12


@dataclass
class PreparedDataset:
    columns: dict[str, np.ndarray]  # kept trials, SI units, lab frame, ordered by trial then t
    trials: Trials  # the same, padded in the firefly frame (float32)
    dt: float  # s, the ensemble's Δt (the data matched it)
    world: dict[str, float]  # the world φ the data was checked against (SI)
    summary: dict[str, Any]
    resample: str = "none"  # Declaration.resample: the method the trials were resampled by
    filters: dict[str, Any] = field(default_factory=dict)  # TrialFilters.declared(): the filters applied


def prepare(columns: Mapping[str, Any], declared: Declaration, spec: TaskSpec) -> PreparedDataset:
    """Validate typed columns (a reader's Table, or plain columns named by `declared.columns`)
    against the data contract and the ensemble's task; convert them to SI; apply the filters."""
    raw, rows = _normalise(columns, declared)
    _check_finite(raw, rows)
    col = to_si(raw, declared)
    _check_magnitudes(col, rows, declared)
    # Group rows by trial, keeping file order inside a trial (a stable sort): time must increase in
    # the order the lab wrote the rows. Trials come out sorted by id, as models.data.trials orders them.
    ids, codes, counts = np.unique(col["trial"], return_inverse=True, return_counts=True)
    order = np.argsort(codes, kind="stable")
    col = {k: v[order] for k, v in col.items()}
    rows, codes = rows[order], codes[order]
    same = codes[1:] == codes[:-1]  # step k (row k → k+1) lies within one trial
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))

    grouped = GroupedRows(col, rows, same, declared)
    _check_trial_identity(grouped)
    resampling = declared.resample != "none"
    dt = _check_resample_time(grouped, spec) if resampling else _check_time(grouped, spec)
    _check_actions(grouped)
    world = _resolve_world(spec, declared, dt)
    _check_targets(grouped)
    if resampling:
        # Kinematics are checked by the resampling itself (velocities and the re-integrated path).
        col, counts, check = resample(grouped, world, starts, counts)
        starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
        codes = np.repeat(np.arange(len(counts)), counts)
    else:
        _check_kinematics(grouped, world)
        col["heading"] = _unwrap_heading(col, same, starts, counts, world.dt)

    keep_trial, excluded = exclusions(col, counts, starts, spec, declared.filters)
    # A resampled trial that fails its checks is an error if it is kept: the checks are about the
    # trials fitted (a trial past the step limit drifts further, and is not used anyway).
    resampled = (
        check.report(keep_trial, declared.resample, declared.position_tolerance) if resampling else {"method": "none"}
    )
    if not keep_trial.any():
        _refuse_all_excluded(len(ids), excluded, spec)
    keep = keep_trial[codes]
    out = {k: (round_significant(v[keep]) if k in NUMERIC else v[keep]) for k, v in col.items()}
    out = {k: out[k] for k in KNOWN if k in out}  # a fixed column order
    trials = from_columns(out, dtype=torch.float32)
    world_dict = dataclasses.asdict(world)
    summary = _summary(out, trials, ids, len(rows), excluded, world_dict, declared)
    summary["resampling"] = resampled
    summary["filters"] = declared.filters.declared()
    return PreparedDataset(
        out, trials, world.dt, world_dict, summary, resample=declared.resample, filters=declared.filters.declared()
    )


def _refuse_all_excluded(n_trials: int, excluded: dict[str, int], spec: TaskSpec) -> None:
    reasons = ", ".join(f"{k.replace('_', ' ')}: {v}" for k, v in excluded.items() if v)
    structural = excluded["too_short"] + excluded["too_long"]
    why = ([f"trials need 2 to {spec.max_steps + 1} rows"] if structural else []) + (
        ["loosen the filters"] if sum(excluded.values()) > structural else []
    )
    raise DataContractError(f"all {n_trials} trials were excluded ({reasons}); {'; '.join(why)}", code="empty")


def _normalise(columns: Mapping[str, Any], declared: Declaration) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Typed columns and user row numbers, whether they come from a reader (a Table, under our
    names already) or elsewhere (renamed here by the declared mapping, then typed)."""
    if declared.columns and not isinstance(columns, Table):
        ours = check_names(list(columns), declared.columns)
        columns = {name: values for name, values in zip(ours, columns.values()) if name is not None}
    check_names(list(columns))
    lengths = {k: len(v) for k, v in columns.items()}
    n = lengths["trial"]
    odd = next((k for k, m in lengths.items() if m != n), None)
    if odd is not None:
        raise DataContractError(f"{lengths[odd]} values where column trial has {n}", column=odd, code="ragged-row")
    if n == 0:
        raise DataContractError("the table has no data rows", code="empty")
    if isinstance(columns, Table):  # typed by its reader already
        return dict(columns), np.asarray(columns.row_numbers, dtype=np.int64)
    rows = np.arange(1, n + 1, dtype=np.int64)
    return typed_columns(columns, rows), rows


def _check_finite(col: Mapping[str, np.ndarray], rows: np.ndarray) -> None:
    hits = []
    for c in NUMERIC:
        bad = np.flatnonzero(~np.isfinite(col[c]))
        if bad.size:
            hits.append((rows[bad[0]], c, bad[0]))
    if hits:
        row, c, i = min(hits, key=lambda h: (h[0], NUMERIC.index(h[1])))
        raise DataContractError(f"{col[c][i]} is not a finite number", row=row, column=c, code="not-finite")


def _check_magnitudes(col: Mapping[str, np.ndarray], rows: np.ndarray, declared: Declaration) -> None:
    hits = []
    for c, limit in MAX_ABS.items():
        bad = np.flatnonzero(np.abs(col[c]) > limit)
        if bad.size:
            hits.append((rows[bad[0]], NUMERIC.index(c), c, bad[0]))
    if hits:
        row, _, c, i = min(hits)
        factor, unit = user_unit(c, declared)
        raise DataContractError(
            f"{col[c][i] * factor:.6g} {unit} is beyond ±{MAX_ABS[c] * factor:g} {unit}, larger "
            "than any rig; check the units",
            row=row,
            column=c,
            code="out-of-range",
        )


def _check_monotone(grouped: GroupedRows) -> None:
    """Time strictly increases within each trial."""
    t, same = grouped.col["t"], grouped.same
    steps = np.diff(t)
    i = grouped.first_step(same & (steps <= 0))
    if i is not None:
        if steps[i - 1] == 0:
            what = f"time {grouped.show(t[i], 't')} repeats the previous row of trial {grouped.trial(i)}"
        else:
            # Apart by less than 6 digits show (0.3 after 0.1 + 0.2): show them all.
            exact = grouped.show(t[i], "t") == grouped.show(t[i - 1], "t")
            what = (
                f"time {grouped.show(t[i], 't', exact)} is before the previous row's "
                f"{grouped.show(t[i - 1], 't', exact)} in trial {grouped.trial(i)}; time must increase "
                "within a trial"
            )
        raise DataContractError(what, row=grouped.rows[i], column="t", code="non-monotone-time")


def _check_time(grouped: GroupedRows, spec: TaskSpec) -> float:
    """Strictly increasing time at one Δt that is the ensemble's; returns the ensemble's Δt."""
    _check_monotone(grouped)
    t, same, declared_dt = grouped.col["t"], grouped.same, grouped.declared.dt
    steps = np.diff(t)
    within = steps[same]
    if declared_dt is not None:
        dt, source = float(declared_dt), "declared"
    elif within.size:
        dt, source = float(np.median(within)), "inferred from the t column"
    else:
        raise DataContractError("no trial has two or more rows, so no trial can be used", code="empty")
    i = grouped.first_step(same & (np.abs(steps - dt) > DT_STEP_REL_TOL * dt))
    if i is not None:
        raise DataContractError(
            f"the time step from the previous row is {grouped.show(steps[i - 1], 't')}, not "
            f"Δt = {grouped.show(dt, 't')} ({source}) within 1 %; for trials sampled "
            'irregularly, declare "resample": "hold" (or "linear") in the metadata',
            row=grouped.rows[i],
            column="t",
            code="dt-mismatch",
        )
    expected = spec.world.dt
    if abs(dt - expected) > DT_ENSEMBLE_REL_TOL * expected:
        hint = "" if declared_dt is not None else "; if the time stamps jitter, declare dt in the metadata"
        raise DataContractError(
            f"Δt = {dt:.6g} s ({source}) differs from the ensemble's Δt = {expected:g} s; "
            'declare "resample": "hold" (or "linear") in the metadata to resample each trial '
            f"to the ensemble's step{hint}",
            field="dt",
            code="dt-mismatch",
        )
    return float(expected)


def _check_resample_time(grouped: GroupedRows, spec: TaskSpec) -> float:
    """Resampling: time increases within each trial, at any steps; a declared Δt is the target's."""
    _check_monotone(grouped)
    expected, declared_dt = spec.world.dt, grouped.declared.dt
    if declared_dt is not None and abs(declared_dt - expected) > DT_ENSEMBLE_REL_TOL * expected:
        raise DataContractError(
            f"resampling is to the ensemble's Δt = {expected:g} s, but dt = {declared_dt:.6g} s "
            "was declared; leave dt out (each trial's own time stamps are used)",
            field="dt",
            code="dt-mismatch",
        )
    return float(expected)


def _check_trial_identity(grouped: GroupedRows) -> None:
    """subject and session are the same on every row of a trial: a trial id used again under another
    subject or session would otherwise merge two trials into one."""
    col = grouped.col
    hit = grouped.earliest(
        [
            (c, np.concatenate(([False], grouped.same & (col[c][1:] != col[c][:-1]))))
            for c in ("subject", "session")
            if c in col
        ]
    )
    if hit:
        c, i = hit
        raise DataContractError(
            f"trial {grouped.trial(i)} has rows of {c} {quoted(col[c][i - 1])} and "
            f"{quoted(col[c][i])}; trial ids must be unique in a dataset (number the trials of "
            "each subject and session apart, e.g. m2-17)",
            row=grouped.rows[i],
            column=c,
            code="trial-id-reused",
        )


def _check_actions(grouped: GroupedRows) -> None:
    hit = grouped.earliest([(c, np.abs(grouped.col[c]) > 1.0 + ACTION_TOL) for c in ACTION_COLUMNS])
    if hit:
        c, i = hit
        raise DataContractError(
            f"{grouped.col[c][i]:.6g} is outside [-1, 1]", row=grouped.rows[i], column=c, code="action-out-of-range"
        )
    for c in ACTION_COLUMNS:  # values within the tolerance are rounding: bring them inside
        grouped.col[c] = np.clip(grouped.col[c], -1.0, 1.0)


def _resolve_world(spec: TaskSpec, declared: Declaration, dt: float) -> World:
    overrides = {k: v for k, v in (declared.world or {}).items() if k != "dt"}
    try:
        world = parse_world(spec.world, overrides)
    except ValueError as e:
        raise DataContractError(str(e), field="world", code="bad-metadata") from None
    return dataclasses.replace(world, dt=dt)


def _check_targets(grouped: GroupedRows) -> None:
    checks = []
    for c in ("target_x", "target_y"):
        moved = grouped.same & (np.abs(np.diff(grouped.col[c])) > TARGET_ABS_TOL)
        checks.append((c, np.concatenate(([False], moved))))
    hit = grouped.earliest(checks)
    if hit:
        c, i = hit
        previous, here = grouped.show(grouped.col[c][i - 1], c), grouped.show(grouped.col[c][i], c)
        raise DataContractError(
            f"the target moved within trial {grouped.trial(i)}: {previous} on the previous row, "
            f"{here} here; it must stay put in a trial",
            row=grouped.rows[i],
            column=c,
            code="target-moved",
        )


def _wrap(angle: np.ndarray) -> np.ndarray:
    return angle - 2 * np.pi * np.round(angle / (2 * np.pi))


def _check_kinematics(grouped: GroupedRows, world: World) -> None:
    """Each step obeys the world's dynamics (docs/science/task.md), checked step by step (no
    accumulation): v' = G_v a_v (+ noise), w' = G_w a_w (+ noise), h' = h + w' Δt,
    p' = p + v' (cos h', sin h') Δt. Headings may be wrapped (±2π jumps are accepted)."""
    c, same, dt = grouped.col, grouped.same, world.dt
    v1, w1, h0, h1 = c["v"][1:], c["w"][1:], c["heading"][:-1], c["heading"][1:]
    expected = {
        "v": world.gain_v * c["action_v"][:-1],
        "w": world.gain_w * c["action_w"][:-1],
        "heading": h0 + w1 * dt,
        "x": c["x"][:-1] + v1 * np.cos(h1) * dt,
        "y": c["y"][:-1] + v1 * np.sin(h1) * dt,
    }
    noise = {"v": world.proc_noise_v, "w": world.proc_noise_w}
    checks, tolerance = [], {}
    for name, exp in expected.items():
        found = c[name][1:]
        if name in noise:
            tol = VELOCITY_ABS_TOL + VELOCITY_REL_TOL * np.abs(exp) + NOISE_SIGMAS * noise[name]
            error = found - exp
        else:
            step = np.abs(w1 * dt) if name == "heading" else np.abs(v1 * dt)
            scale = np.maximum(np.abs(found), np.abs(c[name][:-1]))
            tol = INTEGRATION_ABS_TOL + INTEGRATION_REL_TOL * step + MAGNITUDE_REL_TOL * scale
            error = _wrap(found - exp) if name == "heading" else found - exp
        tolerance[name] = tol
        checks.append((name, np.concatenate(([False], same & (np.abs(error) > tol)))))
    hit = grouped.earliest(checks)
    if hit is None:
        return
    name, i = hit
    found, exp, tol = c[name][i], expected[name][i - 1], tolerance[name][i - 1]
    if name == "heading":
        exp = found - _wrap(np.array(found - exp))  # the expected value on the lab's own wrapping
    why = {
        "v": f"world gain_v {world.gain_v:g} m/s × action_v {c['action_v'][i - 1]:.6g} on the previous row",
        "w": f"world gain_w {world.gain_w:g} rad/s × action_w {c['action_w'][i - 1]:.6g} on the previous row",
        "heading": "previous heading + w × Δt",
        "x": "previous x + v·cos(heading)·Δt",
        "y": "previous y + v·sin(heading)·Δt",
    }[name]
    raise DataContractError(
        f"expected {grouped.show(float(exp), name)} (= {why}), found "
        f"{grouped.show(float(found), name)}; tolerance {grouped.show(float(tol), name)}; check "
        "the declared world and units",
        row=grouped.rows[i],
        column=name,
        code="kinematics-mismatch",
    )


def _unwrap_heading(
    col: Mapping[str, np.ndarray], same: np.ndarray, starts: np.ndarray, counts: np.ndarray, dt: float
) -> np.ndarray:
    """Undo ±2π wrapping so that h' = h + w' Δt holds literally; unchanged (bit for bit) if unwrapped."""
    h, w = col["heading"], col["w"]
    turns = np.where(same, np.round((np.diff(h) - w[1:] * dt) / (2 * np.pi)), 0.0)
    if not turns.any():
        return h
    cumulative = np.concatenate(([0.0], np.cumsum(turns)))
    cumulative -= np.repeat(cumulative[starts], counts)  # restart the count at each trial
    return h - 2 * np.pi * cumulative


def round_significant(x: np.ndarray) -> np.ndarray:
    """x at SIGNIFICANT_DIGITS significant digits, as the nearest double (vectorised %.12g)."""
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore"):
        exponent = np.floor(np.log10(np.abs(x)))
    exponent = np.where(np.isfinite(exponent), exponent, 0.0)
    # The clip keeps 10**decimals finite; values below 1e-289 come out as 0, as they should.
    decimals = np.clip(SIGNIFICANT_DIGITS - 1 - exponent, -300, 300).astype(np.int64)
    # Scale by an exact power of ten and divide (or multiply) by one again, so the last step is a
    # single correctly rounded operation on exact operands.
    up = decimals >= 0
    power = 10.0 ** np.abs(decimals)
    digits = np.round(np.where(up, x * power, x / power))
    return np.where(up, digits / power, digits * power) + 0.0  # + 0.0 turns -0.0 into 0.0


def _summary(
    out: dict[str, np.ndarray],
    trials: Trials,
    ids: np.ndarray,
    n_rows: int,
    excluded: dict[str, int],
    world: dict[str, float],
    declared: Declaration,
) -> dict[str, Any]:
    t, trial = out["t"], out["trial"]
    first = np.flatnonzero(np.concatenate(([True], trial[1:] != trial[:-1])))
    last = np.concatenate((first[1:] - 1, [len(t) - 1]))
    duration = t[last] - t[first]
    summary = {
        "n_trials": trials.n,
        "n_steps": int(len(t)),
        "n_trials_uploaded": int(len(ids)),
        "n_rows_uploaded": int(n_rows),
        "excluded": excluded,
        "dt": world["dt"],
        "units": {"length": declared.length_unit, "angle": declared.angle_unit, "time": declared.time_unit},
        "world": world,
        "duration_s": {
            "min": float(duration.min()),
            "median": float(np.median(duration)),
            "max": float(duration.max()),
        },
        "columns": list(out),
    }
    if "subject" in out:
        summary["subjects"] = sorted(set(out["subject"].tolist()))
    return summary
