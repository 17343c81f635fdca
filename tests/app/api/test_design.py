"""GET /v1/fits/{id}/design and /design.png (app/services/design.py, worker/design.py): the first
request for a grid starts one job per fit and grid and answers 202 with the URL to poll; the job's
design and figure are cached under the fit's folder and served as JSON and PNG; a failed job is a
problem until a request retries it; unknown fits 404, unfinished ones or ones without intervals
409, bad grids 422 naming the field. The client (Client.design, `irc design`) follows it. The jobs
run in-process (tests/helpers/jobs.py), on a tiny grid (2 × 2 types, 4 simulated trials each, 16
particles): the service's machinery, not the science (tests/models/inference/test_design.py)."""

from __future__ import annotations

import httpx
import pytest
from sqlalchemy import select

import app.client.commands as commands
from app.cli import main
from app.client import Client
from app.client.errors import ProblemError
from app.services.design import RETRY_AFTER_S
from tests.helpers.api import assert_problem, upload
from tests.helpers.jobs import run_here

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
PARTICLES = 16
GRID = "distances=1.5,3.5&bearings=-30,30&per_candidate=4"
URL = "http://irc.test"
PNG = b"\x89PNG\r\n\x1a\n"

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


@pytest.fixture
def settings(settings):
    return settings.model_copy(update={"design_particles": PARTICLES})


@pytest.fixture
def dataset(service, lab_key, simulated_csv) -> dict:
    r = upload(service, lab_key, simulated_csv)
    assert r.status_code == 201, r.text
    return r.json()


def _fit(service, key: str, dataset: str) -> str:
    r = service.post("/v1/fits", json={"dataset": dataset, "options": {"seed": 3}}, headers={"X-API-Key": key})
    assert r.status_code == 202, r.text
    return r.json()["id"]


def _finish(settings, fit_id: str, estimates: dict | None = None, intervals: bool = True) -> None:
    """Mark the fit succeeded with a result shaped like the worker's: θ̂, its motor noise, 90 %
    intervals and a between-network part that dominates goal_radius's uncertainty."""
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        job = session.get(Job, fit_id)
        job.status = "succeeded"
        job.result = {
            "estimates": estimates or THETA,
            "sigma_a": 0.055,
            "motor_noise": {"action_v": 0.05, "action_w": 0.06},
            "free": list(THETA),
            "fixed": {},
            "intervals_90": {k: [0.9 * v, 1.1 * v] for k, v in THETA.items()} if intervals else {},
            "between_network": {"errors": {"goal_radius": 20.0}},
            "dataset": job.dataset_id,
        }
        session.commit()


def _jobs(settings, fit_id: str) -> list:
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        rows = session.scalars(select(Job).where(Job.kind == "design").order_by(Job.created_at)).all()
        return [(j.id, j.status, j.options, j.progress, j.error) for j in rows if j.options["fit_id"] == fit_id]


def _run(settings, job_id: str) -> str:
    from worker.design import run_design

    return run_here(settings, job_id, run_design)


def _forward(service):
    def forward(request: httpx.Request) -> httpx.Response:
        r = service.request(request.method, request.url.raw_path.decode("ascii"), headers=request.headers)
        headers = {k: v for k, v in r.headers.items() if k.lower() not in ("content-encoding", "content-length")}
        return httpx.Response(r.status_code, headers=headers, content=r.content)

    return httpx.MockTransport(forward)


