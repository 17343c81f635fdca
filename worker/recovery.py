"""The recovery check's jobs (app/services/recoveries.py): a replicate simulates the fitted agent
at θ̂ with the dataset's own trials and fits the simulated data as the lab's fit was fitted, with
intervals (models.inference.bootstrap.recovery_replicate); the join, once every replicate has
succeeded, summarises them per parameter (bias, spread, coverage of the 90 % intervals) and
stores the figure under the fit's folder (a purge of the fit removes it).

A replicate's progress is a fit's (worker.fit.FitProgress), rolled up on the parent. A replicate
has its own seed (the fit's seed and its number), so a retried one gives the same answer.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import get_settings
from app.db.orm import Job
from app.services import jobs as job_rows
from app.services.registry import spec_of, version_of_fit
from app.storage import keys
from app.storage.store import Store
from models.inference.result import json_safe
from worker.fit import child_progress, children_results, fit_inputs, fit_of_job, fit_options
from worker.lease import JobLease, renew, write_progress


def run_replicate(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """Replicate b: simulated at the fit's θ̂ and motor noise, fitted with the fit's options."""
    from models.inference.bootstrap import recovery_replicate

    fit = fit_of_job(job, sessions, "recovery check")
    assert fit.result is not None
    ensemble, trials = fit_inputs(fit, sessions, store)
    options = fit_options(fit.options).replaced(uncertainty=True)  # coverage needs the intervals
    progress = child_progress(job, options, sessions, lease)  # rolled up into the check's row
    progress.write({"stage": "starting", "n_trials": trials.n})
    row = recovery_replicate(
        ensemble,
        trials,
        fit.result,
        int(job.options["replicate"]),
        options,
        progress=progress.iteration,
        should_cancel=lease.should_stop,
        on_phase=progress.begin,
    )
    return json_safe(row)


def run_recovery(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """The join: every replicate's estimates and intervals → the summary and its figure."""
    from models.inference.bootstrap import summarise_recovery
    from models.report.recovery import recovery_figure

    fit = fit_of_job(job, sessions, "recovery check")
    assert fit.result is not None
    with sessions() as session:
        rows = job_rows.children(session, job.id)
        spec = spec_of(version_of_fit(session, fit))
    replicates = children_results(rows, "the recovery check's replicates")
    summarising = {**job_rows.roll_up(rows), "stage": "summarising", "phase": "summary", "step": 0, "steps": 1}
    write_progress(sessions, lease, job.id, json_safe(summarising))  # the replicates' figures kept
    truth = {k: float(v) for k, v in fit.result["estimates"].items()}
    summary = summarise_recovery(truth, list(fit.result["free"]), replicates)
    figure = recovery_figure(spec, summary, replicates)
    renew(sessions, lease, job.id, get_settings().lease_seconds)  # a worker that lost the job writes nothing
    store.put(keys.recovery_plot_key(fit.id, job.id), figure)
    return json_safe({"fit": fit.id, **summary, "fits": replicates})
