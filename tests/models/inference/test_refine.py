"""Refinement on the intervals' filters."""

import math

import torch

from models.inference import FitOptions, intervals
from models.inference import refine as refine_phase
from models.inference.parameters import Parameters
from tests.models.inference.common import MODEL, SPEC, simulate


def _quadratic_scores(monkeypatch, curvature: float = 1.0):
    """_uncertainty_scores replaced by those of a known quadratic log-likelihood of gain_v,
    obs_noise_w and ln σ_a per channel: per-trial scores u_n − c A(φ − φ*)/N with A = Σ u_n u_nᵀ (c the
    curvature's ratio to the scores' information), two draw sets with independent noise, and the
    log-likelihood −c/2 (φ − φ*)ᵀA(φ − φ*). Returns (trials, parameters at φ*, φ*, the standard
    errors A⁻¹ gives, N)."""
    n = 200
    trials = simulate({}, 20, seed=21)  # only its actions are read (σ_a's EM update)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    params = Parameters(
        SPEC,
        {k: v for k, v in centre.items() if k not in ("gain_v", "obs_noise_w")},
        SPEC.theta_centre(),
        0.05,
        torch.float32,
    )
    target = params.phi()
    gen = torch.Generator().manual_seed(0)
    u = torch.randn(n, 4, generator=gen, dtype=torch.float64)  # gain_v, obs_noise_w, ln σ_v, ln σ_w
    u = u - u.mean(0)
    info = u.T @ u

    def scores(model, trials, params, particles, gen_, options):
        d = params.phi() - target
        s = u - curvature * (info @ d) / n
        log_likelihood = -0.5 * curvature * d @ info @ d
        per_trial = log_likelihood.expand(n) / n
        second = per_trial.clone()
        second[0] += math.sqrt(2.0)  # the two filters' disagreement: a Monte Carlo variance of 1
        noisy = tuple(s + 0.05 * torch.randn(n, 4, generator=gen, dtype=torch.float64) for _ in range(2))
        return intervals.Filtered(per_trial, second, noisy)

    monkeypatch.setattr(refine_phase, "uncertainty_scores", scores)
    return trials, params, target, info.inverse().diagonal().sqrt(), n


def test_refinement_steps_to_the_maximum_the_intervals_scores_point_at(monkeypatch):
    """_refine on the scores of a known quadratic log-likelihood (_quadratic_scores): from 8
    standard errors off along gain_v it steps to within 2 of φ* and says so; from φ* it takes no
    step."""
    trials, params, target, se, n = _quadratic_scores(monkeypatch)
    params.set_phi(target + torch.tensor([8.0, 0.0, 0.0, 0.0], dtype=torch.float64) * se)
    start = SPEC.theta_dict(params.theta().detach())
    seen = []
    final, record, trace, landing_cov = refine_phase.refine(
        MODEL, trials, params, FitOptions(), None, 256, seen.append, None, first_iteration=5
    )
    assert record["from"] == start and record["particles"] == 256 and record["reached"]
    assert 1 <= record["steps"] <= 3
    assert len(record["score_statistic"]) == len(record["log_likelihood"]) == record["steps"] + 1
    assert record["score_statistic"][0] > 50 and record["score_statistic"][-1] < record["score_statistic"][0] / 10
    assert ((params.phi() - target).abs() < 2 * se).all()
    assert [e["iteration"] for e in trace] == list(range(5, 5 + record["steps"])) and seen == trace
    assert {e["phase"] for e in trace} == {"refine"} and trace[-1]["theta"] == SPEC.theta_dict(params.theta().detach())
    assert landing_cov.shape == (4, 4) and bool((landing_cov.diagonal() > 0).all())
    assert final.scores[0].shape == (n, 4)
    params.set_phi(target)
    _, record, trace, landing_cov = refine_phase.refine(MODEL, trials, params, FitOptions(), None, 256, None, None, 1)
    assert record is None and trace == [] and landing_cov is None and torch.allclose(params.phi(), target)


def test_refinement_undoes_a_step_that_lands_further_off_and_shortens_the_next(monkeypatch):
    """_refine where the scores' information is a third of the curvature (_quadratic_scores with
    c = 3): a full Newton step from 2 standard errors off lands 4 on the other side, 18 lower. It
    is undone, and the half-length steps after it close in on φ*."""
    trials, params, target, se, _ = _quadratic_scores(monkeypatch, curvature=3.0)
    params.set_phi(target + torch.tensor([2.0, 0.0, 0.0, 0.0], dtype=torch.float64) * se)  # steps inside the cap
    _, record, trace, _ = refine_phase.refine(
        MODEL, trials, params, FitOptions(refine_iterations=6), None, 256, None, None, 1
    )
    assert record["undone"] == 1 and trace[0]["undone"] and not any(e.get("undone") for e in trace[1:])
    assert record["log_likelihood"][1] < record["log_likelihood"][0] - 2  # the overshoot
    assert record["reached"] and ((params.phi() - target).abs() < 2 * se).all()
    # The steps kept raise the log-likelihood every time, so θ̂ is where it is highest.
    kept = [x for x, e in zip(record["log_likelihood"][1:], trace) if not e.get("undone")]
    assert kept == sorted(kept) and kept[-1] == max(record["log_likelihood"])
