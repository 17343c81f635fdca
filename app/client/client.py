"""`Client(url, key)`: the service's API from Python, over httpx, with typed results.

    client = Client("http://127.0.0.1:8000", "irc_…")       # or $IRC_URL and $IRC_API_KEY
    dataset = client.upload("sim.csv", {"name": "mouse 7"})
    fit = client.wait(client.fit(dataset, particles=16, seed=1), progress=True)
    print(client.result(fit).table())
    client.report(fit, "report.html")

Every non-2xx answer raises ProblemError (the server's RFC 9457 problem); no answer at all raises
ServerUnreachable. GETs, and POSTs sent with an Idempotency-Key (uploads and fits always are), are
retried on 429 and 503 after the server's Retry-After.
"""

from __future__ import annotations

import io
import json
import os
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Mapping, TypeVar

import httpx

from app.client.errors import ClientError, FitFailed, NotReady, ProblemError, ServerUnreachable, WaitTimeout
from app.client.progress import FitBar
from app.client.results import (
    Comparison,
    CrossValidation,
    Dataset,
    Fit,
    FitGroup,
    FitResult,
    GroupFit,
    Recovery,
    SideBySide,
)

if TYPE_CHECKING:
    import pandas  # type: ignore[import-untyped]  # no type information (no py.typed)

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_ENSEMBLE = "firefly@default"
USER_AGENT = "irc-lab-client/1"
# Upload content types by file name (the server also sniffs the content, and the two must agree).
CONTENT_TYPES = {
    ".csv": "text/csv",
    ".parquet": "application/vnd.apache.parquet",
    ".pq": "application/vnd.apache.parquet",
    ".json": "application/json",
    ".nwb": "application/x-nwb",
}
RETRY_STATUSES = frozenset({429, 503})
REDIRECTS = frozenset({301, 302, 303, 307, 308})  # followed by hand where a route may redirect (see _follow)
MAX_REDIRECTS = 10
MAX_RETRY_AFTER_S = 30.0
PARQUET_MAGIC = b"PAR1"
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"  # the signature of an HDF5 file (netCDF-4 and NWB are HDF5)
NETCDF4_MAGIC = HDF5_MAGIC
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# The beliefs' formats and the media types asked for (NWB: for a dataset uploaded as NWB only).
BELIEF_FORMATS = {"csv": "text/csv", "parquet": "application/vnd.apache.parquet", "nwb": "application/x-nwb"}

FitRef = Fit | str
R = TypeVar("R", Recovery, CrossValidation)
DatasetRef = Dataset | str


def _fit_id(fit: FitRef) -> str:
    fit_id = fit.id if isinstance(fit, Fit) else str(fit)
    if not fit_id or "/" in fit_id:
        raise ClientError(f"not a fit id: {fit_id!r}")
    return fit_id


def _dataset_id(dataset: DatasetRef) -> str:
    dataset_id = dataset.id if isinstance(dataset, Dataset) else str(dataset)
    if not dataset_id or "/" in dataset_id:
        raise ClientError(f"not a dataset id: {dataset_id!r}")
    return dataset_id


def _retry_after(response: httpx.Response, default: float) -> float:
    try:
        return min(max(float(response.headers.get("retry-after", default)), 0.0), MAX_RETRY_AFTER_S)
    except ValueError:  # an HTTP date: not worth parsing, take the default
        return default


def _newer_route(e: ProblemError, route: str) -> ProblemError:
    """A 404 for a route this server does not have (not for a fit it does not have), said so."""
    if e.status == 404 and (e.detail or "").startswith("no route matches"):
        return ProblemError(
            e.status,
            e.title,
            f"{e.detail}: this server predates {route} (see docs/client.md)",
            e.type,
            e.instance,
            e.extra,
            e.headers,
        )
    return e


