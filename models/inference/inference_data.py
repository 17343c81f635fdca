"""The fit in the formats a lab's own tools read: ArviZ InferenceData (`to_inference_data`, written
as netCDF by `netcdf_bytes`) and the per-trial table (`trial_table`).

A fit is a maximum likelihood estimate (MCEM), not a posterior. ArviZ's `posterior` group holds
what the fit has of a distribution of θ: the parametric bootstrap's refits where it ran (the
estimator's spread under θ̂: models.inference.bootstrap), else θ̂ alone as one draw; its attrs say
which. The per-trial log-likelihoods exist at θ̂ only (the bootstrap refitted simulated trials, not
these), so `log_likelihood` holds one draw whatever `posterior` holds. On it `arviz.waic` runs and
gives elpd_waic = Σ ℓ_n(θ̂) with p_waic = 0 (the in-sample log-likelihood, with no penalty for the
parameters), and so does `arviz.compare(..., ic="waic")`; `arviz.loo` needs several draws and
raises on one. See docs/science/exports.md.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from models.inference.goodness import MISFIT_Z, trial_z
from models.task.spec import TaskSpec

ESTIMATOR = "maximum likelihood (MCEM)"
LOG_LIKELIHOOD_VAR = "trials"  # the log_likelihood group's variable (what arviz.waic/compare read)
CHANNELS = ("action_v", "action_w")  # the motor noise's action channels (FitResult.motor_noise)
BOUNDS = ("lower", "upper")


class ExportError(ValueError):
    """The result lacks what the export needs, or does not match the trials given."""


def _floats(values: Sequence[Any]) -> np.ndarray:
    """JSON numbers (null where the result had NaN or an infinity: result.json_safe) as float64."""
    return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)


def per_trial_log_likelihood(result: Mapping[str, Any], n_trials: int | None = None) -> np.ndarray:
    """ℓ_n(θ̂) per trial (N,), checked against the number of trials where it is given."""
    values = result.get("per_trial_log_likelihood")
    if not values:
        raise ExportError("the fit's result has no per-trial log-likelihoods")
    ll = _floats(values)
    if n_trials is not None and len(ll) != n_trials:
        raise ExportError(f"the fit's result has {len(ll)} per-trial log-likelihoods for {n_trials} trials")
    return ll


def _trial_coord(trial_ids: Sequence[Any] | None, n: int) -> np.ndarray:
    if trial_ids is None:
        return np.arange(1, n + 1)
    ids = np.asarray(list(trial_ids))
    return ids.astype(str) if ids.dtype == object else ids  # netCDF: one type per coordinate


def _free(result: Mapping[str, Any], spec: TaskSpec) -> list[str]:
    estimates = result.get("estimates") or {}
    if not estimates:
        raise ExportError("the fit's result has no estimates")
    fixed = result.get("fixed") or {}
    free = list(result.get("free") or [n for n in spec.theta_names if n in estimates and n not in fixed])
    unknown = [n for n in [*free, *fixed] if n not in spec.theta_names]
    if unknown:
        raise ExportError(f"the fit's result names {', '.join(unknown)}, not parameters of its ensemble")
    missing = [n for n in free if estimates.get(n) is None]
    if missing:
        raise ExportError(f"the fit's result has no estimate of {', '.join(missing)}")
    return free


def _draws(result: Mapping[str, Any], free: list[str]) -> tuple[str, dict[str, np.ndarray], np.ndarray | None]:
    """("bootstrap" | "point estimate", free component → (B,), motor noise (B, 2) or None)."""
    estimates, motor = result["estimates"], result.get("motor_noise")
    draws = (result.get("bootstrap") or {}).get("draws") or {}
    theta = draws.get("theta") or {}
    if theta:
        missing = [n for n in free if n not in theta]
        if missing:
            raise ExportError(f"the fit's bootstrap has no draws of {', '.join(missing)}")
        b = {len(theta[n]) for n in free}
        motor_draws = draws.get("motor_noise") or {}
        if all(c in motor_draws for c in CHANNELS):
            b |= {len(motor_draws[c]) for c in CHANNELS}
        if len(b) != 1:
            raise ExportError("the fit's bootstrap draws are not all of one length")
        sigma = np.stack([_floats(motor_draws[c]) for c in CHANNELS], -1) if motor_draws else None
        return "bootstrap", {n: _floats(theta[n]) for n in free}, sigma
    sigma = _floats([motor[c] for c in CHANNELS])[None] if motor and all(c in motor for c in CHANNELS) else None
    return "point estimate", {n: _floats([estimates[n]]) for n in free}, sigma


def _interval_rows(intervals: Mapping[str, Any] | None, names: list[str]) -> np.ndarray:
    intervals = intervals or {}
    return np.array([_floats(intervals.get(n) or [None, None]) for n in names], dtype=np.float64).reshape(-1, 2)


def _by_name(values: Mapping[str, Any] | None, names: list[str]) -> np.ndarray:
    values = values or {}
    return _floats([values.get(n) for n in names])


def _attrs(values: Mapping[str, Any]) -> dict[str, Any]:
    """netCDF attributes: numbers and text only (no null, no bool: netCDF has neither)."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        if v is None:
            continue
        out[k] = int(v) if isinstance(v, bool) else v
    return out


