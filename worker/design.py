"""The design job: a succeeded fit's θ̂, motor noise and intervals → which trials to run next
(models.inference.design.design on the fit's own ensemble and trials, loaded as the fit job loads
them, over the grid the job's options name) and its figure (models.report.design), stored under
the fit's folder: `fits/<id>/design/<digest>.png`, then `.json` (app/services/design.py serves
them; the JSON's presence says both are there).

Progress: `{"phase": "design", "step": j, "steps": m}`: the recorded trials' information is the
first step, then one per candidate of the grid. Cancellation is checked at each step. Nothing is
stored until the whole design is computed and the lease is renewed.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import get_settings
from app.db.orm import Job
from app.storage import keys
from app.storage.store import Store
from worker.fit import fit_inputs
from worker.lease import JobLease, renew, write_progress


class DesignCancelled(Exception):
    """The design job was asked to stop."""


def run_design(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """The fit's design for the job's grid, stored with its figure; the job's result says what was stored."""
    import json

    from models.inference.design import DesignOptions, design
    from models.inference.result import json_safe
    from models.report.design import design_figure

    fit = _fit_of(job, sessions)
    ensemble, trials = fit_inputs(fit, sessions, store)
    options = job.options
    grid = DesignOptions(
        distances=tuple(float(d) for d in options["distances"]),
        bearings_deg=tuple(float(b) for b in options["bearings_deg"]),
        per_candidate=int(options["per_candidate"]),
        particles=int(options["particles"]),
        seed=int(fit.options.get("seed", 0)),
    )

    def progress(step: int, steps: int) -> None:
        if lease.should_stop():  # LeaseLost once another worker holds the job
            raise DesignCancelled(job.id)
        write_progress(sessions, lease, job.id, {"phase": "design", "step": step, "steps": steps})

    progress(0, len(grid.distances) * len(grid.bearings_deg) + 1)
    plan = json_safe(design(ensemble, trials, fit.result or {}, grid, progress=progress))
    figure = design_figure(plan)
    digest = str(options["digest"])
    renew(sessions, lease, job.id, get_settings().lease_seconds)  # still this worker's job: store
    store.put(keys.design_key(fit.id, digest, "png"), figure)
    store.put(keys.design_key(fit.id, digest, "json"), json.dumps(plan).encode())
    return {
        "fit": fit.id,
        "digest": digest,
        "candidates": len(plan["candidates"]),
        "per_candidate": grid.per_candidate,
        "particles": grid.particles,
        "recorded_trials": plan["recorded_trials"],
    }


def _fit_of(job: Job, sessions: sessionmaker[Session]) -> Job:
    """The succeeded fit the job designs for (of the job's lab and dataset)."""
    fit_id = job.options.get("fit_id")
    with sessions() as session:
        fit = session.get(Job, fit_id) if fit_id else None
        if fit is not None:
            session.expunge(fit)
    if fit is None or fit.kind != "fit" or fit.lab_id != job.lab_id or fit.dataset_id != job.dataset_id:
        raise ValueError(f"no fit {fit_id!r} of this job's lab and dataset")
    if fit.status != "succeeded" or not fit.result:
        raise ValueError(f"fit {fit.id} is {fit.status}; its design needs its result")
    return fit
