"""The EKF belief: golden vectors, exact Jacobians, position updates from velocity observations,
consistency (NEES) and a symmetric positive definite covariance across the prior box."""

import json
import math
from pathlib import Path

import pytest
import torch
from scipy.stats import chi2

from models.task import belief as B
from models.task.spec import default_spec

GOLDEN = Path(__file__).resolve().parents[2] / "data" / "firefly_ekf_v1.json"
SPEC = default_spec()


def _golden_cases():
    return json.loads(GOLDEN.read_text())["cases"]


def _rel_err(got: torch.Tensor, expected) -> float:
    expected = torch.tensor(expected, dtype=torch.float64)
    scale = expected.abs().max().clamp_min(1e-300)
    return float((got.double() - expected).abs().max() / scale)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_reproduces_golden_vectors(dtype, tol):
    cases = _golden_cases()
    assert len(cases) == 24
    for case in cases:
        theta = SPEC.theta_vector(case["theta"], dtype=dtype)
        params = B.AgentParams.from_theta(SPEC, theta)
        belief = B.Belief(torch.tensor(case["mean"], dtype=dtype), torch.tensor(case["cov"], dtype=dtype))
        pred = B.predict(belief, torch.tensor(case["action"], dtype=dtype), params, case["dt"])
        post = B.update(pred, torch.tensor(case["observation"], dtype=dtype), params)
        exp = case["expected"]
        assert _rel_err(pred.mean, exp["predicted_mean"]) < tol
        assert _rel_err(pred.cov, exp["predicted_cov"]) < tol
        assert _rel_err(post.mean, exp["mean"]) < tol
        assert _rel_err(post.cov, exp["cov"]) < tol
        reward = B.stop_reward(post, theta[SPEC.index("goal_radius")], SPEC.reward_peak)
        # Values below the dtype's smallest normal number underflow to zero; that is exact enough.
        allowed = max(tol * abs(exp["stop_reward_after_update"]), torch.finfo(dtype).tiny)
        assert abs(float(reward) - exp["stop_reward_after_update"]) <= allowed


def test_golden_batched_equals_one_by_one():
    cases = _golden_cases()
    d = torch.float64
    theta = torch.stack([SPEC.theta_vector(c["theta"], dtype=d) for c in cases]).view(4, 6, -1)
    params = B.AgentParams.from_theta(SPEC, theta)
    belief = B.Belief(
        torch.tensor([c["mean"] for c in cases], dtype=d).view(4, 6, 5),
        torch.tensor([c["cov"] for c in cases], dtype=d).view(4, 6, 5, 5),
    )
    action = torch.tensor([c["action"] for c in cases], dtype=d).view(4, 6, 2)
    obs = torch.tensor([c["observation"] for c in cases], dtype=d).view(4, 6, 2)
    post = B.update(B.predict(belief, action, params, 0.1), obs, params)
    expected = torch.tensor([c["expected"]["cov"] for c in cases], dtype=d).view(4, 6, 5, 5)
    assert torch.allclose(post.cov, expected, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 1e-4)])
def test_closed_form_step_reproduces_golden_vectors(dtype, tol):
    """predict_update (the likelihood's elementwise step) equals predict → update on every case."""
    for case in _golden_cases():
        params = B.AgentParams.from_theta(SPEC, SPEC.theta_vector(case["theta"], dtype=dtype))
        belief = B.Belief(torch.tensor(case["mean"], dtype=dtype), torch.tensor(case["cov"], dtype=dtype))
        post = B.predict_update(
            belief,
            torch.tensor(case["action"], dtype=dtype),
            torch.tensor(case["observation"], dtype=dtype),
            params,
            case["dt"],
        )
        assert _rel_err(post.mean, case["expected"]["mean"]) < tol
        assert _rel_err(post.cov, case["expected"]["cov"]) < tol


