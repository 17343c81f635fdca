"""The inverse: action likelihood, particle filter, MCEM fit."""

import copy
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from models.task import belief as B
from models.agent.bundle import load_bundle
from models.task.env import rollout, sample_starts
from models.task.features import belief_features, belief_part
from models.inference import FitCancelled, FitOptions, FitResult, fit, parametric_bootstrap
from models.inference import (diagnostics, em as em_phase, filtering, intervals, likelihood, options as fit_options,
                              particle_filter as pf_module, refine as refine_phase, scoring as scoring_phase)
from models.inference.em import Run
from models.inference.intervals import laplace
from models.inference.parameters import Parameters
from models.inference.scores import score_draws, score_statistic, trial_scores
from models.inference.sensory import sensory_check, sensory_twins
import models.agent.networks as networks
from models.inference.likelihood import backward_in_chunks, complete_log_likelihood, draw_chunks, standardised_noise
from models.inference.particle_filter import boosted_particle_filter, particle_filter, systematic_resample
from models.inference.policy import PolicyModel, action_log_prob, policy_mean
from models.data.trials import Trials, from_rollout

ENS = load_bundle("single")  # the one-network mechanics; the ensemble's have tests of their own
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


def _two_row_case():
    """A two-row trial whose marginal p(a_0, a_1 | s; θ) = π(a_0|b_0) ∫ O(o_1|s_1) π(a_1|b_1(o_1)) do_1
    can be integrated by quadrature. Returns (model, trials, θ, σ_a, exact: θ, σ_a → ln p)."""
    d = torch.float64
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    theta = SPEC.theta_vector({"obs_noise_v": 0.4, "obs_noise_w": 0.3, "proc_noise_v": 0.5}, dtype=d)
    s0 = torch.tensor([-2.0, -0.5, 0.0, 0.0, 0.0], dtype=d)
    a0 = torch.tensor([0.9, 0.3], dtype=d)
    s1 = B.transition(s0, a0, torch.tensor(SPEC.world.gain_v, dtype=d), torch.tensor(SPEC.world.gain_w, dtype=d), 0.1)
    a1 = torch.tensor([0.8, 0.1], dtype=d)
    trials = Trials(torch.stack((s0, s1)).unsqueeze(0), torch.stack((a0, a1)).unsqueeze(0),
                    torch.ones((1, 2), dtype=torch.bool), [1])
    x, w = np.polynomial.hermite_e.hermegauss(80)  # Gauss–Hermite over o_1 = (v_1, w_1) + obs noise
    x, w = torch.tensor(x, dtype=d), torch.tensor(w / w.sum(), dtype=d)
    weights = (w.unsqueeze(1) * w.unsqueeze(0)).reshape(-1)

    grid = torch.stack(torch.meshgrid(x, x, indexing="ij"), -1).reshape(-1, 2)

    @torch.no_grad()
    def exact(theta, sigma, noise=None):
        """By quadrature; or, given standardised noise draws (M, 2), their plain Monte Carlo average."""
        params = B.AgentParams.from_theta(SPEC, theta)
        nodes, log_w = (grid, weights.log()) if noise is None else (noise, torch.full((len(noise),), -math.log(len(noise)), dtype=d))
        obs = s1[3:5] + torch.stack((params.obs_noise_v, params.obs_noise_w), -1) * nodes
        b0 = B.initial_belief(s0, SPEC)
        b1 = B.update(B.predict(B.Belief(b0.mean.expand(len(obs), 5), b0.cov.expand(len(obs), 5, 5)),
                                a0.expand(len(obs), 2), params, 0.1), obs, params)
        lp0 = action_log_prob(a0, model.actor(belief_features(b0, torch.tensor(0), theta, SPEC)), sigma)
        features = belief_features(b1, torch.ones(len(obs)), theta.expand(len(obs), -1), SPEC)
        lp1 = action_log_prob(a1.expand(len(obs), 2), model.actor(features), sigma)
        return float(lp0 + torch.logsumexp(lp1 + log_w, 0))

    return model, trials, theta, torch.tensor(0.08, dtype=d), exact


@pytest.mark.parametrize("proposal", ["prior", "linearised", "linearised-projected"])
def test_particle_filter_marginal_matches_exact_integration(proposal, monkeypatch):
    model, trials, theta, sigma, exact = _two_row_case()
    if proposal == "linearised-projected":  # μ* from a projected actor (see _proposal_model) even on one row
        monkeypatch.setattr(pf_module, "PROPOSAL_MIN_ROWS", 0)
        monkeypatch.setattr(pf_module, "PROPOSAL_RANK", 4)
        proposal = "linearised"
    pf = particle_filter(model, trials, theta, sigma, 20000, torch.Generator().manual_seed(0), proposal)
    assert float(pf.log_marginal[0]) == pytest.approx(exact(theta, sigma), abs=0.02)


def test_posterior_draws_give_the_exact_marginal_score():
    """Fisher identity, as the fit uses it: the posterior mean over the filter's draws of the
    complete-data score (draws as standardised noise) is the derivative of the marginal.

    The reference derivative is a central difference of the marginal integrated over 10⁵ fixed
    noise draws (the ReLU actor makes the integrand kinked, and quadrature's derivative converges
    too slowly: 80 to 300 nodes move it by 8 %)."""
    model, trials, theta, sigma, integral = _two_row_case()
    draws = torch.randn((100_000, 2), generator=torch.Generator().manual_seed(4), dtype=torch.float64)

    def exact(theta, sigma):
        return integral(theta, sigma, draws)

    pf = particle_filter(model, trials, theta, sigma, 20000, torch.Generator().manual_seed(3))
    params = Parameters(SPEC, {}, theta, float(sigma), torch.float64)
    # d/dφ (ln θ for log-uniform components, then ln σ_a) on all the draws, and on every 8th line
    # (score_lines), which estimates the same
    scores = [trial_scores(model, trials, params, obs)[0]
              for obs in (pf.obs, score_draws(pf.obs, 2500, torch.Generator().manual_seed(5)))]
    h = 1e-4
    for name in ("gain_v", "proc_noise_v", "obs_noise_v", "obs_noise_w", "goal_radius"):
        i = SPEC.index(name)
        step = torch.zeros_like(theta)
        step[i] = h
        up, down = (theta * torch.exp(step), theta * torch.exp(-step)) if SPEC.theta[i].log else (theta + step, theta - step)
        numeric = (exact(up, sigma) - exact(down, sigma)) / (2 * h)
        for score in scores:
            assert float(score[i]) == pytest.approx(numeric, rel=0.03, abs=0.01), name
    numeric = (exact(theta, sigma * math.exp(h)) - exact(theta, sigma * math.exp(-h))) / (2 * h)
    for score in scores:
        assert float(score[-2:].sum()) == pytest.approx(numeric, rel=0.03, abs=0.01)  # both channels


def test_score_draws_are_a_systematic_sample_of_the_lines():
    """Fewer lines for the scores (score_lines): every k-th of each trial's lines from its own
    random offset where k divides L, and in general a systematic sample that keeps each line with
    probability lines / L. All of them where lines is 0 or at least L."""
    n = 4000

    def lines_of(L):  # draws whose every value is its line's index
        return torch.arange(L, dtype=torch.float64).view(1, L, 1, 1).expand(n, L, 3, 2).clone()

    obs = lines_of(8)
    assert score_draws(obs, 0, torch.Generator()) is obs and score_draws(obs, 8, torch.Generator()) is obs
    kept = score_draws(obs, 2, torch.Generator().manual_seed(1))
    assert kept.shape == (n, 2, 3, 2) and torch.equal(kept, kept[:, :, :1].expand_as(kept))
    offset = kept[:, 0, 0, 0]
    assert torch.equal(kept[:, 1, 0, 0], offset + 4)
    counts = torch.bincount(offset.long(), minlength=4)
    assert len(counts) == 4 and int(counts.min()) > 900 and int(counts.max()) < 1100  # uniform: 1000 ± 3.6 sd
    kept = score_draws(lines_of(10), 4, torch.Generator().manual_seed(2))[:, :, 0, 0].long()  # 10 lines, 4 kept
    assert bool((kept[:, 1:] > kept[:, :-1]).all())  # distinct, in order
    counts = torch.bincount(kept.reshape(-1), minlength=10)
    assert len(counts) == 10 and int(counts.min()) > 1500 and int(counts.max()) < 1700  # each 0.4 × 4000 ± 3.2 sd


