"""Parameter-recovery benchmark: simulated agents with θ drawn from the prior (world φ fixed, so
θ ≠ φ), N trials each, fitted from random starts with the shipped ensemble.

    python -m benchmarks.recovery [--quick] [--agents K] [--trials N] [--other-ensemble DIR] [--only A-B]
        [--set NAME=VALUE ...]

Reported twice: data simulated by the fitting ensemble itself (the paper's test) and data simulated
by an independently trained ensemble (another seed, same config; `--other-ensemble`, default the
one under benchmarks/data/ when present), so that "recovery" cannot be network quirks. There each
fit also reports how far the two ensembles' actions differ at the agent's θ (policy_disagreement).
Per parameter: median relative error |θ̂ − θ| / θ, median error relative to the prior width,
Pearson r (true vs estimate), coverage of the 90 % Laplace intervals; wall time per fit; and an
error-vs-N curve. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import torch

from models.agent.bundle import load_bundle
from models.inference import FitOptions, Tuning, fit, simulate_like
from models.task.env import rollout, sample_starts
from models.data.trials import Trials

OTHER = Path(__file__).parent / "data" / "firefly-seed1"


def agent_trials(ensemble, theta: torch.Tensor, n: int, seed: int, action_noise: float) -> Trials:
    gen = torch.Generator().manual_seed(seed)
    start = sample_starts(ensemble.spec, n, gen)
    shell = Trials(start.unsqueeze(1), torch.zeros((n, 1, 2)), torch.ones((n, 1), dtype=torch.bool),
                   list(range(1, n + 1)))
    return simulate_like(ensemble, shell, theta, action_noise, gen)


def policy_disagreement(fitter, simulator, theta: torch.Tensor, n: int, seed: int, action_noise: float) -> dict:
    """How differently two ensembles act at the same θ and the same belief: both actors on the
    beliefs of n episodes run by the simulating one (without motor noise). Where they differ by a few
    σ_a, no θ makes the fitting ensemble behave like the other: the other condition's errors are then
    the networks' disagreement, not the fit's."""
    differences = []

    def policy(env):
        features = env.features()
        with torch.no_grad():
            mine, theirs = fitter.actor(features), simulator.actor(features)
        differences.append((mine - theirs).abs()[env.active])
        return theirs

    gen = torch.Generator().manual_seed(seed)
    rollout(simulator.spec, policy, theta.expand(n, -1).clone(), sample_starts(simulator.spec, n, gen), gen)
    d = torch.cat(differences)  # (steps, 2): |Δ linear|, |Δ angular|
    return {"median_abs_difference": dict(zip(("linear", "angular"), d.median(0).values.tolist())),
            "steps_over_2_sigma_a": float((d.max(-1).values > 2 * action_noise).double().mean()), "steps": len(d)}


def _phases(trace: list[dict], timing: dict) -> dict:
    """Iterations and seconds per phase of a fit (multi-start runs count as "starts"): the fit's wall
    time for the phase where its timing has one (the short runs of a batch share their iterations'
    seconds), else the entries' seconds summed. Iterations go by the entries' phase: where the
    sensory check gives the estimate more EM, those are "em" iterations, and their time is the
    sensory check's; scoring's approach on EM's trials is "approach"."""
    out: dict[str, dict] = {}
    for entry in trace:
        name = ("starts" if entry.get("start") is not None else "approach" if entry.get("approach")
                else entry["phase"])
        phase = out.setdefault(name, {"iterations": 0, "seconds": 0.0})
        phase["iterations"] += 1
        phase["seconds"] += entry.get("seconds", 0.0)
    for name, phase in out.items():
        phase["seconds"] = timing.get(name.replace(" ", "_") + "_s", phase["seconds"])
    return out


def _scoring_steps(trace: list[dict]) -> list[dict]:
    """Scoring's iterations, one record each: how the score statistic (squared standard errors to
    the maximum) came down, what each iteration gained and cost, and the filters' worst ESS."""
    keys = ("score_statistic", "score_statistic_sd", "score_noise", "log_likelihood", "gain", "gain_se", "ess_min",
            "gained_beyond_reach", "noise_spiked", "seconds")
    return [{k: e[k] for k in keys if k in e} for e in trace if e.get("phase") == "scoring"]


def _pearson(x: torch.Tensor, y: torch.Tensor) -> float | None:
    """None where undefined (fewer than 3 agents, or no spread): the report stays strict JSON."""
    if len(x) < 3:
        return None
    x, y = x - x.mean(), y - y.mean()
    den = (x.norm() * y.norm()).item()
    return float((x * y).sum()) / den if den > 0 else None


