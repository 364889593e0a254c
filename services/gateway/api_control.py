"""Commands: goals (checked here, then decided by the robot), workflow actions, e-stop.

Everything but the e-stop goes through ``require_operator`` (origin, and the operator token
where required).  Blocking bus queries run in the thread pool, never on the event loop.
"""
from __future__ import annotations

import math
from typing import Any, Literal

from fastapi import APIRouter, Depends
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, field_validator

from shared import messages as m

from .deps import Core
from .security import require_operator

router = APIRouter(prefix="/api")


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


@router.post("/goal", dependencies=[Depends(require_operator)])
async def goal(core: Core, body: GoalIn) -> JSONResponse:
    """Set the microscope goal or the subretinal B-scan goal; refusals say why and change nothing."""
    res = await run_in_threadpool(core.submit_goal, body.view, body.px, body.bscan_seq)
    return JSONResponse(res.body(), status_code=res.status)


@router.post("/command/{action}", dependencies=[Depends(require_operator)])
async def command(core: Core, action: str, body: CommandIn | None = None) -> JSONResponse:
    if action not in m.OPERATOR_ACTIONS:
        return JSONResponse({"ok": False, "message": f"unknown action {action!r}; one of {', '.join(m.OPERATOR_ACTIONS)}"},
                            status_code=404)
    await run_in_threadpool(core.operator, action, body.note if body else "")
    return JSONResponse({"ok": True, "action": action, "message": f"{action} sent"})


@router.post("/estop")
async def estop(core: Core, body: EStopIn | None = None) -> dict[str, Any]:
    """Engage the e-stop.  Never needs the token; releasing it (``reset``) does."""
    await run_in_threadpool(core.estop, body.reason if body else "operator")
    return {"ok": True, "message": "e-stop engaged"}