@SQLITE
def test_a_design_is_computed_once_by_a_job_then_served_from_the_store(
    service, settings, lab_key, other_key, dataset, tmp_path, monkeypatch, capsys
):
    h = {"X-API-Key": lab_key}
    fit_id = _fit(service, lab_key, dataset["id"])
    base = f"/v1/fits/{fit_id}/design"
    body = assert_problem(service.get(f"{base}?{GRID}", headers=h), 409, "fit-not-succeeded")
    assert body["fit_status"] == "queued" and _jobs(settings, fit_id) == []
    _finish(settings, fit_id)

    first = service.get(f"{base}?{GRID}", headers=h)
    assert first.status_code == 202, first.text
    assert first.headers["location"] == f"{base}?{GRID}" and int(first.headers["retry-after"]) == RETRY_AFTER_S
    pending = first.json()
    assert pending == {"status": "queued", "progress": None, "fit": fit_id, "job": pending["job"]}
    # The figure, and the same grid written otherwise (unsorted, a value twice): the same job.
    figure = service.get(f"{base}.png?{GRID}", headers=h)
    assert figure.status_code == 202 and figure.json()["job"] == pending["job"]
    assert figure.headers["location"] == f"{base}.png?{GRID}"
    same = service.get(f"{base}?distances=3.5,1.5,3.5&bearings=30,-30.0&per_candidate=4", headers=h)
    assert same.status_code == 202 and same.json()["job"] == pending["job"]
    # The default grid is another design: another job, 5 × 5 over the task's targets (1–4 m, ±40°).
    default = service.get(base, headers=h)
    assert default.status_code == 202 and default.json()["job"] != pending["job"]
    jobs = _jobs(settings, fit_id)
    assert [(j[0], j[1]) for j in jobs] == [(pending["job"], "queued"), (default.json()["job"], "queued")]
    options = jobs[0][2]
    assert {k: v for k, v in options.items() if k != "digest"} == {
        "fit_id": fit_id,
        "distances": [1.5, 3.5],
        "bearings_deg": [-30.0, 30.0],
        "per_candidate": 4,
        "particles": PARTICLES,
    }
    assert jobs[1][2]["distances"] == [1.0, 1.75, 2.5, 3.25, 4.0]
    assert jobs[1][2]["bearings_deg"] == [-40.0, -20.0, 0.0, 20.0, 40.0] and jobs[1][2]["per_candidate"] == 16

    grid = {"distances": [1.5, 3.5], "bearings": [-30, 30], "per_candidate": 4}
    with Client(URL, lab_key, transport=_forward(service)) as client:
        assert client.design(fit_id, wait=False, **grid)["status"] == "queued"  # the first answer, as it is

    # `irc design`: its client's pause between polls is when the worker runs the job.
    pauses = []

    def pause(seconds: float) -> None:
        pauses.append(seconds)
        if len(pauses) == 1:
            assert _run(settings, pending["job"]) == "succeeded"

    monkeypatch.setattr(commands, "Client", lambda url, key: Client(url, key, transport=_forward(service), sleep=pause))
    capsys.readouterr()
    plot = tmp_path / "design.png"
    status = main(
        ["design", fit_id, "--distances", "1.5,3.5", "--bearings=-30,30", "--per-candidate", "4"]
        + ["--plot", str(plot), "--url", URL, "--key", lab_key]
    )
    out, err = capsys.readouterr()
    assert status == 0, err
    assert pauses == [RETRY_AFTER_S]  # one wait: the server's Retry-After; then the design, then its figure
    assert err.splitlines()[0] == f"design of fit {fit_id}: queued"
    assert err.splitlines()[-1] == f"wrote the design figure of fit {fit_id} to {plot}"
    assert plot.read_bytes()[: len(PNG)] == PNG
    lines = out.splitlines()
    assert lines[0].startswith(f"design of fit {fit_id} at θ̂: 4 candidate trial types (2 distances × 2 bearings")
    rows = {line.split()[0]: line for line in lines[4:]}
    assert set(rows) == set(THETA) and "unreachable" in rows["goal_radius"] and "100 %" in rows["goal_radius"]

    [(_, status, _, progress, _), _] = _jobs(settings, fit_id)
    assert status == "succeeded" and progress == {**progress, "phase": "design", "step": 5, "steps": 5}
    folder = settings.resolved_artifact_dir / "fits" / fit_id / "design"
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{options['digest']}.{ext}" for ext in ("json", "png"))

    with Client(URL, lab_key, transport=_forward(service)) as client:
        plan = client.design(fit_id, **grid)
    got = service.get(f"{base}?{GRID}", headers=h)
    assert got.status_code == 200 and got.json() == plan
    assert plan["fit"] == fit_id and plan["recorded_trials"] == dataset["n_trials"] and plan["per_candidate"] == 4
    assert plan["links"] == {"self": f"{base}?{GRID}", "plot": f"{base}.png?{GRID}", "fit": f"/v1/fits/{fit_id}"}
    assert [(c["distance"], c["bearing_deg"]) for c in plan["candidates"]] == [
        (1.5, -30.0),
        (1.5, 30.0),
        (3.5, -30.0),
        (3.5, 30.0),
    ]
    assert list(plan["per_parameter"]) == list(THETA)
    for name, per in plan["per_parameter"].items():
        ratios = {(c["distance"], c["bearing_deg"]): c["interval_ratio"][name] for c in plan["candidates"]}
        assert all(0 < r <= 1 + 1e-9 for r in ratios.values())
        assert (per["best"]["distance"], per["best"]["bearing_deg"]) == min(ratios, key=ratios.get)
    goal = plan["per_parameter"]["goal_radius"]
    assert goal["trials_to_halve_interval"] is None and goal["between_network_share"] > 0.99
    png = service.get(f"{base}.png?{GRID}", headers=h)
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content == plot.read_bytes()
    assert len(_jobs(settings, fit_id)) == 2  # cached: no request after the first made a job

    # Another lab's key, or a made-up id: 404 alike.
    assert_problem(service.get(f"{base}?{GRID}", headers={"X-API-Key": other_key}), 404, "not-found")
    assert_problem(service.get(f"/v1/fits/{'0' * 32}/design.png", headers=h), 404, "not-found")
    # A purge of the fit removes its designs and their jobs.
    assert service.delete(f"/v1/fits/{fit_id}?purge=true", headers=h).status_code == 204
    assert not folder.exists() and _jobs(settings, fit_id) == []


