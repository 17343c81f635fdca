"""The client and its commands against a real `irc serve` process (embedded: SQLite, the filesystem
broker and its own worker), as a lab would use them: upload a simulated dataset, fit it with cheap
options, wait, read the result, download the report; the server's problems as ProblemError and as
one line with exit status 2; and the example script of docs/examples."""

from __future__ import annotations

import io
import json
import os
import runpy
import subprocess
from pathlib import Path

import pytest

from app.client import Client, FitBar, ProblemError
from tests.helpers.api import free_port
from tests.helpers.processes import IRC, stop_server, until

pytestmark = pytest.mark.integration  # a real server process with its worker

ROOT = Path(__file__).resolve().parents[3]
# The service's machinery, not the science: few particles, one EM iteration, no refinement.
CHEAP = {"particles": 8, "max_iterations": 1, "seed": 5, "refine_iterations": 0, "optimizer": "adam", "starts": 1}
CHEAP_FLAGS = [
    "--particles",
    "8",
    "--max-iterations",
    "1",
    "--seed",
    "6",
    "--optimizer",
    "adam",
    "--starts",
    "1",
    "--options",
    '{"refine_iterations": 0}',
]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """`irc serve` on a free port with a fresh home, and a lab key: (url, key, env for `irc` commands)."""
    home = tmp_path_factory.mktemp("client-server")
    port = free_port()
    env = {
        **os.environ,
        "IRC_HOME": str(home / "var"),
        "IRC_PORT": str(port),
        "IRC_TORCH_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "IRC_LEASE_SECONDS": "30",
        "IRC_HEARTBEAT_SECONDS": "1",
    }
    for name in ("IRC_DATABASE_URL", "IRC_BROKER_URL", "IRC_URL", "IRC_API_KEY"):
        env.pop(name, None)
    log = home / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([IRC, "serve"], env=env, stdout=out, stderr=subprocess.STDOUT, cwd=home)
    try:
        until(lambda: "Uvicorn running" in log.read_text() or proc.poll() is not None, 120, "the server", log)
        assert proc.poll() is None, log.read_text()[-3000:]
        keys = subprocess.run(
            [IRC, "keys", "create", "--lab", "client-lab"],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            cwd=home,
        )
        assert keys.returncode == 0, keys.stderr
        url, key = f"http://127.0.0.1:{port}", keys.stdout.strip().splitlines()[-1]
        yield url, key, {**env, "IRC_URL": url, "IRC_API_KEY": key}, log
    finally:
        stop_server(proc, log)


@pytest.fixture(scope="module")
def trials_file(tmp_path_factory, simulated_csv):
    path = tmp_path_factory.mktemp("client-data") / "simulated.csv"
    path.write_bytes(simulated_csv)
    return path


@pytest.fixture(scope="module")
def fitted(server, trials_file):
    """The simulated dataset uploaded and fitted (with its report) through the client."""
    url, key, _, log = server
    bar = io.StringIO()
    with Client(url, key) as client:
        dataset = client.upload(trials_file, {"name": "simulated agent"})
        fit = client.fit(dataset, **CHEAP)
        try:
            done = client.wait(fit, progress=FitBar(bar), timeout=300)
        except Exception:
            print(log.read_text()[-3000:])
            raise
    return dataset, fit, done, bar.getvalue()


