"""Every key of the artifact store, built from ids and validated names only (never from raw user
input), in one place for the API and the worker alike:

    datasets/<id>/canonical.csv, datasets/<id>/upload        a dataset (app/services/datasets.py)
    fits/<id>/result.json, fits/<id>/report/<name>           a fit's result and report (worker/fit.py)
    fits/<id>/surface/<x>.<y>.<n>.{png,json}                 likelihood surfaces, cached
    fits/<id>/beliefs.{parquet,nwb}                          the agent's beliefs per step (worker/beliefs.py)
    fits/<id>/design/<grid digest>.{json,png}                an experiment design of the fit (worker/design.py)
    fits/<id>/exports/{inference-data.nc,trials.parquet}     a fit's exports, cached (app/services/exports.py)
    fits/<id>/recoveries/<job id>/plot.png                   a recovery check of the fit (worker/recovery.py)
    fits/<group fit id>/group/{result.json,plot.png}         a group fit's result and forest plot (worker/group.py)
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


def fit_prefix(fit_id: str) -> str:
    """Everything derived from a fit (its result, report, surfaces, beliefs) lives under this
    folder: a purge removes it whole (app/services/purge.py)."""
    return f"{FITS}/{fit_id}"


def fit_result_key(fit_id: str) -> str:
    return f"{fit_prefix(fit_id)}/result.json"


def report_prefix(fit_id: str) -> str:
    return f"{FITS}/{fit_id}/report"


def report_key(fit_id: str, name: str) -> str:
    """A file of a fit's report: report.html, report.json or <figure>.png."""
    return f"{report_prefix(fit_id)}/{name}"


def surface_key(fit_id: str, x: str, y: str, n: int, ext: str) -> str:
    return f"{FITS}/{fit_id}/surface/{x}.{y}.{n}.{ext}"


def beliefs_key(fit_id: str, ext: str) -> str:
    """The fit's belief table: `parquet` (the table every format is served from) or `nwb` (the
    dataset's NWB upload with the table added, for a dataset uploaded as NWB)."""
    assert ext in ("parquet", "nwb")
    return f"{FITS}/{fit_id}/beliefs.{ext}"


def design_key(fit_id: str, digest: str, ext: str) -> str:
    """An experiment design of the fit for one grid (`digest`: hex, from the grid, the trials per
    candidate and the particles): `json` (the design) or `png` (its figure). Under the fit's folder,
    so a purge of the fit removes it with the rest."""
    assert ext in ("json", "png") and digest.isalnum() and digest.isascii()
    return f"{FITS}/{fit_id}/design/{digest}.{ext}"


EXPORTS = ("inference-data.nc", "trials.parquet")


def export_key(fit_id: str, name: str) -> str:
    """A fit's export, computed from its result on first request: `inference-data.nc` (ArviZ
    InferenceData as netCDF) or `trials.parquet` (the per-trial table). Under the fit's folder,
    so a purge removes it with the rest."""
    assert name in EXPORTS
    return f"{FITS}/{fit_id}/exports/{name}"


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


def recovery_plot_key(fit_id: str, recovery_id: str) -> str:
    """The figure of a recovery check of the fit: under the fit's folder, so a purge of the fit
    removes it with the rest."""
    return f"{FITS}/{fit_id}/recoveries/{recovery_id}/plot.png"


GROUP_FIT_FILES = ("result.json", "plot.png")


def group_fit_key(group_fit_id: str, name: str) -> str:
    """A group fit's result (`result.json`) or forest plot (`plot.png`): under the group fit's own
    folder, a job's like a fit's, so a purge of its dataset removes it (app/services/purge.py)."""
    assert name in GROUP_FIT_FILES
    return f"{FITS}/{group_fit_id}/group/{name}"