def run_condition(fitter, simulator, spec, agents: int, trials: int, options: FitOptions, seed: int,
                  action_noise: float, only: range | None = None) -> dict:
    """only: fit just these agents (numbered from 1) of the K; the others' θ are still drawn, so
    agent k is the same agent in every slice of the run."""
    gen = torch.Generator().manual_seed(seed)
    walls, fits = [], []
    for k in range(agents):
        theta = spec.sample_theta((), gen)
        if only is not None and k + 1 not in only:
            continue
        data = agent_trials(simulator, theta, trials, seed * 1000 + k, action_noise)
        t0 = time.monotonic()
        res = fit(fitter, data, options.replaced(seed=seed * 1000 + k))
        walls.append(time.monotonic() - t0)
        fits.append({"agent": k + 1, "trials": trials, "truth": spec.theta_dict(theta), "estimate": res.theta,
                     "sigma_a": res.sigma_a, "intervals": res.intervals, "std_errors": res.std_errors,
                     "monte_carlo_errors": res.monte_carlo_errors, "off_maximum_errors": res.off_maximum_errors,
                     "iterations": res.iterations,
                     "converged": res.converged, "wall_s": walls[-1], "log_likelihood": res.log_likelihood,
                     "sensory_check": res.sensory_check, "phases": _phases(res.trace, res.timing), "timing": res.timing,
                     "score_at_estimate": res.score_at_estimate, "refinement": res.refinement,
                     "scoring_steps": _scoring_steps(res.trace)})
        if simulator is not fitter:
            fits[-1]["policy_disagreement"] = policy_disagreement(fitter, simulator, theta, min(trials, 200),
                                                                  seed * 1000 + k, action_noise)
        # One JSON line per fit on stderr: a long run that is stopped early can still be summarised
        # (--summarise FILE).
        print(json.dumps(fits[-1]), file=sys.stderr, flush=True)
    out = {"agents": agents, "trials": trials, **summarise(spec, fits)}
    if simulator is not fitter:
        out["median_steps_over_2_sigma_a"] = _median([f["policy_disagreement"]["steps_over_2_sigma_a"] for f in fits])
    return out


def _standard_errors(component, fits: list[dict]) -> tuple[list[float], list[float]]:
    """Per fit that reported one: |θ̂ − θ| / SE, and the SE as a fraction of θ̂, both in the fit
    scale (log for log-uniform components, where the SE is already relative)."""
    z, rel = [], []
    for f in fits:
        se = f.get("std_errors", {}).get(component.name)
        if se:
            est, true = f["estimate"][component.name], f["truth"][component.name]
            err = math.log(est / true) if component.log else est - true
            z.append(abs(err) / se)
            rel.append(se if component.log else se / max(abs(est), 1e-12))
    return z, rel


def _median(x: list[float]) -> float | None:
    return float(torch.tensor(x).median()) if x else None


def summarise(spec, fits: list[dict]) -> dict:
    """Per-parameter error, correlation and coverage over fits (dicts with truth, estimate, intervals)."""
    true = torch.tensor([[f["truth"][n] for n in spec.theta_names] for f in fits], dtype=torch.float64)
    est = torch.tensor([[f["estimate"][n] for n in spec.theta_names] for f in fits], dtype=torch.float64)
    covered = [[n in f["intervals"] and f["intervals"][n][0] <= f["truth"][n] <= f["intervals"][n][1]
                for n in spec.theta_names] for f in fits]
    walls = [f["wall_s"] for f in fits]
    low, high = spec.theta_bounds(torch.float64)
    rel = (est - true).abs() / true.abs().clamp_min(1e-12)
    width = (est - true).abs() / (high - low)
    cov = torch.tensor(covered, dtype=torch.float64)
    done = torch.tensor([bool(f["converged"]) for f in fits])
    per = {}
    for i, name in enumerate(spec.theta_names):
        z, rel_se = _standard_errors(spec.theta[i], fits)
        per[name] = {"median_relative_error": float(rel[:, i].median()),
                     "median_error_over_prior_width": float(width[:, i].median()),
                     "pearson_r": _pearson(true[:, i], est[:, i]), "coverage_90": float(cov[:, i].mean()),
                     # the same over the fits that converged (a capped fit can be far from its maximum)
                     "coverage_90_converged": float(cov[done, i].mean()) if bool(done.any()) else None,
                     # about 0.67 when the standard errors are right
                     "median_abs_z": _median(z),
                     # what the information allows: a miss with a large one is a flat direction
                     "median_relative_std_error": _median(rel_se)}
    return {"fits_done": len(fits), "per_parameter": per, "wall_s_per_fit": sum(walls) / len(walls),
            "wall_s_max": max(walls), "converged": sum(f["converged"] for f in fits),
            "sensory_check_switched": sum(bool((f.get("sensory_check") or {}).get("switched")) for f in fits),
            "fits": fits}


_OPTION_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,), "None": (type(None),)}


