"""The client's commands, registered on `irc` by app/cli.py (docs/client.md):

  irc upload FILE [--meta JSON] [--json]              upload trials; prints the dataset id
  irc fit-remote DATASET [options] [--wait] [--json]  start a fit on the server; prints the fit id
                                                      (with --wait: follows it, prints the result)
  irc result FIT [--json]                             the result as a table (or its JSON)
  irc report FIT --out FILE [--figures]               download the HTML report (and its PNGs)
  irc beliefs FIT --out FILE [--format F]             download the per-trial beliefs: csv, parquet
                                                      or nwb (follows their computation)
  irc export FIT --out FILE [--what W]                the fit as ArviZ InferenceData (netCDF), or
                                                      --what trials: the per-trial table (Parquet)
  irc compare FIT FIT [FIT...] [--json]               which fit explains the data better: a verdict
                                                      per pair (likelihood-ratio or Vuong test)
  irc recovery FIT [--replicates B] [--plot FILE]     can this design identify θ? a recovery check:
               [--json] [--no-wait]                   bias, spread and coverage per parameter
  irc cross-validate FIT [--folds K] [--seed S]      how well the fit's model predicts trials it
                     [--json] [--no-wait]             was not fitted to: held-out log-likelihood
  irc design FIT [--json] [--plot FILE]               which trials to run next: per parameter the
                                                      best target distance × bearing, and how many
                                                      more trials of it would halve the interval
  irc purge dataset|fit ID --yes                      delete for good (without --yes: says what it
                                                      would remove, and removes nothing)

Each takes --url (default $IRC_URL, else http://127.0.0.1:8000) and --key (default $IRC_API_KEY).
Errors are one line on stderr, `irc: error: <title>: <detail>` for the server's problems, with exit
status 2, like every other `irc` command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from itertools import combinations
from pathlib import Path
from typing import Any, Callable

from app.client.client import BELIEF_FORMATS, DEFAULT_ENSEMBLE, DEFAULT_URL, Client
from app.client.errors import ClientError, FitFailed, ProblemError
from app.client.results import Comparison, CrossValidation, Fit, Recovery, _g

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130
# `irc beliefs --out FILE`: the format FILE's suffix names, where --format is not given.
SUFFIX_FORMATS = {".csv": "csv", ".parquet": "parquet", ".pq": "parquet", ".nwb": "nwb"}


class UsageError(ClientError):
    """A flag the command cannot use (caught before anything is sent)."""


def _json_object(text: str | None, flag: str) -> dict[str, Any]:
    if text is None:
        return {}
    if text.startswith("@"):  # @FILE: the JSON in a file
        try:
            with open(text[1:], encoding="utf-8") as f:
                text = f.read()
        except OSError as e:
            raise UsageError(f"{flag} {text}: {e.strerror or e}") from None
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise UsageError(f"{flag} is not valid JSON ({e.msg} at position {e.pos})") from None
    if not isinstance(value, dict):
        raise UsageError(f'{flag} must be a JSON object, e.g. \'{{"name": "mouse 7"}}\'')
    return value


def _fixed(items: list[str] | None) -> dict[str, float]:
    fixed: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            fixed[name.strip()] = float(value)
        except ValueError:
            raise UsageError(f"--fix expects NAME=VALUE, got {item!r}") from None
    return fixed


def _client(args: argparse.Namespace) -> Client:
    key = args.key if args.key is not None else os.environ.get("IRC_API_KEY")
    if not key:
        raise UsageError("no API key: pass --key or set IRC_API_KEY (create one with `irc keys create --lab NAME`)")
    return Client(args.url or os.environ.get("IRC_URL") or DEFAULT_URL, key)


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _fit_heading(fit: Fit) -> str:
    ens = fit.ensemble or {}
    ensemble = f"{ens.get('name')}:{ens.get('version')}" if ens.get("name") else (ens.get("ref") or "?")
    n = fit.result.n_trials if fit.result is not None else None
    trials = f", {n} trials" if n is not None else ""
    return f"fit {fit.id} of dataset {fit.dataset} with {ensemble}{trials}: {fit.status}"


# -- the commands ----------------------------------------------------------------------------------


def cmd_upload(args: argparse.Namespace) -> int:
    metadata = _json_object(args.meta, "--meta") if args.meta is not None else None
    with _client(args) as client:
        dataset = client.upload(args.file, metadata)
    if args.json:
        print(json.dumps(dataset.raw, indent=1))
    else:
        seen = "new" if dataset.created else "the same content was uploaded before"
        _say(
            f"dataset {dataset.id} ({seen}): {dataset.n_trials} trials, {dataset.n_steps} steps, Δt {dataset.dt:g} s"
            if dataset.dt is not None
            else f"dataset {dataset.id} ({seen})"
        )
        print(dataset.id)
    return 0


def fit_options(args: argparse.Namespace) -> dict[str, Any]:
    """The fit's options: --options JSON first, the flags over it."""
    options = _json_object(args.options, "--options")
    fixed = _fixed(args.fix)
    if fixed:
        options["fixed"] = {**options.get("fixed", {}), **fixed}
    for flag in ("starts", "particles", "max_iterations", "optimizer", "seed", "bootstrap"):
        value = getattr(args, flag)
        if value is not None:
            options[flag] = value
    if args.no_report:
        options["report"] = False
    return options


