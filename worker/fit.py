"""The fit job: dataset + registered ensemble + options → MCEM fit (+ bootstrap) → result. The row
is finished as succeeded with the result first (its report `pending`); then, in the same task, the
fit report (models/report/) is built and stored under `fits/<id>/report/`, and the result's
`report` entry says `ready` (its links) or `failed` (`error`, with a warning). A report that cannot
be built does not fail the fit. Why the same task, and what happens when the worker dies while it
builds the report: worker.lease.Followed and app.services.reports.

Progress (`FitProgress`): each phase with its own counter and cap, `{"phase", "step", "steps"}`."""

from __future__ import annotations

import json
import logging
import time
from typing import Any, Callable

import numpy as np
import torch
from sqlalchemy.orm import Session, sessionmaker

from app.core.ids import new_id
from app.db.orm import Dataset, Job
from app.ingest.canonical import load_canonical, subject_rows
from app.services import jobs as job_rows
from app.services import purge, reports
from app.services.registry import load_ensemble, version_of_fit
from app.storage import keys
from app.storage.store import Store
from models.agent.bundle import Ensemble
from models.data.trials import Trials, from_columns
from models.inference.result import json_safe
from worker.lease import Followed, HandOff, JobLease, LeaseLost, ReportLease, write_progress

log = logging.getLogger("irc.worker")
# The report's likelihood surface: the two gains on an 11 × 11 grid (few particles, ≤ 200 trials).
REPORT_SURFACE = ("gain_v", "gain_w")
REPORT_SURFACE_N = 11
BOOTSTRAP_KIND = "bootstrap-rep"  # a fit's bootstrap replicate (a child job of the fit)


def fit_options(options: dict[str, Any]) -> Any:
    """The job's stored options (app.schemas.fits.FitOptionsIn, resolved) as models.inference.FitOptions."""
    from models.inference import FitOptions

    return FitOptions(
        particles=options["particles"],
        estimator=options["estimator"],
        proposal=options["proposal"],
        optimizer=options.get("optimizer"),
        max_iterations=options["max_iterations"],
        fixed=dict(options["fixed"]),
        start=options.get("start"),
        starts=options["starts"],
        seed=options["seed"],
        uncertainty=options["uncertainty"],
        refine_iterations=options.get("refine_iterations", FitOptions.refine_iterations),
    ).resolved()


def run_fit(
    job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store
) -> dict[str, Any] | Followed | HandOff:
    """The fit; its result, followed by its report unless the options say `"report": false`.

    With `bootstrap` B, the fit hands off to B replicate jobs (kind `bootstrap-rep`, on any fit
    worker) once its estimates exist, and runs again as their join: the bootstrap's intervals from
    the replicates' refits, then the report. Every replicate has its own seed, so the answer does
    not depend on which worker ran which."""
    ensemble, trials = fit_inputs(job, sessions, store)
    options = fit_options(job.options)
    progress = FitProgress(options, lambda p: write_progress(sessions, lease, job.id, json_safe(p)))
    replicates = int(job.options.get("bootstrap", 0))
    with sessions() as session:
        rows = job_rows.children(session, job.id)
    if rows:  # the join of the bootstrap's replicates
        out = _joined_bootstrap(job, rows)
    else:
        out = _fit(job, ensemble, trials, options, lease, progress)
        if replicates:
            children = [
                job_rows.job_on_fit(
                    job,
                    id=new_id(),
                    kind=BOOTSTRAP_KIND,
                    options={"fit_id": job.id, "replicate": b},
                    max_attempts=job.max_attempts,
                )
                for b in range(replicates)
            ]
            return HandOff(out, children)
    if not job.options.get("report", True):
        out["report"] = None  # not asked for; the surface endpoint still computes on demand
        store.put(keys.fit_result_key(job.id), json.dumps(out, indent=1).encode())
        return out
    out["report"] = {"state": "pending"}
    store.put(keys.fit_result_key(job.id), json.dumps(out, indent=1).encode())

    def after(lease_seconds: float, heartbeat_seconds: float) -> None:
        build_fit_report(
            job,
            ensemble,
            trials,
            out,
            options,
            sessions,
            store,
            lease.owner,
            progress,
            lease_seconds,
            heartbeat_seconds,
        )

    return Followed(out, after)


