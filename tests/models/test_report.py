"""Fit reports (models/report/): build_report on a small simulated fit (figures, numbers,
self-contained HTML). The worker's report stage: tests/worker/test_fit.py; the report endpoints
through a real worker: tests/app/api/test_reports.py."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.integration  # a whole fit, then its report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# model_check: the default ensemble has several networks (a between-network share) and the fit computed
# intervals (a goodness of fit)
FIGURES = ("estimates", "model_check", "convergence", "surface", "examples", "ppc", "identifiability")
TRUTH = {"gain_v": 1.6, "goal_radius": 0.5}  # conftest's `simulated` dataset


def _is_png(data: bytes) -> bool:
    return data[:8] == PNG_MAGIC and len(data) > 10_000


@pytest.fixture(scope="module")
def fitted(simulated):
    from models.agent.bundle import load_bundle
    from models.data.trials import from_columns
    from models.inference import FitOptions, fit

    torch.set_num_threads(1)
    ens = load_bundle("default")
    trials = from_columns(simulated)
    result = fit(
        ens,
        trials,
        FitOptions.of(
            particles=8,
            scoring_particles=32,
            max_iterations=1,
            starts=2,
            start_iterations=1,
            sensory_check_iterations=1,
            refine_iterations=0,
            seed=5,
            optimizer="adam",
        ),
    )
    # Bootstrap intervals as the worker would attach them (a real bootstrap refits B times: too slow here).
    result.bootstrap = {
        "replicates": 2,
        "intervals": {n: (0.9 * result.theta[n], 1.1 * result.theta[n]) for n in result.free},
    }
    return ens, trials, result


@pytest.fixture(scope="module")
def report(fitted):
    from models.report import build_report

    ens, trials, result = fitted
    return build_report(ens, trials, result, seed=2, surface=("gain_v", "gain_w"), surface_n=7, examples=2)


def test_report_has_every_figure_as_png(report):
    assert tuple(report.figures) == FIGURES
    for name, data in report.figures.items():
        assert _is_png(data), name
        assert b"http" not in data, name  # no software URL in the PNG metadata either


def test_report_json_has_the_numbers_plotted(report, fitted):
    _, trials, result = fitted
    d = json.loads(json.dumps(report.data, allow_nan=False))  # plain JSON, no NaN
    assert d["meta"]["figures"] == list(FIGURES) and d["meta"]["n_trials"] == trials.n
    est = d["estimates"]["parameters"]
    assert est["gain_v"]["unit"] == "m/s" and est["gain_v"]["prior"] == [1.0, 3.0]
    assert est["obs_noise_v"]["log"] and est["gain_v"]["laplace_90"] and est["gain_v"]["bootstrap_90"]
    assert est["gain_v"]["value"] == pytest.approx(result.theta["gain_v"])
    runs = d["convergence"]["runs"]
    checks = [len(r["log_likelihood"]) for k, r in runs.items() if k.startswith("sensory check")]
    # three short runs, and the best one's EM run on all the trials
    assert len(checks) == 4 and sum(k.endswith("(continued)") for k in runs) == 1
    assert len(runs["main"]["log_likelihood"]) + sum(checks) == result.iterations
    # each estimate's number of trials (the figure plots per trial: phases run on different subsets)
    assert all(len(r["trials"]) == len(r["log_likelihood"]) and all(n >= 1 for n in r["trials"]) for r in runs.values())
    assert runs["main"]["trials"][-1] == trials.n
    s = d["surface"]
    ll = np.asarray(s["log_likelihood"], float)
    assert ll.shape == (7, 7) and np.isfinite(ll).all()
    assert s["x_values"][0] == pytest.approx(1.0) and s["x_values"][-1] == pytest.approx(3.0)  # the prior box
    assert s["trials_used"] == trials.n and s["em_path"]["x"]
    # On simulated data the surface peaks next to θ̂ (and the truth): within ~1.5 grid steps per axis.
    dx, dy = np.diff(s["x_values"])[0], np.diff(s["y_values"])[0]
    assert abs(s["max"]["x"] - result.theta["gain_v"]) <= 1.5 * dx
    assert abs(s["max"]["y"] - result.theta["gain_w"]) <= 1.5 * dy
    assert abs(s["max"]["x"] - TRUTH["gain_v"]) <= 1.5 * dx
    assert len(d["examples"]["trials"]) == 2
    ex = d["examples"]["trials"][0]
    assert len(ex["t"]) == len(ex["believed"]["x"]) == len(ex["actions"]["predicted_v"]) == len(ex["recorded"]["x"])
    ppc = d["ppc"]
    assert ppc["simulated_trials"] >= 10 * trials.n // 2
    for key in ("stop_distance", "radial", "duration", "speed"):
        m = ppc["metrics"][key]
        assert m["data"]["n"] == trials.n and m["simulated"]["n"] == ppc["simulated_trials"]
        assert 0.0 <= m["ks_statistic"] <= 1.0 and 0.0 <= m["ks_p_value"] <= 1.0
    # Simulated from θ̂ ≈ the truth, the check should not reject the model outright.
    assert ppc["metrics"]["duration"]["ks_statistic"] < 0.5
    ident = d["identifiability"]
    assert ident["names"] == result.free and np.asarray(ident["correlation"]).shape == (len(result.free),) * 2


def test_html_is_self_contained(report):
    html = report.html()
    sources = re.findall(r"src=['\"]([^'\"]+)['\"]", html)
    assert len(sources) == len(FIGURES)
    inlined = [base64.b64decode(s.split(",", 1)[1]) for s in sources]
    assert all(s.startswith("data:image/png;base64,") for s in sources)
    assert inlined == [report.figures[n] for n in FIGURES]
    # Nothing fetched from elsewhere: no URL outside the inlined images (whose base64 can spell "http").
    text = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", html)
    assert "http" not in text and "<link" not in text and "<script" not in text
    assert "gain_v" in html and "KS D" in html


def test_report_shows_the_between_network_share_and_the_goodness_of_fit(report, fitted):
    _, _, result = fitted
    d = report.data
    check = d["model_check"]
    assert check["between_network"]["members"] == result.between_network["members"] >= 2
    shares = {n: p["share"] for n, p in check["between_network"]["parameters"].items()}
    assert shares == pytest.approx(result.between_network["share"]) and set(shares) == set(result.free)
    assert all(0.0 <= v <= 1.0 for v in shares.values())
    g = check["goodness_of_fit"]
    assert g["z"] == pytest.approx(result.goodness_of_fit["z"]) and g["sd"] > 0
    assert check["motor_noise"] == pytest.approx(result.motor_noise) == d["meta"]["motor_noise"]
    html = report.html()
    assert "<th>between networks</th>" in html and "Goodness of fit" in html and "σ_v" in html
    assert html.count("%</td>") >= len(result.free)  # the share per free parameter


def test_report_of_a_result_without_the_new_fields(fitted):
    """An older fit (or one without intervals): no model_check section, the page still renders."""
    from models.report import build_report

    ens, trials, result = fitted
    old = {k: v for k, v in result.to_json().items() if k not in ("motor_noise", "between_network", "goodness_of_fit")}
    rep = build_report(ens.member(0), trials, old, seed=2, surface=None, examples=1)
    assert "model_check" not in rep.figures and "model_check" not in rep.data
    assert rep.data["meta"]["motor_noise"] is None and rep.data["meta"]["networks"] == 1
    html = rep.html()
    assert "between networks" not in html and "Goodness of fit" not in html and "σ_a" in html
    # Only a goodness of fit (one network with intervals): the section without the share.
    only = {**old, "goodness_of_fit": result.goodness_of_fit}
    rep = build_report(ens.member(0), trials, only, seed=2, surface=None, examples=1)
    assert rep.data["model_check"]["between_network"] is None and rep.data["model_check"]["goodness_of_fit"]
    assert "model_check" in rep.figures and "Goodness of fit" in rep.html()