def test_noise_parameterised_draws_leave_out_only_the_observation_density():
    """complete_log_likelihood(ε, noise=True) = complete_log_likelihood(o) − Σ_t ln O(o_t | s_t; θ)."""
    trials = simulate({}, 5, seed=12)
    theta = SPEC.theta_vector({"obs_noise_v": 0.3, "obs_noise_w": 0.2})
    obs = torch.randn((5, 3, trials.states.shape[1], 2)) * 0.2 + trials.states[:, None, :, 3:5]
    eps = standardised_noise(MODEL, trials, theta, obs)
    std = torch.tensor([0.3, 0.2])
    z = (obs - trials.states[:, None, :, 3:5]) / std
    log_obs = (-0.5 * z * z - torch.log(std) - 0.5 * math.log(2 * math.pi)).sum(-1)[..., 1:]
    log_obs = (log_obs * trials.mask[:, None, 1:]).sum(-1)
    full = complete_log_likelihood(MODEL, trials, theta, torch.tensor(0.1), obs)
    policy_only = complete_log_likelihood(MODEL, trials, theta, torch.tensor(0.1), eps, noise=True)
    assert torch.allclose(policy_only, full - log_obs, rtol=1e-4, atol=1e-3)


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


def test_projected_actor_acts_as_the_actor_on_beliefs_around_its_rows():
    """Actor.projected, fitted to the beliefs along recorded trajectories with o_t the recorded
    velocities (as the filter's proposal fits it), gives nearly the actor's actions on beliefs
    from noisy observations around them: the particles' beliefs."""
    trials = simulate({"gain_w": 1.3, "obs_noise_v": 0.4}, 60, seed=3)
    theta = SPEC.theta_vector({"gain_w": 1.3, "obs_noise_v": 0.4})
    params = B.AgentParams.from_theta(SPEC, theta.view(1, 1, -1))
    unit = SPEC.theta_to_unit(theta).view(1, 1, -1)
    gen = torch.Generator().manual_seed(0)

    def beliefs(particles: int, noisy: bool):
        """belief_part rows along every trial for `particles` observation sequences each."""
        n = trials.n
        belief = B.PoseBelief(*(x.expand(n, particles, x.shape[-1]) for x in
                                B.PoseBelief.from_belief(B.initial_belief(trials.states[:, 0].unsqueeze(1), SPEC))))
        std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
        rows = []
        for t in range(1, trials.mask.shape[1]):
            o = trials.states[:, t, B.V:B.W + 1].unsqueeze(1).expand(n, particles, 2)
            if noisy:
                o = o + std * torch.randn((n, particles, 2), generator=gen)
            belief = B.predict_update_pose(belief, trials.actions[:, t - 1].unsqueeze(1), o, params, MODEL.dt)
            rows.append(belief_part(belief, t, SPEC)[trials.mask[:, t]].reshape(-1, 14))
        return torch.cat(rows)

    projected = ENS.actor.projected(beliefs(1, noisy=False), unit[0], 32)
    second = projected.net[2]
    assert [layer.weight.shape for layer in second] == [(32, 256), (256, 32)]
    assert isinstance(ENS.actor.net[2], torch.nn.Linear)  # the actor itself is untouched
    around = beliefs(8, noisy=True)
    error = (projected.forward_split(around, unit[0]) - ENS.actor.forward_split(around, unit[0])).abs()
    # (Measured: 0.0005 and 0.010 here.) σ_a is 0.05 in the benchmarks: a proposal this close keeps
    # the exact actor's effective sample size.
    assert float(error.median()) < 0.002 and float(error.quantile(0.99)) < 0.02


def test_projected_proposal_keeps_the_effective_particles(monkeypatch):
    trials = simulate({"gain_v": 1.6, "obs_noise_w": 0.3}, 40, seed=4)
    theta, sigma = SPEC.theta_vector({"gain_v": 1.6, "obs_noise_w": 0.3}), torch.tensor(0.05)
    ess, default = {}, pf_module.PROPOSAL_RANK
    for rank in (0, default):
        monkeypatch.setattr(pf_module, "PROPOSAL_RANK", rank)
        ess[rank] = float(particle_filter(MODEL, trials, theta, sigma, 32, torch.Generator().manual_seed(1)
                                          ).ess[trials.mask].mean())
    assert ess[default] > 0.97 * ess[0]


def test_proposal_mean_action_is_computed_once_per_distinct_ancestor(monkeypatch):
    """μ* from the resampled particles' distinct ancestors equals the actor on every particle, and
    the actor sees one row per distinct ancestor (6 of 3 × 4 particles here)."""
    trials = simulate({}, 3, seed=2)
    theta = SPEC.theta_centre()
    params = B.AgentParams.from_theta(SPEC, theta.view(1, 1, -1))
    unit = SPEC.theta_to_unit(theta).view(1, 1, -1)
    start = B.PoseBelief.from_belief(B.initial_belief(trials.states[:, 0].unsqueeze(1), SPEC))
    prev_action = trials.actions[:, 0].unsqueeze(1)
    spread = torch.randn((3, 4, 2), generator=torch.Generator().manual_seed(0)) * 0.1
    before = B.predict_update_pose(B.PoseBelief(*(x.expand(3, 4, -1) for x in start)), prev_action,
                                   trials.states[:, 1, B.V:B.W + 1].unsqueeze(1) + spread, params, MODEL.dt)
    parents = torch.tensor([[0, 0, 2, 3], [1, 1, 1, 1], [0, 2, 2, 2]])
    belief = B.PoseBelief(*(torch.gather(x, 1, parents.unsqueeze(-1).expand(-1, -1, x.shape[-1])) for x in before))
    obs = trials.states[:, 2, B.V:B.W + 1].unsqueeze(1)  # (3, 1, 2)
    rows = []
    forward_split = MODEL.actor.forward_split
    monkeypatch.setattr(MODEL.actor, "forward_split", lambda b, u: rows.append(b.shape[:-1]) or forward_split(b, u))
    mu = pf_module.distinct_prior_action(MODEL, belief, parents, prev_action, 2, unit, params, obs)
    assert rows == [(6, 1)]
    monkeypatch.undo()
    expected = policy_mean(MODEL, B.predict_update_pose(belief, prev_action, obs.expand(3, 4, 2), params, MODEL.dt),
                            2, unit)
    assert mu.shape == (3, 4, 2) and torch.allclose(mu, expected, atol=1e-6)


def test_boosted_filter_refilters_the_trials_it_loses_with_more_particles():
    trials = simulate({"gain_v": 1.6, "goal_radius": 0.5}, 40, seed=5)
    theta, sigma, L = SPEC.theta_vector({"gain_v": 1.6, "goal_radius": 0.5}), torch.tensor(0.05), 16
    plain = particle_filter(MODEL, trials, theta, sigma, L, torch.Generator().manual_seed(1))
    min_ess = plain.ess.masked_fill(~trials.mask, math.inf).amin(1)
    below = float(min_ess.quantile(0.2))  # the worst fifth of the trials count as lost
    boosted = boosted_particle_filter(MODEL, trials, theta, sigma, L, torch.Generator().manual_seed(1), boost=8,
                                      below=below)
    hard = min_ess < below
    assert 0 < int(hard.sum()) < trials.n  # some trials lost, not all: otherwise this tests nothing
    assert boosted.particles.tolist() == [8 * L if h else L for h in hard.tolist()]
    # The others are the first filter's, untouched; the shapes are the plain filter's.
    assert torch.equal(boosted.log_marginal[~hard], plain.log_marginal[~hard])
    assert torch.equal(boosted.obs[~hard], plain.obs[~hard])
    assert boosted.obs.shape == plain.obs.shape and boosted.ess.shape == plain.ess.shape
    padding = ~trials.mask[hard].unsqueeze(1).unsqueeze(-1).expand(-1, L, -1, 2)
    assert torch.all(boosted.obs[hard][padding] == 0)
    # And the lost trials' log-marginal is nearer a 512-particle filter's (here 5.8 against 15 off).
    lost = trials.subset(torch.nonzero(hard).squeeze(1)).trimmed()
    reference = particle_filter(MODEL, lost, theta, sigma, 512, torch.Generator().manual_seed(2)).log_marginal
    assert float((reference - boosted.log_marginal[hard]).abs().sum()) < 0.5 * float(
        (reference - plain.log_marginal[hard]).abs().sum())


