"""Parameter-recovery benchmark: simulated agents with θ drawn from the prior (world φ fixed, so
θ ≠ φ), N trials each, fitted from random starts with an ensemble (default: the shipped one).

    python -m benchmarks.recovery [--quick] [--agents K] [--trials N] [--conditions self,heldout-network,...]
        [--fitter DIR] [--heldout DIR,DIR] [--second-fitter DIR] [--only A-B] [--set NAME=VALUE ...]
        [--log FILE]
    python -m benchmarks.recovery --summarise FILE [FILE ...]

Conditions (the data of agent k):
- `self`: simulated by the fitting ensemble's own networks (member k mod K): the paper's test;
- `heldout-network`: simulated by networks of the same recipe trained with seeds that are in no
  fitting ensemble (`--heldout`, default benchmarks/data/heldout-*), network k mod H, so that
  "recovery" cannot be network quirks; each fit also reports how far the fitter's mean action and
  the data's network differ at the agent's θ (policy_disagreement);
- `reproducibility`: the held-out networks' data fitted once by the fitter and once by a second
  ensemble trained from disjoint seeds (`--second-fitter`): per parameter the median
  |θ̂₁ − θ̂₂| in combined standard errors;
- `member-fits`: the held-out networks' data fitted by each of the fitter's K networks alone,
  each started at the ensemble's estimate (the heldout-network fit, run first where the log lacks
  it): how far apart the members' own maxima lie against the one-Newton-step spread the intervals
  use, and how Rubin's rules over the member fits would cover (pooled_member_fits);
- `member-refits`: the same, but each member's likelihood is the one behind its score in the
  between-network spread (member k's action with the ensemble's spread), maximised from the
  ensemble's estimate and motor noise by scoring alone (no intervals): whether the one Newton step
  or the missing spread is what understates the members' distance;
- `other`: simulated by one other network given by `--other-ensemble` (the older, single-network
  comparison).
Per parameter: median relative error |θ̂ − θ| / θ, median error relative to the prior width,
Pearson r (true vs estimate), coverage of the 90 % Laplace intervals; wall time per fit; and an
error-vs-N curve. The last line of output is one JSON object.

A 20-agent condition is 20–40 fits of minutes each: `--log FILE` keeps every finished fit (with
the commit and CPU it ran on) and a rerun with the same FILE fits only what is missing, so a run
can be stopped, sliced over processes (`--only`) and continued another day;
benchmarks/results/ holds the logs behind the figures in docs/history/measurements.md.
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

from benchmarks.runlog import RunLog, read_lines
from models.agent.bundle import load_bundle
from models.agent.training import recipe_differences
from models.data.trials import Trials
from models.inference import FitOptions, Tuning, fit, simulate_like
from models.inference.intervals import rubin_degrees_of_freedom, student_t_quantile
from models.task.env import rollout, sample_starts

DATA = Path(__file__).parent / "data"
OTHER = DATA / "firefly-seed1"
HELDOUT = sorted(str(p) for p in DATA.glob("heldout-*") if (p / "manifest.json").exists())
SECOND = DATA / "firefly-disjoint"


_LOG_KEY = ("condition", "seed", "trials", "agent", "fitter", "fitter_sha256")


def fit_log(path: Path) -> RunLog:
    """The recovery benchmark's log: fits keyed by condition, agent seed, trials, agent, fitter
    index and the fitter's sha256 (benchmarks/runlog.py)."""
    return RunLog(path, _LOG_KEY)


def agent_trials(ensemble, theta: torch.Tensor, n: int, seed: int, action_noise: float) -> Trials:
    gen = torch.Generator().manual_seed(seed)
    start = sample_starts(ensemble.spec, n, gen)
    shell = Trials(
        start.unsqueeze(1), torch.zeros((n, 1, 2)), torch.ones((n, 1), dtype=torch.bool), list(range(1, n + 1))
    )
    return simulate_like(ensemble, shell, theta, action_noise, gen)


