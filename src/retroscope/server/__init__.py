"""The instrument server: REST API (`/api/v1`), MJPEG live stream, WebSocket events and the static touch UI.

Thin by design: routes validate and call a service, one job each (manual control, settings, jobs, captures,
reports, the live view, events, the simulator's own routes; see `runtime.py`). Every workflow is a job of
`retroscope.jobs`; moves go through `retroscope.motion`. `ServerRuntime` composes the services for one run;
`create_app(runtime)` builds the FastAPI app from their routers.
"""

from retroscope.server.runtime import ServerRuntime, ServerError, build_runtime

__all__ = ["ServerRuntime", "ServerError", "build_runtime", "create_app"]


def create_app(runtime: ServerRuntime, **kw):
    from retroscope.server.app import create_app as _create

    return _create(runtime, **kw)
