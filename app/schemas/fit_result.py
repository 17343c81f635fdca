"""The fit's result: the JSON of models.inference.result.FitResult.to_json, as the worker stores it
(with `n_trials`, `units`, `subject`, `ensemble` and, after the report, `report`) and the API serves
it at GET /v1/fits/{id} and in the list.

One field per key. Every field is optional: the list leaves out the bulky ones (fits.LIST_OMITS)
and a result stored by an older worker may lack a newer key; a result serialises to exactly the
keys it holds (none is padded with null). Unknown keys are kept as they are, so that a newer
worker's result is never refused by an older server. A key the science core adds to to_json is
one line here (tests/app/schemas/test_fit_result.py checks that every key it emits is declared).
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer

Number = float | None  # JSON has no NaN or infinity: the result stores them as null
Interval = tuple[Number, Number]


class ResultPart(BaseModel):
    """A part of the result: extra keys allowed and kept; serialised as given (unset fields left out)."""

    model_config = ConfigDict(extra="allow", serialize_by_alias=True, validate_by_name=True, validate_by_alias=True)

    @model_serializer(mode="wrap")
    def _as_given(self, handler: SerializerFunctionWrapHandler):  # type: ignore[no-untyped-def]
        # No return annotation: pydantic would take it for the serialised schema (the model's is wanted).
        data = handler(self)
        fields = type(self).model_fields
        given = {(fields[k].alias or k) if k in fields else k for k in self.model_fields_set}
        given |= set(self.model_extra or {})
        return {k: v for k, v in data.items() if k in given}


class FitEnsemble(ResultPart):
    """The registered ensemble version the fit ran with."""

    name: str | None = None
    version: int | None = None
    sha256: str | None = None


class FitBootstrap(ResultPart):
    """The parametric bootstrap (options.bootstrap replicates), by free parameter."""

    replicates: int | None = None
    intervals: dict[str, Interval] | None = Field(None, description="90 % bootstrap intervals")
    std: dict[str, Number] | None = None
    bias: dict[str, Number] | None = None
    wall_s: Number = None
    workers: int | None = None
    draws: dict[str, dict[str, list[Number]]] | None = Field(
        None,
        description="the refits themselves, in replicate order: `theta` (free parameter → B estimates) and "
        "`motor_noise` (channel → B estimates); left out of list items",
    )


class FitBetweenNetwork(ResultPart):
    """With an ensemble of several networks: the part of each free parameter's uncertainty that lies
    between them (already in the intervals); null for one network."""

    members: int | None = Field(None, description="the networks the fit ran with")
    errors: dict[str, Number] | None = Field(None, description="the sd between the networks, in the fit scale")
    share: dict[str, Number] | None = Field(None, description="their share of the interval's variance (0–1)")
    degrees_of_freedom: dict[str, Number] | None = Field(
        None,
        description="Rubin's degrees of freedom of each interval's t quantile: K − 1 where the networks' "
        "spread dominates, large where the data's does",
    )


class FitWorstTrial(ResultPart):
    trial: int | str | None = None
    z: Number = None
    log_likelihood: Number = None
    rows: int | None = None


class FitBoxEdge(ResultPart):
    name: str | None = None
    edge: str | None = Field(None, description="lower or upper")
    value: Number = None
    box: Interval | None = None


class FitGoodnessOfFit(ResultPart):
    """The data's log-likelihood against that of data simulated at θ̂ with the dataset's starts
    (docs/design/goodness-of-fit.md), and the estimates on an edge of the prior box."""

    log_likelihood: Number = None
    expected: Number = Field(None, description="what data simulated at θ̂ give")
    difference: Number = None
    sd: Number = None
    z: Number = Field(None, description="below −3: the model explains these data worse than its own behaviour")
    per_row: dict[str, Number] | None = None
    replicates: int | None = None
    particles: int | None = None
    trials_below: int | None = Field(None, description="trials more than 3 sd below")
    worst_trials: list[FitWorstTrial] | None = None
    at_box_edge: list[FitBoxEdge] | None = None


class FitReport(ResultPart):
    """Where the fit's report is (the worker builds it after the fit), or why it could not be built
    (`error`); null when the fit asked for none."""

    html: str | None = None
    json_: str | None = Field(None, alias="json")
    figures: dict[str, str] | None = None
    surface: str | None = None
    timing_s: dict[str, Number] | None = None
    wall_s: Number = None
    error: str | None = None


class FitResultOut(ResultPart):
    # Where it came from (the worker's context; `irc fit --json` gives `dataset` instead of `subject`).
    dataset: str | None = None
    n_trials: int | None = None
    units: dict[str, str] | None = Field(None, description="each parameter's unit")
    subject: str | None = Field(None, description="the subject of a per-subject fit")
    ensemble: FitEnsemble | None = None
    # The estimate.
    estimates: dict[str, Number] | None = Field(None, description="θ̂ by parameter name")
    intervals_90: dict[str, Interval] | None = Field(None, description="90 % Laplace intervals of the free parameters")
    std_errors: dict[str, Number] | None = Field(None, description="in the fit scale (log for log-uniform priors)")
    monte_carlo_errors: dict[str, Number] | None = None
    off_maximum_errors: dict[str, Number] | None = None
    sigma_a: Number = Field(None, description="the motor-noise standard deviation")
    motor_noise: dict[str, Number] | None = Field(None, description="its standard deviation per action channel")
    log_likelihood: Number = None
    log_likelihood_se: Number = Field(None, description="its Monte Carlo standard error")
    aic: Number = None
    bic: Number = None
    n_parameters: int | None = None
    iterations: int | None = None
    converged: bool | None = None
    free: list[str] | None = None
    fixed: dict[str, Number] | None = None
    correlation: list[list[Number]] | None = Field(None, description="of the free parameters' estimates")
    warnings: list[str] | None = None
    bootstrap: FitBootstrap | None = None
    sensory_check: dict[str, Any] | None = None
    score_at_estimate: dict[str, Any] | None = None
    refinement: dict[str, Any] | None = None
    between_network: FitBetweenNetwork | None = Field(
        None, description="the uncertainty between the ensemble's networks"
    )
    goodness_of_fit: FitGoodnessOfFit | None = None
    timing: dict[str, Number] | None = Field(None, description="wall seconds by phase")
    trace: list[dict[str, Any]] | None = Field(None, description="one entry per iteration of every phase")
    per_trial_log_likelihood: list[Number] | None = None
    # Added by the worker after the fit.
    report: FitReport | None = None
