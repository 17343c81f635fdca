"""GET /v1/fits/{id}/inference-data and /trials.parquet (app/services/exports.py): a succeeded fit
as ArviZ InferenceData (netCDF) and its per-trial table (Parquet), computed from the stored result
and the dataset's trials on first request and then served from the fit's folder in the store (a
purge removes them); other labs' and made-up ids 404 alike, unfinished fits 409, a result without
per-trial log-likelihoods 404 saying so; the client reads both. The results are made by hand, shaped
like the worker's (tests/app/api/test_comparisons.py does the same)."""

from __future__ import annotations

import io
import math
import random
import uuid

import httpx
import numpy as np
import pytest

from tests.helpers.api import assert_problem, upload

az = pytest.importorskip("arviz")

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
FIXED = {"action_cost_w": 0.1}
FREE = [n for n in THETA if n not in FIXED]
B = 5  # bootstrap replicates
PER_ROW = {"simulated_mean": -1.05, "simulated_variance": 0.02}


def _bootstrap(seed: int) -> dict:
    """A bootstrap block shaped like models.inference.bootstrap.parametric_bootstrap's."""
    rng = random.Random(seed)
    theta = {n: [THETA[n] * (1 + rng.gauss(0.0, 0.05)) for _ in range(B)] for n in FREE}
    return {
        "replicates": B,
        "intervals": {n: [float(np.quantile(v, 0.05)), float(np.quantile(v, 0.95))] for n, v in theta.items()},
        "std": {n: float(np.std(v, ddof=1)) for n, v in theta.items()},
        "bias": {n: float(np.mean(v)) - THETA[n] for n, v in theta.items()},
        "wall_s": 12.5,
        "workers": 1,
        "draws": {
            "theta": theta,
            "motor_noise": {
                "action_v": [0.05 + 0.001 * b for b in range(B)],
                "action_w": [0.06 - 0.001 * b for b in range(B)],
            },
        },
    }


def _result(per_trial: list[float], bootstrap: dict | None = None, goodness: bool = True) -> dict:
    """A result shaped like the worker's (FitResult.to_json with the worker's context)."""
    k = len(FREE) + 2
    total = math.fsum(per_trial)
    return {
        "estimates": THETA,
        "intervals_90": {n: [THETA[n] * 0.9, THETA[n] * 1.1] for n in FREE},
        "std_errors": {n: 0.05 for n in FREE},
        "sigma_a": 0.055,
        "motor_noise": {"action_v": 0.05, "action_w": 0.06},
        "log_likelihood": total,
        "log_likelihood_se": 0.25,
        "aic": 2 * k - 2 * total,
        "bic": k * math.log(960) - 2 * total,
        "n_parameters": k,
        "iterations": 12,
        "converged": True,
        "free": FREE,
        "fixed": FIXED,
        "correlation": np.eye(len(FREE)).tolist(),
        "warnings": [],
        "trace": [],
        "bootstrap": bootstrap,
        "goodness_of_fit": {"per_row": PER_ROW, "z": -0.4, "worst_trials": []} if goodness else None,
        "per_trial_log_likelihood": per_trial,
        "n_trials": len(per_trial),
        "units": {"gain_v": "m/s", "goal_radius": "m"},
        "ensemble": {"name": "firefly", "version": 2, "sha256": "2" * 64},
    }


def _per_trial(seed: int, n: int) -> list[float]:
    rng = random.Random(seed)
    return [-40.0 + rng.gauss(0.0, 3.0) for _ in range(n)]


def _fit(service, key: str, dataset: str) -> str:
    r = service.post("/v1/fits", json={"dataset": dataset, "options": {"seed": 3}}, headers={"X-API-Key": key})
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


def _trials(columns: dict, subject: str | None = None) -> tuple[list[int], list[int]]:
    """The dataset's trial ids (sorted, as the fit orders them) and their recorded rows."""
    trial = np.asarray(columns["trial"])
    if subject is not None:
        trial = trial[np.asarray(columns["subject"]) == subject]
    ids, counts = np.unique(trial, return_counts=True)
    return ids.tolist(), counts.tolist()


def _open(content: bytes, tmp_path):
    # a file of its own each time: xarray keeps the files it opened open (a cache), so another file
    # written over one it holds would read as corrupt
    path = tmp_path / f"fit-{uuid.uuid4().hex[:8]}.nc"
    path.write_bytes(content)
    idata = az.from_netcdf(str(path))
    idata.load()
    return idata


