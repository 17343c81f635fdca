"""POST /v1/comparisons (app/services/comparisons.py): two succeeded fits of one dataset of the lab,
compared on their stored results (the likelihood-ratio test when nested, Vuong's otherwise); other
labs' ids answer 404, unfinished fits 409, fits of other data 422 naming the field."""

from __future__ import annotations

import math
import random
import statistics

import httpx
import pytest

from tests.helpers.api import assert_problem, upload

SHA_DEFAULT = "2" * 64  # the ensemble each result says it ran with
SHA_SINGLE = "1" * 64
N_OBS = 24 * 40  # the masked time steps of the trials (BIC's n)


THETA = {
    "gain_v": 1.62,
    "gain_w": 1.55,
    "proc_noise_v": 0.2,
    "proc_noise_w": 0.2,
    "obs_noise_v": 0.31,
    "obs_noise_w": 0.3,
    "goal_radius": 0.48,
    "action_cost_v": 0.1,
    "action_cost_w": 0.1,
}


def _result(
    fixed: dict[str, float], per_trial: list[float], se: float = 0.25, sha: str = SHA_DEFAULT, version: int = 2
) -> dict:
    """A result shaped like the worker's (FitResult.to_json with the worker's context): every θ
    component not fixed is free."""
    theta = {**THETA, **fixed}
    free = [name for name in THETA if name not in fixed]
    k = len(free) + 2  # the free components and the two motor-noise channels
    total = math.fsum(per_trial)
    return {
        "estimates": theta,
        "intervals_90": {name: [theta[name] * 0.9, theta[name] * 1.1] for name in free},
        "std_errors": {name: 0.05 for name in free},
        "sigma_a": 0.05,
        "motor_noise": {"action_v": 0.05, "action_w": 0.05},
        "log_likelihood": total,
        "log_likelihood_se": se,
        "aic": 2 * k - 2 * total,
        "bic": k * math.log(N_OBS) - 2 * total,
        "n_parameters": k,
        "iterations": 12,
        "converged": True,
        "free": free,
        "fixed": fixed,
        "warnings": [],
        "trace": [],
        "per_trial_log_likelihood": per_trial,
        "n_trials": len(per_trial),
        "units": {"gain_v": "m/s", "goal_radius": "m"},
        "ensemble": {"name": "firefly", "version": version, "sha256": sha},
    }


def _per_trial(seed: int, n: int = 24) -> list[float]:
    rng = random.Random(seed)
    return [-40.0 + rng.gauss(0.0, 3.0) for _ in range(n)]


def _fit(service, key: str, dataset: str, **options) -> str:
    r = service.post("/v1/fits", json={"dataset": dataset, "options": options}, headers={"X-API-Key": key})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _finish(settings, fit_id: str, result: dict) -> None:
    """Mark a fit succeeded with the result given, as the worker would."""
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        job = session.get(Job, fit_id)
        job.status = "succeeded"
        job.result = {**result, "dataset": job.dataset_id, "subject": job.options.get("subject")}
        session.commit()


def _compare(service, key: str, fits: list[str], **extra):
    return service.post("/v1/comparisons", json={"fits": fits, **extra}, headers={"X-API-Key": key})


@pytest.fixture
def dataset(service, lab_key, simulated_csv) -> str:
    r = upload(service, lab_key, simulated_csv)
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture
def nested(service, settings, lab_key, dataset) -> tuple[str, str, float]:
    """(a: every component free; b: obs_noise_v fixed; ℓ_a − ℓ_b): nested."""
    a = _fit(service, lab_key, dataset)
    b = _fit(service, lab_key, dataset, fixed={"obs_noise_v": 0.2})
    small = _per_trial(1)
    gains = [0.4 + 0.2 * math.sin(i) for i in range(len(small))]  # the bigger model explains every trial better
    big = [v + g for v, g in zip(small, gains)]
    _finish(settings, a, _result({}, big))
    _finish(settings, b, _result({"obs_noise_v": 0.2}, small))
    return a, b, math.fsum(big) - math.fsum(small)


def test_nested_fits_get_the_likelihood_ratio_test(service, lab_key, nested, dataset):
    a, b, gain = nested
    r = _compare(service, lab_key, [b, a])  # the smaller first: it is `a` in the answer
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["fits"] == [b, a] and body["dataset"] == dataset and body["level"] == 0.05
    assert body["links"] == {"a": f"/v1/fits/{b}", "b": f"/v1/fits/{a}", "dataset": f"/v1/datasets/{dataset}"}
    assert body["nested"] is True and body["smaller"] == "a"
    test = body["test"]
    assert test["test"] == "likelihood-ratio" and test["df"] == 1  # obs_noise_v, fixed in one, free in the other
    assert test["statistic"] == pytest.approx(2 * gain)
    assert test["p_value"] == pytest.approx(math.erfc(math.sqrt(gain)))  # χ²₁: P(X > x) = erfc(√(x/2))
    assert test["monte_carlo_se"] == pytest.approx(2 * math.hypot(0.25, 0.25))
    low, high = test["p_value_range"]
    assert low < test["p_value"] < high
    # 2 × ~9.6 against χ²₁ at 5 %: the bigger fit is significantly better, whatever the Monte Carlo error.
    assert test["rejects_smaller"] is True and test["decided_by_monte_carlo_error"] is False
    assert body["better"] == "b"
    assert body["log_likelihood_difference"] == pytest.approx(-gain)
    assert body["aic_difference"] == pytest.approx(2 * gain - 2)  # one parameter fewer, ℓ lower by `gain`
    assert body["monte_carlo_se"] == pytest.approx(math.hypot(0.25, 0.25))

    # At a level below the p-value the smaller fit stands.
    strict = _compare(service, lab_key, [a, b], level=test["p_value"] / 10).json()
    assert strict["smaller"] == "b" and strict["test"]["rejects_smaller"] is False and strict["better"] == "b"
    assert strict["test"]["level"] == pytest.approx(test["p_value"] / 10)