def irc(server, *argv: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([IRC, *argv], env=server[2], capture_output=True, text=True, timeout=timeout)


def test_upload_fit_wait_and_result_through_the_client(server, fitted, trials_file):
    url, key, _, _ = server
    dataset, fit, done, bar = fitted
    assert dataset.created and dataset.n_trials == 24 and dataset.name == "simulated agent"
    assert fit.status == "queued" and fit.options["particles"] == 8
    assert done.succeeded and done.id == fit.id and done.finished_at is not None
    lines = bar.splitlines()
    assert lines[0] == f"fit {fit.id}: queued" or lines[0].startswith(f"fit {fit.id}: starting")
    assert lines[-1] == f"fit {fit.id}: succeeded" and len(lines) >= 2
    with Client(url, key) as client:
        again = client.upload(trials_file)
        assert not again.created and again.id == dataset.id
        result = client.result(fit)
        assert set(result.estimates) >= {"gain_v", "goal_radius"} and result.n_trials == 24
        assert all(isinstance(v, tuple) and len(v) == 2 for v in result.intervals_90.values())
        assert result.log_likelihood is not None and result.log_likelihood_se is not None
        assert result.units["gain_v"] == "m/s" and result.figures
        assert "gain_v" in result.table() and "90 % interval" in result.table()
        side = client.side_by_side([fit])
        assert side.rows[0]["fit"] == fit.id and "gain_v" in side.parameters
        assert [f.id for f in client.fits(dataset=dataset)] == [fit.id]


def test_report_and_figures_through_the_client(server, fitted, tmp_path):
    url, key, _, _ = server
    _, fit, _, _ = fitted
    with Client(url, key) as client:
        page = client.report(fit, tmp_path / "report.html", figures=True)
        assert client.report_data(fit)["meta"]["figures"]
    html = page.read_text()
    assert "<html" in html.lower() and "data:image/png;base64," in html
    figures = sorted((tmp_path / "report_figures").iterdir())
    assert {p.stem for p in figures} >= {"estimates", "convergence"}
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in figures)


def test_beliefs_through_the_client(server, fitted):
    """The server's worker computes the table on the first request (the client polls its 202),
    then serves it from its store: one row per recorded step, in either format."""
    pytest.importorskip("pandas")
    url, key, _, log = server
    dataset, fit, _, _ = fitted
    with Client(url, key, max_poll_interval=1.0) as client:
        try:
            table = client.beliefs(fit, timeout=300)
        except Exception:
            print(log.read_text()[-3000:])
            raise
        text = client.beliefs(fit, format="csv")
    assert len(table) == dataset.n_steps and table["trial"].nunique() == dataset.n_trials
    assert list(text.columns) == list(table.columns) and "residual_action_v" in table.columns
    assert text["believed_px"].round(9).tolist() == table["believed_px"].round(9).tolist()


def test_a_recovery_check_through_the_client(server, fitted, tmp_path):
    """Two replicates simulated at θ̂ with the dataset's trials, each fitted by the server's worker as
    its own job with the fit's options, then joined: bias, spread and coverage per free parameter,
    and the figure."""
    url, key, _, log = server
    _, fit, done, _ = fitted
    with Client(url, key, max_poll_interval=1.0) as client:
        try:
            check = client.recovery(fit, replicates=2, timeout=600)
        except Exception:
            print(log.read_text()[-3000:])
            raise
        plot = client.recovery_plot(check, tmp_path / "recovery.png")
    assert check.status == "succeeded" and check.fit == fit.id
    assert done.result is not None
    assert set(check.per_parameter) == set(done.result.free)
    assert all(p["truth"] == pytest.approx(done.result.estimates[name]) for name, p in check.per_parameter.items())
    assert check.result is not None and [f["replicate"] for f in check.result["fits"]] == [0, 1]
    assert check.progress is not None and check.progress["replicates_done"] == 2
    assert "gain_v" in check.table() and plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_commands_upload_fit_wait_result_and_report(server, fitted, trials_file, tmp_path):
    dataset, reported, _, _ = fitted
    up = irc(server, "upload", str(trials_file), "--meta", '{"name": "simulated agent"}')
    assert up.returncode == 0, up.stderr
    assert up.stdout.strip() == dataset.id and "uploaded before" in up.stderr

    run = irc(server, "fit-remote", dataset.id, *CHEAP_FLAGS, "--no-report", "--wait")
    assert run.returncode == 0, run.stderr
    fit_id = run.stderr.split()[1]
    assert run.stdout.splitlines()[0].split()[:3] == ["parameter", "estimate", "90"]
    assert any(line.startswith("gain_v ") for line in run.stdout.splitlines())
    assert f"fit {fit_id}: succeeded" in run.stderr and "log-likelihood" in run.stdout

    as_json = irc(server, "result", fit_id, "--json")
    assert as_json.returncode == 0, as_json.stderr
    result = json.loads(as_json.stdout)
    assert result["n_trials"] == 24 and set(result["estimates"]) >= {"gain_v"}
    table = irc(server, "result", fit_id, "--url", server[0], "--key", server[1])
    assert table.returncode == 0 and f"{result['estimates']['gain_v']:.4g}" in table.stdout
    assert f"fit {fit_id} of dataset {dataset.id}" in table.stderr

    queued = irc(server, "fit-remote", dataset.id, *CHEAP_FLAGS, "--no-report", "--fix", "action_cost_w=0.05")
    assert queued.returncode == 0, queued.stderr
    assert len(queued.stdout.split()) == 1 and queued.stdout.strip() != fit_id  # the new fit's id alone

    out = tmp_path / "cli-report.html"
    report = irc(server, "report", reported.id, "--out", str(out))
    assert report.returncode == 0, report.stderr
    assert report.stdout.strip() == str(out) and "<html" in out.read_text().lower()
    none = irc(server, "report", fit_id, "--out", str(tmp_path / "none.html"))
    assert none.returncode == 2 and none.stderr.strip().splitlines() == [
        "irc: error: Report unavailable: this fit has no report"
    ]
    assert not (tmp_path / "none.html").exists()


