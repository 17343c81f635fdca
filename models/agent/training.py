"""One training run, shared by `irc train` and the service's training worker:
train (resuming from a checkpoint) → quality checks → bundle; and an ensemble's K members of one
recipe (different seeds) joined into one bundle with the set's checks.

Also the θ-prior / world construction of a training request, so that the service validates a
request with exactly the rules the run applies.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch

from models.agent.bundle import Ensemble, actor_hidden, save_bundle
from models.agent.quality import quality_checks
from models.agent.td3 import TrainConfig, TrainProgress, TrainResult, checkpoint_counters, config_to_dict, train
from models.data.simulate import parse_world
from models.task.features import feature_dim
from models.task.spec import TaskSpec, World, default_spec


class TrainingCancelled(Exception):
    """should_stop() said stop: no quality checks, no bundle."""


class SpecError(ValueError):
    """A training request's world or prior that cannot define a task; `field` names the culprit."""

    def __init__(self, message: str, field: str):
        super().__init__(message)
        self.field = field


@dataclass
class TrainingRun:
    manifest: dict
    result: TrainResult
    resumed_from: int | None  # updates of the checkpoint the run started from (None: from scratch)

    @property
    def metrics(self) -> dict:
        return self.manifest["metrics"]


def build_spec(
    world: Mapping[str, float] | None = None, prior: Mapping[str, Sequence[float]] | None = None
) -> TaskSpec:
    """The default task for a world φ (gain priors scale with the world's gains), with some θ prior
    boxes replaced. A component whose default box excludes 0 (gains, noises, goal radius) must stay
    positive, the others (costs) non-negative."""
    try:
        w = parse_world(World(), world)
    except ValueError as e:
        raise SpecError(str(e), "world") from None
    spec = default_spec(w)
    if not prior:
        return spec
    defaults = {c.name: c for c in spec.theta}
    for name, box in prior.items():
        field = f"prior.{name}"
        if name not in defaults:
            raise SpecError(f"unknown θ component {name!r}; known: {', '.join(defaults)}", field)
        if len(box) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in box):
            raise SpecError(f"{name}: the prior box is two finite numbers [low, high]", field)
        low, high = float(box[0]), float(box[1])
        positive = defaults[name].log or defaults[name].low > 0
        if not low < high:
            raise SpecError(f"{name}: the prior box needs low < high, got [{low:g}, {high:g}]", field)
        if low < 0 or (positive and low <= 0):
            raise SpecError(
                f"{name}: the prior box must be {'positive' if positive else 'non-negative'}, got [{low:g}, {high:g}]",
                field,
            )
    theta = tuple(
        dataclasses.replace(c, low=float(prior[c.name][0]), high=float(prior[c.name][1])) if c.name in prior else c
        for c in spec.theta
    )
    return dataclasses.replace(spec, theta=theta)


def resume_point(checkpoint_dir: Path | None) -> int | None:
    """Updates of the checkpoint a run in checkpoint_dir would resume from (None: none there)."""
    if checkpoint_dir is None:
        return None
    try:
        counters = checkpoint_counters(Path(checkpoint_dir))
        return None if counters is None else int(counters["updates"])
    except (ValueError, KeyError, TypeError, OSError):
        return None


def check_parent(parent: Ensemble, spec: TaskSpec, cfg: TrainConfig) -> None:
    """A parent can seed the new actor only if the networks have the same shape."""
    if feature_dim(parent.spec) != feature_dim(spec):
        raise ValueError(
            f"the parent ensemble's feature layout ({feature_dim(parent.spec)} inputs) differs from "
            f"this task's ({feature_dim(spec)})"
        )
    hidden = actor_hidden(parent.actor)
    if tuple(cfg.actor_hidden) != hidden:
        raise ValueError(
            f"actor_hidden {list(cfg.actor_hidden)} differs from the parent's {list(hidden)}; "
            f"fine-tuning keeps the parent's architecture"
        )