def cmd_fit_remote(args: argparse.Namespace) -> int:
    options = fit_options(args)
    with _client(args) as client:
        fit = client.fit(args.dataset, ensemble=args.ensemble, **options)
        if not args.wait:
            _say(f"fit {fit.id} {fit.status}; follow it with `irc result {fit.id}` (or start it with --wait)")
            print(fit.id)
            return 0
        _say(f"fit {fit.id} {fit.status}; waiting for it (Ctrl-C stops waiting, not the fit)")
        try:
            done = client.wait(fit, progress=not args.quiet, timeout=args.timeout)
        except KeyboardInterrupt:
            _say(f"irc: stopped waiting; fit {fit.id} goes on (`irc result {fit.id}`)")
            return EXIT_INTERRUPTED
    _print_result(done, args.json)
    return 0


def _print_result(fit: Fit, as_json: bool) -> None:
    assert fit.result is not None
    if as_json:
        print(json.dumps(fit.result.raw))
        return
    _say(_fit_heading(fit))
    print(fit.result.table())


def cmd_result(args: argparse.Namespace) -> int:
    with _client(args) as client:
        fit = client.get_fit(args.fit)
        if fit.status in ("failed", "cancelled"):
            raise FitFailed(fit)
        if not fit.succeeded or fit.result is None:
            client.result(fit)  # raises NotReady
    _print_result(fit, args.json)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    with _client(args) as client:
        page = client.report(args.fit, args.out)
        written = [page]
        if args.figures:
            written += list(client.figures(args.fit, page.with_name(f"{page.stem}_figures")).values())
    for path in written:
        print(path)
    _say(f"wrote the report of fit {args.fit}" + (f" and {len(written) - 1} figures" if args.figures else ""))
    return 0


class ProgressLines:
    """A line on stderr whenever the description of a job being waited for changes."""

    def __init__(self, what: str, describe: Callable[[Any], str]):
        self.what, self.describe, self.last = what, describe, ""

    def __call__(self, state: Any) -> None:
        line = f"{self.what}: {self.describe(state)}"
        if line != self.last:
            _say(line)
            self.last = line


def _beliefs_state(body: dict[str, Any]) -> str:
    status = str(body.get("status") or "computing")
    p = body.get("progress") or {}
    if p.get("phase") == "nwb":
        return f"{status}, writing the NWB file"
    if isinstance(p.get("trials"), int) and isinstance(p.get("trials_done"), int):
        return f"{status}, {p['trials_done']} of {p['trials']} trials"
    return status


