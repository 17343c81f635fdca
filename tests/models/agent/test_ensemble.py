"""Ensembles of independently trained networks: the θ-world training step, the members' moments,
the bundle format with members, and its integrity checks."""

import json
import math

import pytest
import torch

from models.agent.bundle import BundleError, Member, load_bundle, save_members_bundle
from models.agent.ensemble import ActorEnsemble, action_moments, model_policy, spread_factor
from models.agent.networks import Actor
from models.agent.td3 import config_to_dict, executed_action, preset
from models.agent.training import assemble_ensemble, config_differences, recipe_differences, same_recipe
from models.task.env import THETA_WORLD, FireflyEnv
from models.task.features import feature_dim
from models.task.spec import default_spec

SPEC = default_spec()


def _actors(k: int, seed: int = 0) -> list[Actor]:
    torch.manual_seed(seed)
    return [Actor(feature_dim(SPEC), (16, 16)) for _ in range(k)]


def test_the_theta_world_moves_by_the_agents_own_gains_and_noise():
    """Under THETA_WORLD the executed velocity is θ's gain times the action plus θ's process noise;
    in the rig it is φ's gain exactly (no process noise there)."""
    n = 4000
    theta = SPEC.theta_vector({"gain_v": 1.2, "gain_w": 2.0, "proc_noise_v": 0.3, "proc_noise_w": 0.03})
    action = torch.tensor([[0.5, -0.4]]).expand(n, 2)
    moved = {}
    for name, world in (("theta", THETA_WORLD), ("rig", None)):
        env = FireflyEnv(SPEC, n, generator=torch.Generator().manual_seed(1), world=world)
        env.reset(theta=theta.expand(n, -1).clone())
        env.step(action)
        moved[name] = env.state[:, 3:5]
    v, w = moved["theta"].unbind(-1)
    assert float(v.mean()) == pytest.approx(1.2 * 0.5, abs=0.03) and float(v.std()) == pytest.approx(0.3, rel=0.05)
    assert float(w.mean()) == pytest.approx(2.0 * -0.4, abs=0.01) and float(w.std()) == pytest.approx(0.03, rel=0.05)
    rig = moved["rig"]
    assert torch.allclose(rig, torch.tensor([[SPEC.world.gain_v * 0.5, SPEC.world.gain_w * -0.4]]).expand(n, 2))


def test_training_executes_every_action_with_the_motor_noise_of_the_data():
    """executed_action adds N(0, σ²) to each channel, stop actions included, clipped at ±1; the
    intended action is what the replay keeps (a different tensor)."""
    gen = torch.Generator().manual_seed(2)
    stop = torch.zeros((20000, 2))
    out = executed_action(stop, 0.05, gen)
    assert float(out.std(0).min()) == pytest.approx(0.05, rel=0.03) and float(out.mean(0).abs().max()) < 0.002
    # With that noise a stop at the origin is still a stop (‖a‖ ≤ 0.1) only this often: 1 − e^{−2}.
    assert float((out.norm(dim=-1) <= 0.1).float().mean()) == pytest.approx(1 - math.exp(-2), abs=0.01)
    full = torch.ones((1000, 2))
    assert float(executed_action(full, 0.05, gen).max()) <= 1.0
    assert executed_action(stop, 0.0, gen) is stop
    cfg = preset("default")
    assert cfg.world == "theta" and cfg.motor_noise == 0.05


def test_members_moments_are_the_mean_and_another_networks_variance():
    """action_moments: the members' mean and (1 + 1/K) times their sample variance, per channel;
    ActorEnsemble's calls stack its members'; the mean is a policy like any actor's."""
    members = _actors(4)
    ens = ActorEnsemble(members)
    x = torch.randn(7, feature_dim(SPEC))
    stacked = ens.members_forward(x)
    assert stacked.shape == (4, 7, 2)
    mean, spread = action_moments(stacked)
    assert torch.allclose(mean, torch.stack([m(x) for m in members]).mean(0))
    assert torch.allclose(spread, stacked.var(0) * (1 + 1 / 4)) and spread_factor(4) == 1.25
    assert torch.allclose(ens(x), mean)
    k = 14  # the belief part: the rest is θ
    assert torch.allclose(ens.forward_split(x[:, :k], x[:, k:]), stacked, atol=1e-6)
    with pytest.raises(ValueError):
        ActorEnsemble(members[:1])


