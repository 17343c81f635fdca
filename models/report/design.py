"""The figure of an experiment design (models.inference.design): per free parameter, a heatmap of
`interval_ratio` (the 90 % interval's width after as many more trials of a type as were recorded,
over its width now; lower is better) over the candidate grid of target distance × bearing, the
best cell marked, and in the title how many more trials of the best type would halve the interval
(or that no number would, with the share of the variance that lies between the networks)."""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np
from matplotlib.figure import Figure

from models.report.common import png

BEST_COLOUR = "#d95f02"
ANNOTATE_CELLS = 25  # cells up to which each one is labelled with its ratio


def ratio_grid(plan: Mapping[str, Any], name: str) -> np.ndarray:
    """(distances, bearings) the candidates' interval_ratio of one parameter, in the grid's order
    (NaN where the design has no such candidate)."""
    distances, bearings = plan["grid"]["distances"], plan["grid"]["bearings_deg"]
    out = np.full((len(distances), len(bearings)), np.nan)
    row = {float(d): i for i, d in enumerate(distances)}
    col = {float(b): j for j, b in enumerate(bearings)}
    for c in plan["candidates"]:
        value = c["interval_ratio"].get(name)
        if value is not None:
            out[row[float(c["distance"])], col[float(c["bearing_deg"])]] = float(value)
    return out


def panel_title(name: str, per: Mapping[str, Any]) -> str:
    """The parameter, and the trials of its best type that halve its interval, or why none do."""
    n = per.get("trials_to_halve_interval")
    if n is not None:
        trials = (
            "1 more trial of the best type halves" if int(n) == 1 else f"{int(n)} more trials of the best type halve"
        )
        return f"{name}\n{trials} it"
    if per.get("not_reachable_because") == "too little information":
        return f"{name}\nnot reachable: these trial types carry too little information about it"
    share = per.get("between_network_share")
    between = f" ({100 * share:.0f} % between networks)" if share is not None else ""
    return f"{name}\nnot reachable by more trials{between}"


def design_figure(plan: Mapping[str, Any]) -> bytes:
    """PNG: one heatmap per free parameter, distance (rows) × bearing (columns), on one colour
    scale from 0 to 1 (the ratio is at most 1: information never widens an interval), the best
    cell circled. `plan`: models.inference.design.design's output."""
    names = list(plan["per_parameter"])
    distances, bearings = plan["grid"]["distances"], plan["grid"]["bearings_deg"]
    cols = min(3, max(1, len(names)))
    rows = max(1, math.ceil(len(names) / cols))
    fig = Figure(figsize=(3.8 * cols + 1.0, 3.4 * rows + 0.7), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    annotate = len(distances) * len(bearings) <= ANNOTATE_CELLS
    for ax, name in zip(axes, names):
        values = ratio_grid(plan, name)
        image = ax.imshow(
            values, origin="lower", aspect="auto", cmap="viridis", interpolation="nearest", vmin=0.0, vmax=1.0
        )
        ax.set_xticks(range(len(bearings)), [f"{b:g}" for b in bearings])
        ax.set_yticks(range(len(distances)), [f"{d:g}" for d in distances])
        ax.set_xlabel("bearing (°)")
        ax.set_ylabel("distance (m)")
        if annotate:
            for i in range(len(distances)):
                for j in range(len(bearings)):
                    if np.isfinite(values[i, j]):
                        colour = "black" if values[i, j] > 0.6 else "white"  # on viridis's light and dark ends
                        ax.text(j, i, f"{values[i, j]:.2f}", ha="center", va="center", fontsize=7, color=colour)
        best = plan["per_parameter"][name]["best"]
        i, j = distances.index(best["distance"]), bearings.index(best["bearing_deg"])
        ax.plot([j], [i], "o", ms=16, mfc="none", mec=BEST_COLOUR, mew=2)
        ax.set_title(panel_title(name, plan["per_parameter"][name]), fontsize=9)
    for ax in axes[len(names) :]:
        ax.set_visible(False)
    if names:
        fig.colorbar(image, ax=list(axes[: len(names)]), shrink=0.6, label="interval ratio (lower is better)")
    fig.suptitle(
        f"Experiment design at θ̂: the 90 % interval after {plan['recorded_trials']} more trials of each type "
        f"over its width now (lower is better; circled: the best type)",
        fontsize=11,
        x=0.01,
        ha="left",
    )
    return png(fig)
