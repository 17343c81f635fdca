"""Group fits: a hierarchical model over the subjects of one dataset (models.inference.group).

A group fit is one parent job (kind "group-fit", the resource) with one child job per cell (kind
"group-cell"): a cell is a subject, or a subject in one condition when the model has condition
effects (the dataset's `condition` column; a trial's condition is its first row's). Each cell is
fitted on its own trials as a fit would be (the request's fit options, the fixed components held at
their values, intervals on, no report); the cells run in parallel on any fit workers. The parent's
own run is the join (worker/group.py): the cells' Laplace summaries → the population (median,
spread, condition shifts with their test) and each subject's shrunk estimate, and a forest plot.
Progress, cancel, retries after a worker's death and a cell's failure failing the group fit are
the parent/child machinery of app/services/jobs.py, as for a recovery check. The result and the
figure live under the group fit's own folder in the store, so a purge of the dataset removes them.
The model's design and its evidence: docs/design/group-fits.md.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from celery import Celery
from sqlalchemy.orm import Session

from app.core.ids import new_id
from app.core.problems import Problem, not_found
from app.db.orm import Dataset, Job
from app.db.repositories import Datasets, Jobs
from app.ingest.canonical import load_canonical, subject_rows
from app.schemas.group_fits import GroupFitCreate, GroupFitList, GroupFitOut, GroupFitResult
from app.services import jobs as job_rows
from app.services import quotas
from app.services.idempotency import Answer, IdempotentRequest, replay
from app.services.registry import check_compatible, resolve, spec_of
from app.storage import keys
from app.storage.store import Store
from models.inference.group import GroupModel, check_model
from models.task.spec import TaskSpec

KIND, CELL_KIND = "group-fit", "group-cell"
CREATE_ENDPOINT = "POST /v1/group-fits"
SLUG, TITLE = "invalid-group-fit", "Invalid group fit"


def _invalid(field: str, detail: str) -> Problem:
    return Problem(422, TITLE, detail, slug=SLUG, field=field)


def _repo(session: Session, lab_id: str) -> Jobs:
    return Jobs(session, lab_id, KIND)


def _get(session: Session, lab_id: str, group_fit_id: str) -> Job:
    try:
        return _repo(session, lab_id).get(group_fit_id)
    except Problem:
        raise not_found("group fit") from None


def group_fit_out(job: Job) -> GroupFitOut:
    fields = job_rows.job_fields(job, f"/v1/group-fits/{job.id}")
    if job.status == "succeeded":
        fields["links"]["plot"] = f"/v1/group-fits/{job.id}/plot"
    return GroupFitOut(**fields, result=None if job.result is None else GroupFitResult.model_validate(job.result))


# -- the dataset's cells ---------------------------------------------------------------------------


def _first_rows(columns: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(trial ids, the index of each one's first row in time)."""
    trial = np.asarray(columns["trial"])
    order = np.lexsort((np.asarray(columns["t"], dtype=float), trial))
    ids, first = np.unique(trial[order], return_index=True)
    return ids, order[first]