def test_actor_gives_the_same_actions_however_its_rows_are_batched():
    # forward_split: the θ share of the first layer as a bias, inside the matmul for one shared θ,
    # and chunked rows with ReLU in place when no gradient is wanted (chunks of 7: a ragged last one).
    gen = torch.Generator().manual_seed(0)
    part = torch.randn((5, 6, 14), generator=gen)
    shared = SPEC.theta_to_unit(SPEC.theta_centre()).expand(1, 1, -1)
    per_trial = torch.rand((5, 1, SPEC.theta_dim), generator=gen) * 2 - 1
    for theta_unit in (shared, per_trial):
        whole = ENS.actor(torch.cat((part, theta_unit.expand(5, 6, -1)), -1)).detach()
        with torch.no_grad():
            chunked = ENS.actor.forward_split(part, theta_unit, chunk_rows=7)
        assert chunked.shape == (5, 6, 2)
        assert torch.allclose(chunked, whole, atol=1e-6)
        assert torch.allclose(ENS.actor.forward_split(part, theta_unit), whole, atol=1e-6)


@pytest.mark.parametrize("mixed_max", [0, 96, 256])
def test_grouped_actor_gives_the_same_actions_as_the_plain_one(mixed_max, monkeypatch):
    # forward_grouped folds each group's always-positive first-layer units into one matrix; groups
    # with more than GROUPED_MIXED_MAX mixed units take the plain product (0: all of them; 256:
    # none). Groups of close rows (a trial's particles) and of spread ones, chunks of 3 groups (a
    # ragged last one), one θ for all and one per group.
    monkeypatch.setattr(networks, "GROUPED_MIXED_MAX", mixed_max)
    folded = []
    fold = ENS.actor._folded_second
    monkeypatch.setattr(ENS.actor, "_folded_second", lambda *a: folded.append(a[0].shape[0]) or fold(*a))
    gen = torch.Generator().manual_seed(0)
    centre = torch.rand((7, 1, 14), generator=gen) * 2 - 1
    spread = torch.tensor([0.01, 0.01, 0.03, 0.03, 0.1, 1.0, 3.0]).view(7, 1, 1)
    part = centre + spread * torch.randn((7, 40, 14), generator=gen)
    shared = SPEC.theta_to_unit(SPEC.theta_centre()).expand(1, 1, -1)
    per_group = torch.rand((7, 1, SPEC.theta_dim), generator=gen) * 2 - 1
    first = ENS.actor.net[0]
    expected = 0
    for theta_unit in (shared, per_group):
        whole = ENS.actor(torch.cat((part, theta_unit.expand(7, 40, -1)), -1)).detach()
        grouped = ENS.actor.forward_grouped(part, theta_unit, chunk_rows=3 * 40)
        assert grouped.shape == (7, 40, 2)
        assert torch.allclose(grouped, whole, atol=1e-5)
        u = part @ first.weight[:, :14].T + theta_unit @ first.weight[:, 14:].T + first.bias  # (7, 40, 256)
        mixed = ((u > 0).any(1) & (u <= 0).any(1)).sum(1)  # (7,)
        if mixed_max == 96:  # the close groups fold and the widest do not: both paths, in one chunk
            assert 0 < int((mixed <= 96).sum()) < 7 and bool(mixed[-1] > 96)
        expected += int((mixed <= mixed_max).sum())
    assert sum(folded) == expected


def test_complete_likelihood_sums_present_rows_only():
    trials = simulate({}, 4, seed=3)
    obs = torch.randn((4, 3, trials.states.shape[1], 2)) * 0.1 + trials.states[:, None, :, 3:5]
    per_step = complete_log_likelihood(MODEL, trials, SPEC.theta_centre(), torch.tensor(0.1), obs, per_step=True)
    assert torch.all(per_step[~trials.mask.unsqueeze(1).expand_as(per_step)] == 0)
    total = complete_log_likelihood(MODEL, trials, SPEC.theta_centre(), torch.tensor(0.1), obs)
    assert torch.allclose(total, per_step.sum(-1))


def test_draws_sharing_their_history_score_as_if_each_were_evaluated_alone():
    """The likelihood evaluates each distinct prefix o_{1:t} once (the filter's draws share early
    history); values and θ-gradients equal evaluating every draw on its own."""
    d = torch.float64  # exact to rounding: the batches differ, so float32 sums would differ in the 4th digit
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    trials = simulate({"gain_v": 1.6}, 6, seed=21).to(dtype=d)
    theta, sigma, L = SPEC.theta_vector({"gain_v": 1.6}, dtype=d), torch.tensor(0.05, dtype=d), 16
    draws = particle_filter(model, trials, theta, sigma, L, torch.Generator().manual_seed(3)).obs
    distinct_first = [len(torch.unique(draws[n, :, 1, 0])) for n in range(trials.n)]
    assert min(distinct_first) < L  # the draws do share history: otherwise this tests nothing
    # And two draws that agree from row 2 on but not at row 1: equal o_t, different prefixes.
    other = (draws[:, :, 1, 0] != draws[:, :1, 1, 0]).double().argmax(1)  # a draw whose o_1 differs from draw 0's
    assert bool((other > 0).any())
    for n, j in enumerate(other.tolist()):
        draws[n, j, 2:] = draws[n, 0, 2:]
    for noise in (False, True):
        obs = standardised_noise(model, trials, theta, draws) if noise else draws
        outputs = []
        for parts in ([obs], list(obs.split(1, dim=1))):
            th = theta.clone().requires_grad_(True)
            per_step = torch.cat([complete_log_likelihood(model, trials, th, sigma, o, per_step=True, noise=noise)
                                  for o in parts], 1)
            per_step.sum().backward()
            outputs.append((per_step.detach(), th.grad))
        (together, g_together), (alone, g_alone) = outputs
        assert torch.allclose(together, alone, rtol=1e-10, atol=1e-10)
        assert torch.allclose(g_together, g_alone, rtol=1e-9, atol=1e-9)


def test_actor_passes_over_many_rows_equal_one_pass_per_row(monkeypatch):
    """complete_log_likelihood runs the belief recursion row by row and the actor over the pending
    rows' nodes at once (likelihood.ACTOR_ROWS at a time): values and gradients, θ per trial
    included, equal one actor pass per row, whether the batch holds every row or a few."""
    d = torch.float64
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    trials = simulate({"gain_w": 1.2}, 7, seed=23).to(dtype=d)
    theta = SPEC.theta_vector({"gain_w": 1.2}, dtype=d)
    sigma = torch.tensor(0.05, dtype=d)
    obs = particle_filter(model, trials, theta, sigma, 8, torch.Generator().manual_seed(5)).obs
    per_trial = theta.expand(trials.n, -1) * torch.linspace(0.95, 1.05, trials.n, dtype=d).unsqueeze(1)
    outputs = {}
    for rows in (1, 40, 10 ** 9):  # a pass per row, a few rows per pass, all rows in one pass
        monkeypatch.setattr(likelihood, "ACTOR_ROWS", rows)
        th = per_trial.clone().requires_grad_(True)
        sg = sigma.clone().requires_grad_(True)
        per_step = complete_log_likelihood(model, trials, th, sg, obs, per_step=True)
        torch.autograd.backward(per_step.sum())
        outputs[rows] = (per_step.detach(), th.grad, sg.grad)
    for rows in (40, 10 ** 9):
        for a, b in zip(outputs[1], outputs[rows]):
            assert torch.allclose(a, b, rtol=1e-10, atol=1e-10)
    assert bool((outputs[1][0][trials.mask.unsqueeze(1).expand_as(outputs[1][0])] != 0).all())


def test_chunked_backward_on_prebuilt_trees_equals_one_backward_of_the_whole_sum():
    """An M-step's gradient steps run on draw_chunks (trials in chunks, each with its prefix tree
    built once): repeated, they accumulate the gradient of the whole sum, every time the same."""
    d = torch.float64
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    trials = simulate({"obs_noise_v": 0.3}, 9, seed=22).to(dtype=d)
    theta, sigma, L = SPEC.theta_vector({"obs_noise_v": 0.3}, dtype=d), torch.tensor(0.05, dtype=d), 8
    eps = standardised_noise(model, trials, theta, particle_filter(model, trials, theta, sigma, L,
                                                                   torch.Generator().manual_seed(4)).obs)
    chunks = draw_chunks(trials, eps, chunk_rows=3 * L)
    assert len(chunks) == 3 and sorted(sum((c.trials.ids for c in chunks), [])) == sorted(trials.ids)
    th = theta.clone().requires_grad_(True)
    whole = complete_log_likelihood(model, trials, th, sigma, eps, noise=True).mean(1).sum()
    (expected,) = torch.autograd.grad(0.5 * whole, th)
    grads = []
    for _ in range(2):  # the trees are reused: the second pass must see the same draws
        th.grad = None
        total = backward_in_chunks(model, chunks, lambda: th, lambda: sigma, 0.5, noise=True)
        grads.append(th.grad.clone())
        assert total == pytest.approx(float(whole), rel=1e-12)
    assert torch.allclose(grads[0], expected, rtol=1e-10, atol=1e-10)
    assert torch.equal(grads[0], grads[1])


