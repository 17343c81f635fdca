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
from models.report.model_check import has_model_check, model_check_data, model_check_figure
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


def build_report(
    ensemble: Ensemble,
    trials: Trials,
    result: FitResult | Mapping,
    *,
    seed: int,
    surface: tuple[str, str] | None = ("gain_v", "gain_w"),
    surface_n: int = 11,
    examples: int = 3,
    particles: int = SURFACE_PARTICLES,
    max_surface_trials: int = SURFACE_MAX_TRIALS,
    proposal: str | None = None,
    dt: float | None = None,
    progress: Callable[[str], None] | None = None,
) -> Report:
    """Every section of the report for a fit of `trials`. `result`: a FitResult or the worker's
    result dict. `progress(section)` is called before each section (it may raise to stop)."""
    spec = ensemble.spec
    fit = FitView.of(result, proposal)
    gen = torch.Generator().manual_seed(int(seed))
    data: dict = {
        "meta": {
            "n_trials": trials.n,
            "seed": int(seed),
            "theta": fit.theta,
            "sigma_a": fit.sigma_a,
            "motor_noise": fit.motor_noise,
            "networks": ensemble.size,
            "log_likelihood": fit.log_likelihood,
            "log_likelihood_se": fit.log_likelihood_se,
            "ensemble": ensemble.manifest.get("name"),
            "ensemble_sha256": ensemble.manifest.get("weights_sha256"),
            "figures": [],
            "timing_s": {},
        }
    }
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
        if has_model_check(fit):
            section("model_check", lambda: model_check_data(spec, fit), lambda d: model_check_figure(spec, d))
        section("convergence", lambda: convergence_data(spec, fit), lambda d: convergence_figure(spec, d))
        if surface is not None:
            section(
                "surface",
                lambda: surface_data(
                    ensemble,
                    trials,
                    fit,
                    surface[0],
                    surface[1],
                    surface_n,
                    seed=seed,
                    particles=particles,
                    max_trials=max_surface_trials,
                    dt=dt,
                ),
                surface_figure,
            )
        section("examples", lambda: examples_data(ensemble, trials, fit, examples, gen, dt), examples_figure)
        section("ppc", lambda: ppc_data(ensemble, trials, fit, gen, dt), ppc_figure)
        section("identifiability", lambda: identifiability_data(fit), identifiability_figure)
    data["meta"]["timing_s"]["total"] = sum(data["meta"]["timing_s"].values())
    return Report(figures, data)


