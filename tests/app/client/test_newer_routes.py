"""The client's side of routes the server does not have yet (docs/client.md), against stubs of
their contract: GET /v1/fits/{id}/beliefs?format=csv|parquet (202 with a Location to poll while
the table is computed, then 200 with CSV or Parquet) and POST /v1/comparisons (201 with the
comparison). A server without them answers 404, and the client says it predates the route."""

from __future__ import annotations

import io
import json

import httpx
import pytest

from app.client import ClientError, Comparison, Fit, ProblemError
from tests.app.client.stubs import Stub, ok, problem

pd = pytest.importorskip("pandas")

COLUMNS = ["trial", "step", "believed_px", "believed_py", "believed_heading", "var_px", "residual_action_v"]
ROWS = [[1, 0, -1.5, 0.2, 0.0, 0.01, 0.02], [1, 1, -1.4, 0.19, 0.01, 0.012, -0.01], [2, 0, -2.0, -0.3, 0.0, 0.01, 0.0]]


def _csv() -> bytes:
    return ("\n".join([",".join(COLUMNS)] + [",".join(repr(v) for v in row) for row in ROWS]) + "\n").encode()


def _parquet() -> bytes:
    pa = pytest.importorskip("pyarrow")
    import pyarrow.parquet as pq

    table = pa.table({name: [row[i] for row in ROWS] for i, name in enumerate(COLUMNS)})
    out = io.BytesIO()
    pq.write_table(table, out)
    return out.getvalue()


def computing(location: str, retry_after: str | None = None) -> httpx.Response:
    headers = {"location": location, **({"retry-after": retry_after} if retry_after else {})}
    return httpx.Response(202, json={"status": "running"}, headers=headers)


def test_beliefs_polls_the_202_until_the_csv_is_there():
    url = "/v1/fits/f1/beliefs?format=csv"
    stub = Stub(
        {
            ("GET", "/v1/fits/f1/beliefs"): [
                computing(url, retry_after="2"),
                computing(url),
                computing(url),
                httpx.Response(200, content=_csv(), headers={"content-type": "text/csv; charset=utf-8"}),
            ]
        }
    )
    with stub.client(poll_interval=0.5) as client:
        table = client.beliefs(Fit(id="f1"), format="csv")
    assert isinstance(table, pd.DataFrame) and list(table.columns) == COLUMNS
    assert table["trial"].tolist() == [1, 1, 2] and table["believed_px"].tolist() == [-1.5, -1.4, -2.0]
    assert stub.paths() == [url] * 4
    assert stub.sleeps == [2.0, 0.75, 1.125]  # Retry-After first, then the backoff
    assert stub.requests[0].headers["accept"] == "text/csv"


def test_beliefs_follows_a_location_elsewhere_and_a_redirect_to_parquet():
    stub = Stub(
        {
            ("GET", "/v1/fits/f1/beliefs"): computing("/v1/jobs/b7"),
            ("GET", "/v1/jobs/b7"): [
                ok({"id": "b7", "status": "queued"}),
                ok({"id": "b7", "status": "running"}),
                httpx.Response(303, headers={"location": "/v1/artifacts/b7.parquet"}),
            ],
            ("GET", "/v1/artifacts/b7.parquet"): httpx.Response(
                200, content=_parquet(), headers={"content-type": "application/vnd.apache.parquet"}
            ),
        }
    )
    with stub.client() as client:
        table = client.beliefs("f1")  # parquet by default (pyarrow is installed)
    assert stub.requests[0].url.params["format"] == "parquet"
    assert stub.paths() == [
        "/v1/fits/f1/beliefs?format=parquet",
        "/v1/jobs/b7",
        "/v1/jobs/b7",
        "/v1/jobs/b7",
        "/v1/artifacts/b7.parquet",
    ]
    assert list(table.columns) == COLUMNS and table.shape == (3, len(COLUMNS))
    assert table["residual_action_v"].tolist() == [0.02, -0.01, 0.0]