def fit_option(text: str) -> tuple[str, object]:
    """NAME=VALUE for --set: a FitOptions field (not fixed or start) and a JSON value of its type
    (64, 0.5, true, null, or a bare word for a string field). ValueError names what is wrong."""
    name, eq, raw = text.partition("=")
    fields = {f.name: f for f in dataclasses.fields(FitOptions) + dataclasses.fields(Tuning)
              if f.name not in ("fixed", "start", "tuning")}
    if not eq or name not in fields:
        raise ValueError(f"expected NAME=VALUE with NAME one of {', '.join(fields)}; got {text!r}")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    allowed = [t for part in str(fields[name].type).split("|") for t in _OPTION_TYPES[part.strip()]]
    # bool is an int to isinstance: an int field takes no true/false
    if not any(type(value) is t or (t is float and type(value) is int) for t in allowed):
        raise ValueError(f"{text!r}: {name} takes {fields[name].type}")
    return name, value


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recovery")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--agents", type=int, default=None)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--particles", type=int, default=None)
    parser.add_argument("--curve", default=None, help="comma-separated N for the error-vs-N curve, or none")
    parser.add_argument("--conditions", default="self,other",
                        help="which to run: self, other or both (comma-separated), or none (the error-vs-N "
                             "curve only); run them as separate processes to use two cores")
    parser.add_argument("--other-ensemble", default=str(OTHER))
    parser.add_argument("--action-noise", type=float, default=0.05)
    parser.add_argument("--optimizer", choices=("adam", "scoring"), default=None,
                        help="the fit's optimizer (default: the fit's own default, scoring; adam under --quick)")
    parser.add_argument("--only", metavar="A-B", default=None,
                        help="fit only agents A to B of the K (the same agents as in the whole run): run "
                             "slices as separate processes to use more cores, then --summarise their stderr")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", metavar="NAME=VALUE", action="append", default=[], dest="overrides",
                        help="override a FitOptions field (repeatable), e.g. --set scoring_particles=64: to "
                             "measure what a setting buys in time and calibration")
    parser.add_argument("--summarise", metavar="FILE", default=None,
                        help="summarise the per-fit JSON lines a run wrote on stderr, instead of running")
    args = parser.parse_args(argv)
    if args.summarise:
        lines = [json.loads(x) for x in Path(args.summarise).read_text().splitlines() if x.startswith("{")]
        report = {"benchmark": "recovery", "summary_of": args.summarise, **summarise(load_bundle("default").spec, lines)}
        print(json.dumps(report))
        return report
    if args.threads:
        torch.set_num_threads(args.threads)
    quick = args.quick
    agents = args.agents or (2 if quick else 20)
    trials = args.trials or (40 if quick else 500)
    if args.curve == "none":
        curve = []
    else:
        curve = [int(x) for x in args.curve.split(",")] if args.curve else ([] if quick else [50, 100, 200, 500, 1000])
    conditions = {c.strip() for c in args.conditions.split(",")} - {"none"}
    only = None
    if args.only:
        first, _, last = args.only.partition("-")
        if not (first.isdigit() and last.isdigit() and 1 <= int(first) <= int(last) <= agents):
            parser.error(f"--only takes A-B with 1 ≤ A ≤ B ≤ {agents} (the number of agents)")
        only = range(int(first), int(last) + 1)
    if not conditions <= {"self", "other"}:
        parser.error("--conditions takes self, other, self,other or none")
    try:
        overrides = dict(fit_option(x) for x in args.overrides)
    except ValueError as e:
        parser.error(f"--set: {e}")
    # The defaults a lab gets (FitOptions, the API's and `irc fit`'s), less what --set overrides. --quick checks the machinery
    # in under a minute: one start, few particles and iterations, and adam unless told otherwise.
    if quick:
        options = FitOptions.of(optimizer=args.optimizer or "adam", particles=args.particles or 12, max_iterations=4,
                                m_steps=5, lr=0.08, starts=1)
    else:
        options = FitOptions(optimizer=args.optimizer, particles=args.particles)
    options = options.replaced(**overrides).resolved()
    ens = load_bundle("default")
    spec = ens.spec
    report = {"benchmark": "recovery", "quick": quick, "threads": torch.get_num_threads(),
              "fitting_ensemble": ens.sha256[:12], "options": {k: v for k, v in options.flat().items()
                                                                 if k not in ("fixed", "start")}}
    t0 = time.monotonic()
    if "self" in conditions:
        report["self"] = run_condition(ens, ens, spec, agents, trials, options, args.seed, args.action_noise, only)
    other_path = Path(args.other_ensemble)
    if "other" not in conditions:
        pass
    elif (other_path / "manifest.json").exists():
        other = load_bundle(other_path)
        report["other_ensemble"] = {"path": str(other_path), "sha256": other.sha256[:12], "seed": other.manifest["seed"]}
        report["other"] = run_condition(ens, other, spec, agents, trials, options, args.seed + 1, args.action_noise,
                                        only)
    else:
        report["other_ensemble"] = None
        report["other_missing"] = f"no bundle at {other_path}"
    report["error_vs_n"] = []
    for n in curve:
        r = run_condition(ens, ens, spec, max(3, agents // 4), n, options, args.seed + 2, args.action_noise)
        report["error_vs_n"].append({"trials": n, "median_relative_error": {
            k: v["median_relative_error"] for k, v in r["per_parameter"].items()}, "wall_s_per_fit": r["wall_s_per_fit"]})
    report["wall_s"] = time.monotonic() - t0
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
