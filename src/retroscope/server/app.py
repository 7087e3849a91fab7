"""The FastAPI app: the request guard and the token, the error handlers, the routers of the services
(`server/control.py`, `settings.py`, `jobroutes.py`, `captures.py`, `reports.py`, `stream.py`, `sim.py`,
`events.py`, `pacs.py`, `tiles.py`), `/status` and the static touch UI at `/`.

Routes validate and call a service; none holds a workflow. Errors (`server/errors.py`) are
`{"detail": message, "field": …}` with a 4xx status naming the field; never a stack trace.
"""

from __future__ import annotations

import asyncio
import logging
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from retroscope.server.captures import capture_router
from retroscope.server.clients import set_secret_cookie
from retroscope.server.control import control_router
from retroscope.server.errors import add_error_handlers, error_reply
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

    add_error_handlers(app, rt.library_root / "catalog.sqlite")

    # --- token (only when bound beyond loopback) ----------------------------------------------------------
    @app.middleware("http")
    async def _auth(request: Request, call_next):
        if rt.token is not None and not _public(request.url.path) and not token_ok(request, rt.token):
            return error_reply(401, "a token is required: send 'Authorization: Bearer <token>' (printed at the "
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