def test_beliefs_that_fail_time_out_or_point_elsewhere_are_errors():
    failed = ok({"status": "failed", "error": {"title": "ValueError", "detail": "no trials"}})
    stub = Stub(
        {
            ("GET", "/v1/fits/f1/beliefs"): computing("/v1/jobs/b1"),
            ("GET", "/v1/jobs/b1"): failed,
            ("GET", "/v1/fits/f2/beliefs"): computing("/v1/fits/f2/beliefs?format=csv", retry_after="10"),
            ("GET", "/v1/fits/f3/beliefs"): computing("https://elsewhere.example/steal"),
            ("GET", "/v1/fits/f5/beliefs"): httpx.Response(303, headers={"location": "http://irc.test:81/x"}),
            ("GET", "/v1/fits/f4/beliefs"): problem(409, "Fit not succeeded", "the fit is running"),
        }
    )
    with stub.client() as client:
        with pytest.raises(ClientError, match="the beliefs of fit f1 failed: ValueError: no trials"):
            client.beliefs("f1", format="csv")
        with pytest.raises(ClientError, match="not ready after 5 s"):
            client.beliefs("f2", format="csv", timeout=5)
        for fit_id in ("f3", "f5"):  # a Location or a redirect elsewhere: the key is not sent there
            with pytest.raises(ClientError, match="another origin"):
                client.beliefs(fit_id, format="csv")
        with pytest.raises(ProblemError, match="Fit not succeeded: the fit is running"):
            client.beliefs("f4", format="csv")
        with pytest.raises(ClientError, match="format must be"):
            client.beliefs("f1", format="xlsx")
    assert all((r.url.host, r.url.port) == ("irc.test", None) for r in stub.requests)


def test_a_server_without_the_route_says_it_predates_it():
    with Stub({}).client() as client:
        with pytest.raises(ProblemError) as caught:
            client.beliefs("f1", format="csv")
        assert caught.value.status == 404 and "predates GET /v1/fits/{id}/beliefs" in str(caught.value)
        with pytest.raises(ProblemError, match="predates POST /v1/comparisons"):
            client.compare(["a", "b"])
    # A fit that does not exist is a 404 of another kind, passed on as the server said it.
    stub = Stub({("GET", "/v1/fits/nope/beliefs"): problem(404, "Not found", "no fit with that id")})
    with stub.client() as client, pytest.raises(ProblemError) as caught:
        client.beliefs("nope", format="csv")
    assert str(caught.value) == "Not found: no fit with that id"


COMPARISON = {
    "id": "c1",
    "fits": ["a", "b"],
    "log_likelihood_difference": 12.5,
    "monte_carlo_se": 1.1,
    "aic_difference": -23.0,
    "bic_difference": -19.0,
    "nested": True,
    "smaller": "b",
    "better": "a",
    "test": {
        "test": "likelihood-ratio",
        "statistic": 25.0,
        "df": 1,
        "p_value": 5.7e-7,
        "decided_by_monte_carlo_error": False,
    },
    "links": {"self": "/v1/comparisons/c1"},
    "level": 0.05,
}


def test_compare_posts_the_fits_and_types_the_comparison():
    stub = Stub({("POST", "/v1/comparisons"): ok(COMPARISON, 201, location="/v1/comparisons/c1")})
    with stub.client() as client:
        comparison = client.compare([Fit(id="a"), "b"], level=0.05)
    assert json.loads(stub.requests[0].content) == {"fits": ["a", "b"], "level": 0.05}
    assert isinstance(comparison, Comparison) and comparison.better == "a" and comparison.nested
    assert comparison.test["test"] == "likelihood-ratio" and comparison.decided_by_monte_carlo_error is False
    assert comparison.log_likelihood_difference == 12.5 and comparison.extra == {"level": 0.05}


def test_compare_polls_a_comparison_that_is_computed_later():
    stub = Stub(
        {
            ("POST", "/v1/comparisons"): computing("/v1/comparisons/c1"),
            ("GET", "/v1/comparisons/c1"): [ok({"id": "c1", "status": "running"}), ok(COMPARISON)],
        }
    )
    with stub.client() as client:
        comparison = client.compare(["a", "b"])
    assert comparison.id == "c1" and stub.paths("GET") == ["/v1/comparisons/c1", "/v1/comparisons/c1"]
    refused = problem(
        422, "Not comparable", "the fits have different trials: compare fits of the same dataset", field="fits"
    )
    with Stub({("POST", "/v1/comparisons"): refused}).client() as client, pytest.raises(ProblemError) as caught:
        client.compare(["a", "c"])
    assert caught.value.field == "fits"
