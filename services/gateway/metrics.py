"""The latency monitor's outputs: ``/metrics`` (Prometheus text), ``/api/metrics`` (JSON)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from .deps import Core

router = APIRouter()

PROMETHEUS_CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(core: Core) -> PlainTextResponse:
    return PlainTextResponse(core.prometheus(), media_type=PROMETHEUS_CONTENT_TYPE)


@router.get("/api/metrics")
def metrics_json(core: Core) -> dict[str, Any]:
    """Rates per topic (publisher, each subscriber, gateway), stage latency percentiles, drops,
    end-to-end latencies and the B-scan rate along the chain with its bottleneck."""
    return core.metrics()
