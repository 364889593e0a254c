"""Settings objects: one per service, from a YAML file and ``EYESURG_*`` environment variables.

Precedence: environment over file over defaults.  Nested fields use ``__`` in variable names
(``EYESURG_ZENOH__CONNECT='["tcp/10.0.0.2:7447"]'``).  Invalid settings raise ``SettingsError``
whose message names each bad field, and the service exits before touching any device.  Every
settings model forbids unknown keys and non-finite floats (``.nan``/``.inf`` in YAML, ``nan`` in
a variable), so a typo or a NaN never reaches a controller.
"""
from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from pydantic_settings import SettingsError as _PydanticSettingsError

from shared import topics as tp


class SettingsError(ValueError):
    """Settings that cannot be used; the message says which field and why."""


#: Every settings model: unknown keys and non-finite floats (.nan, .inf) are errors.
STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)


class ZenohSettings(BaseModel):
    model_config = STRICT
    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    listen: list[str] = Field(default_factory=list)
    shared_memory: bool | None = None
    multicast: bool = False
    config_file: str | None = None  # a deploy/ JSON5 file used as the base config

    @field_validator("connect", "listen")
    @classmethod
    def _endpoints(cls, v: list[str]) -> list[str]:
        for e in v:
            if "/" not in e or e.split("/", 1)[0] not in ("tcp", "udp", "tls", "quic", "unixsock-stream", "ws"):
                raise ValueError(f"endpoint {e!r} is not of the form proto/address (e.g. tcp/127.0.0.1:7447)")
        return v


class DeviceSettings(BaseModel):
    model_config = STRICT
    type: str = "sim"  # "sim" or a registered driver name
    options: dict[str, Any] = Field(default_factory=dict)


class ServiceSettings(BaseSettings):
    """Fields every service has."""

    model_config = SettingsConfigDict(env_prefix="EYESURG_", env_nested_delimiter="__", extra="forbid",
                                      allow_inf_nan=False)
    rig: str = tp.DEFAULT_RIG
    prefix: str = tp.DEFAULT_PREFIX
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    seed: int = 0
    eye: str = "eye1"
    log_level: str = "INFO"  # a logging level name: DEBUG, INFO, WARNING, ERROR, CRITICAL
    status_period_s: float = Field(1.0, gt=0, le=60)

    @field_validator("rig", "prefix")
    @classmethod
    def _chunk(cls, v: str) -> str:
        tp.check_chunk(v, "name")
        return v

    @field_validator("log_level")
    @classmethod
    def _level(cls, v: str) -> str:
        names = logging.getLevelNamesMapping()
        if v.upper() not in names:
            raise ValueError(f"{v!r} is not a logging level (one of {', '.join(sorted(names))})")
        return v.upper()


S = TypeVar("S", bound=ServiceSettings)


def _format(exc: ValidationError, source: str) -> str:
    lines = [f"invalid settings ({source}):"]
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(root)"
        lines.append(f"  {where}: {err['msg']}")
    return "\n".join(lines)


def load_settings(cls: type[S], path: str | Path | None = None, **overrides: Any) -> S:
    """Build ``cls`` from ``path`` (YAML) or ``$EYESURG_CONFIG``, environment and ``overrides``."""
    path = path or os.environ.get("EYESURG_CONFIG")
    data: dict[str, Any] = {}
    source = "defaults and environment"
    if path:
        p = Path(path)
        source = str(p)
        if not p.is_file():
            raise SettingsError(f"settings file {p} does not exist")
        try:
            text = p.read_bytes().decode("utf-8")
        except OSError as exc:
            raise SettingsError(f"settings file {p} cannot be read: {exc}") from None
        except UnicodeDecodeError as exc:
            raise SettingsError(f"settings file {p} is not UTF-8 text (byte {exc.start}): is it a settings file?") \
                from None
        try:
            loaded = yaml.safe_load(text) or {}
        except (yaml.YAMLError, RecursionError) as exc:
            raise SettingsError(f"settings file {p} is not valid YAML: {exc}") from None
        if not isinstance(loaded, dict):
            raise SettingsError(f"settings file {p} must hold a mapping at the top level")
        data.update(loaded)
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        # pydantic-settings gives init kwargs precedence over env (merging nested sections leaf by
        # leaf); we want env over file, so drop the file's leaves that the environment sets,
        # nested ones (EYESURG_ZENOH__CONNECT) included.
        for key in os.environ:
            if not key.upper().startswith("EYESURG_"):
                continue
            path = key[len("EYESURG_"):].lower().split("__")
            if path[0] in overrides:
                continue
            node: Any = data
            for part in path[:-1]:
                node = node.get(part) if isinstance(node, dict) else None
            if isinstance(node, dict):
                node.pop(path[-1], None)
        return cls(**data)
    except ValidationError as exc:
        raise SettingsError(_format(exc, source)) from None
    except _PydanticSettingsError as exc:  # an EYESURG_* variable that cannot be parsed (not JSON)
        raise SettingsError(_env_error(exc)) from None


def _env_error(exc: Exception) -> str:
    m = re.search(r'field "([^"]+)"', str(exc))
    field = m.group(1) if m else ""
    prefix = f"EYESURG_{field}".upper()
    names = sorted(k for k in os.environ if field and (k.upper() == prefix or k.upper().startswith(prefix + "__")))
    shown = ", ".join(f"{k}={os.environ[k]!r}" for k in names) or "an EYESURG_* variable"
    cause = f": {exc.__cause__}" if exc.__cause__ else ""
    return (f"invalid settings (environment): {shown} (field {field or '?'}) cannot be parsed{cause}; "
            "lists and mappings must be JSON, e.g. EYESURG_ZENOH__CONNECT='[\"tcp/10.0.0.2:7447\"]'")
