"""The client against a stub of the service (httpx.MockTransport): problems, retries, typed
results, waiting with its backoff and progress bar, reports."""

from __future__ import annotations

import io
import json
import pickle

import httpx
import pytest

from app.client import (
    Client,
    ClientError,
    Dataset,
    Fit,
    FitBar,
    FitFailed,
    FitResult,
    NotReady,
    ProblemError,
    ServerUnreachable,
    WaitTimeout,
)
from app.client.progress import bar_state
from tests.app.client.stubs import KEY, RESULT, Stub, fit_json, ok, problem
from tests.helpers.api import free_port

DATASET = {
    "id": "d1",
    "name": "mouse 7",
    "filename": "t.csv",
    "content_hash": "c" * 64,
    "n_trials": 24,
    "n_steps": 303,
    "dt": 0.1,
    "world": {"dt": 0.1},
    "summary": {"subjects": []},
    "created_at": "2026-01-02T03:04:05.123456Z",
    "links": {"self": "/v1/datasets/d1"},
    "new_key": 1,
}


# -- errors ------------------------------------------------------------------------------------------


def test_a_problem_becomes_a_problem_error_with_its_members():
    stub = Stub(
        {
            ("POST", "/v1/datasets"): problem(
                422,
                "Invalid data",
                "row 6, column action_v: 1.7 is outside [-1, 1]",
                row=6,
                column="action_v",
                field="file",
            )
        }
    )
    with stub.client() as client, pytest.raises(ProblemError) as caught:
        client.upload(b"trial,t\n1,0\n", filename="t.csv")
    e = caught.value
    assert (e.status, e.title, e.field) == (422, "Invalid data", "file")
    assert e.extra == {"row": 6, "column": "action_v", "field": "file"}
    assert e.type.endswith("/invalid-data") and e.problem["row"] == 6
    assert str(e) == "Invalid data: row 6, column action_v: 1.7 is outside [-1, 1]"
    assert isinstance(e, ClientError)
    again = pickle.loads(pickle.dumps(e))  # e.g. across a process pool
    assert (again.status, again.title, again.detail, again.extra) == (e.status, e.title, e.detail, e.extra)


def test_an_answer_that_is_not_a_problem_is_still_one():
    page = httpx.Response(
        502, text="<html><body>\n<h1>Bad gateway</h1>\n</body></html>", headers={"content-type": "text/html"}
    )
    with Stub({("GET", "/v1/fits/f1"): page}).client() as client, pytest.raises(ProblemError) as caught:
        client.get_fit("f1")
    assert caught.value.status == 502 and caught.value.title == "Bad Gateway"
    assert "\n" not in str(caught.value) and "Bad gateway" in str(caught.value)


def test_the_key_is_sent_and_a_wrong_one_is_401():
    def answer(request: httpx.Request) -> httpx.Response:
        if request.headers.get("x-api-key") != KEY:
            return problem(401, "Unauthorized", "the API key is not valid")
        return ok(fit_json())

    stub = Stub({("GET", "/v1/fits/f1"): answer})
    with stub.client() as client:
        assert client.get_fit("f1").status == "queued"
    with Client("http://irc.test", "irc_wrong", transport=httpx.MockTransport(stub)) as client:
        with pytest.raises(ProblemError) as caught:
            client.get_fit("f1")
    assert caught.value.status == 401 and str(caught.value) == "Unauthorized: the API key is not valid"


def test_no_server_is_one_line_saying_so():
    with Client(f"http://127.0.0.1:{free_port()}", "k", timeout=5) as client, pytest.raises(ServerUnreachable) as e:
        client.get_fit("f1")
    assert "is the server running" in str(e.value) and "\n" not in str(e.value)


def test_url_and_key_default_to_the_environment(monkeypatch):
    monkeypatch.setenv("IRC_URL", "http://lab.example:9000/")
    monkeypatch.setenv("IRC_API_KEY", "irc_env")
    client = Client()
    assert client.url == "http://lab.example:9000" and client.key == "irc_env"
    monkeypatch.delenv("IRC_URL")
    assert Client(key="k").url == "http://127.0.0.1:8000"


