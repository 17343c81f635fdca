"""RFC 9457 problem details for every error the API gives."""

from __future__ import annotations

import json
import logging
from typing import Any, Sequence

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException

MEDIA_TYPE = "application/problem+json"
TYPE_BASE = "https://irc-lab.example/problems/"


class Problem(Exception):
    def __init__(
        self,
        status: int,
        title: str,
        detail: str | None = None,
        slug: str | None = None,
        headers: dict[str, str] | None = None,
        **extra: Any,
    ):
        super().__init__(detail or title)
        self.status, self.title, self.detail = status, title, detail
        self.slug = slug or title.lower().replace(" ", "-")
        self.headers = headers
        self.extra = extra


def problem_response(
    status: int,
    title: str,
    detail: str | None = None,
    slug: str | None = None,
    instance: str | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": TYPE_BASE + (slug or title.lower().replace(" ", "-")),
        "title": title,
        "status": status,
    }
    if detail:
        body["detail"] = detail
    if instance:
        body["instance"] = instance
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE, headers=headers)


def not_found(what: str) -> Problem:
    return Problem(404, "Not found", f"no {what} with that id", slug="not-found")


def _location(loc: Sequence[Any]) -> str:
    return ".".join(str(p) for p in loc if p not in ("body",)) or "body"


# The shape of every error body (RFC 9457), as the OpenAPI document states it.
PROBLEM_SCHEMA: dict[str, Any] = {
    "title": "Problem",
    "type": "object",
    "required": ["type", "title", "status"],
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
    },
    "additionalProperties": True,  # extension members: row, column, field, errors, …
}
_DESCRIPTIONS = {
    400: "The request cannot be read (body, multipart form or a header)",
    401: "No API key, or not a valid one",
    403: "An admin key is needed",
    404: "No such resource (or another lab's)",
    409: "Conflict with the resource's state",
    413: "The body is over the size limit",
    422: "Invalid input; the detail names the field, row or column",
    429: "Over the request rate; see Retry-After",
    503: "A dependency is down; retry later",
    507: "Over the lab's stored-bytes quota",
}
UNLIMITED_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})  # no rate limit (app.core.limits.RateLimit)
# The `responses` entry of a route that answers problems (the shape is filled in by `_document`).
PROBLEM_RESPONSE: dict[str, Any] = {"content": {MEDIA_TYPE: {}}}


def _document(schema: dict[str, Any]) -> dict[str, Any]:
    """Every operation documents the problems the middleware and the framework can answer, with the
    problem schema; FastAPI's default 422 body (HTTPValidationError) is never sent, so it goes."""
    schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = PROBLEM_SCHEMA
    ref = {"schema": {"$ref": "#/components/schemas/Problem"}}
    for path, operations in schema.get("paths", {}).items():
        for op in operations.values():
            headers = {p["name"].lower() for p in op.get("parameters", []) if p.get("in") == "header"}
            codes = {code for code in map(int, op.get("responses", {})) if code >= 400}
            codes |= {401} if "x-api-key" in headers else set()
            codes |= {400} if "idempotency-key" in headers else set()
            codes |= {400, 413} if "requestBody" in op else set()
            codes |= {404} if "{" in path else set()
            codes |= set() if path in UNLIMITED_PATHS else {429}
            if op.get("parameters") or "requestBody" in op:
                codes.add(422)
            responses = op.setdefault("responses", {})
            for code in sorted(codes):
                entry = responses.setdefault(str(code), {})
                entry.setdefault("description", _DESCRIPTIONS.get(code, "Error"))
                entry["content"] = {MEDIA_TYPE: ref}
            if "429" in responses:
                responses["429"]["headers"] = {
                    "Retry-After": {"description": "seconds until a request is accepted", "schema": {"type": "integer"}}
                }
    text = json.dumps(schema)
    for unused in ("HTTPValidationError", "ValidationError"):
        if f'"#/components/schemas/{unused}"' not in text:
            schema["components"]["schemas"].pop(unused, None)
    return schema


def install(app: FastAPI) -> None:
    build_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _document(build_openapi())
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem) -> JSONResponse:
        return problem_response(exc.status, exc.title, exc.detail, exc.slug, request.url.path, exc.headers, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"field": _location(e.get("loc", ())), "message": e.get("msg", "invalid")} for e in exc.errors()]
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5])
        return problem_response(422, "Invalid request", detail, "invalid-request", request.url.path, errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        titles = {
            400: "Bad request",
            404: "Not found",
            405: "Method not allowed",
            413: "Content too large",
            401: "Unauthorized",
        }
        title = titles.get(exc.status_code, "HTTP error")
        detail = str(exc.detail) if exc.detail else None
        # The framework's own words, made to say what is wrong.
        if detail is not None:
            detail = {
                "Not Found": f"no route matches {request.url.path}",
                "Method Not Allowed": f"{request.method} is not allowed on {request.url.path}",
                "There was an error parsing the body": "the body could not be read as JSON (not UTF-8, nested too "
                "deeply, or a number with too many digits)",
            }.get(detail, detail)
        return problem_response(
            exc.status_code, title, detail, instance=request.url.path, headers=getattr(exc, "headers", None)
        )

    @app.exception_handler(OperationalError)
    @app.exception_handler(PoolTimeout)
    async def _database_down(request: Request, exc: Exception) -> JSONResponse:
        return problem_response(
            503,
            "Service unavailable",
            "the database is unreachable; retry shortly",
            "database-unavailable",
            request.url.path,
            headers={"Retry-After": "5"},
        )

    @app.exception_handler(DBAPIError)
    async def _database_error(request: Request, exc: DBAPIError) -> JSONResponse:
        if exc.connection_invalidated:
            return problem_response(
                503,
                "Service unavailable",
                "the database connection was lost; retry shortly",
                "database-unavailable",
                request.url.path,
                headers={"Retry-After": "5"},
            )
        if isinstance(exc, DataError):
            # Routes check what they take from the request; this is the backstop for a value the
            # database cannot even compare (a NUL character in PostgreSQL text, a number past bigint).
            return problem_response(
                422,
                "Invalid request",
                "a value in the request is out of range or contains a character the database cannot store (e.g. NUL)",
                "invalid-request",
                request.url.path,
            )
        raise exc

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        logging.getLogger("irc").exception("unhandled error on %s", request.url.path)
        return problem_response(
            500,
            "Internal error",
            "an unexpected error occurred; it has been logged",
            "internal-error",
            request.url.path,
        )