def remade_trials(simulators, fit_line: dict) -> tuple[Trials, torch.Tensor]:
    """A logged fit's data made again exactly as run_condition made them (its seed, agent, trials,
    motor noise; network k mod len of `simulators`), and the agent's θ. ValueError where the remade
    θ is not the log's truth (another seed or spec)."""
    spec = simulators[0].spec
    seed, k = fit_line["seed"], fit_line["agent"] - 1
    gen = torch.Generator().manual_seed(seed)
    for _ in range(k + 1):  # agent k's θ is the (k + 1)-th draw of the run's generator
        theta = spec.sample_theta((), gen)
    if not torch.allclose(spec.theta_vector(fit_line["truth"], torch.float64), theta.double(), rtol=1e-5):
        raise ValueError(f"agent {k + 1}: the remade θ is not the log's truth (another seed or spec?)")
    # Logs older than the `action_noise` field were all made at the default motor noise.
    noise = fit_line.get("action_noise", 0.05)
    return agent_trials(simulators[k % len(simulators)], theta, fit_line["trials"], seed * 1000 + k, noise), theta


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
    return {
        "median_abs_difference": dict(zip(("linear", "angular"), d.median(0).values.tolist())),
        "steps_over_2_sigma_a": float((d.max(-1).values > 2 * action_noise).double().mean()),
        "steps": len(d),
    }


def _phases(trace: list[dict], timing: dict) -> dict:
    """Iterations and seconds per phase of a fit (multi-start runs count as "starts"): the fit's wall
    time for the phase where its timing has one (the short runs of a batch share their iterations'
    seconds), else the entries' seconds summed. Iterations go by the entries' phase: where the
    sensory check gives the estimate more EM, those are "em" iterations, and their time is the
    sensory check's; scoring's approach on EM's trials is "approach"."""
    out: dict[str, dict] = {}
    for entry in trace:
        name = "starts" if entry.get("start") is not None else "approach" if entry.get("approach") else entry["phase"]
        phase = out.setdefault(name, {"iterations": 0, "seconds": 0.0})
        phase["iterations"] += 1
        phase["seconds"] += entry.get("seconds", 0.0)
    for name, phase in out.items():
        phase["seconds"] = timing.get(name.replace(" ", "_") + "_s", phase["seconds"])
    return out


def _scoring_steps(trace: list[dict]) -> list[dict]:
    """Scoring's iterations, one record each: how the score statistic (squared standard errors to
    the maximum) came down, what each iteration gained and cost, and the filters' worst ESS."""
    keys = (
        "score_statistic",
        "score_statistic_sd",
        "score_noise",
        "log_likelihood",
        "gain",
        "gain_se",
        "ess_min",
        "gained_beyond_reach",
        "noise_spiked",
        "seconds",
    )
    return [{k: e[k] for k in keys if k in e} for e in trace if e.get("phase") == "scoring"]


def _pearson(x: torch.Tensor, y: torch.Tensor) -> float | None:
    """None where undefined (fewer than 3 agents, or no spread): the report stays strict JSON."""
    if len(x) < 3:
        return None
    x, y = x - x.mean(), y - y.mean()
    den = (x.norm() * y.norm()).item()
    return float((x * y).sum()) / den if den > 0 else None


def _record(k: int, trials: int, spec, theta: torch.Tensor, res, wall: float, simulator: str) -> dict:
    return {
        "agent": k + 1,
        "trials": trials,
        "simulator": simulator,
        "truth": spec.theta_dict(theta),
        "estimate": res.theta,
        "sigma_a": res.sigma_a,
        "motor_noise": res.motor_noise,
        "intervals": res.intervals,
        "std_errors": res.std_errors,
        "monte_carlo_errors": res.monte_carlo_errors,
        "off_maximum_errors": res.off_maximum_errors,
        "between_network": res.between_network,
        "goodness_z": (res.goodness_of_fit or {}).get("z"),
        "warnings": res.warnings,
        "iterations": res.iterations,
        "converged": res.converged,
        "wall_s": wall,
        "log_likelihood": res.log_likelihood,
        "sensory_check": res.sensory_check,
        "phases": _phases(res.trace, res.timing),
        "timing": res.timing,
        "score_at_estimate": res.score_at_estimate,
        "refinement": res.refinement,
        "scoring_steps": _scoring_steps(res.trace),
    }