def _joined_bootstrap(job: Job, rows: list[Job]) -> dict[str, Any]:
    """The fit's result (kept on its row when it handed off) with its bootstrap from the replicates."""
    from models.inference.bootstrap import summarise_bootstrap

    refits = children_results(rows, "the fit's bootstrap replicates")
    if job.result is None:
        raise RuntimeError("the fit's estimates are not on its row")
    out = dict(job.result)
    wall = sum(float(r.get("wall_s") or 0.0) for r in refits)
    summary = summarise_bootstrap(out["estimates"], list(out["free"]), refits, wall, len({r.lease_owner for r in rows}))
    out["bootstrap"] = json_safe(summary)
    return out


def run_bootstrap_replicate(job: Job, lease: JobLease, sessions: sessionmaker[Session], store: Store) -> dict[str, Any]:
    """Replicate b of a fit's bootstrap: simulated at its θ̂ and motor noise with its trials' starts,
    refitted from θ̂ (models.inference.bootstrap.bootstrap_replicate)."""
    from models.inference.bootstrap import bootstrap_replicate

    fit = fit_of_job(job, sessions, "bootstrap replicate")
    assert fit.result is not None
    ensemble, trials = fit_inputs(fit, sessions, store)
    options = fit_options(fit.options)
    t0 = time.monotonic()
    progress = child_progress(job, options, sessions, lease)  # rolled up into the fit's row
    refit = bootstrap_replicate(
        ensemble,
        trials,
        fit.result,
        int(job.options["replicate"]),
        options,
        progress=progress.iteration,
        should_cancel=lease.should_stop,
    )
    return json_safe({**refit, "replicate": int(job.options["replicate"]), "wall_s": round(time.monotonic() - t0, 2)})


def build_fit_report(
    job: Job,
    ensemble: Ensemble,
    trials: Trials,
    out: dict[str, Any],
    options: Any,
    sessions: sessionmaker[Session],
    store: Store,
    owner: str,
    progress: FitProgress,
    lease_seconds: float,
    heartbeat_seconds: float,
) -> str:
    """Build and store the report of the succeeded fit whose row this worker still holds (see
    app.services.reports), and record it: `ready` or `failed`. Returns the state written, or
    "lost" when the lease was gone (the reaper had failed the report: nothing more is written)."""
    result = dict(out)
    with ReportLease(sessions, job.id, owner, heartbeat_seconds, lease_seconds) as report_lease:

        def on_section(name: str) -> None:
            report_lease.should_stop()  # LeaseLost once the reaper has failed the report
            with sessions() as session:
                if not reports.write_report_progress(session, job.id, owner, json_safe(progress.report(name))):
                    raise LeaseLost(job.id)

        try:
            result["report"] = {
                "state": "ready",
                **store_report(job, ensemble, trials, out, store, options, on_section),
            }
        except LeaseLost:
            log.warning("job %s: the report's lease was lost; its report is not recorded", job.id)
            store.delete_prefix(keys.report_prefix(job.id))
            _discard_if_purged(job, sessions, store)
            return "lost"
        except Exception as e:  # the fit stands without its report
            log.exception("job %s: the fit report failed", job.id)
            store.delete_prefix(keys.report_prefix(job.id))
            why = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
            result["warnings"] = [*out.get("warnings", []), f"the fit report could not be built ({why})"]
            result["report"] = {"state": "failed", "error": why}
    store.put(keys.fit_result_key(job.id), json.dumps(result, indent=1).encode())
    with sessions() as session:
        if not reports.finish_report(session, job.id, owner, result):
            log.warning("job %s: the report's lease had moved on; its state is not recorded", job.id)
            purge.discard_if_purged(session, store, job.id)  # purged meanwhile: what it wrote goes too
            return "lost"
    return str(result["report"]["state"])


def _discard_if_purged(job: Job, sessions: sessionmaker[Session], store: Store) -> None:
    """The fit's folder removed if its row was purged while this worker still wrote into it."""
    with sessions() as session:
        if purge.discard_if_purged(session, store, job.id):
            log.warning("job %s: the fit was purged while its report was built; its files are removed", job.id)


