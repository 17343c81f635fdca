"""`irc beliefs`, `irc export`, `irc compare`, `irc recovery`, `irc cross-validate` and `irc purge`
(app/client/commands.py)
against the real service in the test process: the app on a migrated database (the `service`
fixture), which the commands' Client reaches through a transport that hands it each request, and
the worker's job bodies, run here as the worker runs them (tests/helpers/jobs.py) whenever the
client pauses between polls. So the commands upload, fit, compute beliefs and fit a recovery
check's replicates and a cross-validation's folds for real, without a worker process and without
waiting on a clock. Fits use the cheap options of the other client tests."""

from __future__ import annotations

import json

import httpx
import pytest
from sqlalchemy import select

import app.client.commands as commands
from app.cli import main
from app.client import Client
from tests.app.client.test_against_server import CHEAP_FLAGS
from tests.helpers.jobs import OWNER, run_here

pd = pytest.importorskip("pandas")

URL = "http://irc.test"
UNKNOWN = "0" * 32
HDF5 = b"\x89HDF\r\n\x1a\n"
SQLITE = pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # the fits: one database


@pytest.fixture
def settings(settings):
    return settings.model_copy(update={"beliefs_particles": 16})  # the machinery, not the science


class InProcess:
    """The service behind the commands' Client, and its worker: each pause of the client between
    polls runs the jobs that are waiting (children before the joins waiting for them) and lets a
    job held with `hold` go once a cancel reached it."""

    def __init__(self, service, settings):
        from worker.beliefs import run_beliefs
        from worker.cross_validation import run_cross_validation, run_fold
        from worker.fit import run_fit
        from worker.recovery import run_recovery, run_replicate

        self.service, self.settings = service, settings
        self.bodies = {
            "fit": run_fit,
            "beliefs": run_beliefs,
            "recovery-rep": run_replicate,
            "recovery": run_recovery,
            "crossval-fold": run_fold,
            "crossval": run_cross_validation,
        }
        self.held: list[str] = []
        self.pauses = 0

    def forward(self, request: httpx.Request) -> httpx.Response:
        r = self.service.request(
            request.method, request.url.raw_path.decode("ascii"), content=request.content, headers=request.headers
        )
        headers = {k: v for k, v in r.headers.items() if k.lower() not in ("content-encoding", "content-length")}
        return httpx.Response(r.status_code, headers=headers, content=r.content)

    def client(self, url: str, key: str) -> Client:
        return Client(url, key, transport=httpx.MockTransport(self.forward), sleep=self.pause)

    def _sessions(self):
        from app.db.session import session_factory

        return session_factory(self.settings.resolved_database_url)

    def pause(self, _seconds: float) -> None:
        from app.db.orm import Job
        from app.services.jobs import finish

        self.pauses += 1
        with self._sessions()() as session:
            for job_id in list(self.held):
                if session.get(Job, job_id, populate_existing=True).cancel_requested:
                    assert finish(session, job_id, OWNER, "cancelled")
                    self.held.remove(job_id)
        for kind, body in self.bodies.items():
            with self._sessions()() as session:
                waiting = session.scalars(
                    select(Job.id)
                    .where(Job.kind == kind, Job.status.in_(("queued", "running")), Job.lease_owner.is_(None))
                    .order_by(Job.created_at)
                ).all()
            for job_id in waiting:
                run_here(self.settings, job_id, body)

    def hold(self, job_id: str) -> None:
        """Claim the job as a worker would, and keep it until a cancel reaches it."""
        from app.services.jobs import claim

        with self._sessions()() as session:
            assert claim(session, job_id, OWNER, 60) is not None
        self.held.append(job_id)

    def get(self, path: str, key: str) -> httpx.Response:
        return self.service.get(path, headers={"X-API-Key": key})


@pytest.fixture
def here(service, settings, monkeypatch) -> InProcess:
    inprocess = InProcess(service, settings)
    monkeypatch.setattr(commands, "Client", inprocess.client)
    return inprocess


@pytest.fixture
def irc(here, lab_key, capsys):
    """irc(*argv) -> (exit status, stdout, stderr), with this lab's key and the in-process service."""

    def run(*argv: str) -> tuple[int, str, str]:
        capsys.readouterr()
        status = main([*argv, "--url", URL, "--key", lab_key])
        out = capsys.readouterr()
        return status, out.out, out.err

    return run


