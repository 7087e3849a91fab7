"""The FastAPI app: `/api/v1` routes, the MJPEG stream, `WS /api/v1/events` and the static touch UI at `/`.

Routes validate and call `ServerRuntime`; none holds a workflow. Errors are `{"detail": message, "field": …}`
with a 4xx status naming the field; never a stack trace.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import sqlite3
import time
from pathlib import Path
from typing import Any, Literal, Optional

from fastapi import APIRouter, Depends, FastAPI, Query, Request, WebSocket, WebSocketDisconnect
from fastapi import Path as Path_
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, field_validator

from retroscope.devices.protocols import DeviceError
from retroscope.jobs import JobNotFound, JobParamsError, UnknownJobKind, job_classes
from retroscope.server.clients import Caller, ClientKeys, client_id, current_caller, set_secret_cookie
from retroscope.server.guard import RequestGuard
from retroscope.server.jobroutes import _add_job_route, _job_title
from retroscope.server.runtime import ServerError, ServerRuntime
from retroscope.server.tiles import dzi_router

log = logging.getLogger(__name__)

MAX_TAG_FILTERS = 50
LIST_PARAMS_BYTES = 16_384  # GET /jobs leaves out params larger than this (GET /jobs/{id} has them)

WEB_DIR = Path(__file__).parent / "web"
BOUNDARY = "retroscopeframe"
MAX_SPEED_UM_S = 20000.0
PUBLIC_PATHS = ("/", "/index.html", "/api/v1/status", "/favicon.ico")


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


def _finite(v):
    if v is not None and not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


class MoveBody(_Body):
    x_um: Optional[float] = Field(None, ge=-1e6, le=1e6)
    y_um: Optional[float] = Field(None, ge=-1e6, le=1e6)
    z_um: Optional[float] = Field(None, ge=-1e6, le=1e6)
    relative: bool = True
    compensation: Optional[Literal["raw", "sign", "overshoot", "slack_state"]] = None
    closed_loop: Optional[bool] = None

    _f = field_validator("x_um", "y_um", "z_um")(lambda cls, v: _finite(v))


class MoveImageBody(_Body):
    dx_px: float = Field(..., ge=-1e5, le=1e5)
    dy_px: float = Field(..., ge=-1e5, le=1e5)

    _f = field_validator("dx_px", "dy_px")(lambda cls, v: _finite(v))


class JogBody(_Body):
    vx_um_s: float = Field(0.0, ge=-MAX_SPEED_UM_S, le=MAX_SPEED_UM_S)
    vy_um_s: float = Field(0.0, ge=-MAX_SPEED_UM_S, le=MAX_SPEED_UM_S)
    vz_um_s: float = Field(0.0, ge=-MAX_SPEED_UM_S, le=MAX_SPEED_UM_S)

    _f = field_validator("vx_um_s", "vy_um_s", "vz_um_s")(lambda cls, v: _finite(v))


class JobBody(_Body):
    kind: str = Field(..., min_length=1, max_length=100)
    params: dict[str, Any] = Field(default_factory=dict)


class ActiveObjectiveBody(_Body):
    name: str = Field(..., min_length=1, max_length=100)


class CameraSettingsBody(_Body):
    exposure_ms: Optional[float] = None
    gain: Optional[float] = None
    white_balance: Optional[tuple[float, float, float]] = None
    mode: Optional[str] = Field(None, min_length=1, max_length=50)

    _f = field_validator("exposure_ms", "gain")(lambda cls, v: _finite(v))


class LimitsBody(_Body):
    x_um: Optional[tuple[float, float]] = Field(None, description="[low, high] µm")
    y_um: Optional[tuple[float, float]] = Field(None, description="[low, high] µm")
    z_min_um: Optional[float] = Field(None, ge=-1e6, le=1e6, description="collision side: the lowest z (µm)")

    _f = field_validator("z_min_um")(lambda cls, v: _finite(v))

    @field_validator("x_um", "y_um")
    @classmethod
    def _finite_pair(cls, v):
        if v is not None and not all(math.isfinite(c) and abs(c) <= 1e6 for c in v):
            raise ValueError("must be two finite numbers within ±1e6 µm")
        return v


class MotionSettingsBody(_Body):
    compensation: Optional[Literal["raw", "sign", "overshoot", "slack_state"]] = None
    closed_loop: Optional[bool] = None
    tolerance_um: Optional[float] = Field(None, gt=0, le=1000)
    limits: Optional[LimitsBody] = None
    step_delay_us: Optional[int] = Field(None, ge=500, le=100_000, description="µs per motor step (speed)")
    release_after_s: Optional[float] = Field(None, ge=0, le=86_400,
                                             description="idle time before the motor coils are released (0: never)")

    _f = field_validator("tolerance_um", "release_after_s")(lambda cls, v: _finite(v))


class SlideBody(_Body):
    kind: Literal["tissue", "micrometer"] = Field(description="the H&E tissue section or the stage micrometer")


class HandMoveBody(_Body):
    dx_um: float = Field(0.0, ge=-30000, le=30000)
    dy_um: float = Field(0.0, ge=-30000, le=30000)
    dz_um: float = Field(0.0, ge=-2000, le=2000)

    _f = field_validator("dx_um", "dy_um", "dz_um")(lambda cls, v: _finite(v))


class LeaseBody(_Body):
    name: Optional[str] = Field(None, min_length=1, max_length=100)
    take_over: bool = False


class SlidePatch(_Body):
    """Slide metadata for a teaching or pathology collection; a field given as null is cleared."""

    slide_id: Optional[str] = Field(None, max_length=200, description="label on the slide: case, block, level")
    specimen: Optional[str] = Field(None, max_length=200, description="tissue, organ or organism")
    stain: Optional[str] = Field(None, max_length=200, description="e.g. H&E, PAS, Gram")
    operator: Optional[str] = Field(None, max_length=200, description="who took it")
    notes: Optional[str] = Field(None, max_length=10_000, description="free text: findings, teaching points")


class CapturePatchBody(_Body):
    tags: Optional[list[str]] = Field(None, max_length=100)
    slide: Optional[SlidePatch] = None  # only the fields given change
    name: Optional[str] = Field(None, min_length=1, max_length=500)


def _err(status: int, message: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"detail": message, "field": field}, status_code=status)


def _status_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: status."""

    @api.get("/status")
    def status():
        return rt.status()




