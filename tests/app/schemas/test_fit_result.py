"""The fit's result schema (app/schemas/fit_result.py): it declares every key the result holds, keeps
keys it does not know, serialises a stored result to exactly its keys, and is the type of a fit's
`result` in the OpenAPI."""

from __future__ import annotations

import dataclasses

from app.schemas.fit_result import FitResultOut
from app.schemas.fits import FitOut
from models.inference.result import FitResult

# What the worker adds to FitResult.to_json (worker/fit.py), and what `irc fit --json` adds.
WORKER_CONTEXT = {
    "n_trials": 12,
    "units": {"gain_v": "m/s"},
    "subject": "m1",
    "ensemble": {"name": "firefly", "version": 1, "sha256": "ab" * 32},
}
CLI_CONTEXT = {"dataset": "sim.csv", "n_trials": 12, "units": {}, "ensemble": {"name": "firefly", "sha256": "ab"}}


def _emitted() -> dict:
    """FitResult.to_json of a result whose every field is None: its keys are what any result emits."""
    blank = FitResult(**{f.name: None for f in dataclasses.fields(FitResult)})
    return {**blank.to_json(**{**WORKER_CONTEXT, **CLI_CONTEXT}), "report": None}


def test_every_key_the_result_emits_is_declared():
    undeclared = sorted(set(_emitted()) - {f.alias or name for name, f in FitResultOut.model_fields.items()})
    assert not undeclared, f"FitResult.to_json emits keys app/schemas/fit_result.py does not declare: {undeclared}"


def test_a_result_serialises_to_exactly_its_keys_and_keeps_unknown_ones():
    stored = {
        "n_trials": 12,
        "estimates": {"gain_v": 1.6, "goal_radius": None},
        "intervals_90": {"gain_v": [1.5, 1.7]},
        "sigma_a": 0.05,
        "warnings": [],
        "report": {
            "html": "/v1/fits/x/report",
            "json": "/v1/fits/x/report.json",
            "figures": {"ppc": "/v1/fits/x/report/ppc.png"},
        },
        "bootstrap": {"replicates": 2, "intervals": {"gain_v": [1.4, 1.8]}, "a_newer_key": 1},
        "a_key_of_a_newer_worker": {"any": ["shape"]},
    }
    out = FitResultOut.model_validate(stored).model_dump(mode="json")
    assert out == stored  # no key added (no nulls), none lost, values as stored
    assert FitResultOut.model_validate({"report": {"error": "RuntimeError: x"}}).model_dump() == {
        "report": {"error": "RuntimeError: x"}
    }
    assert FitResultOut.model_validate({"report": None}).model_dump() == {"report": None}


def test_the_worker_emits_a_result_that_validates():
    emitted = _emitted()
    assert FitResultOut.model_validate(emitted).model_dump(mode="json") == emitted


def test_a_fit_resource_has_the_result_schema():
    schema = FitOut.model_json_schema(mode="serialization")
    result = schema["properties"]["result"]["anyOf"]
    assert {"$ref": "#/$defs/FitResultOut"} in result and {"type": "null"} in result
    fields = schema["$defs"]["FitResultOut"]
    assert fields["additionalProperties"] is True
    assert {"estimates", "intervals_90", "sigma_a", "log_likelihood", "report"} <= set(fields["properties"])


def test_the_ensembles_fields_round_trip_as_stored():
    stored = {
        "motor_noise": {"action_v": 0.06, "action_w": 0.04},
        "between_network": {"members": 4, "errors": {"gain_v": 0.1}, "share": {"gain_v": 0.9}},
        "goodness_of_fit": {
            "log_likelihood": 794.4,
            "expected": 646.1,
            "difference": 148.3,
            "sd": 33.0,
            "z": 4.5,
            "per_row": {"simulated_mean": 1.2, "simulated_variance": 0.3},
            "replicates": 2,
            "particles": 128,
            "trials_below": 1,
            "worst_trials": [
                {"trial": 7, "z": -3.4, "log_likelihood": 2.0, "rows": 12},
                {"trial": "m1-3", "z": -3.1, "log_likelihood": 2.5, "rows": 9},
            ],
            "at_box_edge": [{"name": "gain_v", "edge": "upper", "value": 3.0, "box": [1.0, 3.0]}],
        },
    }
    assert FitResultOut.model_validate(stored).model_dump(mode="json") == stored
    assert FitResultOut.model_validate({"between_network": None}).model_dump() == {"between_network": None}
    schema = FitOut.model_json_schema(mode="serialization")["$defs"]
    assert {"members", "errors", "share"} <= set(schema["FitBetweenNetwork"]["properties"])
    assert {"z", "worst_trials", "at_box_edge"} <= set(schema["FitGoodnessOfFit"]["properties"])
