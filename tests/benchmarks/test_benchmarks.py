"""Benchmarks run and print one JSON object on their last line."""

import json
import math
import os
import subprocess
import sys

import pytest
import torch

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_training_benchmark_quick_shows_learning():
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.training", "--quick", "--threads", "1"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["benchmark"] == "training" and report["updates"] > 0 and report["env_steps"] > 0
    assert report["learning_happened"] and report["trained_return"] > report["untrained_return"]


def _last_json(args):
    proc = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_likelihood_benchmark_quick_reports_both_sizes():
    report = _last_json(["benchmarks.likelihood", "--quick", "--threads", "1"])
    sizes = {(s["N"], s["T"], s["L"]): s for s in report["sizes"]}
    assert set(sizes) == {(500, 15, 50), (100, 15, 10)}
    assert all(s["seconds_per_step"] > 0 and s["particle_steps_per_s"] > 0 for s in sizes.values())
    assert report["peak_rss_mb"] > 0


def test_recovery_benchmark_quick_reports_every_parameter():
    report = _last_json(["benchmarks.recovery", "--quick", "--agents", "1", "--threads", "1"])
    assert report["fitting_ensemble"]["networks"] == 4 and report["heldout_networks"]
    assert not set(report["fitting_ensemble"]["seeds"]) & {h["seed"] for h in report["heldout_networks"]}
    for condition in ("self", "heldout-network"):
        per = report[condition]["per_parameter"]
        assert len(per) == 9 and all(0 <= v["coverage_90"] <= 1 for v in per.values())
        assert report[condition]["fits_done"] == 1 and report[condition]["wall_s_per_fit"] > 0
    fit = report["heldout-network"]["fits"][0]
    assert 0 <= fit["policy_disagreement"]["steps_over_2_sigma_a"] <= 1 and fit["simulator"].startswith("held-out seed")
    assert fit["between_network"]["members"] == 4 and set(fit["motor_noise"]) == {"action_v", "action_w"}
    assert report["self"]["fits"][0]["simulator"].startswith("member seed")


def test_policy_disagreement_is_zero_for_one_ensemble_and_not_for_two():
    from benchmarks import recovery
    from models.agent.bundle import load_bundle

    shipped, other = load_bundle("default"), load_bundle(recovery.HELDOUT[0])
    theta = shipped.spec.theta_centre()
    same = recovery.policy_disagreement(shipped, shipped, theta, 10, 0, 0.05)
    assert same["median_abs_difference"] == {"linear": 0.0, "angular": 0.0} and same["steps_over_2_sigma_a"] == 0
    apart = recovery.policy_disagreement(shipped, other, theta, 10, 0, 0.05)
    assert apart["steps"] > 10 and max(apart["median_abs_difference"].values()) > 0


def test_recovery_summary_of_a_stopped_run(tmp_path, capsys):
    """The per-fit lines of a run stopped early are summarised the same way as a finished run."""
    from benchmarks import recovery
    from models.task.spec import default_spec

    spec = default_spec()
    lines = []
    for k, scale in enumerate((1.0, 1.1, 0.95)):
        truth = spec.theta_dict(spec.sample_theta((), torch.Generator().manual_seed(k)))
        estimate = {n: v * scale for n, v in truth.items()}
        intervals = {n: (v * 0.98, v * 1.02) for n, v in estimate.items()}
        # SE 0.01 in the fit scale: absolute for the gains, relative for the (log-scale) noise stds
        std_errors = {n: 0.01 for n in estimate}
        lines.append(
            json.dumps(
                {
                    "agent": k + 1,
                    "truth": truth,
                    "estimate": estimate,
                    "intervals": intervals,
                    "std_errors": std_errors,
                    "iterations": 5,
                    "converged": k > 0,
                    "sensory_check": {"switched": k == 2},
                    "wall_s": 10.0 + k,
                }
            )
        )
    log = tmp_path / "stderr.log"
    log.write_text("agent progress that is not JSON\n" + "\n".join(lines) + "\n")
    report = recovery.main(["--summarise", str(log)])
    assert json.loads(capsys.readouterr().out.splitlines()[-1]) == json.loads(json.dumps(report))
    gain = report["per_parameter"]["gain_v"]
    assert report["fits_done"] == 3 and report["wall_s_per_fit"] == 11.0
    assert gain["coverage_90"] == 1 / 3  # only the exact estimate's interval holds the truth
    assert gain["coverage_90_converged"] == 0.0  # and that fit did not converge
    assert report["converged"] == 2 and report["sensory_check_switched"] == 1
    assert gain["median_relative_error"] == pytest.approx(0.05)
    # |θ̂ − θ| / SE: gain_v is linear (its SE absolute), obs_noise_v log-scale (its SE relative)
    fits = [json.loads(x) for x in lines]
    z_gain = sorted(abs(f["estimate"]["gain_v"] - f["truth"]["gain_v"]) / 0.01 for f in fits)
    assert gain["median_abs_z"] == pytest.approx(z_gain[1])
    assert gain["median_relative_std_error"] == pytest.approx(sorted(0.01 / f["estimate"]["gain_v"] for f in fits)[1])
    noise = report["per_parameter"]["obs_noise_v"]
    assert noise["median_abs_z"] == pytest.approx(-math.log(0.95) / 0.01)  # of 0, ln 1.1, -ln 0.95
    assert noise["median_relative_std_error"] == pytest.approx(0.01)