def _stage_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: stage."""

    @api.post("/stage/move")
    def stage_move(body: MoveBody, client: str = Depends(client_id)):
        if body.x_um is None and body.y_um is None and body.z_um is None:
            raise ServerError(422, "x_um, y_um, z_um: give at least one", "x_um")
        return rt.move(client, body.x_um, body.y_um, body.z_um, body.relative, body.compensation, body.closed_loop)

    @api.post("/stage/move_image")
    def stage_move_image(body: MoveImageBody, client: str = Depends(client_id)):
        return rt.move_image(client, body.dx_px, body.dy_px)

    @api.post("/stage/jog")
    def stage_jog(body: JogBody, client: str = Depends(client_id)):
        return rt.jog(client, body.vx_um_s, body.vy_um_s, body.vz_um_s)

    @api.post("/stage/confirm_position")
    def stage_confirm_position(client: str = Depends(client_id)):
        """The operator vouches for the position (after a hand move was put back): absolute moves work again."""
        return rt.confirm_position(client)

    @api.post("/stage/stop")
    async def stage_stop(request: Request):
        # async: runs on the event loop at once, never behind the thread pool that blocking routes use; any
        # client may stop (a bad secret too), logged with who it is
        out = rt.emergency_stop(by=rt.clients.caller(request, strict=False).who())
        return out if out["acknowledged"] else JSONResponse(out, status_code=503)  # never a success not had




def _camera_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: camera."""

    @api.get("/camera/stream.mjpg")
    async def camera_stream(request: Request, fps: Optional[float] = Query(None, gt=0, le=60)):
        async def parts():
            rt.stream.add_viewer()
            last, t_last = -1, 0.0
            try:
                while True:
                    f = await rt.stream.next_frame(last)
                    last = f.index
                    head = (f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(f.jpeg)}\r\n"
                            f"X-Timestamp: {f.wall_s:.6f}\r\nX-Camera-Timestamp: {f.camera_s:.6f}\r\n"
                            f"X-Frame-Index: {f.index}\r\n\r\n").encode()
                    yield head + f.jpeg + b"\r\n"
                    if fps:
                        dt = 1.0 / fps - (time.monotonic() - t_last)
                        if dt > 0:
                            await asyncio.sleep(dt)
                        t_last = time.monotonic()
            finally:
                rt.stream.remove_viewer()

        return StreamingResponse(parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                                 headers={"Cache-Control": "no-store"})

    @api.get("/camera/snapshot.jpg")
    async def camera_snapshot():
        loop = asyncio.get_running_loop()
        try:
            f = await loop.run_in_executor(None, lambda: rt.stream.latest(-1, 10.0))
        except TimeoutError as exc:
            raise ServerError(503, str(exc)) from None
        return Response(f.jpeg, media_type="image/jpeg",
                        headers={"X-Timestamp": f"{f.wall_s:.6f}", "X-Frame-Index": str(f.index),
                                 "Cache-Control": "no-store"})

    @api.get("/camera/focus")
    def camera_focus():
        return rt.live_focus()

    @api.get("/camera/settings")
    def camera_settings():
        return rt.camera_settings()

    @api.put("/camera/settings")
    def camera_settings_put(body: CameraSettingsBody, client: str = Depends(client_id)):
        return rt.set_camera_settings(client, body.model_dump(exclude_none=True))




