"""Hostile and bad input: every entry of the corpus (tests/app/api/hostile_corpus.py) must be
answered with a 4xx problem+json whose `detail` names the problem, and must leave the database
(row counts) and the artifact store (file listing) as they were. It runs on SQLite; a handful also
run on PostgreSQL, where a NUL or an out-of-range number reaches a stricter server.
"""

from __future__ import annotations

import time

import pytest

from tests.app.api.hostile_corpus import CORPUS, ON_POSTGRES, Bad, Ctx, hostile_settings
from tests.helpers.api import PROBLEM, snapshot, upload

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
POSTGRES = pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)


@pytest.fixture
def settings(tmp_path, database_url):
    return hostile_settings(tmp_path, database_url)


def test_the_corpus_is_big_and_named_uniquely():
    ids = [c.id for c in CORPUS]
    assert len(ids) == len(set(ids)) and len(ids) >= 60
    assert ON_POSTGRES <= set(ids)


def run_case(case: Bad, service, lab_key, settings, simulated, simulated_csv):
    ctx = Ctx(service, lab_key, simulated, simulated_csv)
    if case.needs_dataset:
        r = upload(service, lab_key, simulated_csv)
        assert r.status_code == 201, r.text
        ctx.dataset = r.json()["id"]
    if case.setup:
        case.setup(ctx)
    before = snapshot(settings)
    start = time.monotonic()
    r = case.send(ctx)
    took = time.monotonic() - start
    assert r.status_code == case.status, f"{case.id}: {r.status_code} {r.text[:500]}"
    assert r.headers["content-type"].startswith(PROBLEM), r.headers["content-type"]
    body = r.json()
    assert body["status"] == case.status and body["title"], body
    if case.slug:
        assert body["type"].endswith("/" + case.slug), body["type"]
    for text in case.says:
        assert text in body.get("detail", ""), f"{case.id}: {text!r} not in {body.get('detail')!r}"
    assert snapshot(settings) == before, f"{case.id} changed the database or the store"
    assert took < case.max_seconds, f"{case.id} took {took:.1f} s"


@SQLITE
@pytest.mark.parametrize("case", CORPUS, ids=[c.id for c in CORPUS])
def test_bad_input_is_a_4xx_problem_that_changes_nothing(case, service, lab_key, settings, simulated, simulated_csv):
    run_case(case, service, lab_key, settings, simulated, simulated_csv)


@POSTGRES
@pytest.mark.parametrize(
    "case", [c for c in CORPUS if c.id in ON_POSTGRES], ids=[c.id for c in CORPUS if c.id in ON_POSTGRES]
)
def test_bad_input_on_postgresql(case, service, lab_key, settings, simulated, simulated_csv):
    run_case(case, service, lab_key, settings, simulated, simulated_csv)


@pytest.mark.parametrize("database_url", ["sqlite", "postgresql"], indirect=True)
def test_text_the_database_cannot_store_is_a_4xx(service, lab_key, database_url):
    """A NUL reaches the database through routes that take free text (ensemble names): SQLite finds
    nothing, PostgreSQL refuses the query, and that is a 422 (app.core.problems), not a 500."""
    r = service.get("/v1/ensembles/%00/versions", headers={"X-API-Key": lab_key})
    assert r.headers["content-type"].startswith(PROBLEM), r.text
    assert r.status_code == (404 if database_url.startswith("sqlite") else 422), r.text
    r = service.get("/v1/fits?dataset=%00", headers={"X-API-Key": lab_key})
    assert r.status_code == 200 and r.json()["total"] == 0  # a filter nothing matches