def test_reproducibility_pairs_the_two_fitters_by_agent():
    """Two slices' logs summarised together list the agents out of step (agent 3's first fit done,
    its second not): each agent is compared with itself, and an agent fitted once is left out."""
    from benchmarks import recovery
    from models.task.spec import default_spec

    spec = default_spec()
    truth = spec.theta_dict(spec.sample_theta((), torch.Generator().manual_seed(0)))

    def fit_of(agent: int, gain_v: float) -> dict:
        return {"agent": agent, "estimate": {**truth, "gain_v": gain_v}, "std_errors": {n: 0.1 for n in truth}}

    first = [fit_of(1, 1.0), fit_of(3, 5.0), fit_of(2, 1.0)]
    second = [fit_of(2, 1.1), fit_of(1, 1.2)]
    out = recovery.reproducibility(spec, first, second)["gain_v"]
    # agent 1: 0.2 / √0.02 ≈ 1.41, agent 2: 0.1 / √0.02 ≈ 0.71; agent 3 (5.0, once) is not a pair
    assert out["agents"] == 2 and out["within_1"] == 1
    assert out["median_combined_se"] == pytest.approx((0.2 + 0.1) / 2 / math.sqrt(0.02))


def test_member_fits_pool_by_rubins_rules_and_compare_with_the_one_step_spread():
    """pooled_member_fits, by hand on one parameter of two agents: the members' refitted spread
    against the ensemble's one-step variance, and the pooled and swapped-spread intervals."""
    from benchmarks import recovery
    from models.task.spec import default_spec

    spec = default_spec()
    truth = spec.theta_dict(spec.theta_centre())

    def fit_of(agent, fitter, gain_v, se, onestep=None):
        fit = {"agent": agent, "fitter": fitter, "truth": truth, "wall_s": 10.0}
        fit["estimate"] = {**truth, "gain_v": gain_v}
        fit["std_errors"] = {"gain_v": se}
        fit["intervals"] = {"gain_v": [gain_v - 1.645 * se, gain_v + 1.645 * se]}
        if onestep is not None:
            fit["between_network"] = {"members": 4, "errors": {"gain_v": onestep}}
        return fit

    g = truth["gain_v"]
    # Agent 1: members at g ± 0.1, ± 0.3 (var 0.2/3 · … ), the ensemble's one-step spread tiny: the
    # ensemble's own interval (se 0.05) misses its estimate g + 0.2, the refitted spread covers it.
    members1 = [fit_of(1, k, g + d, 0.01) for k, d in enumerate((-0.3, -0.1, 0.1, 0.3))]
    # Agent 2: members far off the truth on one side, spread small: the pooled interval misses.
    members2 = [fit_of(2, k, g + 1.0 + d, 0.01) for k, d in enumerate((-0.01, 0.0, 0.0, 0.01))]
    ensemble = [fit_of(1, 0, g + 0.2, 0.05, onestep=0.04), fit_of(2, 0, g + 1.0, 0.05, onestep=0.04)]
    assert recovery.pooled_member_fits(spec, ensemble, members1[:3])["agents_complete"] == []  # 3 of 4 members
    out = recovery.pooled_member_fits(spec, ensemble, members1 + members2[:3])  # agent 2 incomplete
    assert out["agents_complete"] == [1] and out["members"] == 4
    gain = out["per_parameter"]["gain_v"]
    between = 1.25 * torch.tensor([-0.3, -0.1, 0.1, 0.3], dtype=torch.float64).var().item()
    assert gain["between_variance_ratio"] == pytest.approx(between / 0.04**2)
    assert gain["coverage_90_pooled"] == 1.0 and gain["coverage_90_ensemble_with_refit_spread"] == 1.0
    assert gain["median_abs_z_pooled"] == pytest.approx(0.0, abs=1e-9)
    assert out["per_parameter"]["goal_radius"]["agents"] == 0  # no standard error: left out

    out = recovery.pooled_member_fits(spec, ensemble, members1 + members2)
    gain = out["per_parameter"]["gain_v"]
    assert out["agents_complete"] == [1, 2] and gain["coverage_90_pooled"] == 0.5
    assert gain["coverage_90_ensemble_with_refit_spread"] == 0.5
    assert (out["intervals"], out["held_pooled"]) == (2, 1)
    # What the coverage costs: the ensemble's own interval and the one with the refitted spread as
    # shares of the prior box (gain_v is uniform on it).
    component = spec.theta[spec.index("gain_v")]
    assert not component.log
    box = component.high - component.low
    assert gain["median_width_of_box_ensemble"] == pytest.approx(2 * 1.645 * 0.05 / box)
    assert out["median_width_of_box_ensemble"] == gain["median_width_of_box_ensemble"]
    widest = gain["median_width_of_box_ensemble_with_refit_spread"]
    assert gain["median_width_of_box_ensemble"] < widest <= 1.0

    # Member refits have no intervals of their own: the spread and the ensemble's interval with it
    # are measured, the pooled interval is not.
    refits = [{k: v for k, v in m.items() if k != "std_errors"} for m in members1]
    out = recovery.pooled_member_fits(spec, ensemble, refits)
    gain = out["per_parameter"]["gain_v"]
    assert gain["between_variance_ratio"] == pytest.approx(between / 0.04**2)
    assert gain["coverage_90_pooled"] is None and out["held_pooled"] is None
    assert gain["coverage_90_ensemble_with_refit_spread"] == 1.0


