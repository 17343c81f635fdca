"""The report's section about what the fit's uncertainty is made of and whether the model explains
the data: the between-network share of each parameter's variance (a fit with an ensemble of several
networks; see docs/design/between-network.md), the motor noise per action channel, and the
goodness of fit (the data's log-likelihood against that of data simulated at θ̂ with the same
starts, the worst trials, the estimates on an edge of the prior box; see
docs/design/goodness-of-fit.md).

A fit without these fields (one network, an older result, no intervals) has no such section, or
one with only what it holds."""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from models.report.common import BOX_COLOUR, DATA_COLOUR, MODEL_COLOUR, FitView, png
from models.task.spec import TaskSpec

MISFIT_Z = 3.0  # as models.inference.goodness warns


def has_model_check(fit: FitView) -> bool:
    """Whether the fit has anything for this section: a between-network share or a goodness of fit."""
    share = (fit.between_network or {}).get("share") or {}
    return bool(share) or (fit.goodness_of_fit or {}).get("z") is not None


def model_check_data(spec: TaskSpec, fit: FitView) -> dict:
    between = fit.between_network or {}
    share, errors = between.get("share") or {}, between.get("errors") or {}
    names = [n for n in spec.theta_names if share.get(n) is not None]
    parameters = {
        n: {
            "share": share[n],
            "sd": errors.get(n),
            "unit": spec.theta[spec.index(n)].unit,
            "scale": "log" if spec.theta[spec.index(n)].log else "linear",
        }
        for n in names
    }
    gof = fit.goodness_of_fit or {}
    keys = ("log_likelihood", "expected", "difference", "sd", "z", "trials_below", "replicates", "particles")
    goodness = {k: gof.get(k) for k in keys} if gof.get("z") is not None else None
    if goodness is not None:
        goodness["worst_trials"] = list(gof.get("worst_trials") or [])
        goodness["misfit_z"] = MISFIT_Z
    return {
        "between_network": {"members": between.get("members"), "parameters": parameters} if names else None,
        "motor_noise": fit.motor_noise,
        "sigma_a": fit.sigma_a,
        "goodness_of_fit": goodness,
        "at_box_edge": list(gof.get("at_box_edge") or []),
    }


def model_check_figure(spec: TaskSpec, d: dict) -> bytes:
    panels = [p for p in ("between", "goodness") if d["between_network" if p == "between" else "goodness_of_fit"]]
    fig = Figure(figsize=(6.2 * max(1, len(panels)), 4.4), layout="constrained")
    axes = fig.subplots(1, max(1, len(panels)), squeeze=False).ravel()
    for ax, panel in zip(axes, panels):
        (_between_panel if panel == "between" else _goodness_panel)(ax, d)
    if not panels:  # pragma: no cover - build_report skips the section then
        axes[0].set_axis_off()
    fig.suptitle(
        "What the uncertainty is made of, and whether the model explains the data", fontsize=12, x=0.01, ha="left"
    )
    return png(fig)


def _between_panel(ax, d: dict) -> None:
    b = d["between_network"]
    names = list(b["parameters"])
    share = [100 * b["parameters"][n]["share"] for n in names]
    y = np.arange(len(names))
    ax.barh(y, [100] * len(names), color=BOX_COLOUR, height=0.6, label="the rest (the data, Monte Carlo)")
    ax.barh(y, share, color=MODEL_COLOUR, height=0.6, label="between the networks")
    for yi, s in zip(y, share):  # beside the bars, right of the axis
        ax.text(102, yi, f"{s:.0f} %", va="center", ha="left", fontsize=8, color="k", clip_on=False)
    ax.set_yticks(y, names, fontsize=9)
    ax.invert_yaxis()
    ax.set_xlim(0, 100)
    ax.set_xlabel("share of the estimate's variance (%)")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncols=2, fontsize=8, frameon=False)
    ax.set_title(f"Between the ensemble's {b['members']} networks", fontsize=10)


def _goodness_panel(ax, d: dict) -> None:
    g = d["goodness_of_fit"]
    mean, sd, value = g["expected"], g["sd"], g["log_likelihood"]
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (mean, sd, value)) or sd <= 0:
        ax.text(0.5, 0.5, "no goodness of fit", ha="center", va="center")
        ax.set_axis_off()
        return
    reach = max(4.0, abs(g["z"]) + 1.0) * sd
    x = np.linspace(mean - reach, mean + reach, 400)
    density = np.exp(-0.5 * ((x - mean) / sd) ** 2) / (sd * math.sqrt(2 * math.pi))
    ax.fill_between(x, density, color=BOX_COLOUR, label="data simulated at θ̂ (same starts)")
    ax.axvline(mean - MISFIT_Z * sd, color="0.5", ls=":", lw=1, label=f"−{MISFIT_Z:g} sd")
    ax.axvline(value, color=DATA_COLOUR, lw=2, label=f"the data (z = {g['z']:.2f})")
    ax.set_xlabel("ln p̂(actions | states; θ̂)")
    ax.set_yticks([])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.16), ncols=3, fontsize=8, frameon=False)
    ax.set_title(f"Goodness of fit: {g['trials_below']} trials below −{MISFIT_Z:g} sd", fontsize=10)
