"""Size limits of what the gateway takes from browsers: HTTP request bodies and WebSocket messages.

Every command the gateway accepts fits in a few hundred bytes (a goal, an action's note, an
e-stop reason), so ``MAX_BODY_BYTES`` is generous.  ``BodySizeLimit`` is a pure ASGI middleware
placed outside everything else: a request that declares a bigger ``Content-Length`` is answered
413 at once, and a body streamed without one is counted as it arrives and answered 413 as soon as
it passes the limit.  Nothing behind it (host pinning, authentication, JSON parsing, routes) ever
sees more than ``MAX_BODY_BYTES`` of a body, the unauthenticated e-stop included.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

MAX_BODY_BYTES = 64 * 1024
MAX_WS_MESSAGE_BYTES = 64 * 1024

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def _declared_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name.lower() == b"content-length":
            try:
                return int(value)
            except ValueError:
                return -1
    return None


async def _refuse(send: Send, status: int, message: str) -> None:
    body = json.dumps(
        {"ok": False, "accepted": False, "code": "too_large" if status == 413 else "bad_request", "message": message}
    ).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class BodySizeLimit:
    """Refuse HTTP request bodies over ``max_bytes`` with 413, before any part of the app reads them.

    The body (at most ``max_bytes``) is read here and handed to the app in one piece; after it,
    the app's ``receive`` is the server's again (so disconnects still reach it)."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _declared_length(scope)
        if declared is not None and declared < 0:
            await _refuse(send, 400, "invalid Content-Length")
            return
        if declared is not None and declared > self.max_bytes:
            await _refuse(send, 413, f"request body of {declared} bytes is over the limit of {self.max_bytes}")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return  # the client is gone: nothing to answer
            body = message.get("body", b"")
            size += len(body)
            if size > self.max_bytes:
                await _refuse(send, 413, f"request body is over the limit of {self.max_bytes} bytes")
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        pending: Message | None = {"type": "http.request", "body": b"".join(chunks), "more_body": False}

        async def replay() -> Message:
            nonlocal pending
            if pending is not None:
                message, pending = pending, None
                return message
            return await receive()

        await self.app(scope, replay, send)