def test_closed_form_step_tracks_general_filter_over_many_steps():
    gen = torch.Generator().manual_seed(3)
    d = torch.float64
    theta = SPEC.sample_theta((64,), gen).to(d)
    params = B.AgentParams.from_theta(SPEC, theta)
    general = fast = B.initial_belief(torch.zeros((64, 5), dtype=d), SPEC)
    for _ in range(200):
        action = torch.rand((64, 2), generator=gen, dtype=d) * 2 - 1
        obs = general.mean[:, B.V : B.W + 1] + torch.randn((64, 2), generator=gen, dtype=d) * 0.3
        general = B.update(B.predict(general, action, params, 0.1), obs, params)
        fast = B.predict_update(fast, action, obs, params, 0.1)
    assert torch.allclose(fast.mean, general.mean, rtol=1e-9, atol=1e-12)
    assert torch.allclose(fast.cov, general.cov, rtol=1e-9, atol=1e-12)
    assert torch.equal(fast.cov, fast.cov.transpose(-1, -2))


def test_jacobians_equal_autograd():
    gen = torch.Generator().manual_seed(0)
    d = torch.float64
    for _ in range(20):
        s = torch.randn(5, generator=gen, dtype=d) * 2
        a = torch.rand(2, generator=gen, dtype=d) * 2 - 1
        gv, gw = torch.tensor(1.7, dtype=d), torch.tensor(1.2, dtype=d)
        F, L = B.jacobians(s, a, gv, gw, 0.1)
        F_auto = torch.autograd.functional.jacobian(lambda x: B.transition(x, a, gv, gw, 0.1), s)
        L_auto = torch.autograd.functional.jacobian(
            lambda e: B.transition(s, a, gv, gw, 0.1, e), torch.zeros(2, dtype=d)
        )
        assert torch.allclose(F, F_auto, atol=1e-12)
        assert torch.allclose(L, L_auto, atol=1e-12)


def test_velocity_noise_enters_position_covariance_and_observations_update_position():
    d = torch.float64
    theta = SPEC.theta_vector({"proc_noise_v": 0.5, "obs_noise_v": 0.3}, dtype=d)
    params = B.AgentParams.from_theta(SPEC, theta)
    belief = B.initial_belief(torch.tensor([-2.0, 0.5, 0.2, 0.0, 0.0], dtype=d), SPEC)
    pred = B.predict(belief, torch.tensor([0.8, 0.1], dtype=d), params, 0.1)
    # Path integration: forward-velocity noise spreads into position, correlated with v.
    assert pred.cov[B.PX, B.PX] > 100 * belief.cov[B.PX, B.PX]
    assert abs(float(pred.cov[B.PX, B.V])) > 1e-3
    expected_obs = pred.mean[B.V : B.W + 1]
    faster = B.update(pred, expected_obs + torch.tensor([0.4, 0.0], dtype=d), params)
    same = B.update(pred, expected_obs, params)
    # A higher observed speed moves the believed position forward along the heading ...
    forward = torch.stack((torch.cos(pred.mean[B.H]), torch.sin(pred.mean[B.H])))
    assert float((faster.mean[:2] - same.mean[:2]) @ forward) > 1e-3
    # ... and any observation shrinks the position uncertainty.
    assert same.cov[B.PX, B.PX] < pred.cov[B.PX, B.PX]


def _nees(noise: dict, runs: int, steps: int, seed: int) -> torch.Tensor:
    """Normalised estimation error squared (steps, runs) of the true state under the belief, θ = φ."""
    d = torch.float64
    gen = torch.Generator().manual_seed(seed)
    theta = SPEC.theta_vector({"gain_v": 2.0, "gain_w": math.pi / 2, **noise}, dtype=d)
    params = B.AgentParams.from_theta(SPEC, theta.expand(runs, -1))
    state = torch.zeros((runs, 5), dtype=d)
    state[:, :2] = torch.randn((runs, 2), generator=gen, dtype=d)
    # The initial belief is the true state with a small covariance: draw the truth from it.
    belief = B.initial_belief(state, SPEC)
    state = state + torch.tensor(SPEC.initial_std, dtype=d) * torch.randn((runs, 5), generator=gen, dtype=d)
    q = torch.stack((params.proc_noise_v, params.proc_noise_w), -1)
    r = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
    nees = []
    for _ in range(steps):
        action = torch.rand((runs, 2), generator=gen, dtype=d) * 2 - 1
        eta = q * torch.randn((runs, 2), generator=gen, dtype=d)
        state = B.transition(state, action, params.gain_v, params.gain_w, 0.1, eta)
        obs = state[:, B.V : B.W + 1] + r * torch.randn((runs, 2), generator=gen, dtype=d)
        belief = B.update(B.predict(belief, action, params, 0.1), obs, params)
        err = (state - belief.mean).unsqueeze(-1)
        nees.append((err.transpose(-1, -2) @ torch.linalg.solve(belief.cov, err)).squeeze())
    return torch.stack(nees)