def trial_conditions(columns: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(trial ids, their conditions): each trial's condition is its first row's (in time), as the
    upload's condition filter reads it."""
    ids, first = _first_rows(columns)
    return ids, np.asarray(columns["condition"])[first]


def cell_rows(columns: dict[str, np.ndarray], subject: str, condition: str | None) -> dict[str, np.ndarray]:
    """The canonical columns of one cell's trials: the subject's (app.ingest.canonical.subject_rows),
    and of those the trials in the condition when one is given."""
    rows = subject_rows(columns, subject)
    if condition is None:
        return rows
    if "condition" not in rows:
        raise ValueError("the dataset has no condition column")
    ids, conditions = trial_conditions(rows)
    keep = np.isin(np.asarray(rows["trial"]), ids[conditions == condition])
    if not keep.any():
        raise ValueError(f"the dataset has no trials of subject {subject!r} in condition {condition!r}")
    return {k: v[keep] for k, v in rows.items()}


def _cells_by_condition(store: Store, dataset: Dataset) -> list[tuple[str, str]]:
    """(subject, condition) of every pair the dataset has trials of, by subject then condition."""
    columns = load_canonical(store.get(keys.dataset_canonical_key(dataset.id)))
    _, first = _first_rows(columns)
    pairs = zip(np.asarray(columns["subject"])[first].tolist(), np.asarray(columns["condition"])[first].tolist())
    return sorted({(str(s), str(c)) for s, c in pairs})


def _cells(
    store: Store, dataset: Dataset, body: GroupFitCreate, max_cells: int
) -> tuple[list[tuple[str, str | None]], bool]:
    """The cells of the request (and whether they are by condition); 422 naming the field when the
    dataset cannot be fitted as a group that way."""
    summary = dataset.summary or {}
    subjects: list[str] = summary.get("subjects") or []
    if len(subjects) < 2:
        what = f"one subject ({subjects[0]!r})" if subjects else "no subject column"
        raise _invalid(
            "dataset",
            f"a group fit needs at least two subjects (the dataset's `subject` column); this dataset has {what}",
        )
    effects = body.model.effects
    by_condition = body.condition_column if body.condition_column is not None else bool(effects)
    if effects and not by_condition:
        raise _invalid("condition_column", "model.effects need the cells by condition; condition_column is false")
    if by_condition and "condition" not in (summary.get("columns") or []):
        field = "model.effects" if body.condition_column is None else "condition_column"
        raise _invalid(field, "the cells by condition need the dataset's `condition` column; this dataset has none")
    if len(subjects) > max_cells:  # before the dataset is read: it would only have more cells
        raise _invalid(
            "dataset",
            f"the dataset has {len(subjects)} subjects; a group fit fits at most {max_cells} cells "
            "(the service's bound)",
        )
    cells: list[tuple[str, str | None]] = (
        list(_cells_by_condition(store, dataset)) if by_condition else [(s, None) for s in subjects]
    )
    if len(cells) > max_cells:
        raise _invalid(
            "dataset",
            f"the dataset has {len(cells)} (subject, condition) cells; a group fit fits at most {max_cells} "
            "(the service's bound)",
        )
    return cells, by_condition


# -- the request's checks --------------------------------------------------------------------------


def _known(spec: TaskSpec, name: str, field: str) -> None:
    if name not in spec.theta_names:
        raise _invalid(field, f"{field}: unknown component {name!r}; the ensemble's are {', '.join(spec.theta_names)}")


def _in_box(spec: TaskSpec, name: str, value: float, field: str) -> None:
    c = spec.theta[spec.index(name)]
    if not (math.isfinite(value) and c.low <= value <= c.high):
        raise _invalid(field, f"{field}={value:g} is outside the ensemble's prior box [{c.low:g}, {c.high:g}]")


def _model_field(message: str) -> str:
    """The request's field a models.inference.group.check_model message is about (it starts with it)."""
    head = message.split(":", 1)[0].split(" ", 1)[0]
    return "model." + (head if head.split(".", 1)[0] in ("roles", "effects", "reference") else "roles")


def _checked_model(spec: TaskSpec, body: GroupFitCreate) -> tuple[GroupModel, dict[str, float]]:
    """The group model and the value of every fixed component; 422 naming the field."""
    for name in body.model.roles:
        _known(spec, name, f"model.roles.{name}")
    for name in body.model.effects:
        _known(spec, name, "model.effects")
    model = GroupModel(roles=dict(body.model.roles), effects=tuple(body.model.effects), reference=body.model.reference)
    for name, value in body.fixed.items():
        _known(spec, name, f"fixed.{name}")
        if model.role(name) != "fixed":
            raise _invalid(
                f"fixed.{name}",
                f"fixed.{name}: {name} is {model.role(name)} in model.roles; a value is for a fixed component only",
            )
        _in_box(spec, name, value, f"fixed.{name}")
    fixed = {
        n: float(body.fixed.get(n, spec.theta[spec.index(n)].centre))
        for n in spec.theta_names
        if model.role(n) == "fixed"
    }
    return model, fixed


def _check_options(spec: TaskSpec, body: GroupFitCreate) -> None:
    options = body.options
    if options.fixed:
        raise _invalid("options.fixed", "options.fixed: give the fixed role in model.roles and its value in `fixed`")
    if not options.uncertainty:
        raise _invalid("options.uncertainty", "options.uncertainty: a group fit needs every cell's intervals")
    if options.bootstrap:
        raise _invalid(
            "options.bootstrap", "options.bootstrap: a group fit uses the cells' Laplace intervals, not a bootstrap"
        )
    for name, value in (options.start or {}).items():
        _known(spec, name, f"options.start.{name}")
        _in_box(spec, name, value, f"options.start.{name}")


# -- the routes' work ------------------------------------------------------------------------------


def create(
    session: Session,
    celery: Celery,
    store: Store,
    body: GroupFitCreate,
    lab_id: str,
    max_attempts: int,
    max_cells: int,
    idempotency_key: str | None,
    rules: quotas.Policy,
) -> Answer:
    """Queue a group fit of a dataset of the lab: its cells, then their join (which waits for them).
    422 naming the field for a request the data or the model cannot serve, 429 past the lab's
    active-jobs quota (the group fit counts as one job)."""
    request = IdempotentRequest.of_body(lab_id, CREATE_ENDPOINT, idempotency_key, body)
    replayed = replay(session, request)
    if replayed is not None:
        return replayed
    try:
        dataset = Datasets(session, lab_id).get(body.dataset)
    except Problem:
        raise Problem(
            422, "Unknown dataset", f"no dataset {body.dataset!r} in your lab", slug="unknown-dataset", field="dataset"
        ) from None
    ens = resolve(session, body.ensemble).row
    check_compatible(ens, dataset.dt, dataset.world)
    spec = spec_of(ens)
    _check_options(spec, body)
    model, fixed = _checked_model(spec, body)
    cells, by_condition = _cells(store, dataset, body, max_cells)
    conditions = list(dict.fromkeys(c for _, c in cells))
    try:
        check_model(spec, model, conditions)
    except ValueError as e:
        raise _invalid(_model_field(str(e)), str(e)) from None
    reference = model.reference if model.reference is not None or not by_condition else sorted(map(str, conditions))[0]

    def job(kind: str, parent_id: str | None, options: dict[str, Any]) -> Job:
        return Job(
            id=new_id(),
            kind=kind,
            parent_id=parent_id,
            lab_id=lab_id,
            dataset_id=dataset.id,
            ensemble_ref=body.ensemble,
            ensemble_name=ens.name,
            ensemble_version=ens.version,
            ensemble_sha256=ens.sha256,
            options=options,
            max_attempts=max_attempts,
            status="queued",
            attempts=0,
            cancel_requested=False,
        )

    fit_options = body.options.model_dump()
    parent = job(
        KIND,
        None,
        {
            "model": {"roles": dict(model.roles), "effects": list(model.effects), "reference": reference},
            "fixed": fixed,
            "condition_column": by_condition,
            "cells": len(cells),
            "options": fit_options,
        },
    )
    # Each cell is fitted as a fit of its trials would be: the fixed components held, intervals on
    # (its Laplace summary is what the group model reads), no bootstrap, no report.
    cell_options = {**fit_options, "fixed": fixed, "uncertainty": True, "bootstrap": 0, "report": False}
    children = [
        job(CELL_KIND, parent.id, {**cell_options, "cell": i, "subject": subject, "condition": condition})
        for i, (subject, condition) in enumerate(cells)
    ]
    parent.progress = job_rows.roll_up(children)

    def answer() -> Answer:
        out = group_fit_out(parent)
        return Answer(202, json.loads(out.model_dump_json()), out.links["self"])

    return job_rows.submit(session, celery, [parent, *children], request, answer, rules)


def get(session: Session, lab_id: str, group_fit_id: str) -> GroupFitOut:
    return group_fit_out(job_rows.settled(session, _get(session, lab_id, group_fit_id)))


def page(
    session: Session, lab_id: str, limit: int, offset: int, dataset: str | None, status: str | None
) -> GroupFitList:
    rows, total = _repo(session, lab_id).page(limit, offset, dataset=dataset, status=status)
    return GroupFitList(items=[group_fit_out(r) for r in rows], total=total, limit=limit, offset=offset)


def cancel(session: Session, lab_id: str, group_fit_id: str) -> GroupFitOut:
    """The group fit and its cells: queued ones at once, running ones at their next EM iteration."""
    return group_fit_out(job_rows.cancel(session, _get(session, lab_id, group_fit_id)))


def plot(session: Session, store: Store, lab_id: str, group_fit_id: str) -> bytes:
    """The group fit's forest plot (PNG); 409 until the group fit has succeeded."""
    job = _get(session, lab_id, group_fit_id)
    key = keys.group_fit_key(job.id, "plot.png")
    if job.status != "succeeded" or not store.exists(key):
        raise Problem(
            409,
            "Group fit not finished",
            f"the group fit is {job.status}; its figure is drawn once every cell has been fitted",
            slug="group-fit-not-finished",
            group_fit_status=job.status,
        )
    return store.get(key)