@pytest.fixture
def dataset(service, lab_key, simulated_csv) -> str:
    r = upload(service, lab_key, simulated_csv)
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture
def done(service, settings, lab_key, dataset, simulated) -> tuple[str, dict]:
    """A succeeded fit with a bootstrap and a goodness of fit: (id, its result)."""
    fit_id = _fit(service, lab_key, dataset)
    result = _result(_per_trial(1, len(_trials(simulated)[0])), _bootstrap(2))
    _finish(settings, fit_id, result)
    return fit_id, result


def _get(service, key: str, fit_id: str, name: str):
    return service.get(f"/v1/fits/{fit_id}/{name}", headers={"X-API-Key": key})


def test_the_inference_data_holds_the_bootstraps_draws_and_each_trials_log_likelihood(
    service, settings, lab_key, dataset, done, simulated, tmp_path
):
    fit_id, result = done
    r = _get(service, lab_key, fit_id, "inference-data")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-netcdf" and r.headers["x-cache"] == "miss"
    assert f'filename="fit-{fit_id}-inference-data.nc"' in r.headers["content-disposition"]
    idata = _open(r.content, tmp_path)
    assert set(idata.groups()) == {"posterior", "log_likelihood", "constant_data"}

    ids, steps = _trials(simulated)
    post = idata.posterior
    assert post.attrs["draws"] == "bootstrap" and post.attrs["estimator"] == "maximum likelihood (MCEM)"
    assert dict(post.sizes) == {"chain": 1, "draw": B, "action": 2} and set(post.data_vars) == {*FREE, "motor_noise"}
    for name in FREE:
        assert post[name].values[0].tolist() == pytest.approx(result["bootstrap"]["draws"]["theta"][name])
    assert post["motor_noise"].sel(action="action_w").values[0].tolist() == pytest.approx(
        result["bootstrap"]["draws"]["motor_noise"]["action_w"]
    )
    ll = idata.log_likelihood["trials"]
    assert ll.dims == ("chain", "draw", "trial") and ll.shape == (1, 1, len(ids))
    assert ll.coords["trial"].values.tolist() == ids
    assert ll.values[0, 0].tolist() == pytest.approx(result["per_trial_log_likelihood"])
    const = idata.constant_data
    assert const["steps"].values.tolist() == steps
    assert const["estimate"].sel(parameter="goal_radius").item() == pytest.approx(0.48)
    assert const["fixed"].coords["fixed_parameter"].values.tolist() == ["action_cost_w"]
    assert const["bootstrap_interval_90"].sel(parameter="gain_v").values.tolist() == pytest.approx(
        result["bootstrap"]["intervals"]["gain_v"]
    )
    assert idata.attrs["fit_id"] == fit_id and idata.attrs["dataset_id"] == dataset
    assert idata.attrs["ensemble_sha256"] == "2" * 64 and idata.attrs["n_trials"] == len(ids)

    # arviz reads it: waic on the one draw of log-likelihoods is their sum, without a penalty
    waic = az.waic(idata)
    assert waic["elpd_waic"] == pytest.approx(math.fsum(result["per_trial_log_likelihood"]))

    # cached under the fit's folder, and served from there
    from app.storage import keys
    from app.storage.store import LocalStore

    store = LocalStore(settings.resolved_artifact_dir)
    key = keys.export_key(fit_id, "inference-data.nc")
    assert key.startswith(keys.fit_prefix(fit_id) + "/") and store.get(key) == r.content
    again = _get(service, lab_key, fit_id, "inference-data")
    assert again.status_code == 200 and again.headers["x-cache"] == "hit" and again.content == r.content