@SQLITE
@pytest.mark.parametrize(
    "query, field, says",
    [
        ("distances=1,,2", "distances", "without empty items"),
        ("distances=", "distances", "without empty items"),
        ("distances=1,far", "distances", "'far' is not a number"),
        ("bearings=nan", "bearings", "'nan' is not a finite number"),
        ("distances=1e309", "distances", "not a finite number"),
        ("distances=0.5,2", "distances", "0.5 m is outside the task's targets, 1 m to 4 m"),
        ("distances=4.01", "distances", "4.01 m is outside"),
        ("bearings=-40,45", "bearings", "45° is outside the task's targets, -40° to 40°"),
        ("distances=1,2,3,4&bearings=" + ",".join(str(b) for b in range(-32, 40, 4)), "bearings", "72 cells"),
        ("bearings=" + ",".join(str(b) for b in range(-39, 40, 3)), "bearings", "5 distances × 27 bearings"),
        ("distances=" + ",".join(["1"] * 65), "distances", "at most 64 values"),
    ],
)
def test_a_bad_grid_is_422_naming_the_field_and_starts_nothing(service, settings, lab_key, dataset, query, field, says):
    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id)
    for route in ("design", "design.png"):
        r = service.get(f"/v1/fits/{fit_id}/{route}?{query}", headers={"X-API-Key": lab_key})
        body = assert_problem(r, 422, "invalid-design-request")
        assert body["field"] == field and says in body["detail"], body
    assert _jobs(settings, fit_id) == []