def run_training(
    spec: TaskSpec,
    cfg: TrainConfig,
    out_dir: Path,
    checkpoint_dir: Path | None = None,
    *,
    name: str = "firefly",
    quick_quality: bool = False,
    callback: Callable[[TrainProgress], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    on_stage: Callable[[str, TrainResult], None] | None = None,
    parent: Ensemble | None = None,
    lineage: dict | None = None,
) -> TrainingRun:
    """Train (resuming from checkpoint_dir when it holds a checkpoint), run the quality checks and
    write the bundle to out_dir. `parent` fine-tunes its actor (bundles keep no critic, so the
    critic starts fresh); `lineage` is recorded in the manifest. `on_stage("quality" | "saving",
    result)` tells the caller where the run is after training. Raises TrainingCancelled when
    should_stop() stopped the training."""
    if parent is not None:
        check_parent(parent, spec, cfg)
    resumed_from = resume_point(checkpoint_dir)
    stopped = False

    def stop() -> bool:
        nonlocal stopped
        stopped = stopped or (should_stop is not None and should_stop())
        return stopped

    init_actor = {k: v.detach().clone() for k, v in parent.actor.state_dict().items()} if parent else None
    result = train(spec, cfg, checkpoint_dir=checkpoint_dir, callback=callback, should_stop=stop, init_actor=init_actor)
    if stopped:
        raise TrainingCancelled(f"training cancelled after {result.updates} updates")
    if on_stage is not None:
        on_stage("quality", result)
    metrics = quality_checks(
        spec,
        result.actor.cpu(),
        seed=cfg.seed,
        quick=quick_quality,
        world=cfg.dynamics(spec),
        motor_noise=cfg.motor_noise,
    )
    metrics["training"] = {
        "wall_s": result.wall_s,
        "updates": result.updates,
        "env_steps": result.env_steps,
        "episodes": result.episodes,
        "history": result.history,
        "device": str(cfg.resolved_device()),
        "threads": torch.get_num_threads(),
        "resumed_from_updates": resumed_from,
    }
    if on_stage is not None:
        on_stage("saving", result)
    extra = (
        {"lineage": {**(lineage or {}), "warm_start": "actor" if parent is not None else None}}
        if parent is not None or lineage
        else None
    )
    manifest = save_bundle(
        Path(out_dir),
        spec,
        result.actor,
        name=name,
        training=config_to_dict(cfg),
        seed=cfg.seed,
        metrics=metrics,
        extra=extra,
    )
    return TrainingRun(manifest, result, resumed_from)


# Config fields that may differ between the members of one recipe: how each was run, not what.
RUN_FIELDS = ("seed", "device", "threads", "max_minutes")


def config_differences(a: Mapping, b: Mapping) -> list[str]:
    """The training settings two configs differ in, sorted: RUN_FIELDS and an ensemble's `seeds` aside."""
    ignored = (*RUN_FIELDS, "seeds")

    def plain(v: object) -> object:  # a config's tuples are a manifest's lists
        return list(v) if isinstance(v, tuple) else v

    return sorted(k for k in (set(a) | set(b)) - set(ignored) if plain(a.get(k)) != plain(b.get(k)))


def recipe_differences(a: Mapping, b: Mapping) -> list[str]:
    """What makes two bundles' networks (manifests a and b, one network or an ensemble each)
    networks of different recipes: the actor's architecture, the task or features, or a training
    setting. Empty when they are draws of one recipe, which a held-out network and a second
    ensemble for reproducibility must be."""
    differ = [key for key in ("architecture", "task", "features") if a.get(key) != b.get(key)]
    return differ + [f"training.{k}" for k in config_differences(a.get("training") or {}, b.get("training") or {})]


def same_recipe(configs: Sequence[Mapping]) -> None:
    """Refuse member configs that differ in anything but RUN_FIELDS, or repeat a seed."""
    for c in configs[1:]:
        diff = config_differences(configs[0], c)
        if diff:
            raise ValueError(f"the members were not trained with one recipe: they differ in {', '.join(diff)}")
    seeds = [c.get("seed") for c in configs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"the members repeat a seed: {seeds}")


def assemble_ensemble(
    members: Sequence[Ensemble],
    out_dir: Path,
    *,
    name: str = "firefly",
    quick_quality: bool = False,
    extra: dict | None = None,
) -> dict:
    """One ensemble bundle (format 2) from K ≥ 2 one-network bundles of one recipe and task, with the
    set's checks (models.agent.quality.ensemble_checks) beside each member's own. Returns the manifest."""
    from models.agent.bundle import Member, save_members_bundle
    from models.agent.ensemble import ActorEnsemble
    from models.agent.quality import ensemble_checks
    from models.agent.td3 import config_from_dict

    if len(members) < 2:
        raise ValueError("an ensemble needs at least 2 members")
    tasks = {json.dumps(m.manifest["task"], sort_keys=True) for m in members}
    if len(tasks) != 1:
        raise ValueError("the members were trained for different tasks")
    same_recipe([m.manifest["training"] for m in members])
    spec = members[0].spec
    cfg = config_from_dict(members[0].manifest["training"])
    parts = [
        Member(
            m.actor,
            int(m.manifest["seed"]),
            {k: v for k, v in m.manifest["metrics"].items() if k != "training"},
            m.manifest["metrics"].get("training", {}),
        )
        for m in members
    ]
    network = ActorEnsemble([m.actor for m in members])
    metrics = ensemble_checks(
        spec,
        network,
        [p.metrics for p in parts],
        seed=parts[0].seed,
        quick=quick_quality,
        world=cfg.dynamics(spec),
        motor_noise=cfg.motor_noise,
    )
    training = {k: v for k, v in members[0].manifest["training"].items() if k not in RUN_FIELDS}
    training["seeds"] = [p.seed for p in parts]
    return save_members_bundle(Path(out_dir), spec, parts, name=name, training=training, metrics=metrics, extra=extra)


def _train_member(spec_dict: dict, cfg_dict: dict, out_dir: str, checkpoint_dir: str, quick_quality: bool) -> str:
    """One member in a process of its own (one torch thread): the bundle folder it wrote. A member
    whose bundle an earlier run wrote whole (it loads, sha256-checked) is done: a run stopped after
    some members finished resumes with the others only."""
    from models.agent.bundle import BundleError, load_bundle
    from models.agent.td3 import config_from_dict

    if (Path(out_dir) / "manifest.json").exists():
        try:
            load_bundle(out_dir)
            return out_dir
        except BundleError:  # damaged or half-written: trained again, from its checkpoint
            pass
    torch.set_num_threads(1)
    run_training(
        TaskSpec.from_dict(spec_dict),
        config_from_dict(cfg_dict),
        Path(out_dir),
        Path(checkpoint_dir),
        quick_quality=quick_quality,
    )
    return out_dir


def train_ensemble(
    spec: TaskSpec,
    cfg: TrainConfig,
    seeds: Sequence[int],
    out_dir: Path,
    *,
    workers: int = 2,
    name: str = "firefly",
    quick_quality: bool = False,
    on_member: Callable[[int, int], None] | None = None,
) -> dict:
    """Train one member per seed with one recipe, `workers` at a time in processes of one thread each
    (two one-thread processes do about 1.4 × the work of one two-thread process), each resuming from
    its checkpoint beside out_dir, then assemble them. on_member(done, of) after each. Returns the
    manifest."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    if len(seeds) < 2:
        raise ValueError("an ensemble needs at least 2 seeds")
    out_dir = Path(out_dir)
    work = out_dir.with_name(out_dir.name + ".members")
    jobs = {s: (str(work / f"seed-{s}"), str(work / f"seed-{s}.checkpoint")) for s in seeds}
    pool = ProcessPoolExecutor(max_workers=max(1, workers), mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [
            pool.submit(
                _train_member,
                spec.to_dict(),
                config_to_dict(dataclasses.replace(cfg, seed=s, threads=1)),
                bundle,
                checkpoint,
                quick_quality,
            )
            for s, (bundle, checkpoint) in jobs.items()
        ]
        for done, future in enumerate(as_completed(futures), start=1):
            future.result()
            if on_member is not None:
                on_member(done, len(futures))
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    from models.agent.bundle import load_bundle

    manifest = assemble_ensemble(
        [load_bundle(jobs[s][0]) for s in seeds], out_dir, name=name, quick_quality=quick_quality
    )
    import shutil

    shutil.rmtree(work, ignore_errors=True)
    return manifest