def test_the_trials_table_has_each_trials_log_likelihood_steps_and_goodness_of_fit(service, lab_key, done, simulated):
    import pyarrow.parquet as pq

    fit_id, result = done
    r = _get(service, lab_key, fit_id, "trials.parquet")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/vnd.apache.parquet" and r.content[:4] == b"PAR1"
    table = pq.read_table(io.BytesIO(r.content)).to_pydict()
    assert list(table) == ["trial", "log_likelihood", "steps", "expected_log_likelihood", "z", "misfit"]
    ids, steps = _trials(simulated)
    assert table["trial"] == ids and table["steps"] == steps
    assert table["log_likelihood"] == pytest.approx(result["per_trial_log_likelihood"])
    ll, rows = np.array(table["log_likelihood"]), np.array(steps)
    z = (ll - rows * PER_ROW["simulated_mean"]) / np.sqrt(PER_ROW["simulated_variance"] * rows)
    assert table["expected_log_likelihood"] == pytest.approx((rows * PER_ROW["simulated_mean"]).tolist())
    assert table["z"] == pytest.approx(z.tolist()) and table["misfit"] == (z < -3).tolist()
    assert _get(service, lab_key, fit_id, "trials.parquet").headers["x-cache"] == "hit"


def test_a_fit_without_a_bootstrap_exports_its_estimate_as_one_draw(
    service, settings, lab_key, dataset, simulated, tmp_path
):
    import pyarrow.parquet as pq

    fit_id = _fit(service, lab_key, dataset)
    n = len(_trials(simulated)[0])
    _finish(settings, fit_id, _result(_per_trial(4, n), bootstrap=None, goodness=False))
    idata = _open(_get(service, lab_key, fit_id, "inference-data").content, tmp_path)
    assert idata.posterior.attrs["draws"] == "point estimate" and idata.posterior.sizes["draw"] == 1
    assert idata.posterior["gain_w"].values.tolist() == [[1.55]]
    assert idata.posterior["motor_noise"].values[0, 0].tolist() == [0.05, 0.06]
    assert "bootstrap_std" not in idata.constant_data
    table = pq.read_table(io.BytesIO(_get(service, lab_key, fit_id, "trials.parquet").content))
    assert table.column_names == ["trial", "log_likelihood", "steps"]  # no goodness of fit: no z


def test_a_per_subject_fit_exports_its_subjects_trials(service, settings, lab_key, two_subjects, simulated, tmp_path):
    group = service.post(
        "/v1/fits", json={"dataset": two_subjects["id"], "per_subject": True}, headers={"X-API-Key": lab_key}
    ).json()
    cols = dict(simulated)
    cols["subject"] = np.where(np.asarray(simulated["trial"]) % 2 == 0, "m2", "m1")
    for fit in group["fits"]:
        subject = fit["options"]["subject"]
        ids, steps = _trials(cols, subject)
        _finish(settings, fit["id"], _result(_per_trial(5, len(ids))))
        idata = _open(_get(service, lab_key, fit["id"], "inference-data").content, tmp_path)
        assert idata.log_likelihood["trials"].coords["trial"].values.tolist() == ids
        assert idata.constant_data["steps"].values.tolist() == steps and idata.attrs["subject"] == subject


def test_other_labs_unfinished_and_unexportable_fits(service, settings, lab_key, other_key, dataset, done, simulated):
    from app.core.ids import new_id

    fit_id, _ = done
    for name in ("inference-data", "trials.parquet"):
        theirs = assert_problem(_get(service, other_key, fit_id, name), 404, "not-found")
        made_up = assert_problem(_get(service, other_key, new_id(), name), 404, "not-found")
        assert {k: v for k, v in theirs.items() if k != "instance"} == {
            k: v for k, v in made_up.items() if k != "instance"
        }

    queued = _fit(service, lab_key, dataset)
    for name in ("inference-data", "trials.parquet"):
        body = assert_problem(_get(service, lab_key, queued, name), 409, "fit-not-succeeded")
        assert body["fit_status"] == "queued" and "once it has succeeded" in body["detail"]

    # A result without per-trial log-likelihoods (an older worker's): nothing to export, said so.
    old = _fit(service, lab_key, dataset)
    result = _result(_per_trial(8, len(_trials(simulated)[0])))
    del result["per_trial_log_likelihood"]
    _finish(settings, old, result)
    for name in ("inference-data", "trials.parquet"):
        body = assert_problem(_get(service, lab_key, old, name), 404, "export-unavailable")
        assert "no per-trial log-likelihoods" in body["detail"]

    # One whose per-trial values are not the dataset's trials.
    short = _fit(service, lab_key, dataset)
    _finish(settings, short, _result(_per_trial(9, 3)))
    body = assert_problem(_get(service, lab_key, short, "inference-data"), 404, "export-unavailable")
    assert "3 per-trial log-likelihoods for 24 trials" in body["detail"]


