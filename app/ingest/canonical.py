"""The canonical form of a dataset: the bytes the artifact store keeps, the hash that deduplicates
uploads of the same content, and the way back to columns (for the worker and the surfaces).

    canonical_csv(prepared)   → deterministic bytes of the kept trials
    content_hash(prepared)    → sha256 of what the dataset means
    load_canonical(bytes)     → the columns again, exactly
"""

from __future__ import annotations

import hashlib
import json
import sys
from typing import Any

import numpy as np

from app.ingest.formats import read_table
from models.data.contract import KNOWN
from models.data.validation import PreparedDataset

# Tag hashed with every dataset: bump it when the canonical form changes, so old hashes don't match.
CANONICAL_FORMAT = "irc-dataset/1"


def canonical_csv(prepared: PreparedDataset) -> bytes:
    """The kept trials as tidy CSV: SI units, lab frame, REQUIRED then optional columns present,
    rows by trial then t, floats as repr (the shortest text that reads back to the same double;
    they were rounded to 12 significant digits), rewarded as 1/0, "\\n" line ends."""
    names = [k for k in KNOWN if k in prepared.columns]
    cells = [_cells(k, prepared.columns[k]) for k in names]
    lines = [",".join(names)] + list(map(",".join, zip(*cells)))
    return ("\n".join(lines) + "\n").encode("utf-8")


def _cells(name: str, values: np.ndarray) -> list[str]:
    """One column as CSV fields. Formatting is most of the cost (a million rows: seconds), so each
    distinct value is formatted once where values repeat (t, targets, trial ids, subjects)."""
    if name == "rewarded":
        return np.where(values, "1", "0").tolist()
    unique, inverse = np.unique(values, return_inverse=True)
    if values.dtype.kind == "f":
        text = list(map(float.__repr__, unique.tolist()))
    elif values.dtype.kind in "iu":
        text = list(map(str, unique.tolist()))
    else:
        text = [_quote(v) for v in unique.tolist()]
    return np.asarray(text, dtype=object)[inverse.reshape(-1)].tolist()


def _quote(text: str) -> str:
    """csv.QUOTE_MINIMAL's rule, for the text columns."""
    if any(ch in text for ch in ',"\r\n'):
        return '"' + text.replace('"', '""') + '"'
    return text


def content_hash(prepared: PreparedDataset, *, canonical: bytes | None = None) -> str:
    """sha256 of what the dataset means: the canonical CSV plus the Δt and world it was checked
    against, the resampling method and the trial filters. Units, column names and format are already
    applied, so the same trials as CSV, Parquet or JSON, in m or cm, hash alike; the same upload with
    another filter set is another dataset. `canonical`: canonical_csv(prepared), when the caller has
    it already (a million rows take seconds to format)."""
    meaning: dict[str, Any] = {"format": CANONICAL_FORMAT, "dt": prepared.dt, "world": prepared.world}
    # Only when used, so that the hashes of plain uploads stay what they were.
    if prepared.resample != "none":
        meaning["resample"] = prepared.resample
    if prepared.filters:
        meaning["filters"] = prepared.filters
    h = hashlib.sha256(json.dumps(meaning, sort_keys=True, separators=(",", ":")).encode("utf-8"))
    h.update(b"\n")
    h.update(canonical if canonical is not None else canonical_csv(prepared))
    return h.hexdigest()


def load_canonical(content: bytes) -> dict[str, np.ndarray]:
    """canonical_csv bytes back to columns (SI, lab frame), exactly: floats round-trip through repr."""
    return dict(read_table(content, "canonical.csv", "text/csv", max_rows=sys.maxsize))


def subject_rows(columns: dict[str, np.ndarray], subject: str | None) -> dict[str, np.ndarray]:
    """The canonical columns of one subject's trials (a per-subject fit's options["subject"]), or all."""
    if subject is None:
        return columns
    keep = columns["subject"] == subject if "subject" in columns else None
    if keep is None or not keep.any():
        raise ValueError(f"the dataset has no trials of subject {subject!r}")
    return {k: v[keep] for k, v in columns.items()}
