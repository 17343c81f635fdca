"""Every key of the artifact store, built from ids and validated names only (never from raw user
input), in one place for the API and the worker alike:

    datasets/<id>/canonical.csv, datasets/<id>/upload        a dataset (app/services/datasets.py)
    fits/<id>/result.json, fits/<id>/report/<name>           a fit's result and report (worker/fit.py)
    fits/<id>/surface/<x>.<y>.<n>.{png,json}                 likelihood surfaces, cached
    ensembles/<name>/<version>[.checkpoint]                  a registered bundle, a training's checkpoint
    ensembles/<name>/<version>.members/<k>[.checkpoint]      member k of an ensemble training: its bundle
                                                             and checkpoint, until the version is registered
"""

from __future__ import annotations

DATASETS, FITS = "datasets", "fits"  # the folders whose entries belong to rows (app/services/cleanup.py)


def dataset_prefix(dataset_id: str) -> str:
    return f"{DATASETS}/{dataset_id}"


def dataset_canonical_key(dataset_id: str) -> str:
    """The dataset as validated: canonical CSV, SI units (app/ingest/canonical.py)."""
    return f"{dataset_prefix(dataset_id)}/canonical.csv"


def dataset_upload_key(dataset_id: str) -> str:
    """The bytes as uploaded."""
    return f"{dataset_prefix(dataset_id)}/upload"


def fit_result_key(fit_id: str) -> str:
    return f"{FITS}/{fit_id}/result.json"


def report_prefix(fit_id: str) -> str:
    return f"{FITS}/{fit_id}/report"


def report_key(fit_id: str, name: str) -> str:
    """A file of a fit's report: report.html, report.json or <figure>.png."""
    return f"{report_prefix(fit_id)}/{name}"


def surface_key(fit_id: str, x: str, y: str, n: int, ext: str) -> str:
    return f"{FITS}/{fit_id}/surface/{x}.{y}.{n}.{ext}"


def bundle_key(name: str, version: int) -> str:
    return f"ensembles/{name}/{version}"


def checkpoint_key(name: str, version: int) -> str:
    """Where the training of name:version keeps its checkpoint, so a redelivered job resumes."""
    return f"ensembles/{name}/{version}.checkpoint"


def members_prefix(name: str, version: int) -> str:
    """Where the members of the training of name:version are kept until it is registered."""
    return f"ensembles/{name}/{version}.members"


def member_bundle_key(name: str, version: int, member: int) -> str:
    """Member `member`'s one-network bundle, once trained (a redelivered member finds it and is done)."""
    return f"{members_prefix(name, version)}/{int(member)}"


def member_checkpoint_key(name: str, version: int, member: int) -> str:
    """Member `member`'s checkpoint, so that its redelivered job resumes."""
    return f"{members_prefix(name, version)}/{int(member)}.checkpoint"
