"""The complete-data likelihood: scores, draws as noise, prefix trees, actor passes, chunked gradients."""

import copy
import math

import numpy as np
import pytest
import torch

import models.agent.networks as networks
from models.inference import likelihood
from models.inference.likelihood import backward_in_chunks, complete_log_likelihood, draw_chunks, standardised_noise
from models.inference.parameters import Parameters
from models.inference.particle_filter import particle_filter
from models.inference.policy import PolicyModel
from models.inference.scores import score_draws, trial_scores
from tests.models.inference.common import ENS, MODEL, SPEC, _two_row_case, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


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
    scores = [
        trial_scores(model, trials, params, obs)[0]
        for obs in (pf.obs, score_draws(pf.obs, 2500, torch.Generator().manual_seed(5)))
    ]
    h = 1e-4
    for name in ("gain_v", "proc_noise_v", "obs_noise_v", "obs_noise_w", "goal_radius"):
        i = SPEC.index(name)
        step = torch.zeros_like(theta)
        step[i] = h
        up, down = (
            (theta * torch.exp(step), theta * torch.exp(-step)) if SPEC.theta[i].log else (theta + step, theta - step)
        )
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
            per_step = torch.cat(
                [complete_log_likelihood(model, trials, th, sigma, o, per_step=True, noise=noise) for o in parts], 1
            )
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
    for rows in (1, 40, 10**9):  # a pass per row, a few rows per pass, all rows in one pass
        monkeypatch.setattr(likelihood, "ACTOR_ROWS", rows)
        th = per_trial.clone().requires_grad_(True)
        sg = sigma.clone().requires_grad_(True)
        per_step = complete_log_likelihood(model, trials, th, sg, obs, per_step=True)
        torch.autograd.backward(per_step.sum())
        outputs[rows] = (per_step.detach(), th.grad, sg.grad)
    for rows in (40, 10**9):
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
    eps = standardised_noise(
        model, trials, theta, particle_filter(model, trials, theta, sigma, L, torch.Generator().manual_seed(4)).obs
    )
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