def cmd_beliefs(args: argparse.Namespace) -> int:
    out = Path(args.out)
    format = args.format or SUFFIX_FORMATS.get(out.suffix.lower(), "csv")
    with _client(args) as client:
        progress = None if args.quiet else ProgressLines(f"beliefs of fit {args.fit}", _beliefs_state)
        try:
            path = client.beliefs_file(args.fit, out, format=format, timeout=args.timeout, progress=progress)
        except KeyboardInterrupt:
            _say(f"irc: stopped waiting; the beliefs of fit {args.fit} are still computed (run this again)")
            return EXIT_INTERRUPTED
    print(path)
    _say(f"wrote the beliefs of fit {args.fit} ({format}, {path.stat().st_size} bytes)")
    return 0


EXPORTS = {"inference-data": "the InferenceData (netCDF)", "trials": "the per-trial table (Parquet)"}


def cmd_export(args: argparse.Namespace) -> int:
    with _client(args) as client:
        if args.what == "trials":
            path = client.trials_file(args.fit, args.out)
        else:
            path = client.inference_data(args.fit, args.out)
    print(path)
    _say(f"wrote {EXPORTS[args.what]} of fit {args.fit}")
    return 0


def _verdict(c: Comparison, a: str, b: str) -> str:
    name = {"a": a, "b": b}
    if c.better in name:
        verdict = f"{name[c.better]} explains the data better"
    else:
        verdict = "neither explains the data better"
    if c.nested and c.smaller in name:
        smaller = name[c.smaller]
        rejected = bool(c.test.get("rejects_smaller"))
        verdict += f" ({smaller} is nested: {'rejected' if rejected else 'not rejected'})"
    if c.decided_by_monte_carlo_error:
        verdict += "; the Monte Carlo error decides: refit with more particles"
    return verdict


def comparison_table(fits: list[str], comparisons: list[tuple[int, int, Comparison]]) -> str:
    """The fits by number, then a row per pair: test, statistic, p-value, ℓ_a − ℓ_b with its Monte
    Carlo error, ΔAIC, ΔBIC and the verdict."""
    lines = [f"fit {i + 1}: {fit}" for i, fit in enumerate(fits)]
    rows = [("fits", "test", "statistic", "p-value", "Δ log-lik (± MC se)", "Δ AIC", "Δ BIC", "verdict")]
    for i, j, c in comparisons:
        a, b = f"fit {i + 1}", f"fit {j + 1}"
        test = str(c.test.get("test") or "?")
        if test == "likelihood-ratio" and isinstance(c.test.get("df"), int):
            test += f" (df {c.test['df']})"
        diff = f"{_g(c.log_likelihood_difference)} ± {_g(c.monte_carlo_se, 2)}"
        rows.append(
            (
                f"{i + 1} vs {j + 1}",
                test,
                _g(c.test.get("statistic")),
                _g(c.test.get("p_value"), 3),
                diff,
                _g(c.aic_difference),
                _g(c.bic_difference),
                _verdict(c, a, b),
            )
        )
        cv = c.cross_validated
        if cv:
            name = {"a": a, "b": b}
            better = cv.get("better")
            verdict = f"{name[better]} predicts held-out trials better" if better in name else "neither predicts better"
            if cv.get("decided_by_monte_carlo_error"):
                verdict += "; the Monte Carlo error decides"
            rows.append(
                (
                    "",
                    f"cross-validated ({cv.get('folds')} folds)",
                    _g(cv.get("statistic")),
                    _g(cv.get("p_value"), 3),
                    f"{_g(cv.get('log_likelihood_difference'))} ± {_g(cv.get('monte_carlo_se_of_difference'), 2)}",
                    "",
                    "",
                    verdict,
                )
            )
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines.append("")
    lines += ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


