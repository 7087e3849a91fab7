"""The instrument server: REST API (`/api/v1`), MJPEG live stream, WebSocket events and the static touch UI.

Thin by design: routes validate, route and stream. Every workflow is a job of `retroscope.acquisition`;
moves go through `retroscope.motion`. `ServerRuntime` holds the instrument, the job runner, the jog
dead-man, the frame broadcaster and the event hub; `create_app(runtime)` builds the FastAPI app.
"""

from retroscope.server.runtime import ServerRuntime, ServerError, build_runtime

__all__ = ["ServerRuntime", "ServerError", "build_runtime", "create_app"]


def create_app(runtime: ServerRuntime, **kw):
    from retroscope.server.app import create_app as _create

    return _create(runtime, **kw)
