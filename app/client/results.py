"""The client's typed results: plain dataclasses read from the server's JSON.

They are the client's own (not app.schemas'), so the client needs nothing of the server. Every
class keeps the keys it does not know in `extra`, and `raw` is the JSON as the server sent it: a
newer server's additions never break an older client, they are just not typed yet.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any, ClassVar, TypeVar

Number = float | None  # JSON has no NaN: the server sends null where the science core had NaN
Interval = tuple[Number, Number]

JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")
TERMINAL = frozenset({"succeeded", "failed", "cancelled"})

T = TypeVar("T", bound="Resource")


def _time(value: Any) -> datetime | None:
    if not isinstance(value, str):
        return None
    try:
        return datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        return None


def _intervals(value: Any) -> dict[str, Interval] | None:
    if not isinstance(value, dict):
        return None
    out: dict[str, Interval] = {}
    for name, pair in value.items():
        if isinstance(pair, (list, tuple)) and len(pair) == 2:
            out[name] = (pair[0], pair[1])
    return out


@dataclass
class Resource:
    """Fields by name from the JSON; `extra`: the keys this client does not know; `raw`: all of it."""

    extra: dict[str, Any] = field(default_factory=dict, repr=False, kw_only=True)
    raw: dict[str, Any] = field(default_factory=dict, repr=False, kw_only=True)

    # Keys whose JSON needs converting (name → function of the JSON value).
    _CONVERT: ClassVar[dict[str, Any]] = {}

    @classmethod
    def from_json(cls: type[T], data: dict[str, Any]) -> T:
        if not isinstance(data, dict):
            raise TypeError(f"{cls.__name__}: expected a JSON object, got {type(data).__name__}")
        names = {f.name for f in dataclasses.fields(cls) if f.name not in ("extra", "raw")}
        known: dict[str, Any] = {}
        for name in names:
            if name in data:
                convert = cls._CONVERT.get(name)
                known[name] = convert(data[name]) if convert else data[name]
        extra = {k: v for k, v in data.items() if k not in names}
        return cls(**known, extra=extra, raw=dict(data))


@dataclass
class Dataset(Resource):
    """An uploaded dataset. `created` is False when the server already had the same content (200)."""

    id: str = ""
    name: str | None = None
    filename: str | None = None
    content_hash: str | None = None
    n_trials: int | None = None
    n_steps: int | None = None
    dt: float | None = None
    world: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    created_at: datetime | None = None
    links: dict[str, str] = field(default_factory=dict)
    created: bool = field(default=True, kw_only=True)

    _CONVERT = {"created_at": _time}


@dataclass
class FitResult(Resource):
    """A succeeded fit's result (the server's FitResultOut). Every field may be missing (None): a
    list item leaves the bulky ones out, and an older worker's result lacks newer keys."""

    estimates: dict[str, Number] | None = None
    intervals_90: dict[str, Interval] | None = None
    std_errors: dict[str, Number] | None = None
    sigma_a: Number = None
    motor_noise: dict[str, Number] | None = None
    log_likelihood: Number = None
    log_likelihood_se: Number = None
    aic: Number = None
    bic: Number = None
    converged: bool | None = None
    warnings: list[str] = field(default_factory=list)
    between_network: dict[str, Any] | None = None
    goodness_of_fit: dict[str, Any] | None = None
    bootstrap: dict[str, Any] | None = None
    free: list[str] | None = None
    fixed: dict[str, Number] | None = None
    units: dict[str, str] | None = None
    n_trials: int | None = None
    n_parameters: int | None = None
    iterations: int | None = None
    subject: str | None = None
    dataset: str | None = None
    ensemble: dict[str, Any] | None = None
    monte_carlo_errors: dict[str, Number] | None = None
    off_maximum_errors: dict[str, Number] | None = None
    correlation: list[list[Number]] | None = None
    sensory_check: dict[str, Any] | None = None
    score_at_estimate: dict[str, Any] | None = None
    refinement: dict[str, Any] | None = None
    timing: dict[str, Number] | None = None
    trace: list[dict[str, Any]] | None = None
    per_trial_log_likelihood: list[Number] | None = None
    report: dict[str, Any] | None = None

    _CONVERT = {"intervals_90": _intervals, "warnings": lambda v: list(v or [])}

    @property
    def between_network_share(self) -> dict[str, float]:
        """Each free parameter's share of its variance that lies between the ensemble's networks
        (empty when the server did not compute it)."""
        share = (self.between_network or {}).get("share")
        return {k: v for k, v in share.items() if isinstance(v, (int, float))} if isinstance(share, dict) else {}

    @property
    def figures(self) -> dict[str, str]:
        """The report's figures: name → URL path (empty without a report)."""
        figures = (self.report or {}).get("figures")
        return dict(figures) if isinstance(figures, dict) else {}

    def table(self) -> str:
        """θ̂ as a readable table: estimate, 90 % interval, the bootstrap's 90 % interval and the
        between-network share where the server computed them, then σ_a, the log-likelihood and the
        warnings."""
        return format_result(self)