def test_the_models_policy_adds_the_members_spread_to_the_motor_noise():
    """model_policy simulates the inverse's own model: mean + N(0, σ² + spread) per channel."""
    ens = ActorEnsemble(_actors(3, seed=4))
    n = 6000
    env = FireflyEnv(SPEC, n)
    env.reset(
        theta=SPEC.theta_centre().expand(n, -1).clone(),
        start=torch.zeros((n, 5)) + torch.tensor([-2.0, 0.3, 0.0, 0.0, 0.0]),
    )
    sigma = torch.tensor([0.02, 0.1])
    actions = model_policy(ens, sigma, torch.Generator().manual_seed(5))(env)
    mean, spread = action_moments(ens.members_forward(env.features()))
    expected_std = torch.sqrt(sigma**2 + spread[0])
    assert torch.allclose(actions.std(0), expected_std, rtol=0.05)
    assert torch.allclose(actions.mean(0), mean[0], atol=3 * float(expected_std.max()) / math.sqrt(n))


def _write_members(tmp_path, k=3):
    members = [
        Member(a, seed, {"passed": True, "checks": {}}, {"wall_s": 1.0})
        for seed, a in enumerate(_actors(k, seed=6), start=11)
    ]
    training = {"world": "theta", "motor_noise": 0.05, "seeds": [m.seed for m in members]}
    manifest = save_members_bundle(
        tmp_path / "ens", SPEC, members, name="firefly", training=training, metrics={"passed": True}
    )
    return manifest, members


def test_a_bundle_of_members_round_trips_and_records_each(tmp_path):
    manifest, members = _write_members(tmp_path)
    assert manifest["format"] == "irc-ensemble/2" and [m["seed"] for m in manifest["members"]] == [11, 12, 13]
    assert len({m["weights_sha256"] for m in manifest["members"]}) == 3
    # A policy trained under θ serves any rig whose gains and process noise lie in the θ box.
    support = manifest["world_support"]
    assert support["gain_v"] == [1.0, 3.0] and support["proc_noise_v"] == [0.0, 1.5] and support["dt"] == 0.1
    ens = load_bundle(tmp_path / "ens")
    assert ens.size == 3 and ens.sha256 == manifest["weights_sha256"]
    x = torch.randn(5, feature_dim(SPEC))
    for k, m in enumerate(members):
        assert torch.equal(ens.member(k).actor(x), m.actor(x))
    assert torch.allclose(ens.actor(x), torch.stack([m.actor(x) for m in members]).mean(0))


