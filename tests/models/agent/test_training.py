"""TD3 trainer: terminal masking, checkpoint/resume, progress, and the bundle format."""

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from models.agent.bundle import BundleError, load_bundle, save_bundle
from models.agent.networks import Actor
from models.agent.td3 import TrainProgress, checkpoint_counters, preset, td3_target, train
from models.task.features import feature_dim
from models.task.spec import default_spec

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds

SPEC = default_spec()


def test_td3_target_does_not_bootstrap_through_a_terminal():
    reward = torch.tensor([1.0, 2.0])
    q1, q2 = torch.tensor([5.0, 7.0]), torch.tensor([6.0, 3.0])
    done = torch.tensor([0.0, 1.0])
    y = td3_target(reward, done, q1, q2, gamma=0.9)
    assert y.tolist() == pytest.approx([1.0 + 0.9 * 5.0, 2.0])


def test_stop_actions_of_the_gated_actor_are_reachable():
    actor = Actor(feature_dim(SPEC), (16, 16))
    with torch.no_grad():
        actor.net[-1].bias[-1] = -10.0  # gate closed
    a = actor(torch.zeros(3, feature_dim(SPEC)))
    assert bool((a.norm(dim=-1) <= SPEC.stop_threshold).all())
    assert bool((a.abs() <= 1).all())


TINY = dict(
    n_envs=32,
    total_updates=120,
    updates_per_step=2,
    batch_size=32,
    actor_hidden=(32, 32),
    critic_hidden=(32, 32),
    replay_size=10_000,
    bc_updates=30,
    critic_warmup_updates=20,
    learning_starts=2,
    eval_every=40,
    eval_episodes=32,
    checkpoint_every=40,
    guide_decay_updates=100,
)


def test_training_reports_progress_and_resumes_from_its_checkpoint(tmp_path):
    seen: list[TrainProgress] = []
    cfg = preset("quick", **TINY)
    first = train(
        SPEC, cfg.__class__(**{**cfg.__dict__, "total_updates": 80}), checkpoint_dir=tmp_path, callback=seen.append
    )
    assert first.updates == 80 and seen and seen[-1].updates == 80
    assert (tmp_path / "checkpoint.safetensors").exists()
    assert checkpoint_counters(tmp_path)["updates"] == 80
    assert not list(tmp_path.glob("*.tmp"))
    resumed = train(SPEC, cfg, checkpoint_dir=tmp_path, callback=seen.append)
    # It continues from 80, not from zero, with the counters carried over.
    assert resumed.updates == 120
    assert resumed.env_steps > first.env_steps and resumed.episodes >= first.episodes
    updates_after_resume = [p.updates for p in seen if p.updates > 80]
    assert updates_after_resume and min(updates_after_resume) <= 80 + 2 * cfg.updates_per_step


def test_training_stops_when_asked():
    cfg = preset("quick", **TINY)
    calls = {"n": 0}

    def should_stop():
        calls["n"] += 1
        return calls["n"] > 5

    result = train(SPEC, cfg, should_stop=should_stop)
    assert result.updates < cfg.total_updates


def _bundle(tmp_path, actor=None):
    actor = actor or Actor(feature_dim(SPEC), (16, 16))
    return save_bundle(
        tmp_path / "b", SPEC, actor, name="firefly", training={"preset": "test"}, seed=3, metrics={"note": "unit test"}
    ), actor


def test_bundle_round_trip_gives_the_same_actions(tmp_path):
    manifest, actor = _bundle(tmp_path)
    ens = load_bundle(tmp_path / "b")
    x = torch.randn(5, feature_dim(SPEC))
    assert torch.equal(ens.actor(x), actor(x).detach())
    assert ens.spec == SPEC and ens.sha256 == manifest["weights_sha256"]
    on_disk = json.loads((tmp_path / "b" / "manifest.json").read_text())
    for key in (
        "task",
        "theta",
        "dt",
        "world_support",
        "architecture",
        "features",
        "training",
        "seed",
        "code_version",
        "metrics",
        "weights_sha256",
    ):
        assert key in on_disk
    assert [t["name"] for t in on_disk["theta"]] == list(SPEC.theta_names)


def test_tampered_weights_are_refused(tmp_path):
    _bundle(tmp_path)
    weights = tmp_path / "b" / "weights.safetensors"
    tensors = load_file(str(weights))
    first = sorted(tensors)[0]
    tensors[first] = tensors[first] + 1e-3
    save_file(tensors, str(weights))
    with pytest.raises(BundleError, match="does not match the manifest"):
        load_bundle(tmp_path / "b")


def test_not_a_bundle_is_a_clear_error(tmp_path):
    with pytest.raises(BundleError, match="is not an ensemble bundle"):
        load_bundle(tmp_path)