def _write_atomically(path: Path, content: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.part")
    try:
        tmp.write_bytes(content)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


class Client:
    """The IRC Lab Service API. `url` defaults to $IRC_URL (else http://127.0.0.1:8000), `key` to
    $IRC_API_KEY. Use it as a context manager, or call close(), to release its connections.

    `poll_interval` and `max_poll_interval` set the backoff of every wait (a fit, the beliefs, a
    comparison): the first poll after `poll_interval` seconds, each next one 1.5 × later, at most
    `max_poll_interval`. `transport` is httpx's (tests pass an httpx.MockTransport or an ASGI app's).
    """

    def __init__(
        self,
        url: str | None = None,
        key: str | None = None,
        *,
        timeout: float = 60.0,
        retries: int = 3,
        poll_interval: float = 0.5,
        max_poll_interval: float = 5.0,
        transport: httpx.BaseTransport | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.url = (url or os.environ.get("IRC_URL") or DEFAULT_URL).rstrip("/")
        self.key = key if key is not None else os.environ.get("IRC_API_KEY")
        self.retries, self.poll_interval, self.max_poll_interval = retries, poll_interval, max_poll_interval
        self._sleep = sleep
        headers = {"User-Agent": USER_AGENT, "Accept": "application/json, application/problem+json"}
        if self.key:
            headers["X-API-Key"] = self.key
        self._http = httpx.Client(
            base_url=self.url, headers=headers, timeout=timeout, transport=transport, follow_redirects=False
        )

    def __repr__(self) -> str:
        return f"Client({self.url!r}, key={'set' if self.key else 'not set'})"

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # -- HTTP --------------------------------------------------------------------------------------

    def _same_origin(self, url: str) -> str:
        """A URL the server gave (a Location, a link): relative ones as they are; an absolute one
        only on this client's origin (the key is never sent elsewhere)."""
        target = httpx.URL(url)
        if not target.is_relative_url:
            base = httpx.URL(self.url)
            if (target.scheme, target.host, target.port) != (base.scheme, base.host, base.port):
                raise ClientError(
                    f"the server pointed to another origin ({target.scheme}://{target.host}); "
                    "not following it with your key"
                )
        return url

    def request(self, method: str, path: str, *, ok: Iterable[int] = (), **kwargs: Any) -> httpx.Response:
        """One API call: the answer when it is 2xx (or in `ok`), else ProblemError; ServerUnreachable
        when no answer comes. Retries 429/503 for GETs and for requests with an Idempotency-Key."""
        retryable = method.upper() == "GET" or "Idempotency-Key" in (kwargs.get("headers") or {})
        ok = set(ok)
        for attempt in range(self.retries + 1):
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TimeoutException as e:
                raise ServerUnreachable(
                    f"{self.url} did not answer {method} {path} in time ({type(e).__name__})"
                ) from None
            except httpx.TransportError as e:
                why = str(e) or type(e).__name__
                raise ServerUnreachable(
                    f"cannot reach {self.url} ({why}); is the server running? (`irc serve` or `make run`)"
                ) from None
            if response.is_success or response.status_code in ok:
                return response
            if retryable and response.status_code in RETRY_STATUSES and attempt < self.retries:
                self._sleep(_retry_after(response, 1.0 * 2**attempt))
                continue
            raise ProblemError.from_response(response)
        raise AssertionError("unreachable")  # the loop returns or raises

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        response = self.request(method, path, **kwargs)
        try:
            return response.json()
        except ValueError:
            raise ClientError(
                f"{method} {path}: the server's answer is not JSON "
                f"({response.headers.get('content-type', 'no content type')})"
            ) from None

    def _target(self, response: httpx.Response, location: str) -> str:
        """A Location the server sent, resolved against the request; on this client's origin only."""
        return self._same_origin(str(response.request.url.join(location)))

    def _follow(
        self,
        response: httpx.Response,
        what: str,
        timeout: float | None,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> httpx.Response:
        """Poll an answer of 202 (computing: poll its Location, else the same URL) until it is
        final, following redirects on the way (on this origin only: the key goes with them). A JSON
        status on the way (`queued`/`running`) counts as not ready; `failed` or `cancelled` raises.
        `progress` is called with each answer that is not ready yet (its JSON object; {} without)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        interval, redirects = self.poll_interval, 0
        location = str(response.request.url)
        while True:
            if response.status_code in REDIRECTS and "location" in response.headers:
                redirects += 1
                if redirects > MAX_REDIRECTS:
                    raise ClientError(f"{what}: more than {MAX_REDIRECTS} redirects")
                response = self.request(
                    "GET", self._target(response, response.headers["location"]), ok={202} | REDIRECTS
                )
                continue
            pending = response.status_code == 202
            body: Any = None
            if "json" in response.headers.get("content-type", ""):
                try:
                    body = response.json()
                except ValueError:
                    body = None
            if not pending:
                status = body.get("status") if isinstance(body, dict) else None
                if status in ("queued", "running"):
                    pending = True
                elif status in ("failed", "cancelled") and isinstance(body, dict):
                    error = body.get("error") or {}
                    why = ": ".join(str(p) for p in (error.get("title"), error.get("detail")) if p)
                    raise ClientError(f"{what} {status}" + (f": {why}" if why else ""))
            if not pending:
                return response
            if progress is not None:
                progress(body if isinstance(body, dict) else {})
            if "location" in response.headers:
                location = self._target(response, response.headers["location"])
            wait = _retry_after(response, interval) if "retry-after" in response.headers else interval
            if deadline is not None and time.monotonic() + wait > deadline:
                raise ClientError(f"{what} not ready after {timeout:g} s")
            self._sleep(wait)
            interval = min(interval * 1.5, self.max_poll_interval)
            response = self.request("GET", location, ok={202} | REDIRECTS)

    # -- datasets ----------------------------------------------------------------------------------

    def upload(
        self,
        file: str | os.PathLike[str] | bytes,
        metadata: Mapping[str, Any] | str | None = None,
        *,
        filename: str | None = None,
        idempotency_key: str | None = None,
    ) -> Dataset:
        """Upload trials (CSV, Parquet, JSON or NWB; docs/data-contract.md). `metadata` declares
        units, Δt, world, column names, filters (a dict, or its JSON text). The same content
        uploaded before gives the existing dataset (`created` False)."""
        if isinstance(file, bytes):
            content, name = file, filename or "trials.csv"
        else:
            path = Path(file)
            try:
                content = path.read_bytes()
            except OSError as e:
                raise ClientError(f"{path}: {e.strerror or e}") from None
            name = filename or path.name
        ctype = CONTENT_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")
        data = None
        if metadata is not None:
            data = {"metadata": metadata if isinstance(metadata, str) else json.dumps(dict(metadata))}
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        response = self.request(
            "POST", "/v1/datasets", files={"file": (name, content, ctype)}, data=data, headers=headers
        )
        dataset = Dataset.from_json(response.json())
        dataset.created = response.status_code == 201
        return dataset

    def dataset(self, dataset: DatasetRef) -> Dataset:
        return Dataset.from_json(self._json("GET", f"/v1/datasets/{_dataset_id(dataset)}"))

    def datasets(self, limit: int = 50, offset: int = 0) -> list[Dataset]:
        """Your lab's datasets, newest first (one page)."""
        page = self._json("GET", "/v1/datasets", params={"limit": limit, "offset": offset})
        return [Dataset.from_json(item) for item in page.get("items", [])]

    def delete_dataset(self, dataset: DatasetRef) -> None:
        self.request("DELETE", f"/v1/datasets/{_dataset_id(dataset)}")

    def purge_dataset(self, dataset: DatasetRef, timeout: float | None = 120.0) -> None:
        """Delete the dataset for good (DELETE /v1/datasets/{id}?purge=true): its rows, every fit and
        job of it, their files and the records naming them (audited; docs/operations/data-deletion.md).
        Works on a dataset deleted softly before. While a job of it holds a worker the server
        cancels it and answers 409 with Retry-After; the request is sent again until the jobs have
        stopped, for at most `timeout` seconds (None: no limit)."""
        self._purge(f"/v1/datasets/{_dataset_id(dataset)}", f"dataset {_dataset_id(dataset)}", timeout)

    def _purge(self, path: str, what: str, timeout: float | None) -> None:
        """DELETE `path`?purge=true, sent again after each 409 with Retry-After (a job of it held a
        worker: the server has cancelled it) until it is done or `timeout` seconds have passed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            response = self.request("DELETE", path, params={"purge": "true"}, ok={409})
            if response.status_code != 409:
                return
            if "retry-after" not in response.headers:
                raise ProblemError.from_response(response)  # a 409 that waiting does not end
            wait = _retry_after(response, 1.0)
            if deadline is not None and time.monotonic() + wait > deadline:
                raise ClientError(f"{what} not purged after {timeout:g} s: {ProblemError.from_response(response)}")
            self._sleep(wait)

    # -- fits --------------------------------------------------------------------------------------

    def _fit_body(
        self, dataset: DatasetRef, ensemble: str, options: Mapping[str, Any], per_subject: bool
    ) -> dict[str, Any]:
        body: dict[str, Any] = {"dataset": _dataset_id(dataset), "ensemble": ensemble, "options": dict(options)}
        if per_subject:
            body["per_subject"] = True
        return body

    def fit(
        self,
        dataset: DatasetRef,
        *,
        ensemble: str = DEFAULT_ENSEMBLE,
        idempotency_key: str | None = None,
        **options: Any,
    ) -> Fit:
        """Start a fit of a dataset (queued; `wait` for it). Options as docs/api.md lists them:
        fixed={...}, start={...}, starts, particles, max_iterations, optimizer, estimator, proposal,
        refine_iterations, uncertainty, bootstrap, seed, report. The server validates them and
        answers 422 (a ProblemError naming the `field`) for one it refuses."""
        response = self.request(
            "POST",
            "/v1/fits",
            json=self._fit_body(dataset, ensemble, options, False),
            headers={"Idempotency-Key": idempotency_key or uuid.uuid4().hex},
        )
        return Fit.from_json(response.json())

    def fit_per_subject(
        self,
        dataset: DatasetRef,
        *,
        ensemble: str = DEFAULT_ENSEMBLE,
        idempotency_key: str | None = None,
        **options: Any,
    ) -> FitGroup:
        """One fit per subject of the dataset (its `subject` column), as a group."""
        response = self.request(
            "POST",
            "/v1/fits",
            json=self._fit_body(dataset, ensemble, options, True),
            headers={"Idempotency-Key": idempotency_key or uuid.uuid4().hex},
        )
        return FitGroup.from_json(response.json())

    def get_fit(self, fit: FitRef) -> Fit:
        """The fit as it is now: status, progress and (once succeeded) the full result."""
        return Fit.from_json(self._json("GET", f"/v1/fits/{_fit_id(fit)}"))

    def fits(
        self, dataset: DatasetRef | None = None, status: str | None = None, limit: int = 50, offset: int = 0
    ) -> list[Fit]:
        """Your lab's fits, newest first (one page; their results lack the trace and per-trial values)."""
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if dataset is not None:
            params["dataset"] = _dataset_id(dataset)
        if status is not None:
            params["status"] = status
        return [Fit.from_json(item) for item in self._json("GET", "/v1/fits", params=params).get("items", [])]

    def cancel(self, fit: FitRef) -> Fit:
        """Cancel a fit: a queued one at once, a running one between iterations."""
        return Fit.from_json(self._json("POST", f"/v1/fits/{_fit_id(fit)}/cancel"))

    def purge_fit(self, fit: FitRef, timeout: float | None = 120.0) -> None:
        """Delete the fit for good (DELETE /v1/fits/{id}?purge=true): its row, its child jobs, the
        jobs derived from it (its beliefs, its recovery checks), every file under its folder and the
        records naming them (audited); its dataset and other fits stay. Waits out a 409 as
        `purge_dataset` does."""
        self._purge(f"/v1/fits/{_fit_id(fit)}", f"fit {_fit_id(fit)}", timeout)

    def wait(
        self,
        fit: FitRef,
        progress: bool | FitBar = False,
        timeout: float | None = None,
        tolerate_unreachable: int = 5,
        report: bool = True,
    ) -> Fit:
        """Poll the fit until it has finished (backoff from `poll_interval` to `max_poll_interval`)
        and return it succeeded; with report=True (the default) until its report, built after the
        fit has succeeded, is no longer pending too (`fit.report`: ready, failed, skipped).
        progress=True shows a tqdm bar on stderr fed by the fit's progress.
        Raises FitFailed when it failed or was cancelled, WaitTimeout past `timeout` seconds, and
        ServerUnreachable after `tolerate_unreachable` polls in a row got no answer (a server
        restarting for a moment does not end the wait)."""
        fit_id = _fit_id(fit)
        bar = progress if isinstance(progress, FitBar) else FitBar() if progress else None
        deadline = None if timeout is None else time.monotonic() + timeout
        interval, unreachable = self.poll_interval, 0
        current: Fit | None = None
        try:
            while True:
                try:
                    latest = self.get_fit(fit_id)
                    unreachable = 0
                except ServerUnreachable:
                    unreachable += 1
                    if unreachable > tolerate_unreachable:
                        raise
                    latest = None
                if latest is not None:
                    if current is not None and (latest.status != current.status):
                        interval = self.poll_interval  # it just started (or ended): look again soon
                    current = latest
                    if bar is not None:
                        bar.update(current)
                    if current.done and not (report and current.succeeded and current.report == "pending"):
                        break
                if deadline is not None and time.monotonic() >= deadline:
                    raise WaitTimeout(current or Fit(id=fit_id), timeout or 0.0)
                pause = interval if deadline is None else max(min(interval, deadline - time.monotonic()), 0.0)
                self._sleep(pause)
                interval = min(interval * 1.5, self.max_poll_interval)
        finally:
            if bar is not None:
                bar.close(current)
        assert current is not None  # the loop ends on a finished fit
        if not current.succeeded:
            raise FitFailed(current)
        return current

    def result(self, fit: FitRef) -> FitResult:
        """The result of a succeeded fit. FitFailed when it failed or was cancelled, NotReady while
        it is queued or running."""
        current = self.get_fit(fit)
        if current.status in ("failed", "cancelled"):
            raise FitFailed(current)
        if not current.succeeded or current.result is None:
            raise NotReady(current)
        return current.result

    # -- reports -----------------------------------------------------------------------------------

    def report(self, fit: FitRef, path: str | os.PathLike[str], figures: bool = False) -> Path:
        """Download the fit's report (one self-contained HTML page) to `path`; with figures=True its
        PNGs too, beside it as `<stem>_figures/<name>.png`. Returns the page's path. The server
        answers 409 (ProblemError) while the fit has not succeeded or its report is not built."""
        fit_id = _fit_id(fit)
        page = self.request("GET", f"/v1/fits/{fit_id}/report", headers={"Accept": "text/html"})
        out = _write_atomically(Path(path), page.content)
        if figures:
            self.figures(fit_id, out.with_name(f"{out.stem}_figures"))
        return out

    def report_data(self, fit: FitRef) -> dict[str, Any]:
        """Every number the report plots (GET /v1/fits/{id}/report.json)."""
        data: dict[str, Any] = self._json("GET", f"/v1/fits/{_fit_id(fit)}/report.json")
        return data

    def figures(self, fit: FitRef, folder: str | os.PathLike[str]) -> dict[str, Path]:
        """Download the report's figures as PNGs into `folder`: name → path."""
        fit_id = _fit_id(fit)
        result = self.result(fit_id)
        links = result.figures
        if not links:
            why = (result.report or {}).get("error") if result.report else "the fit was run with report=false"
            raise ClientError(f"fit {fit_id} has no report figures ({why})")
        out = {}
        for name, link in links.items():
            if not name or "/" in name or name.startswith("."):
                continue
            png = self.request("GET", self._same_origin(link), headers={"Accept": "image/png"})
            out[name] = _write_atomically(Path(folder) / f"{name}.png", png.content)
        return out

    # -- beliefs and comparisons (an older server answers 404: _newer_route) ----------------------

    def beliefs(
        self,
        fit: FitRef,
        format: str | None = None,
        timeout: float | None = None,
        trials: Iterable[int | str] | None = None,
        retry: bool = False,
    ) -> pandas.DataFrame:
        """The agent's beliefs per trial and time step under θ̂ (a pandas DataFrame; needs pandas, and
        pyarrow for Parquet). `format`: "parquet" (the default where pyarrow is installed) or "csv";
        `trials`: the ids of the trials wanted (default: every trial of the fit).
        The server computes the table on first request: it answers 202 with a Location to poll,
        then 200 with the table. A computation that failed is a ProblemError (500) until a call
        with `retry=True` starts it again. Needs a server with GET /v1/fits/{id}/beliefs
        (docs/client.md)."""
        try:
            import pandas as pd
        except ImportError:
            raise ClientError("Client.beliefs returns a pandas DataFrame: pip install pandas") from None
        if format is None:
            try:
                import pyarrow  # noqa: F401

                format = "parquet"
            except ImportError:
                format = "csv"
        if format not in ("parquet", "csv"):
            raise ClientError(f"format must be 'parquet' or 'csv', not {format!r}")
        response = self._beliefs(fit, format, timeout, trials, retry, None)
        content = response.content
        if content[:4] == PARQUET_MAGIC:
            return pd.read_parquet(io.BytesIO(content))
        ctype = response.headers.get("content-type", "")
        if "csv" in ctype or (format == "csv" and "json" not in ctype and "html" not in ctype):
            return pd.read_csv(io.BytesIO(content))
        raise ClientError(f"the beliefs of fit {_fit_id(fit)}: expected {format}, got {ctype or 'no content type'}")

    def beliefs_file(
        self,
        fit: FitRef,
        path: str | os.PathLike[str],
        format: str = "csv",
        timeout: float | None = None,
        trials: Iterable[int | str] | None = None,
        retry: bool = False,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> Path:
        """The beliefs table as the server sends it, written to `path` (needs nothing but httpx):
        `format` "csv", "parquet" or "nwb" (a dataset uploaded as NWB only: the upload with the
        table added). Waits for the computation like `beliefs`; `progress` is called with each
        answer that is not ready yet (`status` and the job's `progress`). Returns the path."""
        if format not in BELIEF_FORMATS:
            raise ClientError(f"format must be one of {', '.join(BELIEF_FORMATS)}, not {format!r}")
        response = self._beliefs(fit, format, timeout, trials, retry, progress)
        content, ctype = response.content, response.headers.get("content-type", "")
        fine = {
            "parquet": content[:4] == PARQUET_MAGIC,
            "nwb": content[: len(HDF5_MAGIC)] == HDF5_MAGIC,
            "csv": "csv" in ctype or not any(t in ctype for t in ("json", "html", "parquet")),
        }[format]
        if not fine:
            raise ClientError(f"the beliefs of fit {_fit_id(fit)}: expected {format}, got {ctype or 'no content type'}")
        return _write_atomically(Path(path), content)

    def _beliefs(
        self,
        fit: FitRef,
        format: str,
        timeout: float | None,
        trials: Iterable[int | str] | None,
        retry: bool,
        progress: Callable[[dict[str, Any]], None] | None,
    ) -> httpx.Response:
        """GET /v1/fits/{id}/beliefs, its 202s followed to the table's answer."""
        params = {"format": format}
        if trials is not None:
            params["trials"] = ",".join(str(t) for t in trials)
        if retry:
            params["retry"] = "true"
        accept = {"Accept": BELIEF_FORMATS[format]}
        try:
            response = self.request(
                "GET", f"/v1/fits/{_fit_id(fit)}/beliefs", params=params, ok={202} | REDIRECTS, headers=accept
            )
        except ProblemError as e:
            raise _newer_route(e, "GET /v1/fits/{id}/beliefs") from None
        return self._follow(response, f"the beliefs of fit {_fit_id(fit)}", timeout, progress)

    # -- experiment design: which trials to run next ----------------------------------------------

    def design(
        self,
        fit: FitRef,
        wait: bool = True,
        distances: Iterable[float] | None = None,
        bearings: Iterable[float] | None = None,
        per_candidate: int | None = None,
        retry: bool = False,
        timeout: float | None = None,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> dict[str, Any]:
        """Which trials to run next, at the fit's estimate (GET /v1/fits/{id}/design): per candidate
        target distance × bearing (`distances` in m, `bearings` in degrees: default the server's 5 × 5
        grid) how much more trials of it would narrow each interval, and per parameter the best type
        and the trials of it that would halve the interval (docs/api.md). The server computes it on
        the first request: with `wait` this polls until it is there (`progress` is called with each
        answer that is not ready yet); without, the first answer is returned as it is (`status`
        "queued" or "running" while it is computed). A computation that failed is a ProblemError
        (500) until a call with `retry=True` starts it again."""
        response = self._design(fit, "design", distances, bearings, per_candidate, retry)
        if wait:
            response = self._follow(response, f"the design of fit {_fit_id(fit)}", timeout, progress)
        try:
            body = response.json()
        except ValueError:
            body = None
        if not isinstance(body, dict):
            raise ClientError(f"the design of fit {_fit_id(fit)}: the server's answer is not a JSON object")
        return body

    def design_plot(
        self,
        fit: FitRef,
        path: str | os.PathLike[str],
        distances: Iterable[float] | None = None,
        bearings: Iterable[float] | None = None,
        per_candidate: int | None = None,
        timeout: float | None = None,
        progress: Callable[[dict[str, Any]], None] | None = None,
    ) -> Path:
        """The design's figure (PNG: a heatmap per parameter) written to `path`, once it is computed."""
        response = self._design(fit, "design.png", distances, bearings, per_candidate, False)
        response = self._follow(response, f"the design of fit {_fit_id(fit)}", timeout, progress)
        if response.content[: len(PNG_MAGIC)] != PNG_MAGIC:
            raise ClientError(f"the design figure of fit {_fit_id(fit)}: the server's answer is not a PNG")
        return _write_atomically(Path(path), response.content)

    def _design(
        self,
        fit: FitRef,
        route: str,
        distances: Iterable[float] | None,
        bearings: Iterable[float] | None,
        per_candidate: int | None,
        retry: bool,
    ) -> httpx.Response:
        params: dict[str, str] = {}
        for name, values in (("distances", distances), ("bearings", bearings)):
            if values is not None:
                params[name] = ",".join(repr(float(v)) for v in values)
        if per_candidate is not None:
            params["per_candidate"] = str(int(per_candidate))
        if retry:
            params["retry"] = "true"
        try:
            return self.request("GET", f"/v1/fits/{_fit_id(fit)}/{route}", params=params, ok={202} | REDIRECTS)
        except ProblemError as e:
            raise _newer_route(e, "GET /v1/fits/{id}/design") from None

    # -- exports: the formats a lab's own tools read ----------------------------------------------

    def inference_data(self, fit: FitRef, path: str | os.PathLike[str] | None = None) -> Any:
        """The fit as ArviZ InferenceData (GET /v1/fits/{id}/inference-data: netCDF). With `path`:
        the file written there, its path returned (needs nothing but httpx); without: the
        InferenceData itself, loaded into memory (needs arviz). What its groups hold (a maximum
        likelihood fit is not a posterior): docs/science/exports.md."""
        if path is None:
            try:
                import arviz  # noqa: F401
            except ImportError:
                raise ClientError(
                    "Client.inference_data without a path returns arviz.InferenceData: pip install arviz "
                    "(or pass a path to write the netCDF file)"
                ) from None
        content = self._export(fit, "inference-data", "application/x-netcdf")
        if content[: len(NETCDF4_MAGIC)] != NETCDF4_MAGIC:
            raise ClientError(f"the inference data of fit {_fit_id(fit)}: the server's answer is not netCDF-4")
        if path is not None:
            return _write_atomically(Path(path), content)
        import tempfile

        import arviz as az

        with tempfile.TemporaryDirectory(prefix="irc-idata-") as folder:
            file = _write_atomically(Path(folder) / "inference-data.nc", content)
            idata = az.from_netcdf(str(file))
            idata.load()  # read every group before the file goes (from_netcdf reads lazily)
            if hasattr(idata, "close"):
                idata.close()
        return idata

    def trials_table(self, fit: FitRef) -> pandas.DataFrame:
        """The fit's per-trial table (GET /v1/fits/{id}/trials.parquet) as a pandas DataFrame: trial,
        log_likelihood, steps and, where the fit has a goodness of fit, expected_log_likelihood, z
        and misfit. Needs pandas and pyarrow."""
        try:
            import pandas as pd
            import pyarrow  # noqa: F401
        except ImportError:
            raise ClientError("Client.trials_table returns a pandas DataFrame: pip install pandas pyarrow") from None
        return pd.read_parquet(io.BytesIO(self._trials_parquet(fit)))

    def trials_file(self, fit: FitRef, path: str | os.PathLike[str]) -> Path:
        """The fit's per-trial table (GET /v1/fits/{id}/trials.parquet) written to `path` as the
        server sends it, Parquet (needs nothing but httpx). Returns the path."""
        return _write_atomically(Path(path), self._trials_parquet(fit))

    def _trials_parquet(self, fit: FitRef) -> bytes:
        content = self._export(fit, "trials.parquet", "application/vnd.apache.parquet")
        if content[:4] != PARQUET_MAGIC:
            raise ClientError(f"the trials table of fit {_fit_id(fit)}: the server's answer is not Parquet")
        return content

    def _export(self, fit: FitRef, name: str, media_type: str) -> bytes:
        route = f"GET /v1/fits/{{id}}/{name}"
        try:
            response = self.request("GET", f"/v1/fits/{_fit_id(fit)}/{name}", headers={"Accept": media_type})
        except ProblemError as e:
            raise _newer_route(e, route) from None
        return response.content

    def compare(self, fits: Iterable[FitRef], level: float | None = None, timeout: float | None = None) -> Comparison:
        """Which of two fits of one dataset explains it better: the likelihood-ratio test when one
        fit fixes what the other fits, Vuong's test otherwise, each saying whether the Monte Carlo
        error decides (POST /v1/comparisons; a 202 is polled like the beliefs). `side_by_side`
        only puts fits next to each other."""
        ids = [_fit_id(f) for f in fits]
        body: dict[str, Any] = {"fits": ids}
        if level is not None:
            body["level"] = level
        try:
            response = self.request(
                "POST",
                "/v1/comparisons",
                json=body,
                ok={202} | REDIRECTS,
                headers={"Idempotency-Key": uuid.uuid4().hex},
            )
        except ProblemError as e:
            raise _newer_route(e, "POST /v1/comparisons") from None
        response = self._follow(response, f"the comparison of {', '.join(ids)}", timeout)
        try:
            return Comparison.from_json(response.json())
        except (ValueError, TypeError):
            raise ClientError("the comparison's answer is not a JSON object") from None

    def recovery(
        self,
        fit: FitRef,
        replicates: int = 20,
        wait: bool = True,
        timeout: float | None = None,
        progress: Callable[[Recovery], None] | None = None,
    ) -> Recovery:
        """Can this design identify θ? The server simulates the fitted agent at θ̂ with the dataset's
        own trials `replicates` times and fits each as its own job (POST /v1/fits/{id}/recovery);
        with wait=True this polls until every replicate is fitted (as long as `replicates` fits,
        spread over the workers) and returns the check with its bias, spread and coverage per
        parameter. A check that failed or was cancelled raises ClientError with the server's reason;
        wait=False returns the queued check (poll it with get_recovery). While waiting, `progress`
        is called with the check each time it is found unfinished (its own `progress` counts
        `replicates_done` of `replicates_total`)."""
        return self._job_on_fit(
            fit, "recovery", {"replicates": replicates}, Recovery, "the recovery check", wait, timeout, progress
        )

    def cross_validate(
        self,
        fit: FitRef,
        folds: int = 5,
        seed: int = 0,
        wait: bool = True,
        timeout: float | None = None,
        progress: Callable[[CrossValidation], None] | None = None,
    ) -> CrossValidation:
        """How well does the fit's model predict trials it was not fitted to? The server splits the
        trials into `folds` folds by `seed`, fits the model (the fit's ensemble and options) on all
        but one fold and scores the held-out one, each fold as its own job (POST
        /v1/fits/{id}/cross-validation). Cross-validate two fits with the same folds and seed and
        `compare` adds their held-out comparison (`Comparison.cross_validated`). wait, timeout and
        progress as for `recovery` (the progress counts `folds_done` of `folds_total`)."""
        body = {"folds": folds, "seed": seed}
        return self._job_on_fit(
            fit, "cross-validation", body, CrossValidation, "the cross-validation", wait, timeout, progress
        )

    def get_cross_validation(self, cross_validation: CrossValidation | str) -> CrossValidation:
        cv_id = cross_validation.id if isinstance(cross_validation, CrossValidation) else str(cross_validation)
        return CrossValidation.from_json(self._json("GET", f"/v1/cross-validations/{cv_id}"))

    def _job_on_fit(
        self,
        fit: FitRef,
        route: str,
        body: dict[str, Any],
        resource: type[R],
        what: str,
        wait: bool,
        timeout: float | None,
        progress: Callable[[R], None] | None,
    ) -> R:
        """POST /v1/fits/{id}/<route> (a job of child jobs about the fit), then, with `wait`, poll it
        until it has finished, calling `progress` with it each time it is found unfinished."""
        try:
            response = self.request(
                "POST",
                f"/v1/fits/{_fit_id(fit)}/{route}",
                json=body,
                ok={202},
                headers={"Idempotency-Key": uuid.uuid4().hex},
            )
        except ProblemError as e:
            raise _newer_route(e, f"POST /v1/fits/{{id}}/{route}") from None
        if wait:
            seen: Callable[[dict[str, Any]], None] | None = None
            if progress is not None:
                report = progress

                def seen(body: dict[str, Any]) -> None:
                    report(resource.from_json(body))

            response = self._follow(response, f"{what} of fit {_fit_id(fit)}", timeout, seen)
        try:
            return resource.from_json(response.json())
        except (ValueError, TypeError):
            raise ClientError(f"{what}'s answer is not a JSON object") from None

    def get_recovery(self, recovery: Recovery | str) -> Recovery:
        recovery_id = recovery.id if isinstance(recovery, Recovery) else str(recovery)
        return Recovery.from_json(self._json("GET", f"/v1/recoveries/{recovery_id}"))

    def recovery_plot(self, recovery: Recovery | str, path: str | os.PathLike[str]) -> Path:
        """The check's figure (PNG) written to `path`."""
        recovery_id = recovery.id if isinstance(recovery, Recovery) else str(recovery)
        response = self.request("GET", f"/v1/recoveries/{recovery_id}/plot")
        return _write_atomically(Path(path), response.content)

    def group_fit(
        self,
        dataset: DatasetRef,
        model: Mapping[str, Any] | None = None,
        *,
        fixed: Mapping[str, float] | None = None,
        condition_column: bool | None = None,
        ensemble: str = DEFAULT_ENSEMBLE,
        options: Mapping[str, Any] | None = None,
        wait: bool = True,
        timeout: float | None = None,
        progress: Callable[[GroupFit], None] | None = None,
    ) -> GroupFit:
        """Fit the dataset's subjects as a group (POST /v1/group-fits): each subject (or subject and
        condition, with `model["effects"]`) fitted as its own job with `options` (a fit's), then the
        population's median, spread and condition shifts and each subject's shrunk estimate.
        `model`: {"roles": {name: "random" | "shared" | "fixed"}, "effects": [names], "reference":
        condition}; `fixed`: the values of the fixed components. With wait=True this polls until
        the join is done (a group fit that failed or was cancelled raises ClientError with the
        server's reason; `progress` is called with it each time it is found unfinished); wait=False
        returns it queued (poll it with get_group_fit)."""
        body: dict[str, Any] = {"dataset": _dataset_id(dataset), "ensemble": ensemble, "model": dict(model or {})}
        if fixed:
            body["fixed"] = dict(fixed)
        if condition_column is not None:
            body["condition_column"] = condition_column
        if options:
            body["options"] = dict(options)
        try:
            response = self.request(
                "POST", "/v1/group-fits", json=body, ok={202}, headers={"Idempotency-Key": uuid.uuid4().hex}
            )
        except ProblemError as e:
            raise _newer_route(e, "POST /v1/group-fits") from None
        if wait:
            seen: Callable[[dict[str, Any]], None] | None = None
            if progress is not None:
                report = progress

                def seen(body: dict[str, Any]) -> None:
                    report(GroupFit.from_json(body))

            response = self._follow(response, f"the group fit of dataset {_dataset_id(dataset)}", timeout, seen)
        try:
            return GroupFit.from_json(response.json())
        except (ValueError, TypeError):
            raise ClientError("the group fit's answer is not a JSON object") from None

    def get_group_fit(self, group_fit: GroupFit | str) -> GroupFit:
        group_fit_id = group_fit.id if isinstance(group_fit, GroupFit) else str(group_fit)
        return GroupFit.from_json(self._json("GET", f"/v1/group-fits/{group_fit_id}"))

    def group_fit_plot(self, group_fit: GroupFit | str, path: str | os.PathLike[str]) -> Path:
        """The group fit's forest plot (PNG) written to `path`."""
        group_fit_id = group_fit.id if isinstance(group_fit, GroupFit) else str(group_fit)
        response = self.request("GET", f"/v1/group-fits/{group_fit_id}/plot")
        return _write_atomically(Path(path), response.content)

    def side_by_side(self, fits: Iterable[FitRef] | None = None, group: str | None = None) -> SideBySide:
        """θ̂, 90 % intervals, σ_a and log-likelihoods of several fits side by side: the fits named,
        or a per-subject group's (GET /v1/fits/compare)."""
        params: dict[str, str] = {}
        if group is not None:
            params["group"] = group
        if fits is not None:
            params["ids"] = ",".join(_fit_id(f) for f in fits)
        return SideBySide.from_json(self._json("GET", "/v1/fits/compare", params=params))
