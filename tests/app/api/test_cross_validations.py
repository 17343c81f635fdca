"""POST /v1/fits/{id}/cross-validation (app/services/cross_validations.py, worker/cross_validation.py):
a cross-validation of a succeeded fit queues one child job per fold and a join that waits for them;
the join sums the folds' held-out log-likelihoods; a failed fold fails it naming the fold; cancel
reaches the folds; unknown or other labs' fits 404, unfinished ones 409, the fold count is bounded
(422 naming the field, also above the fit's trial count). Two fits cross-validated on the same
folds are compared on held-out trials by POST /v1/comparisons. The joins run in-process
(tests/helpers/jobs.py) on folds' results made here; tests/app/client/test_commands_tools.py fits
real folds through the client."""

from __future__ import annotations

import math

import pytest
from sqlalchemy import select

from app.schemas.cross_validations import MAX_FOLDS
from tests.app.api.test_comparisons import _compare, _finish, _fit, _per_trial, _result, dataset, nested
from tests.helpers.api import assert_problem
from tests.helpers.jobs import run_here

__all__ = ["dataset", "nested"]  # fixtures, used by name


def _cross_validate(service, key: str, fit_id: str, **body):
    return service.post(f"/v1/fits/{fit_id}/cross-validation", json=body, headers={"X-API-Key": key})


def _folds(settings, cv_id: str) -> list[tuple[int, str, str, str]]:
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        rows = session.scalars(select(Job).where(Job.parent_id == cv_id)).all()
        return sorted(((j.options["fold"], j.id, j.kind, j.status) for j in rows), key=lambda r: r[0])


def _fold_result(fold: int, folds: int, per_trial: list[float], seed: int = 0) -> dict:
    """A fold's result as worker.cross_validation.run_fold returns it: the trials with id ≡ fold
    (mod folds), scored as `per_trial` says (trial ids are 1-based)."""
    trials = [i + 1 for i in range(len(per_trial)) if i % folds == fold]
    lls = [per_trial[t - 1] for t in trials]
    return {
        "fold": fold,
        "folds": folds,
        "split_seed": seed,
        "trials": trials,
        "per_trial_log_likelihood": lls,
        "log_likelihood": math.fsum(lls),
        "monte_carlo_variance": 0.04 * len(lls),
        "theta": {"gain_v": 1.6 + fold / 100},
        "converged": fold != 1,
        "fitted_trials": len(per_trial) - len(trials),
    }


def _finish_folds(settings, cv_id: str, per_trial: list[float], folds: int, seed: int = 0) -> None:
    from app.db.orm import Job
    from app.db.session import session_factory
    from app.services.jobs import settle_family

    with session_factory(settings.resolved_database_url)() as session:
        for j, job_id, _, _ in _folds(settings, cv_id):
            job = session.get(Job, job_id)
            job.status, job.result = "succeeded", _fold_result(j, folds, per_trial, seed)
        session.commit()
        settle_family(session, cv_id)


def _cross_validated(service, settings, key: str, fit_id: str, per_trial: list[float], folds: int = 3, seed: int = 0):
    """A cross-validation of the fit whose folds score the trials as `per_trial` says, joined."""
    from worker.cross_validation import run_cross_validation

    cv = _cross_validate(service, key, fit_id, folds=folds, seed=seed).json()
    _finish_folds(settings, cv["id"], per_trial, folds, seed)
    assert run_here(settings, cv["id"], run_cross_validation) == "succeeded"
    return service.get(cv["links"]["self"], headers={"X-API-Key": key}).json()


@pytest.fixture
def fit(service, settings, lab_key, dataset) -> str:
    fit_id = _fit(service, lab_key, dataset)
    _finish(settings, fit_id, _result({}, _per_trial(1)))
    return fit_id


def test_a_cross_validation_queues_one_job_per_fold_and_a_join(service, settings, lab_key, fit):
    r = _cross_validate(service, lab_key, fit, folds=4, seed=3)
    assert r.status_code == 202, r.text
    body = r.json()
    assert r.headers["location"] == f"/v1/cross-validations/{body['id']}" == body["links"]["self"]
    assert (body["kind"], body["status"], body["fit"], body["result"]) == ("crossval", "queued", fit, None)
    assert body["options"] == {"fit_id": fit, "folds": 4, "seed": 3} and body["links"]["fit"] == f"/v1/fits/{fit}"
    assert (body["progress"]["folds_total"], body["progress"]["folds_done"]) == (4, 0)
    folds = _folds(settings, body["id"])
    assert [(j, kind, status) for j, _, kind, status in folds] == [(j, "crossval-fold", "queued") for j in range(4)]
    listed = service.get("/v1/cross-validations", headers={"X-API-Key": lab_key}).json()
    assert [item["id"] for item in listed["items"]] == [body["id"]]
    # The folds' fits are no fits of the lab's: they show only in the cross-validation's progress.
    fits = service.get("/v1/fits", headers={"X-API-Key": lab_key}).json()
    assert [item["id"] for item in fits["items"]] == [fit]


def test_the_join_sums_the_held_out_log_likelihoods(service, settings, lab_key, fit):
    per_trial = _per_trial(7)
    done = _cross_validated(service, settings, lab_key, fit, per_trial, folds=3)
    assert done["status"] == "succeeded", done
    result = done["result"]
    assert (result["fit"], result["folds"], result["split_seed"]) == (fit, 3, 0)
    assert result["log_likelihood"] == pytest.approx(math.fsum(per_trial))
    assert result["monte_carlo_se"] == pytest.approx(math.sqrt(0.04 * len(per_trial)))
    assert result["trials"] == list(range(1, 25)) and result["per_trial_log_likelihood"] == pytest.approx(per_trial)
    assert [(f["fold"], f["trials"], f["converged"]) for f in result["per_fold"]] == [
        (0, 8, True),
        (1, 8, False),
        (2, 8, True),
    ]
    assert result["per_fold"][2]["estimates"] == {"gain_v": 1.62}