def test_member_fits_start_each_member_at_the_ensembles_estimate(monkeypatch):
    """run_condition with starts: every fitter's fit of agent k starts at starts[k] with one start;
    an agent without a start is not fitted."""
    from benchmarks import recovery
    from models.agent.bundle import load_bundle
    from models.inference import FitOptions

    ens = load_bundle("default")
    members = [ens.member(k) for k in range(ens.size)]
    seen = []
    fake = _recording_fit(ens, [])

    def fit(ensemble, data, options):
        which = next((k for k, m in enumerate(members) if m.actor is ensemble.actor), None)
        seen.append((which, options.seed, options.start, options.starts))
        result = fake(ensemble, data, options)
        if ensemble.size > 1:  # an ensemble's fit reports its K networks
            result.between_network = {"members": ensemble.size, "errors": {}, "share": {}}
        return result

    monkeypatch.setattr(recovery, "fit", fit)
    start = {"gain_v": 2.5}
    out = recovery.run_condition(members, [ens], ens.spec, 2, 4, FitOptions(), 7, 0.05, starts={2: {"start": start}})
    assert seen == [(k, 7001, start, 1) for k in range(4)]
    assert [f["agent"] for f in out["fits"]] == [2] and len(out["later_fitters_fits"]) == 3

    # The command: the ensemble's held-out fit first, then each member from its estimate.
    seen.clear()
    monkeypatch.setattr(recovery, "load_bundle", lambda ref: ens if ref == "default" else load_bundle(ref))
    report = recovery.main(["--conditions", "member-fits", "--agents", "1", "--trials", "4", "--curve", "none"])
    centre = ens.spec.theta_dict(ens.spec.theta_centre())
    assert seen[0][:2] == (None, 1000) and seen[0][3] == FitOptions().starts  # the ensemble's own fit
    assert seen[1:] == [(k, 1000, centre, 1) for k in range(4)]
    assert report["member-fits"]["agents_complete"] == [1] and report["member-fits"]["members"] == 4

    # member-refits: the ensemble K times, fit j under member j with the ensemble's spread, from the
    # ensemble's estimate and motor noise, without intervals.
    refits = []

    def fit_under(ensemble, data, options, member=None):
        refits.append((member, options.start, options.starts, options.tuning.sigma_a_start, options.uncertainty))
        return fit(ensemble, data, options)

    monkeypatch.setattr(recovery, "fit", fit_under)
    report = recovery.main(["--conditions", "member-refits", "--agents", "1", "--trials", "4", "--curve", "none"])
    assert refits[0][0] is None and refits[0][4] is True  # the ensemble's own fit
    assert refits[1:] == [(k, centre, 1, (0.05, 0.05), False) for k in range(4)]
    assert report["member-refits"]["agents_complete"] == [1]