def _quick(**kw):
    """A small fit: the classical EM from one start unless told otherwise (scoring, where asked for,
    on 4 × EM's particles: the suite's budget, not the default's 8 ×)."""
    kw = {"optimizer": "adam", "starts": 1, "scoring_particles": 64, **kw}
    return FitOptions.of(particles=16, max_iterations=kw.pop("max_iterations", 8), m_steps=5, lr=0.08, **kw)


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
    assert res.log_likelihood_se is not None and res.log_likelihood_se > 0  # the intervals' two filters


def test_the_log_likelihoods_monte_carlo_error_is_that_of_independent_filters():
    """Filtered.variance, from two filters' per-trial disagreement, is the variance of a
    filter's summed log-likelihood: over 30 pairs of filters at one θ (40 trials, 16 particles) its
    mean is within the sampling error of the sums' own variance across the 30 first filters."""
    trials = simulate({"gain_v": 1.5}, 40, seed=31)
    params = Parameters(SPEC, {}, SPEC.theta_vector({"gain_v": 1.5}), 0.05, trials.states.dtype)
    options = FitOptions.of(boost=1)
    gen = torch.Generator().manual_seed(4)
    sums, paired = [], []
    for _ in range(30):
        filtered = intervals.uncertainty_scores(MODEL, trials, params, 16, gen, options)
        sums.append(float(filtered.per_trial.double().sum()))
        paired.append(filtered.variance())
    empirical = float(torch.tensor(sums, dtype=torch.float64).var())
    assert 0.55 < (sum(paired) / len(paired)) / empirical < 1.8


def test_scoring_continues_em_and_reports_its_monte_carlo_error():
    """optimizer="scoring": EM first, then scoring; the Monte Carlo share of each standard error is
    reported and counted in it, and the score at the estimate says how far the maximum is."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k not in true}
    res = fit(ENS, trials, _quick(fixed=fixed, seed=6, max_iterations=8, optimizer="scoring"))  # EM finds the basin
    phases = [e["phase"] for e in res.trace]
    assert phases[0] == "em" and phases[-1] == "scoring"
    steps = [e["step"] for e in res.trace if e["phase"] == "scoring"]  # what the progress line counts
    assert steps == list(range(1, len(steps) + 1)) and len(steps) <= FitOptions().tuning.scoring_iterations
    assert [e["iteration"] for e in res.trace] == list(range(1, len(res.trace) + 1))
    assert abs(res.theta["gain_v"] - 1.5) / 1.5 < 0.05
    for name in true:
        assert 0 < res.monte_carlo_errors[name] < res.std_errors[name]
    # The score at the estimate: small here (θ̂ is the maximum plus the Monte Carlo error of its
    # averaged landings, a fraction of a standard error per parameter, which the statistic's own sd
    # does not count), and from an estimate left far off (one EM iteration from gain_v 2.5) large,
    # with a Newton step back towards the truth.
    far = fit(ENS, trials, _quick(fixed=fixed, seed=6, max_iterations=1, start={**centre, "gain_v": 2.5},
                                  refine_iterations=0))
    near, off = res.score_at_estimate, far.score_at_estimate
    assert res.refinement is None and far.refinement is None  # at its maximum; refinement off
    assert set(near["newton_step"]) == {"gain_v", "obs_noise_w", "log sigma_v", "log sigma_w"}
    assert near["particles"] == 16 * 16  # the intervals' filters: 16 × particles by default
    assert near["score_statistic"] < 3 * len(near["newton_step"]) + 3 * near["score_statistic_sd"]
    # The Newton step has Monte Carlo noise of its own: over seeds 0–9 of this fit its largest
    # component was 0.5–3.4 standard errors (mean 1.7).
    assert max(abs(x) for x in near["newton_step_over_se"].values()) < 4
    assert far.theta["gain_v"] > 2.0 and off["score_statistic"] > 10 * max(1.0, off["score_statistic_sd"])
    assert off["score_statistic"] > 5 * near["score_statistic"]
    assert off["newton_step"]["gain_v"] < 0  # short (far off, the information is inflated by the misfit)
    assert any("not at the maximum" in w for w in far.warnings)
    assert not any("not at the maximum" in w for w in res.warnings)
    # With the refinement on (the default) the same fit goes on by scoring steps on the intervals'
    # filters (_refine; too far off here to land in 3) and reports them.
    refined = fit(ENS, trials, _quick(fixed=fixed, seed=6, max_iterations=1, start={**centre, "gain_v": 2.5}))
    record = refined.refinement
    assert record["from"] == far.theta and record["steps"] == 3 and not record["reached"]
    assert any("did not reach the maximum" in w or "not at the maximum" in w for w in refined.warnings)
    assert [e["phase"] for e in refined.trace] == [e["phase"] for e in far.trace] + ["refine"] * record["steps"]
    assert [e["iteration"] for e in refined.trace] == list(range(1, refined.iterations + 1))
    assert refined.trace[-1]["theta"] == refined.theta
    assert record["score_statistic"][-1] == refined.score_at_estimate["score_statistic"]
    assert record["log_likelihood"][-1] == refined.log_likelihood


def test_intervals_widen_by_the_distance_to_the_maximum_their_scores_see_beyond_their_noise():
    """laplace: where the intervals' scores put the maximum further from θ̂ than their Monte Carlo
    noise explains (Newton step δ, its sd σ), b² = δ² − σ² joins each variance, so the interval
    covers the maximum they point at; at the maximum (the scores' sum only Monte Carlo noise) the
    intervals stay as they were, within a few per cent."""
    centre = SPEC.theta_dict(SPEC.theta_centre())
    free = ("gain_v", "obs_noise_w")
    fixed = {k: v for k, v in centre.items() if k not in free}
    params = Parameters(SPEC, fixed, SPEC.theta_centre(torch.float64), 0.1, torch.float64)
    model = SimpleNamespace(spec=SPEC)
    gen = torch.Generator().manual_seed(3)
    n = 500
    signal = 2.0 * torch.randn((n, 4), generator=gen, dtype=torch.float64)  # gain_v, obs_noise_w, ln σ_v, ln σ_w
    signal = signal - signal.mean(0)  # Σ s_n = 0: θ̂ is the maximum
    noise = [0.5 * torch.randn((n, 4), generator=gen, dtype=torch.float64) for _ in range(2)]

    def intervals_at(offset: float) -> FitResult:
        shifted = signal + torch.tensor([offset, 0.0, 0.0, 0.0], dtype=torch.float64)  # a gradient in gain_v
        result = FitResult(theta={}, sigma_a=0.1, motor_noise={"action_v": 0.1, "action_w": 0.1}, log_likelihood=0.0,
                           log_likelihood_se=None, aic=0.0, bic=0.0, n_parameters=4,
                           iterations=1, converged=True, trace=[], per_trial_log_likelihood=[], timing={},
                           free=list(free), fixed=fixed)
        laplace(model, params, (shifted + noise[0], shifted + noise[1]), result)
        return result

    at_maximum, off = intervals_at(0.0), intervals_at(0.6)
    for result in (at_maximum, off):
        at = result.score_at_estimate
        for name in free:
            delta, sd = at["newton_step"][name], at["newton_step_sd"][name]
            assert result.off_maximum_errors[name] == pytest.approx(math.sqrt(max(delta ** 2 - sd ** 2, 0.0)))
    step = off.score_at_estimate["newton_step"]["gain_v"]
    assert step > 5 * off.score_at_estimate["newton_step_sd"]["gain_v"]
    assert step > 5 * at_maximum.std_errors["gain_v"]
    lo, hi = off.intervals["gain_v"]
    assert lo < centre["gain_v"] + step < hi  # the maximum the scores point at
    for name in free:
        assert off.std_errors[name] ** 2 == pytest.approx(at_maximum.std_errors[name] ** 2
                                                          - at_maximum.off_maximum_errors[name] ** 2
                                                          + off.off_maximum_errors[name] ** 2, rel=1e-6)
        bare = math.sqrt(at_maximum.std_errors[name] ** 2 - at_maximum.off_maximum_errors[name] ** 2)
        assert at_maximum.std_errors[name] < 1.05 * bare


def test_scoring_takes_the_filter_at_its_start_as_its_first(monkeypatch):
    """Given the sensory check's filter at the point it starts from, scoring's first iteration runs
    one filter (not two) and averages the given one's log-likelihood with it; the next iteration
    runs two of its own."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k not in true}
    calls, own = [], filtering.run_filter

    def spy(*args, **kwargs):  # every filter of scoring, alone or one of a pair (see run_filters)
        calls.append(own(*args, **kwargs))
        return calls[-1]

    monkeypatch.setattr(scoring_phase, "run_filter", spy)
    monkeypatch.setattr(filtering, "run_filter", spy)
    params = Parameters(SPEC, fixed, SPEC.theta_vector(true), 0.05, torch.float32)
    options = _quick(fixed=fixed, seed=6, optimizer="scoring")
    given = own(MODEL, trials, params.theta().detach(), params.sigma().detach(), 64, torch.Generator().manual_seed(8),
                options)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 2, None, None, None,
                           first_filter=given)
    assert run.iterations == 2 and len(calls) == 3
    assert run.trace[0]["log_likelihood"] == pytest.approx(
        0.5 * float(given.log_marginal.sum() + calls[0].log_marginal.sum()))
    assert run.trace[1]["log_likelihood"] == pytest.approx(
        0.5 * float(calls[1].log_marginal.sum() + calls[2].log_marginal.sum()))