def _settings_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: motion settings, storage, network, calibration reports."""

    @api.get("/motion/settings")
    def motion_settings():
        return rt.motion_settings()

    @api.put("/motion/settings")
    def motion_settings_put(body: MotionSettingsBody, client: str = Depends(client_id)):
        changes = body.model_dump(exclude_unset=True, exclude_none=True)
        if body.limits is not None:
            changes["limits"] = body.limits.model_dump(exclude_unset=True)  # z_min_um: null removes the bound
        if not changes:
            raise ServerError(422, "body: give at least one of compensation, closed_loop, tolerance_um, limits, "
                                   "step_delay_us, release_after_s", "body")
        return rt.set_motion_settings(client, changes)

    @api.get("/storage")
    def storage():
        return rt.storage_info()

    @api.get("/server")
    def server_info(request: Request):
        return rt.server_info(request.client.host if request.client else None)

    @api.get("/calibration/reports")
    def calibration_reports(kind: Optional[str] = Query(None, max_length=100),
                            objective: Optional[str] = Query(None, max_length=100),
                            limit: int = Query(50, ge=1, le=500)):
        return rt.reports.calibration_reports(kind, objective, limit)

    @api.get("/calibration/reports/{name}")
    def calibration_report(name: str):
        return rt.reports.calibration_report(name)

    @api.get("/calibration/reports/{name}/{plot}.png")
    def calibration_plot(name: str, plot: str):
        return FileResponse(rt.reports.calibration_plot(name, plot), media_type="image/png")




def _objective_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: objectives."""

    @api.get("/objectives")
    def objectives():
        return rt.objectives()

    @api.put("/objectives/{name}")
    def objective_put(name: str, body: dict[str, Any], client: str = Depends(client_id)):
        return rt.update_objective(client, name, body)

    @api.post("/objectives/active")
    def objective_active(body: ActiveObjectiveBody, client: str = Depends(client_id)):
        return rt.set_active_objective(client, body.name)




