"""The ensemble registry: immutable versions, movable aliases, the shipped ensembles (firefly:1 the
single network, firefly:2 the default of K networks); resolving a reference, checking a dataset
against a version, loading a bundle (every network sha256-checked). Its write side for trainings is
app/services/trainings.py."""

from __future__ import annotations

import datetime as dt
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import AliasAudit, EnsembleAlias, EnsembleVersion, Job, utcnow
from app.schemas.ensembles import AliasOut, EnsembleOut, EnsembleVersionOut
from app.storage.keys import bundle_key
from app.storage.store import Store
from models.agent.bundle import MANIFEST, BundleError, Ensemble, load_bundle, read_manifest, shipped_path
from models.task.spec import TaskSpec

SHIPPED_NAME = "firefly"
DEFAULT_ALIAS = "default"
_REF = re.compile(r"^(?P<name>[a-z][a-z0-9-]{0,99})(?:@(?P<alias>[a-z][a-z0-9-]{0,99})|:(?P<version>[0-9]{1,9}))?$")


# The shipped bundles in the order a fresh deployment numbers them: firefly:1 the single network the
# service started with, firefly:2 the default ensemble of K networks (models.agent.bundle.SHIPPED).
SHIPPED_ORDER = ("single", "default")


def shipped_sources() -> list[Path]:
    """The shipped bundles present in the package, in SHIPPED_ORDER."""
    return [path for path in (shipped_path(name) for name in SHIPPED_ORDER) if (path / MANIFEST).is_file()]


def register_shipped(session: Session, store: Store, sources: Sequence[Path] | None = None) -> list[EnsembleVersion]:
    """Register the package's ensembles (`sources`, default shipped_sources()) as versions of
    firefly, idempotently: a bundle already registered (the same weights_sha256) is left as it is,
    a new one becomes the next version. The alias `default` is created at the first one registered;
    a newly registered one whose quality checks passed moves it, if it still points at a shipped
    version (an admin's choice of a trained version is kept). Every move has its audit row. Returns
    the shipped versions' rows, in order."""
    rows = []
    for source in shipped_sources() if sources is None else sources:
        for _ in range(5):  # two processes starting at once: the loser's insert retries
            try:
                rows.append(_register_one(session, store, Path(source)))
                break
            except IntegrityError:
                session.rollback()
        else:
            raise RuntimeError(f"could not register the shipped ensemble {source}")
    return rows


def _register_one(session: Session, store: Store, source: Path) -> EnsembleVersion:
    manifest = read_manifest(source)
    sha = manifest["weights_sha256"]
    existing = session.scalar(
        select(EnsembleVersion)
        .where(EnsembleVersion.name == SHIPPED_NAME, EnsembleVersion.sha256 == sha)
        .order_by(EnsembleVersion.version)
    )
    if existing is not None:
        return existing
    number = (
        int(
            session.scalar(
                select(func.coalesce(func.max(EnsembleVersion.version), 0)).where(EnsembleVersion.name == SHIPPED_NAME)
            )
            or 0
        )
        + 1
    )
    key = bundle_key(SHIPPED_NAME, number)
    if _stored_sha(store, key) != sha:
        if store.exists(key):  # left by an earlier start that died before its row committed
            store.delete_prefix(key)
        try:
            store.copy_tree(source, key)
        except OSError:  # another process starting now copied it first
            if _stored_sha(store, key) != sha:
                raise
    task = f"{manifest['task']['name']}/{manifest['task']['version']}"
    passed = bool(manifest["metrics"]["passed"])
    row = EnsembleVersion(
        name=SHIPPED_NAME,
        version=number,
        task=task,
        status="ready",
        sha256=sha,
        manifest=manifest,
        metrics=manifest.get("metrics"),
        training_config=manifest.get("training"),
        seed=manifest.get("seed"),
        code_version=manifest.get("code_version"),
        location=key,
        passed_quality=passed,
        created_by="shipped",
    )
    session.add(row)
    session.flush()  # a concurrent start that took the number: IntegrityError here, and the caller retries
    alias = session.scalar(
        select(EnsembleAlias).where(EnsembleAlias.name == SHIPPED_NAME, EnsembleAlias.alias == DEFAULT_ALIAS)
    )
    if alias is None:
        session.add(EnsembleAlias(name=SHIPPED_NAME, alias=DEFAULT_ALIAS, version=number))
        session.add(
            AliasAudit(
                name=SHIPPED_NAME,
                alias=DEFAULT_ALIAS,
                from_version=None,
                to_version=number,
                forced=not passed,
                actor="shipped",
            )
        )
    elif passed:
        current = version(session, SHIPPED_NAME, alias.version)
        if current is not None and current.created_by == "shipped":
            session.add(
                AliasAudit(
                    name=SHIPPED_NAME,
                    alias=DEFAULT_ALIAS,
                    from_version=alias.version,
                    to_version=number,
                    forced=False,
                    actor="shipped",
                )
            )
            alias.version, alias.updated_at = number, utcnow()
    session.commit()
    return row


