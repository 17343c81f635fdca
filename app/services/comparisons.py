"""Comparisons: which of two succeeded fits of one dataset of the lab explains it better, by the
likelihood-ratio test (nested fits) or Vuong's test (models/inference/compare.py). Computed from
the stored results (their per-trial log-likelihoods) at once; nothing is stored."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy.orm import Session

from app.core.problems import Problem
from app.db.orm import Job
from app.db.repositories import Jobs
from app.schemas.comparisons import ComparisonCreate, ComparisonOut
from app.services import cross_validations
from app.services import jobs as job_rows
from models.inference.compare import NotComparable, compare_fits

# What compare_fits reads from each result; a result without one (or with null, a NaN stored) cannot
# be compared.
NEEDED = ("log_likelihood", "aic", "bic", "n_parameters", "free", "per_trial_log_likelihood")


def create(session: Session, lab_id: str, body: ComparisonCreate) -> ComparisonOut:
    """The comparison of body.fits (a, b) at body.level."""
    repo = Jobs(session, lab_id, "fit")
    jobs = [repo.get(fit_id) for fit_id in body.fits]  # another lab's id, or a made-up one: 404 (before any 409)
    for job in jobs:
        job_rows.require_succeeded(job, "only succeeded fits can be compared", name_it=True)
    a, b = jobs
    if a.dataset_id != b.dataset_id:
        raise _not_comparable(
            f"fit {a.id} is of dataset {a.dataset_id} and fit {b.id} of dataset {b.dataset_id}: "
            "compare fits of the same dataset",
            "fits",
        )
    if a.options.get("subject") != b.options.get("subject"):
        raise _not_comparable(
            f"fit {a.id} is of subject {a.options.get('subject')!r} and fit {b.id} of subject "
            f"{b.options.get('subject')!r}: compare fits of the same trials",
            "fits",
        )
    for i, job in enumerate(jobs):
        _check_result(job, f"fits.{i}")
    try:
        out = compare_fits(a.result or {}, b.result or {}, body.level)
    except NotComparable as e:
        raise _not_comparable(str(e), e.field) from None
    assert a.dataset_id is not None  # a fit is always of a dataset
    links = {"a": f"/v1/fits/{a.id}", "b": f"/v1/fits/{b.id}", "dataset": f"/v1/datasets/{a.dataset_id}"}
    out["cross_validated"] = _cross_validated(session, a, b, body.level)
    if out["cross_validated"] is not None:
        ids = out["cross_validated"]["cross_validations"]
        links.update(
            {
                "a_cross_validation": f"/v1/cross-validations/{ids[0]}",
                "b_cross_validation": f"/v1/cross-validations/{ids[1]}",
            }
        )
    return ComparisonOut.model_validate(
        {**_finite(out), "fits": (a.id, b.id), "dataset": a.dataset_id, "level": body.level, "links": links}
    )


def _cross_validated(session: Session, a: Job, b: Job, level: float) -> dict[str, Any] | None:
    """The held-out comparison of the fits' newest cross-validations on the same folds, if any."""
    from models.inference.crossval import compare_cross_validated

    pair = cross_validations.latest_pair(session, a, b)
    if pair is None:
        return None
    x, y = pair
    assert x.result is not None and y.result is not None
    try:
        out = compare_cross_validated(x.result, y.result, level)
    except NotComparable:  # the trials differ (a fit of one subject against the dataset's): no answer
        return None
    return {**out, "cross_validations": (x.id, y.id)}


def _not_comparable(detail: str, field: str) -> Problem:
    return Problem(422, "Not comparable", detail, slug="not-comparable", field=field)


def _check_result(job: Job, field: str) -> None:
    result = job.result or {}
    missing = [key for key in NEEDED if result.get(key) is None]
    per_trial = result.get("per_trial_log_likelihood")
    if not missing and (not isinstance(per_trial, list) or any(v is None for v in per_trial)):
        missing = ["per_trial_log_likelihood"]  # a trial's log-likelihood was not finite
    if missing:
        raise _not_comparable(
            f"fit {job.id}'s result has no finite {', '.join(missing)} (a fit by an older "
            "worker, or one whose likelihood was not finite); fit it again to compare it",
            field,
        )


def _finite(value: Any) -> Any:
    """NaN and infinities as None (JSON has neither), as in a fit's stored result."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value