def test_a_bundle_with_a_missing_or_altered_member_is_refused_whole(tmp_path):
    _write_members(tmp_path)
    path = tmp_path / "ens"
    weights = path / "member-1.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 1
    weights.write_bytes(bytes(data))
    with pytest.raises(BundleError, match="member 1"):
        load_bundle(path)
    weights.unlink()
    with pytest.raises(BundleError, match="member 1.*missing"):
        load_bundle(path)
    # A manifest that drops a member fails the set's digest, though every listed file is intact.
    _write_members(tmp_path)
    manifest = json.loads((path / "manifest.json").read_text())
    manifest["members"] = manifest["members"][:2]
    (path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(BundleError, match="digest"):
        load_bundle(path)


def test_members_must_share_one_recipe_and_not_a_seed():
    base = {"seed": 1, "threads": 1, "world": "theta", "total_updates": 10}
    same_recipe([base, {**base, "seed": 2, "threads": 2}])
    with pytest.raises(ValueError, match="total_updates"):
        same_recipe([base, {**base, "seed": 2, "total_updates": 11}])
    with pytest.raises(ValueError, match="seed"):
        same_recipe([base, dict(base)])


def test_a_bundle_of_another_recipe_is_told_apart_from_one_of_the_same():
    """recipe_differences: seeds and run settings aside, any training setting, the architecture or
    the task makes another recipe."""
    default = load_bundle("default").manifest
    training = default["training"]
    assert recipe_differences(default, {**default, "training": {**training, "seeds": [9], "threads": 2}}) == []
    wider = {**training, "actor_hidden": [256, 256]}
    assert recipe_differences(default, {**default, "training": wider}) == ["training.actor_hidden"]
    assert "training.world" in recipe_differences(default, load_bundle("single").manifest)
    assert recipe_differences(default, {**default, "architecture": {}})[0] == "architecture"
    # `irc train --config default` trains more networks of the shipped default's recipe
    assert config_differences(training, config_to_dict(preset("default", seed=201))) == []


@pytest.mark.integration  # the set's quality checks roll out every reference controller: about a minute
def test_members_of_one_recipe_assemble_with_the_sets_checks(tmp_path):
    """Two one-network bundles of one recipe join into one ensemble bundle whose metrics judge the
    mean policy and report how far the members disagree; bundles of two recipes do not join."""
    from models.agent.bundle import save_bundle
    from models.agent.td3 import config_to_dict

    bundles = []
    for seed, actor in zip((1, 2), _actors(2, seed=9)):
        training = config_to_dict(preset("quick", seed=seed))
        metrics = {
            "passed": True,
            "checks": {"success_centre": True, "return_centre_vs_reference": True, "return_prior_vs_reference": True},
            "training": {"wall_s": 1.0},
        }
        save_bundle(tmp_path / f"m{seed}", SPEC, actor, name="firefly", training=training, seed=seed, metrics=metrics)
        bundles.append(load_bundle(tmp_path / f"m{seed}"))
    manifest = assemble_ensemble(bundles, tmp_path / "ens", quick_quality=True)
    metrics = manifest["metrics"]
    assert set(metrics["checks"]) == {
        "every_member_performs",
        "mean_policy_success_centre",
        "mean_policy_return_centre_vs_reference",
        "mean_policy_return_prior_vs_reference",
        "every_component_visible",
    }
    assert metrics["checks"]["every_member_performs"] and metrics["passed"] == all(metrics["checks"].values())
    assert metrics["agreement"]["members"] == 2 and metrics["agreement"]["action_w"]["median_sd"] > 0
    assert manifest["training"]["seeds"] == [1, 2] and "seed" not in manifest["training"]
    assert [m["training"] for m in manifest["members"]] == [{"wall_s": 1.0}] * 2
    assert load_bundle(tmp_path / "ens").size == 2
    other = config_to_dict(preset("quick", seed=3, total_updates=10))
    save_bundle(tmp_path / "m3", SPEC, _actors(1)[0], name="firefly", training=other, seed=3, metrics={"passed": True})
    with pytest.raises(ValueError, match="total_updates"):
        assemble_ensemble([bundles[0], load_bundle(tmp_path / "m3")], tmp_path / "bad")


def test_a_member_whose_bundle_is_whole_is_not_trained_again(tmp_path, monkeypatch):
    """train_ensemble's member process: a bundle an earlier, stopped run wrote whole is kept (a
    rerun trains only the members still missing); a damaged one is trained again."""
    import shutil

    from models.agent import training
    from models.agent.bundle import shipped_path
    from models.agent.td3 import config_to_dict

    trained = []
    monkeypatch.setattr(training, "run_training", lambda *a, **k: trained.append(a[2]))
    whole = tmp_path / "seed-1"
    shutil.copytree(shipped_path("single"), whole)
    assert training._train_member({}, {}, str(whole), str(tmp_path / "seed-1.checkpoint"), True) == str(whole)
    assert trained == []
    damaged = tmp_path / "seed-2"
    shutil.copytree(shipped_path("single"), damaged)
    weights = damaged / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8] + b"\0" * 8)
    spec, cfg = load_bundle("single").spec, preset("quick", seed=2)
    training._train_member(spec.to_dict(), config_to_dict(cfg), str(damaged), str(tmp_path / "c"), True)
    assert trained == [damaged]  # its checkpoint, if any, is where it resumes from