def run_condition(
    fitters,
    simulators,
    spec,
    agents: int,
    trials: int,
    options: FitOptions,
    seed: int,
    action_noise: float,
    only: range | None = None,
    names: list[str] | None = None,
    condition: str | list[str] = "",
    log: RunLog | None = None,
    starts: dict[int, dict] | None = None,
    members: list[int] | None = None,
) -> dict:
    """Agent k's data from simulators[k mod len] (one-network bundles), fitted by each of fitters
    (one, two for reproducibility, K for the member conditions). only: fit just these agents
    (numbered from 1) of the K; the others' θ are still drawn, so agent k is the same agent in
    every slice of the run. log: fits it already holds for this condition, seed, trial count and
    fitter are taken from it, not refitted; new ones are appended. condition: its name in the log,
    or one per fitter (reproducibility's first fitter is the heldout-network condition's fit of the
    same data, logged once for both). starts: agent number → the fit options every fitter's fit of
    that agent starts from (`start`, the θ; one start; member-fits and member-refits start each
    member at the ensemble's estimate); agents without one are skipped. members: fitter j's fits
    are under its member members[j] with the ensemble's spread (fit's `member`; member-refits)."""
    fitters = fitters if isinstance(fitters, list) else [fitters]
    labels = condition if isinstance(condition, list) else [condition] * len(fitters)
    gen = torch.Generator().manual_seed(seed)
    runs: list[list[dict]] = [[] for _ in fitters]
    for k in range(agents):
        theta = spec.sample_theta((), gen)
        if (only is not None and k + 1 not in only) or (starts is not None and k + 1 not in starts):
            continue
        simulator = simulators[k % len(simulators)]
        label = names[k % len(names)] if names else str(k % len(simulators))
        keys = [
            dict(condition=labels[j], seed=seed, trials=trials, agent=k + 1, fitter=j, fitter_sha256=f.sha256[:12])
            for j, f in enumerate(fitters)
        ]
        if log is not None and all(log.get(key) for key in keys):
            for j, key in enumerate(keys):
                runs[j].append(log.get(key))
            continue
        data = agent_trials(simulator, theta, trials, seed * 1000 + k, action_noise)
        for j, fitter in enumerate(fitters):
            if log is not None and log.get(keys[j]):
                runs[j].append(log.get(keys[j]))
                continue
            t0 = time.monotonic()
            agent_options = options.replaced(seed=seed * 1000 + k)
            if starts is not None:
                agent_options = agent_options.replaced(**starts[k + 1], starts=1)
            res = fit(fitter, data, agent_options, **({} if members is None else {"member": members[j]}))
            runs[j].append(_record(k, trials, spec, theta, res, time.monotonic() - t0, label))
            if simulator.actor is not fitter.actor:
                runs[j][-1]["policy_disagreement"] = policy_disagreement(
                    fitter, simulator, theta, min(trials, 200), seed * 1000 + k, action_noise
                )
            runs[j][-1].update(keys[j], action_noise=action_noise)
            # One JSON line per fit on stderr, and in the log when there is one: a long run that is
            # stopped early can still be summarised (--summarise FILE) or continued (--log FILE).
            print(json.dumps(runs[j][-1]), file=sys.stderr, flush=True)
            if log is not None:
                log.append(runs[j][-1])
    out = {"agents": agents, "trials": trials, **summarise(spec, runs[0])}
    disagreement = [f["policy_disagreement"]["steps_over_2_sigma_a"] for f in runs[0] if "policy_disagreement" in f]
    if disagreement:
        out["median_steps_over_2_sigma_a"] = _median(disagreement)
    if len(fitters) == 2:
        out["second_fitter"] = summarise(spec, runs[1])
        out["reproducibility"] = reproducibility(spec, runs[0], runs[1])
    if len(fitters) > 1:
        out["later_fitters_fits"] = runs[1:]
    return out


def every_fitters_fits(run: dict) -> list[dict]:
    """A run_condition report's fits of all its fitters (the first's and later_fitters_fits)."""
    return run["fits"] + [f for fits in run.get("later_fitters_fits", []) for f in fits]


def combined_se_distance(component, a: dict, b: dict) -> float | None:
    """|θ̂_a − θ̂_b| / √(se_a² + se_b²) of one component in its fit scale (log for log-uniform
    components) for two fits of the same data; None where either has no standard error."""
    sa, sb = a["std_errors"].get(component.name), b["std_errors"].get(component.name)
    if not sa or not sb:
        return None
    x, y = a["estimate"][component.name], b["estimate"][component.name]
    d = math.log(x / y) if component.log else x - y
    return abs(d) / math.hypot(sa, sb)


