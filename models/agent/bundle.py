"""Ensemble bundles: a folder with `manifest.json` and the weights.

Format irc-ensemble/1 holds one network (`weights.safetensors`); irc-ensemble/2 holds K ≥ 2
networks of one recipe trained from different seeds (`member-0.safetensors` …), each with its own
sha256, seed, training record and quality metrics in the manifest's `members`, and the set's
metrics beside them. The manifest carries the task spec (θ names, order, units and prior box; Δt;
the world), the world support, the network architecture, the feature layout, the training
config, the code version and the sha256 of every weights file, each checked before anything is
loaded: a bundle with a missing or altered member is refused whole. `weights_sha256` is the
set's digest (one file's sha256 for format 1), what the registry records. Weights are never
pickled and nothing here calls torch.load.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Callable

import torch
from safetensors.torch import load_file, save_file

from models.agent.ensemble import ActorEnsemble
from models.agent.networks import Actor
from models.task.env import Policy, actor_policy
from models.task.features import BELIEF_FEATURES, feature_dim
from models.task.spec import TaskSpec

BUNDLE_FORMAT = "irc-ensemble/1"  # one network
MEMBERS_FORMAT = "irc-ensemble/2"  # K networks of one recipe
FEATURES_VERSION = "firefly-belief-v1"
MANIFEST, WEIGHTS = "manifest.json", "weights.safetensors"
# The ensembles shipped inside the package: the single network the service started with, and the
# default, K networks trained under θ (see docs/science/ensemble.md).
SHIPPED = {"default": "firefly-default", "single": "firefly-single"}


class BundleError(ValueError):
    """A bundle that cannot be used: missing files, wrong format or failed integrity check."""


@dataclass
class Ensemble:
    """A loaded bundle: its task, its network(s) (an Actor, or an ActorEnsemble of K members) and
    its manifest."""

    spec: TaskSpec
    actor: Actor | ActorEnsemble
    manifest: dict
    path: Path | None = None

    @property
    def sha256(self) -> str:
        return self.manifest["weights_sha256"]

    @property
    def size(self) -> int:
        """How many networks: 1, or the members."""
        return self.actor.size if isinstance(self.actor, ActorEnsemble) else 1

    def policy(self) -> Policy:
        """The mean action of the networks (one network's own), as a policy."""
        return actor_policy(self.actor)

    def member(self, k: int) -> Ensemble:
        """Member k alone (a one-network Ensemble with this manifest): what one network would do."""
        if not isinstance(self.actor, ActorEnsemble):
            if k != 0:
                raise IndexError(f"a one-network bundle has member 0 only, not {k}")
            return self
        return Ensemble(self.spec, self.actor.members[k], self.manifest, self.path)


def world_support(spec: TaskSpec) -> dict:
    """The worlds a policy trained under θ serves: the spec's Δt, and gains and process noise within
    the θ box (the world enters the inverse only through the recorded states, the policy does not
    depend on it; beyond the box the agent would see velocities it never met in training)."""
    box = {c.name: (c.low, c.high) for c in spec.theta}
    return {
        "dt": spec.world.dt,
        "gain_v": list(box["gain_v"]),
        "gain_w": list(box["gain_w"]),
        "proc_noise_v": [0.0, box["proc_noise_v"][1]],
        "proc_noise_w": [0.0, box["proc_noise_w"][1]],
    }


def rig_support(spec: TaskSpec) -> dict:
    """The worlds a policy trained in the spec's own rig serves: that rig only."""
    w = spec.world
    return {
        "dt": w.dt,
        "gain_v": [w.gain_v, w.gain_v],
        "gain_w": [w.gain_w, w.gain_w],
        "proc_noise_v": [w.proc_noise_v, w.proc_noise_v],
        "proc_noise_w": [w.proc_noise_w, w.proc_noise_w],
    }


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def code_version() -> str:
    """The project's git commit when run from a checkout, else the installed package version."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short=12", "HEAD"], cwd=here, capture_output=True, text=True, timeout=5
        )
        if out.returncode == 0 and out.stdout.strip():
            dirty = subprocess.run(
                ["git", "status", "--porcelain", "--", "."], cwd=here, capture_output=True, text=True, timeout=5
            ).stdout.strip()
            return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version

    try:
        return "irc-lab-service " + version("irc-lab-service")
    except PackageNotFoundError:
        return "unknown"


def _support(spec: TaskSpec, training: dict) -> dict:
    return world_support(spec) if training.get("world", "rig") == "theta" else rig_support(spec)


def _architecture(spec: TaskSpec, actor: Actor) -> dict:
    return {
        "actor": {
            "type": "gated-mlp",
            "feature_dim": feature_dim(spec),
            "hidden": list(actor_hidden(actor)),
            "activation": "relu",
            "output": "tanh(move) * sigmoid(gate)",
        }
    }


def _features(spec: TaskSpec) -> dict:
    return {
        "version": FEATURES_VERSION,
        "belief_features": BELIEF_FEATURES,
        "log_var_range": list(spec.feature_log_var_range),
        "distance_scale": spec.target_distance[1],
        "max_steps": spec.max_steps,
        "theta": "mapped to [-1, 1] through the prior box",
    }


def _actor_tensors(actor: Actor) -> dict[str, torch.Tensor]:
    return {f"actor.{k}": v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}


def _write_bundle(
    out_dir: Path, weights: dict[str, dict[str, torch.Tensor]], fmt: str, manifest_of: Callable[[dict[str, str]], dict]
) -> dict:
    """Write weights files (name → tensors) and the manifest `manifest_of(sha256 per file)` atomically:
    into a temporary sibling folder, then renamed into place. Returns the manifest."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        digests = {}
        for file, tensors in weights.items():
            save_file(tensors, str(tmp / file), metadata={"format": fmt})
            digests[file] = sha256_file(tmp / file)
        manifest = manifest_of(digests)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=False) + "\n")
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; a bundle is meant to be read by others
        for f in tmp.iterdir():
            os.chmod(f, 0o644)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


