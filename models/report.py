"""The fit report: what a lab looks at to judge a fit (docs/science/inverse.md), as PNG figures, one
self-contained HTML page and JSON holding every number plotted.

    build_report(ensemble, trials, result, seed=...)  ->  Report (.figures, .data, .html())

Sections (each a small data function and a small figure function; names in FIGURES):
  estimates        θ̂ with Laplace and bootstrap 90 % intervals against the prior box, per parameter
  convergence      marginal log-likelihood and every parameter per EM iteration (the result's trace)
  surface          particle-filter marginal log-likelihood over two parameters (others at θ̂) on a
                   grid over the prior box, with the EM path drawn on it (the paper's Figure 2B)
  examples         recorded path, the believed path with its uncertainty ellipses (the EKF under θ̂
                   along the posterior-mean observations), the actor's actions against the recorded
  ppc              posterior predictive check: trials simulated from θ̂ with the dataset's starts
                   against the data (stop position, duration, speed; ECDFs and KS statistics)
  identifiability  correlation matrix of the estimates and the weakly identified directions

Pure science and plotting: torch, numpy and matplotlib's object API (Agg canvas, no pyplot, so
nothing global is touched); nothing of app/ or worker/.
"""

from __future__ import annotations

import base64
import html as _html
import io
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np
import torch
from matplotlib.figure import Figure
from matplotlib.colors import BoundaryNorm
from matplotlib.patches import Circle, Ellipse, Rectangle

from models.task import belief as B
from models.agent.bundle import Ensemble
from models.task.features import belief_features
from models.inference import FitResult, simulate_like
from models.inference.particle_filter import particle_filter
from models.inference.policy import PolicyModel
from models.task.spec import TaskSpec
from models.data.trials import Trials

FIGURES = ("estimates", "convergence", "surface", "examples", "ppc", "identifiability")
SURFACE_PARTICLES = 8  # particles per trial and grid point: the surface's scale dwarfs the estimator's noise
SURFACE_MAX_TRIALS = 200  # a deterministic, evenly spaced subset beyond this
SURFACE_MAX_ROWS = 32_768  # trial × grid point × particle rows per particle-filter call (memory bound)
EXAMPLE_PARTICLES = 32
PPC_MIN_SIMULATED = 400  # simulate the dataset's starts this many times over, up to PPC_MAX_REPLICATES
PPC_MAX_REPLICATES = 10
DATA_COLOUR, MODEL_COLOUR, BOX_COLOUR = "#222222", "#1f6fb4", "#d9d9d9"


# -- the fit, from a FitResult or the worker's result dict ----------------------------------------
@dataclass(frozen=True)
class FitView:
    theta: dict[str, float]
    sigma_a: float
    log_likelihood: float | None
    log_likelihood_se: float | None
    free: list[str]
    fixed: dict[str, float]
    laplace: dict[str, tuple[float, float]]
    bootstrap: dict[str, tuple[float, float]] | None
    correlation: list[list[float]] | None
    warnings: list[str]
    trace: list[dict]
    proposal: str = "linearised"

    @classmethod
    def of(cls, result: FitResult | Mapping, proposal: str | None = None) -> "FitView":
        d = result.to_dict() if isinstance(result, FitResult) else dict(result)
        theta = d.get("estimates") or d["theta"]
        boot = (d.get("bootstrap") or {}).get("intervals")
        return cls(theta={k: float(v) for k, v in theta.items()}, sigma_a=float(d["sigma_a"]),
                   log_likelihood=d.get("log_likelihood"), log_likelihood_se=d.get("log_likelihood_se"),
                   free=list(d.get("free") or theta),
                   fixed=dict(d.get("fixed") or {}),
                   laplace={k: tuple(v) for k, v in (d.get("intervals_90") or d.get("intervals") or {}).items()},
                   bootstrap={k: tuple(v) for k, v in boot.items()} if boot else None,
                   correlation=d.get("correlation"), warnings=list(d.get("warnings") or []),
                   trace=list(d.get("trace") or []), proposal=proposal or "linearised")

    def theta_vector(self, spec: TaskSpec) -> torch.Tensor:
        return spec.theta_vector(self.theta)


@dataclass
class Report:
    figures: dict[str, bytes]  # name → PNG
    data: dict  # JSON-safe: every number plotted
    title: str = "Fit report"
    extra: dict = field(default_factory=dict)

    def html(self) -> str:
        return render_html(self)


# -- small helpers ----------------------------------------------------------------------------------
def json_safe(value):
    """Plain JSON: numpy/torch to Python, non-finite floats to None."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def png(fig: Figure) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, metadata={"Software": None})  # no URL inside the file
    return buf.getvalue()


def _scale(ax, spec: TaskSpec, name: str, axis: str = "x") -> None:
    """Log axis for a log-uniform component."""
    if spec.theta[spec.index(name)].log:
        (ax.set_xscale if axis == "x" else ax.set_yscale)("log")


def _grid(spec: TaskSpec, name: str, n: int) -> np.ndarray:
    c = spec.theta[spec.index(name)]
    if c.log:
        return np.geomspace(c.low, c.high, n)
    return np.linspace(c.low, c.high, n)


def ks_2samp(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Two-sample Kolmogorov–Smirnov statistic D and its asymptotic p-value (Stephens' correction)."""
    a, b = np.sort(np.asarray(a, float)), np.sort(np.asarray(b, float))
    if len(a) == 0 or len(b) == 0:
        return float("nan"), float("nan")
    both = np.concatenate([a, b])
    d = float(np.max(np.abs(np.searchsorted(a, both, "right") / len(a) - np.searchsorted(b, both, "right") / len(b))))
    ne = len(a) * len(b) / (len(a) + len(b))
    lam = (math.sqrt(ne) + 0.12 + 0.11 / math.sqrt(ne)) * d
    if lam < 0.2:
        return d, 1.0
    p = 2.0 * sum((-1) ** (k - 1) * math.exp(-2.0 * k * k * lam * lam) for k in range(1, 101))
    return d, float(min(1.0, max(0.0, p)))