def reproducibility(spec, first: list[dict], second: list[dict]) -> dict:
    """Per parameter, over the agents both fitted: the median |θ̂₁ − θ̂₂| / √(se₁² + se₂²) in the fit
    scale (log for log-uniform components), and how many agents stay within 1."""
    out = {}
    # Paired by agent: slices of a run (--only) summarised together need not list agents in step.
    by_agent = {f["agent"]: f for f in second}
    pairs = [(a, by_agent[a["agent"]]) for a in first if a["agent"] in by_agent]
    for c in spec.theta:
        z = [d for a, b in pairs if (d := combined_se_distance(c, a, b)) is not None]
        out[c.name] = {"median_combined_se": _median(z), "within_1": sum(v <= 1 for v in z), "agents": len(z)}
    return out


def pooled_member_fits(spec, ensemble_fits: list[dict], member_fits: list[dict]) -> dict:
    """The member-fits and member-refits conditions' summary, per parameter over the agents whose K
    members all have a fit (each member alone, or with the ensemble's spread, started at the
    ensemble's θ̂) beside the ensemble's own fit, in the fit scale (log for log-uniform components):
    - `between_variance_ratio`: the members' refitted spread, (1 + 1/K) var_k(θ̂_k), over the
      ensemble fit's one-Newton-step between-network variance (its `between_network.errors`²),
      median over agents: about 1 where the one-step response measures the member fits' spread;
    - `coverage_90_pooled`: Rubin's rules over the member fits (the estimate their mean, the
      variance the mean of their own plus (1 + 1/K) their spread, Student's t on Rubin's
      degrees of freedom): how often the 90 % interval holds the truth (None where the member
      fits have no intervals of their own, as member-refits' have not);
    - `coverage_90_ensemble_with_refit_spread`: the ensemble's estimate with its within-data
      variance and the refitted spread in place of the one-step one;
    - `median_abs_z_pooled`: |pooled estimate − truth| / its se (about 0.67 when calibrated);
    - `median_width_of_box_ensemble[_with_refit_spread]`: the ensemble's 90 % interval as a share of
      the prior box (fit scale, at most 1), as it reported it and with the refitted spread: what
      the coverage costs.
    Over all parameters, `median_width_of_box_*` again (the median over every agent and parameter)."""
    ensemble = {f["agent"]: f for f in ensemble_fits}
    by_agent: dict[int, dict[int, dict]] = {}
    for f in member_fits:
        by_agent.setdefault(f["agent"], {})[f["fitter"]] = f
    # K from the ensemble's fits (an agent whose members are not all fitted yet is left out)
    size = next((f["between_network"]["members"] for f in ensemble_fits if f.get("between_network")), 0)
    complete = sorted(a for a, fits in by_agent.items() if len(fits) == size >= 2 and a in ensemble)

    def interval_error(estimate: float, truth: float, within: float, between: float) -> tuple[bool, float, float]:
        """Whether the t interval (Rubin's degrees of freedom) holds the truth, |error| / se, and
        the interval's half-width."""
        se = math.sqrt(within + between)
        df = rubin_degrees_of_freedom(torch.tensor([within]), torch.tensor([between]), size).item()
        half = student_t_quantile(0.95, df) * se
        return abs(estimate - truth) <= half, abs(estimate - truth) / se, half

    per: dict[str, dict] = {}
    all_widths: list[float] = []
    all_own_widths: list[float] = []
    for c in spec.theta:

        def scale(x: float) -> float:
            return math.log(x) if c.log else x

        ratios, pooled_held, ensemble_held, z, widths, own_widths = [], [], [], [], [], []
        for a in complete:
            members = [by_agent[a][k] for k in range(size)]
            fitted = ensemble[a]
            ses = [(m.get("std_errors") or {}).get(c.name) for m in members]
            onestep = ((fitted.get("between_network") or {}).get("errors") or {}).get(c.name)
            if not fitted["std_errors"].get(c.name) or onestep is None:
                continue  # a fixed component, or an ensemble fit without intervals
            estimates = torch.tensor([scale(m["estimate"][c.name]) for m in members], dtype=torch.float64)
            truth = scale(fitted["truth"][c.name])
            between = (1 + 1 / size) * float(estimates.var(correction=1))
            ratios.append(between / max(onestep * onestep, 1e-300))
            if all(ses):  # member fits with intervals of their own (member-refits have none)
                held, error, _ = interval_error(
                    float(estimates.mean()), truth, sum(se * se for se in ses) / size, between
                )
                pooled_held.append(held)
                z.append(error)
            own = max(fitted["std_errors"][c.name] ** 2 - onestep * onestep, 0.0)
            held, _, half = interval_error(scale(fitted["estimate"][c.name]), truth, own, between)
            ensemble_held.append(held)
            box = scale(c.high) - scale(c.low)
            widths.append(min(2 * half / box, 1.0))
            lo, hi = fitted["intervals"][c.name]
            own_widths.append((scale(hi) - scale(lo)) / box)
        all_widths += widths
        all_own_widths += own_widths
        per[c.name] = {
            "agents": len(ratios),
            "between_variance_ratio": _median(ratios),
            "coverage_90_pooled": sum(pooled_held) / len(pooled_held) if pooled_held else None,
            "coverage_90_ensemble_with_refit_spread": sum(ensemble_held) / len(ratios) if ratios else None,
            "median_abs_z_pooled": _median(z),
            "median_width_of_box_ensemble": _median(own_widths),
            "median_width_of_box_ensemble_with_refit_spread": _median(widths),
        }
    held = [v for v in per.values() if v["agents"]]
    return {
        "agents_complete": complete,
        "members": size,
        "intervals": sum(v["agents"] for v in held),
        "held_pooled": round(sum(v["coverage_90_pooled"] * v["agents"] for v in held))
        if all(v["coverage_90_pooled"] is not None for v in held)
        else None,
        "held_ensemble_with_refit_spread": round(
            sum(v["coverage_90_ensemble_with_refit_spread"] * v["agents"] for v in held)
        ),
        "per_parameter": per,
        "median_width_of_box_ensemble": _median(all_own_widths),
        "median_width_of_box_ensemble_with_refit_spread": _median(all_widths),
        "wall_s_per_member_fit": sum(f["wall_s"] for f in member_fits) / len(member_fits) if member_fits else None,
    }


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
    # The middle two's mean for an even count (torch's median takes the lower one, which with two
    # agents reports the better of them).
    return float(torch.tensor(x, dtype=torch.float64).quantile(0.5)) if x else None