def _job_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: jobs."""

    @api.post("/jobs", status_code=201)
    def jobs_post(body: JobBody, client: str = Depends(client_id)):
        job_id = rt.submit_job(client, body.kind, body.params)
        info = rt.runner.info(job_id)
        return {"id": job_id, "state": info.state.value, "kind": info.kind}

    @api.get("/job_kinds")
    def job_kinds_get():
        """Every job kind with its parameters' JSON schema (the defaults live there only): what the UI's forms
        are built from; `route` starts one."""
        return {"items": [{"kind": cls.kind, "route": f"/api/v1/jobs/{cls.kind}", "title": _job_title(cls),
                           "params_schema": cls.Params.model_json_schema()} for cls in job_classes()]}

    for cls in job_classes():  # one route per kind, its body the job's own Params (as labthings-fastapi's actions)
        _add_job_route(api, rt, cls, client_id)

    @api.get("/jobs")
    def jobs_list():
        return {"items": [rt.job_json(i) for i in rt.runner.list(max_params_bytes=LIST_PARAMS_BYTES)]}

    @api.get("/jobs/{job_id}")
    def jobs_get(job_id: str):
        return rt.job_json(rt.runner.info(job_id))

    @api.post("/jobs/{job_id}/finish")
    def jobs_finish(job_id: str, client: str = Depends(client_id)):
        """End a finishable job early and keep its result (a recording); others: 409 (cancel them)."""
        return rt.finish_job(client, job_id)

    @api.delete("/jobs/{job_id}")
    def jobs_delete(job_id: str, client: str = Depends(client_id)):
        rt.check_control(client)
        return rt.job_json(rt.runner.cancel(job_id))




def _capture_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: captures."""

    @api.get("/captures")
    def captures(type: Optional[str] = None, tag: list[str] = Query([]), slide_id: Optional[str] = None,
                 specimen: Optional[str] = Query(None, max_length=200), stain: Optional[str] = Query(None, max_length=200),
                 objective: Optional[str] = None, text: Optional[str] = Query(None, max_length=200),
                 sort: str = "-created", page: int = Query(1, ge=1, le=100000),
                 page_size: int = Query(50, ge=1, le=500)):
        if len(tag) > MAX_TAG_FILTERS:  # ≥ 999 made SQLite fail (a 500)
            raise ServerError(422, f"tag: at most {MAX_TAG_FILTERS} tag filters (got {len(tag)})", "tag")
        return rt.gallery.captures(type=type, tags=tag, slide_id=slide_id, specimen=specimen, stain=stain,
                           objective=objective, text=text, sort=sort,
                           page=page, page_size=page_size)

    @api.get("/captures/{capture_id}")
    def capture(capture_id: str):
        return rt.gallery.capture(capture_id)

    @api.get("/captures/{capture_id}/file")
    def capture_file(capture_id: str):
        path = rt.gallery.capture_file(capture_id)
        return FileResponse(path, filename=path.name)

    @api.get("/captures/{capture_id}/preview.jpg")
    def capture_preview(capture_id: str, size: int = Query(480, ge=16, le=4096)):
        return Response(rt.gallery.preview_jpeg(capture_id, size), media_type="image/jpeg")

    @api.get("/captures/{capture_id}/tiles")
    def capture_tiles(capture_id: str):
        return rt.gallery.capture_tiles(capture_id)

    @api.get("/captures/{capture_id}/tiles/{level}/{col}_{row}.jpg")
    def capture_tile(capture_id: str, level: int = Path_(..., ge=0, le=64), col: int = Path_(..., ge=0, le=10**6),
                     row: int = Path_(..., ge=0, le=10**6)):
        return Response(rt.gallery.capture_tile_jpeg(capture_id, level, col, row), media_type="image/jpeg",
                        headers={"Cache-Control": "max-age=3600"})

    @api.patch("/captures/{capture_id}")
    def capture_patch(capture_id: str, body: CapturePatchBody, client: str = Depends(client_id)):
        if body.tags is None and body.slide is None and body.name is None:
            raise ServerError(422, "tags, slide, name: give at least one", "tags")
        return rt.gallery.update_capture(client, capture_id, tags=body.tags, name=body.name,
                                 slide=None if body.slide is None else body.slide.model_dump(exclude_unset=True))

    @api.delete("/captures/{capture_id}", status_code=204)
    def capture_delete(capture_id: str, client: str = Depends(client_id)):
        rt.gallery.delete_capture(client, capture_id)
        return Response(status_code=204)




def _lease_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: the client handshake and the lease (`retroscope.server.clients`, `retroscope.server.lease`)."""

    def _secret_for(caller: Caller, response: Response) -> tuple[str, str | None]:
        """The caller's public id; an anonymous caller is issued a secret first (returned, and set as cookie)."""
        if not caller.anonymous:
            return caller.id, None
        secret = rt.clients.issue()
        set_secret_cookie(response, secret)
        return ClientKeys.public_id(secret), secret

    @api.post("/client")
    def client_post(response: Response, caller: Caller = Depends(current_caller)):
        """First contact: a client without a secret is issued one (HttpOnly cookie, and `secret` here for API
        clients, to send back as `X-Client-Secret`); `client` is its public id (never a credential)."""
        cid, secret = _secret_for(caller, response)
        return {"client": cid, "secret": secret, "issued": secret is not None, "header": "X-Client-Secret",
                "lease": rt.lease}

    @api.get("/lease")
    def lease_get():
        return {"lease": rt.lease}

    @api.post("/lease")
    def lease_post(response: Response, body: LeaseBody | None = None, caller: Caller = Depends(current_caller)):
        """Take the lease; a client without a secret is issued one (`secret`, and the cookie) and holds it."""
        body = body or LeaseBody()
        cid, secret = _secret_for(caller, response)
        out: dict[str, Any] = {"lease": rt.take_lease(cid, body.name or caller.label, body.take_over), "client": cid}
        if secret is not None:
            out["secret"] = secret
        return out

    @api.delete("/lease")
    def lease_delete(client: str = Depends(client_id)):
        rt.release_lease(client)
        return {"lease": rt.lease}




