"""Per-subject fits (app/services/fits.py): one request queues one fit per subject as a group, a
retry answers the same group, and the comparison puts their estimates side by side, lab-scoped."""

from __future__ import annotations

import pytest

from tests.helpers.api import assert_problem, upload


def _finish(settings, fit_id: str, theta: dict, low: float):
    """Mark a fit succeeded with a result shaped like the worker's."""
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        job = session.get(Job, fit_id)
        job.status = "succeeded"
        job.result = {
            "estimates": theta,
            "intervals_90": {k: [v - low, v + low] for k, v in theta.items()},
            "fixed": {},
            "sigma_a": 0.05,
            "log_likelihood": -12.5,
            "n_trials": 12,
            "converged": True,
            "units": {"gain_v": "m/s", "goal_radius": "m"},
            "subject": job.options["subject"],
        }
        session.commit()


def test_per_subject_fits_in_one_request_and_their_comparison(service, settings, lab_key, other_key, two_subjects):
    key = {"X-API-Key": lab_key}
    request = {"dataset": two_subjects["id"], "per_subject": True, "options": {"max_iterations": 3}}
    r = service.post("/v1/fits", json=request, headers={**key, "Idempotency-Key": "group-1"})
    assert r.status_code == 202, r.text
    group = r.json()
    assert group["subjects"] == ["m1", "m2"] and len(group["fits"]) == 2
    assert r.headers["location"] == group["links"]["compare"] == f"/v1/fits/compare?group={group['group']}"
    for fit, subject in zip(group["fits"], ["m1", "m2"]):
        assert fit["status"] == "queued" and fit["options"]["subject"] == subject
        assert fit["options"]["group"] == group["group"] and fit["options"]["max_iterations"] == 3
    # A retry answers the same group; nothing new is queued.
    again = service.post("/v1/fits", json=request, headers={**key, "Idempotency-Key": "group-1"})
    assert again.json() == group and service.get("/v1/fits", headers=key).json()["total"] == 2

    table = service.get(group["links"]["compare"], headers=key).json()
    assert [row["subject"] for row in table["rows"]] == ["m1", "m2"]
    assert all(row["status"] == "queued" and row["estimates"] is None for row in table["rows"])
    ids = [f["id"] for f in group["fits"]]
    _finish(settings, ids[0], {"gain_v": 1.6, "goal_radius": 0.5}, 0.1)
    _finish(settings, ids[1], {"gain_v": 2.2, "goal_radius": 0.7}, 0.2)
    table = service.get(group["links"]["compare"], headers=key).json()
    assert table["group"] == group["group"] and table["parameters"] == ["gain_v", "goal_radius"]
    assert table["units"] == {"gain_v": "m/s", "goal_radius": "m"}
    m1, m2 = table["rows"]
    assert m1["estimates"]["gain_v"] == 1.6 and m2["intervals_90"]["goal_radius"] == pytest.approx([0.5, 0.9])
    assert m1["sigma_a"] == 0.05 and m1["log_likelihood"] == -12.5 and m1["status"] == "succeeded"
    assert [(e["subject"], e["estimate"]) for e in table["by_parameter"]["gain_v"]] == [("m1", 1.6), ("m2", 2.2)]
    by_ids = service.get(f"/v1/fits/compare?ids={ids[1]},{ids[0]}", headers=key).json()
    assert [row["fit"] for row in by_ids["rows"]] == [ids[1], ids[0]] and by_ids["group"] is None

    # Lab-scoped: another lab gets what a made-up id gets.
    other = {"X-API-Key": other_key}
    from app.core.ids import new_id

    for url in (group["links"]["compare"], f"/v1/fits/compare?ids={ids[0]}"):
        theirs = assert_problem(service.get(url, headers=other), 404)
        made_up = assert_problem(
            service.get(url.replace(ids[0], new_id()).replace(group["group"], new_id()), headers=key), 404
        )
        assert theirs["detail"] == made_up["detail"]
    assert_problem(service.get("/v1/fits/compare", headers=key), 422)
    assert_problem(service.get("/v1/fits/compare?group=x&ids=y", headers=key), 422)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_per_subject_needs_subjects(service, lab_key, simulated_csv):
    ds = upload(service, lab_key, simulated_csv).json()
    body = assert_problem(
        service.post("/v1/fits", json={"dataset": ds["id"], "per_subject": True}, headers={"X-API-Key": lab_key}),
        422,
        "invalid-fit-options",
    )
    assert body["field"] == "per_subject" and "subject column" in body["detail"]
