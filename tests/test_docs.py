"""The documentation site: it builds with `mkdocs build --strict`, every `docs/….md` the code cites
exists, and neither the code nor the docs cite the design notes outside the repository (a fresh
clone has none: the docs must stand on their own)."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
CODE_FOLDERS = ("models", "app", "worker", "benchmarks")
# `docs/<path>.md` as code comments and docstrings cite a page (not part of a longer path or URL).
DOC_REFERENCE = re.compile(r"(?<![\w./-])docs/((?:[\w-]+/)*[\w.-]+\.md)\b")
# Spelled in two parts so that this guard does not itself read as such a citation.
DESIGN_CITATION = "DESIGN" + " §"
OUTSIDE_CITATIONS = (DESIGN_CITATION, "../" + "shared")


def _code_files() -> list[Path]:
    return sorted(p for folder in CODE_FOLDERS for p in (ROOT / folder).rglob("*.py"))


def _doc_pages() -> list[Path]:
    return sorted(DOCS.rglob("*.md"))


def test_site_builds_strict(tmp_path):
    if importlib.util.find_spec("mkdocs") is None:
        pytest.skip("mkdocs is not installed (pip install -e '.[dev]')")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}  # material's banner on stderr, not a problem
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(ROOT / "mkdocs.yml"),
            "--site-dir",
            str(tmp_path / "site"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert run.returncode == 0, f"mkdocs build --strict failed ({run.returncode}):\n{run.stderr}\n{run.stdout}"


def test_cited_pages_exist():
    missing = []
    for path in _code_files():
        for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            for page in DOC_REFERENCE.findall(line):
                if not (DOCS / page).is_file():
                    missing.append(f"{path.relative_to(ROOT)}:{lineno}: docs/{page}")
    assert not missing, "the code cites documentation pages that do not exist:\n" + "\n".join(missing)


def test_reference_pattern():
    """The pattern finds citations in prose and not parts of other paths."""
    assert DOC_REFERENCE.findall("See docs/design/prefix-tree.md and docs/design/latent-noise.md.") == [
        "design/prefix-tree.md",
        "design/latent-noise.md",
    ]
    assert DOC_REFERENCE.findall("(docs/index.md#top)") == ["index.md"]
    assert DOC_REFERENCE.findall("mkdocs/x.md site/docs/y.md https://h/docs/z.md") == []


def test_no_citations_outside_the_repository():
    offending = []
    for paths, needles in ((_code_files(), (DESIGN_CITATION,)), (_doc_pages(), OUTSIDE_CITATIONS)):
        for path in paths:
            for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
                offending.extend(
                    f"{path.relative_to(ROOT)}:{lineno}: {needle!r}" for needle in needles if needle in line
                )
    assert not offending, (
        "cite the documentation site (docs/…), not the design notes outside the repository:\n" + "\n".join(offending)
    )