def to_inference_data(
    result: Mapping[str, Any],
    spec: TaskSpec,
    trial_ids: Sequence[Any] | None = None,
    steps: Sequence[int] | None = None,
    *,
    fit_id: str | None = None,
    dataset_id: str | None = None,
) -> Any:
    """The fit's result (FitResult.to_json, as the worker stores it) as arviz.InferenceData.

    Groups:
        posterior: one variable per free θ component (chain, draw) and `motor_noise` (chain, draw,
            action): the bootstrap's B refits where the result has them (draw = replicate), else θ̂
            as one draw. attrs: estimator, draws ("bootstrap" | "point estimate").
        log_likelihood: `trials` (chain=1, draw=1, trial): ℓ_n at θ̂.
        constant_data: the estimate and what the result says of it: `estimate`, `interval_90`
            (Laplace, in the parameters' units), `std_error` (in the fit scale: log for log-uniform
            components), `correlation`, `motor_noise`, `fixed` (the components held fixed), the
            bootstrap's `bootstrap_interval_90`, `bootstrap_std`, `bootstrap_bias` where it ran, and
            `steps` (rows per trial) where given.
        attrs (of the whole): estimator, draws, the fit's and dataset's ids, the ensemble's name,
            version and sha256, the summed log-likelihood with its Monte Carlo se, AIC, BIC.

    `trial_ids`: the dataset's trial ids in the fit's order (the `trial` coordinate; positions
    1…N where not given). ExportError when the result lacks per-trial log-likelihoods or estimates,
    or its numbers do not match the trials given.

    Example:
        idata = to_inference_data(job.result, spec, trials.ids, trials.lengths.tolist())
        arviz.waic(idata)  # elpd_waic = Σ ℓ_n(θ̂), p_waic = 0
    """
    n = len(trial_ids) if trial_ids is not None else None
    ll = per_trial_log_likelihood(result, n)
    trial = _trial_coord(trial_ids, len(ll))
    if steps is not None and len(steps) != len(ll):
        raise ExportError(f"{len(steps)} trial lengths for {len(ll)} trials")
    free = _free(result, spec)
    fixed = {k: v for k, v in (result.get("fixed") or {}).items()}
    kind, theta_draws, sigma_draws = _draws(result, free)
    import arviz as az  # seconds to import: only once the result is known to export

    n_draws = len(next(iter(theta_draws.values()))) if theta_draws else 1
    coords: dict[str, Any] = {
        "trial": trial,
        "action": list(CHANNELS),
        "parameter": free,
        "with_parameter": free,
        "fixed_parameter": list(fixed),
        "bound": list(BOUNDS),
    }

    posterior_data: dict[str, np.ndarray] = {n: v.reshape(1, -1) for n, v in theta_draws.items()}
    dims: dict[str, list[str]] = {}
    if sigma_draws is not None:
        posterior_data["motor_noise"] = sigma_draws.reshape(1, -1, len(CHANNELS))
        dims["motor_noise"] = ["action"]
    posterior = az.dict_to_dataset(
        posterior_data,
        coords={"draw": np.arange(n_draws), "action": coords["action"]},
        dims=dims,
        attrs={"estimator": ESTIMATOR, "draws": kind},
    )
    for name in free:
        c = spec.theta[spec.index(name)]
        posterior[name].attrs.update(
            unit=c.unit, prior_low=c.low, prior_high=c.high, prior_scale="log" if c.log else "linear"
        )
    if "motor_noise" in posterior:
        posterior["motor_noise"].attrs.update(
            description="the motor noise's standard deviation per action channel, in joystick units (actions lie in ±1)"
        )

    log_likelihood = az.dict_to_dataset(
        {LOG_LIKELIHOOD_VAR: ll.reshape(1, 1, -1)},
        coords={"trial": trial},
        dims={LOG_LIKELIHOOD_VAR: ["trial"]},
        attrs=_attrs(
            {
                "at": "the estimate θ̂ (the per-trial log-likelihoods exist there only)",
                "log_likelihood": result.get("log_likelihood"),
                "log_likelihood_se": result.get("log_likelihood_se"),
            }
        ),
    )

    constant: dict[str, np.ndarray] = {
        "estimate": _by_name(result["estimates"], free),
        "interval_90": _interval_rows(result.get("intervals_90"), free),
        "std_error": _by_name(result.get("std_errors"), free),
        "fixed": _floats(list(fixed.values())),
    }
    constant_dims = {
        "estimate": ["parameter"],
        "interval_90": ["parameter", "bound"],
        "std_error": ["parameter"],
        "fixed": ["fixed_parameter"],
    }
    correlation = result.get("correlation")
    if correlation and len(correlation) == len(free):
        constant["correlation"] = np.array([_floats(row) for row in correlation], dtype=np.float64)
        constant_dims["correlation"] = ["parameter", "with_parameter"]
    motor = result.get("motor_noise") or {}
    if all(c in motor for c in CHANNELS):
        constant["motor_noise"] = _floats([motor[c] for c in CHANNELS])
        constant_dims["motor_noise"] = ["action"]
    bootstrap = result.get("bootstrap") or {}
    if bootstrap.get("intervals"):
        constant["bootstrap_interval_90"] = _interval_rows(bootstrap["intervals"], free)
        constant["bootstrap_std"] = _by_name(bootstrap.get("std"), free)
        constant["bootstrap_bias"] = _by_name(bootstrap.get("bias"), free)
        constant_dims.update(
            bootstrap_interval_90=["parameter", "bound"], bootstrap_std=["parameter"], bootstrap_bias=["parameter"]
        )
    if steps is not None:
        constant["steps"] = np.asarray(list(steps), dtype=np.int64)
        constant_dims["steps"] = ["trial"]
    constant_data = az.dict_to_dataset(
        constant,
        coords=coords,
        dims=constant_dims,
        default_dims=[],
        attrs={
            "interval_90": "90 % Laplace intervals, in the parameters' units",
            "std_error": "in the fit scale: log for log-uniform components",
        },
    )
    ensemble = result.get("ensemble") or {}
    attrs = _attrs(
        {
            "estimator": ESTIMATOR,
            "draws": kind,
            "fit_id": fit_id,
            "dataset_id": dataset_id or result.get("dataset"),
            "subject": result.get("subject"),
            "ensemble_name": ensemble.get("name"),
            "ensemble_version": ensemble.get("version"),
            "ensemble_sha256": ensemble.get("sha256"),
            "n_trials": len(ll),
            "log_likelihood": result.get("log_likelihood"),
            "log_likelihood_se": result.get("log_likelihood_se"),
            "aic": result.get("aic"),
            "bic": result.get("bic"),
            "n_parameters": result.get("n_parameters"),
            "converged": result.get("converged"),
            "bootstrap_replicates": bootstrap.get("replicates"),
        }
    )
    return az.InferenceData(
        posterior=posterior, log_likelihood=log_likelihood, constant_data=constant_data, attrs=attrs
    )


