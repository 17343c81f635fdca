"""`irc`: the command line of IRC Lab Service.

  irc train --config default|quick --out DIR     train an ensemble, run its quality checks, write a bundle
            [--members K --workers W]            K networks of one recipe (seeds --seed, +1, …), W at a time
  irc simulate --ensemble default --theta JSON   write a simulated dataset (tidy CSV)
  irc fit FILE --ensemble default --json         fit θ to a dataset by Monte Carlo EM
  irc demo                                       load the shipped ensemble and summarise its behaviour

Errors are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from models.agent.td3 import TrainProgress
    from models.data.trials import Trials
    from models.task.spec import TaskSpec

# torch and the science modules are imported by the commands that use them: the service's
# commands extend this parser, and the lab's client commands (upload, result, …) should start in a
# fraction of a second, not after torch's 2–4 s import.


class CliError(Exception):
    pass


def _json_arg(text: str | None, what: str) -> dict:
    if text is None:
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise CliError(f"--{what} is not valid JSON ({e.msg} at position {e.pos})") from None
    if not isinstance(value, dict):
        raise CliError(f"--{what} must be a JSON object, e.g. '{{\"gain_v\": 1.6}}'")
    return value


def _progress_printer(stream=sys.stderr):
    from tqdm import tqdm

    bar: dict[str, tqdm] = {}

    def callback(p: TrainProgress) -> None:
        if "bar" not in bar:
            # Off a terminal (logs, CI) one line every half minute instead of a redrawn bar.
            bar["bar"] = tqdm(
                total=p.total_updates,
                unit="upd",
                file=stream,
                dynamic_ncols=True,
                initial=p.updates,
                mininterval=0.5 if stream.isatty() else 30.0,
            )
        b = bar["bar"]
        b.update(p.updates - b.n)
        b.set_postfix_str(
            f"episodes={p.episodes} return={p.mean_return:.2f} success={p.success_rate:.0%} "
            f"eval={p.eval_return if p.eval_return is None else round(p.eval_return, 2)}",
            refresh=False,
        )

    def close() -> None:
        if "bar" in bar:
            bar["bar"].close()

    return callback, close


MAX_MEMBERS = 16


def cmd_train(args) -> int:
    from models.agent.td3 import preset
    from models.agent.training import run_training
    from models.task.spec import default_spec

    if not 1 <= args.members <= MAX_MEMBERS:
        raise CliError(f"--members must be 1 to {MAX_MEMBERS}")
    if args.workers < 1:
        raise CliError("--workers must be at least 1")
    overrides = {"seed": args.seed, "device": args.device}
    if args.threads is not None:
        overrides["threads"] = args.threads
    if args.max_minutes is not None:
        overrides["max_minutes"] = args.max_minutes
    if args.updates is not None:
        if args.updates < 1:
            raise CliError("--updates must be at least 1")
        overrides["total_updates"] = args.updates
    cfg = preset(args.config, **overrides)
    spec = default_spec()
    out = Path(args.out)
    if args.members > 1:
        return _train_members(args, spec, cfg, out)
    checkpoint = out.with_name(out.name + ".checkpoint")
    callback, close = _progress_printer()
    t0 = time.monotonic()

    def on_stage(stage: str, result) -> None:
        if stage == "quality":
            close()
            print(
                f"trained {result.updates} updates, {result.env_steps} env steps in {result.wall_s:.0f} s; "
                f"running quality checks…",
                file=sys.stderr,
            )

    try:
        run = run_training(
            spec,
            cfg,
            out,
            checkpoint,
            name=args.name,
            quick_quality=args.config == "quick",
            callback=callback,
            on_stage=on_stage,
        )
    finally:
        close()
    print(_quality_summary(run.metrics), file=sys.stderr)
    print(
        f"bundle written to {out} (sha256 {run.manifest['weights_sha256'][:12]}…) in {time.monotonic() - t0:.0f} s",
        file=sys.stderr,
    )
    return 0


def _train_members(args, spec: TaskSpec, cfg, out: Path) -> int:
    """K members of one recipe with seeds --seed, --seed + 1, …, --workers at a time (one torch
    thread each), each resuming from its checkpoint beside OUT, then assembled into one bundle."""
    from models.agent.training import train_ensemble

    seeds = [args.seed + k for k in range(args.members)]
    workers = min(args.workers, args.members)
    t0 = time.monotonic()
    print(
        f"training {args.members} members of the {args.config} recipe (seeds {seeds[0]}–{seeds[-1]}), "
        f"{workers} at a time in processes of one thread; checkpoints under {out.name}.members/",
        file=sys.stderr,
    )

    def on_member(done: int, of: int) -> None:
        print(
            f"member {done}/{of} trained ({time.monotonic() - t0:.0f} s)"
            + ("; assembling the ensemble and running the set's checks…" if done == of else ""),
            file=sys.stderr,
            flush=True,
        )

    manifest = train_ensemble(
        spec,
        cfg,
        seeds,
        out,
        workers=workers,
        name=args.name,
        quick_quality=args.config == "quick",
        on_member=on_member,
    )
    print(_members_summary(manifest), file=sys.stderr)
    print(_quality_summary(manifest["metrics"]), file=sys.stderr)
    print(
        f"bundle of {len(manifest['members'])} members written to {out} (set sha256 "
        f"{manifest['weights_sha256'][:12]}…) in {time.monotonic() - t0:.0f} s; the set's checks "
        f"{'passed' if manifest['metrics']['passed'] else 'FAILED'}",
        file=sys.stderr,
    )
    return 0


def _members_summary(manifest: dict) -> str:
    """One line per member (its seed, training, performance over the prior, own checks), and how far
    the members disagree."""
    lines = []
    for k, m in enumerate(manifest["members"]):
        metrics, training = m.get("metrics") or {}, m.get("training") or {}
        prior = (metrics.get("performance") or {}).get("prior", {})
        e, r = prior.get("ensemble", {}), prior.get("reference", {})
        wall = training.get("wall_s")
        lines.append(
            f"member {k} (seed {m.get('seed')}): {training.get('updates', '?')} updates"
            + (f" in {wall:.0f} s" if isinstance(wall, (int, float)) else "")
            + (
                f", over the prior success {e['success_rate']:.1%}, return {e['mean_return']:.3f} "
                f"(best reference {r['mean_return']:.3f})"
                if e and r
                else ""
            )
            + f"; checks {'pass' if metrics.get('passed') else 'FAIL'}"
        )
    agreement = manifest["metrics"].get("agreement") or {}
    for channel in ("action_v", "action_w"):
        a = agreement.get(channel)
        if a:
            lines.append(
                f"agreement on {channel}: median sd between members {a['median_sd']:.3g}, "
                f"{a['share_above_twice_motor_noise']:.0%} of steps beyond 2 × the motor noise"
            )
    lines.append("the set (the members' mean action as one policy):")
    return "\n".join(lines)


def _quality_summary(metrics: dict) -> str:
    lines = []
    for where in ("centre", "prior"):
        e, r = metrics["performance"][where]["ensemble"], metrics["performance"][where]["reference"]
        lines.append(
            f"{where:>6}: success {e['success_rate']:.1%}, stop error {e['stop_error_m']:.3f} m, "
            f"return {e['mean_return']:.3f} (best reference {r['mean_return']:.3f})"
        )
    visible = [k for k, v in metrics["sensitivity"].items() if v["visible"]]
    lines.append(f"components with a visible effect: {len(visible)}/{len(metrics['sensitivity'])}")
    lines.append("checks: " + ", ".join(f"{k}={'pass' if v else 'FAIL'}" for k, v in metrics["checks"].items()))
    return "\n".join(lines)


def cmd_simulate(args) -> int:
    import numpy as np

    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset

    ensemble = load_bundle(args.ensemble)
    theta = _json_arg(args.theta, "theta")
    world = _json_arg(args.world, "world")
    data = simulate_dataset(ensemble, theta, world, trials=args.trials, seed=args.seed, action_noise=args.action_noise)
    data.write_csv(Path(args.out))
    print(
        f"wrote {len(data.columns['trial'])} rows of {data.n_trials} trials to {args.out}; "
        f"{data.stopped.mean():.0%} stopped, median stop distance {np.median(data.stop_distance):.2f} m",
        file=sys.stderr,
    )
    return 0


def cmd_demo(args) -> int:
    """Load the shipped ensemble, simulate agents, print a behaviour summary."""
    from models.agent.bundle import load_bundle
    from models.data.simulate import simulate_dataset

    ensemble = load_bundle(args.ensemble)
    spec = ensemble.spec
    m = ensemble.manifest
    print(
        f"ensemble {m['name']} (weights sha256 {ensemble.sha256[:12]}…), task {spec.name} v{spec.version}, "
        f"Δt={spec.world.dt:g} s, world gains {spec.world.gain_v:g} m/s, {spec.world.gain_w:.3g} rad/s"
    )
    print(f"θ components: {', '.join(f'{c.name} [{c.low:g}, {c.high:g}] {c.unit}' for c in spec.theta)}")
    cases = [
        ("at the prior centre (believed gains = world)", {}),
        ("believing a 30% lower forward gain", {"gain_v": 0.7 * spec.world.gain_v}),
        ("with a wider goal radius", {"goal_radius": spec.theta[spec.index("goal_radius")].high}),
        ("with a high forward action cost", {"action_cost_v": spec.theta[spec.index("action_cost_v")].high}),
    ]
    print(f"\nsimulated {args.trials} trials per agent, motor noise {args.action_noise}:")
    print(f"{'agent':<48} {'stopped':>8} {'in radius':>9} {'stop err':>9} {'progress':>9} {'duration':>9} {'speed':>7}")
    for label, theta in cases:
        data = simulate_dataset(
            ensemble, theta, None, trials=args.trials, seed=args.seed, action_noise=args.action_noise
        )
        b = data.behaviour
        in_radius = data.stopped & (data.stop_distance <= data.theta["goal_radius"])
        print(
            f"{label:<48} {data.stopped.mean():>8.0%} {in_radius.mean():>9.0%} "
            f"{b['stop_distance'].mean():>8.2f}m {b['overshoot'].mean():>9.2f} "
            f"{b['duration'].mean():>8.2f}s {b['speed'].mean():>5.2f}m/s"
        )
    checks = m.get("metrics", {}).get("checks", {})
    if checks:
        print(
            "\nquality checks of this ensemble: "
            + ", ".join(f"{k}={'pass' if v else 'FAIL'}" for k, v in checks.items())
        )
    print("\nnext: `irc simulate --help` writes a dataset; `irc train --config quick --out DIR` trains one.")
    return 0


def _fixed_args(items: list[str]) -> dict[str, float]:
    fixed = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            fixed[name.strip()] = float(value)
        except ValueError:
            raise CliError(f"--fix expects name=value, got {item!r}") from None
    return fixed


def _read_trials(path: Path, spec: TaskSpec, world: dict) -> Trials:
    """The trials of a tidy CSV by the rules an upload to the service meets (models/data: the same
    columns, units, time steps, kinematics and trial limits), in the world the ensemble was trained
    for; a file the service refuses is refused here with the same reason, naming row and column."""
    from models.data.contract import DataContractError
    from models.data.declaration import Declaration
    from models.data.reading import read_csv_file
    from models.data.validation import prepare

    try:
        return prepare(read_csv_file(path), Declaration(world=world), spec).trials
    except DataContractError as e:
        raise CliError(f"{path}: {e}") from None


WORLD_KEYS = ("gain_v", "gain_w", "proc_noise_v", "proc_noise_w")


def _check_world_support(ensemble, world) -> None:
    """Refuse a world the ensemble was not trained for, as the service does: its Δt, and every gain
    and process noise within the manifest's world support (the θ box for an ensemble trained under
    θ; the one rig for one trained in its rig)."""
    support = ensemble.manifest.get("world_support") or {}
    dt = float(ensemble.manifest.get("dt", ensemble.spec.world.dt))
    if abs(world.dt - dt) > 1e-6 * dt:
        raise CliError(f"the dataset's world dt={world.dt:g} s; the ensemble works at {dt:g} s")
    for key in WORLD_KEYS:
        value = float(getattr(world, key))
        lo, hi = support.get(key, (getattr(ensemble.spec.world, key),) * 2)
        if lo - 1e-9 <= value <= hi + 1e-9:
            continue
        if abs(hi - lo) <= 1e-12:
            raise CliError(
                f"the ensemble was trained for world {key}={lo:g}; this dataset's world has {value:g}: "
                f"train an ensemble for that world"
            )
        raise CliError(
            f"the dataset's world {key}={value:g} is outside what the ensemble was trained for "
            f"[{lo:g}, {hi:g}]: train an ensemble for that world"
        )


def cmd_fit(args) -> int:
    import torch

    from models.agent.bundle import load_bundle
    from models.data.simulate import parse_world
    from models.inference import FitOptions, fit, parametric_bootstrap

    path = Path(args.file)
    if path.suffix.lower() != ".csv":
        raise CliError(f"{path}: `irc fit` reads CSV files (the service also takes Parquet and JSON)")
    ensemble = load_bundle(args.ensemble)
    spec = ensemble.spec
    world_overrides = _json_arg(args.world, "world")
    _check_world_support(ensemble, parse_world(spec.world, world_overrides))
    trials = _read_trials(path, spec, world_overrides)
    if args.optimizer == "scoring" and args.estimator == "prior-samples":
        raise CliError("the prior-samples estimator has no posterior draws to score; use --optimizer adam")
    options = FitOptions(
        particles=args.particles,
        estimator=args.estimator,
        proposal=args.proposal,
        optimizer=args.optimizer,
        fixed=_fixed_args(args.fix),
        starts=args.starts,
        seed=args.seed,
        max_iterations=args.max_iterations,
    ).resolved()
    if args.threads:
        torch.set_num_threads(args.threads)
    spec.check_theta(spec.theta_vector(options.fixed))  # unknown or out-of-box values: refuse now

    def progress(e: dict) -> None:
        shown = ", ".join(f"{k}={v:.3g}" for k, v in e["theta"].items() if k not in options.fixed)
        where = "" if e["start"] is None else f" (start {e['start'] + 1}/{options.starts})"
        if e.get("phase", "em") != "em":
            where += f" ({e['phase']})"
        print(
            f"iteration {e['iteration']}{where}: log-likelihood {e['log_likelihood']:.1f}, {shown}, "
            f"sigma_a={e['sigma_a']:.3g}",
            file=sys.stderr,
            flush=True,
        )

    print(
        f"fitting {trials.n} trials ({int(trials.mask.sum())} rows) with {ensemble.manifest['name']} "
        f"(sha256 {ensemble.sha256[:12]}…), {options.particles} particles",
        file=sys.stderr,
    )
    result = fit(ensemble, trials, options, progress=progress)
    if args.bootstrap:
        result.bootstrap = parametric_bootstrap(
            ensemble,
            trials,
            result,
            args.bootstrap,
            options,
            workers=args.bootstrap_workers,
            progress=lambda e: print(f"bootstrap {e['bootstrap_replicate']}/{e['of']}", file=sys.stderr),
        )
    out = result.to_json(
        dataset=str(path),
        n_trials=trials.n,
        units={c.name: c.unit for c in spec.theta},
        ensemble={"name": ensemble.manifest["name"], "sha256": ensemble.sha256},
    )
    if args.json:
        print(json.dumps(out))
    else:
        print(fit_text(out))
    return 0


def fit_text(out: dict) -> str:
    """The result (FitResult.to_json's dict) as `irc fit` prints it: θ̂ with 90 % intervals (and, for
    an ensemble of several networks, the share of each interval's variance that comes from their
    disagreement), the motor noise per channel, the log-likelihood, the goodness of fit, the
    warnings. A result without the newer fields (one network, an older fit) prints without them."""
    between = out.get("between_network") or {}
    share = between.get("share") or {}
    intervals, fixed = out.get("intervals_90") or {}, out.get("fixed") or {}
    lines = []
    if share:
        lines.append(f"{'':>14}   {'θ̂':<10}  {'90% interval':<24}  between networks")
    for name, value in out["estimates"].items():
        ci = intervals.get(name)
        tail = f"  90% [{_g(ci[0])}, {_g(ci[1])}]" if ci else "  (fixed)" if name in fixed else ""
        if share.get(name) is not None:
            tail = f"{tail:<26}  {share[name]:.0%}"
        lines.append(f"{name:>14} = {_g(value):<10}{tail}")
    motor = out.get("motor_noise") or {}
    if motor:
        lines.append(f"{'sigma_v':>14} = {_g(motor.get('action_v'))}  (motor noise, forward)")
        lines.append(f"{'sigma_w':>14} = {_g(motor.get('action_w'))}  (motor noise, angular)")
    lines.append(f"{'sigma_a':>14} = {_g(out.get('sigma_a'))}" + ("  (their root mean square)" if motor else ""))
    se = out.get("log_likelihood_se")
    mc = f" ± {se:.1f} (Monte Carlo)" if se is not None else ""
    lines.append(
        f"log-likelihood {out['log_likelihood']:.2f}{mc}, AIC {out['aic']:.1f}, BIC {out['bic']:.1f}, "
        f"{out['iterations']} iterations, {'converged' if out.get('converged') else 'NOT converged'}"
    )
    if share:
        lines.append(
            f"between networks: the fit ran with {between.get('members')} networks; their disagreement's "
            f"share of each interval's variance is in the last column"
        )
    gof = out.get("goodness_of_fit") or {}
    if gof.get("z") is not None:
        lines.append(
            f"goodness of fit: z = {gof['z']:.2f} (ln p̂ {gof['log_likelihood']:.1f} against "
            f"{gof['expected']:.1f} ± {gof['sd']:.1f} for data simulated at θ̂); "
            f"{gof.get('trials_below', 0)} trials below −3 sd{_worst(gof)}"
        )
    for edge in gof.get("at_box_edge") or []:
        lines.append(
            f"at the box edge: {edge['name']} = {_g(edge['value'])} on the {edge['edge']} edge of "
            f"[{_g(edge['box'][0])}, {_g(edge['box'][1])}]"
        )
    lines.extend(f"warning: {w}" for w in out.get("warnings") or [])
    return "\n".join(lines)


def _g(value) -> str:
    return "–" if value is None else f"{value:.4g}"


def _worst(gof: dict) -> str:
    worst = gof.get("worst_trials") or []
    if not worst:
        return ""
    return " (worst: " + ", ".join(f"trial {t['trial']} z = {t['z']:.1f}" for t in worst) + ")"


def build_parser(extend=None) -> argparse.ArgumentParser:
    """`extend(subparsers)` lets the service add its commands (serve, keys, …) without models/ knowing them."""
    from models.inference.options import EM_ITERATIONS, PARTICLES_HELP, FitOptions

    parser = argparse.ArgumentParser(
        prog="irc", description="IRC Lab Service: inverse rational control for the catching-fireflies task."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train a θ-conditioned ensemble and write a bundle")
    p.add_argument("--config", default="default", help="the recipe: default, or quick (minutes; for trying things out)")
    p.add_argument("--out", required=True, help="bundle folder to write (checkpoints go to OUT.checkpoint)")
    p.add_argument("--name", default="firefly")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto, cpu or cuda")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--max-minutes", type=float, default=None, help="stop training after this wall time")
    p.add_argument(
        "--updates",
        type=int,
        default=None,
        help="TD3 updates in all (default: the config's; the warm start comes before them)",
    )
    p.add_argument(
        "--members",
        type=int,
        default=1,
        metavar="K",
        help="train K networks of the recipe with seeds --seed, --seed + 1, … and write one ensemble "
        "bundle of them (default 1: one network)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=2,
        metavar="W",
        help="with --members: train W members at a time, each in a process of one torch thread",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("simulate", help="simulate an agent and write a tidy CSV dataset")
    p.add_argument("--ensemble", default="default", help="'default' or a bundle folder")
    p.add_argument("--theta", help="JSON object of θ components (the rest: the prior centre)")
    p.add_argument("--world", help="JSON object of world parameters (default: the ensemble's world)")
    p.add_argument("--trials", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-noise", type=float, default=0.05, help="std of the motor noise on actions")
    p.add_argument("--out", required=True, help="CSV file to write")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("fit", help="fit θ to a dataset file by Monte Carlo EM")
    p.add_argument("file", help="tidy CSV (docs/data-contract.md: SI units, lab frame)")
    p.add_argument("--ensemble", default="default", help="'default' or a bundle folder")
    p.add_argument("--world", help="JSON object of world parameters (default: the ensemble's world)")
    p.add_argument("--fix", action="append", metavar="NAME=VALUE", help="hold a θ component fixed (repeatable)")
    p.add_argument("--particles", type=int, default=None, help=PARTICLES_HELP)
    p.add_argument(
        "--proposal",
        choices=("linearised", "prior"),
        default="linearised",
        help="particle proposal for the agent's observations",
    )
    p.add_argument(
        "--starts",
        type=int,
        default=FitOptions.starts,
        help=f"multi-start: best of this many starts (default {FitOptions.starts})",
    )
    p.add_argument(
        "--max-iterations",
        type=int,
        default=None,
        help=f"each EM run's cap (default: {EM_ITERATIONS['scoring']} under scoring, "
        f"{EM_ITERATIONS['adam']} under adam)",
    )
    p.add_argument("--estimator", choices=("mcem", "prior-samples"), default="mcem")
    p.add_argument(
        "--optimizer",
        choices=("scoring", "adam"),
        default=None,
        help="scoring (default, mcem only): EM, then Fisher scoring on the marginal likelihood to its "
        "maximum; adam (the default for prior-samples): the classical EM M-step alone",
    )
    p.add_argument("--bootstrap", type=int, default=0, metavar="B", help="parametric-bootstrap replicates")
    p.add_argument(
        "--bootstrap-workers",
        type=int,
        default=1,
        metavar="W",
        help="run the replicates in W processes (one torch thread each)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--json", action="store_true", help="print the result as JSON on stdout")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("demo", help="summarise the behaviour of an ensemble on simulated agents")
    p.add_argument("--ensemble", default="default")
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--action-noise", type=float, default=0.05)
    p.set_defaults(func=cmd_demo)
    if extend is not None:
        extend(sub)
    return parser


def main(argv: list[str] | None = None, extend=None) -> int:
    args = build_parser(extend).parse_args(argv)
    try:
        return args.func(args)
    except (CliError, ValueError, KeyError, OSError) as e:  # a BundleError is a ValueError
        message = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        print(f"irc: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
