"""The forest plot of a group fit (models.inference.group): per estimated component, a row per
cell (a subject, or a subject in a condition) with its own fit's estimate and 90 % interval (grey)
beside its shrunk estimate and interval given the population (blue), and the population's median
as a line with its 90 % interval as a band; with a condition effect on the component, each other
condition's median as a dashed line."""

from __future__ import annotations

import math
from typing import Any, Mapping

from matplotlib.figure import Figure

from models.report.common import BOX_COLOUR, MODEL_COLOUR, png
from models.task.spec import TaskSpec

INDEPENDENT_COLOUR = "#8c8c8c"
SHIFT_COLOUR = "#d95f02"


def _label(cell: Mapping[str, Any]) -> str:
    return str(cell["subject"]) if cell.get("condition") is None else f"{cell['subject']} · {cell['condition']}"


def _segment(ax: Any, interval: Any, y: float, colour: str) -> None:
    if isinstance(interval, (list, tuple)) and len(interval) == 2 and None not in interval:
        ax.plot([interval[0], interval[1]], [y, y], color=colour, lw=2, solid_capstyle="butt")


def group_figure(spec: TaskSpec, result: Mapping[str, Any]) -> bytes:
    """PNG: one panel per component the group fit estimated.

    Parameters:
        spec: the task (the prior box and which components are log-uniform).
        result: GroupFit.to_json() (its `population`, `effects`, `subjects`, `conditions`).
    """
    names = list(result["population"])
    subjects = list(result["subjects"])
    cols = min(3, max(1, len(names)))
    rows = max(1, math.ceil(len(names) / cols))
    height = max(2.6, 0.28 * len(subjects) + 1.2)
    fig = Figure(figsize=(4.2 * cols, height * rows + 0.8), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, name in zip(axes, names):
        component = spec.theta[spec.index(name)]
        population = result["population"][name]
        ax.axvspan(component.low, component.high, color=BOX_COLOUR, alpha=0.35, lw=0)
        low, high = population["interval_90"]
        if low is not None and high is not None:
            ax.axvspan(low, high, color=MODEL_COLOUR, alpha=0.18, lw=0)
        if population["mean"] is not None:
            ax.axvline(population["mean"], color=MODEL_COLOUR, lw=1.2)
        for shift in ((result.get("effects") or {}).get(name) or {}).get("shifts", {}).values():
            if shift.get("median") is not None:
                ax.axvline(shift["median"], color=SHIFT_COLOUR, lw=1.0, ls="--")
        for i, cell in enumerate(subjects):
            y = len(subjects) - 1 - i  # the first cell on top
            own = cell["independent"]
            _segment(ax, own["intervals_90"].get(name), y + 0.17, INDEPENDENT_COLOUR)
            if own["estimates"].get(name) is not None:
                ax.plot([own["estimates"][name]], [y + 0.17], "o", color=INDEPENDENT_COLOUR, ms=3)
            _segment(ax, cell["intervals_90"].get(name), y - 0.17, MODEL_COLOUR)
            if cell["estimates"].get(name) is not None:
                ax.plot([cell["estimates"][name]], [y - 0.17], "o", color=MODEL_COLOUR, ms=3)
        if component.log:
            ax.set_xscale("log")
            ax.set_xlim(component.low / 1.25, component.high * 1.25)
        else:
            pad = 0.06 * (component.high - component.low)
            ax.set_xlim(component.low - pad, component.high + pad)
        ax.set_ylim(-0.8, len(subjects) - 0.2)
        ax.set_yticks(range(len(subjects)), [_label(c) for c in reversed(subjects)], fontsize=7)
        ax.set_xlabel(component.unit)
        spread, mean = population.get("spread"), population["mean"]
        component_of = (result.get("components") or {}).get(name, {})
        role, scale = component_of.get("role", "random"), component_of.get("scale", "population")
        what = f"spread {spread:.3g} on the {scale} scale" if spread is not None else role
        ax.set_title(f"{name}: median {'—' if mean is None else f'{mean:.3g}'}, {what}", fontsize=10)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"Group fit: {len({c['subject'] for c in subjects})} subjects, {len(subjects)} cells; grey: each cell's "
        "own fit, blue: shrunk to the population\nline and band: the population's median and its 90 % interval"
        + ("; dashed: the other conditions' medians" if result.get("effects") else ""),
        fontsize=10,
        x=0.01,
        ha="left",
    )
    return png(fig)