def test_gets_and_idempotent_posts_are_retried_after_429_and_503():
    busy = httpx.Response(
        429,
        json={"type": "x", "title": "Too many requests", "status": 429},
        headers={"retry-after": "2", "content-type": "application/problem+json"},
    )
    stub = Stub(
        {
            ("GET", "/v1/fits/f1"): [busy, busy, ok(fit_json())],
            ("POST", "/v1/datasets"): [
                httpx.Response(503, json={"title": "Service unavailable", "status": 503}),
                ok(DATASET, 201),
            ],
            ("POST", "/v1/fits/f1/cancel"): [busy, ok(fit_json(status="cancelled"))],
        }
    )
    with stub.client() as client:
        assert client.get_fit("f1").id == "f1"
        assert stub.sleeps == [2.0, 2.0]
        dataset = client.upload(b"x", filename="t.csv")
        keys = {r.headers["idempotency-key"] for r in stub.requests if r.method == "POST"}
        assert len(keys) == 1  # the retry is the same request: the server answers it once
        assert dataset.created and dataset.id == "d1"
        with pytest.raises(ProblemError) as caught:  # no Idempotency-Key: not retried
            client.cancel("f1")
    assert caught.value.status == 429 and caught.value.headers["retry-after"] == "2"


def test_ids_with_slashes_are_refused_before_sending():
    stub = Stub({})
    with stub.client() as client, pytest.raises(ClientError):
        client.get_fit("../datasets")
    assert stub.requests == []


# -- typed results -----------------------------------------------------------------------------------


def test_upload_sends_the_file_and_metadata_and_types_the_dataset(tmp_path):
    seen = {}

    def answer(request: httpx.Request) -> httpx.Response:
        seen["body"] = request.read()
        seen["type"] = request.headers["content-type"]
        return ok(DATASET, 200)  # the same content was uploaded before

    path = tmp_path / "trials.parquet"
    path.write_bytes(b"PAR1...")
    with Stub({("POST", "/v1/datasets"): answer}).client() as client:
        dataset = client.upload(path, {"name": "mouse 7", "length_unit": "cm"})
    assert isinstance(dataset, Dataset) and not dataset.created
    assert dataset.n_trials == 24 and dataset.dt == 0.1 and dataset.created_at.year == 2026
    assert dataset.extra == {"new_key": 1} and dataset.raw["new_key"] == 1
    assert seen["type"].startswith("multipart/form-data")
    assert b'filename="trials.parquet"' in seen["body"] and b"application/vnd.apache.parquet" in seen["body"]
    assert b'{"name": "mouse 7", "length_unit": "cm"}' in seen["body"]
    with Stub({}).client() as client, pytest.raises(ClientError, match="No such file"):
        client.upload(tmp_path / "missing.csv")


def test_fit_sends_the_options_and_types_the_answer():
    stub = Stub({("POST", "/v1/fits"): ok(fit_json(particles=8), 202, location="/v1/fits/f1")})
    with stub.client() as client:
        fit = client.fit(Dataset(id="d1"), particles=8, fixed={"action_cost_w": 0.05}, seed=2)
    body = json.loads(stub.requests[0].content)
    assert body == {
        "dataset": "d1",
        "ensemble": "firefly@default",
        "options": {"particles": 8, "fixed": {"action_cost_w": 0.05}, "seed": 2},
    }
    assert isinstance(fit, Fit) and fit.status == "queued" and fit.options["particles"] == 8
    assert "idempotency-key" in stub.requests[0].headers


def test_fit_result_types_known_keys_and_keeps_the_rest():
    result = FitResult.from_json(RESULT)
    assert result.estimates["gain_v"] == 1.61 and result.intervals_90["gain_v"] == (1.4, 1.8)
    assert result.intervals_90["goal_radius"] == (0.41, None)
    assert result.log_likelihood_se == 0.8 and result.warnings == ["a warning"]
    assert result.between_network_share == {"gain_v": 0.25, "goal_radius": 0.6}
    assert result.extra == {"a_key_from_a_newer_server": {"x": 1}}
    assert result.raw == RESULT and result.figures == {"estimates": "/v1/fits/f1/report/estimates.png"}
    assert FitResult.from_json({}).warnings == [] and FitResult.from_json({}).estimates is None


