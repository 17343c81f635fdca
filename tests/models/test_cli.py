"""The `irc` command line of the science core (models/cli.py), as a process: simulate, train, demo and
fit; errors are one line. That `irc fit` refuses what an upload refuses: tests/models/test_cli_refusals.py."""

import csv
import json
import subprocess
import sys

import pytest

from models.agent.bundle import load_bundle
from models.data.simulate import COLUMNS, simulate_dataset

ENSEMBLE = load_bundle("default")
SPEC = ENSEMBLE.spec

pytestmark = pytest.mark.integration  # `irc` in its own process


def _irc(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "models.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600)


def test_cli_simulate_writes_a_csv(tmp_path):
    out = tmp_path / "sim.csv"
    proc = _irc("simulate", "--ensemble", "default", "--theta", json.dumps({"gain_v": 1.5, "goal_radius": 0.5}),
                "--world", json.dumps({"gain_v": 2.0}), "--trials", "7", "--seed", "4", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    assert len({r["trial"] for r in rows}) == 7


@pytest.mark.parametrize("args,message", [
    (["--theta", "{not json"], "--theta is not valid JSON"),
    (["--theta", "[1, 2]"], "--theta must be a JSON object"),
    (["--theta", '{"gain": 1}'], "unknown θ component 'gain'"),
    (["--ensemble", "/nonexistent"], "is not an ensemble bundle"),
])
def test_cli_errors_are_one_line(tmp_path, args, message):
    proc = _irc("simulate", "--out", str(tmp_path / "x.csv"), *args)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and message in proc.stderr, proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_cli_train_quick_writes_a_loadable_bundle_with_metrics(tmp_path):
    out = tmp_path / "ens"
    proc = _irc("train", "--config", "quick", "--updates", "1200", "--out", str(out), "--seed", "1", "--threads", "1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    ens = load_bundle(out)
    metrics = ens.manifest["metrics"]
    assert set(metrics["sensitivity"]) == set(SPEC.theta_names)
    assert {"centre", "prior"} <= set(metrics["performance"])
    assert metrics["training"]["updates"] == ens.manifest["training"]["total_updates"] == 1200
    assert "checks" in metrics


def test_demo_summarises_the_shipped_ensemble():
    proc = _irc("demo", "--trials", "20")
    assert proc.returncode == 0, proc.stderr
    assert "believing a 30% lower forward gain" in proc.stdout and "quality checks" in proc.stdout


@pytest.fixture(scope="module")
def small_csv(tmp_path_factory):
    path = tmp_path_factory.mktemp("fit") / "agent.csv"
    simulate_dataset(ENSEMBLE, {"gain_v": 1.5}, trials=30, seed=8).write_csv(path)
    return path


def test_cli_fit_prints_named_estimates_as_json(small_csv):
    fixes = [f"--fix={k}={v}" for k, v in SPEC.theta_dict(SPEC.theta_centre()).items() if k != "gain_v"]
    proc = _irc("fit", str(small_csv), "--ensemble", "default", "--particles", "8", "--max-iterations", "3",
                "--optimizer", "adam", "--starts", "1", "--threads", "1", "--json", *fixes)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(out["estimates"]) == set(SPEC.theta_names)
    assert out["free"] == ["gain_v"] and set(out["intervals_90"]) == {"gain_v"}
    assert out["log_likelihood_se"] > 0  # from the intervals' two filters
    assert abs(out["estimates"]["gain_v"] - 1.5) < 0.3
    assert out["n_trials"] == 30 and out["ensemble"]["sha256"] == ENSEMBLE.sha256
    assert "iteration 1" in proc.stderr  # progress on stderr


@pytest.mark.parametrize("extra,message", [
    (["--fix", "gain_v"], "--fix expects name=value"),
    (["--fix", "gain=1"], "unknown θ component 'gain'"),
    (["--world", '{"gain_v": 3.0}'], "trained for world gain_v=2"),
])
def test_cli_fit_refuses_bad_options(small_csv, extra, message):
    proc = _irc("fit", str(small_csv), "--max-iterations", "1", *extra)
    assert proc.returncode == 2 and message in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr


def test_cli_fit_refuses_a_dataset_at_another_time_step(small_csv, tmp_path):
    rows = small_csv.read_text().splitlines()
    header = rows[0].split(",")
    t = header.index("t")
    out = [rows[0]]
    for r in rows[1:]:
        cells = r.split(",")
        cells[t] = str(float(cells[t]) * 2)
        out.append(",".join(cells))
    bad = tmp_path / "slow.csv"
    bad.write_text("\n".join(out) + "\n")
    proc = _irc("fit", str(bad), "--max-iterations", "1")
    assert proc.returncode == 2 and "Δt = 0.2 s (inferred from the t column) differs from the ensemble's Δt = 0.1 s" \
        in proc.stderr and proc.stderr.count("\n") == 1, proc.stderr


def test_cli_fit_names_a_bad_cell(tmp_path, small_csv):
    rows = small_csv.read_text().splitlines()
    rows[5] = rows[5].replace(rows[5].split(",")[2], "abc", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(rows) + "\n")
    proc = _irc("fit", str(bad), "--max-iterations", "1")
    assert proc.returncode == 2 and "row 6, column x" in proc.stderr, proc.stderr
