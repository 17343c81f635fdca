"""The action likelihood: a censored Gaussian."""

import math

import pytest
import torch

from models.inference.policy import action_log_prob


def test_action_likelihood_is_a_censored_gaussian():
    mean = torch.tensor([[0.2, 0.95]])
    sigma = torch.tensor(0.1)
    # Interior: the Gaussian density.
    a = torch.tensor([[0.25, 0.9]])
    expected = sum(
        -0.5 * ((x - m) / 0.1) ** 2 - math.log(0.1) - 0.5 * math.log(2 * math.pi)
        for x, m in zip([0.25, 0.9], [0.2, 0.95])
    )
    assert float(action_log_prob(a, mean, sigma)) == pytest.approx(expected, rel=1e-5)
    # Saturated joystick: the mass beyond the bound, not a density.
    sat = torch.tensor([[0.25, 1.0]])
    from scipy.stats import norm

    expected_sat = (-0.5 * 0.25 - math.log(0.1) - 0.5 * math.log(2 * math.pi)) + norm.logsf(1.0, 0.95, 0.1)
    assert float(action_log_prob(sat, mean, sigma)) == pytest.approx(expected_sat, rel=1e-4)