@dataclass
class Fit(Resource):
    """A fit job: status (queued, running, succeeded, failed, cancelled), progress, result, error."""

    id: str = ""
    status: str = "queued"
    dataset: str | None = None
    ensemble: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    progress: dict[str, Any] | None = None
    result: FitResult | None = None
    error: dict[str, Any] | None = None
    attempts: int = 0
    cancel_requested: bool = False
    created_at: datetime | None = None
    started_at: datetime | None = None
    finished_at: datetime | None = None
    links: dict[str, str] = field(default_factory=dict)
    # The report's state once the fit has succeeded: pending, ready, failed (report_error), skipped.
    report: str | None = None
    report_error: str | None = None

    _CONVERT = {
        "result": lambda v: FitResult.from_json(v) if isinstance(v, dict) else None,
        "created_at": _time,
        "started_at": _time,
        "finished_at": _time,
    }

    @property
    def done(self) -> bool:
        return self.status in TERMINAL

    @property
    def succeeded(self) -> bool:
        return self.status == "succeeded"

    def describe_progress(self) -> str:
        """Where the fit is, in a few words: "em: step 3 of 10", "scoring: step 2 of 20",
        "bootstrap: step 2 of 20", "report: ppc (step 6 of 7)"."""
        return describe_progress(self.status, self.progress, self.options)


@dataclass
class FitGroup(Resource):
    """The answer to a per-subject fit: one queued fit per subject, sharing a group id."""

    group: str = ""
    dataset: str | None = None
    subjects: list[str] = field(default_factory=list)
    fits: list[Fit] = field(default_factory=list)
    links: dict[str, str] = field(default_factory=dict)

    _CONVERT = {"fits": lambda v: [Fit.from_json(f) for f in v or []]}


@dataclass
class SideBySide(Resource):
    """Fits side by side (GET /v1/fits/compare): a row per fit (θ̂, intervals, σ_a, log-likelihood),
    and the same numbers by parameter."""

    group: str | None = None
    parameters: list[str] = field(default_factory=list)
    units: dict[str, str] = field(default_factory=dict)
    rows: list[dict[str, Any]] = field(default_factory=list)
    by_parameter: dict[str, list[dict[str, Any]]] = field(default_factory=dict)


@dataclass
class Comparison(Resource):
    """Which of two fits of one dataset explains it better (POST /v1/comparisons): the
    likelihood-ratio test for nested fits, Vuong's test otherwise; `test` holds the statistic, the
    p-value and whether the Monte Carlo error decides the verdict."""

    id: str | None = None
    fits: list[str] = field(default_factory=list)
    better: str | None = None
    nested: bool | None = None
    smaller: str | None = None
    test: dict[str, Any] = field(default_factory=dict)
    log_likelihood_difference: Number = None
    monte_carlo_se: Number = None
    aic_difference: Number = None
    bic_difference: Number = None
    # the models compared on held-out trials, where both fits were cross-validated on the same folds
    cross_validated: dict[str, Any] | None = None
    links: dict[str, str] = field(default_factory=dict)

    @property
    def decided_by_monte_carlo_error(self) -> bool | None:
        value = self.test.get("decided_by_monte_carlo_error")
        return value if isinstance(value, bool) else None


