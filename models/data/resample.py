"""Resampling each trial from its own time stamps to the world's Δt (the ensemble's), for trials
recorded at another rate, even irregularly (docs/data-contract.md, "Resampling"; the dynamics are
those of docs/science/task.md).

New sample times t0, t0 + Δt, t0 + 2Δt, … within the trial's span [t0, t_last]. Each recorded
signal is read as a function of time: with "hold", a joystick sample holds until the next sample
(a rig's control loop applies a command for one frame) and a velocity sample holds over the
frame that ends at it (v_{j+1} = G_v a_j); with "linear", both are straight lines between
samples. Then, on each new step [t_k, t_k + Δt):

- action a_k = the mean of the joystick over the step, not the joystick held at t_k. The mean is
  what makes the world's v_{k+1} = G_v a_k hold: G_v times the mean joystick is the mean speed
  over the step, so v_{k+1} Δt is the distance the animal actually covered in it (for a rig
  obeying the world at its own frame rate, exactly). A sample held at t_k would ignore every
  other frame of the step: a joystick moving within a step would put the re-integrated path off
  the recorded one by the difference, and the velocity check below would fail on good data.
- velocities v_{k+1} = G_v a_k, w_{k+1} = G_w a_k (the world's dynamics; with declared world
  process noise, the recorded mean velocity over the step instead, so the noise the world added
  is kept), checked against the recorded velocities averaged over the same step, within the
  velocity tolerance of the plain check plus the gain times the joystick's largest change
  between two samples in the step or a step next to it (a one-frame difference in how a rig
  stamps its velocities, or a step straddling a jump of the joystick; with "linear", the first
  step also allows for the ramp from the velocity before the first action, weighted by the share
  of the step that first frame takes);
- heading and position re-integrated by the world, h' = h + w'Δt, p' = p + v'(cos h', sin h')Δt,
  from the trial's first recorded state, and compared with the recorded path interpolated
  linearly at the new times: more than `position_tolerance` (m) anywhere is an error naming the
  trial and its worst deviation, if the trial is kept (a trial excluded anyway, e.g. past the
  step limit where the path drifts further, is not held against the upload);
- the last row keeps the trial's last recorded action (the stop); text columns are held from the
  sample at or before each new time; `rewarded` is true on a new row if any sample of its step is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from models.data.contract import NOISE_SIGMAS, NUMERIC, VELOCITY_ABS_TOL, VELOCITY_REL_TOL, DataContractError
from models.data.grouped import GroupedRows
from models.task.spec import World


class ResampleCheck:
    """What the resampling found, per trial: its source rate, its largest deviations, and the
    checks it failed (trial index, first row, row, column, message)."""

    def __init__(self, n: int, dt: float):
        self.dt = dt
        self.rate = np.full(n, np.nan)
        self.deviation = {name: np.zeros(n) for name in ("position", "heading", "v", "w")}
        self.failures: list[tuple[int, int, int, str, str]] = []

    def report(self, keep: np.ndarray, method: str, position_tolerance: float) -> dict[str, Any]:
        """The summary's record over the trials kept; the earliest failure of a kept trial is raised."""
        failed = [f for f in self.failures if keep[f[0]]]
        if failed:
            _, _, row, column, message = min(failed, key=lambda f: (f[1], f[2]))
            raise DataContractError(message, row=row, column=column, code="resample-mismatch")
        rates = self.rate[keep & np.isfinite(self.rate)]
        worst = {name: float(d[keep].max()) for name, d in self.deviation.items()}
        return {
            "method": method,
            "target_dt": self.dt,
            "source_rate_hz": (
                {"min": float(rates.min()), "median": float(np.median(rates)), "max": float(rates.max())}
                if rates.size
                else None
            ),
            "position_tolerance_m": position_tolerance,
            "max_position_deviation_m": worst["position"],
            "max_heading_deviation_rad": worst["heading"],
            "max_velocity_deviation": {"v": worst["v"], "w": worst["w"]},
        }


@dataclass
class _Resampled:
    """One trial's new rows: its numeric columns, the source row each new row's text is held from,
    and its `rewarded` flags (None without that column)."""

    numeric: dict[str, np.ndarray]
    source: np.ndarray
    rewarded: np.ndarray | None


