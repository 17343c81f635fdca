"""The progress bar of `Client.wait`: a tqdm bar fed by the fit's `progress` as the worker writes it.

The worker's progress (worker/fit.py FitProgress) has a `phase` ("em", "sensory check", "scoring",
"intervals", "goodness of fit", "bootstrap", "report") with its own `step` of `steps` (that phase's
cap: EM iteration i of its run's cap, scoring step j of its cap, …), `stage` (`starting` with
`n_trials`, `em`, `bootstrap`, `report` with `section`), `start`/`starts` for the multi-start's
short runs, and `log_likelihood`, `theta`, `sigma_a`. The bar shows the phase: step j of m, a
bar per phase; the bootstrap's replicates on a bar of their own. A server from before the phases
had their own counters (no `steps`): the bar counts `iteration` against the caps the fit's options
give (EM's, scoring's and the refinement's: an upper bound). Off a terminal, or without tqdm
installed, it writes a line whenever the description changes.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, TextIO

from app.client.results import Fit


@dataclass(frozen=True)
class BarState:
    kind: str  # "fit" (iterations) or "bootstrap" (replicates): a new bar when it changes
    label: str
    n: int
    total: int | None
    postfix: str = ""


def _int(value: Any, default: int = 0) -> int:
    return int(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else default


def iteration_budget(progress: dict[str, Any], options: dict[str, Any]) -> int | None:
    """The most iterations the fit can run after its multi-start: EM's cap, scoring's (under the
    scoring optimizer) and the refinement's."""
    em = _int(progress.get("max_iterations"), _int(options.get("max_iterations")))
    if not em:
        return None
    scoring = _int(progress.get("scoring_iterations")) if options.get("optimizer", "scoring") == "scoring" else 0
    refine = _int(progress.get("refine_iterations"), _int(options.get("refine_iterations"), 3))
    refine = refine if options.get("uncertainty", True) else 0
    return em + scoring + refine


def bar_state(fit: Fit) -> BarState:
    p = fit.progress or {}
    options = fit.options or {}
    stage = p.get("stage")
    if stage == "bootstrap":
        return BarState("bootstrap", "bootstrap", _int(p.get("replicate")), _int(p.get("of")) or None)
    total = iteration_budget(p, options)
    ll = p.get("log_likelihood")
    postfix = f"log-likelihood {ll:.1f}" if isinstance(ll, (int, float)) else ""
    if fit.status == "queued":
        return BarState("fit", "queued", 0, total)
    if stage == "starting" or not stage:
        return BarState("fit", "starting", 0, total)
    start, starts = p.get("start"), p.get("starts")
    steps = _int(p.get("steps"))
    if steps and "step" in p:  # the phase's own counter and cap
        phase = str(p.get("phase") or stage)
        label = f"{phase} (start {start + 1}/{starts})" if isinstance(start, int) and starts else phase
        if stage == "report":
            label = f"report: {p.get('section', '…')}"
        return BarState("fit", label, _int(p.get("step")), steps, postfix)
    if stage == "report":
        return BarState("fit", f"report: {p.get('section', '…')}", total or _int(p.get("iteration")), total, postfix)
    iteration = _int(p.get("iteration"))
    if isinstance(start, int) and starts:
        # The multi-start's short runs number their iterations from 1 each: not yet on the bar.
        return BarState("fit", f"start {start + 1}/{starts}", 0, total, postfix)
    return BarState("fit", str(p.get("phase") or "em"), iteration, total, postfix)


class FitBar:
    """Shows a fit's progress as it is polled: `update(fit)` each poll, `close(fit)` at the end."""

    def __init__(self, file: TextIO | None = None, use_tqdm: bool | None = None):
        """use_tqdm: None (the default) draws a tqdm bar on a terminal and writes a line per change
        elsewhere (a log, a pipe, a notebook's captured stderr); True or False forces either."""
        self.file = file if file is not None else sys.stderr
        self._bar: Any = None
        self._kind: str | None = None
        self._last_line: str | None = None
        self._tqdm: Any = None
        if use_tqdm is None:
            use_tqdm = hasattr(self.file, "isatty") and self.file.isatty()
        if use_tqdm:
            try:
                from tqdm import tqdm

                self._tqdm = tqdm
            except ImportError:  # the client needs only httpx: then plain lines
                self._tqdm = None

    def update(self, fit: Fit) -> None:
        state = bar_state(fit)
        if self._tqdm is None:
            line = f"fit {fit.id}: {fit.describe_progress()}"
            if line != self._last_line:
                print(line, file=self.file, flush=True)
                self._last_line = line
            return
        if self._bar is None or state.kind != self._kind:
            self._close_bar()
            self._bar = self._tqdm(
                total=state.total,
                desc=state.label,
                unit="it" if state.kind == "fit" else "rep",
                file=self.file,
                dynamic_ncols=True,
                leave=True,
            )
            self._kind = state.kind
        bar = self._bar
        if state.total is not None and state.n > state.total:
            bar.total = state.n  # past the estimated budget: the budget grows
        elif state.total is not None and bar.total != state.total and state.n <= state.total:
            bar.total = state.total
        bar.n = state.n
        bar.set_description_str(state.label, refresh=False)
        bar.set_postfix_str(state.postfix, refresh=False)
        bar.refresh()

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def close(self, fit: Fit | None = None) -> None:
        if fit is not None and self._bar is not None and fit.succeeded:
            if self._bar.total is not None:
                self._bar.n = self._bar.total  # a fit that converged early is done all the same
            self._bar.set_description_str(fit.status, refresh=False)
            self._bar.refresh()
        elif fit is not None and self._bar is not None:
            self._bar.set_description_str(fit.status, refresh=False)
            self._bar.refresh()
        elif fit is not None and self._tqdm is None:
            line = f"fit {fit.id}: {fit.status}"
            if line != self._last_line:
                print(line, file=self.file, flush=True)
        self._close_bar()
