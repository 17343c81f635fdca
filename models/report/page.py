"""The whole report: every section built in turn (build_report), and its self-contained HTML page."""

from __future__ import annotations

import base64
import html as _html
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import torch

from models.agent.bundle import Ensemble
from models.data.trials import Trials
from models.inference import FitResult
from models.report.behaviour import examples_data, examples_figure, ppc_data, ppc_figure
from models.report.common import (
    FIGURES,
    SURFACE_MAX_TRIALS,
    SURFACE_PARTICLES,
    FitView,
    json_safe,
)
from models.report.parameters import (
    convergence_data,
    convergence_figure,
    estimates_data,
    estimates_figure,
    identifiability_data,
    identifiability_figure,
)
from models.report.surface import surface_data, surface_figure


@dataclass
class Report:
    figures: dict[str, bytes]  # name → PNG
    data: dict  # JSON-safe: every number plotted
    title: str = "Fit report"
    extra: dict = field(default_factory=dict)

    def html(self) -> str:
        return render_html(self)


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