def _error(status: int, out: str, err: str) -> str:
    """The one line a failed command writes (and nothing on stdout)."""
    assert status == 2 and out == "", (status, out, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("irc: error: "), err
    return lines[0]


@pytest.fixture
def dataset(irc, simulated_csv, tmp_path) -> str:
    path = tmp_path / "simulated.csv"
    path.write_bytes(simulated_csv)
    status, out, err = irc("upload", str(path), "--meta", '{"name": "simulated agent"}')
    assert status == 0, err
    return out.strip()


def _fit(irc, dataset: str, *flags: str) -> str:
    status, out, err = irc("fit-remote", dataset, *CHEAP_FLAGS, "--no-report", *flags, "--wait", "--quiet")
    assert status == 0, err
    fit = err.split()[1]  # "fit <id> queued; waiting for it …"
    heading = err.splitlines()[-1]
    assert heading.startswith(f"fit {fit} of dataset {dataset} with ") and heading.endswith(", 24 trials: succeeded")
    assert "log-likelihood" in out
    return fit


@SQLITE
def test_beliefs_and_exports_of_a_fit(irc, here, lab_key, dataset, simulated, tmp_path):
    fit = _fit(irc, dataset)
    steps, trials = len(simulated["trial"]), len(set(simulated["trial"]))

    status, out, err = irc("beliefs", fit, "--out", str(tmp_path / "beliefs.csv"))
    assert status == 0, err
    assert out.strip() == str(tmp_path / "beliefs.csv")
    lines = err.strip().splitlines()
    assert lines[0] == f"beliefs of fit {fit}: queued"  # the 202 of the first request, before the job ran
    assert lines[-1].startswith(f"wrote the beliefs of fit {fit} (csv, ")
    table = pd.read_csv(tmp_path / "beliefs.csv")
    assert len(table) == steps and table["trial"].nunique() == trials and "residual_action_v" in table

    pauses = here.pauses
    status, out, err = irc("beliefs", fit, "--out", str(tmp_path / "beliefs.parquet"))  # the format from the suffix
    assert status == 0, err
    assert here.pauses == pauses and "queued" not in err  # computed once: served at once now
    assert (tmp_path / "beliefs.parquet").read_bytes()[:4] == b"PAR1"
    parquet = pd.read_parquet(tmp_path / "beliefs.parquet")
    assert parquet["believed_px"].round(9).tolist() == table["believed_px"].round(9).tolist()

    # NWB only for a dataset uploaded as NWB: the server's problem, in one line, and no file.
    line = _error(*irc("beliefs", fit, "--out", str(tmp_path / "beliefs.nwb")))
    assert "nwb not offered for this dataset" in line
    assert not (tmp_path / "beliefs.nwb").exists()
    assert _error(*irc("beliefs", UNKNOWN, "--out", str(tmp_path / "x.csv"))) == (
        "irc: error: Not found: no fit with that id"
    )
    with pytest.raises(SystemExit) as caught:
        main(["beliefs", fit, "--out", str(tmp_path / "b.xlsx"), "--format", "xlsx", "--key", lab_key])
    assert caught.value.code == 2
    assert not (tmp_path / "b.xlsx").exists()

    status, out, err = irc("export", fit, "--out", str(tmp_path / "fit.nc"))
    assert status == 0, err
    assert out.strip() == str(tmp_path / "fit.nc") and (tmp_path / "fit.nc").read_bytes()[:8] == HDF5
    assert "the InferenceData (netCDF)" in err
    az = pytest.importorskip("arviz")
    idata = az.from_netcdf(str(tmp_path / "fit.nc"))
    assert idata.log_likelihood["trials"].sizes["trial"] == trials and idata.attrs["fit_id"] == fit

    status, out, err = irc("export", fit, "--out", str(tmp_path / "trials.parquet"), "--what", "trials")
    assert status == 0, err
    per_trial = pd.read_parquet(tmp_path / "trials.parquet")
    assert len(per_trial) == trials and per_trial["steps"].sum() == steps
    assert _error(*irc("export", UNKNOWN, "--out", str(tmp_path / "none.nc"))) == (
        "irc: error: Not found: no fit with that id"
    )
    assert not (tmp_path / "none.nc").exists()


@SQLITE
def test_compare_gives_a_verdict_per_pair_and_on_held_out_trials(irc, lab_key, here, dataset):
    free = _fit(irc, dataset)
    nested = _fit(irc, dataset, "--fix", "action_cost_w=0.05")
    other = _fit(irc, dataset, "--fix", "gain_w=1.5")

    status, out, err = irc("compare", free, nested, "--json")
    assert status == 0, err
    [comparison] = json.loads(out)
    assert comparison["fits"] == [free, nested] and comparison["nested"] is True and comparison["smaller"] == "b"
    assert comparison["test"]["test"] == "likelihood-ratio" and comparison["test"]["df"] == 1
    verdict = {"a": "fit 1 explains", "b": "fit 2 explains", "neither": "neither explains"}[comparison["better"]]

    status, out, err = irc("compare", free, nested, other)
    assert status == 0, err
    lines = out.splitlines()
    assert lines[:3] == [f"fit 1: {free}", f"fit 2: {nested}", f"fit 3: {other}"]
    rows = {line.split("  ")[0]: line for line in lines[5:]}
    assert set(rows) == {"1 vs 2", "1 vs 3", "2 vs 3"}
    assert "likelihood-ratio (df 1)" in rows["1 vs 2"] and "fit 2 is nested" in rows["1 vs 2"]
    assert f"{comparison['test']['statistic']:.4g}" in rows["1 vs 2"]
    assert verdict in rows["1 vs 2"]
    assert "vuong" in rows["2 vs 3"]  # each fixes what the other fits: not nested

    assert _error(*irc("compare", free)) == "irc: error: compare needs two fits or more"
    assert _error(*irc("compare", free, nested, free)) == "irc: error: name each fit once"
    assert _error(*irc("compare", free, UNKNOWN)).startswith("irc: error: Not found: ")
    line = _error(*irc("compare", free, nested, UNKNOWN))
    assert line.startswith(f"irc: error: comparing {free} with {UNKNOWN}: Not found: ")

    # Cross-validated on the same folds, the two are compared on held-out trials too.
    assert comparison["cross_validated"] is None  # none yet
    status, out, err = irc("cross-validate", free, "--folds", "2", "--seed", "4")
    assert status == 0, err
    table = out.splitlines()
    assert table[0].split()[:2] == ["fold", "trials"] and [line.split()[:2] for line in table[1:]] == [
        ["0", "12"],
        ["1", "12"],
    ]
    lines = err.strip().splitlines()
    assert lines[0] == f"cross-validation of fit {free}: queued, 0 of 2 folds fitted"
    cv_id = lines[-1].split()[1]
    assert lines[-1].startswith(f"cross-validation {cv_id} of fit {free}: succeeded, held-out log-likelihood ")
    stored = here.get(f"/v1/cross-validations/{cv_id}", lab_key).json()["result"]
    assert len(stored["per_trial_log_likelihood"]) == 24 and stored["split_seed"] == 4
    assert stored["log_likelihood"] == pytest.approx(sum(stored["per_trial_log_likelihood"]))

    status, out, err = irc("cross-validate", nested, "--folds", "2", "--seed", "4", "--json", "--quiet")
    assert status == 0 and err.count("\n") == 1, err  # no progress lines, the closing one only
    assert json.loads(out)["status"] == "succeeded"
    status, out, err = irc("compare", free, nested)
    assert status == 0, err
    pair, row = out.splitlines()[-2:]
    assert pair.startswith("1 vs 2") and row.split("  ")[0].strip() == "" and "cross-validated (2 folds)" in row, out
    assert "predicts held-out trials better" in row or "neither predicts better" in row

    status, out, err = irc("cross-validate", free, "--folds", "3", "--no-wait")
    assert status == 0 and len(out.split()) == 1 and f"GET /v1/cross-validations/{out.strip()}" in err
    line = _error(*irc("cross-validate", free, "--folds", "25"))
    assert "folds" in line  # the server's 422 names the field
    assert _error(*irc("cross-validate", UNKNOWN)).startswith("irc: error: Not found: ")


@SQLITE
def test_a_recovery_check_of_a_fit(irc, here, lab_key, dataset, tmp_path):
    fit = _fit(irc, dataset)
    free = here.get(f"/v1/fits/{fit}", lab_key).json()["result"]["free"]

    status, out, err = irc("recovery", fit, "--replicates", "2", "--plot", str(tmp_path / "recovery.png"))
    assert status == 0, err
    table = out.splitlines()
    assert table[0].split() == ["parameter", "θ̂", "bias", "spread", "held"]
    assert sorted(line.split()[0] for line in table[1:]) == sorted(free)
    assert all(line.split()[-1].endswith("/2") for line in table[1:])
    lines = err.strip().splitlines()
    assert lines[0] == f"recovery check of fit {fit}: queued, 0 of 2 replicates fitted"
    check_id = lines[-1].split()[2]
    assert lines[-1].startswith(f"recovery check {check_id} of fit {fit}: succeeded, ")
    assert "of 2 replicates converged" in lines[-1] and str(tmp_path / "recovery.png") in lines[-1]
    assert (tmp_path / "recovery.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    stored = here.get(f"/v1/recoveries/{check_id}", lab_key).json()
    assert stored["status"] == "succeeded" and sorted(stored["result"]["per_parameter"]) == sorted(free)

    pauses = here.pauses
    status, out, err = irc("recovery", fit, "--replicates", "3", "--no-wait", "--json")
    assert status == 0, err
    queued = json.loads(out)
    assert (queued["status"], queued["fit"], queued["progress"]["replicates_total"]) == ("queued", fit, 3)
    assert here.pauses == pauses and f"GET /v1/recoveries/{queued['id']}" in err
    status, out, err = irc("recovery", fit, "--replicates", "2", "--no-wait")
    assert status == 0 and len(out.split()) == 1 and out.strip() != queued["id"]

    line = _error(*irc("recovery", fit, "--replicates", "1"))
    assert "replicates" in line  # the server's 422 names the field
    assert _error(*irc("recovery", UNKNOWN)).startswith("irc: error: Not found: ")
    assert _error(*irc("recovery", fit, "--no-wait", "--plot", str(tmp_path / "p.png"))) == (
        "irc: error: --plot needs the finished check: leave out --no-wait"
    )


def test_purge_says_what_it_would_remove_and_removes_it_with_yes(irc, here, lab_key, dataset):
    status, out, err = irc("fit-remote", dataset, *CHEAP_FLAGS)
    assert status == 0, err
    fit = out.strip()

    line = _error(*irc("purge", "fit", fit))
    assert line.startswith(f"irc: error: not purged (no --yes): it would remove for good fit {fit} (queued, of")
    assert "the dataset and its other fits stay" in line and line.endswith(". Run again with --yes to do it")
    assert here.get(f"/v1/fits/{fit}", lab_key).status_code == 200

    # A worker holds the fit: the purge cancels it, is told to wait (409, Retry-After), and asks
    # again once the worker has let go.
    here.hold(fit)
    pauses = here.pauses
    status, out, err = irc("purge", "fit", fit, "--yes")
    assert status == 0, err
    assert here.pauses == pauses + 1 and here.held == []
    assert err.strip().startswith(f"purged fit {fit} (running, of dataset {dataset})")
    assert here.get(f"/v1/fits/{fit}", lab_key).status_code == 404
    assert _error(*irc("purge", "fit", fit, "--yes")) == "irc: error: Not found: no fit with that id"

    status, out, err = irc("fit-remote", dataset, *CHEAP_FLAGS)
    assert status == 0, err
    second = out.strip()
    line = _error(*irc("purge", "dataset", dataset))
    assert f"it would remove for good dataset {dataset} ('simulated agent', 24 trials) with its 1 fit and" in line
    assert here.get(f"/v1/datasets/{dataset}", lab_key).status_code == 200
    status, out, err = irc("purge", "dataset", dataset, "--yes")
    assert status == 0, err
    assert err.strip().startswith(f"purged dataset {dataset} ('simulated agent', 24 trials) with its 1 fit")
    assert here.get(f"/v1/datasets/{dataset}", lab_key).status_code == 404
    assert here.get(f"/v1/fits/{second}", lab_key).status_code == 404

    # An id the lab cannot read: the refusal says so; with --yes, the server's 404.
    line = _error(*irc("purge", "dataset", dataset))
    assert f"dataset {dataset} if your lab has it" in line and "--yes" in line
    assert _error(*irc("purge", "dataset", dataset, "--yes")) == "irc: error: Not found: no dataset with that id"
    with pytest.raises(SystemExit) as caught:
        main(["purge", "ensemble", "x", "--yes", "--key", lab_key])
    assert caught.value.code == 2


def test_a_purge_that_keeps_waiting_gives_up_and_a_409_without_retry_after_is_the_servers():
    from app.client import ClientError, ProblemError
    from tests.app.client.stubs import Stub, problem

    busy = problem(409, "Purge waits for running jobs", "1 job(s) of it still hold a worker", jobs=["j1"])
    busy.headers["retry-after"] = "2"
    stub = Stub({("DELETE", "/v1/fits/f1"): busy, ("DELETE", "/v1/datasets/d1"): problem(409, "Conflict", "no")})
    with stub.client() as client:
        with pytest.raises(ClientError, match="fit f1 not purged after 1 s: Purge waits for running jobs: 1 job"):
            client.purge_fit("f1", timeout=1)  # the server asks for 2 s more: past the limit at once
        with pytest.raises(ProblemError, match="Conflict: no"):
            client.purge_dataset("d1")
    assert stub.paths() == ["/v1/fits/f1?purge=true", "/v1/datasets/d1?purge=true"] and stub.sleeps == []
