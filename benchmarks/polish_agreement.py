"""Does the exact-gradient polish make two networks agree where the data speak?

    python -m benchmarks.polish_agreement RECOVERY_LOG --member K [--agents 5,16] [--iterations 300]
        [--max-minutes M] [--threads T] [--log FILE]
    python -m benchmarks.polish_agreement RECOVERY_LOG --summarise FILE [--agents 5,16] [--iterations 300]

`--member K` polishes the fitting ensemble's member K (models.agent.polish, seed K) and fits it
alone to each listed agent's held-out data, remade exactly as benchmarks.recovery made them, from
the ensemble's estimate with one start: the log's `member-fits` condition, with the polished
network in place of the trained one. Run it once per member (two processes use two cores). The
summary pairs the members: per parameter, the median over agents and member pairs of
|θ̂_i − θ̂_j| / √(se_i² + se_j²) (fit scale), for the polished networks and, from the recovery
log's member-fits, for the same networks (and agents) unpolished. The polish makes the networks agree where
the data speak if the polished figure is the smaller. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from benchmarks.recovery import HELDOUT, combined_se_distance, remade_trials
from benchmarks.runlog import RunLog, read_lines
from models.agent.bundle import load_bundle
from models.agent.polish import PolishConfig, polish
from models.inference import FitOptions, fit

_KEY = ("agent", "member", "iterations", "fitter_sha256")


def agreement(spec, lines: list[dict]) -> dict:
    """Per parameter, the median over agents and member pairs of |θ̂_i − θ̂_j| / √(se_i² + se_j²)."""
    by_agent: dict[int, dict[int, dict]] = {}
    for x in lines:
        by_agent.setdefault(x["agent"], {})[x["member"] if "member" in x else x["fitter"]] = x
    out = {}
    for c in spec.theta:
        z = [
            d
            for fits in by_agent.values()
            for a, b in itertools.combinations(sorted(fits), 2)
            if (d := combined_se_distance(c, fits[a], fits[b])) is not None
        ]
        out[c.name] = float(torch.tensor(z, dtype=torch.float64).quantile(0.5)) if z else None
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.polish_agreement")
    parser.add_argument("recovery_log", type=Path)
    parser.add_argument("--member", type=int, default=None)
    parser.add_argument("--agents", default="5,16")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--max-minutes", type=float, default=None)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--log", type=Path, default=None)
    parser.add_argument("--summarise", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    ens = load_bundle("default")
    spec = ens.spec
    recovery = [x for x in read_lines([args.recovery_log]) if x.get("fitter_sha256") == ens.sha256[:12]]
    agents = [int(a) for a in args.agents.split(",") if a]
    ensemble_fits = {x["agent"]: x for x in recovery if x["condition"] == "heldout-network" and x["agent"] in agents}
    if missing := sorted(set(agents) - set(ensemble_fits)):
        parser.error(f"the recovery log has no heldout-network fit of agents {missing}")
    if args.summarise:
        polished = [x for x in read_lines([args.summarise]) if x["iterations"] == args.iterations]
        # The same members' pairs, trained: only those the polished fits have.
        pairs = {(x["agent"], x["member"]) for x in polished}
        trained = [x for x in recovery if x["condition"] == "member-fits" and (x["agent"], x["fitter"]) in pairs]
        report = {
            "benchmark": "polish_agreement",
            "agents": agents,
            "iterations": args.iterations,
            "polished_fits": len(polished),
            "median_pair_distance_polished": agreement(spec, polished),
            "median_pair_distance_trained": agreement(spec, trained),
        }
        print(json.dumps(report))
        return report
    if args.member is None or not 0 <= args.member < ens.size:
        parser.error(f"--member takes one of the ensemble's members, 0 to {ens.size - 1}")
    log = RunLog(args.log, _KEY) if args.log else None
    keys = [
        {"agent": a, "member": args.member, "iterations": args.iterations, "fitter_sha256": ens.sha256[:12]}
        for a in agents
    ]
    logged = [log.get(key) if log is not None else None for key in keys]
    if all(logged):  # a rerun with everything logged neither polishes nor fits
        report = {"benchmark": "polish_agreement", "member": args.member, "fits": len(logged), "polish_s": None}
        print(json.dumps(report))
        return report
    heldout = [load_bundle(p) for p in HELDOUT]
    t0 = time.monotonic()
    cfg = PolishConfig(iterations=args.iterations, max_minutes=args.max_minutes)
    actor, history = polish(spec, ens.member(args.member).actor, cfg, seed=args.member)
    polish_s = time.monotonic() - t0
    network = replace(ens.member(args.member), actor=actor)
    lines = []
    for agent, key, done in zip(agents, keys, logged):
        if done:
            lines.append(done)
            continue
        line = ensemble_fits[agent]
        t1 = time.monotonic()
        options = FitOptions().replaced(seed=line["seed"] * 1000 + agent - 1, start=line["estimate"], starts=1)
        res = fit(network, remade_trials(heldout, line)[0], options)
        lines.append(
            {
                **key,
                "truth": line["truth"],
                "estimate": res.theta,
                "std_errors": res.std_errors,
                "motor_noise": res.motor_noise,
                "log_likelihood": res.log_likelihood,
                "polish": {"eval_return": [h["eval_return"] for h in history], "seconds": polish_s},
                "wall_s": time.monotonic() - t1,
            }
        )
        print(json.dumps(lines[-1]), flush=True)
        if log is not None:
            log.append(lines[-1])
    report = {"benchmark": "polish_agreement", "member": args.member, "fits": len(lines), "polish_s": polish_s}
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