@dataclass
class Recovery(Resource):
    """A recovery check of a fit ("can this design identify θ?", POST /v1/fits/{id}/recovery): its
    replicates' progress and, once every replicate is fitted, per parameter the bias, spread and
    coverage of the 90 % intervals (`per_parameter`) and each replicate's fit (`fits`)."""

    id: str = ""
    status: str = "queued"
    fit: str = ""
    progress: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    links: dict[str, str] = field(default_factory=dict)

    @property
    def per_parameter(self) -> dict[str, dict[str, Any]]:
        return dict((self.result or {}).get("per_parameter") or {})

    def table(self) -> str:
        """Per parameter: truth (θ̂), bias, spread and intervals held, as aligned text."""
        rows = [f"{'parameter':<16}{'θ̂':>10}{'bias':>11}{'spread':>10}  held"]
        for name, p in self.per_parameter.items():
            held = f"{p.get('held')}/{p.get('intervals')}"
            rows.append(f"{name:<16}{_g(p.get('truth')):>10}{_g(p.get('bias')):>11}{_g(p.get('spread')):>10}  {held}")
        return "\n".join(rows)


@dataclass
class CrossValidation(Resource):
    """A k-fold cross-validation of a fit's model (POST /v1/fits/{id}/cross-validation): its folds'
    progress and, once every fold is fitted, the held-out log-likelihood of each trial and its sum
    (`log_likelihood`, with `monte_carlo_se`). Two fits cross-validated with the same folds and seed
    are compared on held-out trials by `Client.compare` (`Comparison.cross_validated`)."""

    id: str = ""
    status: str = "queued"
    fit: str = ""
    progress: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    links: dict[str, str] = field(default_factory=dict)

    @property
    def log_likelihood(self) -> Number:
        return (self.result or {}).get("log_likelihood")

    @property
    def monte_carlo_se(self) -> Number:
        return (self.result or {}).get("monte_carlo_se")

    def table(self) -> str:
        """Per fold: its held-out trials, their log-likelihood and whether its fit converged."""
        rows = [f"{'fold':<6}{'trials':>6}  {'held-out ℓ (± MC se)':>22}  converged"]
        for f in (self.result or {}).get("per_fold") or []:
            ll = f"{_g(f.get('log_likelihood'))} ± {_g(f.get('monte_carlo_se'), 2)}"
            converged = "yes" if f.get("converged") else "no"
            rows.append(f"{f.get('fold')!s:<6}{f.get('trials')!s:>6}  {ll:>22}  {converged}")
        return "\n".join(rows)


@dataclass
class GroupFit(Resource):
    """A group fit of a dataset's subjects (POST /v1/group-fits): its cells' progress and, once every
    cell is fitted, the population (`population`: per component its median, 90 % interval and, for
    a random one, the spread between subjects), the condition shifts (`effects`) and each subject's
    shrunk estimate beside its own fit (`subjects`)."""

    id: str = ""
    status: str = "queued"
    dataset: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    progress: dict[str, Any] | None = None
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    links: dict[str, str] = field(default_factory=dict)

    @property
    def population(self) -> dict[str, dict[str, Any]]:
        return dict((self.result or {}).get("population") or {})

    @property
    def subjects(self) -> list[dict[str, Any]]:
        return list((self.result or {}).get("subjects") or [])

    def table(self) -> str:
        """Per estimated component: the population's median, its 90 % interval and the spread."""
        rows = [f"{'parameter':<16}{'median':>10}{'90 % interval':>24}{'spread':>10}"]
        for name, p in self.population.items():
            low, high = (list(p.get("interval_90") or []) + [None, None])[:2]
            interval = f"[{_g(low)}, {_g(high)}]"
            rows.append(f"{name:<16}{_g(p.get('mean')):>10}{interval:>24}{_g(p.get('spread')):>10}")
        return "\n".join(rows)


# -- how results read as text ---------------------------------------------------------------------


def _g(value: Any, digits: int = 4) -> str:
    return "—" if not isinstance(value, (int, float)) else f"{value:.{digits}g}"


