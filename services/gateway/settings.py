"""Settings of the gateway (operator UI and latency monitor).

Binds to loopback by default.  Bound anywhere else, every command that can move the robot needs
the operator token (``operator_token``; generated and printed at start when not given) and
browsers must come from an allowed origin; the e-stop never needs the token.
``EYESURG_HTTP_PORT`` (set by the launcher) and ``EYESURG_OPERATOR_TOKEN`` work as usual.
"""

from __future__ import annotations

import ipaddress

from pydantic import Field, field_validator

from shared.settings import ServiceSettings


def is_loopback(host: str) -> bool:
    """True for addresses that only this machine can reach (127.0.0.0/8, ::1, "localhost")."""
    h = host.strip().strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


class GatewaySettings(ServiceSettings):
    host: str = "127.0.0.1"
    http_port: int = Field(8000, ge=0, le=65535)
    operator_token: str | None = None
    # Origins (scheme://host:port) allowed besides the gateway's own; "*" allows any.
    allowed_origins: list[str] = Field(default_factory=list)
    # Require the token even on loopback (it is always required off loopback).
    require_token: bool = False
    state_hz: float = Field(15.0, gt=0, le=60)
    preview_max_fps: float = Field(30.0, gt=0, le=120)
    goal_timeout_s: float = Field(2.0, gt=0, le=30)
    # B-scan goals are checked by the robot's rules and thresholds (shared.goals), so there is no setting here.
    latency_window_s: float = Field(10.0, gt=0, le=600)
    rate_window_s: float = Field(2.0, gt=0, le=60)
    status_max_age_s: float = Field(5.0, gt=0)
    max_trials: int = Field(200, ge=1, le=1000)  # trials kept for the UI (bounded: each carries its metrics)

    @field_validator("allowed_origins")
    @classmethod
    def _origins(cls, v: list[str]) -> list[str]:
        for o in v:
            if o != "*" and not (o.startswith("http://") or o.startswith("https://")):
                raise ValueError(f"origin {o!r} must look like http://host:port (or be '*')")
        return [o.rstrip("/") for o in v]

    @property
    def auth_required(self) -> bool:
        return self.require_token or not is_loopback(self.host)
