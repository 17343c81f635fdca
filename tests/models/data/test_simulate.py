"""Simulated datasets (models/data/simulate.py): the tidy contract in the lab frame, θ ≠ φ, motor noise."""

import numpy as np
import pytest

from models.agent.bundle import load_bundle
from models.data.simulate import COLUMNS, simulate_dataset

ENSEMBLE = load_bundle("default")
SPEC = ENSEMBLE.spec


def _per_trial(cols):
    trials = cols["trial"]
    return [np.flatnonzero(trials == k) for k in np.unique(trials)]


def test_dataset_follows_the_tidy_contract_in_the_lab_frame():
    data = simulate_dataset(ENSEMBLE, trials=40, seed=1)
    cols = data.columns
    assert tuple(cols) == COLUMNS
    dt = SPEC.world.dt
    for rows in _per_trial(cols):
        assert np.allclose(cols["t"][rows], np.arange(len(rows)) * dt)
        # Every trial starts at the lab origin facing +x; its target is elsewhere.
        assert np.allclose([cols["x"][rows[0]], cols["y"][rows[0]], cols["heading"][rows[0]]], 0.0, atol=1e-6)
        target = np.array([cols["target_x"][rows[0]], cols["target_y"][rows[0]]])
        assert 1.0 - 1e-6 <= np.linalg.norm(target) <= 4.0 + 1e-6
        # Kinematics: s_{t+1} = f(s_t, a_t) with the world's gains (motor noise is in the action).
        a_v, a_w = cols["action_v"][rows[:-1]], cols["action_w"][rows[:-1]]
        v1, w1 = cols["v"][rows[1:]], cols["w"][rows[1:]]
        assert np.allclose(v1, SPEC.world.gain_v * a_v, atol=1e-5)
        assert np.allclose(w1, SPEC.world.gain_w * a_w, atol=1e-5)
        h1 = cols["heading"][rows[1:]]
        assert np.allclose(cols["x"][rows[1:]], cols["x"][rows[:-1]] + v1 * np.cos(h1) * dt, atol=1e-4)
    assert np.abs(cols["action_v"]).max() <= 1 and np.abs(cols["action_w"]).max() <= 1
    # A stopped trial's last row is its stop action.
    for rows, stopped in zip(_per_trial(cols), data.stopped):
        last = np.hypot(cols["action_v"][rows[-1]], cols["action_w"][rows[-1]])
        assert (last <= SPEC.stop_threshold) == stopped


def test_an_agent_believing_a_lower_gain_travels_farther():
    # θ ≠ φ: an agent that thinks it is slower than it is overshoots (the paper's key case).
    slow = simulate_dataset(ENSEMBLE, {"gain_v": 0.7 * SPEC.world.gain_v}, trials=200, seed=2)
    true = simulate_dataset(ENSEMBLE, {}, trials=200, seed=2)

    def progress(d):
        c = d.columns
        ends = [rows[-1] for rows in _per_trial(c)]
        tx, ty = c["target_x"][ends], c["target_y"][ends]
        return np.mean((c["x"][ends] * tx + c["y"][ends] * ty) / (tx**2 + ty**2))

    assert progress(slow) > progress(true) + 0.15


def test_motor_noise_makes_actions_vary():
    quiet = simulate_dataset(ENSEMBLE, trials=5, seed=3, action_noise=0.0)
    noisy = simulate_dataset(ENSEMBLE, trials=5, seed=3, action_noise=0.05)
    n = min(len(quiet.columns["action_v"]), len(noisy.columns["action_v"]))
    assert not np.allclose(quiet.columns["action_v"][:n], noisy.columns["action_v"][:n])


def test_bad_theta_and_world_are_refused():
    with pytest.raises(ValueError, match="outside the prior box"):
        simulate_dataset(ENSEMBLE, {"gain_v": 100.0}, trials=2)
    with pytest.raises(ValueError, match="unknown world parameter"):
        simulate_dataset(ENSEMBLE, {}, {"speed": 1.0}, trials=2)
    with pytest.raises(ValueError, match="differs from the ensemble's"):
        simulate_dataset(ENSEMBLE, {}, {"dt": 0.05}, trials=2)