def format_result(result: FitResult) -> str:
    estimates = result.estimates or {}
    intervals = result.intervals_90 or {}
    fixed = result.fixed or {}
    units = result.units or {}
    share = result.between_network_share
    boot = (result.bootstrap or {}).get("intervals") or {}
    rows = [
        ("parameter", "estimate", "90 % interval", "unit")
        + (("bootstrap 90 %",) if boot else ())
        + (("between networks",) if share else ())
    ]
    span = lambda ci: f"[{_g(ci[0])}, {_g(ci[1])}]" if isinstance(ci, (list, tuple)) and len(ci) == 2 else ""
    for name, value in estimates.items():
        interval = span(intervals.get(name)) or ("(fixed)" if name in fixed else "")
        row: tuple[str, ...] = (name, _g(value), interval, units.get(name, ""))
        if boot:
            row += (span(boot.get(name)),)
        if share:
            row += (f"{share[name]:.0%}" if name in share else "",)
        rows.append(row)
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = [
        "  ".join(c.ljust(w) if i != 1 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()
        for r in rows
    ]
    if result.motor_noise:
        noise = ", ".join(f"{k} {_g(v, 3)}" for k, v in result.motor_noise.items())
        lines.append(f"motor noise σ_a {_g(result.sigma_a)} ({noise})")
    elif result.sigma_a is not None:
        lines.append(f"motor noise σ_a {_g(result.sigma_a)}")
    if result.log_likelihood is not None:
        se = f" ± {result.log_likelihood_se:.1f} (Monte Carlo)" if result.log_likelihood_se is not None else ""
        tail = []
        if result.aic is not None:
            tail.append(f"AIC {result.aic:.1f}")
        if result.bic is not None:
            tail.append(f"BIC {result.bic:.1f}")
        if result.n_trials is not None:
            tail.append(f"{result.n_trials} trials")
        if result.converged is not None:
            tail.append("converged" if result.converged else "NOT converged")
        lines.append(f"log-likelihood {result.log_likelihood:.2f}{se}" + (", " + ", ".join(tail) if tail else ""))
    lines.extend(f"warning: {w}" for w in result.warnings)
    return "\n".join(lines)


def _steps(p: dict[str, Any]) -> bool:
    """Whether the progress has its phase's step and cap (`step` of `steps`)."""
    return all(isinstance(p.get(k), int) and not isinstance(p.get(k), bool) for k in ("step", "steps"))


def describe_progress(status: str, progress: dict[str, Any] | None, options: dict[str, Any] | None = None) -> str:
    p = progress or {}
    stage = p.get("stage")
    if status == "queued":
        return "queued"
    if status in TERMINAL:
        return status
    if stage == "starting":
        n = p.get("n_trials")
        return f"starting on {n} trials" if n is not None else "starting"
    if stage == "bootstrap":
        return f"bootstrap {p.get('replicate', '?')}/{p.get('of', '?')}"
    if stage == "report":
        return f"report: {p.get('section', '…')}" + (f" (step {p['step']} of {p['steps']})" if _steps(p) else "")
    if _steps(p):  # each phase with its own counter and cap (worker/fit.py FitProgress)
        phase = str(p.get("phase") or stage)
        start, starts = p.get("start"), p.get("starts")
        where = f"{phase} (start {start + 1}/{starts})" if isinstance(start, int) and starts else phase
        text = f"{where}: step {p['step']} of {p['steps']}"
        ll = p.get("log_likelihood")
        if isinstance(ll, (int, float)):
            text += f", log-likelihood {ll:.1f}"
        return text
    if stage == "em" or "iteration" in p:  # a server from before the phases had their own counters
        phase = p.get("phase") or "em"
        start, starts = p.get("start"), p.get("starts")
        where = f"start {start + 1}/{starts}" if isinstance(start, int) and starts else phase
        iteration = p.get("iteration", "?")
        text = f"{where} iteration {iteration}"
        cap = p.get("max_iterations") if phase == "em" and start is None else None
        if isinstance(cap, int) and isinstance(iteration, int) and iteration <= cap:
            text += f"/{cap}"  # (after the sensory check EM's iterations count on past the cap)
        ll = p.get("log_likelihood")
        if isinstance(ll, (int, float)):
            text += f", log-likelihood {ll:.1f}"
        return text
    return "running" if not stage else str(stage)
