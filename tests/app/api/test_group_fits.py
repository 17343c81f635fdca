"""POST /v1/group-fits (app/services/group_fits.py, worker/group.py): a group fit of a dataset
queues one child job per cell (a subject, or a subject in a condition with condition effects) and a
join that waits for them; each cell is a real fit of its trials (its fixed components held,
intervals on) and the join fits the hierarchical model (models.inference.group) to their
summaries: the population, each subject's shrunk estimate beside its own fit, a forest plot. The
jobs run in-process (tests/helpers/jobs.py) with the cheap options of the recovery tests on a few
trials per cell: the service's machinery, not the science (tests/models/inference/test_group.py).
Cancel reaches the cells, a failed cell fails the group fit naming it, a purge of the dataset
removes the stored result and figure, and bad requests get 422 naming the field."""

from __future__ import annotations

import numpy as np
import pytest
from sqlalchemy import select

from tests.helpers.api import assert_problem, snapshot, to_csv, upload
from tests.helpers.jobs import run_here

SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # real fits: one database
CHEAP = {"particles": 8, "max_iterations": 1, "seed": 5, "refine_iterations": 0, "optimizer": "adam", "starts": 1}
FREE = ("gain_v", "goal_radius")
# Every other component fixed (at its prior centre, but for one given value): two free components
# keep each cell's fit to seconds. The cells have 6 or 8 trials: on fewer, the cheap fits'
# information is mostly Monte Carlo noise and their intervals span the whole prior box.
THETA_NAMES = (
    "gain_v",
    "gain_w",
    "proc_noise_v",
    "proc_noise_w",
    "obs_noise_v",
    "obs_noise_w",
    "goal_radius",
    "action_cost_v",
    "action_cost_w",
)
ROLES = {n: "fixed" for n in THETA_NAMES if n not in FREE}
FIXED = {"action_cost_v": 0.1}