def test_fits_cross_validated_on_the_same_folds_are_compared_on_held_out_trials(service, settings, lab_key, nested):
    a, b, _ = nested
    assert _compare(service, lab_key, [a, b]).json()["cross_validated"] is None  # none yet
    worse = _per_trial(2)
    better = [v + 0.5 + 0.1 * math.cos(i) for i, v in enumerate(worse)]  # a predicts every trial better
    cv_a = _cross_validated(service, settings, lab_key, a, better)
    # b's cross-validation on other folds (another seed) is no pair for a's.
    _cross_validated(service, settings, lab_key, b, worse, seed=9)
    assert _compare(service, lab_key, [a, b]).json()["cross_validated"] is None
    cv_b = _cross_validated(service, settings, lab_key, b, worse)
    body = _compare(service, lab_key, [a, b]).json()
    cv = body["cross_validated"]
    assert cv["test"] == "cross-validated" and cv["cross_validations"] == [cv_a["id"], cv_b["id"]]
    assert (cv["folds"], cv["split_seed"], cv["trials"], cv["better"]) == (3, 0, 24, "a")
    assert cv["log_likelihood_difference"] == pytest.approx(math.fsum(better) - math.fsum(worse))
    assert cv["monte_carlo_se_of_difference"] == pytest.approx(math.sqrt(2 * 0.04 * 24))
    assert cv["statistic"] > 10 and cv["decided_by_monte_carlo_error"] is False
    assert body["links"]["a_cross_validation"] == f"/v1/cross-validations/{cv_a['id']}"
    swapped = _compare(service, lab_key, [b, a]).json()["cross_validated"]
    assert swapped["better"] == "b" and swapped["statistic"] == pytest.approx(-cv["statistic"])


def test_a_failed_fold_fails_the_cross_validation_naming_it(service, settings, lab_key, fit):
    cv = _cross_validate(service, lab_key, fit, folds=2).json()
    folds = _folds(settings, cv["id"])

    def broken(*_):
        raise RuntimeError("simulated failure")

    assert run_here(settings, folds[1][1], broken) == "failed"
    got = service.get(cv["links"]["self"], headers={"X-API-Key": lab_key}).json()
    assert got["status"] == "failed"
    assert got["error"]["detail"] == "fold 1 failed: simulated failure"
    assert [status for *_, status in _folds(settings, cv["id"])] == ["cancelled", "failed"]


def test_cancel_reaches_the_folds(service, settings, lab_key, fit):
    cv = _cross_validate(service, lab_key, fit, folds=3).json()
    r = service.post(cv["links"]["cancel"], headers={"X-API-Key": lab_key})
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled"
    assert {status for *_, status in _folds(settings, cv["id"])} == {"cancelled"}


def test_the_same_idempotency_key_gives_the_same_cross_validation(service, settings, lab_key, fit):
    headers = {"X-API-Key": lab_key, "Idempotency-Key": "cv-1"}
    first = service.post(f"/v1/fits/{fit}/cross-validation", json={"folds": 2}, headers=headers)
    again = service.post(f"/v1/fits/{fit}/cross-validation", json={"folds": 2}, headers=headers)
    assert first.status_code == again.status_code == 202
    assert first.json()["id"] == again.json()["id"]
    assert len(_folds(settings, first.json()["id"])) == 2


def test_an_unfinished_fit_answers_409(service, lab_key, dataset):
    fit_id = _fit(service, lab_key, dataset)
    body = assert_problem(_cross_validate(service, lab_key, fit_id), 409, "fit-not-succeeded")
    assert body["fit_status"] == "queued"


def test_another_labs_fit_and_cross_validation_answer_404(service, lab_key, other_key, fit):
    assert_problem(_cross_validate(service, other_key, fit), 404, "not-found")
    assert_problem(_cross_validate(service, lab_key, "f" * 32), 404, "not-found")
    cv = _cross_validate(service, lab_key, fit, folds=2).json()
    for method, path in (("GET", cv["links"]["self"]), ("POST", cv["links"]["cancel"])):
        assert_problem(service.request(method, path, headers={"X-API-Key": other_key}), 404, "not-found")


@pytest.mark.parametrize("folds", [1, MAX_FOLDS + 1, "many", None])
def test_the_fold_count_is_bounded(service, lab_key, fit, folds):
    body = assert_problem(_cross_validate(service, lab_key, fit, folds=folds), 422)
    assert "folds" in str(body)


def test_no_more_folds_than_trials(service, settings, lab_key, dataset):
    fit_id = _fit(service, lab_key, dataset)
    _finish(settings, fit_id, _result({}, _per_trial(1, n=6)))
    body = assert_problem(_cross_validate(service, lab_key, fit_id, folds=7), 422, "invalid-cross-validation")
    assert body["field"] == "folds" and "6 trials" in body["detail"]
    assert _cross_validate(service, lab_key, fit_id, folds=6).status_code == 202


def test_the_routes_are_documented(service):
    paths = service.get("/openapi.json").json()["paths"]
    assert "post" in paths["/v1/fits/{fit_id}/cross-validation"]
    for path in ("/v1/cross-validations", "/v1/cross-validations/{cross_validation_id}"):
        assert "get" in paths[path]
    assert "post" in paths["/v1/cross-validations/{cross_validation_id}/cancel"]
