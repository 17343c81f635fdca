"""The shipped ensembles as a fresh deployment registers them (app.services.registry.register_shipped):
firefly:1 the single network, firefly:2 the default of K networks; firefly@default at 2 when its
quality checks passed (else at 1); a training reserves the next number."""

from __future__ import annotations

from models.agent.bundle import read_manifest, shipped_path

SINGLE, DEFAULT = 1, 2
SINGLE_MANIFEST = read_manifest(shipped_path("single"))
DEFAULT_MANIFEST = read_manifest(shipped_path("default"))
DEFAULT_ALIAS = DEFAULT if DEFAULT_MANIFEST["metrics"]["passed"] else SINGLE  # where firefly@default points
NEXT = 3  # the version the first training reserves
