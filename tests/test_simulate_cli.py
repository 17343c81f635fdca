"""Simulated datasets (tidy contract, lab frame, θ ≠ φ) and the `irc` command line."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from models.agent.bundle import load_bundle
from models.data.simulate import COLUMNS, simulate_dataset

ENSEMBLE = load_bundle("default")
SPEC = ENSEMBLE.spec


def _per_trial(cols):
    trials = cols["trial"]
    return [np.flatnonzero(trials == k) for k in np.unique(trials)]


def test_dataset_follows_the_tidy_contract_in_the_lab_frame():
    data = simulate_dataset(ENSEMBLE, trials=40, seed=1)
    cols = data.columns
    assert tuple(cols) == COLUMNS
    dt = SPEC.world.dt
    for rows in _per_trial(cols):
        assert np.allclose(cols["t"][rows], np.arange(len(rows)) * dt)
        # Every trial starts at the lab origin facing +x; its target is elsewhere.
        assert np.allclose([cols["x"][rows[0]], cols["y"][rows[0]], cols["heading"][rows[0]]], 0.0, atol=1e-6)
        target = np.array([cols["target_x"][rows[0]], cols["target_y"][rows[0]]])
        assert 1.0 - 1e-6 <= np.linalg.norm(target) <= 4.0 + 1e-6
        # Kinematics: s_{t+1} = f(s_t, a_t) with the world's gains (motor noise is in the action).
        a_v, a_w = cols["action_v"][rows[:-1]], cols["action_w"][rows[:-1]]
        v1, w1 = cols["v"][rows[1:]], cols["w"][rows[1:]]
        assert np.allclose(v1, SPEC.world.gain_v * a_v, atol=1e-5)
        assert np.allclose(w1, SPEC.world.gain_w * a_w, atol=1e-5)
        h1 = cols["heading"][rows[1:]]
        assert np.allclose(cols["x"][rows[1:]], cols["x"][rows[:-1]] + v1 * np.cos(h1) * dt, atol=1e-4)
    assert np.abs(cols["action_v"]).max() <= 1 and np.abs(cols["action_w"]).max() <= 1
    # A stopped trial's last row is its stop action.
    for rows, stopped in zip(_per_trial(cols), data.stopped):
        last = np.hypot(cols["action_v"][rows[-1]], cols["action_w"][rows[-1]])
        assert (last <= SPEC.stop_threshold) == stopped


def test_an_agent_believing_a_lower_gain_travels_farther():
    # θ ≠ φ: an agent that thinks it is slower than it is overshoots (the paper's key case).
    slow = simulate_dataset(ENSEMBLE, {"gain_v": 0.7 * SPEC.world.gain_v}, trials=200, seed=2)
    true = simulate_dataset(ENSEMBLE, {}, trials=200, seed=2)

    def progress(d):
        c = d.columns
        ends = [rows[-1] for rows in _per_trial(c)]
        tx, ty = c["target_x"][ends], c["target_y"][ends]
        return np.mean((c["x"][ends] * tx + c["y"][ends] * ty) / (tx ** 2 + ty ** 2))

    assert progress(slow) > progress(true) + 0.15


def test_motor_noise_makes_actions_vary():
    quiet = simulate_dataset(ENSEMBLE, trials=5, seed=3, action_noise=0.0)
    noisy = simulate_dataset(ENSEMBLE, trials=5, seed=3, action_noise=0.05)
    n = min(len(quiet.columns["action_v"]), len(noisy.columns["action_v"]))
    assert not np.allclose(quiet.columns["action_v"][:n], noisy.columns["action_v"][:n])


def test_bad_theta_and_world_are_refused():
    with pytest.raises(ValueError, match="outside the prior box"):
        simulate_dataset(ENSEMBLE, {"gain_v": 100.0}, trials=2)
    with pytest.raises(ValueError, match="unknown world parameter"):
        simulate_dataset(ENSEMBLE, {}, {"speed": 1.0}, trials=2)
    with pytest.raises(ValueError, match="differs from the ensemble's"):
        simulate_dataset(ENSEMBLE, {}, {"dt": 0.05}, trials=2)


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
    assert proc.returncode == 2 and "Δt from the t column is 0.2 s" in proc.stderr, proc.stderr


def test_cli_fit_names_a_bad_cell(tmp_path, small_csv):
    rows = small_csv.read_text().splitlines()
    rows[5] = rows[5].replace(rows[5].split(",")[2], "abc", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(rows) + "\n")
    proc = _irc("fit", str(bad), "--max-iterations", "1")
    assert proc.returncode == 2 and "row 6, column x" in proc.stderr, proc.stderr
