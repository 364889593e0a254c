"""Commands: goals (checked here, then decided by the robot), workflow actions, e-stop.

Everything but the e-stop is a route of the ``commands`` router, whose ``OperatorRoute`` runs
``require_operator`` (origin, and the operator token where required) before the body is read or
validated.  The e-stop needs neither; like every request its body is size-limited (``limits``).
Blocking bus queries run in the thread pool, never on the event loop.  The e-stop does not queue for
that pool (a flood of requests can fill it): its publication, a non-blocking put, runs on the loop.
"""

from __future__ import annotations

import math
from typing import Any, Literal

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, field_validator

from shared import messages as m

from .deps import Core
from .security import OperatorRoute

router = APIRouter(prefix="/api")
commands = APIRouter(route_class=OperatorRoute)


class GoalIn(BaseModel):
    view: Literal["microscope", "bscan"]
    px: list[float] = Field(min_length=2, max_length=2, description="[u, v] (microscope) or [column, row] (B-scan)")
    bscan_seq: int | None = None

    @field_validator("px")
    @classmethod
    def _finite(cls, v: list[float]) -> list[float]:
        if not all(math.isfinite(x) for x in v):
            raise ValueError("pixel coordinates must be finite")
        return v


class CommandIn(BaseModel):
    note: str = Field("", max_length=200)


class EStopIn(BaseModel):
    reason: str = Field("operator", max_length=200)


@commands.post("/goal")
async def goal(core: Core, body: GoalIn) -> JSONResponse:
    """Set the microscope goal or the subretinal B-scan goal; refusals say why and change nothing."""
    res = await run_in_threadpool(core.submit_goal, body.view, body.px, body.bscan_seq)
    return JSONResponse(res.body(), status_code=res.status)


@commands.post("/command/{action}")
async def command(core: Core, action: str, body: CommandIn | None = None) -> JSONResponse:
    """A workflow action, applied by the robot: 200 taken, 409 refused (``message`` says why), 503 no reply."""
    if action not in m.OPERATOR_ACTIONS:
        return JSONResponse(
            {"ok": False, "message": f"unknown action {action!r}; one of {', '.join(m.OPERATOR_ACTIONS)}"},
            status_code=404,
        )
    res = await run_in_threadpool(core.commands.operator, action, body.note if body else "")
    return JSONResponse(res.body(), status_code=res.status)


def estop_reason(raw: bytes) -> str:
    """The reason an e-stop request gives, if it gives a readable one; anything else still stops."""
    if not raw.strip():
        return "operator"
    try:
        return EStopIn.model_validate_json(raw).reason
    except ValueError:
        return "operator (request body not understood)"


@router.post(
    "/estop",
    openapi_extra={
        "requestBody": {"content": {"application/json": {"schema": EStopIn.model_json_schema()}}, "required": False}
    },
)
async def estop(core: Core, request: Request) -> dict[str, Any]:
    """Engage the e-stop, whatever the body says: a malformed or invalid one stops too (its reason then says
    so).  Never needs the token; releasing it (``reset``) does."""
    core.commands.estop(estop_reason(await request.body()))
    return {"ok": True, "message": "e-stop engaged"}


router.include_router(commands)