def _summary(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    if len(x) == 0:
        return {"n": 0}
    return {"n": int(len(x)), "mean": float(x.mean()), "std": float(x.std()), "median": float(np.median(x)),
            "q10": float(np.quantile(x, 0.1)), "q90": float(np.quantile(x, 0.9))}


def _ecdf(ax, x, **kw) -> None:
    x = np.sort(np.asarray(x, float))
    ax.step(x, np.arange(1, len(x) + 1) / len(x), where="post", **kw)


# -- estimates --------------------------------------------------------------------------------------
def estimates_data(spec: TaskSpec, fit: FitView) -> dict:
    out = {}
    for c in spec.theta:
        out[c.name] = {"value": fit.theta[c.name], "unit": c.unit, "log": c.log, "prior": [c.low, c.high],
                       "fixed": c.name in fit.fixed, "laplace_90": fit.laplace.get(c.name),
                       "bootstrap_90": (fit.bootstrap or {}).get(c.name), "description": c.description}
    return {"parameters": out, "sigma_a": fit.sigma_a, "log_likelihood": fit.log_likelihood}


def estimates_figure(spec: TaskSpec, d: dict) -> bytes:
    names = list(d["parameters"])
    cols = 3
    rows = math.ceil(len(names) / cols)
    fig = Figure(figsize=(12, 2.3 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, name in zip(axes, names):
        p = d["parameters"][name]
        lo, hi = p["prior"]
        ax.axvspan(lo, hi, color=BOX_COLOUR, alpha=0.6, lw=0, label="prior box")
        for y, key, colour, label in ((1, "laplace_90", MODEL_COLOUR, "Laplace 90 %"),
                                      (0, "bootstrap_90", "#d95f02", "bootstrap 90 %")):
            if p[key] is not None:
                ax.plot(p[key], [y, y], color=colour, lw=4, solid_capstyle="butt", label=label)
            elif not p["fixed"]:
                ax.text(0.03, y, "not computed", transform=ax.get_yaxis_transform(), va="center", fontsize=8,
                        color="0.4")
        ax.plot([p["value"]] * 2, [-0.5, 1.5], color="k", lw=1.5, label="θ̂")
        ax.plot([p["value"]], [0.5], "kD", ms=5)
        if spec.theta[spec.index(name)].log:
            ax.set_xscale("log")
            ax.set_xlim(lo / 1.25, hi * 1.25)
        else:
            ax.set_xlim(lo - 0.06 * (hi - lo), hi + 0.06 * (hi - lo))
        ax.set_ylim(-0.7, 1.7)
        ax.set_yticks([0, 1], ["bootstrap", "Laplace"])
        ax.set_xlabel(p["unit"])
        ax.set_title(f"{name} = {p['value']:.3g}" + ("  (fixed)" if p["fixed"] else ""), fontsize=10)
    for ax in axes[len(names):]:
        ax.set_visible(False)
    seen: dict = {}
    for ax in axes[:len(names)]:  # one legend entry per kind, wherever it first appears
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen.keys()), loc="outside upper right", ncols=4, fontsize=9)
    fig.suptitle(f"Estimates θ̂ with 90 % intervals against the prior box   (σ_a = {d['sigma_a']:.3g})",
                 fontsize=12, x=0.01, ha="left")
    return png(fig)


# -- convergence ------------------------------------------------------------------------------------
def em_runs(trace: list[dict]) -> tuple[dict[str, list[dict]], str | None]:
    """Trace entries by run ("main", "start 0", …, "sensory check 1", …: the short runs from the
    other observation-noise hypotheses, and "sensory check k (continued)": the best one's EM run on
    EM's trials) and the start the main run continued (the one whose last marginal
    log-likelihood was highest, as models.inference.fit chooses)."""
    runs: dict[str, list[dict]] = {}
    for e in trace:
        key = (f"sensory check {e.get('hypothesis', 0) + 1}{' (continued)' if e.get('continued') else ''}"
               if e.get("phase") == "sensory check" else
               "main" if e.get("start") is None else f"start {e['start']}")
        runs.setdefault(key, []).append(e)
    starts = [k for k in runs if k.startswith("start ")]
    chosen = max(starts, key=lambda k: runs[k][-1]["log_likelihood"] or -math.inf) if starts else None
    return runs, chosen


def convergence_data(spec: TaskSpec, fit: FitView) -> dict:
    """Per run: iteration, step (a running count: the main run follows the multi-start phase), the
    marginal log-likelihood and the number of trials it is over, σ_a and θ at each E-step."""
    runs, chosen = em_runs(fit.trace)
    offset = max((len(v) for k, v in runs.items() if k != "main"), default=0)
    out = {}
    for key, entries in runs.items():
        out[key] = {"iteration": [e["iteration"] for e in entries],
                    "step": [e["iteration"] + (0 if key.startswith("start ") else offset) for e in entries],
                    "log_likelihood": [e["log_likelihood"] for e in entries],
                    "trials": [e.get("trials") for e in entries],  # the trials each estimate is over
                    "sigma_a": [e.get("sigma_a") for e in entries],
                    "theta": {n: [e["theta"][n] for e in entries] for n in spec.theta_names}}
    return {"runs": out, "chosen_start": chosen, "final": {"theta": fit.theta, "sigma_a": fit.sigma_a}}


def convergence_figure(spec: TaskSpec, d: dict) -> bytes:
    from matplotlib.ticker import MaxNLocator
    panels = ["log_likelihood", *spec.theta_names, "sigma_a"]
    cols = 4
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(14, 2.4 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    # The basin search runs on subsets of the trials, scoring and the refinement on all of them:
    # per trial, the phases' log-likelihoods are on one scale (the totals jump between them).
    per_trial = all(n for r in d["runs"].values() for n in r.get("trials", [None]))
    for ax, panel in zip(axes, panels):
        for key, r in d["runs"].items():
            y = r[panel] if panel in ("log_likelihood", "sigma_a") else r["theta"][panel]
            if panel == "log_likelihood" and per_trial:
                y = [v / n if v is not None else None for v, n in zip(y, r["trials"])]
            y = [np.nan if v is None else v for v in y]
            if key == "main":
                ax.plot(r["step"], y, "-o", color=MODEL_COLOUR, ms=3, lw=1.6, label="EM run")
            elif key.endswith("(continued)"):
                ax.plot(r["step"], y, "-s", color="tab:red", ms=3, lw=1.2,
                        label="best other hypothesis, EM continued")
            elif key.startswith("sensory check"):
                ax.plot(r["step"], y, "-s", color="tab:orange", ms=3, lw=1.0,
                        label="other observation-noise hypotheses (short runs, starts' subset)")
            else:
                chosen = key == d["chosen_start"]
                ax.plot(r["step"], y, color="0.35" if chosen else "0.7", lw=1.2 if chosen else 0.8,
                        ls="-" if chosen else "--", label="continued start" if chosen else "other starts")
        if panel == "log_likelihood":
            ax.set_title("marginal log-likelihood" + (" per trial" if per_trial else ""), fontsize=10)
            ax.set_ylabel("ln p(a | s; θ) / trials" if per_trial else "ln p(a | s; θ)")
        elif panel == "sigma_a":
            ax.set_title("σ_a (motor noise)", fontsize=10)
            ax.set_ylabel("joystick units")
            ax.axhline(d["final"]["sigma_a"], color="k", lw=0.8, ls=":")
        else:
            c = spec.theta[spec.index(panel)]
            ax.set_title(panel, fontsize=10)
            ax.set_ylabel(c.unit)
            _scale(ax, spec, panel, "y")
            ax.set_ylim(c.low, c.high)  # the prior box is the panel
            ax.axhline(d["final"]["theta"][panel], color="k", lw=0.8, ls=":")
        ax.set_xlabel("EM iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    seen: dict = {}
    for h, lab in zip(*axes[0].get_legend_handles_labels()):
        seen.setdefault(lab, h)
    # below the panels: at the top, beside the title, the legend ran over it
    fig.legend(list(seen.values()), list(seen.keys()), loc="outside lower center", ncols=5, fontsize=9)
    fig.suptitle("EM convergence (each parameter's y range is its prior box; dotted: the final estimate)",
                 fontsize=12, x=0.01, ha="left")
    return png(fig)


# -- likelihood surface -----------------------------------------------------------------------------
def _surface_subset(trials: Trials, max_trials: int) -> tuple[Trials, list[int]]:
    if trials.n <= max_trials:
        return trials, list(range(trials.n))
    index = sorted(set(np.linspace(0, trials.n - 1, max_trials).round().astype(int).tolist()))
    return trials.subset(index), index


def marginal_grid(model: PolicyModel, trials: Trials, thetas: torch.Tensor, sigma_a: float, particles: int,
                  proposal: str, generator: torch.Generator) -> torch.Tensor:
    """Σ_n ln p(a_n | s_n; θ_g) for every θ_g of thetas (G, D): trials × grid points tiled as one batch
    (particle_filter takes per-trial θ of shape (N, D)), in chunks of at most SURFACE_MAX_ROWS rows,
    trials grouped by length so short trials do not run through long ones' padding."""
    G = thetas.shape[0]
    order = torch.argsort(trials.lengths, stable=True)
    per_chunk = max(1, SURFACE_MAX_ROWS // particles)  # trial × grid rows per call
    total = torch.zeros(G, dtype=torch.float64)
    n_groups = min(4, trials.n)
    sigma = torch.tensor(float(sigma_a), dtype=trials.states.dtype)
    for group in torch.tensor_split(order, n_groups):
        sub = trials.subset(group).trimmed()
        grid_chunk = max(1, per_chunk // sub.n)
        for g0 in range(0, G, grid_chunk):
            th = thetas[g0:g0 + grid_chunk].to(sub.states.dtype)
            k = th.shape[0]
            tiled = sub.subset(torch.arange(sub.n).repeat(k))  # grid-major: row g*n + i
            theta_rows = th.repeat_interleave(sub.n, dim=0)
            pf = particle_filter(model, tiled, theta_rows, sigma, particles, generator, proposal)
            total[g0:g0 + k] += pf.log_marginal.view(k, sub.n).sum(1).double()
    return total


def surface_data(ensemble: Ensemble, trials: Trials, fit: FitView, x: str, y: str, n: int, *, seed: int,
                 particles: int = SURFACE_PARTICLES, max_trials: int = SURFACE_MAX_TRIALS,
                 dt: float | None = None) -> dict:
    """The marginal log-likelihood on an n × n grid over the prior box of (x, y), the rest at θ̂.
    log_likelihood[i][j] is at (x_values[j], y_values[i])."""
    spec = ensemble.spec
    if x == y:
        raise ValueError("the surface needs two different parameters")
    ix, iy = spec.index(x), spec.index(y)
    t0 = time.monotonic()
    sub, index = _surface_subset(trials, max_trials)
    xs, ys = _grid(spec, x, n), _grid(spec, y, n)
    theta_hat = fit.theta_vector(spec).double()
    thetas = theta_hat.expand(n * n, -1).clone()
    gy, gx = np.meshgrid(ys, xs, indexing="ij")
    thetas[:, ix] = torch.from_numpy(gx.ravel())
    thetas[:, iy] = torch.from_numpy(gy.ravel())
    model = PolicyModel(spec, ensemble.actor, spec.world.dt if dt is None else dt)
    gen = torch.Generator().manual_seed(int(seed))
    ll = marginal_grid(model, sub, thetas, fit.sigma_a, particles, fit.proposal, gen).view(n, n).numpy()
    i, j = np.unravel_index(int(np.argmax(ll)), ll.shape)
    runs, chosen = em_runs(fit.trace)
    path = (runs[chosen] if chosen else []) + runs.get("main", [])
    others = {k: {"x": [e["theta"][x] for e in v], "y": [e["theta"][y] for e in v]}
              for k, v in runs.items() if k not in ("main", chosen)}
    subset_note = ("all trials" if len(index) == trials.n else
                   f"{len(index)} of {trials.n} trials, evenly spaced in dataset order (a deterministic subset)")
    return {"x": x, "y": y, "n": n, "x_unit": spec.theta[ix].unit, "y_unit": spec.theta[iy].unit,
            "x_log": spec.theta[ix].log, "y_log": spec.theta[iy].log,
            "x_values": xs, "y_values": ys, "log_likelihood": ll,
            "max": {"x": float(xs[j]), "y": float(ys[i]), "log_likelihood": float(ll[i, j])},
            "theta_hat": {x: fit.theta[x], y: fit.theta[y]}, "others_at": "θ̂", "sigma_a": fit.sigma_a,
            "em_path": {"x": [e["theta"][x] for e in path], "y": [e["theta"][y] for e in path]},
            "other_starts": others, "particles": particles, "proposal": fit.proposal, "seed": int(seed),
            "trials_used": len(index), "trials_total": trials.n, "subset": subset_note,
            "wall_s": time.monotonic() - t0}


def _delta_levels(span: float) -> list[float]:
    """Contour levels of Δ = ℓ − max ℓ: 1-2-5 steps down to the lowest value on the grid."""
    steps, k = [0.0], 0
    while steps[-1] < span:
        steps.append((1, 2, 5)[k % 3] * 10 ** (k // 3))
        k += 1
    return sorted(-s for s in steps) if len(steps) > 1 else [-1.0, 0.0]


def surface_figure(d: dict) -> bytes:
    ll = np.asarray(d["log_likelihood"], float)
    delta = ll - np.nanmax(ll)
    levels = _delta_levels(float(-np.nanmin(delta)) + 1e-9)
    fig = Figure(figsize=(7.2, 6), layout="constrained")
    ax = fig.subplots()
    X, Y = np.meshgrid(d["x_values"], d["y_values"])
    norm = BoundaryNorm(levels, 256)
    cs = ax.contourf(X, Y, delta, levels=levels, cmap="viridis", norm=norm)
    ax.contour(X, Y, delta, levels=levels, colors="k", linewidths=0.3, alpha=0.5)
    bar = fig.colorbar(cs, ax=ax, ticks=levels[::max(1, len(levels) // 8)])
    bar.set_label("Δ log-likelihood (vs the grid's maximum)")
    for p in d["other_starts"].values():
        ax.plot(p["x"], p["y"], "--", color="0.85", lw=1)
    if d["other_starts"]:
        ax.plot([], [], "--", color="0.85", lw=1, label="other starts")
    p = d["em_path"]
    if p["x"]:
        ax.plot(p["x"], p["y"], "-o", color="w", mec="k", ms=4, lw=1.5, label="EM path")
        ax.plot(p["x"][:1], p["y"][:1], "o", color="w", mec="k", ms=9, label="EM start")
    th = d["theta_hat"]
    ax.plot([th[d["x"]]], [th[d["y"]]], "*", color="#e7298a", mec="k", ms=16, label="θ̂")
    ax.plot([d["max"]["x"]], [d["max"]["y"]], "P", color="#ff7f00", mec="k", ms=10, label="grid maximum")
    xs, ys = d["x_values"], d["y_values"]
    ax.add_patch(Rectangle((xs[0], ys[0]), xs[-1] - xs[0], ys[-1] - ys[0], fill=False, lw=2, ec="k",
                           label="prior box"))
    if d["x_log"]:
        ax.set_xscale("log")
    if d["y_log"]:
        ax.set_yscale("log")
    pad = lambda v, log: ((v[0] / 1.05, v[-1] * 1.05) if log else  # noqa: E731
                          (v[0] - 0.03 * (v[-1] - v[0]), v[-1] + 0.03 * (v[-1] - v[0])))
    ax.set_xlim(*pad(xs, d["x_log"]))
    ax.set_ylim(*pad(ys, d["y_log"]))
    ax.set_xlabel(f"{d['x']} ({d['x_unit']})")
    ax.set_ylabel(f"{d['y']} ({d['y_unit']})")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    ax.set_title(f"Marginal log-likelihood over {d['x']} × {d['y']}\n(other parameters at θ̂; "
                 f"{d['trials_used']} trials, {d['particles']} particles, {d['n']}×{d['n']} grid)", fontsize=10)
    return png(fig)


def surface(ensemble: Ensemble, trials: Trials, result: FitResult | Mapping | FitView, x: str, y: str, n: int, *,
            seed: int, particles: int = SURFACE_PARTICLES, max_trials: int = SURFACE_MAX_TRIALS,
            proposal: str | None = None) -> tuple[dict, bytes]:
    """One surface on demand: (JSON-safe numbers, PNG)."""
    fit = result if isinstance(result, FitView) else FitView.of(result, proposal)
    d = surface_data(ensemble, trials, fit, x, y, n, seed=seed, particles=particles, max_trials=max_trials)
    return json_safe(d), surface_figure(d)


# -- example trials ---------------------------------------------------------------------------------
def pick_examples(trials: Trials, k: int) -> list[int]:
    """k trials spread over the range of durations (deterministic)."""
    order = torch.argsort(trials.lengths, stable=True).tolist()
    if k >= trials.n:
        return sorted(order)
    pos = np.linspace(0, trials.n - 1, k + 2)[1:-1].round().astype(int)
    return sorted({order[p] for p in pos})


@torch.no_grad()
def examples_data(ensemble: Ensemble, trials: Trials, fit: FitView, k: int, generator: torch.Generator,
                  dt: float | None = None) -> dict:
    """The EKF under θ̂ along the posterior-mean observations of the particle filter, and the actor's
    mean action at each belief, for k example trials."""
    spec = ensemble.spec
    dt = spec.world.dt if dt is None else dt
    index = pick_examples(trials, k)
    sub = trials.subset(index).trimmed()
    model = PolicyModel(spec, ensemble.actor, dt)
    theta = fit.theta_vector(spec).to(sub.states.dtype)
    pf = particle_filter(model, sub, theta, torch.tensor(fit.sigma_a), EXAMPLE_PARTICLES, generator, fit.proposal)
    obs = pf.obs.mean(1)  # (k, T+1, 2)
    theta_k = theta.expand(sub.n, -1)
    params = B.AgentParams.from_theta(spec, theta_k)
    belief = B.initial_belief(sub.states[:, 0], spec)
    means, covs, acts = [], [], []
    for t in range(sub.states.shape[1]):
        if t > 0:
            belief = B.update(B.predict(belief, sub.actions[:, t - 1], params, dt), obs[:, t], params)
        steps = torch.full((sub.n,), t)
        acts.append(ensemble.actor(belief_features(belief, steps, theta_k, spec)))
        means.append(belief.mean)
        covs.append(belief.cov)
    mean, cov, act = torch.stack(means, 1), torch.stack(covs, 1), torch.stack(acts, 1)
    out = []
    for r, i in enumerate(index):
        K = int(sub.mask[r].sum())
        out.append({
            "trial": sub.ids[r], "index": i, "t": (np.arange(K) * dt),
            "recorded": {"x": sub.states[r, :K, 0], "y": sub.states[r, :K, 1]},
            "believed": {"x": mean[r, :K, 0], "y": mean[r, :K, 1], "var_x": cov[r, :K, 0, 0],
                         "var_y": cov[r, :K, 1, 1], "cov_xy": cov[r, :K, 0, 1]},
            "actions": {"recorded_v": sub.actions[r, :K, 0], "recorded_w": sub.actions[r, :K, 1],
                        "predicted_v": act[r, :K, 0], "predicted_w": act[r, :K, 1]},
            "log_likelihood": pf.log_marginal[r]})
    return {"frame": "target at the origin (m)", "observations": f"posterior mean of {EXAMPLE_PARTICLES} "
            "particle-filter draws under θ̂", "ellipses": "1 σ of the believed position", "sigma_a": fit.sigma_a,
            "goal_radius": fit.theta.get("goal_radius"), "trials": json_safe(out)}


def _ellipse(x, y, vx, vy, cxy, **kw) -> Ellipse:
    evals, evecs = np.linalg.eigh(np.array([[vx, cxy], [cxy, vy]]))
    evals = np.clip(evals, 0, None)
    angle = math.degrees(math.atan2(evecs[1, 1], evecs[0, 1]))
    return Ellipse((x, y), 2 * math.sqrt(evals[1]), 2 * math.sqrt(evals[0]), angle=angle, **kw)


def examples_figure(d: dict) -> bytes:
    rows = d["trials"]
    fig = Figure(figsize=(14, 3.6 * max(1, len(rows)) + 0.4), layout="constrained")
    axes = fig.subplots(max(1, len(rows)), 3, squeeze=False, width_ratios=[1.1, 1, 1])
    s = d["sigma_a"]
    for (ax_p, ax_v, ax_w), e in zip(axes, rows):
        rec, bel, act = e["recorded"], e["believed"], e["actions"]
        if d.get("goal_radius"):
            ax_p.add_patch(Circle((0, 0), d["goal_radius"], fill=False, ls="--", ec="0.4", label="goal radius θ̂"))
        every = max(1, len(bel["x"]) // 8)
        for t in range(0, len(bel["x"]), every):
            ax_p.add_patch(_ellipse(bel["x"][t], bel["y"][t], bel["var_x"][t], bel["var_y"][t], bel["cov_xy"][t],
                                    fc=MODEL_COLOUR, alpha=0.25, ec=MODEL_COLOUR, lw=0.8))
        ax_p.plot(rec["x"], rec["y"], "-", color=DATA_COLOUR, lw=2, label="recorded path")
        ax_p.plot(bel["x"], bel["y"], "--", color=MODEL_COLOUR, lw=1.5, label="believed path (1 σ ellipses)")
        ax_p.plot([rec["x"][0]], [rec["y"][0]], "o", color=DATA_COLOUR, label="start")
        ax_p.plot([0], [0], "*", color="#e7298a", ms=14, mec="k", label="target")
        ax_p.set_aspect("equal", adjustable="datalim")
        ax_p.set_xlabel("x relative to target (m)")
        ax_p.set_ylabel("y relative to target (m)")
        final_sd = math.sqrt(max(0.0, bel["var_x"][-1] + bel["var_y"][-1]))
        ax_p.set_title(f"trial {e['trial']}: path (believed position σ at the stop: {final_sd:.2g} m)",
                       fontsize=10)
        for ax, comp, name in ((ax_v, "v", "forward"), (ax_w, "w", "angular")):
            t, pred = np.asarray(e["t"]), np.asarray(act[f"predicted_{comp}"])
            ax.fill_between(t, pred - s, pred + s, color=MODEL_COLOUR, alpha=0.2, lw=0, label="actor ± σ_a")
            ax.plot(t, pred, "-", color=MODEL_COLOUR, lw=1.5, label="actor mean under θ̂")
            ax.plot(t, act[f"recorded_{comp}"], "o-", color=DATA_COLOUR, ms=3, lw=0.8, label="recorded")
            ax.set_ylim(-1.08, 1.08)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"a_{comp} (joystick, ±1)")
            ax.set_title(f"trial {e['trial']}: {name} action", fontsize=10)
    axes[0][0].legend(fontsize=7, loc="best")
    axes[0][1].legend(fontsize=7, loc="lower left")
    fig.suptitle("Example trials: recorded and believed paths, actions against the actor under θ̂", fontsize=12,
                 x=0.01, ha="left")
    return png(fig)


# -- posterior predictive check ---------------------------------------------------------------------
def trial_behaviour(trials: Trials, spec: TaskSpec, dt: float) -> dict[str, np.ndarray]:
    """Per trial: stop position (target-aligned: radial > 0 is past the target, lateral > 0 to the
    left of the start→target line), distance, duration (time of the last row), mean |v| while moving,
    and whether it ended with a stop action."""
    n = trials.n
    last = trials.lengths - 1
    rows = torch.arange(n)
    end = trials.states[rows, last, :2].double()
    start = trials.states[:, 0, :2].double()
    u = -start / start.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    moving = trials.mask.clone()
    moving[:, 0] = False
    speed = (trials.states[..., 3].abs() * moving).sum(1) / moving.sum(1).clamp_min(1)
    return {"radial": (end * u).sum(-1).numpy(), "lateral": (u[:, 0] * end[:, 1] - u[:, 1] * end[:, 0]).numpy(),
            "stop_distance": end.norm(dim=-1).numpy(), "duration": (last.double() * dt).numpy(),
            "speed": speed.double().numpy(),
            "stopped": (trials.actions[rows, last].norm(dim=-1) <= spec.stop_threshold).numpy()}


PPC_METRICS = {"stop_distance": "stop distance from target (m)", "radial": "radial stop error (m, + = past)",
               "duration": "trial duration (s)", "speed": "mean speed while moving (m/s)"}


def ppc_data(ensemble: Ensemble, trials: Trials, fit: FitView, generator: torch.Generator,
             dt: float | None = None) -> dict:
    spec = ensemble.spec
    dt = spec.world.dt if dt is None else dt
    reps = int(min(PPC_MAX_REPLICATES, max(1, math.ceil(PPC_MIN_SIMULATED / trials.n))))
    starts = trials.subset(torch.arange(trials.n).repeat(reps))
    sim = simulate_like(ensemble, starts, fit.theta_vector(spec).to(trials.states.dtype), fit.sigma_a, generator)
    data, model = trial_behaviour(trials, spec, dt), trial_behaviour(sim, spec, dt)
    metrics = {}
    for key, label in PPC_METRICS.items():
        D, p = ks_2samp(data[key], model[key])
        metrics[key] = {"label": label, "data": _summary(data[key]), "simulated": _summary(model[key]),
                        "ks_statistic": D, "ks_p_value": p}
    return {"replicates": reps, "simulated_trials": sim.n, "data_trials": trials.n, "metrics": metrics,
            "stopped_fraction": {"data": float(data["stopped"].mean()), "simulated": float(model["stopped"].mean())},
            "values": {"data": {k: v for k, v in data.items()}, "simulated": {k: v for k, v in model.items()}},
            "goal_radius": fit.theta.get("goal_radius"), "sigma_a": fit.sigma_a}


def ppc_figure(d: dict) -> bytes:
    fig = Figure(figsize=(16, 4.2), layout="constrained")
    ax_s, *axes = fig.subplots(1, 4)
    data, sim = d["values"]["data"], d["values"]["simulated"]
    ax_s.scatter(sim["lateral"], sim["radial"], s=6, color=MODEL_COLOUR, alpha=0.35,
                 label=f"simulated from θ̂ ({d['simulated_trials']})")
    ax_s.scatter(data["lateral"], data["radial"], s=12, color=DATA_COLOUR, label=f"data ({d['data_trials']})")
    if d.get("goal_radius"):
        ax_s.add_patch(Circle((0, 0), d["goal_radius"], fill=False, ls="--", ec="0.4", label="goal radius θ̂"))
    ax_s.plot([0], [0], "*", color="#e7298a", ms=12, mec="k")
    ax_s.set_aspect("equal", adjustable="datalim")
    ax_s.set_xlabel("lateral stop position (m, + = left)")
    ax_s.set_ylabel("radial stop position (m, + = past target)")
    ax_s.set_title("stop positions relative to the target", fontsize=10)
    ax_s.legend(fontsize=7, loc="best")
    for ax, key in zip(axes, ("stop_distance", "duration", "speed")):
        m = d["metrics"][key]
        _ecdf(ax, sim[key], color=MODEL_COLOUR, lw=1.8, label="simulated from θ̂")
        _ecdf(ax, data[key], color=DATA_COLOUR, lw=1.8, label="data")
        ax.set_xlabel(m["label"])
        ax.set_ylabel("cumulative fraction of trials")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{key.replace('_', ' ')}: KS D = {m['ks_statistic']:.2f}, p = {m['ks_p_value']:.2g}",
                     fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle("Posterior predictive check: trials simulated from θ̂ with the dataset's starts", fontsize=12,
                 x=0.01, ha="left")
    return png(fig)


# -- identifiability --------------------------------------------------------------------------------
def identifiability_data(fit: FitView) -> dict:
    return {"names": fit.free, "correlation": fit.correlation,
            "weak_directions": [w for w in fit.warnings if w.startswith("weakly identified")],
            "warnings": fit.warnings}


def identifiability_figure(d: dict) -> bytes:
    fig = Figure(figsize=(8.5, 8), layout="constrained")
    ax = fig.subplots()
    names, corr = d["names"], d["correlation"]
    if corr:
        c = np.asarray(corr, float)
        im = ax.imshow(c, cmap="RdBu_r", vmin=-1, vmax=1)
        for i in range(len(c)):
            for j in range(len(c)):
                ax.text(j, i, f"{c[i, j]:.2f}", ha="center", va="center", fontsize=8,
                        color="w" if abs(c[i, j]) > 0.6 else "k")
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=9)
        ax.set_yticks(range(len(names)), names, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8).set_label("correlation of the estimates (Laplace)")
    else:
        ax.text(0.5, 0.5, "no Laplace uncertainty in this fit\n(uncertainty was switched off)", ha="center",
                va="center", fontsize=12)
        ax.set_axis_off()
    weak = d["weak_directions"]
    text = "\n".join(_wrap(w, 95) for w in weak) if weak else "no weakly identified direction reported"
    ax.set_title("Identifiability: correlation matrix of the estimates", fontsize=12)
    fig.text(0.01, 0.005, text, fontsize=8, va="bottom", ha="left", family="monospace")
    fig.get_layout_engine().set(rect=(0, 0.03 + 0.025 * max(1, text.count("\n") + 1), 1, 0.97))
    return png(fig)


def _wrap(text: str, width: int) -> str:
    import textwrap
    return "\n".join(textwrap.wrap(text, width, subsequent_indent="    "))


# -- the whole report -------------------------------------------------------------------------------
def build_report(ensemble: Ensemble, trials: Trials, result: FitResult | Mapping, *, seed: int,
                 surface: tuple[str, str] | None = ("gain_v", "gain_w"), surface_n: int = 11, examples: int = 3,
                 particles: int = SURFACE_PARTICLES, max_surface_trials: int = SURFACE_MAX_TRIALS,
                 proposal: str | None = None, dt: float | None = None,
                 progress: Callable[[str], None] | None = None) -> Report:
    """Every section of the report for a fit of `trials`. `result`: a FitResult or the worker's
    result dict. `progress(section)` is called before each section (it may raise to stop)."""
    spec = ensemble.spec
    fit = FitView.of(result, proposal)
    gen = torch.Generator().manual_seed(int(seed))
    data: dict = {"meta": {"n_trials": trials.n, "seed": int(seed), "theta": fit.theta, "sigma_a": fit.sigma_a,
                           "log_likelihood": fit.log_likelihood, "log_likelihood_se": fit.log_likelihood_se,
                           "ensemble": ensemble.manifest.get("name"),
                           "ensemble_sha256": ensemble.manifest.get("weights_sha256"),
                           "figures": [], "timing_s": {}}}
    figures: dict[str, bytes] = {}

    def section(name: str, make_data: Callable[[], dict], make_figure: Callable[[dict], bytes]) -> None:
        if progress is not None:
            progress(name)
        t0 = time.monotonic()
        d = make_data()
        figures[name] = make_figure(d)
        data[name] = json_safe(d)
        data["meta"]["figures"].append(name)
        data["meta"]["timing_s"][name] = time.monotonic() - t0

    with torch.no_grad():
        section("estimates", lambda: estimates_data(spec, fit), lambda d: estimates_figure(spec, d))
        section("convergence", lambda: convergence_data(spec, fit), lambda d: convergence_figure(spec, d))
        if surface is not None:
            section("surface", lambda: surface_data(ensemble, trials, fit, surface[0], surface[1], surface_n,
                                                    seed=seed, particles=particles,
                                                    max_trials=max_surface_trials, dt=dt), surface_figure)
        section("examples", lambda: examples_data(ensemble, trials, fit, examples, gen, dt), examples_figure)
        section("ppc", lambda: ppc_data(ensemble, trials, fit, gen, dt), ppc_figure)
        section("identifiability", lambda: identifiability_data(fit), identifiability_figure)
    data["meta"]["timing_s"]["total"] = sum(data["meta"]["timing_s"].values())
    return Report(figures, data)


# -- HTML -------------------------------------------------------------------------------------------
CAPTIONS = {
    "estimates": "θ̂ with 90 % Laplace and parametric-bootstrap intervals; the grey band is the ensemble's prior "
                 "box (log axis for log-uniform components).",
    "convergence": "Marginal log-likelihood (particle estimate) and each parameter per EM iteration; grey lines "
                   "are the short multi-start runs.",
    "surface": "Particle-filter marginal log-likelihood on a grid over two parameters (the others at θ̂), with "
               "the EM path.",
    "examples": "Recorded path and the agent's believed path (EKF under θ̂ along the posterior-mean "
                "observations, 1 σ ellipses); the actor's actions under θ̂ against the recorded ones.",
    "ppc": "Trials simulated from θ̂ with the dataset's starts against the data; KS statistics compare the "
           "distributions.",
    "identifiability": "Correlation matrix of the estimates and the weakly identified directions of the "
                       "information matrix.",
}
_CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1200px;color:#222;padding:0 1em}
table{border-collapse:collapse;margin:.5em 0 1.5em}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}figure{margin:1.5em 0}
img{max-width:100%;border:1px solid #eee}figcaption{color:#555;font-size:.9em}.warn{color:#a33}"""


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        return f"{v:.4g}"
    return _html.escape(str(v))


def render_html(report: Report) -> str:
    d, esc = report.data, _html.escape
    meta = d["meta"]
    se = f" ± {_fmt(meta['log_likelihood_se'])}" if meta.get("log_likelihood_se") is not None else ""
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{esc(report.title)}</title>"
             f"<style>{_CSS}</style></head><body><h1>{esc(report.title)}</h1>",
             f"<p>{meta['n_trials']} trials · ensemble {esc(str(meta.get('ensemble')))} "
             f"({esc(str(meta.get('ensemble_sha256') or '')[:12])}) · ln p(a|s; θ̂) = {_fmt(meta['log_likelihood'])}"
             f"{se} · σ_a = {_fmt(meta['sigma_a'])} · seed {meta['seed']}</p>"]
    if "estimates" in d:
        parts.append("<h2>Estimates</h2><table><tr><th>parameter</th><th>unit</th><th>θ̂</th><th>Laplace 90 %</th>"
                     "<th>bootstrap 90 %</th><th>prior box</th></tr>")
        for name, p in d["estimates"]["parameters"].items():
            parts.append(f"<tr><td>{esc(name)}{' (fixed)' if p['fixed'] else ''}</td><td>{esc(p['unit'])}</td>"
                         f"<td>{_fmt(p['value'])}</td><td>{_fmt(p['laplace_90'])}</td>"
                         f"<td>{_fmt(p['bootstrap_90'])}</td><td>{_fmt(p['prior'])}"
                         f"{' log' if p['log'] else ''}</td></tr>")
        parts.append("</table>")
    warnings = d.get("identifiability", {}).get("warnings") or []
    if warnings:
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li class='warn'>{esc(w)}</li>" for w in warnings) + "</ul>")
    if "ppc" in d:
        parts.append("<h2>Posterior predictive check</h2><table><tr><th>quantity</th><th>data mean</th>"
                     "<th>simulated mean</th><th>data median</th><th>simulated median</th><th>KS D</th>"
                     "<th>KS p</th></tr>")
        for m in d["ppc"]["metrics"].values():
            parts.append(f"<tr><td>{esc(m['label'])}</td><td>{_fmt(m['data'].get('mean'))}</td>"
                         f"<td>{_fmt(m['simulated'].get('mean'))}</td><td>{_fmt(m['data'].get('median'))}</td>"
                         f"<td>{_fmt(m['simulated'].get('median'))}</td><td>{_fmt(m['ks_statistic'])}</td>"
                         f"<td>{_fmt(m['ks_p_value'])}</td></tr>")
        sf = d["ppc"]["stopped_fraction"]
        parts.append(f"</table><p>Trials ending in a stop: data {_fmt(sf['data'])}, simulated "
                     f"{_fmt(sf['simulated'])} ({d['ppc']['simulated_trials']} simulated trials).</p>")
    if "surface" in d:
        s = d["surface"]
        parts.append(f"<p>Surface: {esc(s['subset'])}; grid maximum at {esc(s['x'])} = {_fmt(s['max']['x'])}, "
                     f"{esc(s['y'])} = {_fmt(s['max']['y'])}.</p>")
    for name in FIGURES:
        if name in report.figures:
            b64 = base64.b64encode(report.figures[name]).decode("ascii")
            parts.append(f"<figure id='{name}'><h2>{esc(name.capitalize())}</h2>"
                         f"<img alt='{name}' src='data:image/png;base64,{b64}'>"
                         f"<figcaption>{esc(CAPTIONS[name])}</figcaption></figure>")
    parts.append("</body></html>")
    return "\n".join(parts)
