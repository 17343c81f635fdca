"""POST /v1/fits/{id}/recovery (app/services/recoveries.py, worker/recovery.py): a recovery check of
a succeeded fit queues one child job per replicate and a join that waits for them; the replicates
simulate at θ̂ with the dataset's own trials and are fitted with the fit's options; the join gives
bias, spread and coverage per free parameter and a figure; cancel reaches the replicates; a failed
replicate fails the check naming it; unknown or other labs' fits 404, unfinished ones 409, the
replicate count is bounded (422 naming the field). The join runs in-process (tests/helpers/jobs.py)
on replicates' results made here; tests/app/client/test_against_server.py runs a whole check, its
replicates fitted, through a real server and its worker."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app.schemas.recoveries import MAX_REPLICATES
from tests.helpers.api import assert_problem, upload
from tests.helpers.jobs import run_here

# The service's machinery, not the science: few particles, one EM iteration, no refinement.
CHEAP = {"particles": 8, "max_iterations": 1, "seed": 5, "refine_iterations": 0, "optimizer": "adam", "starts": 1}
THETA = {
    "gain_v": 1.6,
    "gain_w": 1.55,
    "proc_noise_v": 0.2,
    "proc_noise_w": 0.2,
    "obs_noise_v": 0.31,
    "obs_noise_w": 0.3,
    "goal_radius": 0.5,
    "action_cost_v": 0.1,
    "action_cost_w": 0.1,
}
FIXED = {"action_cost_v": 0.1, "action_cost_w": 0.1}


@pytest.fixture
def fit(service, settings, lab_key, simulated_csv) -> str:
    """A fit of the simulated dataset, marked succeeded with a result shaped like the worker's."""
    from app.db.orm import Job
    from app.db.session import session_factory

    r = upload(service, lab_key, simulated_csv)
    assert r.status_code == 201, r.text
    r = service.post(
        "/v1/fits",
        json={"dataset": r.json()["id"], "options": {**CHEAP, "fixed": FIXED}},
        headers={"X-API-Key": lab_key},
    )
    assert r.status_code == 202, r.text
    fit_id = r.json()["id"]
    with session_factory(settings.resolved_database_url)() as session:
        job = session.get(Job, fit_id)
        job.status = "succeeded"
        job.result = {
            "estimates": THETA,
            "motor_noise": {"action_v": 0.05, "action_w": 0.06},
            "sigma_a": 0.055,
            "free": [k for k in THETA if k not in FIXED],
            "fixed": FIXED,
            "dataset": job.dataset_id,
        }
        session.commit()
    return fit_id


def _check(service, key: str, fit_id: str, **body):
    return service.post(f"/v1/fits/{fit_id}/recovery", json=body, headers={"X-API-Key": key})


def _replicates(settings, recovery_id: str) -> list:
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        rows = session.scalars(select(Job).where(Job.parent_id == recovery_id)).all()
        return sorted(((j.options["replicate"], j.id, j.kind, j.status) for j in rows), key=lambda r: r[0])


def test_a_check_queues_one_job_per_replicate_and_a_join(service, settings, lab_key, fit):
    r = _check(service, lab_key, fit, replicates=3)
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/recoveries/{body['id']}" == body["links"]["self"]
    assert (body["kind"], body["status"], body["fit"], body["result"]) == ("recovery", "queued", fit, None)
    assert body["links"]["fit"] == f"/v1/fits/{fit}" and "plot" not in body["links"]
    assert (body["progress"]["replicates_total"], body["progress"]["replicates_done"]) == (3, 0)
    replicates = _replicates(settings, body["id"])
    assert [(b, kind, status) for b, _, kind, status in replicates] == [(b, "recovery-rep", "queued") for b in range(3)]
    got = service.get(body["links"]["self"], headers={"X-API-Key": lab_key}).json()
    assert got["id"] == body["id"] and got["status"] == "queued"
    listed = service.get("/v1/recoveries", headers={"X-API-Key": lab_key}).json()
    assert [item["id"] for item in listed["items"]] == [body["id"]]
    # The replicates are no fits of the lab's: they show only in the check's progress.
    fits = service.get("/v1/fits", headers={"X-API-Key": lab_key}).json()
    assert [item["id"] for item in fits["items"]] == [fit]


def _replicate_result(b: int) -> dict:
    """A replicate's result as worker.recovery.run_replicate returns it: estimates off the truth by
    b − 0.5 tenths of it, intervals ± 10 % of the estimate (replicates 0 and 1 hold the truth, 2
    does not)."""
    estimates = {k: v * (1 + (b - 0.5) / 10) for k, v in THETA.items() if k not in FIXED} | FIXED
    intervals = {k: [v * 0.9, v * 1.1] for k, v in estimates.items() if k not in FIXED}
    return {"replicate": b, "seed": 1000 + b, "estimates": estimates, "intervals": intervals, "converged": b != 2}