def test_the_result_table_has_estimates_intervals_and_the_between_network_share():
    lines = FitResult.from_json(RESULT).table().splitlines()
    assert lines[0].split() == ["parameter", "estimate", "90", "%", "interval", "unit", "between", "networks"]
    assert lines[1].split() == ["gain_v", "1.61", "[1.4,", "1.8]", "m/s", "25%"]
    assert lines[2].split() == ["goal_radius", "0.52", "[0.41,", "—]", "m", "60%"]
    assert lines[3].split() == ["action_cost_w", "0.05", "(fixed)", "1/step"]
    assert lines[4] == "motor noise σ_a 0.05 (action_v 0.051, action_w 0.049)"
    assert lines[5] == ("log-likelihood 512.25 ± 0.8 (Monte Carlo), AIC -1000.5, BIC -980.2, 24 trials, converged")
    assert lines[6] == "warning: a warning"
    plain = {k: v for k, v in RESULT.items() if k != "between_network"}
    assert "between networks" not in FitResult.from_json(plain).table()
    boot = {**plain, "bootstrap": {"replicates": 20, "intervals": {"gain_v": [1.45, 1.77]}}}
    lines = FitResult.from_json(boot).table().splitlines()
    assert lines[0].split()[-3:] == ["bootstrap", "90", "%"]
    assert lines[1].split() == ["gain_v", "1.61", "[1.4,", "1.8]", "m/s", "[1.45,", "1.77]"]
    assert lines[3].split() == ["action_cost_w", "0.05", "(fixed)", "1/step"]


def test_result_of_a_fit_that_is_not_done():
    stub = Stub(
        {
            ("GET", "/v1/fits/q"): ok(
                fit_json(
                    "q", "running", {"stage": "em", "phase": "em", "iteration": 3, "max_iterations": 10, "start": None}
                )
            ),
            ("GET", "/v1/fits/x"): ok(fit_json("x", "failed", error={"title": "ValueError", "detail": "boom"})),
            ("GET", "/v1/fits/ok"): ok(fit_json("ok", "succeeded", result=RESULT)),
        }
    )
    with stub.client() as client:
        with pytest.raises(NotReady, match="fit q is running \\(em iteration 3/10\\)"):
            client.result("q")
        with pytest.raises(FitFailed, match="fit x failed: ValueError: boom"):
            client.result("x")
        assert client.result("ok").estimates["gain_v"] == 1.61


# -- waiting -----------------------------------------------------------------------------------------


def _progression():
    em = {
        "stage": "em",
        "max_iterations": 10,
        "scoring_iterations": 20,
        "refine_iterations": 3,
        "starts": 3,
        "log_likelihood": -120.5,
    }
    return [
        ok(fit_json()),
        ok(fit_json()),
        ok(fit_json(status="running", progress={"stage": "starting", "n_trials": 24})),
        ok(fit_json(status="running", progress={**em, "phase": "em", "iteration": 2, "start": 0})),
        ok(fit_json(status="running", progress={**em, "phase": "em", "iteration": 4, "start": None})),
        ok(fit_json(status="running", progress={**em, "phase": "scoring", "iteration": 12, "start": None})),
        ok(
            fit_json(
                status="running",
                progress={**em, "stage": "report", "section": "ppc", "phase": "refine", "iteration": 14, "start": None},
            )
        ),
        ok(fit_json(status="succeeded", result=RESULT, progress={"stage": "report", "section": "identifiability"})),
    ]


def test_wait_polls_with_backoff_until_it_succeeds_and_shows_progress():
    stub = Stub({("GET", "/v1/fits/f1"): _progression()})
    out = io.StringIO()
    with stub.client(poll_interval=0.5, max_poll_interval=1.2) as client:
        fit = client.wait("f1", progress=FitBar(out))
    assert fit.succeeded and fit.result.estimates["gain_v"] == 1.61
    assert len(stub.requests) == 8
    # 0.5 → × 1.5 up to the cap; back to the start when the status changes (queued → running).
    assert stub.sleeps == [0.5, 0.75, 0.5, 0.75, 1.125, 1.2, 1.2]
    assert out.getvalue().splitlines() == [
        "fit f1: queued",
        "fit f1: starting on 24 trials",
        "fit f1: start 1/3 iteration 2, log-likelihood -120.5",
        "fit f1: em iteration 4/10, log-likelihood -120.5",
        "fit f1: scoring iteration 12, log-likelihood -120.5",
        "fit f1: report: ppc",
        "fit f1: succeeded",
    ]


