"""Did the search miss, or does the model not fit? For each held-out fit of a recovery log, the
fitting ensemble's log-likelihood of the same data at the truth and at the estimate.

    python -m benchmarks.truth_likelihood RECOVERY_LOG [--condition heldout-network] [--particles 256]
        [--only A-B] [--log FILE] [--threads T]

Each agent's data are made again exactly as benchmarks.recovery made them (its seed, trials and
held-out network); both points get the fit's own motor noise and the same filters' random numbers.
Where ℓ(truth) exceeds ℓ(θ̂) by more than the filters' Monte Carlo error, the fit stopped in a
worse basin than the truth's: a failure of the search, which no interval can allow for; where
ℓ(θ̂) is the higher, the networks' difference moved the maximum (the between-network spread's
business). Two 500-trial filters take a minute or two on one thread. The last line is one JSON
object (the summary); `--log` keeps each agent's line and a rerun fits only what it lacks.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from benchmarks.recovery import HELDOUT, remade_trials
from benchmarks.runlog import RunLog, read_lines
from models.agent.bundle import load_bundle
from models.inference import FitOptions
from models.inference.filtering import paired_variance, run_filters
from models.inference.policy import PolicyModel

_KEY = ("condition", "seed", "trials", "agent", "fitter_sha256", "particles")


def at_truth_and_estimate(fitter, simulators, fit_line: dict, particles: int) -> dict:
    """ℓ of fit_line's data (remade) under `fitter` at its truth and at its estimate, with its motor
    noise, on one generator for both (two filters each: the Monte Carlo error of the difference)."""
    spec = fitter.spec
    data, _ = remade_trials(simulators, fit_line)
    dtype = data.states.dtype
    truth = spec.theta_vector(fit_line["truth"], dtype)  # the remade θ, as logged
    motor = fit_line["motor_noise"]
    sigma = torch.tensor([motor["action_v"], motor["action_w"]], dtype=dtype)
    estimate = spec.theta_vector(fit_line["estimate"], dtype)
    model = PolicyModel(spec, fitter.actor, spec.world.dt)
    options = FitOptions().resolved()
    filters = run_filters(
        model, data, [(truth, sigma), (estimate, sigma)] * 2, particles, torch.Generator().manual_seed(1), options
    )
    at_truth = [f.log_marginal.double() for f in filters[0::2]]
    at_estimate = [f.log_marginal.double() for f in filters[1::2]]
    difference = [t - e for t, e in zip(at_truth, at_estimate)]
    return {
        "log_likelihood_at_truth": float(sum(at_truth).sum() / 2),
        "log_likelihood_at_estimate": float(sum(at_estimate).sum() / 2),
        "truth_minus_estimate": float(sum(difference).sum() / 2),
        # the mean of two independent differences: half the variance of one
        "monte_carlo_se": (0.5 * paired_variance(*difference)) ** 0.5,
        "fit_log_likelihood": fit_line["log_likelihood"],
    }


def summarise(lines: list[dict], fits: dict[int, dict]) -> dict:
    """How many fits stopped below the truth's likelihood (by more than 3 Monte Carlo se), and how
    their intervals held against the others'."""
    missed = [x for x in lines if x["truth_minus_estimate"] > 3 * x["monte_carlo_se"]]

    def held(group: list[dict]) -> list[int]:
        out = [0, 0]
        for x in group:
            f = fits[x["agent"]]
            for name, (lo, hi) in f["intervals"].items():
                out[0] += lo <= f["truth"][name] <= hi
                out[1] += 1
        return out

    rest = [x for x in lines if x not in missed]
    return {
        "agents": len(lines),
        "search_missed": sorted(x["agent"] for x in missed),
        "intervals_held_where_search_missed": held(missed),
        "intervals_held_elsewhere": held(rest),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.truth_likelihood")
    parser.add_argument("recovery_log", help="a benchmarks.recovery --log file")
    parser.add_argument("--condition", default="heldout-network")
    parser.add_argument("--fitter", default="default")
    parser.add_argument("--heldout", default=",".join(HELDOUT))
    parser.add_argument("--particles", type=int, default=256)
    parser.add_argument("--only", metavar="A-B", default=None)
    parser.add_argument("--log", metavar="FILE", default=None)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    fitter = load_bundle(args.fitter)
    simulators = [load_bundle(p) for p in args.heldout.split(",") if p]
    fits = {
        x["agent"]: x
        for x in read_lines([Path(args.recovery_log)])
        if x.get("condition") == args.condition
        and x.get("fitter", 0) == 0
        and x.get("fitter_sha256") == fitter.sha256[:12]
    }
    if not fits:
        parser.error(f"{args.recovery_log} has no {args.condition} fits by {args.fitter}")
    first, _, last = (args.only or f"1-{max(fits)}").partition("-")
    wanted = [a for a in sorted(fits) if int(first) <= a <= int(last)]
    log = RunLog(Path(args.log), _KEY) if args.log else None
    lines = []
    for agent in wanted:
        f = fits[agent]
        key = {k: f[k] for k in _KEY if k != "particles"} | {"particles": args.particles}
        line = log.get(key) if log is not None else None
        if line is None:
            line = {**key, **at_truth_and_estimate(fitter, simulators, f, args.particles)}
            if log is not None:
                log.append(line)
        print(json.dumps(line), file=sys.stderr, flush=True)
        lines.append(line)
    report = {"benchmark": "truth_likelihood", "recovery_log": args.recovery_log, **summarise(lines, fits)}
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
