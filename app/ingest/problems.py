"""Ingestion's problems as the API answers them (RFC 9457, app/core/problems.py): a file that breaks
the data contract, metadata that cannot be read, a pool process that died."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError

from app.core.problems import Problem
from app.ingest.offload import IngestUnavailable
from models.data.contract import DataContractError


def dataset_problem(e: DataContractError) -> Problem:
    """422 whose type is the error's code, with the row, column and field it names."""
    return Problem(422, "Invalid dataset", str(e), slug=e.code, row=e.row, column=e.column, field=e.field)


def metadata_problem(e: ValidationError) -> Problem:
    """422 naming each field of the metadata form field that is wrong (at most five in the detail)."""
    errors: list[dict[str, Any]] = [
        {
            "field": "metadata." + ".".join(str(p) for p in err["loc"]) if err["loc"] else "metadata",
            "message": err["msg"].removeprefix("Value error, "),
        }
        for err in e.errors()
    ]
    return Problem(
        422,
        "Invalid metadata",
        "; ".join(f"{x['field']}: {x['message']}" for x in errors[:5]),
        slug="invalid-metadata",
        errors=errors,
    )


def unavailable_problem(e: IngestUnavailable) -> Problem:
    return Problem(
        503,
        "Service unavailable",
        f"{e}; nothing was stored, retry shortly",
        slug="ingest-unavailable",
        headers={"Retry-After": "1"},
    )
