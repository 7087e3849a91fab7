"""The server's one error (`ServerError`: what a route answers when the instrument cannot honour a request) and
how every failure becomes a reply: `{"detail": message, "field": …}` with a status naming what went wrong,
never a stack trace (`add_error_handlers`)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from retroscope.devices.protocols import DeviceError
from retroscope.jobs import JobNotFound, JobParamsError, UnknownJobKind


class ServerError(Exception):
    """A request the instrument cannot honour: HTTP status, a message naming the field, the field."""

    def __init__(self, status: int, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.field = field


def error_reply(status: int, message: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"detail": message, "field": field}, status_code=status)


def add_error_handlers(app: FastAPI, catalog_path: Path) -> None:
    """`catalog_path`: the capture catalog, named in a disk-full reply."""

    @app.exception_handler(ServerError)
    async def _server_error(request, exc: ServerError):
        return error_reply(exc.status if 400 <= exc.status < 600 else 400, exc.message, exc.field)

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
        return error_reply(422, f"kind: {exc}", "kind")

    @app.exception_handler(OSError)
    async def _os_error(request, exc: OSError):  # a full disk under a catalog write: said, never a 500
        from retroscope.atomic import disk_full_message, is_disk_full

        if is_disk_full(exc):
            msg = str(exc) if str(exc).startswith("disk full:") else \
                disk_full_message(catalog_path, "the change was not stored")
            return error_reply(507, msg)
        return error_reply(500, f"{type(exc).__name__}: {exc}")

    @app.exception_handler(sqlite3.OperationalError)
    async def _catalog_error(request, exc: sqlite3.OperationalError):
        from retroscope.atomic import disk_full_message

        if "full" in str(exc):  # "database or disk is full"
            return error_reply(507, disk_full_message(catalog_path, "the change was not stored"))
        return error_reply(503, f"the capture catalog failed: {exc}")

    @app.exception_handler(DeviceError)
    async def _device_error(request, exc: DeviceError):  # a device that failed mid-request: never a 500
        return error_reply(503, f"{type(exc).__name__}: {exc}")

    @app.exception_handler(JobNotFound)
    async def _job_missing(request, exc: JobNotFound):
        return error_reply(404, str(exc), "id")