def test_the_join_gives_bias_spread_coverage_and_a_figure(service, settings, lab_key, fit):
    from app.db.orm import Job
    from app.db.session import session_factory
    from app.services.jobs import settle_family
    from worker.recovery import run_recovery

    recovery = _check(service, lab_key, fit, replicates=3).json()
    with session_factory(settings.resolved_database_url)() as session:
        for b, job_id, _, _ in _replicates(settings, recovery["id"]):
            job = session.get(Job, job_id)
            job.status, job.result = "succeeded", _replicate_result(b)
        session.commit()
        settle_family(session, recovery["id"])
    waiting = service.get(recovery["links"]["self"], headers={"X-API-Key": lab_key}).json()
    assert waiting["progress"]["replicates_done"] == 3 and waiting["progress"]["stage"] == "summarising"
    r = service.get(f"/v1/recoveries/{recovery['id']}/plot", headers={"X-API-Key": lab_key})
    assert_problem(r, 409, "recovery-not-finished")
    assert run_here(settings, recovery["id"], run_recovery) == "succeeded"
    done = service.get(recovery["links"]["self"], headers={"X-API-Key": lab_key}).json()
    assert done["status"] == "succeeded", done
    result = done["result"]
    assert (result["fit"], result["replicates"], result["converged"]) == (fit, 3, 2)
    assert sorted(result["per_parameter"]) == sorted(k for k in THETA if k not in FIXED)
    for name, p in result["per_parameter"].items():
        assert p["truth"] == THETA[name]
        assert p["bias"] == pytest.approx(THETA[name] * 0.05)  # mean offset (−0.5 + 0.5 + 1.5) / 3 tenths
        assert p["spread"] == pytest.approx(THETA[name] * 0.1)
        assert (p["held"], p["intervals"], p["coverage_90"]) == (2, 3, pytest.approx(2 / 3))
    assert [f["replicate"] for f in result["fits"]] == [0, 1, 2]
    plot = service.get(done["links"]["plot"], headers={"X-API-Key": lab_key})
    assert plot.status_code == 200 and plot.headers["content-type"] == "image/png"
    assert plot.content.startswith(b"\x89PNG")


def test_a_failed_replicate_fails_the_check_naming_it(service, settings, lab_key, fit):
    recovery = _check(service, lab_key, fit, replicates=2).json()
    replicates = _replicates(settings, recovery["id"])

    def broken(*_):
        raise RuntimeError("simulated failure")

    assert run_here(settings, replicates[1][1], broken) == "failed"
    got = service.get(recovery["links"]["self"], headers={"X-API-Key": lab_key}).json()
    assert got["status"] == "failed"
    assert got["error"]["detail"] == "replicate 1 failed: simulated failure"
    assert [status for *_, status in _replicates(settings, recovery["id"])] == ["cancelled", "failed"]


def test_cancel_reaches_the_replicates(service, settings, lab_key, fit):
    recovery = _check(service, lab_key, fit, replicates=3).json()
    r = service.post(recovery["links"]["cancel"], headers={"X-API-Key": lab_key})
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled"
    assert {status for *_, status in _replicates(settings, recovery["id"])} == {"cancelled"}


def test_the_same_idempotency_key_gives_the_same_check(service, settings, lab_key, fit):
    headers = {"X-API-Key": lab_key, "Idempotency-Key": "check-1"}
    first = service.post(f"/v1/fits/{fit}/recovery", json={"replicates": 2}, headers=headers)
    again = service.post(f"/v1/fits/{fit}/recovery", json={"replicates": 2}, headers=headers)
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    assert len(_replicates(settings, first.json()["id"])) == 2


def test_an_unfinished_fit_answers_409(service, lab_key, simulated_csv):
    dataset = upload(service, lab_key, simulated_csv).json()["id"]
    fit_id = service.post("/v1/fits", json={"dataset": dataset}, headers={"X-API-Key": lab_key}).json()["id"]
    body = assert_problem(_check(service, lab_key, fit_id), 409, "fit-not-succeeded")
    assert body["fit_status"] == "queued"


def test_another_labs_fit_and_check_answer_404(service, lab_key, other_key, fit):
    assert_problem(_check(service, other_key, fit), 404, "not-found")
    assert_problem(_check(service, lab_key, "f" * 32), 404, "not-found")
    recovery = _check(service, lab_key, fit, replicates=2).json()
    for method, path in (
        ("GET", recovery["links"]["self"]),
        ("POST", recovery["links"]["cancel"]),
        ("GET", f"/v1/recoveries/{recovery['id']}/plot"),
    ):
        assert_problem(service.request(method, path, headers={"X-API-Key": other_key}), 404, "not-found")


@pytest.mark.parametrize("replicates", [1, MAX_REPLICATES + 1, "many", None])
def test_the_replicate_count_is_bounded(service, lab_key, fit, replicates):
    body = assert_problem(_check(service, lab_key, fit, replicates=replicates), 422)
    assert "replicates" in str(body)


def test_the_routes_are_documented(service):
    paths = service.get("/openapi.json").json()["paths"]
    assert "post" in paths["/v1/fits/{fit_id}/recovery"]
    for path in ("/v1/recoveries", "/v1/recoveries/{recovery_id}", "/v1/recoveries/{recovery_id}/plot"):
        assert "get" in paths[path]
    assert "post" in paths["/v1/recoveries/{recovery_id}/cancel"]
