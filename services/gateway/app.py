"""The gateway service: a FastAPI app (served by uvicorn) with the operator UI and latency monitor.

``create_app(settings, bus=None)`` builds the app; its lifespan opens the Zenoh session from the
settings unless a bus is injected (tests inject a ``LocalBus`` or a ``ZenohBus``).  Routers by
concern: ``api_status`` (read-only), ``api_control`` (goals, actions, e-stop), ``ws`` (live views
and state), ``metrics`` (Prometheus and JSON).  Outside them all, ``limits.BodySizeLimit`` answers
request bodies over 64 KiB with 413 before anything reads them.  The UI is static files served from ``static/``:
no build step and nothing fetched from the internet.  ``main(argv)`` runs uvicorn.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import secrets
import sys
from collections.abc import AsyncIterator
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from shared.bus import BaseBus, ZenohBus
from shared.settings import SettingsError, load_settings

from . import api_control, api_status, metrics, ws
from .core import GatewayCore
from .limits import MAX_WS_MESSAGE_BYTES, BodySizeLimit
from .security import LoopbackHostPin
from .settings import GatewaySettings

log = logging.getLogger(__name__)
STATIC = Path(__file__).resolve().parent / "static"
NO_CACHE = {"Cache-Control": "no-cache"}


def resolve_token(settings: GatewaySettings) -> tuple[str | None, bool]:
    """The operator token and whether it was generated here (to be printed)."""
    if settings.operator_token:
        return settings.operator_token, False
    if settings.auth_required:
        return secrets.token_urlsafe(18), True
    return None, False


def create_app(settings: GatewaySettings | None = None, bus: BaseBus | None = None) -> FastAPI:
    settings = settings or GatewaySettings()
    token, generated = resolve_token(settings)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        session = None
        the_bus = bus
        if the_bus is None:
            from shared.service import session_for

            session = session_for(settings)
            the_bus = ZenohBus(session, "gateway", rig=settings.rig, prefix=settings.prefix)
            the_bus.start_status(settings.status_period_s)
        core = GatewayCore(the_bus, settings)
        core.start()
        app.state.core = core
        app.state.bus = the_bus
        try:
            yield
        finally:
            core.close()
            if session is not None:
                the_bus.close()
                session.close()

    # No Swagger UI: it loads its assets from a CDN and the rig has no internet (/openapi.json stays).
    app = FastAPI(title="eyesurg gateway", version="1", lifespan=lifespan, docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.token = token
    app.state.token_generated = generated

    app.add_middleware(LoopbackHostPin, settings=settings)
    app.add_middleware(BodySizeLimit)  # added last: the outermost, before host pinning and every route

    @app.exception_handler(RequestValidationError)
    async def bad_request(_request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for e in exc.errors():
            where = ".".join(str(p) for p in e.get("loc", ()) if p != "body")
            parts.append(f"{where}: {e.get('msg')}" if where else str(e.get("msg")))
        return JSONResponse(
            {"accepted": False, "ok": False, "code": "bad_request", "message": "; ".join(parts)}, status_code=422
        )

    app.include_router(api_status.router)
    app.include_router(api_control.router)
    app.include_router(ws.router)
    app.include_router(metrics.router)

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers=NO_CACHE)

    @app.get("/monitor", include_in_schema=False)
    def monitor() -> FileResponse:
        return FileResponse(STATIC / "monitor.html", headers=NO_CACHE)

    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    return app


def main(argv: list[str] | None = None) -> int:
    import uvicorn

    ap = argparse.ArgumentParser(prog="eyesurg gateway", description="operator UI and latency monitor")
    ap.add_argument("--config", help="YAML settings file (default: $EYESURG_CONFIG, then built-in defaults)")
    ap.add_argument("--host", default=None, help="address to bind (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=None, help="HTTP port (default $EYESURG_HTTP_PORT or 8000)")
    args = ap.parse_args(argv)
    try:
        settings = load_settings(GatewaySettings, args.config, host=args.host, http_port=args.port)
    except SettingsError as exc:
        print(f"eyesurg-gateway: {exc}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s gateway %(levelname)s %(message)s")
    app = create_app(settings)
    shown = "127.0.0.1" if settings.host in ("0.0.0.0", "::") else settings.host
    url = f"http://{shown}:{settings.http_port}/"
    print(f"eyesurg-gateway: UI at {url}  monitor at {url}monitor", flush=True)
    if app.state.token_generated:
        print(
            f"eyesurg-gateway: bound to {settings.host}: commands need the operator token {app.state.token}\n"
            f"eyesurg-gateway: operator link {url}#token={app.state.token}",
            flush=True,
        )
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.http_port,
        log_level="warning",
        timeout_graceful_shutdown=3,
        lifespan="on",
        ws_max_size=MAX_WS_MESSAGE_BYTES,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