def test_wait_draws_a_tqdm_bar_from_the_progress():
    stub = Stub({("GET", "/v1/fits/f1"): _progression()})
    out = io.StringIO()
    with stub.client() as client:
        client.wait("f1", progress=FitBar(out, use_tqdm=True))
    text = out.getvalue()
    assert "em:  12%" in text and "4/33" in text  # 10 EM + 20 scoring + 3 refinement iterations at most
    assert "scoring:  36%" in text and "12/33" in text and "log-likelihood -120.5" in text
    assert "report: ppc" in text and "succeeded: 100%" in text


def test_the_bar_follows_each_stage():
    em = {"stage": "em", "max_iterations": 10, "scoring_iterations": 20, "refine_iterations": 3}
    adam = {"optimizer": "adam", "max_iterations": 40, "refine_iterations": 0}
    assert (
        bar_state(
            Fit.from_json(fit_json(status="running", progress={**em, "phase": "em", "iteration": 3, "start": None}))
        ).n
        == 3
    )
    state = bar_state(
        Fit.from_json(
            fit_json(
                status="running",
                **adam,
                progress={**em, "max_iterations": 40, "refine_iterations": 0, "phase": "em", "iteration": 3},
            )
        )
    )
    assert (state.total, state.label) == (40, "em")  # adam: no scoring steps, and no refinement here
    boot = bar_state(
        Fit.from_json(fit_json(status="running", progress={"stage": "bootstrap", "replicate": 2, "of": 20}))
    )
    assert (boot.kind, boot.n, boot.total) == ("bootstrap", 2, 20)


def test_wait_raises_with_the_jobs_error_when_the_fit_fails_or_is_cancelled():
    failed = fit_json(status="failed", error={"title": "Worker lost", "detail": "the worker stopped 3 times"})
    stub = Stub(
        {
            ("GET", "/v1/fits/f1"): [ok(fit_json(status="running")), ok(failed)],
            ("GET", "/v1/fits/f2"): ok(fit_json("f2", status="cancelled")),
        }
    )
    with stub.client() as client:
        with pytest.raises(FitFailed) as caught:
            client.wait("f1")
        assert str(caught.value) == "fit f1 failed: Worker lost: the worker stopped 3 times"
        assert caught.value.fit.status == "failed" and caught.value.error["title"] == "Worker lost"
        with pytest.raises(FitFailed, match="fit f2 was cancelled"):
            client.wait(Fit(id="f2"))


def test_wait_honours_its_timeout():
    import time

    stub = Stub({("GET", "/v1/fits/f1"): ok(fit_json(status="running", progress={"stage": "starting"}))})
    with stub.client(poll_interval=0.01, max_poll_interval=0.02, sleep=time.sleep) as client:
        t0 = time.monotonic()
        with pytest.raises(WaitTimeout) as caught:
            client.wait("f1", timeout=0.2)
    assert time.monotonic() - t0 < 5 and caught.value.fit.status == "running"
    assert isinstance(caught.value, TimeoutError) and "still running after 0.2 s" in str(caught.value)


