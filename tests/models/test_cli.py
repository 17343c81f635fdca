"""The `irc` command line of the science core (models/cli.py), as a process: simulate, train (one
network, or K members), demo and fit (a world within the ensemble's world support; the ensemble's
fields in its text output); errors are one line (the refusals of train and fit, checks before any
work, through `main` in this process). That `irc fit` refuses what an upload refuses:
tests/models/test_cli_refusals.py."""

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
    return subprocess.run(
        [sys.executable, "-m", "models.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=600
    )


def _refusal(capsys, *args) -> tuple[int, str]:
    """(exit status, stderr) of models.cli.main in this process: the refusals below are each a
    check before any work, and a process per case would cost seconds of imports for nothing
    (test_cli_errors_are_one_line runs the real process)."""
    from models.cli import main

    capsys.readouterr()
    code = main(list(args))
    return code, capsys.readouterr().err


def test_cli_simulate_writes_a_csv(tmp_path):
    out = tmp_path / "sim.csv"
    proc = _irc(
        "simulate",
        "--ensemble",
        "default",
        "--theta",
        json.dumps({"gain_v": 1.5, "goal_radius": 0.5}),
        "--world",
        json.dumps({"gain_v": 2.0}),
        "--trials",
        "7",
        "--seed",
        "4",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    assert len({r["trial"] for r in rows}) == 7


@pytest.mark.parametrize(
    "args,message",
    [
        (["--theta", "{not json"], "--theta is not valid JSON"),
        (["--theta", "[1, 2]"], "--theta must be a JSON object"),
        (["--theta", '{"gain": 1}'], "unknown θ component 'gain'"),
        (["--ensemble", "/nonexistent"], "is not an ensemble bundle"),
    ],
)
def test_cli_errors_are_one_line(tmp_path, args, message):
    proc = _irc("simulate", "--out", str(tmp_path / "x.csv"), *args)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and message in proc.stderr, proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_the_command_line_starts_without_torch():
    """`irc --help`, the service's and the lab's client commands parse their arguments without
    importing torch (2–4 s): the science commands import it when they run."""
    probe = (
        "import sys; from app.cli import main\n"
        "try:\n    main(['result', '--help'])\nexcept SystemExit:\n    pass\n"
        "assert 'torch' not in sys.modules and 'numpy' not in sys.modules, sorted(sys.modules)"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "usage: irc result" in proc.stdout


def test_cli_train_members_writes_one_ensemble_bundle_with_the_sets_checks(tmp_path):
    out = tmp_path / "ens"
    proc = _irc(
        "train",
        "--config",
        "quick",
        "--updates",
        "200",
        "--members",
        "2",
        "--workers",
        "2",
        "--seed",
        "3",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    ens = load_bundle(out)
    assert ens.size == 2 and ens.manifest["format"] == "irc-ensemble/2"
    assert [m["seed"] for m in ens.manifest["members"]] == ens.manifest["training"]["seeds"] == [3, 4]
    assert "member 1/2 trained" in proc.stderr and "member 2/2 trained" in proc.stderr
    assert "member 0 (seed 3): 200 updates" in proc.stderr and "member 1 (seed 4)" in proc.stderr
    assert "checks: every_member_performs=" in proc.stderr and "bundle of 2 members written" in proc.stderr
    assert not (tmp_path / "ens.members").exists()  # the members' own bundles and checkpoints are gone


@pytest.mark.parametrize(
    "args,message",
    [
        (["--members", "0"], "--members must be 1 to 16"),
        (["--members", "2", "--workers", "0"], "--workers must be at least 1"),
        (["--config", "nope"], "unknown training preset 'nope'; known: default, quick"),
    ],
)
def test_cli_train_refuses_bad_members(tmp_path, capsys, args, message):
    code, err = _refusal(capsys, "train", "--config", "quick", "--out", str(tmp_path / "x"), *args)
    assert code == 2 and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "x").exists()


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
    proc = _irc(
        "fit",
        str(small_csv),
        "--ensemble",
        "default",
        "--particles",
        "8",
        "--max-iterations",
        "3",
        "--optimizer",
        "adam",
        "--starts",
        "1",
        "--threads",
        "1",
        "--json",
        *fixes,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(out["estimates"]) == set(SPEC.theta_names)
    assert out["free"] == ["gain_v"] and set(out["intervals_90"]) == {"gain_v"}
    assert out["log_likelihood_se"] > 0  # from the intervals' two filters
    assert abs(out["estimates"]["gain_v"] - 1.5) < 0.3
    assert out["n_trials"] == 30 and out["ensemble"]["sha256"] == ENSEMBLE.sha256
    assert "iteration 1" in proc.stderr  # progress on stderr


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--fix", "gain_v"], "--fix expects name=value"),
        (["--fix", "gain=1"], "unknown θ component 'gain'"),
        # the default was trained under θ: any gain in the θ box, not beyond
        (["--world", '{"gain_v": 3.5}'], "world gain_v=3.5 is outside what the ensemble was trained for [1, 3]"),
        (["--world", '{"proc_noise_w": 1.2}'], "world proc_noise_w=1.2 is outside"),
        (["--world", '{"dt": 0.05}'], "the ensemble works at 0.1 s"),
        # the single network was trained in one rig
        (["--ensemble", "single", "--world", '{"gain_v": 1.6}'], "trained for world gain_v=2"),
    ],
)
def test_cli_fit_refuses_bad_options(small_csv, capsys, extra, message):
    code, err = _refusal(capsys, "fit", str(small_csv), "--max-iterations", "1", *extra)
    assert code == 2 and message in err and err.count("\n") == 1, err


def test_cli_fit_takes_a_rig_within_the_world_support_and_prints_the_ensembles_fields(tmp_path):
    """G_v = 1.6 m/s lies in the θ box the default was trained under; the text output has the motor
    noise per channel, the between-network share per parameter and the goodness of fit."""
    path = tmp_path / "rig.csv"
    simulate_dataset(ENSEMBLE, {"gain_v": 1.4}, {"gain_v": 1.6}, trials=16, seed=5).write_csv(path)
    proc = _irc(
        "fit",
        str(path),
        "--world",
        '{"gain_v": 1.6}',
        "--particles",
        "8",
        "--max-iterations",
        "2",
        "--optimizer",
        "adam",
        "--starts",
        "1",
        "--threads",
        "1",
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = proc.stdout
    assert "sigma_v = " in out and "sigma_w = " in out and "sigma_a = " in out
    assert "between networks" in out and "goodness of fit: z = " in out
    gain_v = next(line for line in out.splitlines() if line.strip().startswith("gain_v ="))
    assert gain_v.rstrip().endswith("%")  # its between-network share


def test_cli_fit_text_reads_results_without_the_ensembles_fields():
    """An older result (or one network without intervals) prints without them."""
    from models.cli import fit_text

    out = fit_text(
        {
            "estimates": {"gain_v": 1.5, "gain_w": 1.2},
            "intervals_90": {"gain_v": [1.4, 1.6]},
            "fixed": {"gain_w": 1.2},
            "sigma_a": 0.05,
            "log_likelihood": -12.5,
            "aic": 29.0,
            "bic": 31.0,
            "iterations": 3,
            "converged": True,
            "warnings": ["w"],
        }
    )
    assert "gain_v = 1.5" in out and "(fixed)" in out and "sigma_a = 0.05" in out and "warning: w" in out
    assert "sigma_v" not in out and "between networks" not in out and "goodness of fit" not in out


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
    assert (
        proc.returncode == 2
        and "Δt = 0.2 s (inferred from the t column) differs from the ensemble's Δt = 0.1 s" in proc.stderr
        and proc.stderr.count("\n") == 1
    ), proc.stderr


def test_cli_fit_names_a_bad_cell(tmp_path, small_csv):
    rows = small_csv.read_text().splitlines()
    rows[5] = rows[5].replace(rows[5].split(",")[2], "abc", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(rows) + "\n")
    proc = _irc("fit", str(bad), "--max-iterations", "1")
    assert proc.returncode == 2 and "row 6, column x" in proc.stderr, proc.stderr
