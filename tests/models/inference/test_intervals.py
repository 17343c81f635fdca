"""The intervals: the log-likelihood's Monte Carlo error, off-maximum variance, chunked uncertainty."""

import math
from types import SimpleNamespace

import pytest
import torch

from models.inference import FitOptions, FitResult, filtering, intervals
from models.inference.intervals import laplace
from models.inference.parameters import Parameters
from models.inference.scores import trial_scores
from tests.models.inference.common import MODEL, SPEC, simulate

pytestmark = pytest.mark.integration  # whole fits, filters or trainings: minutes, not seconds


def test_the_log_likelihoods_monte_carlo_error_is_that_of_independent_filters():
    """Filtered.variance, from two filters' per-trial disagreement, is the variance of a
    filter's summed log-likelihood: over 30 pairs of filters at one θ (40 trials, 16 particles) its
    mean is within the sampling error of the sums' own variance across the 30 first filters."""
    trials = simulate({"gain_v": 1.5}, 40, seed=31)
    params = Parameters(SPEC, {}, SPEC.theta_vector({"gain_v": 1.5}), 0.05, trials.states.dtype)
    options = FitOptions.of(boost=1)
    gen = torch.Generator().manual_seed(4)
    sums, paired = [], []
    for _ in range(30):
        filtered = intervals.uncertainty_scores(MODEL, trials, params, 16, gen, options)
        sums.append(float(filtered.per_trial.double().sum()))
        paired.append(filtered.variance())
    empirical = float(torch.tensor(sums, dtype=torch.float64).var())
    assert 0.55 < (sum(paired) / len(paired)) / empirical < 1.8


def _empty_result(free: tuple[str, ...], fixed: dict[str, float]) -> FitResult:
    """A result for laplace to fill in: two free components and the two motor-noise channels."""
    return FitResult(
        theta={},
        sigma_a=0.1,
        motor_noise={"action_v": 0.1, "action_w": 0.1},
        log_likelihood=0.0,
        log_likelihood_se=None,
        aic=0.0,
        bic=0.0,
        n_parameters=4,
        iterations=1,
        converged=True,
        trace=[],
        per_trial_log_likelihood=[],
        timing={},
        free=list(free),
        fixed=fixed,
    )


def test_intervals_widen_by_the_distance_to_the_maximum_their_scores_see_beyond_their_noise():
    """laplace: where the intervals' scores put the maximum further from θ̂ than their Monte Carlo
    noise explains (Newton step δ, its sd σ), b² = δ² − σ² joins each variance, so the interval
    covers the maximum they point at; at the maximum (the scores' sum only Monte Carlo noise) the
    intervals stay as they were, within a few per cent."""
    centre = SPEC.theta_dict(SPEC.theta_centre())
    free = ("gain_v", "obs_noise_w")
    fixed = {k: v for k, v in centre.items() if k not in free}
    params = Parameters(SPEC, fixed, SPEC.theta_centre(torch.float64), 0.1, torch.float64)
    model = SimpleNamespace(spec=SPEC)
    gen = torch.Generator().manual_seed(3)
    n = 500
    signal = 2.0 * torch.randn((n, 4), generator=gen, dtype=torch.float64)  # gain_v, obs_noise_w, ln σ_v, ln σ_w
    signal = signal - signal.mean(0)  # Σ s_n = 0: θ̂ is the maximum
    noise = [0.5 * torch.randn((n, 4), generator=gen, dtype=torch.float64) for _ in range(2)]

    def intervals_at(offset: float) -> FitResult:
        shifted = signal + torch.tensor([offset, 0.0, 0.0, 0.0], dtype=torch.float64)  # a gradient in gain_v
        result = _empty_result(free, fixed)
        laplace(model, params, (shifted + noise[0], shifted + noise[1]), result)
        return result

    at_maximum, off = intervals_at(0.0), intervals_at(0.6)
    for result in (at_maximum, off):
        at = result.score_at_estimate
        for name in free:
            delta, sd = at["newton_step"][name], at["newton_step_sd"][name]
            assert result.off_maximum_errors[name] == pytest.approx(math.sqrt(max(delta**2 - sd**2, 0.0)))
    step = off.score_at_estimate["newton_step"]["gain_v"]
    assert step > 5 * off.score_at_estimate["newton_step_sd"]["gain_v"]
    assert step > 5 * at_maximum.std_errors["gain_v"]
    lo, hi = off.intervals["gain_v"]
    assert lo < centre["gain_v"] + step < hi  # the maximum the scores point at
    for name in free:
        assert off.std_errors[name] ** 2 == pytest.approx(
            at_maximum.std_errors[name] ** 2
            - at_maximum.off_maximum_errors[name] ** 2
            + off.off_maximum_errors[name] ** 2,
            rel=1e-6,
        )
        bare = math.sqrt(at_maximum.std_errors[name] ** 2 - at_maximum.off_maximum_errors[name] ** 2)
        assert at_maximum.std_errors[name] < 1.05 * bare