def cmd_compare(args: argparse.Namespace) -> int:
    fits = list(args.fits)
    if len(fits) < 2:
        raise UsageError("compare needs two fits or more")
    if len(set(fits)) != len(fits):
        raise UsageError("name each fit once")
    comparisons = []
    with _client(args) as client:
        for i, j in combinations(range(len(fits)), 2):
            try:
                comparisons.append((i, j, client.compare([fits[i], fits[j]], level=args.level)))
            except ProblemError as e:
                if len(fits) == 2:
                    raise
                raise ClientError(f"comparing {fits[i]} with {fits[j]}: {e}") from None
    if args.json:
        print(json.dumps([c.raw for _, _, c in comparisons]))
    else:
        print(comparison_table(fits, comparisons))
    return 0


def _recovery_state(check: Recovery) -> str:
    p = check.progress or {}
    done, total = p.get("replicates_done"), p.get("replicates_total")
    counted = f", {done} of {total} replicates fitted" if isinstance(done, int) and isinstance(total, int) else ""
    stage = p.get("stage")
    return f"{check.status}" + (f" ({stage})" if stage and check.status == "running" else "") + counted


def _follow_job_on_fit(
    args: argparse.Namespace,
    start: Callable[..., Any],
    what: str,
    collection: str,
    state: Callable[[Any], str],
    size: str,
) -> Any:
    """Start a job of child jobs about args.fit (`start(wait=..., timeout=..., progress=...)`, a
    Client method) and follow it with progress lines; with --no-wait print its id (or JSON) and
    return None. Ctrl-C stops waiting, not the job: returns EXIT_INTERRUPTED. `what` names it
    ("recovery check"), `collection` is its URL's ("/v1/recoveries"), `size` says how big it is."""
    if args.no_wait:
        job = start(wait=False)
        _say(
            f"{what} {job.id} of fit {job.fit or args.fit} {job.status} ({size}); "
            f"follow it at GET {collection}/{job.id}"
        )
        print(json.dumps(job.raw) if args.json else job.id)
        return None
    seen: list[Any] = []
    shown = ProgressLines(f"{what} of fit {args.fit}", state)

    def progress(job: Any) -> None:
        seen.append(job)
        if not args.quiet:
            shown(job)

    try:
        return start(timeout=args.timeout, progress=progress)
    except KeyboardInterrupt:
        if seen and seen[-1].id:
            url = f"{collection}/{seen[-1].id}"
            _say(f"irc: stopped waiting; {what} {seen[-1].id} goes on (GET {url}; POST {url}/cancel stops it)")
        else:
            _say(f"irc: stopped waiting; the {what} goes on (GET {collection} lists them)")
        return EXIT_INTERRUPTED


def cmd_recovery(args: argparse.Namespace) -> int:
    if args.no_wait and args.plot:
        raise UsageError("--plot needs the finished check: leave out --no-wait")
    with _client(args) as client:
        check = _follow_job_on_fit(
            args,
            lambda **kw: client.recovery(args.fit, replicates=args.replicates, **kw),
            "recovery check",
            "/v1/recoveries",
            _recovery_state,
            f"{args.replicates} replicates",
        )
        if not isinstance(check, Recovery):
            return 0 if check is None else int(check)
        plot = client.recovery_plot(check, args.plot) if args.plot else None
    result = check.result or {}
    _say(
        f"recovery check {check.id} of fit {check.fit}: {check.status}, "
        f"{result.get('converged', '?')} of {result.get('replicates', '?')} replicates converged"
        + (f"; the figure is {plot}" if plot is not None else "")
    )
    print(json.dumps(check.raw) if args.json else check.table())
    return 0


def _cross_validation_state(cv: CrossValidation) -> str:
    p = cv.progress or {}
    done, total = p.get("folds_done"), p.get("folds_total")
    counted = f", {done} of {total} folds fitted" if isinstance(done, int) and isinstance(total, int) else ""
    return cv.status + counted


