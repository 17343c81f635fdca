"""Ensemble bundles: a folder with `manifest.json` and `weights.safetensors`.

The manifest carries the task spec (θ names, order, units and prior box; Δt; the world), the
network architecture, the feature layout, the training config and seed, the code version, the
quality metrics and the sha256 of the weights file, which is checked before anything is loaded.
Weights are never pickled and nothing here calls torch.load.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from models.task.env import Policy, actor_policy
from models.task.features import BELIEF_FEATURES, feature_dim
from models.agent.networks import Actor
from models.task.spec import TaskSpec

BUNDLE_FORMAT = "irc-ensemble/1"
FEATURES_VERSION = "firefly-belief-v1"
MANIFEST, WEIGHTS = "manifest.json", "weights.safetensors"
SHIPPED = {"default": "firefly-default"}  # names of the ensembles shipped inside the package


class BundleError(ValueError):
    """A bundle that cannot be used: missing files, wrong format or failed integrity check."""


@dataclass
class Ensemble:
    spec: TaskSpec
    actor: Actor
    manifest: dict
    path: Path | None = None

    @property
    def sha256(self) -> str:
        return self.manifest["weights_sha256"]

    def policy(self) -> Policy:
        return actor_policy(self.actor)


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
        out = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            dirty = subprocess.run(["git", "status", "--porcelain", "--", "."], cwd=here,
                                   capture_output=True, text=True, timeout=5).stdout.strip()
            return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        pass
    from importlib.metadata import PackageNotFoundError, version
    try:
        return "irc-lab-service " + version("irc-lab-service")
    except PackageNotFoundError:
        return "unknown"


def save_bundle(out_dir: Path, spec: TaskSpec, actor: Actor, *, name: str, training: dict, seed: int,
                metrics: dict, extra: dict | None = None) -> dict:
    """Write a bundle atomically (into a temporary sibling folder, then renamed). Returns the manifest."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        tensors = {f"actor.{k}": v.detach().cpu().contiguous() for k, v in actor.state_dict().items()}
        save_file(tensors, str(tmp / WEIGHTS), metadata={"format": BUNDLE_FORMAT})
        manifest = {
            "format": BUNDLE_FORMAT,
            "name": name,
            "task": spec.to_dict(),
            "theta": [{"name": c.name, "unit": c.unit, "low": c.low, "high": c.high,
                       "scale": "log-uniform" if c.log else "uniform"} for c in spec.theta],
            "dt": spec.world.dt,
            "world_support": {"dt": spec.world.dt, "gain_v": [spec.world.gain_v, spec.world.gain_v],
                              "gain_w": [spec.world.gain_w, spec.world.gain_w],
                              "proc_noise_v": [spec.world.proc_noise_v, spec.world.proc_noise_v],
                              "proc_noise_w": [spec.world.proc_noise_w, spec.world.proc_noise_w]},
            "architecture": {"actor": {"type": "gated-mlp", "feature_dim": feature_dim(spec),
                                       "hidden": list(actor_hidden(actor)), "activation": "relu",
                                       "output": "tanh(move) * sigmoid(gate)"}},
            "features": {"version": FEATURES_VERSION, "belief_features": BELIEF_FEATURES,
                         "log_var_range": list(spec.feature_log_var_range),
                         "distance_scale": spec.target_distance[1], "max_steps": spec.max_steps,
                         "theta": "mapped to [-1, 1] through the prior box"},
            "training": training,
            "seed": seed,
            "code_version": code_version(),
            "created_at": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "metrics": metrics,
            "weights_sha256": sha256_file(tmp / WEIGHTS),
            **(extra or {}),
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=False) + "\n")
        os.chmod(tmp, 0o755)  # mkdtemp makes it private; a bundle is meant to be read by others
        for f in (MANIFEST, WEIGHTS):
            os.chmod(tmp / f, 0o644)
        if out_dir.exists():
            for f in (MANIFEST, WEIGHTS):
                (out_dir / f).unlink(missing_ok=True)
            out_dir.rmdir()
        os.replace(tmp, out_dir)
    except BaseException:
        for f in tmp.glob("*"):
            f.unlink()
        tmp.rmdir()
        raise
    return manifest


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
    path = Path(path)
    manifest_file = path / MANIFEST
    if not manifest_file.is_file() or not (path / WEIGHTS).is_file():
        raise BundleError(f"{path} is not an ensemble bundle (needs {MANIFEST} and {WEIGHTS})")
    try:
        manifest = json.loads(manifest_file.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"{manifest_file}: invalid JSON ({e})") from None
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{path}: unsupported bundle format {manifest.get('format')!r}")
    return manifest


def load_bundle(ref: str | Path = "default", device: str | torch.device = "cpu") -> Ensemble:
    """Load a bundle after checking the sha256 of its weights against the manifest."""
    path = resolve_path(ref)
    manifest = read_manifest(path)
    actual = sha256_file(path / WEIGHTS)
    if actual != manifest.get("weights_sha256"):
        raise BundleError(f"{path}: weights sha256 {actual[:12]}… does not match the manifest's "
                          f"{str(manifest.get('weights_sha256'))[:12]}…; refusing to load")
    spec = TaskSpec.from_dict(manifest["task"])
    arch = manifest["architecture"]["actor"]
    if manifest["features"]["version"] != FEATURES_VERSION or arch["feature_dim"] != feature_dim(spec):
        raise BundleError(f"{path}: feature layout {manifest['features']['version']} is not supported")
    actor = Actor(arch["feature_dim"], tuple(arch["hidden"]))
    tensors = load_file(str(path / WEIGHTS))
    actor.load_state_dict({k[len("actor."):]: v for k, v in tensors.items() if k.startswith("actor.")})
    actor.to(device).eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    return Ensemble(spec, actor, manifest, path)
