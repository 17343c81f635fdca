"""One upload, start to end, as the upload endpoint runs it (in a pool process, app/ingest/offload.py):
read the file, validate it against the ensemble's task (models/data), form its canonical bytes and
hash them. Every problem with the data is a DataContractError naming the row and column."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from app.ingest.canonical import canonical_csv, content_hash
from app.ingest.formats import read_table
from app.ingest.metadata import DatasetMetadata
from models.data import validation
from models.data.validation import PreparedDataset
from models.task.spec import TaskSpec


@dataclass(frozen=True)
class Ingested:
    """What the upload endpoint keeps of a prepared dataset (the padded trials stay behind: they
    would only cost pickling)."""

    digest: str
    canonical: bytes
    dt: float
    world: dict[str, float]
    summary: dict[str, Any]


def prepare(columns: Mapping[str, Any], metadata: DatasetMetadata, spec: TaskSpec) -> PreparedDataset:
    """models.data.validation.prepare under the upload's metadata."""
    return validation.prepare(columns, metadata.declaration(), spec)


def ingest(
    content: bytes,
    filename: str | None,
    content_type: str | None,
    max_rows: int,
    metadata: DatasetMetadata,
    spec: TaskSpec,
) -> Ingested:
    """An upload read, validated against `spec`, converted and hashed."""
    columns = read_table(content, filename, content_type, max_rows=max_rows, columns=metadata.columns)
    prepared = prepare(columns, metadata, spec)
    canonical = canonical_csv(prepared)
    return Ingested(
        content_hash(prepared, canonical=canonical), canonical, prepared.dt, prepared.world, prepared.summary
    )
