"""End to end, on a small case: data from a network in no fitting ensemble (benchmarks/data/
heldout-seed301) are covered better by the K-member default than by the single network, whose
intervals claim a certainty that belongs to its own quirks (docs/design/between-network.md)."""

from pathlib import Path

import pytest
import torch

from models.agent.bundle import load_bundle
from models.data.trials import Trials
from models.inference import FitOptions, fit, simulate_like
from models.task.env import sample_starts

pytestmark = pytest.mark.integration

HELDOUT = Path(__file__).parents[3] / "benchmarks" / "data" / "heldout-seed301"
SEED, TRIALS = 4, 80


def _held(result, truth: dict) -> int:
    return sum(lo <= truth[name] <= hi for name, (lo, hi) in result.to_json()["intervals_90"].items())


def _heldout_data(trials: int) -> tuple[Trials, dict]:
    """`trials` trials of the held-out network at the prior draw of seed SEED, and that θ."""
    simulator = load_bundle(HELDOUT)
    spec = simulator.spec
    theta = spec.sample_theta((), torch.Generator().manual_seed(SEED))
    gen = torch.Generator().manual_seed(SEED)
    start = sample_starts(spec, trials, gen)
    shell = Trials(
        start.unsqueeze(1),
        torch.zeros((trials, 1, 2)),
        torch.ones((trials, 1), dtype=torch.bool),
        list(range(1, trials + 1)),
    )
    return simulate_like(simulator, shell, theta, 0.05, gen), spec.theta_dict(theta)


def test_the_ensemble_covers_a_heldout_network_better_than_one_network():
    data, truth = _heldout_data(TRIALS)
    options = FitOptions.of(
        starts=1,
        particles=8,
        max_iterations=4,
        scoring_iterations=4,
        scoring_particles=32,
        uncertainty_particles=64,
        goodness_replicates=1,
        seed=SEED,
    )
    single = fit(load_bundle("single"), data, options)
    ensemble = fit(load_bundle("default"), data, options)
    held_single, held_ensemble = _held(single, truth), _held(ensemble, truth)
    assert held_ensemble >= held_single + 3, (held_single, held_ensemble)
    # The ensemble says why: most of its uncertainty lies between its networks.
    shares = ensemble.to_json()["between_network"]["share"]
    assert sorted(shares.values())[len(shares) // 2] > 0.5
    assert single.to_json().get("between_network") is None


def test_a_fit_under_one_member_moves_with_that_member_and_has_no_between_part():
    """fit(member=k): member k's action with the ensemble's spread (what benchmarks.recovery's
    member-refits maximise): another estimate per member than the ensemble's, no between-network
    part; a bad member or a one-network bundle is refused before any work."""
    data, truth = _heldout_data(12)
    ens = load_bundle("default")
    options = FitOptions.of(
        start=truth, starts=1, particles=8, scoring_iterations=3, scoring_particles=32,
        uncertainty_particles=32, goodness_replicates=0, refine_iterations=0, seed=2,
    )  # fmt: skip
    whole = fit(ens, data, options)
    first, second = (fit(ens, data, options, member=k) for k in (0, 1))
    assert whole.between_network is not None
    assert first.between_network is None and second.between_network is None
    names = list(truth)
    assert all(first.theta[n] != second.theta[n] for n in names)
    assert all(first.theta[n] != whole.theta[n] for n in names)
    with pytest.raises(ValueError, match="not one of the ensemble's 4 networks"):
        fit(ens, data, options, member=4)
    with pytest.raises(ValueError, match="needs an ensemble of several networks"):
        fit(load_bundle("single"), data, options, member=0)