def netcdf_bytes(idata: Any) -> bytes:
    """The InferenceData as one netCDF-4 file (its groups as netCDF groups), in memory: written
    through a temporary file, which h5netcdf needs."""
    with tempfile.TemporaryDirectory(prefix="irc-idata-") as folder:
        path = Path(folder) / "inference-data.nc"
        idata.to_netcdf(str(path))
        return path.read_bytes()


def trial_table(result: Mapping[str, Any], trial_ids: Sequence[Any], steps: Sequence[int]) -> dict[str, np.ndarray]:
    """One row per trial of the fit, in its order: `trial` (the dataset's id), `log_likelihood`
    (ℓ_n at θ̂), `steps` (its recorded rows) and, where the result has a goodness of fit, what the
    model's own simulated behaviour gives for as many rows (`expected_log_likelihood` = T_n m̄),
    the trial's `z` and `misfit` (z < −MISFIT_Z: models.inference.goodness)."""
    ll = per_trial_log_likelihood(result, len(trial_ids))
    if len(steps) != len(ll):
        raise ExportError(f"{len(steps)} trial lengths for {len(ll)} trials")
    rows = np.asarray(list(steps), dtype=np.int64)
    ids = list(trial_ids)
    table: dict[str, np.ndarray] = {
        "trial": np.array(ids, dtype=object) if any(isinstance(t, str) for t in ids) else np.asarray(ids),
        "log_likelihood": ll,
        "steps": rows,
    }
    per_row = ((result.get("goodness_of_fit") or {}).get("per_row")) or {}
    mean, variance = per_row.get("simulated_mean"), per_row.get("simulated_variance")
    if mean is not None and variance is not None:
        z = trial_z(torch.from_numpy(ll), torch.from_numpy(rows).double(), float(mean), float(variance)).numpy()
        table["expected_log_likelihood"] = rows * float(mean)
        table["z"] = z
        table["misfit"] = z < -MISFIT_Z
    return table
