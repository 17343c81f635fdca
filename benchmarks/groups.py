"""Group-fit benchmark: simulated groups of animals whose θ come from a known population, each
subject (and condition) fitted on its own, then the hierarchical model (models.inference.group).

    python -m benchmarks.groups [--quick] [--groups G] [--subjects S] [--trials N] [--spread SD]
        [--effect SIZE] [--simulator DIR] [--fitter REF] [--seed S] [--threads T]
        [--summarise FILE] [--log FILE]

Per group: a population median θ drawn from the middle half of the prior box (on the population
scale: logit of the box, ln θ for log-uniform components), a spread SD (0.3) on that scale for
every component, S subjects (20) drawn from it, N trials (100) each simulated by a network that is
in no fitting ensemble (--simulator, default benchmarks/data/heldout-seed301) with the rig's motor
noise; every subject fitted with the defaults a lab gets. With --effect SIZE each subject is seen
in two conditions and goal_radius shifts by SIZE population spreads in the second (SIZE 0: the
false-positive check, the model still estimating the shift).

Reports, over the groups: the population medians' relative errors, the spreads' relative errors,
the 90 % intervals' coverage of the true medians, the per-subject error (population scale) of the
shrunk estimates against the independent fits', and with --effect the test's rejections at 10 %.
Each cell fit is one JSON line on stderr; --summarise FILE reruns the population stage on them.
Repeated groups are hours of fits: `--log FILE` keeps each finished cell (with the run's seed,
sizes, spread, effect and fitter) and a rerun with the same file fits only the missing cells
(benchmarks/runlog.py). The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

from benchmarks.recovery import HELDOUT, agent_trials
from benchmarks.runlog import RunLog
from models.agent.bundle import load_bundle
from models.inference import FitOptions, fit
from models.inference.group import Cell, GroupModel, fit_group, from_population_scale, to_population_scale
from models.task.spec import TaskSpec

EFFECT_COMPONENT = "goal_radius"
# What a logged cell is keyed by: the run's arguments and the cell.
LOG_KEY = (
    "quick",
    "seed",
    "subjects",
    "trials",
    "spread",
    "effect",
    "fitter_sha256",
    "simulator_seed",
    "group",
    "subject",
    "condition",
)
CONDITIONS = ("baseline", "treated")


def population(spec: TaskSpec, gen: torch.Generator) -> torch.Tensor:
    """(D,) population medians on the population scale, from the middle half of the box."""
    u = torch.rand(spec.theta_dim, generator=gen, dtype=torch.float64) - 0.5
    theta = spec.theta_from_unit(u)
    return torch.tensor([to_population_scale(c, float(t))[0] for c, t in zip(spec.theta, theta)], dtype=torch.float64)


def subject_theta(spec: TaskSpec, y: torch.Tensor) -> torch.Tensor:
    return torch.tensor([from_population_scale(c, float(v)) for c, v in zip(spec.theta, y)], dtype=torch.float32)


def _cell_record(
    group: int, subject: int, condition: str | None, truth: torch.Tensor, spec, result, wall: float
) -> dict:
    out = result.to_json()
    keep = ("estimates", "intervals_90", "std_errors", "correlation", "free", "fixed", "converged", "warnings")
    return {
        "group": group,
        "subject": f"s{subject:02d}",
        "condition": condition,
        "truth_scale": truth.tolist(),
        "result": {k: out[k] for k in keep},
        "wall_s": wall,
    }


def summarise(spec: TaskSpec, records: list[dict], populations: dict[int, dict], effect: float | None) -> dict:
    """The population stage on each group's cells, scored against the truth."""
    model = GroupModel(effects=(EFFECT_COMPONENT,) if effect is not None else ())
    names = spec.theta_names
    groups = sorted({r["group"] for r in records})
    rel_mean: dict[str, list[float]] = {n: [] for n in names}
    rel_spread: dict[str, list[float]] = {n: [] for n in names}
    covered = {n: 0 for n in names}
    shrunk_sq, independent_sq = {n: 0.0 for n in names}, {n: 0.0 for n in names}
    rejections, cells_total, groups_fitted = 0, 0, 0
    for g in groups:
        mine = [r for r in records if r["group"] == g]
        cells = [Cell.from_result(spec, r["subject"], r["condition"], r["result"]) for r in mine]
        result = fit_group(spec, cells, model).to_json()
        groups_fitted += 1
        truth = populations[g]
        for j, n in enumerate(names):
            c = spec.theta[j]
            true_median = from_population_scale(c, truth["median"][j])
            entry = result["population"][n]
            rel_mean[n].append(abs(entry["mean"] - true_median) / true_median)
            rel_spread[n].append(abs(entry["spread"] - truth["spread"]) / truth["spread"])
            low, high = entry["interval_90"]
            covered[n] += low <= true_median <= high
        for r, s in zip(mine, result["subjects"]):
            for j, n in enumerate(names):
                c = spec.theta[j]
                y_true = r["truth_scale"][j]
                shrunk_sq[n] += (to_population_scale(c, s["estimates"][n])[0] - y_true) ** 2
                independent_sq[n] += (to_population_scale(c, r["result"]["estimates"][n])[0] - y_true) ** 2
        cells_total += len(mine)
        if effect is not None:
            rejections += result["effects"][EFFECT_COMPONENT]["test"]["p_value"] < 0.10

    def median(x: list[float]) -> float | None:
        return float(torch.tensor(x, dtype=torch.float64).quantile(0.5)) if x else None  # even: the middle two's mean

    out = {
        "groups": groups_fitted,
        "cells": cells_total,
        "median_relative_error_of_median": {n: median(rel_mean[n]) for n in names},
        "median_relative_error_of_spread": {n: median(rel_spread[n]) for n in names},
        "coverage_90_of_median": {n: covered[n] / max(groups_fitted, 1) for n in names},
        "rmse_shrunk_over_independent": {n: math.sqrt(shrunk_sq[n] / max(independent_sq[n], 1e-300)) for n in names},
    }
    if effect is not None:
        out["effect_size_in_spreads"] = effect
        out["rejections_at_10_percent"] = rejections / max(groups_fitted, 1)
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.groups", description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="2 subjects × 24 trials, cheap fits: the machinery")
    parser.add_argument("--groups", type=int, default=1)
    parser.add_argument("--subjects", type=int, default=None)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--spread", type=float, default=0.3, help="population spread on the population scale")
    parser.add_argument("--effect", type=float, default=None, help="condition effect on goal_radius, in spreads")
    parser.add_argument("--simulator", default=HELDOUT[0] if HELDOUT else None)
    parser.add_argument("--fitter", default="default")
    parser.add_argument("--action-noise", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--summarise", metavar="FILE", default=None, help="the population stage on a run's stderr")
    parser.add_argument("--log", metavar="FILE", default=None, help="keep finished cells; continue from them")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if not args.simulator or not (Path(args.simulator) / "manifest.json").exists():
        parser.error("--simulator needs a network bundle that is in no fitting ensemble")
    fitter, simulator = load_bundle(args.fitter), load_bundle(args.simulator)
    if simulator.manifest["seed"] in {fitter.member(k).manifest["seed"] for k in range(fitter.size)}:
        parser.error("the simulating network is one of the fitter's")
    spec = fitter.spec
    quick = args.quick
    subjects = args.subjects or (3 if quick else 20)
    trials = args.trials or (24 if quick else 100)
    options = (
        FitOptions.of(optimizer="adam", particles=12, max_iterations=4, m_steps=5, lr=0.08, starts=1)
        if quick
        else FitOptions()
    ).resolved()
    conditions: tuple[str | None, ...] = CONDITIONS if args.effect is not None else (None,)

    gen = torch.Generator().manual_seed(args.seed)
    populations: dict[int, dict] = {}
    plan = []
    for g in range(args.groups):
        median = population(spec, gen)
        populations[g] = {"median": median.tolist(), "spread": args.spread}
        for s in range(subjects):
            y = median + args.spread * torch.randn(spec.theta_dim, generator=gen, dtype=torch.float64)
            for condition in conditions:
                shifted = y.clone()
                if condition == CONDITIONS[1]:
                    shifted[spec.index(EFFECT_COMPONENT)] += args.effect * args.spread
                plan.append((g, s, condition, shifted))

    records = []
    if args.summarise:
        records = [json.loads(x) for x in Path(args.summarise).read_text().splitlines() if x.startswith("{")]
    else:
        log = RunLog(Path(args.log), LOG_KEY) if args.log else None
        run = {
            "quick": quick,
            "seed": args.seed,
            "subjects": subjects,
            "trials": trials,
            "spread": args.spread,
            "effect": args.effect,
            "fitter_sha256": fitter.sha256[:12],
            "simulator_seed": simulator.manifest["seed"],
        }
        for k, (g, s, condition, y) in enumerate(plan):
            key = {**run, "group": g, "subject": f"s{s:02d}", "condition": condition}
            record = log.get(key) if log is not None else None
            if record is None:
                data = agent_trials(
                    simulator, subject_theta(spec, y), trials, args.seed * 100_000 + k, args.action_noise
                )
                t0 = time.monotonic()
                result = fit(fitter, data, options.replaced(seed=args.seed * 100_000 + k))
                record = {**_cell_record(g, s, condition, y, spec, result, time.monotonic() - t0), **key}
                if log is not None:
                    log.append(record)
            records.append(record)
            print(json.dumps(records[-1]), file=sys.stderr, flush=True)
    # A cell's true value is its own (shifted) one; the truths in the records are checked against
    # the plan so a summarised file belongs to these arguments.
    planned = {(g, f"s{s:02d}", c): y.tolist() for g, s, c, y in plan}
    for r in records:
        if planned.get((r["group"], r["subject"], r["condition"])) != r["truth_scale"]:
            parser.error("the records do not belong to this run's arguments (seed, groups, subjects, spread, effect)")
    report = {
        "benchmark": "groups",
        "quick": quick,
        "threads": torch.get_num_threads(),
        "subjects": subjects,
        "trials": trials,
        "spread": args.spread,
        "fitter": args.fitter,
        "simulator": args.simulator,
        "seed": args.seed,
        "fit_wall_s_mean": sum(r["wall_s"] for r in records) / max(len(records), 1),
        **summarise(spec, records, populations, args.effect),
    }
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