def test_an_unidentified_log_component_gets_the_whole_box_not_an_overflow():
    """Scores that barely see obs_noise_w (a standard error of thousands in ln θ) give it the prior
    box as its interval; exponentiating the unclipped bounds overflowed (OverflowError)."""
    centre = SPEC.theta_dict(SPEC.theta_centre())
    free = ("gain_v", "obs_noise_w")
    fixed = {k: v for k, v in centre.items() if k not in free}
    params = Parameters(SPEC, fixed, SPEC.theta_centre(torch.float64), 0.1, torch.float64)
    gen = torch.Generator().manual_seed(5)
    n = 200
    signal = torch.randn((n, 4), generator=gen, dtype=torch.float64)
    signal[:, 1] *= 1e-5  # obs_noise_w: almost no information
    signal = signal - signal.mean(0)
    result = _empty_result(free, fixed)
    laplace(SimpleNamespace(spec=SPEC), params, (signal, signal.clone()), result)
    component = SPEC.theta[SPEC.index("obs_noise_w")]
    assert result.std_errors["obs_noise_w"] > 1000
    assert result.intervals["obs_noise_w"] == pytest.approx((component.low, component.high))
    lo, hi = result.intervals["gain_v"]
    assert lo < centre["gain_v"] < hi


def test_uncertainty_runs_over_chunks_of_trials_in_their_order(monkeypatch):
    trials = simulate({}, 12, seed=21)
    params = Parameters(SPEC, {}, SPEC.theta_centre(), 0.05, trials.states.dtype)
    monkeypatch.setattr(intervals, "UNCERTAINTY_ROWS", 16 * 5)  # chunks of 5, 5 and 2 trials
    options = FitOptions()
    filtered = intervals.uncertainty_scores(MODEL, trials, params, 16, torch.Generator().manual_seed(3), options)
    per_trial, (s1, s2) = filtered.per_trial, filtered.scores
    assert per_trial.shape == (12,) and s1.shape == s2.shape == (12, SPEC.theta_dim + 2)
    gen = torch.Generator().manual_seed(3)
    theta, sigma = params.theta().detach(), params.sigma().detach()
    for idx in (range(0, 5), range(5, 10), range(10, 12)):
        sub = trials.subset(list(idx)).trimmed()
        first, second = filtering.run_filters(MODEL, sub, [(theta, sigma)] * 2, 16, gen, options)
        assert torch.equal(per_trial[list(idx)], first.log_marginal)
        assert torch.equal(filtered.second[list(idx)], second.log_marginal)
        assert torch.allclose(s2[list(idx)], trial_scores(MODEL, sub, params, second.obs))
    difference = (filtered.per_trial - filtered.second).double()
    assert filtered.variance() == pytest.approx(0.5 * float((difference**2).sum())) and filtered.variance() > 0


@pytest.mark.parametrize("df", [1.0, 3.0, 7.5, 30.0, 1e3, 1e8])
def test_student_t_quantile_matches_scipy(df):
    from scipy import stats

    from models.inference.intervals import student_t_quantile

    assert student_t_quantile(0.95, df) == pytest.approx(stats.t.ppf(0.95, df), rel=1e-7)


def test_rubin_degrees_of_freedom_run_from_k_minus_1_to_the_normal():
    """Where the networks' spread dominates, the interval's pivot is a t with K − 1 degrees of
    freedom (its variance rests on K draws); where the data's does, it is normal."""
    from models.inference.intervals import rubin_degrees_of_freedom

    within = torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64)
    between = torch.tensor([1e-9, 1.0, 1e6], dtype=torch.float64)
    df = rubin_degrees_of_freedom(within, between, members=4)
    assert df[0] > 1e15 and df[1] == pytest.approx(3 * 4) and df[2] == pytest.approx(3.0, rel=1e-5)


def test_between_network_covariance_is_the_spread_of_the_members_newton_steps():
    """(1 + 1/K) × the sample covariance of H⁻¹ S_k (Rubin's rules for another network)."""
    from models.inference.intervals import between_network_cov

    gen = torch.Generator().manual_seed(0)
    scores = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    info_inv = torch.diag(torch.tensor([0.5, 2.0, 1.0], dtype=torch.float64))
    steps = scores @ info_inv
    expected = (1 + 1 / 4) * torch.cov(steps.T)
    assert torch.allclose(between_network_cov(scores, info_inv), expected)
    # The same scores for every member: no spread between networks.
    assert torch.allclose(
        between_network_cov(scores[:1].expand(4, -1), info_inv), torch.zeros(3, 3, dtype=torch.float64)
    )
