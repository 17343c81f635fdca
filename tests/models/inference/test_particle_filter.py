"""The particle filter: resampling, proposals, the exact marginal, boosting."""

import math

import pytest
import torch

from models.inference import particle_filter as pf_module
from models.inference.particle_filter import boosted_particle_filter, particle_filter, systematic_resample
from models.inference.policy import policy_mean
from models.task import belief as B
from models.task.features import belief_part
from tests.models.inference.common import ENS, MODEL, SPEC, _two_row_case, simulate


def test_systematic_resampling_follows_the_weights():
    log_w = torch.log(torch.tensor([[0.7, 0.2, 0.1, 0.0]]).clamp_min(1e-30)).expand(2000, -1)
    idx = systematic_resample(log_w, torch.Generator().manual_seed(0))
    counts = torch.bincount(idx.flatten(), minlength=4).double() / idx.numel()
    assert torch.allclose(counts, torch.tensor([0.7, 0.2, 0.1, 0.0], dtype=torch.float64), atol=0.01)
    assert int(counts[3]) == 0


@pytest.mark.parametrize("proposal", ["prior", "linearised", "linearised-projected"])
def test_particle_filter_marginal_matches_exact_integration(proposal, monkeypatch):
    model, trials, theta, sigma, exact = _two_row_case()
    if proposal == "linearised-projected":  # μ* from a projected actor (see _proposal_model) even on one row
        monkeypatch.setattr(pf_module, "PROPOSAL_MIN_ROWS", 0)
        monkeypatch.setattr(pf_module, "PROPOSAL_RANK", 4)
        proposal = "linearised"
    pf = particle_filter(model, trials, theta, sigma, 20000, torch.Generator().manual_seed(0), proposal)
    assert float(pf.log_marginal[0]) == pytest.approx(exact(theta, sigma), abs=0.02)


def test_linearised_proposal_keeps_more_effective_particles():
    trials = simulate({"gain_v": 1.6}, 20, seed=9)
    theta, sigma = SPEC.theta_vector({"gain_v": 1.6}), torch.tensor(0.05)
    ess = {
        p: particle_filter(MODEL, trials, theta, sigma, 32, torch.Generator().manual_seed(1), p).ess[trials.mask]
        for p in ("prior", "linearised")
    }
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
        belief = B.PoseBelief(
            *(
                x.expand(n, particles, x.shape[-1])
                for x in B.PoseBelief.from_belief(B.initial_belief(trials.states[:, 0].unsqueeze(1), SPEC))
            )
        )
        std = torch.stack((params.obs_noise_v, params.obs_noise_w), -1)
        rows = []
        for t in range(1, trials.mask.shape[1]):
            o = trials.states[:, t, B.V : B.W + 1].unsqueeze(1).expand(n, particles, 2)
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
        ess[rank] = float(
            particle_filter(MODEL, trials, theta, sigma, 32, torch.Generator().manual_seed(1)).ess[trials.mask].mean()
        )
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
    before = B.predict_update_pose(
        B.PoseBelief(*(x.expand(3, 4, -1) for x in start)),
        prev_action,
        trials.states[:, 1, B.V : B.W + 1].unsqueeze(1) + spread,
        params,
        MODEL.dt,
    )
    parents = torch.tensor([[0, 0, 2, 3], [1, 1, 1, 1], [0, 2, 2, 2]])
    belief = B.PoseBelief(*(torch.gather(x, 1, parents.unsqueeze(-1).expand(-1, -1, x.shape[-1])) for x in before))
    obs = trials.states[:, 2, B.V : B.W + 1].unsqueeze(1)  # (3, 1, 2)
    rows = []
    forward_split = MODEL.actor.forward_split
    monkeypatch.setattr(MODEL.actor, "forward_split", lambda b, u: rows.append(b.shape[:-1]) or forward_split(b, u))
    mu = pf_module.distinct_prior_action(MODEL, belief, parents, prev_action, 2, unit, params, obs)
    assert rows == [(6, 1)]
    monkeypatch.undo()
    expected = policy_mean(
        MODEL, B.predict_update_pose(belief, prev_action, obs.expand(3, 4, 2), params, MODEL.dt), 2, unit
    )
    assert mu.shape == (3, 4, 2) and torch.allclose(mu, expected, atol=1e-6)


def test_boosted_filter_refilters_the_trials_it_loses_with_more_particles():
    trials = simulate({"gain_v": 1.6, "goal_radius": 0.5}, 40, seed=5)
    theta, sigma, L = SPEC.theta_vector({"gain_v": 1.6, "goal_radius": 0.5}), torch.tensor(0.05), 16
    plain = particle_filter(MODEL, trials, theta, sigma, L, torch.Generator().manual_seed(1))
    min_ess = plain.ess.masked_fill(~trials.mask, math.inf).amin(1)
    below = float(min_ess.quantile(0.2))  # the worst fifth of the trials count as lost
    boosted = boosted_particle_filter(
        MODEL, trials, theta, sigma, L, torch.Generator().manual_seed(1), boost=8, below=below
    )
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
        (reference - plain.log_marginal[hard]).abs().sum()
    )