class FitProgress:
    """The fit's progress as its row shows it: the phase (`em`, `sensory check`, `scoring`,
    `intervals`, `goodness of fit`, `report`; a bootstrap's replicates are child jobs, rolled up
    as `bootstrap`), its `step` and its cap `steps`, so that step ≤ steps always holds, with the
    phase's numbers (log-likelihood, θ, σ_a, …). An EM run's
    steps are its iterations (the multi-start's short runs: `start_iterations` each; the main run
    and a sensory hypothesis's continued run: `max_iterations`; the sensory check's short runs:
    `sensory_check_iterations`); scoring's steps count on over its approach, up to
    `scoring_iterations`; the intervals' are the refinement's steps (up to `refine_iterations`);
    the report's its sections. `iteration` (the fit's trace entries so far, across every phase),
    `max_iterations`, `scoring_iterations`, `refine_iterations` and `stage` stay for older clients."""

    def __init__(self, options: Any, write: Callable[[dict[str, Any]], None]):
        self.options, self._write = options, write
        self.last: dict[str, Any] = {}
        self._run: tuple[Any, ...] | None = None  # the EM run the last entry came from
        self._run_steps = 0
        self._sections = 0

    def write(self, progress: dict[str, Any]) -> None:
        self._write(progress)
        self.last = dict(progress)

    def _caps(self) -> dict[str, Any]:
        o = self.options
        return {
            "max_iterations": o.max_iterations,
            "refine_iterations": o.refine_iterations,
            "scoring_iterations": o.tuning.scoring_iterations,
            "starts": o.starts,
        }

    def phase_of(self, e: dict[str, Any]) -> tuple[str, int, int]:
        """(phase, step, steps) of a trace entry of models.inference.fit."""
        o, phase = self.options, e["phase"]
        if phase == "scoring":
            return "scoring", int(e["step"]), o.tuning.scoring_iterations
        if phase == "refine":
            return "intervals", int(e["step"]), o.refine_iterations
        # EM's runs (and the sensory check's) come one after the other: count each run's entries.
        run = (phase, e.get("start"), e.get("hypothesis"), e.get("continued"))
        self._run_steps = self._run_steps + 1 if run == self._run else 1
        self._run = run
        if phase == "em" and e.get("start") is not None:
            cap = o.tuning.start_iterations
        elif phase == "sensory check" and "hypothesis" in e and not e.get("continued"):
            cap = o.tuning.sensory_check_iterations
        else:  # EM's run, or a hypothesis's continued one (reported before it is marked continued)
            cap = o.max_iterations
        return phase, self._run_steps, cap

    def iteration(self, e: dict[str, Any]) -> None:
        phase, step, steps = self.phase_of(e)
        self.write(
            {
                "stage": "em",
                "phase": phase,
                "step": step,
                "steps": steps,
                "iteration": e["iteration"],
                "trials": e.get("trials"),
                "approach": bool(e.get("approach")),
                "start": e["start"],
                **self._caps(),
                "log_likelihood": e["log_likelihood"],
                "theta": e["theta"],
                "sigma_a": e["sigma_a"],
            }
        )

    def begin(self, e: dict[str, Any]) -> None:
        """A phase without trace entries begins (models.inference.fit's on_phase): the numbers so far."""
        kept = {
            k: v
            for k, v in self.last.items()
            if k in ("iteration", "log_likelihood", "theta", "sigma_a", "trials", "start")
        }
        self.write(
            {
                "stage": "em",
                **kept,
                "phase": e["phase"],
                "step": e["step"],
                "steps": e["steps"],
                "approach": False,
                **self._caps(),
            }
        )

    def report(self, section: str) -> dict[str, Any]:
        """The report's progress as it reaches `section` (written by the caller: the row is finished)."""
        self._sections += 1
        steps = max(len(reports.FIGURES), self._sections)  # its sections are its figures
        kept = {
            k: v for k, v in self.last.items() if k not in ("updated_at", "phase", "step", "steps", "stage", "section")
        }
        self.last = {
            **kept,
            "stage": "report",
            "phase": "report",
            "step": self._sections,
            "steps": steps,
            "section": section,
        }
        return self.last


def fit_of_job(job: Job, sessions: sessionmaker[Session], what: str) -> Job:
    """The fit a job about a fit is of (`options["fit_id"]`: a recovery check, a cross-validation,
    their children): it succeeded when the job was asked for, and a purge of the fit takes the
    job with it; `what` names the job in the error if the fit is gone all the same."""
    with sessions() as session:
        fit = session.get(Job, str(job.options["fit_id"]))
    if fit is None or fit.result is None:
        raise RuntimeError(f"the fit {job.options['fit_id']} of this {what} is gone")
    return fit