def cmd_cross_validate(args: argparse.Namespace) -> int:
    with _client(args) as client:
        cv = _follow_job_on_fit(
            args,
            lambda **kw: client.cross_validate(args.fit, folds=args.folds, seed=args.seed, **kw),
            "cross-validation",
            "/v1/cross-validations",
            _cross_validation_state,
            f"{args.folds} folds, seed {args.seed}",
        )
    if not isinstance(cv, CrossValidation):
        return 0 if cv is None else int(cv)
    _say(
        f"cross-validation {cv.id} of fit {cv.fit}: {cv.status}, held-out log-likelihood "
        f"{_g(cv.log_likelihood)} ± {_g(cv.monte_carlo_se, 2)} over {args.folds} folds"
    )
    print(json.dumps(cv.raw) if args.json else cv.table())
    return 0


def _design_state(body: dict[str, Any]) -> str:
    status = str(body.get("status") or "computing")
    p = body.get("progress") or {}
    if isinstance(p.get("step"), int) and isinstance(p.get("steps"), int):
        return f"{status}, {p['step']} of {p['steps']} steps"
    return status


def design_table(plan: dict[str, Any]) -> str:
    """A row per parameter: the best trial type, its interval ratio, the trials of it (and of the
    recorded mix) that would halve the interval, the share of the variance between the networks."""
    grid = plan.get("grid") or {}
    lines = [
        f"design of fit {plan.get('fit')} at θ̂: {len(plan.get('candidates') or [])} candidate trial types "
        f"({len(grid.get('distances') or [])} distances × {len(grid.get('bearings_deg') or [])} bearings, "
        f"{plan.get('per_candidate')} simulated trials each), {plan.get('recorded_trials')} trials recorded",
        "interval ratio: the 90 % interval's width after as many more trials of the type as were recorded, "
        "over its width now (lower is better)",
        "",
    ]
    rows = [("parameter", "best type", "interval ratio", "trials to halve", "recorded mix", "between networks")]

    def needed(n: Any) -> str:
        return "unreachable" if n is None else str(n)

    for name, per in (plan.get("per_parameter") or {}).items():
        best = per.get("best") or {}
        share = per.get("between_network_share")
        rows.append(
            (
                name,
                f"{_g(best.get('distance'))} m, {_g(best.get('bearing_deg'))}°",
                _g(best.get("interval_ratio"), 3),
                needed(per.get("trials_to_halve_interval")),
                needed(per.get("recorded_mix_trials_to_halve_interval")),
                "?" if share is None else f"{100 * share:.0f} %",
            )
        )
    widths = [max(len(r[k]) for r in rows) for k in range(len(rows[0]))]
    lines += ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)).rstrip() for r in rows]
    return "\n".join(lines)


def _floats(text: str | None, flag: str) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(item) for item in text.split(",")]
    except ValueError:
        raise UsageError(f"{flag} expects numbers separated by commas, got {text!r}") from None


def cmd_design(args: argparse.Namespace) -> int:
    grid = {
        "distances": _floats(args.distances, "--distances"),
        "bearings": _floats(args.bearings, "--bearings"),
        "per_candidate": args.per_candidate,
    }
    with _client(args) as client:
        progress = None if args.quiet else ProgressLines(f"design of fit {args.fit}", _design_state)
        try:
            plan = client.design(args.fit, timeout=args.timeout, progress=progress, **grid)
        except KeyboardInterrupt:
            _say(f"irc: stopped waiting; the design of fit {args.fit} is still computed (run this again)")
            return EXIT_INTERRUPTED
        plot = client.design_plot(args.fit, args.plot, timeout=args.timeout, **grid) if args.plot else None
    print(json.dumps(plan) if args.json else design_table(plan))
    if plot is not None:
        _say(f"wrote the design figure of fit {args.fit} to {plot}")
    return 0


