"""The beliefs job: a succeeded fit's θ̂ and motor noise → the agent's beliefs per trial and time
step (models.inference.beliefs.beliefs_of_fit, on the fit's own ensemble and trials, loaded as the
fit job loads them), stored under the fit's folder: `fits/<id>/beliefs.parquet`, and for a dataset
uploaded as NWB `fits/<id>/beliefs.nwb`, the upload with the table added as the processing module
`irc_beliefs` (app/services/beliefs.py serves them).

Progress: `{"phase": "beliefs", "step": j, "steps": m}` per chunk of trials, with the trials done,
then `{"phase": "nwb"}` while the NWB file is written. Cancellation is checked between chunks.
Nothing is stored until the whole table is computed and the lease is renewed; the NWB file goes
first and the Parquet table last, so the table's presence says both are there. An NWB export that
fails leaves the table standing (the result's `nwb_error` says why): the other formats are served.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.core.settings import get_settings
from app.db.orm import Job
from app.ingest.nwb_export import nwb_with_table
from app.services.beliefs import NWB_MODULE, from_nwb, table_parquet
from app.storage import keys
from app.storage.store import Store
from worker.fit import fit_inputs
from worker.lease import JobLease, renew, write_progress

log = logging.getLogger("irc.worker")
CHUNK_TRIALS = 50  # trials per progress step (and per cancellation check)


class BeliefsCancelled(Exception):
    """The beliefs job was asked to stop."""


def run_beliefs(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """The fit's belief table, stored; the job's result says what was stored."""
    from models.inference.beliefs import BELIEF_COLUMNS, BELIEF_DESCRIPTIONS, beliefs_of_fit

    fit = _fit_of(job, sessions)
    ensemble, trials = fit_inputs(fit, sessions, store)
    particles = int(job.options["particles"])
    chunks = -(-trials.n // CHUNK_TRIALS)

    def progress(step: int, steps: int, done: int) -> None:
        if lease.should_stop():  # LeaseLost once another worker holds the job
            raise BeliefsCancelled(job.id)
        write_progress(
            sessions,
            lease,
            job.id,
            {"phase": "beliefs", "step": step, "steps": steps, "trials_done": done, "trials": trials.n},
        )

    progress(0, chunks, 0)
    table = beliefs_of_fit(
        ensemble,
        trials,
        fit.result or {},
        particles=particles,
        seed=int(fit.options.get("seed", 0)),
        proposal=fit.options.get("proposal") or "linearised",
        chunk_trials=CHUNK_TRIALS,
        progress=progress,
    )
    parquet = table_parquet(table)
    nwb, nwb_error = None, None
    assert fit.dataset_id is not None  # a fit is always of a dataset
    if from_nwb(store, fit.dataset_id):
        write_progress(sessions, lease, job.id, {"phase": "nwb", "step": 0, "steps": 1, "trials": trials.n})
        try:
            nwb = nwb_with_table(
                store.get(keys.dataset_upload_key(fit.dataset_id)),
                NWB_MODULE,
                "beliefs",
                f"the agent's beliefs per trial and time step under the θ̂ of fit {fit.id} (IRC Lab Service)",
                table,
                BELIEF_DESCRIPTIONS,
            )
        except Exception as e:  # the table stands without its NWB file
            log.exception("job %s: the NWB export of fit %s's beliefs failed", job.id, fit.id)
            nwb_error = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
    renew(sessions, lease, job.id, get_settings().lease_seconds)  # still this worker's job: store
    if nwb is not None:
        store.put(keys.beliefs_key(fit.id, "nwb"), nwb)
    store.put(keys.beliefs_key(fit.id, "parquet"), parquet)
    formats = ["csv", "parquet"] + (["nwb"] if nwb is not None else [])
    return {
        "fit": fit.id,
        "rows": int(len(table["trial"])),
        "trials": trials.n,
        "particles": particles,
        "columns": list(BELIEF_COLUMNS),
        "formats": formats,
        "nwb_error": nwb_error,
    }


def _fit_of(job: Job, sessions: sessionmaker[Session]) -> Job:
    """The succeeded fit the job computes the beliefs of (of the job's lab and dataset)."""
    fit_id = job.options.get("fit_id")
    with sessions() as session:
        fit = session.get(Job, fit_id) if fit_id else None
        if fit is not None:
            session.expunge(fit)
    if fit is None or fit.kind != "fit" or fit.lab_id != job.lab_id or fit.dataset_id != job.dataset_id:
        raise ValueError(f"no fit {fit_id!r} of this job's lab and dataset")
    if fit.status != "succeeded" or not fit.result:
        raise ValueError(f"fit {fit.id} is {fit.status}; its beliefs need its result")
    return fit
