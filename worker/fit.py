"""The fit job: dataset + registered ensemble + options → MCEM fit (+ bootstrap) → result, then the
fit report (models/report/) stored under `fits/<id>/report/`. A report that cannot be built does
not fail the fit: the result says why in `warnings` and `report.error`."""

from __future__ import annotations

import json
import logging
import time
from typing import Any, Callable

import torch
from sqlalchemy.orm import Session, sessionmaker

from app.db.orm import Dataset, Job
from app.ingest.canonical import load_canonical, subject_rows
from app.services.registry import load_ensemble, version_of_fit
from app.storage import keys
from app.storage.store import LocalStore
from models.agent.bundle import Ensemble
from models.data.trials import Trials, from_columns
from models.inference.result import json_safe
from worker.lease import JobLease, LeaseLost, write_progress

log = logging.getLogger("irc.worker")
# The report's likelihood surface: the two gains on an 11 × 11 grid (few particles, ≤ 200 trials).
REPORT_SURFACE = ("gain_v", "gain_w")
REPORT_SURFACE_N = 11


def fit_options(options: dict[str, Any]) -> Any:
    """The job's stored options (app.schemas.fits.FitOptionsIn, resolved) as models.inference.FitOptions."""
    from models.inference import FitOptions
    return FitOptions(particles=options["particles"], estimator=options["estimator"], proposal=options["proposal"],
                      optimizer=options.get("optimizer"),
                      max_iterations=options["max_iterations"], fixed=dict(options["fixed"]),
                      start=options.get("start"), starts=options["starts"], seed=options["seed"],
                      uncertainty=options["uncertainty"],
                      refine_iterations=options.get("refine_iterations", FitOptions.refine_iterations)).resolved()


def run_fit(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: LocalStore) -> dict[str, Any]:
    from models.inference import FitCancelled

    ensemble, trials = _inputs(job, sessions, store)
    options = fit_options(job.options)
    last: dict[str, Any] = {}

    def report(progress: dict[str, Any]) -> None:
        write_progress(sessions, lease, job.id, json_safe(progress))
        last.clear()
        last.update(progress)

    out = _fit(job, ensemble, trials, options, lease, report)

    def on_section(name: str) -> None:
        if lease.should_stop():
            raise FitCancelled("fit cancelled")
        report({**{k: v for k, v in last.items() if k != "updated_at"}, "stage": "report", "section": name})

    if not job.options.get("report", True):
        out["report"] = None  # not asked for; the surface endpoint still computes on demand
    else:
        try:
            out["report"] = store_report(job, ensemble, trials, out, store, options, on_section)
        except (LeaseLost, FitCancelled):
            raise
        except Exception as e:  # the fit stands without its report
            log.exception("job %s: the fit report failed", job.id)
            store.delete_prefix(keys.report_prefix(job.id))
            why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            out["warnings"] = [*out.get("warnings", []), f"the fit report could not be built ({why})"]
            out["report"] = {"error": why}
    store.put(keys.fit_result_key(job.id), json.dumps(out, indent=1).encode())
    return out


def _inputs(job: Job, sessions: sessionmaker[Session], store: LocalStore) -> tuple[Ensemble, Trials]:
    """The fit's ensemble (sha256-checked) and its trials (a per-subject fit: its subject's)."""
    with sessions() as session:
        dataset = session.get(Dataset, job.dataset_id)
        ens_row = version_of_fit(session, job)
    assert dataset is not None  # a fit's dataset row stays (deleting it is soft)
    ensemble = load_ensemble(store, ens_row.location, job.ensemble_sha256)
    columns = load_canonical(store.get(keys.dataset_canonical_key(dataset.id)))
    return ensemble, from_columns(subject_rows(columns, job.options.get("subject")))


def _fit(job: Job, ensemble: Ensemble, trials: Trials, options: Any, lease: JobLease,
         report: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    """The fit (and its bootstrap), reporting progress by phase; its result as the API serves it."""
    from models.inference import fit, parametric_bootstrap

    def on_iteration(e: dict[str, Any]) -> None:
        report({"stage": "em", "phase": e["phase"], "iteration": e["iteration"],
                "max_iterations": options.max_iterations, "step": e.get("step"), "trials": e.get("trials"),
                "approach": bool(e.get("approach")),
                "refine_iterations": options.refine_iterations,
                "scoring_iterations": options.tuning.scoring_iterations,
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
    out: dict[str, Any] = result.to_json(
        n_trials=trials.n, units={c.name: c.unit for c in ensemble.spec.theta}, subject=job.options.get("subject"),
        ensemble={"name": job.ensemble_name, "version": job.ensemble_version, "sha256": job.ensemble_sha256})
    return out


def store_report(job: Job, ensemble: Ensemble, trials: Trials, result: dict[str, Any], store: LocalStore,
                 options: Any, on_section: Callable[[str], None]) -> dict[str, Any]:
    """Build the report from the result dict and store its HTML, JSON and figures (and its surface in
    the surface endpoint's cache). Returns the result's `report` entry."""
    from models.report import build_report
    t0 = time.monotonic()
    names = ensemble.spec.theta_names
    surface = REPORT_SURFACE if all(n in names for n in REPORT_SURFACE) else None
    rep = build_report(ensemble, trials, result, seed=options.seed, surface=surface, surface_n=REPORT_SURFACE_N,
                       proposal=options.proposal, progress=on_section)
    base = f"/v1/fits/{job.id}"
    rep.title = f"Fit report: fit {job.id}, dataset {job.dataset_id}"
    for name, png in rep.figures.items():
        store.put(keys.report_key(job.id, f"{name}.png"), png)
    store.put(keys.report_key(job.id, "report.json"), json.dumps(rep.data, allow_nan=False).encode())
    store.put(keys.report_key(job.id, "report.html"), rep.html().encode())
    if surface is not None:
        x, y = surface
        store.put(keys.surface_key(job.id, x, y, REPORT_SURFACE_N, "json"),
                  json.dumps(rep.data["surface"], allow_nan=False).encode())
        store.put(keys.surface_key(job.id, x, y, REPORT_SURFACE_N, "png"), rep.figures["surface"])
    return {"html": f"{base}/report", "json": f"{base}/report.json",
            "figures": {name: f"{base}/report/{name}.png" for name in rep.figures},
            "surface": f"{base}/surface", "timing_s": rep.data["meta"]["timing_s"],
            "wall_s": time.monotonic() - t0}
