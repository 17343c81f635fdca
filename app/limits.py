"""Request-size limit enforced while the body streams in (not after buffering it)."""

from __future__ import annotations

import json

from app.problems import MEDIA_TYPE, TYPE_BASE


class _TooLarge(Exception):
    pass


class BodySizeLimit:
    """ASGI middleware: uploads (POST /v1/datasets) may be `upload_bytes`, other bodies `other_bytes`.
    A declared Content-Length over the limit is refused before reading; a streamed body is cut off
    as soon as it passes the limit."""

    def __init__(self, app, upload_bytes: int, other_bytes: int, upload_path: str = "/v1/datasets"):
        self.app, self.upload_bytes, self.other_bytes, self.upload_path = app, upload_bytes, other_bytes, upload_path

    async def __call__(self, scope, receive, send):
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

        async def limited_receive():
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    exceeded = True
                    raise _TooLarge()
            return message

        async def guarded_send(message):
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
    async def _refuse(send, limit: int):
        body = json.dumps({"type": TYPE_BASE + "content-too-large", "title": "Content too large", "status": 413,
                           "detail": f"the request body is over the limit of {limit} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", MEDIA_TYPE.encode()), (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})
