"""What the client raises: every error is a ClientError, and its str() is one line.

- ProblemError: the server answered non-2xx; carries the RFC 9457 problem (status, type, title,
  detail, instance and extension members such as `field`, `row`, `column`, `errors`).
- ServerUnreachable: no answer at all (the server is not running, the URL is wrong, a timeout).
- FitFailed: a fit ended failed or cancelled; carries the fit and the job's error.
- NotReady: a result or report was asked of a fit that has not finished.
- WaitTimeout: `Client.wait` ran past its timeout; carries the fit as last seen.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

    from app.client.results import Fit

# The members every problem has (RFC 9457 §3.1); anything else is an extension member.
PROBLEM_MEMBERS = ("type", "title", "status", "detail", "instance")


def one_line(text: str) -> str:
    return " ".join(str(text).split())


class ClientError(Exception):
    """Anything the client raises on purpose."""

    def __str__(self) -> str:
        return one_line(super().__str__())


class ServerUnreachable(ClientError):
    """No HTTP answer: connection refused, a DNS failure, a timeout."""


class ProblemError(ClientError):
    """A non-2xx answer, as its RFC 9457 problem. `str(e)` is "<title>: <detail>"."""

    def __init__(
        self,
        status: int,
        title: str,
        detail: str | None = None,
        type: str = "about:blank",
        instance: str | None = None,
        extra: dict[str, Any] | None = None,
        headers: dict[str, str] | None = None,
    ):
        self.status, self.title, self.detail = status, title, detail
        self.type, self.instance = type, instance
        self.extra: dict[str, Any] = dict(extra or {})  # extension members: field, row, column, errors, …
        self.headers: dict[str, str] = dict(headers or {})
        super().__init__(f"{title}: {detail}" if detail else title)

    @property
    def field(self) -> Any:
        """The `field` the server named (422s on fit options, surfaces, …), or None."""
        return self.extra.get("field")

    @property
    def problem(self) -> dict[str, Any]:
        """The problem as the server sent it (or as the client made it of a non-problem answer)."""
        body: dict[str, Any] = {"type": self.type, "title": self.title, "status": self.status}
        if self.detail is not None:
            body["detail"] = self.detail
        if self.instance is not None:
            body["instance"] = self.instance
        return {**body, **self.extra}

    @classmethod
    def from_response(cls, response: httpx.Response) -> ProblemError:
        """The problem of an error answer. An answer that is not a problem (a proxy's HTML page, an
        older server's JSON) still becomes one: its reason phrase as title, its text as detail."""
        body: Any = None
        try:
            body = response.json()
        except ValueError:
            pass
        headers = {k: v for k, v in response.headers.items() if k.lower() in ("retry-after", "www-authenticate")}
        if isinstance(body, dict) and isinstance(body.get("title"), str):
            extra = {k: v for k, v in body.items() if k not in PROBLEM_MEMBERS}
            detail = body.get("detail")
            return cls(
                int(body.get("status") or response.status_code),
                body["title"],
                None if detail is None else str(detail),
                str(body.get("type") or "about:blank"),
                body.get("instance"),
                extra,
                headers,
            )
        detail = None
        if isinstance(body, dict) and "detail" in body:  # FastAPI's default error body
            detail = str(body["detail"])
        elif response.text.strip():
            detail = one_line(response.text)[:300]
        title = response.reason_phrase or f"HTTP {response.status_code}"
        return cls(response.status_code, title, detail, headers=headers)

    def __reduce__(self) -> Any:  # picklable with its members (exceptions pickle their args only)
        return (type(self), (self.status, self.title, self.detail, self.type, self.instance, self.extra, self.headers))


class FitFailed(ClientError):
    """A fit that ended `failed` (its error says why) or `cancelled`."""

    def __init__(self, fit: Fit):
        self.fit = fit
        self.error: dict[str, Any] = dict(fit.error or {})
        if fit.status == "cancelled":
            message = f"fit {fit.id} was cancelled"
        else:
            title, detail = self.error.get("title"), self.error.get("detail")
            why = ": ".join(str(p) for p in (title, detail) if p) or "no error recorded"
            message = f"fit {fit.id} failed: {why}"
        super().__init__(message)


class NotReady(ClientError):
    """The fit has not finished: no result or report yet."""

    def __init__(self, fit: Fit):
        self.fit = fit
        super().__init__(
            f"fit {fit.id} is {fit.status} ({fit.describe_progress()}): no result yet; "
            "wait for it (Client.wait, or `irc fit-remote --wait`)"
        )


class WaitTimeout(ClientError, TimeoutError):
    """Client.wait gave up; `fit` is the fit as last seen (still queued or running)."""

    def __init__(self, fit: Fit, timeout: float):
        self.fit, self.timeout = fit, timeout
        super().__init__(f"fit {fit.id} still {fit.status} after {timeout:g} s ({fit.describe_progress()})")
