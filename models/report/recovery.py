"""The figure of a recovery check ("can this design identify θ?"): per free parameter, each
replicate's estimate with its 90 % interval against the truth (the fit's θ̂ the replicates were
simulated at) and the prior box, with the coverage and the bias in the panel's title."""

from __future__ import annotations

import math

from matplotlib.figure import Figure

from models.report.common import BOX_COLOUR, DATA_COLOUR, MODEL_COLOUR, png
from models.task.spec import TaskSpec

MISSED_COLOUR = "#d95f02"


def recovery_figure(spec: TaskSpec, summary: dict, replicates: list[dict]) -> bytes:
    """PNG: one panel per free parameter; a row per replicate (its estimate and 90 % interval, in
    orange where the interval missed the truth), the truth as a vertical line.

    Parameters:
        spec: the task (the prior box and which components are log-uniform).
        summary: models.inference.bootstrap.summarise_recovery's output.
        replicates: the replicates' rows (`estimates`, `intervals`), in replicate order.
    """
    names = list(summary["per_parameter"])
    cols = 3
    rows = max(1, math.ceil(len(names) / cols))
    fig = Figure(figsize=(12, 2.6 * rows + 0.7), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, name in zip(axes, names):
        per = summary["per_parameter"][name]
        component = spec.theta[spec.index(name)]
        truth = per["truth"]
        ax.axvspan(component.low, component.high, color=BOX_COLOUR, alpha=0.5, lw=0)
        for y, r in enumerate(replicates):
            lo, hi = r["intervals"].get(name, (None, None))
            held = lo is not None and lo <= truth <= hi
            colour = MODEL_COLOUR if held else MISSED_COLOUR
            if lo is not None:
                ax.plot([lo, hi], [y, y], color=colour, lw=2, solid_capstyle="butt")
            ax.plot([r["estimates"][name]], [y], "o", color=colour, ms=3)
        ax.axvline(truth, color=DATA_COLOUR, lw=1.2)
        if component.log:
            ax.set_xscale("log")
            ax.set_xlim(component.low / 1.25, component.high * 1.25)
        else:
            pad = 0.06 * (component.high - component.low)
            ax.set_xlim(component.low - pad, component.high + pad)
        ax.set_ylim(-1, len(replicates))
        ax.set_yticks([])
        ax.set_xlabel(component.unit)
        held = f"{per['held']}/{per['intervals']}" if per["intervals"] else "no intervals"
        ax.set_title(f"{name}: held {held}, bias {per['bias']:+.3g}", fontsize=10)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    fig.suptitle(
        f"Recovery check: {summary['replicates']} replicates simulated at θ̂ with the dataset's own trials "
        f"({summary['converged']} converged); line: θ̂, bars: 90 % intervals (orange: missed)",
        fontsize=11,
        x=0.01,
        ha="left",
    )
    return png(fig)