def summarise(spec, fits: list[dict]) -> dict:
    """Per-parameter error, correlation and coverage over fits (dicts with truth, estimate, intervals)."""
    true = torch.tensor([[f["truth"][n] for n in spec.theta_names] for f in fits], dtype=torch.float64)
    est = torch.tensor([[f["estimate"][n] for n in spec.theta_names] for f in fits], dtype=torch.float64)
    covered = [
        [
            n in f["intervals"] and f["intervals"][n][0] <= f["truth"][n] <= f["intervals"][n][1]
            for n in spec.theta_names
        ]
        for f in fits
    ]
    walls = [f["wall_s"] for f in fits]
    low, high = spec.theta_bounds(torch.float64)
    rel = (est - true).abs() / true.abs().clamp_min(1e-12)
    width = (est - true).abs() / (high - low)
    cov = torch.tensor(covered, dtype=torch.float64)
    done = torch.tensor([bool(f["converged"]) for f in fits])
    per = {}
    for i, name in enumerate(spec.theta_names):
        z, rel_se = _standard_errors(spec.theta[i], fits)
        per[name] = {
            "median_relative_error": float(rel[:, i].double().quantile(0.5)),
            "median_error_over_prior_width": float(width[:, i].double().quantile(0.5)),
            "pearson_r": _pearson(true[:, i], est[:, i]),
            "coverage_90": float(cov[:, i].mean()),
            # the same over the fits that converged (a capped fit can be far from its maximum)
            "coverage_90_converged": float(cov[done, i].mean()) if bool(done.any()) else None,
            # about 0.67 when the standard errors are right
            "median_abs_z": _median(z),
            # what the information allows: a miss with a large one is a flat direction
            "median_relative_std_error": _median(rel_se),
        }
    return {
        "fits_done": len(fits),
        "per_parameter": per,
        "wall_s_per_fit": sum(walls) / len(walls),
        "wall_s_max": max(walls),
        "converged": sum(f["converged"] for f in fits),
        "sensory_check_switched": sum(bool((f.get("sensory_check") or {}).get("switched")) for f in fits),
        "fits": fits,
    }