def _scripted_scoring(monkeypatch, reach: list[bool], sds: list[float] | None = None):
    """Scoring on 30 simulated trials (gain_v and obs_noise_w free, from gain_v 1.6) with the real
    filters and steps, each iterate's reach scripted by `reach` (consumed in order, True: within
    reach; which iterates a filter's noise puts within reach differs between machines) and its
    steps recorded. The statistic's sd is scripted too, by `sds` (consumed in order; None: 1 at
    every iterate, so that no iterate's noise spikes, see _noise_spiked). The filters'
    log-likelihoods are flat (every gain 0, so none is beyond reach, see _gained_beyond_reach).
    Returns (trials, parameters, options, the steps)."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k not in true}
    params = Parameters(SPEC, fixed, SPEC.theta_vector({**true, "gain_v": 1.6}), 0.05, torch.float32)
    steps, own_statistic, own_step = [], scoring_phase.score_statistic, scoring_phase.scoring_step

    def scripted_statistic(*args):
        g, noise_g, spread, _, _ = own_statistic(*args)
        return g, noise_g, spread, 0.0 if reach.pop(0) else 1e3, sds.pop(0) if sds is not None else 1.0

    def recorded_step(*args):
        steps.append(own_step(*args))
        return steps[-1]

    def flat_filters(*args):
        return [pf._replace(log_marginal=torch.zeros_like(pf.log_marginal)) for pf in own_filters(*args)]

    own_filters = scoring_phase.run_filters
    monkeypatch.setattr(scoring_phase, "score_statistic", scripted_statistic)
    monkeypatch.setattr(scoring_phase, "scoring_step", recorded_step)
    monkeypatch.setattr(scoring_phase, "run_filters", flat_filters)
    return trials, params, _quick(fixed=fixed, seed=6, optimizer="scoring"), steps


def _climbing_filters(monkeypatch):
    """Each pair of scoring's filters 100 higher in summed log-likelihood than the last pair (a
    climb far beyond the filters' noise on 30 trials); returns the filters it replaced."""
    own_filters, climbed = scoring_phase.run_filters, []

    def climbing_filters(model, trials, *rest):
        climbed.append(100.0 * len(climbed) / trials.n)
        return [pf._replace(log_marginal=pf.log_marginal + climbed[-1]) for pf in own_filters(model, trials, *rest)]

    monkeypatch.setattr(scoring_phase, "run_filters", climbing_filters)
    return own_filters


def test_an_iterate_one_noisy_newton_step_from_the_maximum_is_within_reach():
    """Per-trial scores of a quadratic log-likelihood (N trials, 10 parameters) with Monte Carlo
    noise on each of two sets (tr(H⁻¹C) about 4, as on 500 simulated trials at 128 particles): from
    an iterate at the maximum a Newton step lands off it by its own noise, H⁻¹δg. The next iterate
    is then as close as the noise allows, and _within_reach (given the landing's noise) takes
    nearly all of them; the bare 1 + 2 sd (a first landing's test) took about two thirds. An iterate 40
    squared standard errors away is out of reach."""
    gen = torch.Generator().manual_seed(3)
    n, p, noise = 400, 10, 0.9
    u = torch.randn((n, p), generator=gen, dtype=torch.float64)
    u -= u.mean(0)  # the per-trial scores at the maximum: Σ u_n = 0
    info = u.T @ u
    info_inv = torch.linalg.inv(info)

    def iterate(delta):  # statistic, sd and tr(H⁻¹C) at φ* + δ, from two noisy score sets
        pair = [u - (info @ delta) / n + noise * torch.randn((n, p), generator=gen, dtype=torch.float64)
                for _ in range(2)]
        g, _, spread, statistic, sd = score_statistic(*pair, info_inv)
        return g, statistic, sd, float(spread.trace())

    taken, bare = 0, 0
    for _ in range(300):
        g, statistic, sd, spread = iterate(torch.zeros(p, dtype=torch.float64))
        landing = info_inv @ g  # the step from the maximum: its Monte Carlo error alone
        _, next_statistic, next_sd, _ = iterate(landing)
        taken += scoring_phase.is_within_reach(next_statistic, next_sd, (spread, sd))
        bare += scoring_phase.is_within_reach(next_statistic, next_sd, None)
    assert taken > 0.85 * 300 and bare < 0.7 * 300, (taken, bare)
    far = torch.linalg.cholesky(info_inv) @ torch.full((p,), math.sqrt(40.0 / p), dtype=torch.float64)
    assert sum(scoring_phase.is_within_reach(*iterate(far)[1:3], (spread, sd)) for _ in range(100)) < 5


def test_scoring_lands_from_the_first_iterates_in_a_row_within_reach(monkeypatch):
    """Scoring ends on the mean of the landings from `average` consecutive iterates within reach of
    the maximum (see _within_reach): the first such run, its first iterate's landing included;
    an iterate out of reach drops the landings so far. Reach scripted (out, in, out, in, in)."""
    trials, params, options, steps = _scripted_scoring(monkeypatch, [False, True, False, True, True, True, True, True])
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 8, None, None, None)
    assert options.tuning.average == 2 and run.converged and run.iterations == 5  # not at the first in reach, the 2nd
    assert [e["score_statistic"] for e in run.trace] == [1e3, 0.0, 1e3, 0.0, 0.0]
    assert torch.allclose(params.phi(), 0.5 * (steps[3] + steps[4]).double(), atol=1e-5)
    assert run.monte_carlo_cov is not None and abs(float(params.theta().detach()[SPEC.index("gain_v")]) - 1.5) < 0.2


def test_scoring_allows_for_a_landings_noise_only_right_after_it(monkeypatch):
    """Reach scripted (out, in, out, in, in): _within_reach gets the last iterate's score noise and
    statistic sd only where that iterate landed, None for the first iterate and after one out of
    reach; in the approach (no landings) always None."""
    trials, params, options, steps = _scripted_scoring(monkeypatch, [False, True, False, True, True] * 2)
    asked = []

    def recorded_reach(statistic, sd, landing):
        asked.append(landing)
        return statistic < 1.0

    monkeypatch.setattr(scoring_phase, "is_within_reach", recorded_reach)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 8, None, None, None)
    assert run.converged and run.iterations == 5
    noise = [(e["score_noise"], e["score_statistic_sd"]) for e in run.trace]
    assert asked == [None, None, noise[1], None, noise[3]]
    asked.clear()
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None,
                           approach=True)
    assert asked == [None] * run.iterations


