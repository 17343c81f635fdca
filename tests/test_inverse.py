"""The inverse: action likelihood, particle filter, MCEM fit."""

import math

import numpy as np
import pytest
import torch

from models import belief as B
from models.bundle import load_bundle
from models.env import rollout, sample_starts
from models.features import belief_features
from models.inverse import FitCancelled, FitOptions, fit, parametric_bootstrap
from models.likelihood import (PolicyModel, action_log_prob, complete_log_likelihood, particle_filter,
                               systematic_resample)
from models.trials import Trials, from_rollout

ENS = load_bundle("default")
SPEC = ENS.spec
MODEL = PolicyModel(SPEC, ENS.actor, SPEC.world.dt)


def simulate(theta: dict, n: int, seed: int, action_noise: float = 0.05) -> Trials:
    gen = torch.Generator().manual_seed(seed)
    true = SPEC.theta_vector(theta)
    out = rollout(SPEC, ENS.policy(), true.expand(n, -1).clone(), sample_starts(SPEC, n, gen), gen,
                  action_noise=action_noise, record=True)
    return from_rollout(out.states, out.actions, out.steps, out.stopped)


def test_action_likelihood_is_a_censored_gaussian():
    mean = torch.tensor([[0.2, 0.95]])
    sigma = torch.tensor(0.1)
    # Interior: the Gaussian density.
    a = torch.tensor([[0.25, 0.9]])
    expected = sum(-0.5 * ((x - m) / 0.1) ** 2 - math.log(0.1) - 0.5 * math.log(2 * math.pi)
                   for x, m in zip([0.25, 0.9], [0.2, 0.95]))
    assert float(action_log_prob(a, mean, sigma)) == pytest.approx(expected, rel=1e-5)
    # Saturated joystick: the mass beyond the bound, not a density.
    sat = torch.tensor([[0.25, 1.0]])
    from scipy.stats import norm
    expected_sat = (-0.5 * 0.25 - math.log(0.1) - 0.5 * math.log(2 * math.pi)) + norm.logsf(1.0, 0.95, 0.1)
    assert float(action_log_prob(sat, mean, sigma)) == pytest.approx(expected_sat, rel=1e-4)


def test_systematic_resampling_follows_the_weights():
    log_w = torch.log(torch.tensor([[0.7, 0.2, 0.1, 0.0]]).clamp_min(1e-30)).expand(2000, -1)
    idx = systematic_resample(log_w, torch.Generator().manual_seed(0))
    counts = torch.bincount(idx.flatten(), minlength=4).double() / idx.numel()
    assert torch.allclose(counts, torch.tensor([0.7, 0.2, 0.1, 0.0], dtype=torch.float64), atol=0.01)
    assert int(counts[3]) == 0


@pytest.mark.parametrize("proposal", ["prior", "linearised"])
def test_particle_filter_marginal_matches_exact_integration(proposal):
    """A two-row trial: p(a_0, a_1 | s) = π(a_0|b_0) ∫ O(o_1|s_1) π(a_1|b_1(o_1)) do_1, by quadrature."""
    d = torch.float64
    model = PolicyModel(SPEC, ENS.actor.double(), SPEC.world.dt)
    theta = SPEC.theta_vector({"obs_noise_v": 0.4, "obs_noise_w": 0.3, "proc_noise_v": 0.5}, dtype=d)
    s0 = torch.tensor([-2.0, -0.5, 0.0, 0.0, 0.0], dtype=d)
    a0 = torch.tensor([0.9, 0.3], dtype=d)
    s1 = B.transition(s0, a0, torch.tensor(SPEC.world.gain_v, dtype=d), torch.tensor(SPEC.world.gain_w, dtype=d), 0.1)
    a1 = torch.tensor([0.8, 0.1], dtype=d)
    sigma = torch.tensor(0.08, dtype=d)
    trials = Trials(torch.stack((s0, s1)).unsqueeze(0), torch.stack((a0, a1)).unsqueeze(0),
                    torch.ones((1, 2), dtype=torch.bool), [1])
    params = B.AgentParams.from_theta(SPEC, theta)
    # Gauss–Hermite quadrature over o_1 = (v_1, w_1) + obs noise.
    x, w = np.polynomial.hermite_e.hermegauss(80)
    x, w = torch.tensor(x, dtype=d), torch.tensor(w / w.sum(), dtype=d)
    ov = s1[3] + params.obs_noise_v * x
    ow = s1[4] + params.obs_noise_w * x
    obs = torch.stack(torch.meshgrid(ov, ow, indexing="ij"), -1).reshape(-1, 2)
    weights = (w.unsqueeze(1) * w.unsqueeze(0)).reshape(-1)
    b0 = B.initial_belief(s0, SPEC)
    b1 = B.update(B.predict(B.Belief(b0.mean.expand(len(obs), 5), b0.cov.expand(len(obs), 5, 5)),
                            a0.expand(len(obs), 2), params, 0.1), obs, params)
    with torch.no_grad():
        lp0 = action_log_prob(a0, model.actor(belief_features(b0, torch.tensor(0), theta, SPEC)), sigma)
        lp1 = action_log_prob(a1.expand(len(obs), 2),
                              model.actor(belief_features(b1, torch.ones(len(obs)), theta.expand(len(obs), -1), SPEC)),
                              sigma)
    exact = float(lp0 + torch.logsumexp(lp1 + weights.log(), 0))
    pf = particle_filter(model, trials, theta, sigma, 20000, torch.Generator().manual_seed(0), proposal)
    assert float(pf.log_marginal[0]) == pytest.approx(exact, abs=0.02)
    ENS.actor.float()


