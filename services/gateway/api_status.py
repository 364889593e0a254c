"""Read-only HTTP API: the UI state, service status, trials, health.  No token needed."""
from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import Response

router = APIRouter()


def _core(request: Request) -> Any:
    return request.app.state.core


@router.get("/healthz")
def healthz() -> dict[str, bool]:
    return {"ok": True}


@router.get("/api/state")
def state(request: Request) -> Response:
    """Everything the operator view shows (the same object the state WebSocket pushes)."""
    return Response(_core(request).state_json(), media_type="application/json")


@router.get("/api/status")
def status(request: Request) -> dict[str, Any]:
    """Which services are alive, calibration, model versions, robot pose and RCM error."""
    s = _core(request).state()
    return {k: s[k] for k in ("t", "services", "calibration", "models", "robot", "task", "stop", "auth_required")}


@router.get("/api/trials")
def trials(request: Request) -> dict[str, Any]:
    s = _core(request).state()
    return {"current": s["task"], "trials": s["trials"]}