def test_unfinished_fits_fits_without_intervals_and_bad_counts_start_nothing(service, settings, lab_key, dataset):
    h = {"X-API-Key": lab_key}
    fit_id = _fit(service, lab_key, dataset["id"])
    base = f"/v1/fits/{fit_id}/design"
    assert_problem(service.get(f"{base}.png", headers=h), 409, "fit-not-succeeded")
    # The grid is checked against the fit's task even before the fit has finished.
    assert_problem(service.get(f"{base}?distances=9", headers=h), 422, "invalid-design-request")
    _finish(settings, fit_id, intervals=False)
    body = assert_problem(service.get(base, headers=h), 409, "fit-without-intervals")
    assert body["fit"] == fit_id and "uncertainty" in body["detail"]
    for query, field in (("per_candidate=3", "query.per_candidate"), ("per_candidate=65", "query.per_candidate")):
        bad = assert_problem(service.get(f"{base}?{query}", headers=h), 422, "invalid-request")
        assert bad["errors"][0]["field"] == field
    bad = assert_problem(service.get(f"{base}?retry=maybe", headers=h), 422, "invalid-request")
    assert bad["errors"][0]["field"] == "query.retry"
    assert _jobs(settings, fit_id) == []
    _finish(settings, fit_id)  # with intervals: the job starts, once, on either database
    assert service.get(base, headers=h).status_code == 202
    assert service.get(f"{base}.png", headers=h).status_code == 202
    assert len(_jobs(settings, fit_id)) == 1


@SQLITE
def test_a_failed_job_is_a_problem_until_a_request_retries_it(service, settings, lab_key, dataset):
    h = {"X-API-Key": lab_key}
    fit_id = _fit(service, lab_key, dataset["id"])
    _finish(settings, fit_id, estimates={**THETA, "not_a_parameter": 1.0})  # θ̂ the ensemble cannot take
    base = f"/v1/fits/{fit_id}/design"
    job = service.get(f"{base}?{GRID}", headers=h).json()["job"]
    assert _run(settings, job) == "failed"
    [(_, _, _, _, error)] = _jobs(settings, fit_id)
    for route in (base, f"{base}.png"):
        failed = assert_problem(service.get(f"{route}?{GRID}", headers=h), 500, "design-failed")
        assert failed["title"] == error["title"] and failed["detail"] == error["detail"] and failed["job"] == job
        assert "retry=true" in failed["retry"]
    assert len(_jobs(settings, fit_id)) == 1  # still the failure: no new job
    with Client(URL, lab_key, transport=_forward(service)) as client:
        with pytest.raises(ProblemError, match="not_a_parameter") as caught:
            client.design(fit_id, distances=[1.5, 3.5], bearings=[-30, 30], per_candidate=4)
        assert caught.value.status == 500

    retried = service.get(f"{base}?{GRID}&retry=true", headers=h)
    assert retried.status_code == 202, retried.text
    assert retried.json()["job"] != job and retried.json()["status"] == "queued"
    assert retried.headers["location"] == f"{base}?{GRID}"  # polling it does not retry again
    assert [j[1] for j in _jobs(settings, fit_id)] == ["failed", "queued"]
    again = service.get(f"{base}?{GRID}&retry=true", headers=h)  # while queued: the same job
    assert again.status_code == 202 and again.json()["job"] == retried.json()["job"]


@SQLITE
def test_irc_design_says_what_is_wrong_in_one_line(service, settings, lab_key, dataset, monkeypatch, capsys):
    fit_id = _fit(service, lab_key, dataset["id"])
    monkeypatch.setattr(commands, "Client", lambda url, key: Client(url, key, transport=_forward(service)))

    def irc(*argv: str) -> tuple[int, str, str]:
        capsys.readouterr()
        status = main(["design", fit_id, *argv, "--url", URL, "--key", lab_key])
        out = capsys.readouterr()
        return status, out.out, out.err

    for argv, line in (
        (("--distances", "1,x"), "irc: error: --distances expects numbers separated by commas, got '1,x'"),
        (
            ("--distances", "9"),
            "irc: error: Invalid design request: distances: 9 m is outside the task's targets, 1 m to 4 m",
        ),
        ((), "irc: error: Fit not succeeded: the fit is queued; its design is computed once it has succeeded"),
    ):
        status, out, err = irc(*argv)
        assert (status, out, err.strip()) == (2, "", line)
    assert _jobs(settings, fit_id) == []
