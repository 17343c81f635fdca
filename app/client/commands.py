"""The client's commands, registered on `irc` by app/cli.py (docs/client.md):

  irc upload FILE [--meta JSON] [--json]              upload trials; prints the dataset id
  irc fit-remote DATASET [options] [--wait] [--json]  start a fit on the server; prints the fit id
                                                      (with --wait: follows it, prints the result)
  irc result FIT [--json]                             the result as a table (or its JSON)
  irc report FIT --out FILE [--figures]               download the HTML report (and its PNGs)

Each takes --url (default $IRC_URL, else http://127.0.0.1:8000) and --key (default $IRC_API_KEY).
Errors are one line on stderr, `irc: error: <title>: <detail>` for the server's problems, with exit
status 2, like every other `irc` command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Callable

from app.client.client import DEFAULT_ENSEMBLE, DEFAULT_URL, Client
from app.client.errors import ClientError, FitFailed
from app.client.results import Fit

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130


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
    """Register upload, fit-remote, result and report on `irc`'s subparsers."""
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
