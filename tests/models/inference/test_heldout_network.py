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


def test_the_ensemble_covers_a_heldout_network_better_than_one_network():
    simulator = load_bundle(HELDOUT)
    spec = simulator.spec
    theta = spec.sample_theta((), torch.Generator().manual_seed(SEED))
    gen = torch.Generator().manual_seed(SEED)
    start = sample_starts(spec, TRIALS, gen)
    shell = Trials(
        start.unsqueeze(1),
        torch.zeros((TRIALS, 1, 2)),
        torch.ones((TRIALS, 1), dtype=torch.bool),
        list(range(1, TRIALS + 1)),
    )
    data = simulate_like(simulator, shell, theta, 0.05, gen)
    truth = spec.theta_dict(theta)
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
