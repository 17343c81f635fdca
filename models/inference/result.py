"""The fit's result: FitResult, and its one JSON form (`FitResult.to_json`) that the worker stores,
the API serves and `irc fit --json` prints."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any


@dataclass
class FitResult:
    theta: dict[str, float]
    sigma_a: float  # the motor noise as one number: the root mean square of motor_noise's two
    motor_noise: dict[str, float]  # its std per action channel: action_v, action_w
    log_likelihood: float  # particle estimate of ln p(actions | states; θ̂), summed over trials
    # Its Monte Carlo standard error, from the intervals' two independent filters (see
    # paired_variance; None where no intervals were computed). AIC and BIC carry twice it.
    log_likelihood_se: float | None
    aic: float
    bic: float
    n_parameters: int
    iterations: int
    converged: bool
    trace: list[dict]
    per_trial_log_likelihood: list[float]
    # Wall seconds: fit_s (to θ̂), uncertainty_s, total_s, and per phase where it ran: starts_s, em_s,
    # sensory_check_s, scoring_s.
    timing: dict[str, float]
    free: list[str]
    fixed: dict[str, float]
    intervals: dict[str, tuple[float, float]] = field(default_factory=dict)  # 90 % Laplace
    std_errors: dict[str, float] = field(default_factory=dict)  # in the fit scale (log for log-uniform)
    monte_carlo_errors: dict[str, float] = field(default_factory=dict)  # their Monte Carlo share, same scale
    # Their share for the distance to the maximum that the intervals' own scores see beyond their
    # noise (see laplace), same scale.
    off_maximum_errors: dict[str, float] = field(default_factory=dict)
    correlation: list[list[float]] | None = None
    warnings: list[str] = field(default_factory=list)
    bootstrap: dict | None = None
    sensory_check: dict | None = None  # the other observation-noise hypotheses, where tried
    # The marginal score at θ̂ on the uncertainty's two filters: how far from the maximum θ̂ is
    # (see laplace), where intervals were computed.
    score_at_estimate: dict | None = None
    refinement: dict | None = None  # the scoring steps that moved θ̂ there, where taken (see refine)
    # With an ensemble: the between-network part of each free component's uncertainty, already in the
    # intervals: its sd in the fit scale (`errors`) and its share of the variance (`share`).
    between_network: dict | None = None
    # The data's log-likelihood against the model's own simulated behaviour, and estimates on an edge
    # of the prior box (see models.inference.goodness).
    goodness_of_fit: dict | None = None

    def to_dict(self) -> dict:
        return {k: v for k, v in self.__dict__.items()}

    def to_json(self, **context: Any) -> dict:
        """The result as JSON-ready data, under the names the API documents (θ̂ as `estimates`, the
        intervals as `intervals_90`), with `context` (where it came from: dataset, ensemble, trials,
        units, subject) merged in. NaN and infinities become null: JSON, and PostgreSQL's JSON, have
        neither."""
        out = {
            "estimates": self.theta,
            "intervals_90": self.intervals,
            "std_errors": self.std_errors,
            "monte_carlo_errors": self.monte_carlo_errors,
            "off_maximum_errors": self.off_maximum_errors,
            "sigma_a": self.sigma_a,
            "motor_noise": self.motor_noise,
            "log_likelihood": self.log_likelihood,
            "log_likelihood_se": self.log_likelihood_se,
            "aic": self.aic,
            "bic": self.bic,
            "n_parameters": self.n_parameters,
            "iterations": self.iterations,
            "converged": self.converged,
            "free": self.free,
            "fixed": self.fixed,
            "correlation": self.correlation,
            "warnings": self.warnings,
            "bootstrap": self.bootstrap,
            "sensory_check": self.sensory_check,
            "score_at_estimate": self.score_at_estimate,
            "refinement": self.refinement,
            "between_network": self.between_network,
            "goodness_of_fit": self.goodness_of_fit,
            "timing": self.timing,
            "trace": self.trace,
            "per_trial_log_likelihood": self.per_trial_log_likelihood,
        }
        return json_safe({**context, **out})


def json_safe(value):
    """JSON for every backend: NaN and infinities become None, tuples lists, keys strings."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value
