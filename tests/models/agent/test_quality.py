"""Reference controllers, quality checks, and the shipped default ensemble."""

import pytest
import torch

from models.agent.bundle import load_bundle, shipped_path
from models.agent.controllers import ScriptedController, reference_grid
from models.agent.quality import behaviour, best_reference, performance, sensitivity
from models.task.env import rollout, sample_starts
from models.task.spec import default_spec

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds

SPEC = default_spec()


def test_scripted_controller_catches_fireflies_when_theta_equals_phi():
    gen = torch.Generator().manual_seed(0)
    n = 256
    theta = SPEC.theta_at_world().expand(n, -1).clone()
    out = rollout(
        SPEC, ScriptedController(speed=1.0, stop_distance=0.1), theta, sample_starts(SPEC, n, gen), gen, record=True
    )
    assert out.success(theta[:, SPEC.index("goal_radius")]).float().mean() > 0.95
    assert out.returns.mean() > 0
    stats = behaviour(out, SPEC.world.dt)
    # Drives at full speed except while turning and on the shortened landing step.
    assert 0.6 * SPEC.world.gain_v < float(stats["speed"].mean()) <= SPEC.world.gain_v + 1e-6
    assert float((stats["overshoot"] - 1).abs().mean()) < 0.1


def test_best_reference_slows_down_when_moving_is_expensive():
    gen = torch.Generator().manual_seed(1)
    n = 128
    cheap = SPEC.theta_vector({"action_cost_v": 0.0})
    dear = SPEC.theta_vector({"action_cost_v": SPEC.theta[SPEC.index("action_cost_v")].high})
    theta = torch.cat((cheap.expand(n, -1), dear.expand(n, -1)))
    start = sample_starts(SPEC, n, gen).repeat(2, 1)
    group = torch.arange(2).repeat_interleave(n)
    out, best = best_reference(SPEC, theta, start, group, seed=2)
    grid = reference_grid()
    assert grid[int(best[1])].speed < grid[int(best[0])].speed
    assert out.returns[:n].mean() > out.returns[n:].mean()  # costs are paid


@pytest.fixture(scope="module")
def shipped():
    """The single network the service shipped first (firefly:1), trained in the rig's world."""
    return load_bundle("single")


@pytest.fixture(scope="module")
def default():
    """The default ensemble: four networks of one recipe, trained under θ."""
    return load_bundle("default")


def test_shipped_ensemble_is_small_and_passes_its_quality_checks(shipped):
    size = sum(f.stat().st_size for f in shipped_path("single").iterdir())
    assert size < 1_000_000
    metrics = shipped.manifest["metrics"]
    assert metrics["passed"], metrics["checks"]
    centre = metrics["performance"]["centre"]
    assert centre["ensemble"]["success_rate"] >= 0.8
    assert centre["ensemble"]["mean_return"] >= centre["reference"]["mean_return"]
    assert metrics["training"]["wall_s"] < 30 * 60


def test_the_default_is_four_networks_of_one_recipe_trained_under_theta(default):
    """Four members with distinct seeds, each passing its performance checks, the set passing its
    own; trained in the world of θ with the data's motor noise, so it serves rigs across the θ box;
    small enough to ship; and its mean policy's stored performance is reproduced from the weights."""
    from models.task.env import THETA_WORLD

    manifest = default.manifest
    assert default.size == 4 and len({m["seed"] for m in manifest["members"]}) == 4
    assert manifest["training"]["world"] == "theta" and manifest["training"]["motor_noise"] == 0.05
    assert manifest["metrics"]["passed"], manifest["metrics"]["checks"]
    assert all(m["metrics"]["checks"]["return_prior_vs_reference"] for m in manifest["members"])
    assert manifest["world_support"]["gain_v"] == [1.0, 3.0]
    assert sum(f.stat().st_size for f in shipped_path("default").iterdir()) < 1_000_000
    again = performance(default.spec, default.actor, seed=manifest["seed"], world=THETA_WORLD, motor_noise=0.05)
    stored = manifest["metrics"]["performance"]
    for where in ("centre", "prior"):
        for key in ("success_rate", "mean_return"):
            assert again[where]["ensemble"][key] == pytest.approx(stored[where]["ensemble"][key], rel=1e-4, abs=1e-6)


def test_shipped_metrics_are_reproduced_from_the_bundle(shipped):
    """The stored numbers are computed, not written down: recompute them from the weights."""
    seed = shipped.manifest["seed"]
    again = performance(shipped.spec, shipped.actor, seed=seed)
    stored = shipped.manifest["metrics"]["performance"]
    for where in ("centre", "prior"):
        for who in ("ensemble", "reference"):
            for key in ("success_rate", "mean_return", "stop_error_m"):
                assert again[where][who][key] == pytest.approx(stored[where][who][key], rel=1e-4, abs=1e-6)


def test_believed_gain_changes_behaviour_as_a_rational_agent_would(shipped):
    table = sensitivity(shipped.spec, shipped.actor, seed=5, points=3, n_starts=64)
    gain = table["gain_v"]
    # Believing a higher gain, the agent thinks it travels farther per step and stops short.
    assert gain["ensemble_effect"]["overshoot"]["delta"] < -0.2 and gain["visible"]
    assert gain["direction_agrees_with_reference"]["overshoot"]
    # The same sweep through the θ input alone moves behaviour the same way.
    assert gain["theta_input_only_effect"]["overshoot"]["delta"] < 0
    cost = table["action_cost_v"]
    assert cost["ensemble_effect"]["speed"]["delta"] < 0  # expensive moves: slower
    # A wider subjective reward makes the same uncertainty cost less: more value at stake.
    radius = table["goal_radius"]
    assert radius["value_at_target"][-1] > radius["value_at_target"][0]
    noise = table["proc_noise_v"]
    assert noise["value_at_target_relative_change"] < 0
