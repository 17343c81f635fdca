"""The fit as ArviZ InferenceData and its per-trial table (models/inference/inference_data.py): the
groups and their dims and values, the netCDF round trip, and what ArviZ can and cannot do with a
maximum likelihood fit (one draw of per-trial log-likelihoods: waic and compare(ic="waic") run,
loo does not); the bootstrap's refits as the posterior group's draws, from a real fit."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from models.agent.bundle import load_bundle
from models.inference.goodness import MISFIT_Z
from models.inference.inference_data import ExportError, netcdf_bytes, to_inference_data, trial_table

az = pytest.importorskip("arviz")
SPEC = load_bundle("default").spec
FIXED = {"action_cost_w": 0.05}
FREE = [n for n in SPEC.theta_names if n not in FIXED]
IDS = [3, 5, 8, 13, 21]
STEPS = [40, 41, 12, 30, 25]


def _result(per_trial=(-40.0, -41.5, -12.25, -30.0, -26.5), bootstrap=None, **extra) -> dict:
    """A result shaped like FitResult.to_json with the worker's context."""
    theta = {n: SPEC.theta[SPEC.index(n)].centre for n in SPEC.theta_names} | FIXED
    return {
        "estimates": theta,
        "intervals_90": {n: [theta[n] * 0.9, theta[n] * 1.1] for n in FREE},
        "std_errors": {n: 0.01 * (j + 1) for j, n in enumerate(FREE)},
        "motor_noise": {"action_v": 0.05, "action_w": 0.07},
        "sigma_a": math.sqrt((0.05**2 + 0.07**2) / 2),
        "log_likelihood": math.fsum(v for v in per_trial if v is not None),
        "log_likelihood_se": 0.25,
        "aic": 1.0,
        "bic": 2.0,
        "n_parameters": len(FREE) + 2,
        "converged": True,
        "free": FREE,
        "fixed": FIXED,
        "correlation": np.eye(len(FREE)).tolist(),
        "per_trial_log_likelihood": list(per_trial),
        "bootstrap": bootstrap,
        "ensemble": {"name": "firefly", "version": 2, "sha256": "2" * 64},
        **extra,
    }


def _bootstrap(b: int = 4) -> dict:
    rng = np.random.default_rng(7)
    theta = {n: (1.0 + rng.normal(0.0, 0.05, b)).tolist() for n in FREE}
    return {
        "replicates": b,
        "intervals": {n: [min(v), max(v)] for n, v in theta.items()},
        "std": {n: float(np.std(v, ddof=1)) for n, v in theta.items()},
        "bias": {n: float(np.mean(v)) - 1.0 for n, v in theta.items()},
        "draws": {
            "theta": theta,
            "motor_noise": {"action_v": rng.uniform(0.04, 0.06, b).tolist(), "action_w": [0.07] * b},
        },
    }


def test_a_point_estimate_is_one_draw_with_its_log_likelihoods_by_trial():
    result = _result()
    idata = to_inference_data(result, SPEC, IDS, STEPS, fit_id="f1", dataset_id="d1")
    assert set(idata.groups()) == {"posterior", "log_likelihood", "constant_data"}
    post = idata.posterior
    assert post.attrs["draws"] == "point estimate" and post.attrs["estimator"] == "maximum likelihood (MCEM)"
    assert set(post.data_vars) == {*FREE, "motor_noise"}  # the fixed component is not drawn
    assert dict(post.sizes) == {"chain": 1, "draw": 1, "action": 2}
    assert float(post["gain_v"].values[0, 0]) == result["estimates"]["gain_v"]
    assert post["motor_noise"].values[0, 0].tolist() == [0.05, 0.07]
    assert post["gain_v"].attrs["unit"] == "m/s" and post["gain_v"].attrs["prior_scale"] == "linear"
    ll = idata.log_likelihood["trials"]
    assert ll.dims == ("chain", "draw", "trial") and ll.shape == (1, 1, 5)
    assert ll.coords["trial"].values.tolist() == IDS
    assert ll.values[0, 0].tolist() == result["per_trial_log_likelihood"]
    const = idata.constant_data
    assert const["estimate"].coords["parameter"].values.tolist() == FREE
    assert const["fixed"].coords["fixed_parameter"].values.tolist() == ["action_cost_w"]
    assert const["fixed"].values.tolist() == [0.05]
    assert const["interval_90"].sel(parameter="gain_v").values.tolist() == result["intervals_90"]["gain_v"]
    assert const["std_error"].values.tolist() == [result["std_errors"][n] for n in FREE]
    assert const["steps"].values.tolist() == STEPS and const["correlation"].shape == (len(FREE), len(FREE))
    assert "bootstrap_std" not in const
    attrs = idata.attrs
    assert attrs["fit_id"] == "f1" and attrs["dataset_id"] == "d1" and attrs["draws"] == "point estimate"
    assert attrs["ensemble_name"] == "firefly" and attrs["ensemble_version"] == 2
    assert attrs["ensemble_sha256"] == "2" * 64 and attrs["converged"] == 1
    assert attrs["log_likelihood"] == pytest.approx(sum(result["per_trial_log_likelihood"]))