def test_a_step_that_gains_more_than_the_statistic_said_was_left_is_not_a_landing():
    """Half the last statistic is what a quadratic log-likelihood has left to gain: a step that
    gains beyond it by more than twice the noise of the two is a sign that the statistic
    understated the distance (agent 13's numbers), a Newton step's gain of half the statistic is not."""
    assert scoring_phase.gained_beyond_reach({"gain": 37.0, "gain_se": 5.7}, 7.8, 7.2)
    assert not scoring_phase.gained_beyond_reach({"gain": 3.9, "gain_se": 5.7}, 7.8, 7.2)
    assert not scoring_phase.gained_beyond_reach({"gain": 15.0, "gain_se": 5.7}, 7.8, 7.2)  # within the noise
    assert not scoring_phase.gained_beyond_reach({"log_likelihood": 1.0}, 7.8, 7.2)  # a first iterate: no gain


def test_scoring_does_not_land_where_the_last_step_gained_beyond_reach(monkeypatch):
    """Reach scripted in throughout (statistic 0), each iterate's filters 100 higher than the
    last's: every step gains beyond what the statistic said was left, so no iterate after the first
    is within reach and scoring does not converge; with flat ones it lands on the first two."""
    trials, params, options, steps = _scripted_scoring(monkeypatch, [True] * 8)
    own_filters = _climbing_filters(monkeypatch)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 4, None, None, None)
    assert not run.converged and run.iterations == 4
    assert [bool(e.get("gained_beyond_reach")) for e in run.trace] == [False, True, True, True]
    monkeypatch.setattr(scoring_phase, "run_filters", own_filters)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 4, None, None, None)
    assert run.converged and run.iterations == 2 and not any(e.get("gained_beyond_reach") for e in run.trace)


def test_scoring_does_not_land_where_the_statistics_noise_spikes(monkeypatch):
    """Reach scripted (out, out, in, in, in) with statistic sds (1, 1, 10, 1, 1): the third
    iterate's sd is 10 times the run's median, its reach test vacuous, so it does not land, and
    scoring lands on the fourth and fifth; with the sds all 1 it lands on the third and fourth."""
    reach = [False, False, True, True, True]
    trials, params, options, steps = _scripted_scoring(monkeypatch, list(reach), [1.0, 1.0, 10.0, 1.0, 1.0])
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None)
    assert run.converged and run.iterations == 5
    assert [bool(e.get("noise_spiked")) for e in run.trace] == [False, False, True, False, False]
    assert torch.allclose(params.phi(), 0.5 * (steps[3] + steps[4]).double(), atol=1e-5)
    monkeypatch.undo()  # the first script's patches, before the second's wrap them
    trials, params, options, steps = _scripted_scoring(monkeypatch, list(reach))
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None)
    assert run.converged and run.iterations == 4 and not any(e.get("noise_spiked") for e in run.trace)


def test_scoring_approach_stops_at_its_first_iterate_within_reach_or_stalled(monkeypatch):
    """approach=True: scoring stops at the first iterate within reach (see _within_reach),
    moved on by that iterate's step, and reports it reached; its entries are marked and numbered
    from first_step. Reach scripted (out, out, in: statistics 10³, 10³, 0), and each iterate's filters
    100 higher than the last's (a climb, not a stall, and within the 500 the statistic left). Then,
    out of reach throughout with every gain within its noise, it stops at the first iterate with a
    gain, not reached."""
    reach = [False, False, True, True, True]
    trials, params, options, steps = _scripted_scoring(monkeypatch, reach)
    _climbing_filters(monkeypatch)
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(9), 5, None, None, None,
                           approach=True, first_step=4)
    assert run.converged and run.iterations == 3 and run.monte_carlo_cov is None
    assert [e["step"] for e in run.trace] == [4, 5, 6] and all(e["approach"] for e in run.trace)
    assert torch.allclose(params.phi(), steps[2].double(), atol=1e-5)  # the third iterate's step, not a mean
    # The gains' noise scripted far above the 100: the second iterate, the first with a gain, is the
    # last, moved on by its step.
    reach[:] = [False] * 5
    monkeypatch.setattr(scoring_phase, "paired_variance", lambda a, b: 1e12)
    steps.clear()
    run = scoring_phase.scoring(MODEL, trials, params, options, torch.Generator().manual_seed(10), 5, None, None, None,
                           approach=True)
    assert not run.converged and run.iterations == 2 and run.trace[-1]["gain_se"] == pytest.approx(1e6)
    assert torch.allclose(params.phi(), steps[1].double(), atol=1e-5)


def test_scoring_climbs_on_em_trials_first_then_on_all_of_them():
    """With em_trials fewer than the trials, scoring's approach runs on EM's trials and stops once
    within reach (or stalled); scoring goes on from there on all the trials, its steps numbered on;
    the sensory check compares its hypotheses on EM's trials, where the approach goes on; a refit
    from θ̂ (the bootstrap's: no EM) has no approach."""
    true = {"gain_v": 1.5, "obs_noise_w": 0.3}
    trials = simulate(true, 30, seed=14)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k not in true}
    options = _quick(fixed=fixed, seed=6, max_iterations=4, optimizer="scoring", em_trials=12, uncertainty=False,
                     starts=2, start_trials=12, start_iterations=1, sensory_check_iterations=1)
    res = fit(ENS, trials, options)
    assert res.sensory_check["continued"]["trials"] == 12
    scoring = [e for e in res.trace if e["phase"] == "scoring"]
    approach = [e for e in scoring if e.get("approach")]
    assert approach and scoring[:len(approach)] == approach and len(approach) <= options.tuning.scoring_iterations // 2
    assert {e["trials"] for e in approach} == {12} and {e["trials"] for e in scoring[len(approach):]} == {30}
    # It stops at the first iterate within reach (no landings in it; not where the statistic's noise
    # spiked), or the first that stalls, or at its cap.
    stops = [(scoring_phase.is_within_reach(e["score_statistic"], e["score_statistic_sd"], None) and not e.get("noise_spiked"))
             or e.get("gain", math.inf) < 2 * e.get("gain_se", 0) for e in approach]
    assert not any(stops[:-1]) and (stops[-1] or len(approach) == options.tuning.scoring_iterations // 2)
    assert [e["step"] for e in scoring] == list(range(1, len(scoring) + 1))
    assert len(scoring) <= options.tuning.scoring_iterations and res.timing["approach_s"] > 0
    refit = fit(ENS, trials, options.replaced(start=res.theta, sigma_a_start=res.sigma_a, starts=1))
    assert refit.trace and not any(e.get("approach") for e in refit.trace) and refit.trace[0]["phase"] == "scoring"
    # Without the approach the check compares on all the trials, where scoring goes on.
    whole = fit(ENS, trials, options.replaced(scoring_approach=False))
    assert whole.sensory_check["continued"]["trials"] == 30 and not any(e.get("approach") for e in whole.trace)


def test_scoring_and_interval_particles_grow_like_the_root_of_the_trials_past_500():
    """The draws' bias in the summed score grows like N / L and the standard errors shrink like 1/√N:
    past 500 trials L grows like √N; set counts and the intervals' cap of 2048 win."""
    o = FitOptions().resolved()  # scoring, 16 particles
    assert o.particles == 16
    assert fit_options.scoring_particle_count(o, 60) == fit_options.scoring_particle_count(o, 500) == 128
    assert fit_options.scoring_particle_count(o, 2000) == 256 and fit_options.uncertainty_particle_count(o, 2000) == 512
    assert fit_options.uncertainty_particle_count(o, 500) == 256 and fit_options.uncertainty_particle_count(o, 10**6) == 2048
    adam = FitOptions(optimizer="adam").resolved()  # the classical fit keeps its 32
    assert adam.particles == 32 and fit_options.uncertainty_particle_count(adam, 500) == 512
    set_counts = FitOptions.of(scoring_particles=64, uncertainty_particles=300)
    assert fit_options.scoring_particle_count(set_counts, 2000) == 64 and fit_options.uncertainty_particle_count(set_counts, 2000) == 300


def _quadratic_scores(monkeypatch, curvature: float = 1.0):
    """_uncertainty_scores replaced by those of a known quadratic log-likelihood of gain_v,
    obs_noise_w and ln σ_a per channel: per-trial scores u_n − c A(φ − φ*)/N with A = Σ u_n u_nᵀ (c the
    curvature's ratio to the scores' information), two draw sets with independent noise, and the
    log-likelihood −c/2 (φ − φ*)ᵀA(φ − φ*). Returns (trials, parameters at φ*, φ*, the standard
    errors A⁻¹ gives, N)."""
    n = 200
    trials = simulate({}, 20, seed=21)  # only its actions are read (σ_a's EM update)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    params = Parameters(SPEC, {k: v for k, v in centre.items() if k not in ("gain_v", "obs_noise_w")},
                         SPEC.theta_centre(), 0.05, torch.float32)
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
    final, record, trace, landing_cov = refine_phase.refine(MODEL, trials, params, FitOptions(), None, 256,
                                                        seen.append, None, first_iteration=5)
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
    _, record, trace, _ = refine_phase.refine(MODEL, trials, params, FitOptions(refine_iterations=6), None, 256,
                                          None, None, 1)
    assert record["undone"] == 1 and trace[0]["undone"] and not any(e.get("undone") for e in trace[1:])
    assert record["log_likelihood"][1] < record["log_likelihood"][0] - 2  # the overshoot
    assert record["reached"] and ((params.phi() - target).abs() < 2 * se).all()
    # The steps kept raise the log-likelihood every time, so θ̂ is where it is highest.
    kept = [x for x, e in zip(record["log_likelihood"][1:], trace) if not e.get("undone")]
    assert kept == sorted(kept) and kept[-1] == max(record["log_likelihood"])