def _sim_routes(api: APIRouter, rt: ServerRuntime) -> None:
    """Routes: sim."""

    @api.get("/sim/truth")
    def sim_truth():
        return rt.sim_truth()

    @api.post("/sim/hand_move")
    def sim_hand_move(body: HandMoveBody, client: str = Depends(client_id)):
        """Sim only: someone turns the knobs (the stage moves without motor commands)."""
        return rt.sim_hand_move(client, body.dx_um, body.dy_um, body.dz_um)

    @api.post("/sim/slide")
    def sim_slide(body: SlideBody, client: str = Depends(client_id)):
        """Sim only: swap the slide on the stage (tissue ↔ stage micrometer), as one would on a real stage."""
        return rt.sim_load_slide(client, body.kind)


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
    app.state.clients = rt.clients  # who is asking (`client_id`)
    app.add_middleware(RequestGuard, bound_host=rt.host, allow=getattr(rt, "allowed_hosts", ()))  # issue 16
    api = APIRouter(prefix="/api/v1")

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
        if rt.token is not None and not _public(request.url.path) and not _authorized(request, rt.token):
            return _err(401, "a token is required: send 'Authorization: Bearer <token>' (printed at the "
                             "server's first start, stored in its config dir)")
        return await call_next(request)

    # --- the routes, one group per service -------------------------------------------------------------
    _status_routes(api, rt)
    _stage_routes(api, rt)
    _camera_routes(api, rt)
    _settings_routes(api, rt)
    _objective_routes(api, rt)
    _job_routes(api, rt)
    _capture_routes(api, rt)
    _lease_routes(api, rt)
    _sim_routes(api, rt)

    # --- events -------------------------------------------------------------------------------------------
    @api.websocket("/events")
    async def events(ws: WebSocket):
        if rt.token is not None and not _authorized(ws, rt.token):
            await ws.close(code=4401)
            return
        await ws.accept()
        client = rt.clients.caller(ws, strict=False).id  # its secret cookie or header, as a request's
        hub_id, queue = rt.hub.add(asyncio.get_running_loop())
        loop = asyncio.get_running_loop()

        async def sender():
            await ws.send_text(json.dumps({"type": "hello", "status": await loop.run_in_executor(None, rt.status)}))
            while True:
                ev = await queue.get()
                await ws.send_text(json.dumps(ev, default=str))

        async def receiver():
            # the page may jog over this socket: the jog then ends when the socket does
            while True:
                msg = await ws.receive_text()
                try:
                    data = json.loads(msg)
                    if isinstance(data, dict) and data.get("type") == "jog":
                        body = JogBody.model_validate({k: v for k, v in data.items() if k != "type"})
                        await loop.run_in_executor(None, rt.jog, client, body.vx_um_s, body.vy_um_s, body.vz_um_s)
                except ServerError as exc:
                    await queue.put({"type": "error", "status": exc.status, "detail": exc.message})
                except Exception as exc:
                    await queue.put({"type": "error", "status": 422, "detail": str(exc)[:300]})

        tasks = [asyncio.create_task(sender()), asyncio.create_task(receiver())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            for t in tasks:
                t.cancel()
            rt.hub.remove(hub_id)
            rt.jog_release(client)

    app.include_router(api)
    from retroscope.server.pacs import pacs_router  # telepathology: PACS settings, publish, PACS slides
    app.include_router(pacs_router(rt))
    app.include_router(dzi_router(rt))  # the slide viewer's Deep Zoom tiles (server/tiles.py)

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


def _authorized(conn, token: str) -> bool:
    import hmac

    auth = conn.headers.get("authorization", "")
    given = auth[7:].strip() if auth.lower().startswith("bearer ") else None
    given = given or conn.cookies.get("retroscope_token") or conn.query_params.get("token")
    return bool(given) and given.isascii() and hmac.compare_digest(given, token)  # non-ASCII: refused, not a 500