def test_the_bootstraps_refits_are_the_posterior_draws_and_the_log_likelihood_stays_at_the_estimate():
    boot = _bootstrap(4)
    idata = to_inference_data(_result(bootstrap=boot), SPEC, IDS, STEPS)
    post = idata.posterior
    assert post.attrs["draws"] == "bootstrap" and idata.attrs["bootstrap_replicates"] == 4
    assert dict(post.sizes) == {"chain": 1, "draw": 4, "action": 2}
    for name in FREE:
        assert post[name].values[0].tolist() == boot["draws"]["theta"][name]
    assert post["motor_noise"].sel(action="action_v").values[0].tolist() == boot["draws"]["motor_noise"]["action_v"]
    # the per-trial log-likelihoods are of θ̂ only: the refits were of simulated trials
    assert idata.log_likelihood["trials"].shape == (1, 1, 5)
    const = idata.constant_data
    assert const["bootstrap_std"].sel(parameter="gain_v").item() == boot["std"]["gain_v"]
    assert (
        const["bootstrap_interval_90"].sel(parameter="goal_radius").values.tolist() == boot["intervals"]["goal_radius"]
    )


def test_a_bootstrap_stored_without_draws_exports_the_point_estimate_with_its_intervals():
    boot = {k: v for k, v in _bootstrap(3).items() if k != "draws"}
    idata = to_inference_data(_result(bootstrap=boot), SPEC, IDS, STEPS)
    assert idata.posterior.attrs["draws"] == "point estimate" and idata.posterior.sizes["draw"] == 1
    assert "bootstrap_interval_90" in idata.constant_data


def test_it_round_trips_through_netcdf(tmp_path):
    result = _result(bootstrap=_bootstrap(3), per_trial=(-40.0, None, -12.25, -30.0, -26.5))  # null: NaN stored
    idata = to_inference_data(result, SPEC, [f"t{i}" for i in IDS], STEPS, fit_id="f1", dataset_id="d1")
    content = netcdf_bytes(idata)
    assert content[:8] == b"\x89HDF\r\n\x1a\n"
    path = tmp_path / "fit.nc"
    path.write_bytes(content)
    back = az.from_netcdf(str(path))
    back.load()
    assert set(back.groups()) == set(idata.groups())
    for group in idata.groups():
        a, b = idata[group], back[group]
        assert set(a.data_vars) == set(b.data_vars)
        for name in a.data_vars:
            np.testing.assert_array_equal(a[name].values, b[name].values)
            assert a[name].dims == b[name].dims
    assert back.log_likelihood["trials"].coords["trial"].values.tolist() == [f"t{i}" for i in IDS]
    assert math.isnan(back.log_likelihood["trials"].values[0, 0, 1])
    assert back.attrs["fit_id"] == "f1" and back.attrs["draws"] == "bootstrap"
    assert back.posterior["gain_v"].attrs["unit"] == "m/s"


def test_waic_runs_on_one_draw_and_is_the_in_sample_log_likelihood_while_loo_cannot():
    result = _result()
    idata = to_inference_data(result, SPEC, IDS, STEPS)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        waic = az.waic(idata)
    assert waic["elpd_waic"] == pytest.approx(sum(result["per_trial_log_likelihood"]))
    assert waic["p_waic"] == pytest.approx(0.0)  # one draw: no variance over draws, no penalty
    # arviz.loo needs several draws (Pareto smoothing of importance weights over them)
    with pytest.raises(Exception):
        az.loo(idata)