def _bad_csv(trials_file: Path, tmp_path: Path) -> Path:
    lines = trials_file.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[5].split(",")
    cells[header.index("action_v")] = "1.7"  # joystick actions are within [-1, 1]
    lines[5] = ",".join(cells)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    return bad


def test_a_bad_upload_is_the_servers_problem(server, trials_file, tmp_path):
    url, key, _, _ = server
    bad = _bad_csv(trials_file, tmp_path)
    with Client(url, key) as client, pytest.raises(ProblemError) as caught:
        client.upload(bad)
    e = caught.value
    assert e.status == 422 and e.title and "1.7" in e.detail
    assert e.extra["row"] == 6 and e.extra["column"] == "action_v"
    run = irc(server, "upload", str(bad))
    assert run.returncode == 2 and run.stdout == ""
    assert run.stderr.strip().splitlines() == [f"irc: error: {e.title}: {e.detail}"]


def test_a_refused_fit_names_the_field(server, fitted):
    url, key, _, _ = server
    dataset = fitted[0]
    with Client(url, key) as client, pytest.raises(ProblemError) as caught:
        client.fit(dataset, fixed={"no_such_parameter": 1.0})
    assert caught.value.status == 422 and "no_such_parameter" in str(caught.value)
    assert caught.value.field is not None
    with Client(url, key) as client, pytest.raises(ProblemError) as caught:
        client.get_fit("0" * 32)
    assert (caught.value.status, str(caught.value)) == (404, "Not found: no fit with that id")


def test_a_wrong_key_is_401(server):
    url, _, _, _ = server
    with Client(url, "irc_0123456789abcdef_wrong") as client, pytest.raises(ProblemError) as caught:
        client.datasets()
    assert caught.value.status == 401 and caught.value.title == "Unauthorized"
    run = irc(server, "result", "f1", "--key", "irc_0123456789abcdef_wrong")
    assert run.returncode == 2
    assert run.stderr.strip().splitlines() == [f"irc: error: Unauthorized: {caught.value.detail}"]


def test_the_example_script_runs_against_the_server(server, tmp_path, capsys):
    url, key, _, _ = server
    example = runpy.run_path(str(ROOT / "docs" / "examples" / "fit_a_dataset.py"), run_name="example")
    result = example["main"](
        url, key, trials=12, report_path=str(tmp_path / "example.html"), **{**CHEAP, "seed": 7, "report": False}
    )
    out = capsys.readouterr().out
    assert "dataset " in out and "gain_v" in out and "simulated with gain_v = 1.4" in out
    assert result.n_trials == 12 and result.estimates["gain_v"] is not None
    assert not (tmp_path / "example.html").exists()  # a fit without a report: none to write
