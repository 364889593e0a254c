"""Who may command: the operator token, origin checks, and loopback host pinning.

* Bound to loopback (the default), requests must name a loopback host (this defeats DNS
  rebinding, where a foreign page resolves its own name to 127.0.0.1).
* Bound elsewhere (or with ``require_token``), commands that can move the robot need the operator
  token in ``X-Operator-Token`` or ``Authorization: Bearer``; viewers without it still see.
* A browser's ``Origin`` must be the gateway's own (or listed in ``allowed_origins``), for
  commands and for every WebSocket; off loopback a WebSocket without an Origin is refused.
* The e-stop needs neither token nor origin: stopping is always allowed.

Commands are routes of class ``OperatorRoute``: it checks origin and token before the request
body is read or validated, so a caller without the token learns nothing from the body checks
(401, never 422) and costs no parsing.  Body sizes are limited before that (``limits``).
"""

from __future__ import annotations

import hmac
from collections.abc import Callable, Coroutine, Mapping
from typing import Any, cast
from urllib.parse import urlsplit

from fastapi import HTTPException, Request, Response
from fastapi.responses import PlainTextResponse
from fastapi.routing import APIRoute

from .settings import GatewaySettings, is_loopback


def host_name(host_header: str) -> str:
    """The host part of a Host header (``[::1]:8000`` -> ``::1``)."""
    h = host_header.strip()
    if h.startswith("["):
        return h[1 : h.find("]")] if "]" in h else h[1:]
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def host_allowed(settings: GatewaySettings, host_header: str | None) -> bool:
    if not is_loopback(settings.host):
        return True
    return bool(host_header) and is_loopback(host_name(host_header or ""))


class LoopbackHostPin:
    """ASGI middleware: bound to loopback, an HTTP request whose ``Host`` is not a loopback name gets 403
    (DNS rebinding).  Plain ASGI, so every request costs one header lookup and no extra event-loop turns."""

    def __init__(self, app: Any, settings: GatewaySettings) -> None:
        self.app = app
        self.settings = settings

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            host = next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == b"host"), None)
            if not host_allowed(self.settings, host):
                refusal = PlainTextResponse("this gateway only answers to a loopback host name", status_code=403)
                await refusal(scope, receive, send)
                return
        await self.app(scope, receive, send)


def origin_allowed(settings: GatewaySettings, origin: str | None, host_header: str | None) -> bool:
    """Same origin as the page (Origin's host:port equals the Host header) or explicitly allowed."""
    if origin is None:
        return True
    o = origin.rstrip("/")
    if "*" in settings.allowed_origins or o in settings.allowed_origins:
        return True
    parts = urlsplit(o)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return False
    return bool(host_header) and parts.netloc.lower() == cast(str, host_header).strip().lower()


def ws_origin_allowed(settings: GatewaySettings, headers: Mapping[str, str]) -> bool:
    origin = headers.get("origin")
    if origin is None:
        return is_loopback(settings.host)  # non-browser clients only on loopback
    return origin_allowed(settings, origin, headers.get("host"))


def presented_token(headers: Mapping[str, str]) -> str | None:
    tok = headers.get("x-operator-token")
    if tok:
        return tok.strip()
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return None


def token_ok(expected: str | None, presented: str | None) -> bool:
    if expected is None:
        return False
    return presented is not None and hmac.compare_digest(presented.encode(), expected.encode())


def require_operator(request: Request) -> None:
    """FastAPI dependency for commands: origin check, then the token where required."""
    settings: GatewaySettings = request.app.state.settings
    if not origin_allowed(settings, request.headers.get("origin"), request.headers.get("host")):
        raise HTTPException(403, "commands from this origin are not allowed")
    if not settings.auth_required:
        return
    if not token_ok(request.app.state.token, presented_token(request.headers)):
        raise HTTPException(401, "operator token required: viewers can watch but not command")


class OperatorRoute(APIRoute):
    """A command route: ``require_operator`` runs first, before FastAPI reads and validates the body."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def guarded(request: Request) -> Response:
            require_operator(request)
            return await handler(request)

        return guarded