def test_compare_by_waic_ranks_two_fits_by_their_paired_per_trial_log_likelihoods():
    rng = np.random.default_rng(3)
    worse = rng.normal(-40.0, 3.0, 5)
    better = worse + rng.normal(0.5, 0.2, 5)
    fits = {
        "a": to_inference_data(_result(per_trial=worse.tolist()), SPEC, IDS, STEPS),
        "b": to_inference_data(_result(per_trial=better.tolist()), SPEC, IDS, STEPS),
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        table = az.compare(fits, ic="waic")
    assert list(table.index) == ["b", "a"]
    assert table.loc["a", "elpd_diff"] == pytest.approx(float((better - worse).sum()))
    # the paired difference's se: √N × sd of the per-trial differences
    assert table.loc["a", "dse"] == pytest.approx(math.sqrt(5) * float(np.std(better - worse)))


def test_a_result_that_cannot_be_exported_says_why():
    with pytest.raises(ExportError, match="no per-trial log-likelihoods"):
        to_inference_data({"estimates": {"gain_v": 1.6}}, SPEC, IDS, STEPS)
    with pytest.raises(ExportError, match="5 per-trial log-likelihoods for 4 trials"):
        to_inference_data(_result(), SPEC, IDS[:4], STEPS[:4])
    with pytest.raises(ExportError, match="not parameters of its ensemble"):
        to_inference_data(_result(free=["gain_v", "speed_of_light"]), SPEC, IDS, STEPS)
    with pytest.raises(ExportError, match="no draws of"):
        boot = _bootstrap(3)
        del boot["draws"]["theta"]["gain_v"]
        to_inference_data(_result(bootstrap=boot), SPEC, IDS, STEPS)
    with pytest.raises(ExportError, match="4 trial lengths for 5 trials"):
        trial_table(_result(), IDS, STEPS[:4])


def test_the_trial_table_has_each_trials_goodness_of_fit_where_the_fit_has_one():
    plain = trial_table(_result(), IDS, STEPS)
    assert set(plain) == {"trial", "log_likelihood", "steps"}
    assert plain["trial"].tolist() == IDS and plain["steps"].tolist() == STEPS
    mean, variance = -1.0, 0.004
    checked = trial_table(
        _result(goodness_of_fit={"per_row": {"simulated_mean": mean, "simulated_variance": variance}}), IDS, STEPS
    )
    ll = np.array(_result()["per_trial_log_likelihood"])
    expected = np.array(STEPS) * mean
    np.testing.assert_allclose(checked["expected_log_likelihood"], expected)
    np.testing.assert_allclose(checked["z"], (ll - expected) / np.sqrt(variance * np.array(STEPS)))
    assert checked["misfit"].tolist() == (checked["z"] < -MISFIT_Z).tolist()
    assert checked["misfit"].any() and not checked["misfit"].all()  # the numbers above make both kinds


@pytest.mark.integration  # a real fit and bootstrap: seconds, not milliseconds
def test_a_real_fits_bootstrap_exports_its_refits():
    from models.inference import fit, parametric_bootstrap
    from tests.models.inference.common import ENS, _quick, simulate

    spec = ENS.spec
    trials = simulate({"gain_v": 1.6}, 6, seed=11)
    centre = spec.theta_dict(spec.theta_centre())
    fixed = {k: v for k, v in centre.items() if k not in ("gain_v", "goal_radius")}
    options = _quick(fixed=fixed, seed=2, max_iterations=2, uncertainty=False)
    res = fit(ENS, trials, options)
    res.bootstrap = parametric_bootstrap(ENS, trials, res, 2, options)
    out = res.to_json(n_trials=trials.n)
    draws = out["bootstrap"]["draws"]
    assert set(draws["theta"]) == {"gain_v", "goal_radius"} and set(draws["motor_noise"]) == {"action_v", "action_w"}
    lo, hi = np.quantile(draws["theta"]["gain_v"], [0.05, 0.95])
    assert out["bootstrap"]["intervals"]["gain_v"] == pytest.approx([lo, hi])
    steps = trials.lengths.tolist()
    idata = to_inference_data(out, spec, trials.ids, steps)
    assert idata.posterior.sizes["draw"] == 2 and idata.posterior.attrs["draws"] == "bootstrap"
    assert idata.posterior["goal_radius"].values[0].tolist() == draws["theta"]["goal_radius"]
    assert idata.log_likelihood["trials"].values[0, 0].tolist() == pytest.approx(out["per_trial_log_likelihood"])
    assert idata.constant_data["fixed"].sizes["fixed_parameter"] == len(fixed)