def test_recovery_refuses_networks_of_another_recipe(capsys):
    """The held-out networks are draws of the default's recipe; the shipped disjoint ensemble has a
    wider actor, so reproducibility refuses it (its pairs would measure two recipes' difference)."""
    from benchmarks import recovery
    from models.agent.bundle import load_bundle
    from models.agent.training import recipe_differences

    default = load_bundle("default").manifest
    assert all(recipe_differences(default, load_bundle(p).manifest) == [] for p in recovery.HELDOUT)
    with pytest.raises(SystemExit):
        recovery.main(["--conditions", "reproducibility", "--agents", "1", "--curve", "none"])
    assert "not of the fitter's recipe (architecture, training.actor_hidden differ)" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        recovery.main(["--conditions", "heldout-network", "--heldout", recovery.SECOND.as_posix(), "--agents", "1"])
    assert "firefly-disjoint is not of the fitter's recipe" in capsys.readouterr().err


def test_truth_likelihood_tells_a_missed_basin_from_a_moved_maximum():
    """benchmarks.truth_likelihood remakes a recovery fit's data and scores it at the truth and the
    estimate: an estimate far from the truth scores much lower (the search missed), the truth
    against itself differs by its Monte Carlo error only; summarise splits the intervals so."""
    from benchmarks import recovery, truth_likelihood
    from models.agent.bundle import load_bundle

    ens = load_bundle("default")
    heldout = [load_bundle(p) for p in recovery.HELDOUT]
    gen = torch.Generator().manual_seed(13)
    truths = [ens.spec.theta_dict(ens.spec.sample_theta((), gen)) for _ in range(2)]

    def line(agent, estimate):
        return {
            "condition": "heldout-network", "seed": 13, "trials": 6, "agent": agent, "fitter": 0,
            "fitter_sha256": ens.sha256[:12], "truth": truths[agent - 1], "estimate": estimate,
            "motor_noise": {"action_v": 0.05, "action_w": 0.05}, "log_likelihood": 0.0,
            "intervals": {"gain_v": [0.0, 9.0], "goal_radius": [0.0, 0.1]},
        }  # fmt: skip

    far = line(2, {**truths[1], "gain_v": 1.0 if truths[1]["gain_v"] > 2 else 3.0})
    missed = truth_likelihood.at_truth_and_estimate(ens, heldout, far, particles=16)
    assert missed["truth_minus_estimate"] > 3 * missed["monte_carlo_se"] > 0
    same = truth_likelihood.at_truth_and_estimate(ens, heldout, line(1, truths[0]), particles=16)
    assert abs(same["truth_minus_estimate"]) <= 4 * same["monte_carlo_se"]
    # the data are remade with the motor noise the log says they were made with (0.05 if it says none)
    noisier = truth_likelihood.at_truth_and_estimate(ens, heldout, {**line(1, truths[0]), "action_noise": 0.3}, 16)
    assert noisier["log_likelihood_at_truth"] < same["log_likelihood_at_truth"] - 10
    out = truth_likelihood.summarise([{"agent": 1, **same}, {"agent": 2, **missed}], {1: line(1, {}), 2: far})
    assert out["search_missed"] == [2] and out["intervals_held_where_search_missed"] == [1, 2]
    assert out["intervals_held_elsewhere"] == [1, 2]
    with pytest.raises(ValueError, match="not the log's truth"):
        truth_likelihood.at_truth_and_estimate(ens, heldout, {**far, "seed": 14}, particles=16)