def _common_manifest(spec: TaskSpec, actor: Actor, fmt: str, name: str, training: dict) -> dict:
    return {
        "format": fmt,
        "name": name,
        "task": spec.to_dict(),
        "theta": [
            {
                "name": c.name,
                "unit": c.unit,
                "low": c.low,
                "high": c.high,
                "scale": "log-uniform" if c.log else "uniform",
            }
            for c in spec.theta
        ],
        "dt": spec.world.dt,
        "world_support": _support(spec, training),
        "architecture": _architecture(spec, actor),
        "features": _features(spec),
        "training": training,
    }


def save_bundle(
    out_dir: Path,
    spec: TaskSpec,
    actor: Actor,
    *,
    name: str,
    training: dict,
    seed: int,
    metrics: dict,
    extra: dict | None = None,
) -> dict:
    """Write a one-network bundle (format 1). Returns the manifest."""

    def manifest_of(digests: dict[str, str]) -> dict:
        return {
            **_common_manifest(spec, actor, BUNDLE_FORMAT, name, training),
            "seed": seed,
            "code_version": code_version(),
            "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "metrics": metrics,
            "weights_sha256": digests[WEIGHTS],
            **(extra or {}),
        }

    return _write_bundle(out_dir, {WEIGHTS: _actor_tensors(actor)}, BUNDLE_FORMAT, manifest_of)


def member_file(k: int) -> str:
    return f"member-{k}.safetensors"


def set_digest(member_digests: list[str]) -> str:
    """The digest of a set of members: sha256 over their files' sha256s in order."""
    return hashlib.sha256("\n".join(member_digests).encode()).hexdigest()


@dataclass(frozen=True)
class Member:
    """One trained network of an ensemble version, as save_members_bundle takes it."""

    actor: Actor
    seed: int
    metrics: dict  # its own quality checks
    training: dict  # its training record (wall time, updates, …)


def save_members_bundle(
    out_dir: Path,
    spec: TaskSpec,
    members: list[Member],
    *,
    name: str,
    training: dict,
    metrics: dict,
    extra: dict | None = None,
) -> dict:
    """Write a bundle of K ≥ 2 networks of one recipe (format 2): `training` is the shared config
    (its seed field is the first member's), `metrics` the set's checks. Returns the manifest."""
    if len(members) < 2:
        raise ValueError("an ensemble bundle needs at least 2 members")
    hidden = {actor_hidden(m.actor) for m in members}
    if len(hidden) != 1:
        raise ValueError(f"members differ in architecture: {sorted(hidden)}")

    def manifest_of(digests: dict[str, str]) -> dict:
        files = [member_file(k) for k in range(len(members))]
        return {
            **_common_manifest(spec, members[0].actor, MEMBERS_FORMAT, name, training),
            "members": [
                {
                    "weights": f,
                    "weights_sha256": digests[f],
                    "seed": m.seed,
                    "metrics": m.metrics,
                    "training": m.training,
                }
                for f, m in zip(files, members)
            ],
            "seed": members[0].seed,
            "code_version": code_version(),
            "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "metrics": metrics,
            "weights_sha256": set_digest([digests[f] for f in files]),
            **(extra or {}),
        }

    weights = {member_file(k): _actor_tensors(m.actor) for k, m in enumerate(members)}
    return _write_bundle(out_dir, weights, MEMBERS_FORMAT, manifest_of)