def _all_fits(client: Client, dataset: str) -> list[Fit]:
    fits: list[Fit] = []
    while True:
        page = client.fits(dataset=dataset, limit=200, offset=len(fits))
        fits += page
        if len(page) < 200:
            return fits


def _what_goes(client: Client, kind: str, id: str) -> str:
    """What a purge of this dataset or fit removes, in words (from what the lab can read of it)."""
    try:
        if kind == "dataset":
            dataset = client.dataset(id)
            fits = _all_fits(client, id)
            about = ", ".join(
                part for part in (f"{dataset.name!r}" if dataset.name else "", f"{dataset.n_trials} trials") if part
            )
            listed = f"its {len(fits)} fit{'s' if len(fits) != 1 else ''}"
            return (
                f"dataset {id} ({about}) with {listed} and every job of them, their files (upload, "
                "results, reports, beliefs, exports) and the records naming them"
            )
        fit = client.get_fit(id)
        return (
            f"fit {id} ({fit.status}, of dataset {fit.dataset}) with its child jobs, the jobs derived "
            "from it (beliefs, recovery checks), its files (result, report, beliefs, exports) and the "
            "records naming them; the dataset and its other fits stay"
        )
    except ProblemError as e:
        if e.status != 404:
            raise
        return (
            f"{kind} {id} if your lab has it (one deleted softly before is no longer listed: the purge "
            "still removes it) and everything derived from it"
        )


def cmd_purge(args: argparse.Namespace) -> int:
    with _client(args) as client:
        what = _what_goes(client, args.kind, args.id)
        if not args.yes:
            raise UsageError(f"not purged (no --yes): it would remove for good {what}. Run again with --yes to do it")
        if args.kind == "dataset":
            client.purge_dataset(args.id)
        else:
            client.purge_fit(args.id)
    _say(f"purged {what}")
    return 0