def resample(
    rows: GroupedRows, world: World, starts: np.ndarray, counts: np.ndarray
) -> tuple[dict[str, np.ndarray], np.ndarray, ResampleCheck]:
    """Every trial resampled (see the module's docstring). Returns the new columns (grouped by
    trial, SI, in the upload's column order), the new row counts, and the checks' results."""
    check = ResampleCheck(len(counts), world.dt)
    trials = [
        _resample_trial(rows, world, i, s, n, check) for i, (s, n) in enumerate(zip(starts.tolist(), counts.tolist()))
    ]
    index = np.concatenate([r.source for r in trials])
    out = {k: np.concatenate([r.numeric[k] for r in trials]) for k in NUMERIC}
    for k, v in rows.col.items():
        if k not in out:
            out[k] = np.concatenate([r.rewarded for r in trials]) if k == "rewarded" else v[index]
    out = {k: out[k] for k in rows.col}  # the upload's column order
    new_counts = np.array([len(r.source) for r in trials], dtype=np.int64)
    return out, new_counts, check


def _resample_trial(rows: GroupedRows, world: World, i: int, s: int, n: int, check: ResampleCheck) -> _Resampled:
    """Trial i (rows s .. s + n - 1) at the world's Δt."""
    c, dt = rows.col, world.dt
    sl = slice(s, s + n)
    t = c["t"][sl]
    K = int(np.floor((t[-1] - t[0]) / dt + 1e-9)) if n > 1 else 0
    if n > 1:
        check.rate[i] = 1.0 / float(np.median(np.diff(t)))
    if K == 0:  # shorter than one step: one row, counted as too short
        flags = np.array([bool(c["rewarded"][sl].any())]) if "rewarded" in c else None
        return _Resampled({k: c[k][s : s + 1] for k in NUMERIC}, np.array([s]), flags)
    tau = t[0] + dt * np.arange(K + 1)
    linear = rows.declared.resample == "linear"
    actions, velocities = {}, {}
    for comp in ("v", "w"):
        actions[comp], velocities[comp] = _step_velocity(rows, world, comp, i, s, n, tau, linear, check)
    v = np.concatenate(([c["v"][s]], velocities["v"]))
    w = np.concatenate(([c["w"][s]], velocities["w"]))
    heading, x, y = _reintegrate(rows, world, i, s, n, tau, v, w, check)
    numeric = {"t": tau, "x": x, "y": y, "heading": heading, "v": v, "w": w}
    for comp in ("v", "w"):
        numeric[f"action_{comp}"] = np.concatenate((actions[comp], c[f"action_{comp}"][s + n - 1 : s + n]))
    for name in ("target_x", "target_y"):
        numeric[name] = np.full(K + 1, c[name][s])
    held = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, n - 1)
    held[-1] = n - 1
    flags = None
    if "rewarded" in c:
        step = np.clip(np.floor((t - t[0]) / dt + 1e-9).astype(np.int64), 0, K)
        flags = np.zeros(K + 1, dtype=bool)
        np.logical_or.at(flags, step, c["rewarded"][sl])
    return _Resampled(numeric, s + held, flags)


def _step_velocity(
    rows: GroupedRows,
    world: World,
    comp: str,
    i: int,
    s: int,
    n: int,
    tau: np.ndarray,
    linear: bool,
    check: ResampleCheck,
) -> tuple[np.ndarray, np.ndarray]:
    """For component `comp` ("v" or "w") of trial i: the mean action over each new step, and the
    velocity after it (the world's, or the recorded one with world noise), checked against the
    recording."""
    c, dt = rows.col, world.dt
    gain = {"v": world.gain_v, "w": world.gain_w}[comp]
    noise = {"v": world.proc_noise_v, "w": world.proc_noise_w}[comp]
    t = c["t"][s : s + n]
    K = len(tau) - 1
    action, recorded = c[f"action_{comp}"][s : s + n], c[comp][s : s + n]
    a = np.diff(_integral(t, action if linear else action[:-1], tau, linear)) / dt
    measured = np.diff(_integral(t, recorded if linear else recorded[1:], tau, linear)) / dt
    model = gain * a
    # The joystick's largest change between two samples within the step or a step next to it.
    change = np.zeros(K)
    np.maximum.at(
        change, np.clip(np.floor((t[:-1] - t[0]) / dt + 1e-9).astype(np.int64), 0, K - 1), np.abs(np.diff(action))
    )
    change = np.maximum(change, np.maximum(np.concatenate(([0.0], change[:-1])), np.concatenate((change[1:], [0.0]))))
    tol = VELOCITY_ABS_TOL + VELOCITY_REL_TOL * np.abs(model) + NOISE_SIGMAS * noise + gain * change
    if linear:  # the first recorded velocity is the state before the first action: its frame
        tol[0] += abs(recorded[1] - recorded[0]) * min(1.0, (t[1] - t[0]) / dt)  # may ramp to it
    error = np.abs(measured - model)
    k = int(np.argmax(error - tol))
    check.deviation[comp][i] = float(error.max())
    if error[k] > tol[k]:
        j = s + min(int(np.searchsorted(t, tau[k + 1], side="left")), n - 1)
        why = (
            f"the world's gain_{comp} {gain:g} {'m/s' if comp == 'v' else 'rad/s'} × the mean "
            f"action_{comp} {a[k]:.4g} over the step from t = {rows.show(tau[k], 't')} gives "
            f"{rows.show(model[k], comp)}, but the recorded {comp} averages {rows.show(measured[k], comp)} "
            f"over it; tolerance {rows.show(tol[k], comp)}"
        )
        check.failures.append(
            (
                i,
                rows.rows[s],
                rows.rows[j],
                comp,
                f"resampling trial {rows.trial(s)}: {why}; check the declared world and units",
            )
        )
    return a, (model if noise == 0 else measured)