def test_a_small_gain_within_the_monte_carlo_error_says_so(service, settings, lab_key, dataset):
    small = _per_trial(2)
    big = [v + 1.95 / len(small) for v in small]  # 2 Δℓ = 3.9, just above χ²₁'s 3.84 at 5 %
    a, b = _fit(service, lab_key, dataset), _fit(service, lab_key, dataset, fixed={"obs_noise_v": 0.2})
    _finish(settings, a, _result({}, big, se=0.5))
    _finish(settings, b, _result({"obs_noise_v": 0.2}, small, se=0.5))
    test = _compare(service, lab_key, [a, b]).json()["test"]
    assert test["test"] == "likelihood-ratio" and test["statistic"] == pytest.approx(3.9)
    assert test["rejects_smaller"] is True and test["decided_by_monte_carlo_error"] is True


def test_non_nested_fits_get_vuongs_test(service, settings, lab_key, dataset):
    """Other fixed sets (neither's free components contain the other's): Vuong's z with the Schwarz
    correction for a's one parameter more."""
    la = _per_trial(3)
    rng = random.Random(4)
    lb = [v - 0.8 + rng.gauss(0.0, 0.5) for v in la]  # a explains nearly every trial better
    a = _fit(service, lab_key, dataset, fixed={"action_cost_w": 0.0})
    b = _fit(service, lab_key, dataset, fixed={"obs_noise_v": 0.2, "goal_radius": 0.5})
    _finish(settings, a, _result({"action_cost_w": 0.0}, la))
    _finish(settings, b, _result({"obs_noise_v": 0.2, "goal_radius": 0.5}, lb))
    r = _compare(service, lab_key, [a, b])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["nested"] is False and body["smaller"] is None and body["fits"] == [a, b]
    test = body["test"]
    d = [x - y for x, y in zip(la, lb)]
    n = len(d)
    correction = 0.5 * (10 - 9) * math.log(n)  # a: 8 free components and 2 motor channels; b: 7 and 2
    z = (math.fsum(d) - correction) / (math.sqrt(n) * statistics.stdev(d))
    assert test["test"] == "vuong" and test["trials"] == n
    assert test["correction"] == pytest.approx(correction) and test["statistic"] == pytest.approx(z)
    assert test["p_value"] == pytest.approx(math.erfc(abs(z) / math.sqrt(2)))
    assert test["monte_carlo_se"] == pytest.approx(math.hypot(0.25, 0.25) / (math.sqrt(n) * statistics.stdev(d)))
    assert test["better"] == body["better"] == "a" and test["decided_by_monte_carlo_error"] is False
    # Swapped, the verdict follows the fit.
    swapped = _compare(service, lab_key, [b, a]).json()
    assert swapped["better"] == "b" and swapped["test"]["statistic"] == pytest.approx(-z)

    # Another ensemble makes even fits with the same fixed set non-nested.
    c = _fit(service, lab_key, dataset, fixed={"obs_noise_v": 0.2, "goal_radius": 0.5, "gain_w": 1.5})
    _finish(
        settings,
        c,
        _result({"obs_noise_v": 0.2, "goal_radius": 0.5, "gain_w": 1.5}, _per_trial(9), sha=SHA_SINGLE, version=1),
    )
    other_ensemble = _compare(service, lab_key, [b, c]).json()
    assert other_ensemble["nested"] is False and other_ensemble["test"]["test"] == "vuong"


def test_the_client_reads_the_comparison(service, lab_key, nested):
    from app.client import Client, Comparison

    a, b, _ = nested

    def forward(request: httpx.Request) -> httpx.Response:
        r = service.request(request.method, request.url.path, content=request.content, headers=request.headers)
        return httpx.Response(r.status_code, headers=r.headers, content=r.content)

    with Client("http://irc.test", lab_key, transport=httpx.MockTransport(forward)) as client:
        comparison = client.compare([a, b], level=0.01)
    assert isinstance(comparison, Comparison) and comparison.fits == [a, b] and comparison.nested
    assert comparison.better == "a" and comparison.test["df"] == 1 and comparison.test["level"] == 0.01
    assert comparison.decided_by_monte_carlo_error is False and comparison.extra["dataset"]


