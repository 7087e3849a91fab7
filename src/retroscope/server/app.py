"""The FastAPI app: the request guard and the token, the error handlers, the routers of the services
(`server/control.py`, `settings.py`, `jobroutes.py`, `captures.py`, `reports.py`, `stream.py`, `sim.py`,
`events.py`, `pacs.py`, `tiles.py`), `/status` and the static touch UI at `/`.

Routes validate and call a service; none holds a workflow. Errors are `{"detail": message, "field": …}` with a
4xx status naming the field; never a stack trace.
"""

from __future__ import annotations

import asyncio
import logging
import sqlite3
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from retroscope.devices.protocols import DeviceError
from retroscope.jobs import JobNotFound, JobParamsError, UnknownJobKind
from retroscope.server.captures import capture_router
from retroscope.server.clients import set_secret_cookie
from retroscope.server.control import control_router
from retroscope.server.errors import ServerError
from retroscope.server.events import events_router
from retroscope.server.guard import RequestGuard, token_ok
from retroscope.server.jobroutes import job_router
from retroscope.server.reports import report_router
from retroscope.server.runtime import ServerRuntime
from retroscope.server.settings import settings_router
from retroscope.server.sim import sim_router
from retroscope.server.stream import stream_router
from retroscope.server.tiles import dzi_router

log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).parent / "web"
PUBLIC_PATHS = ("/", "/index.html", "/api/v1/status", "/favicon.ico")


def _err(status: int, message: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"detail": message, "field": field}, status_code=status)


def create_app(rt: ServerRuntime, *, close_runtime_on_shutdown: bool = False) -> FastAPI:
    from contextlib import asynccontextmanager

    @asynccontextmanager
    async def lifespan(app):
        yield
        if close_runtime_on_shutdown:
            await asyncio.get_running_loop().run_in_executor(None, rt.close)

    app = FastAPI(title="RetroScope instrument server", version="1", lifespan=lifespan,
                  description="REST API, live stream and events of a RetroScope microscope.")
    app.state.runtime = rt
    app.state.clients = rt.clients  # who is asking (`retroscope.server.clients.client_id`)
    app.add_middleware(RequestGuard, bound_host=rt.host, allow=getattr(rt, "allowed_hosts", ()))  # issue 16

    # --- errors -------------------------------------------------------------------------------------------
    @app.exception_handler(ServerError)
    async def _server_error(request, exc: ServerError):
        return _err(exc.status if 400 <= exc.status < 600 else 400, exc.message, exc.field)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request, exc: RequestValidationError):
        errs = exc.errors()
        parts, first = [], None
        for e in errs:
            loc = [str(p) for p in e.get("loc", ()) if p not in ("body",)]
            field = ".".join(loc) or "body"
            first = first or field
            msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
            parts.append(f"{field}: {msg}")
        return JSONResponse({"detail": "; ".join(parts) or "invalid request", "field": first,
                             "errors": [{"field": ".".join(str(p) for p in e.get("loc", ()) if p != "body"),
                                         "message": str(e.get("msg"))} for e in errs]}, status_code=422)

    @app.exception_handler(JobParamsError)
    async def _params_error(request, exc: JobParamsError):
        first = exc.errors[0]["field"] if exc.errors else None
        return JSONResponse({"detail": str(exc), "field": f"params.{first}" if first else "params",
                             "errors": exc.errors}, status_code=422)

    @app.exception_handler(UnknownJobKind)
    async def _kind_error(request, exc: UnknownJobKind):
        return _err(422, f"kind: {exc}", "kind")

    @app.exception_handler(OSError)
    async def _os_error(request, exc: OSError):  # a full disk under a catalog write: said, never a 500
        from retroscope.atomic import disk_full_message, is_disk_full

        if is_disk_full(exc):
            msg = str(exc) if str(exc).startswith("disk full:") else \
                disk_full_message(rt.library_root / "catalog.sqlite", "the change was not stored")
            return _err(507, msg)
        return _err(500, f"{type(exc).__name__}: {exc}")

    @app.exception_handler(sqlite3.OperationalError)
    async def _catalog_error(request, exc: sqlite3.OperationalError):
        from retroscope.atomic import disk_full_message

        if "full" in str(exc):  # "database or disk is full"
            return _err(507, disk_full_message(rt.library_root / "catalog.sqlite", "the change was not stored"))
        return _err(503, f"the capture catalog failed: {exc}")

    @app.exception_handler(DeviceError)
    async def _device_error(request, exc: DeviceError):  # a device that failed mid-request: never a 500
        return _err(503, f"{type(exc).__name__}: {exc}")

    @app.exception_handler(JobNotFound)
    async def _job_missing(request, exc: JobNotFound):
        return _err(404, str(exc), "id")

    # --- token (only when bound beyond loopback) ----------------------------------------------------------
    @app.middleware("http")
    async def _auth(request: Request, call_next):
        if rt.token is not None and not _public(request.url.path) and not token_ok(request, rt.token):
            return _err(401, "a token is required: send 'Authorization: Bearer <token>' (printed at the "
                             "server's first start, stored in its config dir)")
        return await call_next(request)

    # --- the routes, one router per service -------------------------------------------------------------
    status = APIRouter(prefix="/api/v1")
    status.get("/status")(rt.status)
    for router in (status, control_router(rt.control), stream_router(rt.stream), settings_router(rt.settings),
                   report_router(rt.reports), job_router(rt.jobs), capture_router(rt.gallery), sim_router(rt.sim),
                   events_router(rt.hub, rt.status, rt.clients, rt.control,
                                 lambda ws: rt.token is None or token_ok(ws, rt.token))):
        app.include_router(router)
    from retroscope.server.pacs import pacs_router  # telepathology: PACS settings, publish, PACS slides
    app.include_router(pacs_router(rt))
    app.include_router(dzi_router(rt.gallery))  # the slide viewer's Deep Zoom tiles (server/tiles.py)

    # --- the page -----------------------------------------------------------------------------------------
    @app.get("/", include_in_schema=False)
    def index(request: Request):
        page = FileResponse(WEB_DIR / "index.html", headers={"Cache-Control": "no-store"})
        if rt.clients.caller(request, strict=False).anonymous:  # first contact: the page's secret
            set_secret_cookie(page, rt.clients.issue())
        return page

    app.mount("/static", StaticFiles(directory=WEB_DIR), name="static")
    return app


def _public(path: str) -> bool:
    return path in PUBLIC_PATHS or path.startswith("/static/")