def _reintegrate(
    rows: GroupedRows,
    world: World,
    i: int,
    s: int,
    n: int,
    tau: np.ndarray,
    v: np.ndarray,
    w: np.ndarray,
    check: ResampleCheck,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading and position of trial i re-integrated by the world from its first row, checked
    against the recorded path at the new times. Returns heading, x, y."""
    c, dt, tolerance = rows.col, world.dt, rows.declared.position_tolerance
    sl = slice(s, s + n)
    t = c["t"][sl]
    # The recorded heading unwrapped (±2π jumps undone), so that it interpolates.
    h_rec = c["heading"][sl]
    turns = np.round((np.diff(h_rec) - c["w"][sl][1:] * np.diff(t)) / (2 * np.pi))
    h_rec = h_rec - 2 * np.pi * np.concatenate(([0.0], np.cumsum(turns)))
    heading = h_rec[0] + dt * np.concatenate(([0.0], np.cumsum(w[1:])))
    x = c["x"][s] + dt * np.concatenate(([0.0], np.cumsum(v[1:] * np.cos(heading[1:]))))
    y = c["y"][s] + dt * np.concatenate(([0.0], np.cumsum(v[1:] * np.sin(heading[1:]))))
    dx, dy = x - np.interp(tau, t, c["x"][sl]), y - np.interp(tau, t, c["y"][sl])
    deviation = np.hypot(dx, dy)
    k = int(np.argmax(deviation))
    check.deviation["position"][i] = float(deviation[k])
    check.deviation["heading"][i] = float(np.abs(heading - np.interp(tau, t, h_rec)).max())
    if deviation[k] > tolerance:
        j = s + min(int(np.searchsorted(t, tau[k], side="left")), n - 1)
        check.failures.append(
            (
                i,
                rows.rows[s],
                rows.rows[j],
                "x" if abs(dx[k]) >= abs(dy[k]) else "y",
                f"resampled trial {rows.trial(s)} leaves its recorded path by up to "
                f"{deviation[k]:.3g} m (at t = {rows.show(tau[k], 't')}): its positions, re-integrated "
                f"by the world (Δt = {dt:g} s, gain_v {world.gain_v:g} m/s, gain_w "
                f"{world.gain_w:g} rad/s) from its first row, must stay within position_tolerance = "
                f"{tolerance:g} m of the recorded ones; check the declared world and units, or "
                "declare a larger position_tolerance",
            )
        )
    return heading, x, y


def _integral(t: np.ndarray, y: np.ndarray, tau: np.ndarray, linear: bool) -> np.ndarray:
    """∫ from t[0] to each tau of the signal y(t) sampled at t: with `linear`, y (one value per
    sample) is a straight line between samples; else y (one value per interval t[j]..t[j+1]) is
    constant on each interval. tau within [t[0], t[-1]]."""
    step = np.diff(t)
    area = (y[:-1] + y[1:]) / 2 * step if linear else y * step
    cumulative = np.concatenate(([0.0], np.cumsum(area)))
    j = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, len(t) - 2)
    into = tau - t[j]
    if linear:
        slope = (y[j + 1] - y[j]) / step[j]
        return cumulative[j] + y[j] * into + 0.5 * slope * into * into
    return cumulative[j] + y[j] * into