def test_another_labs_fit_answers_404_like_a_made_up_id(service, settings, lab_key, other_key, nested, simulated_csv):
    from app.core.ids import new_id

    a, b, _ = nested
    theirs = assert_problem(_compare(service, other_key, [a, b]), 404, "not-found")
    made_up = assert_problem(_compare(service, other_key, [new_id(), new_id()]), 404, "not-found")
    assert {k: v for k, v in theirs.items() if k != "instance"} == {k: v for k, v in made_up.items() if k != "instance"}
    assert theirs["detail"] == "no fit with that id"
    # Lab B's own fit with lab A's: still 404, and lab A cannot reach lab B's fit either.
    ds_b = upload(service, other_key, simulated_csv).json()["id"]
    mine_b = _fit(service, other_key, ds_b)
    assert_problem(_compare(service, other_key, [mine_b, a]), 404, "not-found")
    assert_problem(_compare(service, lab_key, [a, mine_b]), 404, "not-found")
    assert_problem(_compare(service, lab_key, [a, "not an id"]), 404, "not-found")
    assert _compare(service, lab_key, [a, b]).status_code == 200  # lab A's own comparison is untouched


def test_an_unfinished_fit_answers_409(service, settings, lab_key, nested, dataset):
    a, _, _ = nested
    queued = _fit(service, lab_key, dataset)
    body = assert_problem(_compare(service, lab_key, [a, queued]), 409, "fit-not-succeeded")
    assert body["fit"] == queued and body["fit_status"] == "queued" and queued in body["detail"]
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        session.get(Job, queued).status = "failed"
        session.commit()
    assert assert_problem(_compare(service, lab_key, [queued, a]), 409)["fit_status"] == "failed"


def test_fits_of_other_data_answer_422_naming_the_field(service, settings, lab_key, nested, two_subjects, dataset):
    a, _, _ = nested
    other = _fit(service, lab_key, two_subjects["id"])
    _finish(settings, other, _result({"obs_noise_v": 0.2}, _per_trial(5)))
    body = assert_problem(_compare(service, lab_key, [a, other]), 422, "not-comparable")
    assert body["field"] == "fits" and "same dataset" in body["detail"] and two_subjects["id"] in body["detail"]

    # Two subjects of one dataset: the same dataset, not the same trials.
    group = service.post(
        "/v1/fits", json={"dataset": two_subjects["id"], "per_subject": True}, headers={"X-API-Key": lab_key}
    ).json()
    m1, m2 = (f["id"] for f in group["fits"])
    for fit_id in (m1, m2):
        _finish(settings, fit_id, _result({}, _per_trial(6, n=12)))
    body = assert_problem(_compare(service, lab_key, [m1, m2]), 422, "not-comparable")
    assert body["field"] == "fits" and "subject" in body["detail"]

    # compare_fits' own refusal (NotComparable): other trials of the same dataset.
    short = _fit(service, lab_key, dataset)
    _finish(settings, short, _result({}, _per_trial(7, n=20)))
    body = assert_problem(_compare(service, lab_key, [a, short]), 422, "not-comparable")
    assert body["field"] == "fits" and "different trials" in body["detail"]

    # A result without per-trial log-likelihoods (an older worker's) names the fit it is.
    old = _fit(service, lab_key, dataset)
    result = _result({}, _per_trial(8))
    del result["per_trial_log_likelihood"]
    _finish(settings, old, result)
    body = assert_problem(_compare(service, lab_key, [a, old]), 422, "not-comparable")
    assert body["field"] == "fits.1" and "per_trial_log_likelihood" in body["detail"]


@pytest.mark.parametrize(
    "request_body, field",
    [
        ({"fits": ["SAME", "SAME"]}, "fits"),
        ({"fits": ["A"]}, "fits"),
        ({"fits": ["A", "B", "C"]}, "fits"),
        ({"fits": ["A", "B"], "level": 0}, "level"),
        ({"fits": ["A", "B"], "level": 1.5}, "level"),
        ({"fits": ["A", "B"], "extra": 1}, "extra"),
    ],
)
def test_not_two_different_fits_answers_422(service, lab_key, nested, request_body, field):
    a, b, _ = nested
    ids = {"SAME": a, "A": a, "B": b, "C": a[::-1]}
    json_body = {**request_body, "fits": [ids[x] for x in request_body["fits"]]}
    r = service.post("/v1/comparisons", json=json_body, headers={"X-API-Key": lab_key})
    body = assert_problem(r, 422, "invalid-request")
    assert [e["field"] for e in body["errors"]] == [field]
    if request_body["fits"] == ["SAME", "SAME"]:
        assert "two different fits" in body["detail"]


def test_the_route_is_documented(service):
    spec = service.get("/openapi.json").json()
    op = spec["paths"]["/v1/comparisons"]["post"]
    assert op["operationId"] == "create_comparison"
    assert {"200", "401", "404", "409", "422", "429"} <= set(op["responses"])
    schemas = spec["components"]["schemas"]
    assert schemas["ComparisonCreate"]["examples"][0]["level"] == 0.05
    assert set(schemas["ComparisonOut"]["required"]) >= {"fits", "dataset", "nested", "better", "test"}