def test_likelihood_peaks_near_the_true_parameter_along_slices():
    trials = simulate({"gain_v": 1.6, "goal_radius": 0.5}, 60, seed=1)
    sigma = torch.tensor(0.05)
    gen = torch.Generator().manual_seed(2)
    for name, values, true in (("gain_v", [1.2, 1.6, 2.0], 1.6), ("goal_radius", [0.3, 0.5, 0.8], 0.5)):
        lls = []
        for v in values:
            theta = SPEC.theta_vector({"gain_v": 1.6, "goal_radius": 0.5, name: v})
            lls.append(float(particle_filter(MODEL, trials, theta, sigma, 32, gen).log_marginal.sum()))
        assert int(np.argmax(lls)) == values.index(true), (name, lls)


def test_linearised_proposal_keeps_more_effective_particles():
    trials = simulate({"gain_v": 1.6}, 20, seed=9)
    theta, sigma = SPEC.theta_vector({"gain_v": 1.6}), torch.tensor(0.05)
    ess = {p: particle_filter(MODEL, trials, theta, sigma, 32, torch.Generator().manual_seed(1), p).ess[trials.mask]
           for p in ("prior", "linearised")}
    assert float(ess["linearised"].mean()) > float(ess["prior"].mean())


def test_complete_likelihood_sums_present_rows_only():
    trials = simulate({}, 4, seed=3)
    obs = torch.randn((4, 3, trials.states.shape[1], 2)) * 0.1 + trials.states[:, None, :, 3:5]
    per_step = complete_log_likelihood(MODEL, trials, SPEC.theta_centre(), torch.tensor(0.1), obs, per_step=True)
    assert torch.all(per_step[~trials.mask.unsqueeze(1).expand_as(per_step)] == 0)
    total = complete_log_likelihood(MODEL, trials, SPEC.theta_centre(), torch.tensor(0.1), obs)
    assert torch.allclose(total, per_step.sum(-1))


def _quick(**kw):
    return FitOptions(particles=16, max_iterations=kw.pop("max_iterations", 8), m_steps=5, lr=0.08, **kw)


def test_fit_recovers_a_believed_gain_and_keeps_fixed_parameters_fixed():
    true = {"gain_v": 1.5, "goal_radius": 0.6}
    trials = simulate(true, 80, seed=4)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k not in ("gain_v", "goal_radius")}
    seen = []
    res = fit(ENS, trials, _quick(fixed=fixed, seed=5), progress=seen.append)
    assert abs(res.theta["gain_v"] - 1.5) / 1.5 < 0.05
    assert abs(res.theta["goal_radius"] - 0.6) / 0.6 < 0.2
    for k, v in fixed.items():
        assert res.theta[k] == pytest.approx(v, rel=1e-6)
        assert all(e["theta"][k] == pytest.approx(v, rel=1e-6) for e in seen)
    assert res.free == ["gain_v", "goal_radius"] and set(res.intervals) == {"gain_v", "goal_radius"}
    lo, hi = res.intervals["gain_v"]
    assert lo < res.theta["gain_v"] < hi
    assert seen and seen[-1]["iteration"] == res.iterations
    assert math.isfinite(res.log_likelihood) and res.aic > -2 * res.log_likelihood


def test_out_of_box_values_are_refused():
    trials = simulate({}, 3, seed=6)
    with pytest.raises(ValueError, match="outside the prior box"):
        fit(ENS, trials, _quick(fixed={"gain_v": 10.0}))
    with pytest.raises(ValueError, match="outside the prior box"):
        fit(ENS, trials, _quick(start={"goal_radius": 0.01}))
    with pytest.raises(KeyError, match="unknown θ component"):
        fit(ENS, trials, _quick(fixed={"gain": 1.0}))


def test_fit_can_be_cancelled_between_iterations():
    trials = simulate({}, 5, seed=7)
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 2

    with pytest.raises(FitCancelled):
        fit(ENS, trials, _quick(max_iterations=10), should_cancel=cancel)


def test_bootstrap_in_processes_equals_in_process():
    """Replicates carry their own seeds: two worker processes give exactly the one-process result."""
    trials = simulate({"gain_v": 1.6}, 8, seed=11)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k != "gain_v"}
    options = _quick(fixed=fixed, seed=2, max_iterations=2)
    res = fit(ENS, trials, options)
    seen = []
    one = parametric_bootstrap(ENS, trials, res, 3, options, progress=seen.append)
    two = parametric_bootstrap(ENS, trials, res, 3, options, workers=2)
    assert [e["bootstrap_replicate"] for e in seen] == [1, 2, 3]
    assert one["intervals"] == two["intervals"] and one["std"] == two["std"]
    lo, hi = one["intervals"]["gain_v"]
    assert lo <= hi and one["std"]["gain_v"] > 0
    with pytest.raises(ValueError, match="at least 2"):
        parametric_bootstrap(ENS, trials, res, 1, options)