def _dataset(service, key, simulated, trials: int, subjects: int, conditions: tuple[str, ...] = ()) -> str:
    """The first `trials` simulated trials uploaded as `subjects` subjects (trial k: subject
    m<k mod subjects>) and, with `conditions`, the condition of trial k cycling within each subject."""
    trial = np.asarray(simulated["trial"])
    keep = trial <= trials
    cols = {k: np.asarray(v)[keep] for k, v in simulated.items()}
    cols["subject"] = np.array([f"m{t % subjects}" for t in cols["trial"]], dtype=object)
    if conditions:
        cols["condition"] = np.array(
            [conditions[(t // subjects) % len(conditions)] for t in cols["trial"]], dtype=object
        )
    r = upload(service, key, to_csv(cols))
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _post(service, key: str, body: dict, **headers):
    return service.post("/v1/group-fits", json=body, headers={"X-API-Key": key, **headers})


def _body(dataset: str, **model) -> dict:
    return {"dataset": dataset, "model": {"roles": ROLES, **model}, "fixed": FIXED, "options": CHEAP}


def _cells(settings, group_id: str) -> list[tuple]:
    from app.db.orm import Job
    from app.db.session import session_factory

    with session_factory(settings.resolved_database_url)() as session:
        rows = session.scalars(select(Job).where(Job.parent_id == group_id)).all()
        cells = [
            (j.options["cell"], j.id, j.kind, j.status, j.options["subject"], j.options["condition"]) for j in rows
        ]
    return sorted(cells, key=lambda c: c[0])


def _run(settings, group_id: str) -> None:
    """Every cell fitted here, then the join."""
    from worker.group import run_cell, run_group_fit

    for _, job_id, *_ in _cells(settings, group_id):
        assert run_here(settings, job_id, run_cell) == "succeeded"
    assert run_here(settings, group_id, run_group_fit) == "succeeded"


def _centres() -> dict[str, float]:
    """The prior centres of the fixed components."""
    from models.task.spec import default_spec

    spec = default_spec()
    return {c.name: c.centre for c in spec.theta if c.name in ROLES}


@SQLITE
def test_a_group_fit_of_three_subjects_end_to_end(service, settings, lab_key, simulated):
    key = {"X-API-Key": lab_key}
    dataset = _dataset(service, lab_key, simulated, trials=24, subjects=3)
    r = _post(service, lab_key, _body(dataset))
    assert r.status_code == 202, r.text
    queued = r.json()
    assert r.headers["location"] == f"/v1/group-fits/{queued['id']}" == queued["links"]["self"]
    assert (queued["kind"], queued["status"], queued["dataset"], queued["result"]) == (
        "group-fit",
        "queued",
        dataset,
        None,
    )
    assert "plot" not in queued["links"]
    assert (queued["progress"]["cells_total"], queued["progress"]["cells_done"]) == (3, 0)
    assert queued["options"]["fixed"] == {**{n: pytest.approx(v) for n, v in _centres().items()}, **FIXED}
    cells = _cells(settings, queued["id"])
    assert [(c[0], c[2], c[3], c[4], c[5]) for c in cells] == [
        (i, "group-cell", "queued", f"m{i}", None) for i in range(3)
    ]
    # The cells are no fits of the lab's: they show only in the group fit's progress.
    assert service.get("/v1/fits", headers=key).json()["total"] == 0
    listed = service.get("/v1/group-fits", headers=key).json()
    assert [item["id"] for item in listed["items"]] == [queued["id"]] and listed["total"] == 1
    assert_problem(service.get(f"/v1/group-fits/{queued['id']}/plot", headers=key), 409, "group-fit-not-finished")

    from worker.group import run_cell, run_group_fit

    assert run_here(settings, cells[0][1], run_cell) == "succeeded"
    partway = service.get(queued["links"]["self"], headers=key).json()
    assert (partway["status"], partway["progress"]["cells_done"], partway["progress"]["stage"]) == (
        "running",
        1,
        "fitting",
    )
    for _, job_id, *_ in cells[1:]:
        assert run_here(settings, job_id, run_cell) == "succeeded"
    assert service.get(queued["links"]["self"], headers=key).json()["progress"]["stage"] == "joining"
    assert run_here(settings, queued["id"], run_group_fit) == "succeeded"

    done = service.get(queued["links"]["self"], headers=key).json()
    assert done["status"] == "succeeded", done
    result = done["result"]
    assert result["dataset"] == dataset and result["conditions"] == [None]
    assert result["fixed"] == done["options"]["fixed"]
    assert sorted(result["population"]) == sorted(FREE)
    assert {n: c["role"] for n, c in result["components"].items()} == {n: ROLES.get(n, "random") for n in THETA_NAMES}
    for name, p in result["population"].items():
        low, high = p["interval_90"]
        assert low <= p["mean"] <= high
        assert p["spread"] is not None and p["spread_interval_90"][0] <= p["spread_interval_90"][1]
    assert [s["subject"] for s in result["subjects"]] == ["m0", "m1", "m2"]
    assert [(c["cell"], c["subject"], c["job"]) for c in result["cells"]] == [
        (i, f"m{i}", cells[i][1]) for i in range(3)
    ]
    for subject, cell in zip(result["subjects"], result["cells"]):
        assert sorted(subject["estimates"]) == sorted(FREE) and cell["n_trials"] == 8
        # The shrunk estimate beside the cell's own fit, which is the cell's fit as its job returned it.
        assert subject["independent"]["estimates"] == {n: cell["estimates"][n] for n in FREE}
        assert sorted(cell["std_errors"]) == sorted(FREE)
        for name in FREE:
            low, high = subject["intervals_90"][name]
            assert low <= subject["estimates"][name] <= high
    assert any("3 subjects" in w for w in result["warnings"])  # a small group says so
    # The three subjects are one simulated agent (gain_v 1.6): the population's median holds it, and
    # its interval is narrower than the prior box [1, 3].
    low, high = result["population"]["gain_v"]["interval_90"]
    assert 1.0 < low < 1.6 < high < 3.0

    plot = service.get(done["links"]["plot"], headers=key)
    assert plot.status_code == 200 and plot.headers["content-type"] == "image/png"
    assert plot.content.startswith(b"\x89PNG")
    stored = settings.resolved_artifact_dir / "fits" / queued["id"] / "group"
    assert sorted(p.name for p in stored.iterdir()) == ["plot.png", "result.json"]
    # A backup's artifact check knows the group fit's files: whole, nothing missing; the plot gone, named.
    from app.db.session import session_factory
    from app.services.backup import check_artifacts
    from app.storage.store import LocalStore

    store = LocalStore(settings.resolved_artifact_dir)
    with session_factory(settings.resolved_database_url)() as session:
        assert not [m for m in check_artifacts(session, store) if queued["id"] in m.key]
        (stored / "plot.png").unlink()
        assert [m.key for m in check_artifacts(session, store) if queued["id"] in m.key] == [
            f"fits/{queued['id']}/group/plot.png"
        ]
    # A purge of the dataset takes the group fit, its cells and its files with it.
    assert service.delete(f"/v1/datasets/{dataset}?purge=true", headers=key).status_code == 204
    assert not (settings.resolved_artifact_dir / "fits" / queued["id"]).exists()
    assert_problem(service.get(queued["links"]["self"], headers=key), 404, "not-found")


@SQLITE
def test_a_condition_effect_with_two_conditions(service, settings, lab_key, simulated):
    key = {"X-API-Key": lab_key}
    dataset = _dataset(service, lab_key, simulated, trials=24, subjects=2, conditions=("dark", "light"))
    r = _post(service, lab_key, _body(dataset, effects=["goal_radius"], reference="light"))
    assert r.status_code == 202, r.text
    group = r.json()
    assert group["options"]["condition_column"] is True and group["options"]["model"]["reference"] == "light"
    cells = _cells(settings, group["id"])
    assert [(c[4], c[5]) for c in cells] == [("m0", "dark"), ("m0", "light"), ("m1", "dark"), ("m1", "light")]
    _run(settings, group["id"])
    result = service.get(group["links"]["self"], headers=key).json()["result"]
    assert result["conditions"] == ["light", "dark"] and result["model"]["effects"] == ["goal_radius"]
    effect = result["effects"]["goal_radius"]
    assert effect["reference"] == "light" and list(effect["shifts"]) == ["dark"]
    shift = effect["shifts"]["dark"]
    assert shift["interval_90"][0] <= shift["shift"] <= shift["interval_90"][1]
    assert effect["test"]["df"] == 1 and 0.0 <= effect["test"]["p_value"] <= 1.0
    assert list(result["effects"]) == ["goal_radius"]  # gain_v has no shift
    assert [(s["subject"], s["condition"]) for s in result["subjects"]] == [(c[4], c[5]) for c in cells]
    for cell in result["cells"]:
        assert cell["n_trials"] == 6
    # The default reference: the first condition in sorted order.
    other = _post(service, lab_key, _body(dataset, effects=["goal_radius"])).json()
    assert other["options"]["model"]["reference"] == "dark"


@SQLITE
def test_the_client_fits_a_group_and_waits_for_it(service, settings, lab_key, simulated, tmp_path):
    """Client.group_fit with wait=True against the service in this process: each pause between
    polls is the worker's turn (every cell waiting, then the join)."""
    import httpx

    from app.client import Client, GroupFit

    dataset = _dataset(service, lab_key, simulated, trials=16, subjects=2)

    def forward(request: httpx.Request) -> httpx.Response:
        path = request.url.raw_path.decode("ascii")
        r = service.request(request.method, path, content=request.content, headers=request.headers)
        headers = {k: v for k, v in r.headers.items() if k.lower() not in ("content-encoding", "content-length")}
        return httpx.Response(r.status_code, headers=headers, content=r.content)

    def pause(_seconds: float) -> None:
        for group in service.get("/v1/group-fits?status=queued", headers={"X-API-Key": lab_key}).json()["items"]:
            _run(settings, group["id"])

    seen: list[GroupFit] = []
    with Client("http://irc.test", lab_key, transport=httpx.MockTransport(forward), sleep=pause) as client:
        group = client.group_fit(dataset, {"roles": ROLES}, fixed=FIXED, options=CHEAP, progress=seen.append)
        assert isinstance(group, GroupFit) and group.status == "succeeded", group
        assert [(g.status, g.progress["cells_total"]) for g in seen] == [("queued", 2)]
        assert sorted(group.population) == sorted(FREE) and [s["subject"] for s in group.subjects] == ["m0", "m1"]
        assert group.table().splitlines()[1].startswith("gain_v")
        assert client.get_group_fit(group.id).result == group.result
        assert client.group_fit_plot(group, tmp_path / "group.png").read_bytes().startswith(b"\x89PNG")


def test_cancel_reaches_the_cells(service, settings, lab_key, simulated):
    dataset = _dataset(service, lab_key, simulated, trials=6, subjects=3)
    group = _post(service, lab_key, _body(dataset)).json()
    r = service.post(group["links"]["cancel"], headers={"X-API-Key": lab_key})
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "cancelled" and r.json()["cancel_requested"] is True
    assert {c[3] for c in _cells(settings, group["id"])} == {"cancelled"}
    assert service.get(group["links"]["self"], headers={"X-API-Key": lab_key}).json()["status"] == "cancelled"


def test_deleting_the_dataset_cancels_its_group_fit_and_the_cells(service, settings, lab_key, simulated):
    from app.db.orm import Job
    from app.db.session import session_factory

    dataset = _dataset(service, lab_key, simulated, trials=6, subjects=2)
    group = _post(service, lab_key, _body(dataset)).json()
    assert service.delete(f"/v1/datasets/{dataset}", headers={"X-API-Key": lab_key}).status_code == 204
    assert {c[3] for c in _cells(settings, group["id"])} == {"cancelled"}
    with session_factory(settings.resolved_database_url)() as session:
        assert session.get(Job, group["id"]).status == "cancelled"


def test_a_failed_cell_fails_the_group_fit_naming_it(service, settings, lab_key, simulated):
    dataset = _dataset(service, lab_key, simulated, trials=6, subjects=2)
    group = _post(service, lab_key, _body(dataset)).json()

    def broken(*_):
        raise RuntimeError("simulated failure")

    assert run_here(settings, _cells(settings, group["id"])[1][1], broken) == "failed"
    got = service.get(group["links"]["self"], headers={"X-API-Key": lab_key}).json()
    assert got["status"] == "failed" and got["error"]["detail"] == "cell 1 failed: simulated failure"
    assert [c[3] for c in _cells(settings, group["id"])] == ["cancelled", "failed"]


def test_idempotency_quota_and_lab_scope(service, settings, lab_key, other_key, simulated):
    dataset = _dataset(service, lab_key, simulated, trials=6, subjects=2)
    headers = {"Idempotency-Key": "group-1"}
    first, again = (_post(service, lab_key, _body(dataset), **headers) for _ in range(2))
    assert first.status_code == again.status_code == 202 and first.json()["id"] == again.json()["id"]
    group = first.json()
    assert len(_cells(settings, group["id"])) == 2
    for method, path in (
        ("GET", group["links"]["self"]),
        ("POST", group["links"]["cancel"]),
        ("GET", f"/v1/group-fits/{group['id']}/plot"),
    ):
        body = assert_problem(service.request(method, path, headers={"X-API-Key": other_key}), 404, "not-found")
        assert body["detail"] == "no group fit with that id"
    assert service.get("/v1/group-fits", headers={"X-API-Key": other_key}).json()["total"] == 0
    assert_problem(_post(service, other_key, _body(dataset)), 422, "unknown-dataset")
    # The group fit counts as one job against the lab's active-jobs quota.
    service.app.state.settings = settings.model_copy(update={"quota_active_jobs": 1})  # this test's app only
    assert_problem(_post(service, lab_key, _body(dataset)), 429)
    assert len(service.get("/v1/group-fits", headers={"X-API-Key": lab_key}).json()["items"]) == 1


@pytest.fixture
def datasets(service, lab_key, simulated) -> dict[str, str]:
    """The datasets the bad requests are made of: one subject, no subject column, two subjects
    without a condition column, two subjects in one condition, three subjects in two conditions."""
    return {
        "one-subject": _dataset(service, lab_key, simulated, trials=4, subjects=1),
        "no-subject": upload(service, lab_key, to_csv({k: np.asarray(v)[:30] for k, v in simulated.items()})).json()[
            "id"
        ],
        "two": _dataset(service, lab_key, simulated, trials=4, subjects=2),
        "one-condition": _dataset(service, lab_key, simulated, trials=4, subjects=2, conditions=("dark",)),
        "two-conditions": _dataset(service, lab_key, simulated, trials=6, subjects=3, conditions=("dark", "light")),
    }


BAD = [
    # (dataset, body changes, field, text the detail has)
    ("one-subject", {}, "dataset", "at least two subjects"),
    ("no-subject", {}, "dataset", "no subject column"),
    (
        "two",
        {"model": {"roles": ROLES, "effects": ["gain_v"]}, "condition_column": False},
        "condition_column",
        "condition_column is false",
    ),
    ("two-conditions", {"model": {"roles": ROLES, "effects": ["gain_v", "gain_v"]}}, "model.effects", "named twice"),
    ("two", {"model": {"roles": {"gain_x": "fixed"}}, "fixed": {}}, "model.roles.gain_x", "unknown component 'gain_x'"),
    ("two", {"model": {"effects": ["gain_x"]}, "fixed": {}}, "model.effects", "unknown component 'gain_x'"),
    ("two", {"model": {"roles": {"gain_v": "wobbly"}}, "fixed": {}}, "model.roles.gain_v", "random"),
    ("two", {"fixed": {"gain_x": 1.0}}, "fixed.gain_x", "unknown component"),
    ("two", {"model": {"effects": ["goal_radius"]}, "fixed": {}}, "model.effects", "condition` column"),
    ("two", {"condition_column": True}, "condition_column", "condition` column"),
    ("one-condition", {"model": {"roles": ROLES, "effects": ["goal_radius"]}}, "model.effects", "two conditions"),
    ("two-conditions", {"model": {"roles": ROLES, "effects": ["action_cost_w"]}}, "model.effects", "is fixed"),
    (
        "two-conditions",
        {"model": {"roles": ROLES, "effects": ["goal_radius"], "reference": "dusk"}},
        "model.reference",
        "no condition 'dusk'",
    ),
    ("two", {"model": {"roles": ROLES, "reference": "dusk"}}, "model.reference", "no condition 'dusk'"),
    ("two", {"model": {"roles": {n: "fixed" for n in THETA_NAMES}}}, "model.roles", "nothing to fit"),
    ("two", {"fixed": {"action_cost_v": 7.0}}, "fixed.action_cost_v", "outside the ensemble's prior box"),
    ("two", {"fixed": {"action_cost_v": -1e308}}, "fixed.action_cost_v", "outside the ensemble's prior box"),
    ("two", {"fixed": {"gain_v": 1.5}}, "fixed.gain_v", "random in model.roles"),
    ("two", {"options": {**CHEAP, "fixed": {"gain_w": 1.5}}}, "options.fixed", "model.roles"),
    ("two", {"options": {**CHEAP, "uncertainty": False}}, "options.uncertainty", "intervals"),
    ("two", {"options": {**CHEAP, "bootstrap": 2}}, "options.bootstrap", "Laplace"),
    ("two", {"options": {**CHEAP, "start": {"goal_radius": 9.0}}}, "options.start.goal_radius", "prior box"),
    ("two", {"options": {**CHEAP, "particles": 1}}, "options.particles", "greater than or equal to 4"),
    ("two", {"ensemble": "nosuch@default"}, None, "no ensemble alias"),
    ("two", {"dataset": "0" * 32}, "dataset", "no dataset"),
    ("two", {"shrink": True}, "shrink", "Extra inputs"),
]


@SQLITE
@pytest.mark.parametrize("name, change, field, says", BAD, ids=[f"{b[0]}-{b[2]}-{i}" for i, b in enumerate(BAD)])
def test_bad_requests_are_answered_naming_the_field(service, settings, lab_key, datasets, name, change, field, says):
    before = snapshot(settings)
    body = assert_problem(_post(service, lab_key, {**_body(datasets[name]), **change}), 404 if field is None else 422)
    if field is not None:
        assert field in {body.get("field"), *(e["field"] for e in body.get("errors", []))}, body
    assert says in body["detail"], body
    assert snapshot(settings) == before  # nothing queued, nothing stored


def test_more_cells_than_the_bound_is_422(service, settings, lab_key, datasets):
    service.app.state.settings = settings.model_copy(update={"group_max_cells": 4})  # this test's app only
    assert _post(service, lab_key, _body(datasets["two"])).status_code == 202  # 2 cells
    body = assert_problem(_post(service, lab_key, _body(datasets["two-conditions"], effects=["goal_radius"])), 422)
    assert (
        body["field"] == "dataset"
        and "6 (subject, condition) cells" in body["detail"]
        and "at most 4" in body["detail"]
    )
    service.app.state.settings = settings.model_copy(update={"group_max_cells": 2})
    body = assert_problem(_post(service, lab_key, _body(datasets["two-conditions"])), 422, "invalid-group-fit")
    assert body["field"] == "dataset" and "3 subjects" in body["detail"]


def test_the_routes_are_documented(service):
    paths = service.get("/openapi.json").json()["paths"]
    assert {"get", "post"} <= set(paths["/v1/group-fits"])
    for path in ("/v1/group-fits/{group_fit_id}", "/v1/group-fits/{group_fit_id}/plot"):
        assert "get" in paths[path]
    assert "post" in paths["/v1/group-fits/{group_fit_id}/cancel"]
