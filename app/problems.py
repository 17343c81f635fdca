"""RFC 9457 problem details for every error the API gives."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError, OperationalError, TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException

MEDIA_TYPE = "application/problem+json"
TYPE_BASE = "https://irc-lab.example/problems/"


class Problem(Exception):
    def __init__(self, status: int, title: str, detail: str | None = None, slug: str | None = None,
                 headers: dict[str, str] | None = None, **extra: Any):
        super().__init__(detail or title)
        self.status, self.title, self.detail = status, title, detail
        self.slug = slug or title.lower().replace(" ", "-")
        self.headers = headers
        self.extra = extra


def problem_response(status: int, title: str, detail: str | None = None, slug: str | None = None,
                     instance: str | None = None, headers: dict[str, str] | None = None, **extra) -> JSONResponse:
    body = {"type": TYPE_BASE + (slug or title.lower().replace(" ", "-")), "title": title, "status": status}
    if detail:
        body["detail"] = detail
    if instance:
        body["instance"] = instance
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE, headers=headers)


def not_found(what: str) -> Problem:
    return Problem(404, "Not found", f"no {what} with that id", slug="not-found")


def _location(loc) -> str:
    return ".".join(str(p) for p in loc if p not in ("body",)) or "body"


def install(app: FastAPI) -> None:
    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        return problem_response(exc.status, exc.title, exc.detail, exc.slug, request.url.path, exc.headers,
                                **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = [{"field": _location(e.get("loc", ())), "message": e.get("msg", "invalid")}
                  for e in exc.errors()]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5])
        return problem_response(422, "Invalid request", detail, "invalid-request", request.url.path, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        titles = {404: "Not found", 405: "Method not allowed", 413: "Content too large", 401: "Unauthorized"}
        title = titles.get(exc.status_code, "HTTP error")
        return problem_response(exc.status_code, title, str(exc.detail) if exc.detail else None,
                                instance=request.url.path, headers=getattr(exc, "headers", None))

    @app.exception_handler(OperationalError)
    @app.exception_handler(PoolTimeout)
    async def _database_down(request: Request, exc: Exception):
        return problem_response(503, "Service unavailable", "the database is unreachable; retry shortly",
                                "database-unavailable", request.url.path, headers={"Retry-After": "5"})

    @app.exception_handler(DBAPIError)
    async def _database_error(request: Request, exc: DBAPIError):
        if exc.connection_invalidated:
            return problem_response(503, "Service unavailable", "the database connection was lost; retry shortly",
                                    "database-unavailable", request.url.path, headers={"Retry-After": "5"})
        raise exc

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception):
        import logging
        logging.getLogger("irc").exception("unhandled error on %s", request.url.path)
        return problem_response(500, "Internal error", "an unexpected error occurred; it has been logged",
                                "internal-error", request.url.path)
