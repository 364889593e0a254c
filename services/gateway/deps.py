"""Typed FastAPI dependencies: the gateway core and settings the lifespan put on ``app.state``.

They take the ``HTTPConnection``, so HTTP routes and WebSocket endpoints use the same ones.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from .core import GatewayCore
from .settings import GatewaySettings


async def get_core(conn: HTTPConnection) -> GatewayCore:
    return conn.app.state.core


async def get_settings(conn: HTTPConnection) -> GatewaySettings:
    return conn.app.state.settings


Core = Annotated[GatewayCore, Depends(get_core)]
Settings = Annotated[GatewaySettings, Depends(get_settings)]