def child_progress(job: Job, options: Any, sessions: sessionmaker[Session], lease: JobLease) -> FitProgress:
    """A child job's fit progress (a replicate's, a fold's, a cell's), written on its row with its
    parent's brought up to date (rolled up) as it goes."""
    return FitProgress(
        options, lambda p: write_progress(sessions, lease, job.id, json_safe(p), parent_id=job.parent_id)
    )


def children_results(rows: list[Job], what: str) -> list[dict[str, Any]]:
    """The children's results in their order, for a join; RuntimeError naming `what` ("the
    recovery check's replicates") unless there are children and every one has its result."""
    if not rows or any(r.result is None for r in rows):
        raise RuntimeError(f"{what} are not all fitted")
    return [r.result for r in rows if r.result is not None]


def fit_inputs(
    job: Job,
    sessions: sessionmaker[Session],
    store: Store,
    select: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]] | None = None,
) -> tuple[Ensemble, Trials]:
    """The fit's ensemble (sha256-checked) and its trials (a per-subject fit: its subject's; with
    `select`, the rows it keeps of the dataset's canonical columns); the beliefs job
    (worker/beliefs.py) and a group fit's cells (worker/group.py) load theirs the same way."""
    with sessions() as session:
        dataset = session.get(Dataset, job.dataset_id)
        ens_row = version_of_fit(session, job)
    # A dataset is deleted softly, or purged only once no job of it holds a worker (app.services.purge).
    assert dataset is not None
    ensemble = load_ensemble(store, ens_row.location, job.ensemble_sha256)
    columns = load_canonical(store.get(keys.dataset_canonical_key(dataset.id)))
    if select is not None:
        return ensemble, from_columns(select(columns))
    return ensemble, from_columns(subject_rows(columns, job.options.get("subject")))


def _fit(
    job: Job, ensemble: Ensemble, trials: Trials, options: Any, lease: JobLease, progress: FitProgress
) -> dict[str, Any]:
    """The fit, reporting progress by phase; its result as the API serves it (its bootstrap, when
    asked for, runs as child jobs: run_fit)."""
    from models.inference import fit

    progress.write({"stage": "starting", "n_trials": trials.n})
    torch.manual_seed(options.seed)
    result = fit(
        ensemble, trials, options, progress=progress.iteration, should_cancel=lease.should_stop, on_phase=progress.begin
    )
    out: dict[str, Any] = result.to_json(
        n_trials=trials.n,
        units={c.name: c.unit for c in ensemble.spec.theta},
        subject=job.options.get("subject"),
        ensemble={"name": job.ensemble_name, "version": job.ensemble_version, "sha256": job.ensemble_sha256},
    )
    return out


def store_report(
    job: Job,
    ensemble: Ensemble,
    trials: Trials,
    result: dict[str, Any],
    store: Store,
    options: Any,
    on_section: Callable[[str], None],
) -> dict[str, Any]:
    """Build the report from the result dict and store its HTML, JSON and figures (and its surface in
    the surface endpoint's cache). Returns the result's `report` entry."""
    from models.report import build_report

    t0 = time.monotonic()
    names = ensemble.spec.theta_names
    surface = REPORT_SURFACE if all(n in names for n in REPORT_SURFACE) else None
    rep = build_report(
        ensemble,
        trials,
        result,
        seed=options.seed,
        surface=surface,
        surface_n=REPORT_SURFACE_N,
        proposal=options.proposal,
        progress=on_section,
    )
    base = f"/v1/fits/{job.id}"
    rep.title = f"Fit report: fit {job.id}, dataset {job.dataset_id}"
    for name, png in rep.figures.items():
        store.put(keys.report_key(job.id, f"{name}.png"), png)
    store.put(keys.report_key(job.id, "report.json"), json.dumps(rep.data, allow_nan=False).encode())
    store.put(keys.report_key(job.id, "report.html"), rep.html().encode())
    if surface is not None:
        x, y = surface
        store.put(
            keys.surface_key(job.id, x, y, REPORT_SURFACE_N, "json"),
            json.dumps(rep.data["surface"], allow_nan=False).encode(),
        )
        store.put(keys.surface_key(job.id, x, y, REPORT_SURFACE_N, "png"), rep.figures["surface"])
    return {
        "html": f"{base}/report",
        "json": f"{base}/report.json",
        "figures": {name: f"{base}/report/{name}.png" for name in rep.figures},
        "surface": f"{base}/surface",
        "timing_s": rep.data["meta"]["timing_s"],
        "wall_s": time.monotonic() - t0,
    }
