"""A fit over several threads: the filters' shards and the gradients' chunks (models.runtime.parallel)."""

import threading
from contextlib import contextmanager

import pytest
import torch

from models.inference import FitOptions, fit
from models.inference import particle_filter as pf_module
from models.inference.likelihood import backward_in_chunks, draw_chunks, standardised_noise
from models.inference.particle_filter import (
    boosted_particle_filter,
    observation_jacobian,
    particle_filter,
    sharded_particle_filter,
)
from models.inference.policy import policy_mean
from models.runtime import parallel
from models.task import belief as B
from tests.models.inference.common import ENS, MODEL, SPEC, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


@contextmanager
def torch_threads(n: int):
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@pytest.fixture
def one_thread():
    """torch's ops on one thread, as within parallel.threads (more would change float rounding)."""
    with torch_threads(1):
        yield


def test_map_keeps_the_order_and_a_pieces_own_map_runs_in_its_thread():
    seen = []  # (the piece's thread, its own items' threads)

    def piece(x):
        inner = parallel.map(lambda _: threading.get_ident(), range(3))
        seen.append((threading.get_ident(), set(inner)))
        return [x * 10 + i for i in range(x)]

    with torch_threads(2):
        with parallel.threads(2):
            assert torch.get_num_threads() == 1  # torch's ops one thread each while the pool runs
            assert parallel.map(piece, range(6)) == [[x * 10 + i for i in range(x)] for x in range(6)]
        assert torch.get_num_threads() == 2  # restored
    assert all(inner == {me} for me, inner in seen)  # a nested map does not wait on the pool
    assert threading.get_ident() not in {me for me, _ in seen}  # the pieces ran in the pool
    assert parallel.map(lambda _: threading.get_ident(), [1, 2]) == [threading.get_ident()] * 2  # no pool: here


def test_the_proposal_jacobian_equals_forward_mode_differentiation():
    """The linearised proposal's ∂μ/∂o (forward differences, one pass for both axes) against
    torch.func.jacfwd row by row, on beliefs a filter actually visits."""
    trials = simulate({}, 6, seed=3)
    theta = SPEC.theta_centre()
    params = B.AgentParams.from_theta(SPEC, theta.view(1, 1, -1))
    belief = B.PoseBelief.from_belief(B.initial_belief(trials.states[:, 0].unsqueeze(1), SPEC))
    prev_action = trials.actions[:, 0].unsqueeze(1)
    obs = trials.states[:, 1, B.V : B.W + 1].unsqueeze(1) + 0.05  # (m, 1, 2)
    unit = SPEC.theta_to_unit(theta).view(1, 1, -1)

    def act(o):
        start = B.PoseBelief(*(x.expand(-1, o.shape[1], -1) for x in belief))
        return policy_mean(MODEL, B.predict_update_pose(start, prev_action, o, params, MODEL.dt), 1, unit)

    J = observation_jacobian(act, obs)  # (m, 1, 2, 2)
    assert J.shape == (6, 1, 2, 2)
    for i in range(6):
        row = lambda o: act(torch.cat((obs[:i], o.view(1, 1, 2), obs[i + 1 :]))).reshape(6, 2)[i]  # noqa: E731
        expected = torch.func.jacfwd(row)(obs[i, 0])
        # the difference's truncation and float32 rounding: about 1e-3 of the largest entries
        assert torch.allclose(J[i, 0], expected, rtol=1e-2, atol=1e-3 * float(expected.abs().max()))
    assert J.abs().max() > 0


def test_sharded_filter_is_each_shards_own_filter_and_the_same_in_any_number_of_threads(one_thread):
    trials = simulate({"obs_noise_v": 0.4}, 23, seed=8)
    theta, sigma = SPEC.theta_vector({"obs_noise_v": 0.4}), torch.tensor(0.05)

    def run():
        return sharded_particle_filter(
            MODEL, trials, theta, sigma, 8, torch.Generator().manual_seed(5), boost=4, below=6.0, shard_trials=5
        )

    alone = run()
    with parallel.threads(2):
        spread = run()
    for a, b in zip(alone, spread):
        assert torch.equal(a, b)
    # 4 shards (23 // 5): every 4th trial by length, each filtered on its own seed from the generator.
    gen = torch.Generator().manual_seed(5)
    seeds = torch.randint(2**62, (4,), generator=gen)
    by_length = torch.argsort(trials.lengths, descending=True, stable=True)
    assert bool((alone.particles > 8).any())  # some trials were boosted, in some shard
    for k in range(4):
        idx = by_length[k::4]
        own = boosted_particle_filter(
            MODEL,
            trials.subset(idx).trimmed(),
            theta,
            sigma,
            8,
            torch.Generator().manual_seed(int(seeds[k])),
            boost=4,
            below=6.0,
        )
        t1 = own.ess.shape[1]
        assert torch.equal(alone.log_marginal[idx], own.log_marginal)
        assert torch.equal(alone.obs[idx, :, :t1], own.obs) and not alone.obs[idx, :, t1:].any()
        assert torch.equal(alone.ess[idx, :t1], own.ess) and torch.equal(alone.particles[idx], own.particles)
    # Below two shards' worth of trials: the plain filter on the generator itself.
    few = trials.subset(torch.arange(9))
    one = sharded_particle_filter(MODEL, few, theta, sigma, 8, torch.Generator().manual_seed(5), shard_trials=5)
    plain = particle_filter(MODEL, few, theta, sigma, 8, torch.Generator().manual_seed(5))
    assert torch.equal(one.log_marginal, plain.log_marginal) and torch.equal(one.obs, plain.obs)


