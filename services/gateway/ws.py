"""WebSockets: the two live views (binary JPEG frames) and the JSON state channel.

``/ws/microscope`` and ``/ws/bscan``: each message is one JPEG, exactly as the camera/OCT service
encoded it.  Every client has its own latest-only slot and sender task, capped at
``preview_max_fps``; a slow client skips frames and nobody else notices.

``/ws/state``: the server pushes ``{"type": "state", ...}`` (see ``ui_state.ui_state``) at
``state_hz``.  The client may send ``{"type": "estop", "reason": ...}`` (no token: the e-stop is
always allowed) or ``{"type": "ping"}``; the server answers ``{"type": "ack"|"pong"|"error"}``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from .core import GatewayCore
from .deps import Core, Settings
from .previews import ClientSlot
from .security import host_allowed, ws_origin_allowed
from .settings import GatewaySettings

log = logging.getLogger(__name__)
router = APIRouter()


async def _admit(ws: WebSocket, settings: GatewaySettings) -> bool:
    if not host_allowed(settings, ws.headers.get("host")) or not ws_origin_allowed(settings, ws.headers):
        await ws.close(code=1008)  # policy violation; before accept this refuses the handshake
        return False
    await ws.accept()
    return True


async def _until_disconnect(ws: WebSocket) -> None:
    while True:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return


async def _race(*coros: Any) -> None:
    tasks = [asyncio.ensure_future(c) for c in coros]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            exc = t.exception()
            if exc is not None and not isinstance(exc, (WebSocketDisconnect, RuntimeError)):
                log.debug("websocket task ended: %r", exc)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(BaseException):
                await t


async def _preview(ws: WebSocket, view: str, core: GatewayCore, settings: GatewaySettings) -> None:
    if not await _admit(ws, settings):
        return
    loop = asyncio.get_running_loop()
    slot = ClientSlot(loop)
    channel = core.previews[view]
    min_dt = 1.0 / settings.preview_max_fps

    async def sender() -> None:
        while True:
            frame = await slot.next()
            t0 = loop.time()
            await ws.send_bytes(frame.jpeg)
            slot.sent += 1
            rest = min_dt - (loop.time() - t0)
            if rest > 0:
                await asyncio.sleep(rest)

    channel.attach(slot)
    try:
        await _race(sender(), _until_disconnect(ws))
    finally:
        channel.detach(slot)
        with contextlib.suppress(Exception):
            await ws.close()


@router.websocket("/ws/microscope")
async def ws_microscope(ws: WebSocket, core: Core, settings: Settings) -> None:
    await _preview(ws, "microscope", core, settings)


@router.websocket("/ws/bscan")
async def ws_bscan(ws: WebSocket, core: Core, settings: Settings) -> None:
    await _preview(ws, "bscan", core, settings)


@router.websocket("/ws/state")
async def ws_state(ws: WebSocket, core: Core, settings: Settings) -> None:
    if not await _admit(ws, settings):
        return
    period = 1.0 / settings.state_hz
    send_lock = asyncio.Lock()

    async def pusher() -> None:
        loop = asyncio.get_running_loop()
        while True:
            t0 = loop.time()
            text = core.state_json(max_age_s=period / 2)
            async with send_lock:
                await ws.send_text(text)
            await asyncio.sleep(max(0.0, period - (loop.time() - t0)))

    async def listener() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            raw = msg.get("text")
            if raw is None and msg.get("bytes") is not None:
                raw = msg["bytes"].decode("utf-8", "replace")
            try:
                req = json.loads(raw or "")
                kind = req.get("type") if isinstance(req, dict) else None
            except json.JSONDecodeError:
                kind = None
            if kind == "estop":
                reason = str(req.get("reason") or "operator (websocket)")[:200]
                core.commands.estop(reason)  # on the loop, as the HTTP e-stop: never behind the thread pool
                reply = {"type": "ack", "action": "estop"}
            elif kind == "ping":
                reply = {"type": "pong"}
            else:
                reply = {"type": "error", "message": "expected {\"type\": \"estop\"} or {\"type\": \"ping\"}"}
            async with send_lock:
                await ws.send_text(json.dumps(reply))

    try:
        await _race(pusher(), listener())
    finally:
        with contextlib.suppress(Exception):
            await ws.close()