def test_filter_is_consistent_when_theta_equals_phi():
    """NEES averaged over runs lies within its 99% chi-square band at every step."""
    runs = 4000
    nees = _nees({"proc_noise_v": 0.3, "obs_noise_v": 0.2, "proc_noise_w": 0.03, "obs_noise_w": 0.03}, runs, 20, seed=1)
    lo, hi = chi2.ppf(0.005, 5 * runs) / runs, chi2.ppf(0.995, 5 * runs) / runs
    per_step = nees.mean(1)
    assert bool(((per_step >= lo) & (per_step <= hi)).all()), per_step


def test_filter_linearisation_error_stays_small_at_high_noise():
    """With large speed noise and heading uncertainty together the EKF's first-order treatment of
    their product makes it slightly overconfident (measured: ~2% excess NEES); bound it."""
    nees = _nees({"proc_noise_v": 0.3, "obs_noise_v": 0.2, "proc_noise_w": 0.1, "obs_noise_w": 0.1}, 4000, 20, seed=1)
    assert 4.8 < float(nees.mean()) < 5.0 * 1.05


def _general_step(belief, action, obs, params, dt):
    return B.update(B.predict(belief, action, params, dt), obs, params)


@pytest.mark.parametrize("step", [_general_step, B.predict_update], ids=["general", "closed-form"])
def test_covariance_stays_symmetric_positive_definite_float32(step):
    """10^4 consecutive random steps in float32, θ drawn across the whole prior box (corners included)."""
    gen = torch.Generator().manual_seed(2)
    n, steps = 128, 10_000
    theta = SPEC.sample_theta((n,), gen)
    low, high = SPEC.theta_bounds()
    corners = torch.rand((32, SPEC.theta_dim), generator=gen) < 0.5
    theta[:32] = torch.where(corners, low, high)
    params = B.AgentParams.from_theta(SPEC, theta)
    belief = B.initial_belief(torch.zeros((n, 5)), SPEC)
    for t in range(steps):
        action = torch.rand((n, 2), generator=gen) * 2 - 1
        obs = belief.mean[:, B.V : B.W + 1] + torch.randn((n, 2), generator=gen) * 0.5
        belief = step(belief, action, obs, params, 0.1)
        P = belief.cov
        assert torch.equal(P, P.transpose(-1, -2))
        if t % 10 == 0 or t == steps - 1:
            assert torch.isfinite(P).all()
            # Cholesky in float32 itself: what a float32 consumer of P would need.
            assert bool((torch.linalg.cholesky_ex(P).info == 0).all()), f"not PD at step {t}"


def test_stop_reward_matches_definition():
    d = torch.float64
    cov = torch.diag(torch.tensor([0.04, 0.09, 0.01, 0.01, 0.01], dtype=d))
    cov[0, 1] = cov[1, 0] = 0.02
    belief = B.Belief(torch.tensor([0.3, -0.2, 0.0, 0.0, 0.0], dtype=d), cov)
    r = torch.tensor(0.6, dtype=d)
    R = (r / 2) ** 2 * torch.eye(2, dtype=d)
    S = cov[:2, :2] + R
    mu = belief.mean[:2]
    expected = 10 * torch.sqrt(torch.det(R) / torch.det(S)) * torch.exp(-0.5 * mu @ torch.linalg.solve(S, mu))
    assert torch.allclose(B.stop_reward(belief, r, 10.0), expected, rtol=1e-12)
    # More certainty on target → more expected reward.
    sure = B.Belief(torch.zeros(5, dtype=d), 1e-8 * torch.eye(5, dtype=d))
    assert float(B.stop_reward(sure, r, 10.0)) == pytest.approx(10.0, rel=1e-6)
