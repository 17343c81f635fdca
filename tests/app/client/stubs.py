"""A stub of the service for the client's unit tests: an httpx.MockTransport answering from a table
of handlers, recording every request (method, path, query, headers, body)."""

from __future__ import annotations

import json
from typing import Any, Callable

import httpx

from app.client import Client

PROBLEM = "application/problem+json"
URL = "http://irc.test"
KEY = "irc_0123456789abcdef_secret"

Handler = Callable[[httpx.Request], httpx.Response]


def problem(status: int, title: str, detail: str | None = None, **extra: Any) -> httpx.Response:
    body = {
        "type": f"https://irc-lab.example/problems/{title.lower().replace(' ', '-')}",
        "title": title,
        "status": status,
        **({"detail": detail} if detail else {}),
        **extra,
    }
    return httpx.Response(status, content=json.dumps(body).encode(), headers={"content-type": PROBLEM})


def fit_json(
    fit_id: str = "f1",
    status: str = "queued",
    progress: dict | None = None,
    result: dict | None = None,
    error: dict | None = None,
    **options: Any,
) -> dict:
    return {
        "id": fit_id,
        "kind": "fit",
        "status": status,
        "dataset": "d1",
        "ensemble": {"ref": "firefly@default", "name": "firefly", "version": 1, "sha256": "ab" * 32},
        "options": {
            "particles": 16,
            "max_iterations": 10,
            "optimizer": "scoring",
            "refine_iterations": 3,
            "starts": 3,
            "uncertainty": True,
            **options,
        },
        "attempts": 1 if status != "queued" else 0,
        "cancel_requested": False,
        "progress": progress,
        "result": result,
        "error": error,
        "created_at": "2026-01-02T03:04:05Z",
        "started_at": None,
        "finished_at": None,
        "links": {"self": f"/v1/fits/{fit_id}", "cancel": f"/v1/fits/{fit_id}/cancel"},
    }


RESULT = {
    "n_trials": 24,
    "units": {"gain_v": "m/s", "goal_radius": "m", "action_cost_w": "1/step"},
    "estimates": {"gain_v": 1.61, "goal_radius": 0.52, "action_cost_w": 0.05},
    "intervals_90": {"gain_v": [1.4, 1.8], "goal_radius": [0.41, None]},
    "std_errors": {"gain_v": 0.1, "goal_radius": 0.07},
    "sigma_a": 0.05,
    "motor_noise": {"action_v": 0.051, "action_w": 0.049},
    "log_likelihood": 512.25,
    "log_likelihood_se": 0.8,
    "aic": -1000.5,
    "bic": -980.25,
    "converged": True,
    "fixed": {"action_cost_w": 0.05},
    "free": ["gain_v", "goal_radius"],
    "warnings": ["a warning"],
    "between_network": {"members": 4, "errors": {"gain_v": 0.05}, "share": {"gain_v": 0.25, "goal_radius": 0.6}},
    "goodness_of_fit": {"p_value": 0.4},
    "a_key_from_a_newer_server": {"x": 1},
    "report": {"html": "/v1/fits/f1/report", "figures": {"estimates": "/v1/fits/f1/report/estimates.png"}},
}


class Stub:
    """`routes[(method, path)]` → a handler, or a list of responses answered in turn (the last repeats)."""

    def __init__(self, routes: dict[tuple[str, str], Handler | list[httpx.Response] | httpx.Response]):
        self.routes = routes
        self.requests: list[httpx.Request] = []
        self.sleeps: list[float] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        route = self.routes.get((request.method, request.url.path))
        if route is None:
            return problem(404, "Not found", f"no route matches {request.url.path}")
        if isinstance(route, httpx.Response):
            return route
        if isinstance(route, list):
            return route.pop(0) if len(route) > 1 else route[0]
        return route(request)

    def client(self, **kwargs: Any) -> Client:
        kwargs.setdefault("sleep", self.sleeps.append)
        return Client(URL, KEY, transport=httpx.MockTransport(self), **kwargs)

    def paths(self, method: str | None = None) -> list[str]:
        return [str(r.url.raw_path.decode()) for r in self.requests if method in (None, r.method)]


def ok(body: Any, status: int = 200, **headers: str) -> httpx.Response:
    return httpx.Response(status, json=body, headers=headers)