def test_wait_rides_out_a_server_restart_but_not_a_dead_server():
    answers = iter(
        [httpx.ConnectError("refused"), httpx.ConnectError("refused"), ok(fit_json(status="succeeded", result=RESULT))]
    )

    def flaky(request: httpx.Request) -> httpx.Response:
        answer = next(answers)
        if isinstance(answer, Exception):
            raise answer
        return answer

    with Stub({("GET", "/v1/fits/f1"): flaky}).client() as client:
        assert client.wait("f1").succeeded

    def dead(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused")

    stub = Stub({("GET", "/v1/fits/f1"): dead})
    with stub.client() as client, pytest.raises(ServerUnreachable):
        client.wait("f1", tolerate_unreachable=2)
    assert len(stub.requests) == 3


# -- reports -----------------------------------------------------------------------------------------


def test_report_and_figures_are_written_where_asked(tmp_path):
    png = b"\x89PNG\r\n\x1a\n" + b"x" * 100
    stub = Stub(
        {
            ("GET", "/v1/fits/f1/report"): httpx.Response(
                200, content=b"<!doctype html><p>report", headers={"content-type": "text/html"}
            ),
            ("GET", "/v1/fits/f1"): ok(fit_json(status="succeeded", result=RESULT)),
            ("GET", "/v1/fits/f1/report/estimates.png"): httpx.Response(200, content=png),
            ("GET", "/v1/fits/f2/report"): problem(409, "Report not ready", "the fit is running"),
        }
    )
    with stub.client() as client:
        page = client.report("f1", tmp_path / "out" / "fit.html", figures=True)
        assert page.read_bytes() == b"<!doctype html><p>report"
        assert (tmp_path / "out" / "fit_figures" / "estimates.png").read_bytes() == png
        with pytest.raises(ProblemError, match="Report not ready: the fit is running"):
            client.report("f2", tmp_path / "f2.html")
    assert not (tmp_path / "f2.html").exists()
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["fit.html", "fit_figures"]  # no temp files


def test_side_by_side_reads_the_comparison_table():
    table = {
        "group": None,
        "parameters": ["gain_v"],
        "units": {"gain_v": "m/s"},
        "rows": [{"fit": "a", "estimates": {"gain_v": 1.5}}, {"fit": "b", "estimates": {"gain_v": 1.7}}],
        "by_parameter": {"gain_v": [{"fit": "a", "estimate": 1.5}, {"fit": "b", "estimate": 1.7}]},
    }
    stub = Stub({("GET", "/v1/fits/compare"): ok(table)})
    with stub.client() as client:
        side = client.side_by_side([Fit(id="a"), "b"])
    assert stub.requests[0].url.params["ids"] == "a,b"
    assert [r["fit"] for r in side.rows] == ["a", "b"] and side.units == {"gain_v": "m/s"}


def test_progress_shows_each_phases_step_of_its_own_cap():
    """The worker's progress since the phases had their own counters: "phase: step j of m"."""
    em = {
        "stage": "em",
        "phase": "em",
        "step": 3,
        "steps": 10,
        "iteration": 3,
        "max_iterations": 10,
        "start": None,
        "starts": 3,
        "log_likelihood": -120.5,
    }
    scoring = {**em, "phase": "scoring", "step": 2, "steps": 20, "iteration": 22}
    start = {**em, "step": 1, "steps": 2, "start": 1, "iteration": 1}
    report = {**scoring, "stage": "report", "phase": "report", "step": 4, "steps": 7, "section": "surface"}
    described = [
        Fit.from_json(fit_json(status="running", progress=p)).describe_progress() for p in (em, scoring, start, report)
    ]
    assert described == [
        "em: step 3 of 10, log-likelihood -120.5",
        "scoring: step 2 of 20, log-likelihood -120.5",
        "em (start 2/3): step 1 of 2, log-likelihood -120.5",
        "report: surface (step 4 of 7)",
    ]
    states = [bar_state(Fit.from_json(fit_json(status="running", progress=p))) for p in (em, scoring, start, report)]
    assert [(s.label, s.n, s.total) for s in states] == [
        ("em", 3, 10),
        ("scoring", 2, 20),
        ("em (start 2/3)", 1, 2),
        ("report: surface", 4, 7),
    ]
    assert all(s.n <= s.total for s in states)


def test_wait_waits_for_the_report_built_after_the_fit():
    pending = fit_json(status="succeeded", result=RESULT, progress={"stage": "report", "section": "ppc"})
    ready = fit_json(status="succeeded", result=RESULT)
    stub = Stub(
        {
            ("GET", "/v1/fits/f1"): [ok({**pending, "report": "pending"}), ok({**ready, "report": "ready"})],
            ("GET", "/v1/fits/f2"): ok({**pending, "report": "pending"}),
        }
    )
    with stub.client() as client:
        done = client.wait("f1")
        assert done.report == "ready" and len(stub.requests) == 2
        assert client.wait("f2", report=False).report == "pending"  # the result alone
