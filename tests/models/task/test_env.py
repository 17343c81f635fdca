"""Task spec, belief features and the vectorised environment."""

import math

import pytest
import torch

from models.task import belief as B
from models.task.env import FireflyEnv, rollout, sample_starts
from models.task.features import belief_features, feature_dim
from models.task.spec import TaskSpec, default_spec

SPEC = default_spec()


def test_spec_round_trips_through_json_dict():
    import json

    again = TaskSpec.from_dict(json.loads(json.dumps(SPEC.to_dict())))
    assert again == SPEC


def test_default_world_is_the_monkey_rig():
    w = SPEC.world
    assert (w.dt, w.gain_v, w.gain_w) == (0.1, 2.0, pytest.approx(math.radians(90)))
    assert SPEC.target_distance == (1.0, 4.0) and SPEC.target_angle == pytest.approx(math.radians(40))
    assert SPEC.theta_names == (
        "gain_v",
        "gain_w",
        "proc_noise_v",
        "proc_noise_w",
        "obs_noise_v",
        "obs_noise_w",
        "goal_radius",
        "action_cost_v",
        "action_cost_w",
    )
    # Gains are scaled around the world's, noises log-uniform.
    assert SPEC.theta[0].low == 0.5 * w.gain_v and SPEC.theta[0].high == 1.5 * w.gain_v
    assert [c.log for c in SPEC.theta] == [False, False, True, True, True, True, False, False, False]


def test_theta_unit_mapping_inverts_and_prior_draws_stay_in_the_box():
    gen = torch.Generator().manual_seed(0)
    theta = SPEC.sample_theta((1000,), gen, dtype=torch.float64)
    u = SPEC.theta_to_unit(theta)
    assert u.min() >= -1 and u.max() <= 1
    assert torch.allclose(SPEC.theta_from_unit(u), theta, rtol=1e-12)
    SPEC.check_theta(theta)
    # The prior centre maps to 0, the log-uniform components at their geometric mean.
    assert torch.allclose(
        SPEC.theta_to_unit(SPEC.theta_centre(torch.float64)), torch.zeros(9, dtype=torch.float64), atol=1e-12
    )


def test_stratified_draws_put_one_draw_in_every_stratum_of_every_component():
    n = 7
    theta = SPEC.stratified_theta(n, torch.Generator().manual_seed(3), dtype=torch.float64)
    assert theta.shape == (n, SPEC.theta_dim)
    SPEC.check_theta(theta)
    stratum = ((SPEC.theta_to_unit(theta) + 1) / 2 * n).floor().long()  # (n, D) in 0..n-1
    for j in range(SPEC.theta_dim):
        assert sorted(stratum[:, j].tolist()) == list(range(n)), SPEC.theta_names[j]


def test_theta_outside_the_box_and_unknown_names_are_refused():
    with pytest.raises(ValueError, match="goal_radius=5 is outside the prior box"):
        SPEC.check_theta(SPEC.theta_vector({"goal_radius": 5.0}))
    with pytest.raises(KeyError, match="unknown θ component 'gain'"):
        SPEC.theta_vector({"gain": 1.0})


def test_features_are_normalised_across_the_prior():
    gen = torch.Generator().manual_seed(1)
    n = 4096
    theta = SPEC.sample_theta((n,), gen)
    out = rollout(
        SPEC,
        lambda env: torch.rand((env.n, 2), generator=gen) * 2 - 1,
        theta,
        sample_starts(SPEC, n, gen),
        gen,
        record_beliefs=True,
    )
    feats = torch.cat([belief_features(b, torch.full((n,), t), theta, SPEC) for t, b in enumerate(out.beliefs)])
    assert feats.shape[-1] == feature_dim(SPEC)
    assert torch.isfinite(feats).all()
    assert feats.abs().max() < 2.5, feats.abs().max(0).values


def test_features_do_not_depend_on_the_orientation_of_the_frame():
    gen = torch.Generator().manual_seed(2)
    d = torch.float64
    mean = torch.randn((16, 5), generator=gen, dtype=d)
    A = torch.randn((16, 5, 5), generator=gen, dtype=d)
    cov = A @ A.transpose(-1, -2) * 0.01 + 1e-4 * torch.eye(5, dtype=d)
    theta = SPEC.sample_theta((16,), gen, dtype=d)
    steps = torch.arange(16)
    phi = 0.7
    R = torch.eye(5, dtype=d)
    R[:2, :2] = torch.tensor([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]], dtype=d)
    rotated_mean = mean @ R.T
    rotated_mean[:, 2] += phi  # heading turns with the frame
    rotated = B.Belief(rotated_mean, R @ cov @ R.T)
    f0 = belief_features(B.Belief(mean, cov), steps, theta, SPEC)
    f1 = belief_features(rotated, steps, theta, SPEC)
    assert torch.allclose(f0, f1, atol=1e-9)


def test_stop_ends_the_episode_with_the_stop_reward_and_costs_are_charged():
    env = FireflyEnv(SPEC, 2)
    start = torch.tensor([[-0.05, 0.0, 0.0, 0.0, 0.0], [-2.0, 0.0, 0.0, 0.0, 0.0]])
    theta = SPEC.theta_vector({"action_cost_v": 0.2, "action_cost_w": 0.1}).expand(2, -1).clone()
    env.reset(theta=theta, start=start)
    expected_bonus = B.stop_reward(env.belief, theta[:, SPEC.index("goal_radius")], SPEC.reward_peak)
    action = torch.tensor([[0.05, 0.05], [1.0, 0.5]])
    result = env.step(action)
    assert result.stopped.tolist() == [True, False] and result.done.tolist() == [True, False]
    assert float(result.reward[0]) == pytest.approx(float(expected_bonus[0]) - 0.2 * 0.05**2 - 0.1 * 0.05**2)
    assert float(result.reward[1]) == pytest.approx(-(0.2 + 0.1 * 0.25))
    assert env.steps.tolist() == [0, 1]
    # A finished episode no longer moves nor earns anything.
    frozen = env.state[0].clone()
    again = env.step(torch.ones(2, 2))
    assert torch.equal(env.state[0], frozen) and float(again.reward[0]) == 0.0


def test_the_world_moves_by_phi_while_the_agent_believes_theta():
    env = FireflyEnv(SPEC, 1)
    theta = SPEC.theta_vector({"gain_v": 0.5 * SPEC.world.gain_v, "obs_noise_v": 1.5, "proc_noise_v": 0.03})
    env.reset(theta=theta.unsqueeze(0), start=torch.tensor([[-3.0, 0.0, 0.0, 0.0, 0.0]]))
    for _ in range(5):
        env.step(torch.tensor([[1.0, 0.0]]))
    travelled_true = float(env.state[0, 0]) + 3.0
    travelled_believed = float(env.belief.mean[0, 0]) + 3.0
    assert travelled_true == pytest.approx(5 * SPEC.world.gain_v * SPEC.world.dt, rel=1e-5)
    # It trusts its (wrong) gain more than its very noisy optic flow: it thinks it moved ~half.
    assert travelled_believed < 0.7 * travelled_true


def test_step_limit_is_a_terminal():
    env = FireflyEnv(SPEC, 3)
    env.reset()
    done_at = None
    for t in range(SPEC.max_steps + 1):
        result = env.step(torch.tensor([[0.0, 1.0]] * 3))  # spin, never stop
        if bool(result.done.all()):
            done_at = t + 1
            break
    assert done_at == SPEC.max_steps and not bool(result.stopped.any())