def _guarded(func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Every ClientError as one line on stderr and exit status 2."""

    def run(args: argparse.Namespace) -> int:
        try:
            return func(args)
        except ClientError as e:
            print(f"irc: error: {e}", file=sys.stderr, flush=True)
            return EXIT_ERROR

    run.__name__ = run.__qualname__ = func.__name__
    run.__doc__ = func.__doc__
    return run


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register upload, fit-remote, result, report, beliefs, export, compare, recovery, cross-validate,
    design and purge on `irc`'s subparsers."""
    server = argparse.ArgumentParser(add_help=False)
    group = server.add_argument_group("server")
    group.add_argument("--url", default=None, help=f"the service (default: $IRC_URL, else {DEFAULT_URL})")
    group.add_argument("--key", default=None, help="your lab's API key (default: $IRC_API_KEY)")

    p = sub.add_parser(
        "upload",
        parents=[server],
        help="upload a dataset to the service; prints its id",
        description="Upload trials (CSV, Parquet, JSON or NWB; docs/data-contract.md). Prints the "
        "dataset id on stdout (the existing one when the same content was uploaded "
        "before).",
    )
    p.add_argument("file", help="the trials file")
    p.add_argument(
        "--meta",
        metavar="JSON",
        default=None,
        help="the upload's metadata: units, dt, world, columns, filters (JSON text, or @FILE)",
    )
    p.add_argument("--json", action="store_true", help="print the dataset as JSON")
    p.set_defaults(func=_guarded(cmd_upload))

    p = sub.add_parser(
        "fit-remote",
        parents=[server],
        help="start a fit on the service (irc fit fits locally)",
        description="Start a fit of an uploaded dataset on the service. Prints the fit id; with "
        "--wait follows it with a progress bar on stderr and prints the result.",
    )
    p.add_argument("dataset", help="the dataset id (irc upload prints it)")
    p.add_argument(
        "--ensemble", default=DEFAULT_ENSEMBLE, help=f"name@alias or name:version (default {DEFAULT_ENSEMBLE})"
    )
    p.add_argument("--fix", action="append", metavar="NAME=VALUE", help="hold a θ component fixed (repeatable)")
    p.add_argument("--starts", type=int, default=None, help="multi-start: this many starts (server default 3)")
    p.add_argument("--particles", type=int, default=None, help="EM's particles")
    p.add_argument("--max-iterations", type=int, default=None, help="each EM run's cap")
    p.add_argument("--optimizer", choices=("scoring", "adam"), default=None)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--bootstrap", type=int, default=None, metavar="B", help="parametric-bootstrap replicates")
    p.add_argument("--no-report", action="store_true", help="do not build the fit report")
    p.add_argument(
        "--options",
        metavar="JSON",
        default=None,
        help="any other options as a JSON object (docs/api.md); the flags above win",
    )
    p.add_argument("--wait", action="store_true", help="wait for the fit and print its result")
    p.add_argument("--timeout", type=float, default=None, help="with --wait: give up after this many seconds")
    p.add_argument("--quiet", action="store_true", help="with --wait: no progress bar")
    p.add_argument("--json", action="store_true", help="with --wait: print the result as JSON")
    p.set_defaults(func=_guarded(cmd_fit_remote))

    p = sub.add_parser(
        "result",
        parents=[server],
        help="a fit's result from the service",
        description="A fit's result: θ̂ with 90 % intervals (and the share of the uncertainty "
        "between the ensemble's networks), σ_a, the log-likelihood and the warnings.",
    )
    p.add_argument("fit", help="the fit id")
    p.add_argument("--json", action="store_true", help="the result as JSON (as GET /v1/fits/{id} has it)")
    p.set_defaults(func=_guarded(cmd_result))

    p = sub.add_parser("report", parents=[server], help="download a fit's HTML report from the service")
    p.add_argument("fit", help="the fit id")
    p.add_argument("--out", required=True, metavar="FILE", help="the HTML file to write")
    p.add_argument("--figures", action="store_true", help="the figures too, as PNGs in FILE's stem + _figures/")
    p.set_defaults(func=_guarded(cmd_report))

    p = sub.add_parser(
        "beliefs",
        parents=[server],
        help="download a fit's per-trial beliefs from the service",
        description="The agent's beliefs per trial and time step under the fit's θ̂ (columns: "
        "docs/science/belief.md), written to FILE as the server sends them. The server computes the "
        "table on the first request; this follows the computation, with a line on stderr as it goes.",
    )
    p.add_argument("fit", help="the fit id")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    p.add_argument(
        "--format",
        choices=tuple(BELIEF_FORMATS),
        default=None,
        help="csv, parquet, or nwb (a dataset uploaded as NWB only: the upload with the table added); "
        "default: from FILE's suffix, else csv",
    )
    p.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_guarded(cmd_beliefs))

    p = sub.add_parser(
        "export",
        parents=[server],
        help="download a fit in the formats a lab's own tools read",
        description="The fit as ArviZ InferenceData in one netCDF-4 file (arviz.from_netcdf; what its "
        "groups hold: docs/science/exports.md), or with --what trials its per-trial table as Parquet.",
    )
    p.add_argument("fit", help="the fit id")
    p.add_argument("--out", required=True, metavar="FILE", help="the file to write")
    p.add_argument(
        "--what", choices=tuple(EXPORTS), default="inference-data", help="what to export (default inference-data)"
    )
    p.set_defaults(func=_guarded(cmd_export))

    p = sub.add_parser(
        "compare",
        parents=[server],
        help="which of several fits of one dataset explains it better",
        description="Compare succeeded fits of one dataset, each pair by the likelihood-ratio test when "
        "one fixes what the other fits, Vuong's test otherwise, and print a verdict per pair that says "
        "when the Monte Carlo error decides it.",
    )
    p.add_argument("fits", nargs="+", metavar="FIT", help="two or more fit ids")
    p.add_argument("--level", type=float, default=None, help="the tests' significance level (server default 0.05)")
    p.add_argument("--json", action="store_true", help="the comparisons as a JSON list, one per pair")
    p.set_defaults(func=_guarded(cmd_compare))

    p = sub.add_parser(
        "recovery",
        parents=[server],
        help="a recovery check of a fit's design: can it identify θ?",
        description="The server simulates the fitted agent at θ̂ with the dataset's own trials B times "
        "and fits each replicate as its own job (each as long as the fit itself); then per parameter "
        "the bias, the spread and how many 90 % intervals held θ̂. Follows the check with a line on "
        "stderr as replicates finish (Ctrl-C stops waiting, not the check).",
    )
    p.add_argument("fit", help="the fit id")
    p.add_argument("--replicates", type=int, default=20, metavar="B", help="simulated datasets (default 20)")
    p.add_argument("--plot", metavar="FILE", default=None, help="write the check's figure (PNG) to FILE")
    p.add_argument("--json", action="store_true", help="print the check as JSON")
    p.add_argument("--no-wait", action="store_true", help="start the check and print its id")
    p.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_guarded(cmd_recovery))

    p = sub.add_parser(
        "cross-validate",
        parents=[server],
        help="how well a fit's model predicts trials it was not fitted to (k-fold)",
        description="The server splits the fit's trials into K folds (by --seed), fits the fit's model on "
        "all but one fold and scores the held-out fold, each fold as its own job; then prints the held-out "
        "log-likelihood per fold and in all. Cross-validate two fits with the same --folds and --seed and "
        "`irc compare` adds their comparison on held-out trials. Ctrl-C stops waiting, not the job.",
    )
    p.add_argument("fit", help="the fit id")
    p.add_argument("--folds", type=int, default=5, metavar="K", help="folds (default 5)")
    p.add_argument("--seed", type=int, default=0, help="the seed of the split into folds (default 0)")
    p.add_argument("--json", action="store_true", help="print the cross-validation as JSON")
    p.add_argument("--no-wait", action="store_true", help="start it and print its id")
    p.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_guarded(cmd_cross_validate))

    p = sub.add_parser(
        "design",
        parents=[server],
        help="which trials to run next, at a fit's estimate",
        description="The server simulates trials of each candidate type (target distance × bearing) with "
        "the fitted agent and prints, per parameter, the type that would narrow its 90 % interval most "
        "and how many more trials of it would halve the interval ('unreachable' where the uncertainty "
        "lies between the ensemble's networks). Computed once per fit and grid; this follows the "
        "computation with a line on stderr as it goes.",
    )
    p.add_argument("fit", help="the fit id")
    p.add_argument("--distances", metavar="LIST", default=None, help="target distances in m, e.g. 1,2.5,4")
    p.add_argument(
        "--bearings",
        metavar="LIST",
        default=None,
        help="target bearings in degrees, e.g. --bearings=-40,0,40 (with '=': the list starts with '-')",
    )
    p.add_argument("--per-candidate", type=int, default=None, metavar="M", help="trials simulated per type (4–64)")
    p.add_argument("--plot", metavar="FILE", default=None, help="write the design's figure (PNG) to FILE")
    p.add_argument("--json", action="store_true", help="print the design as JSON")
    p.add_argument("--timeout", type=float, default=None, help="give up waiting after this many seconds")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=_guarded(cmd_design))

    p = sub.add_parser(
        "purge",
        parents=[server],
        help="delete a dataset or a fit for good",
        description="Delete a dataset (with its fits) or a fit for good: rows, files and the records "
        "naming them (audited; docs/operations/data-deletion.md). Without --yes it says what it would "
        "remove and removes nothing. A job of it that holds a worker is cancelled first.",
    )
    p.add_argument("kind", choices=("dataset", "fit"), help="what ID names")
    p.add_argument("id", metavar="ID", help="the dataset's or fit's id")
    p.add_argument("--yes", action="store_true", help="do it")
    p.set_defaults(func=_guarded(cmd_purge))