def _recording_fit(ens, fitted: list):
    """A stand-in for models.inference.fit that records (seed, actions) and returns the prior's centre."""
    from types import SimpleNamespace

    centre = ens.spec.theta_dict(ens.spec.theta_centre())

    def fake_fit(ensemble, data, options):
        fitted.append((options.seed, data.actions.clone()))
        return SimpleNamespace(
            theta=centre,
            sigma_a=0.05,
            motor_noise={"action_v": 0.05, "action_w": 0.05},
            intervals={},
            std_errors={},
            monte_carlo_errors={},
            off_maximum_errors={},
            between_network=None,
            goodness_of_fit=None,
            warnings=[],
            iterations=1,
            converged=True,
            log_likelihood=0.0,
            sensory_check=None,
            trace=[],
            timing={},
            score_at_estimate={},
            refinement=None,
        )

    return fake_fit


def test_recovery_slices_fit_the_same_agents_as_the_whole_run(monkeypatch):
    """--only A-B fits agents A..B of the K, each on the same θ and data as the whole run does."""
    from benchmarks import recovery
    from models.agent.bundle import load_bundle
    from models.inference import FitOptions

    ens = load_bundle("default")
    fitted: list = []
    fake_fit = _recording_fit(ens, fitted)
    monkeypatch.setattr(recovery, "fit", fake_fit)
    members = [ens.member(k) for k in range(ens.size)]
    whole = recovery.run_condition(ens, members, ens.spec, 3, 4, FitOptions(), 7, 0.05)
    everyone = list(fitted)
    fitted.clear()
    part = recovery.run_condition(ens, members, ens.spec, 3, 4, FitOptions(), 7, 0.05, only=range(2, 4))
    assert [f["agent"] for f in part["fits"]] == [2, 3] and [f["truth"] for f in part["fits"]] == [
        f["truth"] for f in whole["fits"][1:]
    ]
    assert [s for s, _ in fitted] == [7001, 7002]
    assert all(torch.equal(a, b) for (_, a), (_, b) in zip(fitted, everyone[1:]))
    assert not torch.equal(everyone[0][1], everyone[1][1])


def test_a_logged_run_continues_where_it_stopped(monkeypatch, tmp_path):
    """--log FILE: each finished fit is appended with its key, commit and CPU; a rerun with the same
    file fits only the agents it lacks, and --summarise reads the file per condition."""
    from benchmarks import recovery
    from models.agent.bundle import load_bundle
    from models.inference import FitOptions

    ens = load_bundle("default")
    fitted: list = []
    monkeypatch.setattr(recovery, "fit", _recording_fit(ens, fitted))
    members = [ens.member(k) for k in range(ens.size)]
    path = tmp_path / "fits.jsonl"

    def run(only):
        log = recovery.fit_log(path)
        return recovery.run_condition(
            ens, members, ens.spec, 3, 4, FitOptions(), 7, 0.05, only=only, condition="self", log=log
        )

    first = run(range(1, 3))  # agents 1 and 2, then "stopped"
    assert [s for s, _ in fitted] == [7000, 7001]
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert [(x["condition"], x["agent"], x["fitter"], x["seed"], x["trials"]) for x in lines] == [
        ("self", 1, 0, 7, 4),
        ("self", 2, 0, 7, 4),
    ]
    assert all(x["fitter_sha256"] == ens.sha256[:12] and x["cpu"] and x["cores"] for x in lines)
    assert all(x["action_noise"] == 0.05 for x in lines)  # what benchmarks.truth_likelihood remakes the data with
    fitted.clear()
    whole = run(None)
    assert [s for s, _ in fitted] == [7002]  # only the agent the log lacks
    assert [f["agent"] for f in whole["fits"]] == [1, 2, 3]
    assert whole["fits"][:2] == first["fits"]
    report = recovery.summarise_logs(ens.spec, [path, path])  # a fit read twice counts once
    assert report["self"]["fits_done"] == 3 and report["self"]["machines"]

    # Reproducibility's first fitter is the heldout-network condition's fit of the same data: logged
    # once, taken by both; only the second fitter's fits are new.
    second = load_bundle(recovery.SECOND)
    shared = tmp_path / "shared.jsonl"
    recovery.run_condition(
        ens, members, ens.spec, 2, 4, FitOptions(), 8, 0.05, condition="heldout-network", log=recovery.fit_log(shared)
    )
    fitted.clear()
    both = recovery.run_condition(
        [ens, second],
        members,
        ens.spec,
        2,
        4,
        FitOptions(),
        8,
        0.05,
        condition=["heldout-network", "reproducibility"],
        log=recovery.fit_log(shared),
    )
    assert [s for s, _ in fitted] == [8000, 8001] and both["second_fitter"]["fits_done"] == 2
    summary = recovery.summarise_logs(ens.spec, [shared])
    assert summary["heldout-network"]["fits_done"] == 2
    assert summary["reproducibility"]["fits_done"] == summary["reproducibility"]["second_fitter"]["fits_done"] == 2