def test_uncertainty_runs_over_chunks_of_trials_in_their_order(monkeypatch):
    trials = simulate({}, 12, seed=21)
    params = Parameters(SPEC, {}, SPEC.theta_centre(), 0.05, trials.states.dtype)
    monkeypatch.setattr(intervals, "UNCERTAINTY_ROWS", 16 * 5)  # chunks of 5, 5 and 2 trials
    options = FitOptions()
    filtered = intervals.uncertainty_scores(MODEL, trials, params, 16, torch.Generator().manual_seed(3), options)
    per_trial, (s1, s2) = filtered.per_trial, filtered.scores
    assert per_trial.shape == (12,) and s1.shape == s2.shape == (12, SPEC.theta_dim + 2)
    gen = torch.Generator().manual_seed(3)
    theta, sigma = params.theta().detach(), params.sigma().detach()
    for idx in (range(0, 5), range(5, 10), range(10, 12)):
        sub = trials.subset(list(idx)).trimmed()
        first, second = filtering.run_filters(MODEL, sub, [(theta, sigma)] * 2, 16, gen, options)
        assert torch.equal(per_trial[list(idx)], first.log_marginal)
        assert torch.equal(filtered.second[list(idx)], second.log_marginal)
        assert torch.allclose(s2[list(idx)], trial_scores(MODEL, sub, params, second.obs))
    difference = (filtered.per_trial - filtered.second).double()
    assert filtered.variance() == pytest.approx(0.5 * float((difference ** 2).sum())) and filtered.variance() > 0


def test_em_runs_batch_their_m_steps_and_each_moves_as_it_would_alone(monkeypatch):
    """EM splits each M-step into ALONE_CHUNKS chunks of the trials, and runs batched in _em_runs
    (θ and σ_a a row per trial) move each as it would alone with its generator: the gradients are
    the same sums, Adam is elementwise (to rounding), and each stops by its own trace."""
    d = torch.float64  # Adam's first steps go by the gradients' signs: no rounding to tell apart
    model = PolicyModel(SPEC, copy.deepcopy(ENS.actor).double(), SPEC.world.dt)
    trials = simulate({"gain_v": 2.4}, 12, seed=23).to(dtype=d)
    options = _quick(patience=1, tol=2.0).resolved()  # the first start is calm by its third iteration, the second not
    chunk_counts = []
    real_draw_chunks = em_phase.draw_chunks

    def counted(trials, obs, chunk_rows):
        chunks = real_draw_chunks(trials, obs, chunk_rows)
        chunk_counts.append((trials.n, len(chunks)))
        return chunks

    monkeypatch.setattr(em_phase, "draw_chunks", counted)
    starts = [SPEC.theta_centre(d), SPEC.theta_from_unit(torch.full((SPEC.theta_dim,), 0.5, dtype=d))]

    def params(k: int) -> Parameters:
        return Parameters(SPEC, {}, starts[k], 0.1 if k == 0 else 0.3, d)

    alone = []
    for k in range(2):
        for pieces in (1, em_phase.ALONE_CHUNKS):
            monkeypatch.setattr(em_phase, "ALONE_CHUNKS", pieces)
            chunk_counts.clear()
            p = params(k)
            run = em_phase.em(model, trials, p, options, torch.Generator().manual_seed(8 + k), 4, None, None, None)
            assert chunk_counts == [(12, pieces)] * run.iterations
            alone.append((run, p.theta().detach()))
        (one, one_end), (two, two_end) = alone[-2:]
        assert not torch.allclose(two_end, starts[k])
        assert torch.allclose(two_end, one_end, rtol=1e-9, atol=1e-12)
        assert one.trace[-1]["log_likelihood"] == pytest.approx(two.trace[-1]["log_likelihood"], rel=1e-9)
    batch = [params(0), params(1)]
    chunk_counts.clear()
    runs = em_phase.em_runs(model, trials, batch, options, [torch.Generator().manual_seed(8 + k) for k in range(2)], 4,
                            None, None, [0, 1])
    for k, run in enumerate(runs):
        own, own_end = alone[2 * k + 1]
        assert (run.iterations, run.converged) == (own.iterations, own.converged)
        assert [e["start"] for e in run.trace] == [k] * run.iterations
        assert torch.allclose(batch[k].theta().detach(), own_end, rtol=1e-9, atol=1e-12)
        own_ll = [e["log_likelihood"] for e in own.trace]
        assert [e["log_likelihood"] for e in run.trace] == pytest.approx(own_ll, rel=1e-9)
    assert [n for n, _ in chunk_counts] == [24, 24, 24, 12]  # one batch of both runs' trials, then one run's
    assert [(run.iterations, run.converged) for run in runs] == [(3, True), (4, False)]


def test_em_holding_the_noise_fixed_escapes_the_trusted_model_mode():
    """An agent that trusts its observations (low obs_noise_v) and has a high believed gain. With the
    draws o held fixed in the M-step, EM from the prior centre stays near the observation noise it
    drew them at and bends the gain instead; with their standardised noise ε held fixed (the
    default), o moves with θ and EM heads for the truth."""
    true = {"gain_v": 2.6, "obs_noise_v": 0.05}
    trials = simulate(true, 30, seed=14)
    centre = SPEC.theta_dict(SPEC.theta_centre())  # gain_v 2.0, obs_noise_v 0.21
    fixed = {k: v for k, v in centre.items() if k not in true}
    fits = {latent: fit(ENS, trials, _quick(fixed=fixed, seed=6, latent=latent, uncertainty=False)).theta
            for latent in ("noise", "observations")}
    noise_error = {k: abs(math.log(f["obs_noise_v"] / 0.05)) for k, f in fits.items()}
    gain_error = {k: abs(f["gain_v"] - 2.6) for k, f in fits.items()}
    assert noise_error["noise"] < 0.5 * noise_error["observations"], fits
    assert gain_error["noise"] < 0.8 * gain_error["observations"], fits


def test_sensory_twins_cover_every_other_regime_of_the_free_observation_noises():
    theta = SPEC.theta_vector({"obs_noise_v": 0.05, "obs_noise_w": 0.5, "gain_v": 2.4})
    iv, iw = SPEC.index("obs_noise_v"), SPEC.index("obs_noise_w")
    unit = SPEC.theta_to_unit(theta)
    assert float(unit[iv]) < 0 < float(unit[iw])  # the estimate's regime: (low, high)
    others = [i for i in range(SPEC.theta_dim) if i not in (iv, iw)]

    def twins(fixed):
        options = FitOptions(fixed=fixed)
        params = Parameters(SPEC, options.fixed, theta, 0.1, torch.float32)
        return [SPEC.theta_to_unit(t.theta().detach()) for t in sensory_twins(SPEC, params, options)]

    regimes = set()
    for u in twins({}):
        assert torch.allclose(u[others], unit[others], atol=1e-4)
        assert abs(float(u[iv])) == pytest.approx(0.75, abs=1e-4) and abs(float(u[iw])) == pytest.approx(0.75, abs=1e-4)
        regimes.add((float(u[iv]) > 0, float(u[iw]) > 0))
    assert regimes == {(False, False), (True, False), (True, True)}
    (only_w,) = twins({"obs_noise_v": 0.05})
    assert float(SPEC.theta_from_unit(only_w)[iv]) == pytest.approx(0.05, rel=1e-5)
    assert float(only_w[iw]) == pytest.approx(-0.75, abs=1e-4)
    assert twins({"obs_noise_v": 0.05, "obs_noise_w": 0.5}) == []


