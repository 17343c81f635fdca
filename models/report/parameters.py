"""The report's sections about the parameters: the estimates against the prior box, the EM
convergence, and the identifiability (correlations, weakly identified directions)."""

from __future__ import annotations

import math
import textwrap

import numpy as np
from matplotlib.figure import Figure

from models.report.common import (
    BOX_COLOUR,
    MODEL_COLOUR,
    FitView,
    log_axis,
    png,
)
from models.task.spec import TaskSpec


def estimates_data(spec: TaskSpec, fit: FitView) -> dict:
    out = {}
    for c in spec.theta:
        out[c.name] = {
            "value": fit.theta[c.name],
            "unit": c.unit,
            "log": c.log,
            "prior": [c.low, c.high],
            "fixed": c.name in fit.fixed,
            "laplace_90": fit.laplace.get(c.name),
            "bootstrap_90": (fit.bootstrap or {}).get(c.name),
            "description": c.description,
        }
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
        for y, key, colour, label in (
            (1, "laplace_90", MODEL_COLOUR, "Laplace 90 %"),
            (0, "bootstrap_90", "#d95f02", "bootstrap 90 %"),
        ):
            if p[key] is not None:
                ax.plot(p[key], [y, y], color=colour, lw=4, solid_capstyle="butt", label=label)
            elif not p["fixed"]:
                ax.text(
                    0.03, y, "not computed", transform=ax.get_yaxis_transform(), va="center", fontsize=8, color="0.4"
                )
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
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    seen: dict = {}
    for ax in axes[: len(names)]:  # one legend entry per kind, wherever it first appears
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen.keys()), loc="outside upper right", ncols=4, fontsize=9)
    fig.suptitle(
        f"Estimates θ̂ with 90 % intervals against the prior box   (σ_a = {d['sigma_a']:.3g})",
        fontsize=12,
        x=0.01,
        ha="left",
    )
    return png(fig)


def em_runs(trace: list[dict]) -> tuple[dict[str, list[dict]], str | None]:
    """Trace entries by run ("main", "start 0", …, "sensory check 1", …: the short runs from the
    other observation-noise hypotheses, and "sensory check k (continued)": the best one's EM run on
    EM's trials) and the start the main run continued (the one whose last marginal
    log-likelihood was highest, as models.inference.fit chooses)."""
    runs: dict[str, list[dict]] = {}
    for e in trace:
        key = (
            f"sensory check {e.get('hypothesis', 0) + 1}{' (continued)' if e.get('continued') else ''}"
            if e.get("phase") == "sensory check"
            else "main"
            if e.get("start") is None
            else f"start {e['start']}"
        )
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
        out[key] = {
            "iteration": [e["iteration"] for e in entries],
            "step": [e["iteration"] + (0 if key.startswith("start ") else offset) for e in entries],
            "log_likelihood": [e["log_likelihood"] for e in entries],
            "trials": [e.get("trials") for e in entries],  # the trials each estimate is over
            "sigma_a": [e.get("sigma_a") for e in entries],
            "theta": {n: [e["theta"][n] for e in entries] for n in spec.theta_names},
        }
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
                ax.plot(r["step"], y, "-s", color="tab:red", ms=3, lw=1.2, label="best other hypothesis, EM continued")
            elif key.startswith("sensory check"):
                ax.plot(
                    r["step"],
                    y,
                    "-s",
                    color="tab:orange",
                    ms=3,
                    lw=1.0,
                    label="other observation-noise hypotheses (short runs, starts' subset)",
                )
            else:
                chosen = key == d["chosen_start"]
                ax.plot(
                    r["step"],
                    y,
                    color="0.35" if chosen else "0.7",
                    lw=1.2 if chosen else 0.8,
                    ls="-" if chosen else "--",
                    label="continued start" if chosen else "other starts",
                )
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
            log_axis(ax, spec, panel, "y")
            ax.set_ylim(c.low, c.high)  # the prior box is the panel
            ax.axhline(d["final"]["theta"][panel], color="k", lw=0.8, ls=":")
        ax.set_xlabel("EM iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    seen: dict = {}
    for h, lab in zip(*axes[0].get_legend_handles_labels()):
        seen.setdefault(lab, h)
    # below the panels: at the top, beside the title, the legend ran over it
    fig.legend(list(seen.values()), list(seen.keys()), loc="outside lower center", ncols=5, fontsize=9)
    fig.suptitle(
        "EM convergence (each parameter's y range is its prior box; dotted: the final estimate)",
        fontsize=12,
        x=0.01,
        ha="left",
    )
    return png(fig)


def identifiability_data(fit: FitView) -> dict:
    return {
        "names": fit.free,
        "correlation": fit.correlation,
        "weak_directions": [w for w in fit.warnings if w.startswith("weakly identified")],
        "warnings": fit.warnings,
    }


def identifiability_figure(d: dict) -> bytes:
    fig = Figure(figsize=(8.5, 8), layout="constrained")
    ax = fig.subplots()
    names, corr = d["names"], d["correlation"]
    if corr:
        c = np.asarray(corr, float)
        im = ax.imshow(c, cmap="RdBu_r", vmin=-1, vmax=1)
        for i in range(len(c)):
            for j in range(len(c)):
                ax.text(
                    j,
                    i,
                    f"{c[i, j]:.2f}",
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="w" if abs(c[i, j]) > 0.6 else "k",
                )
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=9)
        ax.set_yticks(range(len(names)), names, fontsize=9)
        fig.colorbar(im, ax=ax, shrink=0.8).set_label("correlation of the estimates (Laplace)")
    else:
        ax.text(
            0.5,
            0.5,
            "no Laplace uncertainty in this fit\n(uncertainty was switched off)",
            ha="center",
            va="center",
            fontsize=12,
        )
        ax.set_axis_off()
    weak = d["weak_directions"]
    text = "\n".join(wrapped(w, 95) for w in weak) if weak else "no weakly identified direction reported"
    ax.set_title("Identifiability: correlation matrix of the estimates", fontsize=12)
    fig.text(0.01, 0.005, text, fontsize=8, va="bottom", ha="left", family="monospace")
    fig.get_layout_engine().set(rect=(0, 0.03 + 0.025 * max(1, text.count("\n") + 1), 1, 0.97))
    return png(fig)


def wrapped(text: str, width: int) -> str:
    return "\n".join(textwrap.wrap(text, width, subsequent_indent="    "))
