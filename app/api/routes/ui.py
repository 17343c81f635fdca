"""The results page: a small read-only web UI at /ui (static files in app/ui/, plain ES modules, no
build step). The browser keeps the lab's key in sessionStorage and calls the JSON API with it in
X-API-Key; these routes serve only the files and need no key.

Only the files named in ASSETS are served: the name in the URL is looked up in that dict (built at
import), so no part of a request path ever reaches the filesystem. Every response carries a strict
Content-Security-Policy: scripts and styles from this origin only (no inline script or style), images
also from blob: (report figures fetched with the key) and data: (the HTML report's embedded figures),
frames from this origin and blob: (the report is shown in a sandboxed srcdoc frame, which inherits
this policy; its stylesheet is applied through the CSSOM, which style-src does not restrict).

Not in the OpenAPI document: these are pages, not API operations.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Response
from fastapi.responses import RedirectResponse

from app.core.problems import Problem

router = APIRouter(include_in_schema=False)

UI_DIR = Path(__file__).resolve().parents[2] / "ui"
ASSETS: dict[str, tuple[Path, str]] = {
    name: (UI_DIR / name, media_type)
    for name, media_type in (
        ("app.js", "text/javascript; charset=utf-8"),
        ("style.css", "text/css; charset=utf-8"),
    )
}
INDEX = UI_DIR / "index.html"

CSP = (
    "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; frame-src 'self' blob:; object-src 'none'; base-uri 'none'; form-action 'self'; "
    "frame-ancestors 'none'"
)
HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Cache-Control": "no-cache",
}


def _file(path: Path, media_type: str) -> Response:
    return Response(path.read_bytes(), media_type=media_type, headers=HEADERS)


@router.get("/ui")
def index() -> Response:
    return _file(INDEX, "text/html; charset=utf-8")


@router.get("/ui/")
def index_slash() -> RedirectResponse:
    return RedirectResponse("/ui", status_code=308)


@router.get("/ui/static/{name}")
def static(name: str) -> Response:
    asset = ASSETS.get(name)
    if asset is None:
        raise Problem(404, "Not found", "no such file of the web UI", slug="not-found")
    return _file(*asset)
