"""Request limits as ASGI middleware: body size, enforced while the body streams in (not after
buffering it), and request rate, a token bucket per API key."""

from __future__ import annotations

import json
import math
import re
import time
from typing import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.core.problems import MEDIA_TYPE, TYPE_BASE, UNLIMITED_PATHS


class _TooLarge(Exception):
    pass


class BodySizeLimit:
    """ASGI middleware: uploads (POST /v1/datasets) may be `upload_bytes`, other bodies `other_bytes`.
    A declared Content-Length over the limit is refused before reading; a streamed body is cut off
    as soon as it passes the limit."""

    def __init__(self, app: ASGIApp, upload_bytes: int, other_bytes: int, upload_path: str = "/v1/datasets"):
        self.app, self.upload_bytes, self.other_bytes, self.upload_path = app, upload_bytes, other_bytes, upload_path

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.upload_bytes if scope["path"].rstrip("/") == self.upload_path else self.other_bytes
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = 0
                if declared > limit:
                    return await self._refuse(send, limit)
        seen = 0
        exceeded = False
        replaced = False

        async def limited_receive() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    exceeded = True
                    raise _TooLarge()
            return message

        async def guarded_send(message: Message) -> None:
            # The framework may wrap our exception into its own error response: once the limit was
            # passed, whatever it answers becomes the 413.
            nonlocal replaced
            if exceeded:
                if not replaced:
                    replaced = True
                    await self._refuse(send, limit)
                return
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except _TooLarge:
            if not replaced:
                await self._refuse(send, limit)

    @staticmethod
    async def _refuse(send: Send, limit: int) -> None:
        body = json.dumps(
            {
                "type": TYPE_BASE + "content-too-large",
                "title": "Content too large",
                "status": 413,
                "detail": f"the request body is over the limit of {limit} bytes",
            }
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", MEDIA_TYPE.encode()),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


_KEY = re.compile(rb"irc_([0-9a-f]{16})_")  # app.core.security: irc_<key id>_<secret>


class RateLimit:
    """ASGI middleware: a token bucket per API key (its public key id; without a well-formed key, per
    client IP) holding up to `burst` requests and refilled at `per_minute` / 60 a second. A request
    finding it empty gets 429 with Retry-After. /healthz, /readyz and /metrics are exempt (probes,
    scrapers).

    The buckets live in this process: each API replica keeps its own, so N replicas allow N times the
    rate in all (a hard global bound needs a shared limiter in front, e.g. at the proxy). Behind a
    proxy, keyless requests share the proxy's address. Buckets are evicted least recently used
    beyond `max_buckets` (a client cycling made-up keys gets fresh buckets, but cannot grow memory)."""

    EXEMPT = UNLIMITED_PATHS

    def __init__(
        self,
        app: ASGIApp,
        per_minute: int,
        burst: int,
        max_buckets: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.app, self.per_minute, self.burst = app, per_minute, burst
        self.rate = per_minute / 60.0  # tokens a second
        self.max_buckets, self.clock = max_buckets, clock
        self.buckets: dict[bytes, tuple[float, float]] = {}  # who → (tokens, when), least recent first

    def _who(self, scope: Scope) -> bytes:
        for name, value in scope.get("headers", []):
            if name == b"x-api-key":
                m = _KEY.match(value)
                if m:
                    return b"key:" + m.group(1)
                break
        client = scope.get("client")
        return b"ip:" + (client[0] if client else "unknown").encode()

    def take(self, who: bytes) -> float:
        """Take a token for `who`: 0 if there was one, else the seconds until there will be."""
        # No await in here: the event loop cannot interleave two requests' updates.
        now = self.clock()
        tokens, when = self.buckets.pop(who, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - when) * self.rate)
        wait = 0.0 if tokens >= 1.0 else (1.0 - tokens) / self.rate
        self.buckets[who] = (tokens - 1.0 if wait == 0.0 else tokens, now)
        while len(self.buckets) > self.max_buckets:
            del self.buckets[next(iter(self.buckets))]
        return wait

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["path"] in self.EXEMPT:
            return await self.app(scope, receive, send)
        who = self._who(scope)
        wait = self.take(who)
        if wait == 0.0:
            return await self.app(scope, receive, send)
        retry = max(1, math.ceil(wait))
        body = json.dumps(
            {
                "type": TYPE_BASE + "rate-limited",
                "title": "Too many requests",
                "status": 429,
                "detail": f"over the limit of {self.per_minute} requests a minute (bursts of "
                f"{self.burst}) for this {'API key' if who.startswith(b'key:') else 'client'}; "
                f"retry in {retry} s",
                "instance": scope["path"],
            }
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 429,
                "headers": [
                    (b"content-type", MEDIA_TYPE.encode()),
                    (b"content-length", str(len(body)).encode()),
                    (b"retry-after", str(retry).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})