def test_sensory_check_runs_the_hypothesis_to_the_cap_when_calm_and_the_estimate_to_its_stop():
    """A tolerance so loose that every iteration with a gain is calm: the estimate's continued run
    stops at its second iteration, the hypothesis's goes on to max_iterations (and says it was calm)."""
    trials = simulate({"obs_noise_v": 0.8}, 24, seed=32)
    options = _quick(seed=3, sensory_check_iterations=2, max_iterations=4, tol=1e9, patience=1,
                     fixed={"obs_noise_w": 0.5})
    params = Parameters(SPEC, options.fixed, SPEC.theta_vector({"obs_noise_v": 0.067}), 0.05, torch.float32)
    outcome, trace, *_ = sensory_check(MODEL, trials, trials, trials, params, Run(0.0, 1, False, [], None),
                                        options, torch.Generator().manual_seed(5), None, None, 1)
    assert outcome["continued"]["iterations"] == 4 and outcome["continued"]["converged"]
    assert outcome["continued"]["estimate_continued"] == {"iterations": 2, "converged": True}
    assert sum(bool(e.get("continued")) for e in trace) == 4 and [e["phase"] for e in trace].count("em") == 2


def test_sensory_check_takes_another_hypothesis_only_when_it_explains_the_actions_better():
    """An agent that ignores its observations (high observation noise). From an estimate that has
    it trusting them, the check's run from the other half wins; from the truth, it does not.
    (obs_noise_w is fixed: one other hypothesis each, to keep the test short.)"""
    true = {"gain_v": 1.9, "obs_noise_v": 0.8, "obs_noise_w": 0.5}
    trials = simulate(true, 40, seed=31)
    options = _quick(seed=3, sensory_check_iterations=3, fixed={"obs_noise_w": 0.5})
    outcomes = {}
    for name, start in (("trusting", {**true, "gain_v": 1.6, "obs_noise_v": 0.067}), ("truth", true)):
        params = Parameters(SPEC, options.fixed, SPEC.theta_vector(start), 0.05, torch.float32)
        # (From 4 the run from the other half ended 3 short: 40 trials, 8 iterations.)
        gen = torch.Generator().manual_seed(5)
        # The trusting estimate's EM had not converged: it gets as much EM as the hypothesis before the two are compared.
        estimate_run = Run(0.0, 1, name == "truth", [], None)
        outcome, trace, chosen, run, start_filter = sensory_check(MODEL, trials, trials, trials, params, estimate_run,
                                                                   options, gen, None, None, 5)
        assert [e["iteration"] for e in trace] == list(range(5, 5 + len(trace)))
        assert len(outcome["hypotheses"]) == 1
        # the short run, the best hypothesis's continued EM run, and (trusting) the estimate's
        continued = outcome["continued"]
        assert [(e["phase"], bool(e.get("continued"))) for e in trace][:3 + continued["iterations"]] == \
            [("sensory check", False)] * 3 + [("sensory check", True)] * continued["iterations"]
        assert continued["particles"] == options.tuning.scoring_particles and continued["hypothesis"] == 0
        # The hypothesis's run goes on to the cap, calm or not (EM's calm is no sign of a maximum).
        assert continued["iterations"] == options.max_iterations
        assert (chosen is not None) == (run is not None)
        assert start_filter.obs.shape[1] == options.tuning.scoring_particles
        outcomes[name] = (outcome, trace, chosen, run, float(start_filter.log_marginal.sum()))
    outcome, trace, twin, run, start_ll = outcomes["trusting"]
    continued, again = outcome["continued"], outcome["continued"]["estimate_continued"]
    assert [e["phase"] for e in trace[-again["iterations"]:]] == ["em"] * again["iterations"]
    assert again["iterations"] >= 1  # beside the hypothesis's run, and compared after it
    assert outcome["switched"] and continued["log_likelihood"] > continued["estimate_log_likelihood"] + 2 * continued["difference_se"]
    # In the half of the range it started from (unit 0.75), the agent ignoring its observations (0.28 here, 0.8 true).
    assert SPEC.theta_to_unit(twin.theta().detach())[SPEC.index("obs_noise_v")] > 0
    assert continued["end"] == SPEC.theta_dict(twin.theta().detach())
    assert run.iterations == continued["iterations"]
    assert start_ll == continued["log_likelihood"]  # the filter scoring goes on from is the winner's
    outcome, trace, chosen, run, start_ll = outcomes["truth"]
    assert not outcome["switched"] and chosen is None and "estimate_continued" not in outcome["continued"], outcome
    assert start_ll == outcome["continued"]["estimate_log_likelihood"]


def test_unknown_or_incompatible_options_are_refused():
    trials = simulate({}, 3, seed=6)
    with pytest.raises(ValueError, match="no posterior draws"):
        fit(ENS, trials, FitOptions(estimator="prior-samples", optimizer="scoring"))
    with pytest.raises(ValueError, match="unknown optimizer"):
        fit(ENS, trials, FitOptions(optimizer="newton"))
    with pytest.raises(ValueError, match="unknown latent"):
        fit(ENS, trials, FitOptions.of(latent="beliefs"))


def test_out_of_box_values_are_refused():
    trials = simulate({}, 3, seed=6)
    with pytest.raises(ValueError, match="outside the prior box"):
        fit(ENS, trials, _quick(fixed={"gain_v": 10.0}))
    with pytest.raises(ValueError, match="outside the prior box"):
        fit(ENS, trials, _quick(start={"goal_radius": 0.01}))
    with pytest.raises(KeyError, match="unknown θ component"):
        fit(ENS, trials, _quick(fixed={"gain": 1.0}))


def test_a_fit_that_stops_at_its_cap_says_so_in_its_warnings():
    """A fit whose optimizer spends its cap (one scoring iteration cannot land twice; one EM
    iteration cannot be calm twice) warns that it did not converge and how; a converged one and one
    whose refinement reached the maximum do not."""
    trials = simulate({"gain_v": 1.5}, 20, seed=8)
    fixed = {k: v for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k != "gain_v"}
    scoring = fit(ENS, trials, _quick(fixed=fixed, optimizer="scoring", max_iterations=1, scoring_iterations=1,
                                      uncertainty=False))
    em = fit(ENS, trials, _quick(fixed=fixed, max_iterations=1, uncertainty=False))
    for res, how in ((scoring, "scoring stopped at its cap of 1 iteration without landing on the maximum (last "
                                "score statistic"), (em, "EM stopped at its cap of 1 iteration still gaining")):
        notes = [w for w in res.warnings if w.startswith("the fit did not converge")]
        assert not res.converged and len(notes) == 1 and how in notes[0], res.warnings
    for converged, refinement in ((True, None), (False, {"reached": True})):
        res = copy.copy(em)
        res.converged, res.refinement, res.warnings = converged, refinement, []
        diagnostics.warn_not_converged(res, "adam", Run(0.0, 1, converged, [], None))
        assert res.warnings == []


def test_fit_can_be_cancelled_between_iterations():
    trials = simulate({}, 5, seed=7)
    calls = {"n": 0}

    def cancel():
        calls["n"] += 1
        return calls["n"] > 2

    with pytest.raises(FitCancelled):
        fit(ENS, trials, _quick(max_iterations=10), should_cancel=cancel)


def test_bootstrap_in_processes_equals_in_process():
    """Replicates carry their own seeds: two worker processes give exactly the one-process result
    (both with one torch thread: a different thread count can change float rounding)."""
    trials = simulate({"gain_v": 1.6}, 8, seed=11)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k != "gain_v"}
    options = _quick(fixed=fixed, seed=2, max_iterations=2)
    res = fit(ENS, trials, options)
    seen = []
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        one = parametric_bootstrap(ENS, trials, res, 3, options, progress=seen.append)
    finally:
        torch.set_num_threads(threads)
    two = parametric_bootstrap(ENS, trials, res, 3, options, workers=2)
    assert [e["bootstrap_replicate"] for e in seen] == [1, 2, 3]
    assert one["intervals"] == two["intervals"] and one["std"] == two["std"]
    lo, hi = one["intervals"]["gain_v"]
    assert lo <= hi and one["std"]["gain_v"] > 0
    with pytest.raises(ValueError, match="at least 2"):
        parametric_bootstrap(ENS, trials, res, 1, options)