def test_chunked_gradient_in_threads_equals_the_one_thread_gradient(one_thread):
    trials = simulate({}, 12, seed=9)
    theta, sigma = SPEC.theta_centre(), torch.tensor(0.05)
    pf = particle_filter(MODEL, trials, theta, sigma, 8, torch.Generator().manual_seed(2))
    eps = standardised_noise(MODEL, trials, theta, pf.obs)
    grads = []
    for n in (1, 2):
        with parallel.threads(n):
            chunks = draw_chunks(trials, eps, chunk_rows=3 * 8)
            z = torch.zeros(SPEC.theta_dim, requires_grad=True)  # θ = centre + z: the chain rule is exercised
            log_sigma = torch.tensor(-3.0, requires_grad=True)
            total = backward_in_chunks(MODEL, chunks, lambda: theta + z, log_sigma.exp, 0.5, noise=True)
        grads.append((total, z.grad.clone(), log_sigma.grad.clone()))
    assert len(chunks) == 4
    assert grads[0][0] == grads[1][0]
    assert torch.equal(grads[0][1], grads[1][1]) and torch.equal(grads[0][2], grads[1][2])
    assert grads[0][1].abs().max() > 0 and grads[0][2] != 0


def test_a_fit_on_two_threads_is_the_fit_on_one(monkeypatch):
    """Shards (3 here), chunks and the side-by-side short runs (multi-start, sensory check) are the
    same whatever the threads: so is the result, and progress comes from the calling thread, with
    the iterations numbered in order."""
    monkeypatch.setattr(pf_module, "SHARD_TRIALS", 8)
    trials = simulate({"gain_v": 1.4}, 24, seed=12)
    centre = SPEC.theta_dict(SPEC.theta_centre())
    fixed = {k: v for k, v in centre.items() if k not in ("gain_v", "goal_radius", "obs_noise_v")}
    options = FitOptions.of(
        particles=8,
        max_iterations=2,
        m_steps=2,
        scoring_iterations=1,
        scoring_particles=32,
        starts=2,
        start_iterations=1,
        start_trials=12,
        sensory_check_iterations=1,
        fixed=fixed,
        uncertainty_particles=16,
        refine_iterations=0,
        seed=3,
    )
    results, reported = [], []
    for n in (1, 2):
        with torch_threads(n):
            reported.append([])
            results.append(
                fit(ENS, trials, options, progress=lambda e: reported[-1].append((threading.get_ident(), e)))
            )
            assert torch.get_num_threads() == n
    one, two = results
    phases = [e["phase"] if e.get("start") is None else f"start {e['start']}" for e in one.trace]
    assert phases[:4] == ["start 0", "start 1", "em", "em"] and phases[4] == "sensory check"
    assert phases[-1] == "scoring"
    later = [e["iteration"] for e in one.trace[2:]]  # after the starts' runs (each numbered from 1)
    assert later == list(range(1, len(later) + 1))
    assert [(e["phase"], e["iteration"]) for e in one.trace] == [(e["phase"], e["iteration"]) for e in two.trace]
    assert one.theta == two.theta and one.sigma_a == two.sigma_a and one.log_likelihood == two.log_likelihood
    assert one.std_errors == two.std_errors and one.sensory_check == two.sensory_check
    for calls, result in zip(reported, results):
        assert {caller for caller, _ in calls} == {threading.get_ident()}
        assert [(e["phase"], e["iteration"], e["start"]) for _, e in calls] == [
            (e["phase"], e["iteration"], e["start"]) for e in result.trace
        ]
