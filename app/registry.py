"""The ensemble registry: immutable versions, movable aliases, the shipped ensemble as firefly:1."""

from __future__ import annotations

import re
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.orm import AliasAudit, EnsembleAlias, EnsembleVersion
from app.problems import Problem
from app.store import LocalStore
from models.bundle import BundleError, Ensemble, load_bundle, read_manifest, shipped_path
from models.task import TaskSpec

SHIPPED_NAME = "firefly"
DEFAULT_ALIAS = "default"
_REF = re.compile(r"^(?P<name>[a-z][a-z0-9-]{0,99})(?:@(?P<alias>[a-z][a-z0-9-]{0,99})|:(?P<version>[0-9]{1,9}))?$")


def bundle_key(name: str, version: int) -> str:
    return f"ensembles/{name}/{version}"


def register_shipped(session: Session, store: LocalStore) -> EnsembleVersion:
    """Register the package's ensemble as firefly:1 with alias `default`, once (idempotent)."""
    existing = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == SHIPPED_NAME,
                                                            EnsembleVersion.version == 1))
    if existing is not None:
        return existing
    source = shipped_path("default")
    manifest = read_manifest(source)
    key = bundle_key(SHIPPED_NAME, 1)
    if not store.exists(key + "/manifest.json"):
        store.copy_tree(source, key)
    row = EnsembleVersion(name=SHIPPED_NAME, version=1, task=f'{manifest["task"]["name"]}/{manifest["task"]["version"]}',
                         
                          status="ready", sha256=manifest["weights_sha256"], manifest=manifest,
                          metrics=manifest.get("metrics"), training_config=manifest.get("training"),
                          seed=manifest.get("seed"), code_version=manifest.get("code_version"), location=key,
                          passed_quality=bool(manifest["metrics"]["passed"]),
                          created_by="shipped")
    session.add(row)
    session.add(EnsembleAlias(name=SHIPPED_NAME, alias=DEFAULT_ALIAS, version=1))
    session.add(AliasAudit(name=SHIPPED_NAME, alias=DEFAULT_ALIAS, from_version=None, to_version=1,
                           actor="shipped"))
    try:
        session.commit()
    except IntegrityError:  # another process registered it first
        session.rollback()
        return session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == SHIPPED_NAME,
                                                            EnsembleVersion.version == 1))
    return row


@dataclass(frozen=True)
class Resolved:
    row: EnsembleVersion
    ref: str


def resolve(session: Session, ref: str, ready_only: bool = True) -> Resolved:
    m = _REF.match(ref or "")
    if not m:
        raise Problem(422, "Invalid ensemble reference", f"{ref!r}: use name@alias (e.g. firefly@default) or "
                      "name:version (e.g. firefly:1)", slug="invalid-ensemble-ref")
    name = m["name"]
    if m["version"] is not None:
        version = int(m["version"])
    else:
        alias = m["alias"] or DEFAULT_ALIAS
        row = session.scalar(select(EnsembleAlias).where(EnsembleAlias.name == name, EnsembleAlias.alias == alias))
        if row is None:
            raise Problem(404, "Unknown ensemble", f"no ensemble alias {name}@{alias}", slug="unknown-ensemble")
        version = row.version
    ens = session.scalar(select(EnsembleVersion).where(EnsembleVersion.name == name, EnsembleVersion.version == version))
    if ens is None:
        raise Problem(404, "Unknown ensemble", f"no ensemble version {name}:{version}", slug="unknown-ensemble")
    if ready_only and ens.status != "ready":
        raise Problem(409, "Ensemble not ready", f"{name}:{version} is {ens.status}", slug="ensemble-not-ready")
    return Resolved(ens, ref)


def next_version(session: Session, name: str) -> int:
    return int(session.scalar(select(func.coalesce(func.max(EnsembleVersion.version), 0))
                              .where(EnsembleVersion.name == name))) + 1


def load_ensemble(store: LocalStore, location: str, sha256: str) -> Ensemble:
    """Load a registered bundle. load_bundle checks the weights against the manifest's sha256, and the
    manifest's digest must be the registry's: a swapped bundle folder is refused too."""
    ens = load_bundle(store.path(location))
    if ens.sha256 != sha256:
        raise BundleError(f"bundle at {location} has weights {ens.sha256[:12]}…, the registry says {sha256[:12]}…")
    return ens


def spec_of(row: EnsembleVersion) -> TaskSpec:
    return TaskSpec.from_dict(row.manifest["task"])


def default_spec_of_registry(session: Session) -> TaskSpec:
    """The task spec uploads are validated against: that of the default ensemble."""
    return spec_of(resolve(session, f"{SHIPPED_NAME}@{DEFAULT_ALIAS}").row)


def check_compatible(row: EnsembleVersion, dataset_dt: float, world: dict) -> None:
    """Refuse a dataset whose Δt or world the ensemble was not trained for."""
    manifest = row.manifest
    ref = f"{row.name}:{row.version}"
    if abs(dataset_dt - manifest["dt"]) > 1e-6 * manifest["dt"]:
        raise Problem(422, "Ensemble does not match the dataset", f"the dataset's Δt is {dataset_dt:g} s; {ref} "
                      f"works at {manifest['dt']:g} s", slug="ensemble-mismatch", field="dt")
    for key, support in manifest["world_support"].items():
        if key == "dt" or key not in world:
            continue
        lo, hi = support
        value = float(world[key])
        if not (lo - 1e-9 <= value <= hi + 1e-9):
            raise Problem(422, "Ensemble does not match the dataset",
                          f"the dataset's world {key}={value:g} is outside what {ref} was trained for "
                          f"[{lo:g}, {hi:g}]: train an ensemble for that world", slug="ensemble-mismatch",
                          field=f"world.{key}")
