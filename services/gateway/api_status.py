"""Read-only HTTP API: the UI state, service status, trials, health.  No token needed."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response

from .deps import Core

router = APIRouter()


@router.get("/healthz")
def healthz() -> dict[str, bool]:
    return {"ok": True}


@router.get("/api/state")
def state(core: Core) -> Response:
    """Everything the operator view shows (the same object the state WebSocket pushes)."""
    return Response(core.state_json(), media_type="application/json")


@router.get("/api/status")
def status(core: Core) -> dict[str, Any]:
    """Which services are alive, calibration, model versions, robot pose and RCM error."""
    s = core.state()
    return {k: s[k] for k in ("t", "services", "calibration", "models", "robot", "task", "stop", "auth_required")}


@router.get("/api/trials")
def trials(core: Core) -> dict[str, Any]:
    s = core.state()
    return {"current": s["task"], "trials": s["trials"]}