def actor_hidden(actor: Actor) -> tuple[int, ...]:
    linears = [m for m in actor.net if isinstance(m, torch.nn.Linear)]
    return tuple(m.out_features for m in linears[:-1])


def shipped_path(name: str = "default") -> Path:
    if name not in SHIPPED:
        raise BundleError(f"no shipped ensemble named {name!r}; shipped: {', '.join(SHIPPED)}")
    return Path(str(resources.files("models") / "ensembles" / SHIPPED[name]))


def resolve_path(ref: str | Path) -> Path:
    """A shipped name ('default') or a path to a bundle folder."""
    if isinstance(ref, str) and ref in SHIPPED:
        return shipped_path(ref)
    return Path(ref)


def read_manifest(path: Path) -> dict:
    """The manifest of the bundle at path (either format), after checking that its files exist."""
    path = Path(path)
    manifest_file = path / MANIFEST
    if not manifest_file.is_file():
        raise BundleError(f"{path} is not an ensemble bundle (needs {MANIFEST})")
    try:
        manifest = json.loads(manifest_file.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{manifest_file}: invalid JSON ({e})") from None
    fmt = manifest.get("format")
    if fmt not in (BUNDLE_FORMAT, MEMBERS_FORMAT):
        raise BundleError(f"{path}: unsupported bundle format {fmt!r}")
    for k, file in enumerate(weight_files(manifest)):
        if not (path / file).is_file():
            what = WEIGHTS if fmt == BUNDLE_FORMAT else f"member {k}'s weights {file}"
            raise BundleError(f"{path} is not a complete ensemble bundle: {what} is missing")
    return manifest


def weight_files(manifest: dict) -> list[str]:
    """The weights files a manifest names, in member order."""
    if manifest.get("format") == MEMBERS_FORMAT:
        members = manifest.get("members")
        if not isinstance(members, list) or len(members) < 2:
            raise BundleError("an ensemble manifest needs at least 2 members")
        return [str(m.get("weights")) for m in members]
    return [WEIGHTS]


def _checked_digests(path: Path, manifest: dict) -> list[str]:
    """Every weights file's sha256, checked against the manifest's (and the set's digest)."""
    files = weight_files(manifest)
    expected = (
        [m.get("weights_sha256") for m in manifest["members"]]
        if manifest["format"] == MEMBERS_FORMAT
        else [manifest.get("weights_sha256")]
    )
    actual = [sha256_file(path / f) for f in files]
    for k, (file, a, e) in enumerate(zip(files, actual, expected)):
        if a != e:
            who = "weights" if manifest["format"] == BUNDLE_FORMAT else f"member {k}'s weights ({file})"
            raise BundleError(
                f"{path}: {who} sha256 {a[:12]}… does not match the manifest's {str(e)[:12]}…; refusing to load"
            )
    if manifest["format"] == MEMBERS_FORMAT and set_digest(actual) != manifest.get("weights_sha256"):
        raise BundleError(f"{path}: the members' digest does not match the manifest's weights_sha256; refusing to load")
    return actual


def load_bundle(ref: str | Path = "default", device: str | torch.device = "cpu") -> Ensemble:
    """Load a bundle after checking the sha256 of every weights file against the manifest."""
    path = resolve_path(ref)
    manifest = read_manifest(path)
    _checked_digests(path, manifest)
    spec = TaskSpec.from_dict(manifest["task"])
    arch = manifest["architecture"]["actor"]
    if manifest["features"]["version"] != FEATURES_VERSION or arch["feature_dim"] != feature_dim(spec):
        raise BundleError(f"{path}: feature layout {manifest['features']['version']} is not supported")
    actors = []
    for file in weight_files(manifest):
        actor = Actor(arch["feature_dim"], tuple(arch["hidden"]))
        tensors = load_file(str(path / file))
        actor.load_state_dict({k[len("actor.") :]: v for k, v in tensors.items() if k.startswith("actor.")})
        actor.to(device).eval()
        for p in actor.parameters():
            p.requires_grad_(False)
        actors.append(actor)
    network = actors[0] if len(actors) == 1 else ActorEnsemble(actors).eval()
    return Ensemble(spec, network, manifest, path)
