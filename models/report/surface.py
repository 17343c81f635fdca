"""The likelihood surface: the particle-filter marginal log-likelihood over two parameters (the
others at θ̂) on a grid over the prior box, with the EM path drawn on it (the paper's Figure 2B)."""

from __future__ import annotations

import time
from typing import Mapping

import numpy as np
import torch
from matplotlib.colors import BoundaryNorm
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference import FitResult
from models.inference.particle_filter import particle_filter
from models.inference.policy import PolicyModel
from models.report.common import (
    SURFACE_MAX_ROWS,
    SURFACE_MAX_TRIALS,
    SURFACE_PARTICLES,
    FitView,
    grid,
    json_safe,
    png,
)
from models.report.parameters import em_runs


def _surface_subset(trials: Trials, max_trials: int) -> tuple[Trials, list[int]]:
    if trials.n <= max_trials:
        return trials, list(range(trials.n))
    index = sorted(set(np.linspace(0, trials.n - 1, max_trials).round().astype(int).tolist()))
    return trials.subset(index), index


def marginal_grid(
    model: PolicyModel,
    trials: Trials,
    thetas: torch.Tensor,
    sigma_a: float,
    particles: int,
    proposal: str,
    generator: torch.Generator,
) -> torch.Tensor:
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
            th = thetas[g0 : g0 + grid_chunk].to(sub.states.dtype)
            k = th.shape[0]
            tiled = sub.subset(torch.arange(sub.n).repeat(k))  # grid-major: row g*n + i
            theta_rows = th.repeat_interleave(sub.n, dim=0)
            pf = particle_filter(model, tiled, theta_rows, sigma, particles, generator, proposal)
            total[g0 : g0 + k] += pf.log_marginal.view(k, sub.n).sum(1).double()
    return total


def surface_data(
    ensemble: Ensemble,
    trials: Trials,
    fit: FitView,
    x: str,
    y: str,
    n: int,
    *,
    seed: int,
    particles: int = SURFACE_PARTICLES,
    max_trials: int = SURFACE_MAX_TRIALS,
    dt: float | None = None,
) -> dict:
    """The marginal log-likelihood on an n × n grid over the prior box of (x, y), the rest at θ̂.
    log_likelihood[i][j] is at (x_values[j], y_values[i])."""
    spec = ensemble.spec
    if x == y:
        raise ValueError("the surface needs two different parameters")
    ix, iy = spec.index(x), spec.index(y)
    t0 = time.monotonic()
    sub, index = _surface_subset(trials, max_trials)
    xs, ys = grid(spec, x, n), grid(spec, y, n)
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
    others = {
        k: {"x": [e["theta"][x] for e in v], "y": [e["theta"][y] for e in v]}
        for k, v in runs.items()
        if k not in ("main", chosen)
    }
    subset_note = (
        "all trials"
        if len(index) == trials.n
        else f"{len(index)} of {trials.n} trials, evenly spaced in dataset order (a deterministic subset)"
    )
    return {
        "x": x,
        "y": y,
        "n": n,
        "x_unit": spec.theta[ix].unit,
        "y_unit": spec.theta[iy].unit,
        "x_log": spec.theta[ix].log,
        "y_log": spec.theta[iy].log,
        "x_values": xs,
        "y_values": ys,
        "log_likelihood": ll,
        "max": {"x": float(xs[j]), "y": float(ys[i]), "log_likelihood": float(ll[i, j])},
        "theta_hat": {x: fit.theta[x], y: fit.theta[y]},
        "others_at": "θ̂",
        "sigma_a": fit.sigma_a,
        "em_path": {"x": [e["theta"][x] for e in path], "y": [e["theta"][y] for e in path]},
        "other_starts": others,
        "particles": particles,
        "proposal": fit.proposal,
        "seed": int(seed),
        "trials_used": len(index),
        "trials_total": trials.n,
        "subset": subset_note,
        "wall_s": time.monotonic() - t0,
    }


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
    bar = fig.colorbar(cs, ax=ax, ticks=levels[:: max(1, len(levels) // 8)])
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
    ax.add_patch(Rectangle((xs[0], ys[0]), xs[-1] - xs[0], ys[-1] - ys[0], fill=False, lw=2, ec="k", label="prior box"))
    if d["x_log"]:
        ax.set_xscale("log")
    if d["y_log"]:
        ax.set_yscale("log")
    pad = lambda v, log: (
        (v[0] / 1.05, v[-1] * 1.05)
        if log
        # noqa: E731
        else (v[0] - 0.03 * (v[-1] - v[0]), v[-1] + 0.03 * (v[-1] - v[0]))
    )
    ax.set_xlim(*pad(xs, d["x_log"]))
    ax.set_ylim(*pad(ys, d["y_log"]))
    ax.set_xlabel(f"{d['x']} ({d['x_unit']})")
    ax.set_ylabel(f"{d['y']} ({d['y_unit']})")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.85)
    ax.set_title(
        f"Marginal log-likelihood over {d['x']} × {d['y']}\n(other parameters at θ̂; "
        f"{d['trials_used']} trials, {d['particles']} particles, {d['n']}×{d['n']} grid)",
        fontsize=10,
    )
    return png(fig)


def surface(
    ensemble: Ensemble,
    trials: Trials,
    result: FitResult | Mapping | FitView,
    x: str,
    y: str,
    n: int,
    *,
    seed: int,
    particles: int = SURFACE_PARTICLES,
    max_trials: int = SURFACE_MAX_TRIALS,
    proposal: str | None = None,
) -> tuple[dict, bytes]:
    """One surface on demand: (JSON-safe numbers, PNG)."""
    fit = result if isinstance(result, FitView) else FitView.of(result, proposal)
    d = surface_data(ensemble, trials, fit, x, y, n, seed=seed, particles=particles, max_trials=max_trials)
    return json_safe(d), surface_figure(d)