def test_a_purge_of_the_fit_removes_its_exports(service, settings, lab_key, done):
    from app.storage import keys
    from app.storage.store import LocalStore

    fit_id, _ = done
    store = LocalStore(settings.resolved_artifact_dir)
    for name in ("inference-data", "trials.parquet"):
        assert _get(service, lab_key, fit_id, name).status_code == 200
    assert store.exists(keys.export_key(fit_id, "inference-data.nc"))
    assert store.exists(keys.export_key(fit_id, "trials.parquet"))
    r = service.delete(f"/v1/fits/{fit_id}", params={"purge": "true"}, headers={"X-API-Key": lab_key})
    assert r.status_code in (200, 204), r.text
    assert not store.exists(keys.fit_prefix(fit_id))
    assert_problem(_get(service, lab_key, fit_id, "inference-data"), 404, "not-found")


def test_the_client_reads_both(service, lab_key, done, simulated, tmp_path):
    from app.client import Client

    fit_id, result = done

    def forward(request: httpx.Request) -> httpx.Response:
        r = service.request(request.method, request.url.path, content=request.content, headers=request.headers)
        return httpx.Response(r.status_code, headers=r.headers, content=r.content)

    ids, steps = _trials(simulated)
    with Client("http://irc.test", lab_key, transport=httpx.MockTransport(forward)) as client:
        written = client.inference_data(fit_id, tmp_path / "out" / "fit.nc")
        idata = client.inference_data(fit_id)
        frame = client.trials_table(fit_id)
    assert written == tmp_path / "out" / "fit.nc" and written.read_bytes()[:8] == b"\x89HDF\r\n\x1a\n"
    from_file = az.from_netcdf(str(written))
    assert from_file.posterior.sizes["draw"] == B
    assert idata.posterior.sizes["draw"] == B and idata.attrs["fit_id"] == fit_id
    assert idata.log_likelihood["trials"].values[0, 0].tolist() == pytest.approx(result["per_trial_log_likelihood"])
    assert frame["trial"].tolist() == ids and frame["steps"].tolist() == steps
    assert frame["log_likelihood"].tolist() == pytest.approx(result["per_trial_log_likelihood"])


def test_the_fit_has_its_bootstrap_draws_and_the_list_leaves_them_out(service, lab_key, done):
    fit_id, result = done
    one = service.get(f"/v1/fits/{fit_id}", headers={"X-API-Key": lab_key}).json()
    draws = one["result"]["bootstrap"]["draws"]
    for part in ("theta", "motor_noise"):
        assert set(draws[part]) == set(result["bootstrap"]["draws"][part])
        for name, values in draws[part].items():
            assert values == pytest.approx(result["bootstrap"]["draws"][part][name])
    items = service.get("/v1/fits", headers={"X-API-Key": lab_key}).json()["items"]
    listed = next(item for item in items if item["id"] == fit_id)
    assert "draws" not in listed["result"]["bootstrap"]
    assert listed["result"]["bootstrap"]["replicates"] == B and "intervals" in listed["result"]["bootstrap"]


def test_the_client_says_when_a_server_predates_the_exports_or_answers_something_else(tmp_path):
    from app.client import Client, ClientError, ProblemError
    from tests.app.client.stubs import problem

    def older(request: httpx.Request) -> httpx.Response:
        return problem(404, "Not found", f"no route matches GET {request.url.path}")

    with Client("http://irc.test", "irc_x_y", transport=httpx.MockTransport(older)) as client:
        with pytest.raises(ProblemError, match=r"predates GET /v1/fits/\{id\}/inference-data"):
            client.inference_data("f1", tmp_path / "fit.nc")
        with pytest.raises(ProblemError, match=r"predates GET /v1/fits/\{id\}/trials.parquet"):
            client.trials_table("f1")

    def html(request: httpx.Request) -> httpx.Response:
        return httpx.Response(200, content=b"<html>a proxy's page</html>", headers={"content-type": "text/html"})

    with Client("http://irc.test", "irc_x_y", transport=httpx.MockTransport(html)) as client:
        with pytest.raises(ClientError, match="not netCDF-4"):
            client.inference_data("f1", tmp_path / "fit.nc")
        with pytest.raises(ClientError, match="not Parquet"):
            client.trials_table("f1")
    assert not (tmp_path / "fit.nc").exists()  # nothing written from an answer that is not the file