def _stored_sha(store: Store, key: str) -> str | None:
    try:
        return str(read_manifest(store.local_tree(key))["weights_sha256"]) if store.exists(key) else None
    except (BundleError, KeyError):
        return None


# -- reading ---------------------------------------------------------------------------------------


def version(session: Session, name: str, number: int) -> EnsembleVersion | None:
    return session.scalar(
        select(EnsembleVersion).where(EnsembleVersion.name == name, EnsembleVersion.version == number)
    )


def unknown_version(name: str, number: int, **extra: Any) -> Problem:
    return Problem(404, "Unknown ensemble", f"no ensemble version {name}:{number}", slug="unknown-ensemble", **extra)


@dataclass(frozen=True)
class Resolved:
    row: EnsembleVersion
    ref: str


def resolve(session: Session, ref: str, ready_only: bool = True) -> Resolved:
    """name@alias (the alias `default` when only a name is given) or name:version → its row."""
    m = _REF.match(ref or "")
    if not m:
        raise Problem(
            422,
            "Invalid ensemble reference",
            f"{ref!r}: use name@alias (e.g. firefly@default) or name:version (e.g. firefly:1)",
            slug="invalid-ensemble-ref",
        )
    name = m["name"]
    if m["version"] is not None:
        number = int(m["version"])
    else:
        alias = m["alias"] or DEFAULT_ALIAS
        row = session.scalar(select(EnsembleAlias).where(EnsembleAlias.name == name, EnsembleAlias.alias == alias))
        if row is None:
            raise Problem(404, "Unknown ensemble", f"no ensemble alias {name}@{alias}", slug="unknown-ensemble")
        number = row.version
    ens = version(session, name, number)
    if ens is None:
        raise unknown_version(name, number)
    if ready_only and ens.status != "ready":
        raise Problem(409, "Ensemble not ready", f"{name}:{number} is {ens.status}", slug="ensemble-not-ready")
    return Resolved(ens, ref)


def version_of_fit(session: Session, job: Job) -> EnsembleVersion:
    """The version a fit ran with (recorded on its row when it was created)."""
    assert job.ensemble_name is not None and job.ensemble_version is not None
    row = version(session, job.ensemble_name, job.ensemble_version)
    assert row is not None  # versions are never deleted
    return row


def version_out(session: Session, row: EnsembleVersion, full: bool = False) -> EnsembleVersionOut:
    aliases = session.scalars(
        select(EnsembleAlias.alias).where(EnsembleAlias.name == row.name, EnsembleAlias.version == row.version)
    ).all()
    return EnsembleVersionOut(
        name=row.name,
        version=row.version,
        task=row.task,
        status=row.status,
        sha256=row.sha256,
        passed_quality=row.passed_quality,
        seed=row.seed,
        parent_version=row.parent_version,
        code_version=row.code_version,
        created_by=row.created_by,
        created_at=row.created_at,
        aliases=sorted(aliases),
        metrics=row.metrics if full else None,
        manifest=row.manifest if full else None,
    )


def list_ensembles(session: Session) -> list[EnsembleOut]:
    """Every ensemble name with its number of versions and its aliases."""
    counts = session.execute(
        select(EnsembleVersion.name, func.count()).group_by(EnsembleVersion.name).order_by(EnsembleVersion.name)
    ).all()
    out = []
    for name, n in counts:
        aliases = session.execute(
            select(EnsembleAlias.alias, EnsembleAlias.version).where(EnsembleAlias.name == name)
        ).all()
        out.append(EnsembleOut(name=name, versions=n, aliases={a: v for a, v in aliases}))
    return out


def list_versions(session: Session, name: str) -> list[EnsembleVersionOut]:
    rows = session.scalars(
        select(EnsembleVersion).where(EnsembleVersion.name == name).order_by(EnsembleVersion.version)
    ).all()
    if not rows:
        raise Problem(404, "Unknown ensemble", f"no ensemble named {name!r}", slug="unknown-ensemble")
    return [version_out(session, r) for r in rows]


def get_version(session: Session, name: str, number: int) -> EnsembleVersionOut:
    row = version(session, name, number)
    if row is None:
        raise unknown_version(name, number)
    return version_out(session, row, full=True)


