"""Settings objects: one per service, from a YAML file and ``EYESURG_*`` environment variables.

One path: every service's settings class derives from ``ServiceSettings``, a pydantic-settings class
whose sources (``settings_customise_sources``) are explicit keyword overrides, then the environment,
then the YAML file, then the defaults; pydantic-settings merges them leaf by leaf, so
``EYESURG_PLANNER__MIN_CONFIDENCE`` overrides one field of the file's ``planner`` section and leaves
the others.  ``load_settings`` is how a service reads them; ``explicit_settings`` builds them from
given values and the defaults alone (the lockstep runtime and campaigns).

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
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, InitSettingsSource, PydanticBaseSettingsSource, SettingsConfigDict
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

    model_config = SettingsConfigDict(
        env_prefix="EYESURG_", env_nested_delimiter="__", extra="forbid", allow_inf_nan=False
    )
    rig: str = tp.DEFAULT_RIG
    prefix: str = tp.DEFAULT_PREFIX
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    seed: int = 0
    eye: str = "eye1"
    log_level: str = "INFO"  # a logging level name: DEBUG, INFO, WARNING, ERROR, CRITICAL
    status_period_s: float = Field(1.0, gt=0, le=60)

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        explicit, file_data = _SOURCES.get()
        if explicit:
            return (init_settings,)
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        if file_data:
            sources.append(InitSettingsSource(settings_cls, init_kwargs=file_data))
        return tuple(sources)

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

#: What the next ``ServiceSettings`` built in this context reads: (explicit only, the YAML file's data).
_SOURCES: ContextVar[tuple[bool, dict[str, Any] | None]] = ContextVar("eyesurg_settings_sources", default=(False, None))


@contextmanager
def _sources(explicit: bool, file_data: dict[str, Any] | None) -> Iterator[None]:
    token = _SOURCES.set((explicit, file_data))
    try:
        yield
    finally:
        _SOURCES.reset(token)


def _format(exc: ValidationError, source: str) -> str:
    lines = [f"invalid settings ({source}):"]
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "(root)"
        lines.append(f"  {where}: {err['msg']}")
    return "\n".join(lines)


def read_yaml_settings(path: str | Path) -> dict[str, Any]:
    """The mapping in a YAML settings file; ``SettingsError`` saying what is wrong with the file."""
    p = Path(path)
    if not p.is_file():
        raise SettingsError(f"settings file {p} does not exist")
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as exc:
        raise SettingsError(f"settings file {p} cannot be read: {exc}") from None
    except UnicodeDecodeError as exc:
        raise SettingsError(f"settings file {p} is not UTF-8 text (byte {exc.start}): is it a settings file?") from None
    try:
        loaded = yaml.safe_load(text) or {}
    except (yaml.YAMLError, RecursionError) as exc:
        raise SettingsError(f"settings file {p} is not valid YAML: {exc}") from None
    if not isinstance(loaded, dict):
        raise SettingsError(f"settings file {p} must hold a mapping at the top level")
    return loaded


def load_settings(cls: type[S], path: str | Path | None = None, **overrides: Any) -> S:
    """Build ``cls`` from ``overrides``, the environment, ``path`` (YAML) or ``$EYESURG_CONFIG``, and defaults."""
    path = path or os.environ.get("EYESURG_CONFIG")
    file_data = read_yaml_settings(path) if path else None
    source = str(path) if path else "defaults and environment"
    try:
        with _sources(False, file_data):
            return cls(**{k: v for k, v in overrides.items() if v is not None})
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
    return (
        f"invalid settings (environment): {shown} (field {field or '?'}) cannot be parsed{cause}; "
        "lists and mappings must be JSON, e.g. EYESURG_ZENOH__CONNECT='[\"tcp/10.0.0.2:7447\"]'"
    )


def explicit_settings(cls: type[S], **data: Any) -> S:
    """``cls`` from ``data`` and the defaults alone: no settings file, no environment variable.

    For the lockstep runtime and campaigns, whose results must not change with the shell they run in.
    """
    try:
        with _sources(True, None):
            return cls(**data)
    except ValidationError as exc:
        raise SettingsError(_format(exc, "explicit settings")) from None
