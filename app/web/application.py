"""The supervision app: `create_app(settings, supervisor)` builds it; `app.web.serve` runs it."""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.middleware.trustedhost import TrustedHostMiddleware

from app.supervision.frames import FrameHub
from app.supervision.ports import SupervisorPort
from app.supervision.store import Store
from app.supervision.supervisor import TRIAL_SCENES, Supervisor
from app.web.api import live, routes, viser_proxy
from app.web.api.deps import Reader
from app.web.api.schemas import ConfigView
from app.web.deadman import DeadMan, Heartbeats
from app.web.engine import EngineError
from app.web.guard import Guard
from app.web.settings import Settings
from app.web.streams import TOTAL, Streams
from app.web.users import Credentials
from core.autonomy import MODES

__all__ = ["STATIC_DIR", "create_app"]

STATIC_DIR = Path(__file__).resolve().parents[2] / "static"
API_DESCRIPTION = """Approve or veto each suction trajectory before the arm moves; abort at
any time.

**Credentials.** Every endpoint but `/api/health` and the dashboard's files needs a token,
as `Authorization: Bearer <token>`: the server's own (acting as `operator`) or a person's
own (`clearfield users add NAME`), under whose name their decisions are recorded. Reads
also take the dashboard's session cookie (`POST /api/session`).

**Errors** all have one shape, `ErrorBody`: `{"detail": "what went wrong"}`, and for a
422 also `errors`, the invalid fields.

**Streams.** `GET /api/video.mjpg` is MJPEG that does not end. `/api/live` (a WebSocket,
so not listed below) sends the state as JSON text messages, `{"type": "state", "state":
<StateView>}`, about ten a second and at once after each decision, and binary frame
packets, one more after each text message `ack` from the client (a slow client skips
frames). It takes the bearer header or the session cookie, and refuses a foreign Origin.
"""
log = logging.getLogger("clearfield.server")