_OPTION_TYPES = {"int": (int,), "float": (int, float), "str": (str,), "bool": (bool,), "None": (type(None),)}


def summarise_logs(spec, paths: list[Path]) -> dict:
    """The summary of per-fit JSON lines read from paths (stderr of runs, or --log files): per
    condition when the lines name theirs, with the reproducibility pairs where a second fitter's
    fits are among them. A fit in several files counts once."""
    by_key = {tuple(line.get(k) for k in _LOG_KEY): line for line in read_lines(paths)}
    groups: dict[str, list[dict]] = {}
    for fit_line in by_key.values():
        groups.setdefault(fit_line.get("condition") or "", []).append(fit_line)

    def one(lines: list[dict], firsts: list[dict]) -> dict:
        first = sorted((x for x in firsts if x.get("fitter", 0) == 0), key=lambda x: x.get("agent", 0))
        second = sorted((x for x in lines if x.get("fitter") == 1), key=lambda x: x.get("agent", 0))
        out = summarise(spec, first) if first else {"fits_done": 0}
        if second:
            out["second_fitter"] = summarise(spec, second)
            out["reproducibility"] = reproducibility(spec, first, second)
        out["machines"] = sorted({f"{x.get('commit')} on {x.get('cpu')}" for x in lines + first if x.get("cpu")})
        return out

    def firsts_of(name: str, lines: list[dict]) -> list[dict]:
        # Reproducibility's first fitter is logged as the heldout-network condition's fit of the same data.
        if name == "reproducibility":
            seeds = {(x.get("seed"), x.get("trials")) for x in lines}
            return lines + [x for x in groups.get("heldout-network", []) if (x.get("seed"), x.get("trials")) in seeds]
        return lines

    report = {"benchmark": "recovery", "summary_of": [str(p) for p in paths]}
    for name in ("member-fits", "member-refits"):
        if name in groups:
            lines = groups.pop(name)
            seeds = {(x.get("seed"), x.get("trials")) for x in lines}
            firsts = [x for x in groups.get("heldout-network", []) if (x.get("seed"), x.get("trials")) in seeds]
            report[name] = pooled_member_fits(spec, firsts, lines)
    if set(groups) == {""}:
        return {**report, **one(groups[""], groups[""])}
    return {
        **report,
        **{name or "unnamed": one(lines, firsts_of(name, lines)) for name, lines in sorted(groups.items())},
    }


def fit_option(text: str) -> tuple[str, object]:
    """NAME=VALUE for --set: a FitOptions field (not fixed or start) and a JSON value of its type
    (64, 0.5, true, null, or a bare word for a string field). ValueError names what is wrong."""
    name, eq, raw = text.partition("=")
    fields = {
        f.name: f
        for f in dataclasses.fields(FitOptions) + dataclasses.fields(Tuning)
        if f.name not in ("fixed", "start", "tuning")
    }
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


