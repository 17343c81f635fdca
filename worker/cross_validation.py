"""The cross-validation's jobs (app/services/cross_validations.py): a fold fits the model of the
lab's fit on the other folds' trials and scores its own (models.inference.crossval.cv_fold); the
join, once every fold has succeeded, sums their held-out log-likelihoods (summarise_folds).

A fold's progress is a fit's (worker.fit.FitProgress), rolled up on the parent. A fold's fit has
the fit's seed plus its number, so a retried fold gives the same answer.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.db.orm import Job
from app.services import jobs as job_rows
from app.storage.store import Store
from models.inference.result import json_safe
from worker.fit import child_progress, children_results, fit_inputs, fit_of_job, fit_options
from worker.lease import JobLease


def run_fold(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """Fold j of the fit's trials: fitted on the others with the fit's options, scored on its own."""
    from models.inference.crossval import cv_fold

    fit = fit_of_job(job, sessions, "cross-validation")
    ensemble, trials = fit_inputs(fit, sessions, store)
    options = fit_options(fit.options)
    progress = child_progress(job, options, sessions, lease)  # rolled up into the cross-validation's row
    progress.write({"stage": "starting", "n_trials": trials.n})
    fold = cv_fold(
        ensemble,
        trials,
        options,
        int(job.options["folds"]),
        int(job.options["fold"]),
        split_seed=int(job.options["seed"]),
        progress=progress.iteration,
        should_cancel=lease.should_stop,
        on_phase=progress.begin,
    )
    return json_safe(fold)


def run_cross_validation(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """The join: every fold's held-out log-likelihoods → their sum and each trial's."""
    from models.inference.crossval import summarise_folds

    fit = fit_of_job(job, sessions, "cross-validation")
    with sessions() as session:
        rows = job_rows.children(session, job.id)
    folds = children_results(rows, "the cross-validation's folds")
    return json_safe({"fit": fit.id, **summarise_folds(folds)})
