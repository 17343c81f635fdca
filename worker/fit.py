"""The fit job: dataset + registered ensemble + options → MCEM fit (+ bootstrap) → result."""

from __future__ import annotations

import json
import math

import torch
from sqlalchemy import select

from app import jobs as job_rows
from app.ingest import load_canonical
from app.orm import Dataset, EnsembleVersion, Job
from app.registry import load_ensemble
from app.store import LocalStore


def json_safe(value):
    """JSON for every backend: PostgreSQL's JSON refuses NaN and infinities."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def fit_options(options: dict):
    from models.inverse import FitOptions
    return FitOptions(particles=options["particles"], estimator=options["estimator"], proposal=options["proposal"],
                      max_iterations=options["max_iterations"], fixed=dict(options["fixed"]),
                      start=options.get("start"), starts=options["starts"], seed=options["seed"],
                      uncertainty=options["uncertainty"])


def run_fit(job: Job, lease, sessions, store: LocalStore) -> dict:
    from models.inverse import fit, parametric_bootstrap
    from models.trials import from_columns
    from worker.tasks import LeaseLost

    with sessions() as session:
        dataset = session.get(Dataset, job.dataset_id)
        ens_row = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == job.ensemble_name,
                                                               EnsembleVersion.version == job.ensemble_version))
    ensemble = load_ensemble(store, ens_row.location, job.ensemble_sha256)
    trials = from_columns(load_canonical(store.get(f"datasets/{dataset.id}/canonical.csv")))
    options = fit_options(job.options)

    def report(progress: dict) -> None:
        with sessions() as session:
            if not job_rows.write_progress(session, job.id, lease.owner, json_safe(progress)):
                raise LeaseLost(job.id)

    def on_iteration(e: dict) -> None:
        report({"stage": "em", "iteration": e["iteration"], "max_iterations": options.max_iterations,
                "start": e["start"], "starts": options.starts, "log_likelihood": e["log_likelihood"],
                "theta": e["theta"], "sigma_a": e["sigma_a"]})

    report({"stage": "starting", "n_trials": trials.n})
    torch.manual_seed(options.seed)
    result = fit(ensemble, trials, options, progress=on_iteration, should_cancel=lease.should_stop)
    replicates = job.options.get("bootstrap", 0)
    if replicates:
        result.bootstrap = parametric_bootstrap(
            ensemble, trials, result, replicates, options, should_cancel=lease.should_stop,
            progress=lambda e: report({"stage": "bootstrap", "replicate": e["bootstrap_replicate"], "of": e["of"],
                                       "theta": result.theta, "log_likelihood": result.log_likelihood}))
    out = json_safe({
        "estimates": result.theta, "intervals_90": result.intervals, "std_errors": result.std_errors,
        "sigma_a": result.sigma_a, "log_likelihood": result.log_likelihood, "aic": result.aic, "bic": result.bic,
        "n_parameters": result.n_parameters, "iterations": result.iterations, "converged": result.converged,
        "free": result.free, "fixed": result.fixed, "correlation": result.correlation,
        "warnings": result.warnings, "bootstrap": result.bootstrap, "timing": result.timing,
        "trace": result.trace, "per_trial_log_likelihood": result.per_trial_log_likelihood,
        "n_trials": trials.n, "units": {c.name: c.unit for c in ensemble.spec.theta},
        "ensemble": {"name": job.ensemble_name, "version": job.ensemble_version, "sha256": job.ensemble_sha256},
    })
    store.put(f"fits/{job.id}/result.json", json.dumps(out, indent=1).encode())
    return out