def _seeds(ens) -> list[int]:
    """The training seeds of a bundle's networks."""
    members = ens.manifest.get("members")
    return [int(m["seed"]) for m in members] if members else [int(ens.manifest["seed"])]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.recovery")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--agents", type=int, default=None)
    parser.add_argument("--trials", type=int, default=None)
    parser.add_argument("--particles", type=int, default=None)
    parser.add_argument("--curve", default=None, help="comma-separated N for the error-vs-N curve, or none")
    parser.add_argument(
        "--conditions",
        default="self,heldout-network",
        help="which to run, comma-separated: self, heldout-network, reproducibility, member-fits, "
        "member-refits, other; or none "
        "(the error-vs-N curve only); run them as separate processes to use two cores",
    )
    parser.add_argument("--fitter", default="default", help="the fitting ensemble: a shipped name or a bundle folder")
    parser.add_argument(
        "--heldout",
        default=",".join(HELDOUT),
        help="comma-separated bundle folders of networks in no fitting ensemble (heldout-network)",
    )
    parser.add_argument(
        "--second-fitter",
        default=str(SECOND),
        help="an ensemble from seeds disjoint from the fitter's (reproducibility)",
    )
    parser.add_argument("--other-ensemble", default=str(OTHER))
    parser.add_argument("--action-noise", type=float, default=0.05)
    parser.add_argument(
        "--optimizer",
        choices=("adam", "scoring"),
        default=None,
        help="the fit's optimizer (default: the fit's own default, scoring; adam under --quick)",
    )
    parser.add_argument(
        "--only",
        metavar="A-B",
        default=None,
        help="fit only agents A to B of the K (the same agents as in the whole run): run "
        "slices as separate processes to use more cores, then --summarise their stderr",
    )
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set",
        metavar="NAME=VALUE",
        action="append",
        default=[],
        dest="overrides",
        help="override a FitOptions field (repeatable), e.g. --set scoring_particles=64: to "
        "measure what a setting buys in time and calibration",
    )
    parser.add_argument(
        "--log",
        metavar="FILE",
        default=None,
        help="append each finished fit to FILE (JSON lines with the commit and CPU) and take the "
        "fits FILE already holds instead of refitting them: a long run continues where it stopped",
    )
    parser.add_argument(
        "--summarise",
        metavar="FILE",
        nargs="+",
        default=None,
        help="summarise the per-fit JSON lines of runs (their stderr or --log files), instead of "
        "running; lines of several conditions are summarised per condition",
    )
    args = parser.parse_args(argv)
    if args.summarise:
        report = summarise_logs(load_bundle(args.fitter).spec, [Path(f) for f in args.summarise])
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
    known = ("self", "heldout-network", "reproducibility", "member-fits", "member-refits", "other")
    if not conditions <= set(known):
        parser.error(f"--conditions takes {', '.join(known)} (comma-separated) or none")
    if conditions & {"member-fits", "member-refits"}:
        conditions.add("heldout-network")  # each member starts at the ensemble's held-out fit
    try:
        overrides = dict(fit_option(x) for x in args.overrides)
    except ValueError as e:
        parser.error(f"--set: {e}")
    # The defaults a lab gets (FitOptions, the API's and `irc fit`'s), less what --set overrides.
    # --quick checks the machinery
    # in under a minute: one start, few particles and iterations, and adam unless told otherwise.
    if quick:
        options = FitOptions.of(
            optimizer=args.optimizer or "adam",
            particles=args.particles or 12,
            max_iterations=4,
            m_steps=5,
            lr=0.08,
            starts=1,
        )
    else:
        options = FitOptions(optimizer=args.optimizer, particles=args.particles)
    options = options.replaced(**overrides).resolved()
    log = fit_log(Path(args.log)) if args.log else None
    ens = load_bundle(args.fitter)
    spec = ens.spec
    members = [ens.member(k) for k in range(ens.size)]
    report = {
        "benchmark": "recovery",
        "quick": quick,
        "threads": torch.get_num_threads(),
        "fitting_ensemble": {"ref": args.fitter, "sha256": ens.sha256[:12], "networks": ens.size, "seeds": _seeds(ens)},
        "options": {k: v for k, v in options.flat().items() if k not in ("fixed", "start")},
    }
    t0 = time.monotonic()
    if "self" in conditions:
        report["self"] = run_condition(
            ens,
            members,
            spec,
            agents,
            trials,
            options,
            args.seed,
            args.action_noise,
            only,
            names=[f"member seed {s}" for s in _seeds(ens)],
            condition="self",
            log=log,
        )
    heldout_paths = [p for p in args.heldout.split(",") if p]
    if conditions & {"heldout-network", "reproducibility"}:
        if not heldout_paths:
            parser.error("heldout-network and reproducibility need --heldout bundles")
        heldout = [load_bundle(p) for p in heldout_paths]
        report["heldout_networks"] = [
            {"path": p, "seed": h.manifest["seed"], "sha256": h.sha256[:12]} for p, h in zip(heldout_paths, heldout)
        ]
        overlap = set(_seeds(ens)) & {h.manifest["seed"] for h in heldout}
        if overlap:
            parser.error(f"held-out networks share seeds {sorted(overlap)} with the fitter")
        for path, h in zip(heldout_paths, heldout):
            if differ := recipe_differences(ens.manifest, h.manifest):
                parser.error(f"held-out network {path} is not of the fitter's recipe: {', '.join(differ)} differ")
        names = [f"held-out seed {h.manifest['seed']}" for h in heldout]

        def on_heldout_data(fitters, condition, **more) -> dict:
            """run_condition on the held-out networks' data (the same agents whatever the fitters)."""
            return run_condition(
                fitters, heldout, spec, agents, trials, options, args.seed + 1, args.action_noise, only, names,
                condition=condition, log=log, **more,
            )  # fmt: skip

        if "heldout-network" in conditions:
            report["heldout-network"] = on_heldout_data(ens, "heldout-network")
        ensemble_fits = report.get("heldout-network", {}).get("fits", [])
        if "member-fits" in conditions:  # each member alone
            starts = {f["agent"]: {"start": f["estimate"]} for f in ensemble_fits}
            member_runs = on_heldout_data(members, "member-fits", starts=starts)
            report["member-fits"] = pooled_member_fits(spec, ensemble_fits, every_fitters_fits(member_runs))
        if "member-refits" in conditions:  # each member with the ensemble's spread
            starts = {
                f["agent"]: {
                    "start": f["estimate"],
                    "sigma_a_start": (f["motor_noise"]["action_v"], f["motor_noise"]["action_w"]),
                    "uncertainty": False,  # θ̂_k is all the spread needs
                    "goodness_replicates": 0,
                }
                for f in ensemble_fits
            }
            refits = on_heldout_data([ens] * ens.size, "member-refits", starts=starts, members=list(range(ens.size)))
            report["member-refits"] = pooled_member_fits(spec, ensemble_fits, every_fitters_fits(refits))
        if "reproducibility" in conditions:
            if not (Path(args.second_fitter) / "manifest.json").exists():
                parser.error(
                    f"reproducibility needs a second ensemble of the fitter's recipe from disjoint seeds: "
                    f"{args.second_fitter} has none (train one with `irc train --config default --members 4 "
                    f"--seed 201 --workers 2 --out {args.second_fitter}`)"
                )
            second = load_bundle(args.second_fitter)
            if set(_seeds(second)) & set(_seeds(ens)):
                parser.error("the second fitter shares seeds with the fitter")
            if differ := recipe_differences(ens.manifest, second.manifest):
                # Another recipe's networks disagree for more reasons than their seeds: the pairs
                # would not measure what one recipe's answer depends on.
                parser.error(
                    f"the second fitter {args.second_fitter} is not of the fitter's recipe ({', '.join(differ)} "
                    f"differ): train one with `irc train --config default --members 4 --seed 201 --workers 2 "
                    f"--out DIR` and pass --second-fitter DIR"
                )
            report["second_fitter"] = {"ref": args.second_fitter, "sha256": second.sha256[:12], "seeds": _seeds(second)}
            report["reproducibility"] = on_heldout_data([ens, second], ["heldout-network", "reproducibility"])
    other_path = Path(args.other_ensemble)
    if "other" not in conditions:
        pass
    elif (other_path / "manifest.json").exists():
        other = load_bundle(other_path)
        report["other_ensemble"] = {
            "path": str(other_path),
            "sha256": other.sha256[:12],
            "seed": other.manifest["seed"],
        }
        report["other"] = run_condition(
            ens,
            [other],
            spec,
            agents,
            trials,
            options,
            args.seed + 1,
            args.action_noise,
            only,
            condition="other",
            log=log,
        )
    else:
        report["other_ensemble"] = None
        report["other_missing"] = f"no bundle at {other_path}"
    report["error_vs_n"] = []
    for n in curve:
        r = run_condition(ens, members, spec, max(3, agents // 4), n, options, args.seed + 2, args.action_noise)
        report["error_vs_n"].append(
            {
                "trials": n,
                "median_relative_error": {k: v["median_relative_error"] for k, v in r["per_parameter"].items()},
                "wall_s_per_fit": r["wall_s_per_fit"],
            }
        )
    report["wall_s"] = time.monotonic() - t0
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