def create_app(settings: Settings, supervisor: SupervisorPort | None = None,
               viser_port: int | None = None) -> FastAPI:
    """The FastAPI app around a supervision session.

    Args:
        settings: where it listens, the token, the database.
        supervisor: the session (default: a new one on `settings.db_path`); the app starts
            its loop thread at start-up and stops it at shutdown.
        viser_port: the 3D view's loopback port when viser runs in this process (None:
            the engine's, or no 3D view); the dashboard reaches it only at /viser/.
    """
    hub = supervisor.hub if supervisor is not None else FrameHub()
    if supervisor is None:
        supervisor = Supervisor(Store(settings.db_path), hub, settings.expiry_s,
                                settings.cooldown_s, spec=settings.spec,
                                allow_auto_approve=settings.allow_auto_approve)

    credentials = Credentials(settings.token, settings.db_path)
    heartbeats = Heartbeats(valid=credentials.valid)
    # Streams (live channels, MJPEG feeds, 3D views) hold at most half the connections the
    # server takes: whatever is open, an abort finds a connection (app.web.connections).
    from app.web.connections import connection_cap
    streams = Streams(total=min(TOTAL, max(2, connection_cap()[0] // 2)))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        credentials.start()
        supervisor.start()
        deadman = None
        if settings.deadman_s:
            deadman = DeadMan(supervisor, heartbeats, settings.deadman_s)
            deadman.start()
        app.state.deadman = deadman
        if settings.start_trial and settings.wait_for_dashboard:
            app.state.pending_trial = settings.trial  # the first surgeon's dashboard starts it
        elif settings.start_trial:
            supervisor.start_trial(settings.trial)
        yield
        if deadman is not None:
            deadman.stop()
        supervisor.stop()
        credentials.stop()

    app = FastAPI(title="ClearField supervision", lifespan=lifespan, docs_url=None,
                  generate_unique_id_function=lambda route: route.name,  # operationId
                  openapi_url=None,
                  description=API_DESCRIPTION)
    app.state.settings, app.state.supervisor, app.state.hub = settings, supervisor, hub
    app.state.viser_port, app.state.credentials = viser_port, credentials
    app.state.heartbeats, app.state.streams = heartbeats, streams
    app.state.pending_trial = None
    app.state.pending_lock = asyncio.Lock()
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=settings.hosts)
    app.add_middleware(Guard, credentials=credentials)  # outermost: before any body is read

    @app.exception_handler(RequestValidationError)
    async def unreadable(request: Request, error: RequestValidationError) -> JSONResponse:
        errors = _plain(error.errors())
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'][1:]) or 'body'}: {e['msg']}"
                             for e in errors)
        return JSONResponse(status_code=422, content={"detail": f"invalid request: {problems}",
                                                      "errors": errors})

    app.include_router(routes.router)
    app.include_router(live.router)
    app.include_router(viser_proxy.router)

    @app.get("/api/config", response_model=ConfigView, dependencies=[Reader], tags=["status"],
             responses=routes.answers(*routes.READ))
    def config() -> dict:
        """What the dashboard needs to know: the 3D view's address, the valid choices."""
        from sim.scenes import get_scene
        port = getattr(supervisor, "viser_port", None) or app.state.viser_port
        url = "/viser/" if port else None  # behind the token (app.web.api.viser_proxy)
        spec = settings.spec
        return {"viser_url": url,
                "scenes": {s: list(get_scene(s).injections) for s in TRIAL_SCENES},
                "modes": list(MODES), "source": spec.source, "arm": spec.arm,
                "simulated": spec.simulated}

    # The API's own description also needs the token (header or the dashboard's cookie).
    @app.get("/openapi.json", dependencies=[Reader], include_in_schema=False)
    def openapi() -> dict:
        return app.openapi()

    @app.get("/docs", dependencies=[Reader], include_in_schema=False)
    def docs() -> FileResponse:
        """Swagger UI from this server's own copy (swagger-ui-bundle), no CDN."""
        return FileResponse(STATIC_DIR / "docs.html", headers={"Cache-Control": "no-store"})

    import swagger_ui_bundle

    app.mount("/docs-assets", StaticFiles(directory=swagger_ui_bundle.swagger_ui_path),
              name="docs-assets")

    @app.get("/", include_in_schema=False)
    def dashboard() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    if STATIC_DIR.is_dir():
        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.exception_handler(EngineError)
    async def engine_gone(request: Request, error: EngineError) -> JSONResponse:
        return JSONResponse(status_code=503, content={
            "detail": f"{error}: start a new trial (POST /api/trials) to go on"})

    @app.exception_handler(StarletteHTTPException)  # the routing's own 404 and 405 too
    async def http_error(request: Request, error: StarletteHTTPException) -> JSONResponse:
        headers = error.headers
        if error.status_code == 405:  # Allow: every route's methods on this path, not one's
            headers = {**(headers or {}), "Allow": ", ".join(_allowed(app, request.url.path))}
        return JSONResponse(status_code=error.status_code, content={"detail": error.detail},
                            headers=headers)

    return app


def _allowed(app: FastAPI, path: str) -> list[str]:
    """The methods some route serves on `path` (each route asked as the router would)."""
    from starlette.routing import Match

    def serves(method: str) -> bool:
        scope = {"type": "http", "path": path, "method": method, "root_path": "",
                 "headers": [], "query_string": b""}
        return any(route.matches(scope)[0] is Match.FULL for route in app.router.routes)

    return [m for m in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE") if serves(m)]


def _plain(errors: list, most: int = 10, chars: int = 80) -> list:
    """Validation errors without the input they were about (never echoed back), at most
    `most` of them, each part cut to `chars` characters."""
    def cut(value) -> str | int:
        return value if isinstance(value, int) else str(value)[:chars]

    return [{"loc": [cut(p) for p in e["loc"]][:6], "msg": str(e["msg"])[:chars * 2],
             "type": str(e["type"])[:chars]} for e in errors[:most]]
