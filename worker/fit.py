"""The fit job: dataset + registered ensemble + options → MCEM fit (+ bootstrap) → result, then the
fit report (models/report.py) stored under `fits/<id>/report/`. A report that cannot be built does
not fail the fit: the result says why in `warnings` and `report.error`."""

from __future__ import annotations

import json
import logging
import time

import torch
from sqlalchemy import select

from app import jobs as job_rows
from app.ingest import load_canonical, subject_rows
from app.orm import Dataset, EnsembleVersion, Job
from app.registry import load_ensemble
from app.store import LocalStore
from models.inference.result import json_safe

log = logging.getLogger("irc.worker")
# The report's likelihood surface: the two gains on an 11 × 11 grid (few particles, ≤ 200 trials).
REPORT_SURFACE = ("gain_v", "gain_w")
REPORT_SURFACE_N = 11





def fit_options(options: dict):
    from models.inference import FitOptions
    return FitOptions(particles=options["particles"], estimator=options["estimator"], proposal=options["proposal"],
                      optimizer=options.get("optimizer"),
                      max_iterations=options["max_iterations"], fixed=dict(options["fixed"]),
                      start=options.get("start"), starts=options["starts"], seed=options["seed"],
                      uncertainty=options["uncertainty"],
                      refine_iterations=options.get("refine_iterations", FitOptions.refine_iterations)).resolved()


def run_fit(job: Job, lease, sessions, store: LocalStore) -> dict:
    from models.inference import FitCancelled, fit, parametric_bootstrap
    from models.data.trials import from_columns
    from worker.tasks import LeaseLost

    with sessions() as session:
        dataset = session.get(Dataset, job.dataset_id)
        ens_row = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == job.ensemble_name,
                                                               EnsembleVersion.version == job.ensemble_version))
    ensemble = load_ensemble(store, ens_row.location, job.ensemble_sha256)
    trials = from_columns(subject_rows(load_canonical(store.get(f"datasets/{dataset.id}/canonical.csv")),
                                       job.options.get("subject")))
    options = fit_options(job.options)

    last: dict = {}

    def report(progress: dict) -> None:
        with sessions() as session:
            if not job_rows.write_progress(session, job.id, lease.owner, json_safe(progress)):
                raise LeaseLost(job.id)
        last.clear()
        last.update(progress)

    def on_iteration(e: dict) -> None:
        report({"stage": "em", "phase": e["phase"], "iteration": e["iteration"],
                "max_iterations": options.max_iterations, "step": e.get("step"), "trials": e.get("trials"),
                "approach": bool(e.get("approach")),
                "refine_iterations": options.refine_iterations, "scoring_iterations": options.tuning.scoring_iterations,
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
    out = result.to_json(
        n_trials=trials.n, units={c.name: c.unit for c in ensemble.spec.theta}, subject=job.options.get("subject"),
        ensemble={"name": job.ensemble_name, "version": job.ensemble_version, "sha256": job.ensemble_sha256})

    def on_section(name: str) -> None:
        if lease.should_stop():
            raise FitCancelled("fit cancelled")
        report({**{k: v for k, v in last.items() if k != "updated_at"}, "stage": "report", "section": name})

    if not job.options.get("report", True):
        out["report"] = None  # not asked for; the surface endpoint still computes on demand
        store.put(f"fits/{job.id}/result.json", json.dumps(out, indent=1).encode())
        return out
    try:
        out["report"] = store_report(job, ensemble, trials, out, store, options, on_section)
    except (LeaseLost, FitCancelled):
        raise
    except Exception as e:  # the fit stands without its report
        log.exception("job %s: the fit report failed", job.id)
        store.delete_prefix(f"fits/{job.id}/report")
        why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        out["warnings"] = [*out.get("warnings", []), f"the fit report could not be built ({why})"]
        out["report"] = {"error": why}
    store.put(f"fits/{job.id}/result.json", json.dumps(out, indent=1).encode())
    return out


def store_report(job: Job, ensemble, trials, result: dict, store: LocalStore, options, on_section) -> dict:
    """Build the report from the result dict and store its HTML, JSON and figures (and its surface in
    the surface endpoint's cache). Returns the result's `report` entry."""
    from app.api.routes.reports import report_key, surface_key
    from models.report import build_report
    t0 = time.monotonic()
    names = ensemble.spec.theta_names
    surface = REPORT_SURFACE if all(n in names for n in REPORT_SURFACE) else None
    rep = build_report(ensemble, trials, result, seed=options.seed, surface=surface, surface_n=REPORT_SURFACE_N,
                       proposal=options.proposal, progress=on_section)
    base = f"/v1/fits/{job.id}"
    rep.title = f"Fit report: fit {job.id}, dataset {job.dataset_id}"
    for name, png in rep.figures.items():
        store.put(report_key(job.id, f"{name}.png"), png)
    store.put(report_key(job.id, "report.json"), json.dumps(rep.data, allow_nan=False).encode())
    store.put(report_key(job.id, "report.html"), rep.html().encode())
    if surface is not None:
        x, y = surface
        store.put(surface_key(job.id, x, y, REPORT_SURFACE_N, "json"),
                  json.dumps(rep.data["surface"], allow_nan=False).encode())
        store.put(surface_key(job.id, x, y, REPORT_SURFACE_N, "png"), rep.figures["surface"])
    return {"html": f"{base}/report", "json": f"{base}/report.json",
            "figures": {name: f"{base}/report/{name}.png" for name in rep.figures},
            "surface": f"{base}/surface", "timing_s": rep.data["meta"]["timing_s"],
            "wall_s": time.monotonic() - t0}
