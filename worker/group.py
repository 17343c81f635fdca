"""The group fit's jobs (app/services/group_fits.py): a cell fits one subject's trials (in one
condition, with condition effects) as a fit of them would be fitted, with intervals, its fixed
components held (worker.fit); the join, once every cell has succeeded, reads each cell's Laplace
summary and fits the hierarchical model (models.inference.group.fit_group), and stores the result
and its forest plot under the group fit's folder (a purge of the dataset removes them).

A cell's progress is a fit's (worker.fit.FitProgress), rolled up on the parent. A cell's seed is
the request's, so a retried cell gives the same answer.
"""

from __future__ import annotations

import json
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import get_settings
from app.db.orm import Job
from app.services import jobs as job_rows
from app.services.group_fits import cell_rows
from app.services.registry import spec_of, version_of_fit
from app.storage import keys
from app.storage.store import Store
from models.inference.result import json_safe
from worker.fit import _fit, child_progress, children_results, fit_inputs, fit_options
from worker.lease import JobLease, renew, write_progress

# What a cell's row keeps of its fit (the join reads `free`, `std_errors` and `correlation`): not
# the trace or the per-trial log-likelihoods, which grow with the iterations and the trials.
CELL_KEEPS = (
    "free",
    "fixed",
    "estimates",
    "intervals_90",
    "std_errors",
    "correlation",
    "converged",
    "warnings",
    "log_likelihood",
    "log_likelihood_se",
    "sigma_a",
    "motor_noise",
    "n_trials",
    "units",
    "subject",
)
# What the group fit's result shows of each cell's fit.
CELL_SHOWS = ("n_trials", "estimates", "intervals_90", "std_errors", "converged", "warnings")


def run_cell(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """One cell: a fit of its trials with the group fit's options and fixed components."""
    subject, condition = str(job.options["subject"]), job.options.get("condition")
    ensemble, trials = fit_inputs(job, sessions, store, lambda columns: cell_rows(columns, subject, condition))
    options = fit_options(job.options)
    progress = child_progress(job, options, sessions, lease)  # rolled up into the group fit's row
    out = _fit(job, ensemble, trials, options, lease, progress)
    kept = {k: out[k] for k in CELL_KEEPS if k in out}
    return json_safe({**kept, "condition": job.options.get("condition")})


def run_group_fit(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """The join: every cell's fit → the population, the condition effects, the shrunk estimates and
    the forest plot."""
    from models.inference.group import Cell, GroupModel, fit_group
    from models.report.group import group_figure

    with sessions() as session:
        rows = job_rows.children(session, job.id)
        spec = spec_of(version_of_fit(session, job))
    children_results(rows, "the group fit's cells")
    joining = {**job_rows.roll_up(rows), "stage": "joining", "phase": "population", "step": 0, "steps": 1}
    write_progress(sessions, lease, job.id, json_safe(joining))  # the cells' figures kept
    given = job.options["model"]
    model = GroupModel(
        roles=dict(given.get("roles") or {}),
        effects=tuple(given.get("effects") or ()),
        reference=given.get("reference"),
    )
    cells = []
    for r in rows:
        assert r.result is not None
        cells.append(Cell.from_result(spec, str(r.options["subject"]), r.options.get("condition"), r.result))
    group = fit_group(spec, cells, model)
    shown = [
        {
            "cell": r.options["cell"],
            "subject": r.options["subject"],
            "condition": r.options.get("condition"),
            "job": r.id,
            **{k: (r.result or {}).get(k) for k in CELL_SHOWS},
        }
        for r in rows
    ]
    out = group.to_json(dataset=job.dataset_id, fixed=dict(job.options.get("fixed") or {}))
    out = json_safe({**out, "cells": shown})
    figure = group_figure(spec, out)
    renew(sessions, lease, job.id, get_settings().lease_seconds)  # a worker that lost the job writes nothing
    store.put(keys.group_fit_key(job.id, "result.json"), json.dumps(out, indent=1, allow_nan=False).encode())
    store.put(keys.group_fit_key(job.id, "plot.png"), figure)
    return out