def test_recovery_set_overrides_fit_options_and_refuses_what_is_not_one(capsys):
    """--set NAME=VALUE reaches the fit's options by their own types; anything else is a one-line error."""
    from benchmarks import recovery
    from models.inference import FitOptions

    assert recovery.fit_option("scoring_particles=64") == ("scoring_particles", 64)
    assert recovery.fit_option("scoring_particles=null") == ("scoring_particles", None)
    assert recovery.fit_option("lr=1") == ("lr", 1) and recovery.fit_option("uncertainty=false") == (
        "uncertainty",
        False,
    )
    assert recovery.fit_option("optimizer=adam") == ("optimizer", "adam")
    report = recovery.main(
        ["--conditions", "none", "--curve", "none", "--set", "scoring_particles=64", "--set", "average=2"]
    )
    assert report["options"]["scoring_particles"] == 64 and report["options"]["average"] == 2
    assert report["options"]["particles"] == FitOptions().resolved().particles  # the rest as a lab gets them
    capsys.readouterr()
    for bad in ("particles=many", "average=true", "fixed={}", "no_such_option=1", "particles"):
        with pytest.raises(SystemExit) as exit_:
            recovery.main(["--conditions", "none", "--curve", "none", "--set", bad])
        assert exit_.value.code == 2
        message = capsys.readouterr().err.strip().splitlines()[-1]
        assert message.startswith("python -m benchmarks.recovery: error: --set:") and repr(bad) in message


