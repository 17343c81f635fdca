"""Uploaded trials → a validated dataset in SI units (docs/data-contract.md).

The formats (formats: CSV, Parquet, JSON; nwb: NWB) read an upload into typed columns; the rules
every dataset meets (units, validation, resampling, filters) are models/data's, shared with
`irc fit`; this package adds the metadata form field (metadata), the canonical bytes and content
hash (canonical), the whole upload as the endpoint runs it (pipeline) and the processes it runs
in (offload). No web or database imports: the service and the worker call it, and so can a
notebook.

    read_table(bytes)  → typed columns, in the user's units, with the row numbers they see
    prepare(columns)   → SI lab-frame columns + padded firefly-frame Trials, exclusion counts
    canonical_csv      → deterministic bytes of the kept trials (what the artifact store keeps)
    content_hash       → sha256 used to deduplicate uploads of the same content
    load_canonical     → canonical bytes back to columns (for the worker)
"""

from app.ingest.canonical import canonical_csv, content_hash, load_canonical, subject_rows
from app.ingest.formats import detect_format, read_table
from app.ingest.metadata import DatasetMetadata, TrialFiltersIn, parse_metadata
from app.ingest.pipeline import Ingested, ingest, prepare
from models.data.contract import DataContractError
from models.data.validation import PreparedDataset

__all__ = [
    "DataContractError",
    "DatasetMetadata",
    "Ingested",
    "PreparedDataset",
    "TrialFiltersIn",
    "canonical_csv",
    "content_hash",
    "detect_format",
    "ingest",
    "load_canonical",
    "parse_metadata",
    "prepare",
    "read_table",
    "subject_rows",
]