def load_ensemble(store: Store, location: str | None, sha256: str | None) -> Ensemble:
    """Load a registered bundle. load_bundle checks the weights against the manifest's sha256, and the
    manifest's digest must be the registry's: a swapped bundle folder is refused too."""
    if location is None or sha256 is None:
        raise BundleError("the ensemble version has no registered bundle")
    ens = load_bundle(store.local_tree(location))
    if ens.sha256 != sha256:
        raise BundleError(f"bundle at {location} has weights {ens.sha256[:12]}…, the registry says {sha256[:12]}…")
    return ens


def load_stored_bundle(store: Store, key: str) -> Ensemble:
    """A bundle in the artifact store that is not (yet) a registered version, such as a trained
    member of an ensemble training: load_bundle checks its weights against its own manifest."""
    return load_bundle(store.local_tree(key))


def spec_of(row: EnsembleVersion) -> TaskSpec:
    assert row.manifest is not None  # a ready version has its manifest
    return TaskSpec.from_dict(row.manifest["task"])


def default_spec_of_registry(session: Session) -> TaskSpec:
    """The task spec uploads are validated against: that of the default ensemble."""
    return spec_of(resolve(session, f"{SHIPPED_NAME}@{DEFAULT_ALIAS}").row)


def check_compatible(row: EnsembleVersion, dataset_dt: float, world: dict[str, float]) -> None:
    """Refuse a dataset whose Δt or world the ensemble was not trained for."""
    manifest = row.manifest
    assert manifest is not None
    ref = f"{row.name}:{row.version}"
    if abs(dataset_dt - manifest["dt"]) > 1e-6 * manifest["dt"]:
        raise Problem(
            422,
            "Ensemble does not match the dataset",
            f"the dataset's Δt is {dataset_dt:g} s; {ref} works at {manifest['dt']:g} s",
            slug="ensemble-mismatch",
            field="dt",
        )
    for key, support in manifest["world_support"].items():
        if key == "dt" or key not in world:
            continue
        lo, hi = support
        value = float(world[key])
        if not (lo - 1e-9 <= value <= hi + 1e-9):
            raise Problem(
                422,
                "Ensemble does not match the dataset",
                f"the dataset's world {key}={value:g} is outside what {ref} was trained for "
                f"[{lo:g}, {hi:g}]: train an ensemble for that world",
                slug="ensemble-mismatch",
                field=f"world.{key}",
            )


# -- aliases ---------------------------------------------------------------------------------------


def move_alias(session: Session, name: str, alias: str, number: int, force: bool, actor: str) -> AliasOut:
    """Point name@alias at a ready version (creating the alias if new), with an audit row. A version
    whose quality checks did not pass needs `force`; the audit records that it was forced."""
    row = version(session, name, number)
    if row is None:
        raise unknown_version(name, number)
    if row.status != "ready":
        raise Problem(
            409,
            "Ensemble not ready",
            f"{name}:{number} is {row.status}; an alias points only at a ready version",
            slug="ensemble-not-ready",
        )
    failed_quality = row.passed_quality is not True
    if failed_quality and not force:
        raise Problem(
            409,
            "Quality checks failed",
            f'{name}:{number} did not pass its quality checks; send "force": true to point the alias at it anyway',
            slug="quality-checks-failed",
            checks=(row.metrics or {}).get("checks"),
        )
    current = session.scalar(
        select(EnsembleAlias).where(EnsembleAlias.name == name, EnsembleAlias.alias == alias).with_for_update()
    )
    previous = current.version if current is not None else None
    now: dt.datetime = utcnow()
    if current is not None and previous == number:  # nothing moves, so nothing to audit
        session.rollback()
        return AliasOut(
            name=name,
            alias=alias,
            version=number,
            previous_version=previous,
            forced=False,
            moved=False,
            actor=actor,
            at=current.updated_at,
        )
    if current is None:
        session.add(EnsembleAlias(name=name, alias=alias, version=number, updated_at=now))
    else:
        current.version, current.updated_at = number, now
    session.add(
        AliasAudit(
            name=name, alias=alias, from_version=previous, to_version=number, forced=failed_quality, actor=actor, at=now
        )
    )
    try:
        session.commit()
    except IntegrityError:  # another admin created the same alias at the same moment
        session.rollback()
        raise Problem(
            409,
            "Alias changed concurrently",
            f"{name}@{alias} was changed by another request; retry",
            slug="alias-conflict",
        ) from None
    return AliasOut(
        name=name,
        alias=alias,
        version=number,
        previous_version=previous,
        forced=failed_quality,
        moved=True,
        actor=actor,
        at=now,
    )