CAPTIONS = {
    "estimates": "θ̂ with 90 % Laplace and parametric-bootstrap intervals; the grey band is the ensemble's prior "
    "box (log axis for log-uniform components).",
    "model_check": "The share of each estimate's variance that lies between the ensemble's networks (rational "
    "agents of this task family differ there; more trials will not narrow it), and the data's "
    "log-likelihood against that of data simulated at θ̂ with the same starts.",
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
TITLES = {"model_check": "Between networks and goodness of fit"}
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


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def render_html(report: Report) -> str:
    d, esc = report.data, _html.escape
    meta = d["meta"]
    se = f" ± {_fmt(meta['log_likelihood_se'])}" if meta.get("log_likelihood_se") is not None else ""
    motor = meta.get("motor_noise") or {}
    sigma = f"σ_a = {_fmt(meta['sigma_a'])}" + (
        f" (σ_v = {_fmt(motor.get('action_v'))}, σ_w = {_fmt(motor.get('action_w'))})" if motor else ""
    )
    networks = meta.get("networks")
    parts = [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{esc(report.title)}</title>"
        f"<style>{_CSS}</style></head><body><h1>{esc(report.title)}</h1>",
        f"<p>{meta['n_trials']} trials · ensemble {esc(str(meta.get('ensemble')))} "
        f"({esc(str(meta.get('ensemble_sha256') or '')[:12])})"
        f"{f' of {networks} networks' if isinstance(networks, int) and networks > 1 else ''}"
        f" · ln p(a|s; θ̂) = {_fmt(meta['log_likelihood'])}"
        f"{se} · {sigma} · seed {meta['seed']}</p>",
    ]
    check = d.get("model_check") or {}
    between = (check.get("between_network") or {}).get("parameters") or {}
    if "estimates" in d:
        parts.append(
            "<h2>Estimates</h2><table><tr><th>parameter</th><th>unit</th><th>θ̂</th><th>Laplace 90 %</th>"
            "<th>bootstrap 90 %</th><th>prior box</th>" + ("<th>between networks</th>" if between else "") + "</tr>"
        )
        for name, p in d["estimates"]["parameters"].items():
            parts.append(
                f"<tr><td>{esc(name)}{' (fixed)' if p['fixed'] else ''}</td><td>{esc(p['unit'])}</td>"
                f"<td>{_fmt(p['value'])}</td><td>{_fmt(p['laplace_90'])}</td>"
                f"<td>{_fmt(p['bootstrap_90'])}</td><td>{_fmt(p['prior'])}"
                f"{' log' if p['log'] else ''}</td>"
                + (f"<td>{_pct((between.get(name) or {}).get('share'))}</td>" if between else "")
                + "</tr>"
            )
        parts.append("</table>")
        if between:
            parts.append(
                f"<p>Between networks: the share of each interval's variance that comes from the "
                f"disagreement of the ensemble's {check['between_network']['members']} networks.</p>"
            )
    parts.extend(_model_check_html(check))
    warnings = d.get("identifiability", {}).get("warnings") or []
    if warnings:
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li class='warn'>{esc(w)}</li>" for w in warnings) + "</ul>")
    if "ppc" in d:
        parts.append(
            "<h2>Posterior predictive check</h2><table><tr><th>quantity</th><th>data mean</th>"
            "<th>simulated mean</th><th>data median</th><th>simulated median</th><th>KS D</th>"
            "<th>KS p</th></tr>"
        )
        for m in d["ppc"]["metrics"].values():
            parts.append(
                f"<tr><td>{esc(m['label'])}</td><td>{_fmt(m['data'].get('mean'))}</td>"
                f"<td>{_fmt(m['simulated'].get('mean'))}</td><td>{_fmt(m['data'].get('median'))}</td>"
                f"<td>{_fmt(m['simulated'].get('median'))}</td><td>{_fmt(m['ks_statistic'])}</td>"
                f"<td>{_fmt(m['ks_p_value'])}</td></tr>"
            )
        sf = d["ppc"]["stopped_fraction"]
        parts.append(
            f"</table><p>Trials ending in a stop: data {_fmt(sf['data'])}, simulated "
            f"{_fmt(sf['simulated'])} ({d['ppc']['simulated_trials']} simulated trials).</p>"
        )
    if "surface" in d:
        s = d["surface"]
        parts.append(
            f"<p>Surface: {esc(s['subset'])}; grid maximum at {esc(s['x'])} = {_fmt(s['max']['x'])}, "
            f"{esc(s['y'])} = {_fmt(s['max']['y'])}.</p>"
        )
    for name in FIGURES:
        if name in report.figures:
            b64 = base64.b64encode(report.figures[name]).decode("ascii")
            parts.append(
                f"<figure id='{name}'><h2>{esc(TITLES.get(name, name.capitalize()))}</h2>"
                f"<img alt='{name}' src='data:image/png;base64,{b64}'>"
                f"<figcaption>{esc(CAPTIONS[name])}</figcaption></figure>"
            )
    parts.append("</body></html>")
    return "\n".join(parts)


def _model_check_html(check: dict) -> list[str]:
    """The motor noise per channel, the goodness of fit and the estimates on an edge of the box."""
    esc = _html.escape
    parts = []
    motor = check.get("motor_noise") or {}
    if motor:
        parts.append(
            "<h2>Motor noise</h2><table><tr><th>channel</th><th>σ</th></tr>"
            f"<tr><td>forward (action_v)</td><td>{_fmt(motor.get('action_v'))}</td></tr>"
            f"<tr><td>angular (action_w)</td><td>{_fmt(motor.get('action_w'))}</td></tr>"
            f"<tr><td>σ_a (root mean square)</td><td>{_fmt(check.get('sigma_a'))}</td></tr></table>"
        )
    g = check.get("goodness_of_fit")
    if g:
        parts.append(
            "<h2 id='goodness-of-fit'>Goodness of fit</h2><table><tr><th>ln p̂ of the data</th>"
            "<th>expected (simulated at θ̂)</th><th>difference</th><th>sd</th><th>z</th>"
            f"<th>trials below −{_fmt(g.get('misfit_z'))} sd</th></tr>"
            f"<tr><td>{_fmt(g['log_likelihood'])}</td><td>{_fmt(g['expected'])}</td>"
            f"<td>{_fmt(g['difference'])}</td><td>{_fmt(g['sd'])}</td><td>{_fmt(g['z'])}</td>"
            f"<td>{_fmt(g['trials_below'])}</td></tr></table>"
        )
        worst = g.get("worst_trials") or []
        if worst:
            parts.append(
                "<table><tr><th>worst trials</th><th>z</th><th>ln p̂</th><th>rows</th></tr>"
                + "".join(
                    f"<tr><td>{esc(str(t.get('trial')))}</td><td>{_fmt(t.get('z'))}</td>"
                    f"<td>{_fmt(t.get('log_likelihood'))}</td><td>{_fmt(t.get('rows'))}</td></tr>"
                    for t in worst
                )
                + "</table>"
            )
    edges = check.get("at_box_edge") or []
    if edges:
        parts.append(
            "<p class='warn'>On an edge of the prior box: "
            + "; ".join(
                f"{esc(str(e['name']))} = {_fmt(e['value'])} ({esc(str(e['edge']))} edge of {_fmt(e['box'])})"
                for e in edges
            )
            + ".</p>"
        )
    return parts
