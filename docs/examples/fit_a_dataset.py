"""Simulate an agent, upload its trials, fit them on the service, wait, print θ̂ and save the report.

Start the service (`make run`), create a key, then run this from the repository root:

    .venv/bin/irc keys create --lab mylab            # prints the key on its last line
    export IRC_API_KEY=irc_...                        # the key; IRC_URL if not http://127.0.0.1:8000
    .venv/bin/python docs/examples/fit_a_dataset.py

It simulates 100 trials of an agent that believes its forward gain is 1.4 (the world's is 2) and
its goal radius 0.5 m, fits them with the default options (a few minutes on two cores), prints
the table of estimates and writes the fit report to fit-report.html. The client itself
(app.client) needs only httpx; the simulation uses the science core of the repository.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path
from typing import Any

from app.client import Client, ClientError, FitResult
from models.agent.bundle import load_bundle
from models.data.simulate import simulate_dataset

THETA = {"gain_v": 1.4, "goal_radius": 0.5}  # the agent's internal model; the rest at the prior centre


def simulate(path: Path, trials: int = 100, seed: int = 1) -> Path:
    """A tidy CSV of `trials` trials of the agent (docs/data-contract.md), from the shipped ensemble."""
    data = simulate_dataset(load_bundle("default"), theta=THETA, trials=trials, seed=seed)
    data.write_csv(path)
    return path


def main(
    url: str | None = None,
    key: str | None = None,
    trials: int = 100,
    report_path: str | None = "fit-report.html",
    **options: Any,
) -> FitResult:
    """url and key default to $IRC_URL and $IRC_API_KEY; `options` are the fit's (docs/api.md)."""
    with tempfile.TemporaryDirectory() as tmp, Client(url, key) as client:
        csv = simulate(Path(tmp) / "simulated-agent.csv", trials)
        dataset = client.upload(csv, {"name": "simulated agent"})
        print(f"dataset {dataset.id}: {dataset.n_trials} trials ({'new' if dataset.created else 'seen before'})")
        fit = client.fit(dataset, **options)
        print(f"fit {fit.id} {fit.status}")
        fit = client.wait(fit, progress=True)  # a progress bar on stderr; raises FitFailed if it fails
        result = client.result(fit)
        print(result.table())
        print("simulated with", ", ".join(f"{k} = {v}" for k, v in THETA.items()))
        if report_path and fit.options.get("report", True):
            print(f"report written to {client.report(fit, report_path)}")
    return result


if __name__ == "__main__":
    try:
        main()
    except ClientError as e:  # the server's problem (or no server): one line, exit status 2
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