def test_beliefs_benchmark_quick_reports_the_table():
    report = _last_json(["benchmarks.beliefs", "--quick", "--particles", "16"])
    assert report["benchmark"] == "beliefs" and report["trials"] == 30 and report["threads"] == 1
    assert report["rows"] > report["trials"] and report["wall_s"] > 0 and report["particles"] == 16
    assert len(report["chunk_done_s"]) == -(-30 // report["chunk_trials"])


def test_soak_windows_and_the_rss_baseline():
    from benchmarks.soak import baseline_window, window_edges

    assert window_edges(30, 5) == [0, 5, 10, 15, 20, 25, 30] and baseline_window(window_edges(30, 5)) == 2
    assert window_edges(1, 0.4) == [0, 0.4, 0.8, 1] and baseline_window(window_edges(1, 0.4)) == 0
    assert baseline_window(window_edges(12, 5)) == 2  # [10, 12): the last window holds minute 10


def test_soak_of_a_quarter_minute_finishes_every_job(postgres_url, redis_url):
    """A quarter of a minute of traffic on PostgreSQL + Redis (the fixtures: a skip without them, a
    failure under IRC_REQUIRE_SERVICES=1), without the training (minutes of the suite's time): a row
    per window, every submitted fit ended, none lost or run twice. Latency and memory growth are
    measured, not asserted (a quarter minute is warm-up)."""
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.soak", "--minutes", "0.25", "--window", "0.125", "--max-pending", "2"]
        + ["--no-training"],
        capture_output=True,
        text=True,
        timeout=1200,
        env={**os.environ, "IRC_TEST_REDIS_URL": redis_url},  # this test process's own Redis database
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    assert report["benchmark"] == "soak" and report["rss_baseline_window"] == 0
    assert [(w["from_min"], w["to_min"]) for w in report["windows"]] == [(0, 0.125), (0.125, 0.25)]
    for w in report["windows"]:
        assert w["requests"] > 0 and w["get"]["n"] > 0 and w["get"]["p99_ms"] >= w["get"]["p50_ms"] > 0
        assert set(w["rss"]) == {"api", "worker-1", "worker-2"}
        assert all(v["max_mib"] >= v["end_mib"] > 0 for v in w["rss"].values())
        # with their children: the API's two uvicorn workers, each worker's prefork child
        assert w["rss"]["api"]["processes"] >= 3 and w["rss"]["worker-1"]["processes"] >= 2
    jobs = report["jobs"]
    assert jobs["by_kind"]["fit"]["submitted"] >= 1 and "train" not in jobs["by_kind"]
    assert jobs["finished"] == jobs["succeeded"] == jobs["submitted"], report["failed_jobs"]
    assert (jobs["lost"], jobs["duplicated"], jobs["unexpected"], report["lost_jobs"]) == (0, 0, 0, [])
    assert report["5xx"] == 0 and report["errors"] == 0, report["error_kinds"]
    assert report["targets"]["zero_lost_or_duplicated_jobs"] is True and report["targets"]["zero_5xx"] is True
    assert set(report["targets"]) == {
        "zero_lost_or_duplicated_jobs",
        "zero_5xx",
        "get_p99_le_100ms_every_window",
        "rss_growth_le_10pct",
    }
    assert set(report["rss_growth"]) == {"api", "worker-1", "worker-2"}


def test_group_fanout_uploads_each_subject_with_its_own_trials_and_seed():
    import csv
    import io

    from benchmarks.group_fanout import group_csv

    rows = list(csv.DictReader(io.StringIO(group_csv(subjects=3, trials=2, seed=5).decode())))
    trials = {}
    for r in rows:
        trials.setdefault(r["trial"], set()).add(r["subject"])
    assert len(trials) == 6 and all(len(s) == 1 for s in trials.values())  # trial ids unique across subjects
    by_subject = {s: {t for t, ss in trials.items() if s in ss} for s in ("s0", "s1", "s2")}
    assert all(len(t) == 2 for t in by_subject.values())
    first = {s: next(r for r in rows if r["subject"] == s) for s in by_subject}
    assert len({(r["target_x"], r["target_y"]) for r in first.values()}) == 3  # each its own seed


def test_group_fanout_refuses_a_bad_worker_list(capsys):
    from benchmarks.group_fanout import main

    with pytest.raises(SystemExit) as out:
        main(["--quick", "--workers", "1,two"])
    assert out.value.code == 2 and "comma-separated whole numbers" in capsys.readouterr().err


@pytest.mark.parametrize(
    "module, argv",
    [
        ("groups", ["--quick", "--subjects", "2", "--trials", "8", "--threads", "1"]),
        ("comparison", ["--quick", "--replicates", "1", "--trials", "8", "--threads", "1"]),
        ("design", ["--quick", "--agents", "1", "--trials", "8", "--extra", "4", "--threads", "1"]),
    ],
)
def test_a_logged_benchmark_reruns_without_fitting_again(module, argv, tmp_path, monkeypatch, capsys):
    """benchmarks.groups, benchmarks.comparison and benchmarks.design --log FILE: a rerun with the same file takes every
    finished unit from it (no fit at all) and reports the same figures; other arguments fit anew."""
    import importlib

    bench = importlib.import_module(f"benchmarks.{module}")
    log = tmp_path / "log.jsonl"
    first = bench.main([*argv, "--log", str(log)])
    lines = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(lines) == {"groups": 2, "comparison": 1, "design": 1}[module] and all(
        x["cpu"] and "commit" in x for x in lines
    )

    def no_fit(*args, **kwargs):
        raise AssertionError("fitted again")

    monkeypatch.setattr(bench, "fit", no_fit)
    again = bench.main([*argv, "--log", str(log)])
    drop = ("wall_s", "fit_wall_s_mean")
    assert {k: v for k, v in again.items() if k not in drop} == {k: v for k, v in first.items() if k not in drop}
    other = {"groups": ["--seed", "1"], "comparison": ["--extra", "gain_w"], "design": ["--seed", "1"]}[module]
    with pytest.raises(AssertionError, match="fitted again"):  # a different run is not in the log
        bench.main([*argv, *other, "--log", str(log)])


def test_the_comparison_benchmark_counts_the_rejections_the_monte_carlo_error_decides_apart():
    from benchmarks.comparison import summarise

    rows = [
        {"p_value": 0.01, "rejects": True, "decided_by_noise": True},
        {"p_value": 0.02, "rejects": True, "decided_by_noise": False},
        {"p_value": 0.5, "rejects": False, "decided_by_noise": True},
        {"p_value": 0.9, "rejects": False, "decided_by_noise": False},
    ]
    out = summarise(rows)
    assert out["replicates"] == 4 and out["decided_by_monte_carlo_error"] == 2
    assert out["false_positive_rate"] == 0.5 and out["false_positive_rate_not_decided_by_noise"] == 0.25
    assert out["ks_distance_to_uniform"] == pytest.approx(0.48)  # the empirical CDF 0.5 against 0.02


def test_polish_agreement_pairs_the_members_fits_in_combined_standard_errors(tmp_path, capsys, monkeypatch):
    """benchmarks.polish_agreement: per parameter the median over agents and member pairs of
    |θ̂_i − θ̂_j| / √(se_i² + se_j²) (log scale for log-uniform components), the polished fits'
    beside the recovery log's member-fits; an agent the log lacks or a member the ensemble lacks
    is refused."""
    from benchmarks import polish_agreement
    from models.agent.bundle import load_bundle
    from models.task.spec import default_spec

    spec = default_spec()
    truth = spec.theta_dict(spec.theta_centre())

    def line(agent, member, gain_v, se, noise=None):
        estimate = {**truth, "gain_v": gain_v, **({"obs_noise_v": noise} if noise else {})}
        errors = {"gain_v": se, **({"obs_noise_v": 0.1} if noise else {})}
        return {"agent": agent, "member": member, "estimate": estimate, "std_errors": errors}

    lines = [line(1, 0, 2.0, 0.3), line(1, 1, 2.4, 0.4), line(2, 0, 2.0, 0.3, 0.2), line(2, 2, 2.0, 0.4, 0.4)]
    out = polish_agreement.agreement(spec, lines)
    assert out["gain_v"] == pytest.approx(0.4 / 0.5 / 2)  # the median of 0.8 and 0
    assert out["obs_noise_v"] == pytest.approx(math.log(2) / math.hypot(0.1, 0.1))  # one pair, log scale
    assert out["goal_radius"] is None

    ens = load_bundle("default")
    fitted = {"condition": "heldout-network", "agent": 3, "fitter_sha256": ens.sha256[:12], "truth": truth}
    # three trained members fitted; only the two that were polished are paired
    members = [{**line(3, k, 2.0 + 0.1 * k, 0.1), "condition": "member-fits", "fitter": k} for k in (0, 1, 3)]
    members = [{**m, "fitter_sha256": ens.sha256[:12]} for m in members]
    log = tmp_path / "recovery.jsonl"
    log.write_text("".join(json.dumps(x) + "\n" for x in [fitted, *members]))
    polished = tmp_path / "polished.jsonl"
    # two members polished 50 iterations, one of them 10 too: the summary takes one polish length
    runs = [{**line(3, k, 2.0, 0.1), "iterations": 50} for k in range(2)]
    runs.append({**line(3, 0, 9.0, 0.1), "iterations": 10})
    polished.write_text("".join(json.dumps(x) + "\n" for x in runs))
    report = polish_agreement.main([str(log), "--agents", "3", "--iterations", "50", "--summarise", str(polished)])
    assert report["median_pair_distance_trained"]["gain_v"] == pytest.approx(0.1 / math.hypot(0.1, 0.1))
    assert report["median_pair_distance_polished"]["gain_v"] == 0.0 and report["polished_fits"] == 2

    def no_polish(*args, **kwargs):
        raise AssertionError("a member whose fits are all logged must not be polished again")

    monkeypatch.setattr(polish_agreement, "polish", no_polish)
    done = tmp_path / "done.jsonl"
    done.write_text("".join(json.dumps({**x, "fitter_sha256": ens.sha256[:12]}) + "\n" for x in runs))
    rerun = [str(log), "--agents", "3", "--member", "1", "--iterations", "50", "--log", str(done)]
    assert polish_agreement.main(rerun) == {"benchmark": "polish_agreement", "member": 1, "fits": 1, "polish_s": None}
    for argv, message in (
        ([str(log), "--agents", "4", "--member", "0"], "has no heldout-network fit of agents [4]"),
        ([str(log), "--agents", "3", "--member", "4"], "--member takes one of the ensemble's members, 0 to 3"),
    ):
        with pytest.raises(SystemExit):
            polish_agreement.main(argv)
        assert message in capsys.readouterr().err
