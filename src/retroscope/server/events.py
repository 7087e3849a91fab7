"""Every event the instrument server sends, declared once as a typed signal (psygnal, as pymmcore-plus declares
its events). Emitters call `events.<type>.emit(payload)`; the WebSocket fan-out (`EventHub`) is one subscriber
(`events.all`), and sends each as `{"type": <signal name>, **payload}` — the JSON of `WS /api/v1/events`
(`events_router`). Log records of the instrument become `log` events (`EventLogHandler`). The stage's position
and the camera's health have no source of events of their own (the controller is polled over serial):
`StatusBroadcaster` looks at them while someone listens and emits `position` and `camera` when they change."""

from __future__ import annotations

import asyncio
import json
import logging
import threading
import time
import uuid
from typing import Any, Callable, TypedDict

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from psygnal import Signal, SignalGroup

POSITION_PERIOD_S = 0.25  # position events at most this often (and at least every 2 s)
POSITION_REPEAT_S = 2.0


class JobEvent(TypedDict, total=False):
    id: str
    kind: str
    event: str  # "state" or "progress"
    state: str
    progress: float
    message: str
    data: dict


class InstrumentEvents(SignalGroup):
    """One signal per event type; its payload's fields are the event's JSON fields besides `type`."""

    job = Signal(dict)  # JobEvent: a job's state change or progress
    capture_added = Signal(dict)  # {id, job_id}: a job stored a capture in the gallery
    capture_updated = Signal(dict)  # {id}: tags, name or slide metadata changed
    position = Signal(dict)  # {stage: the /status stage block, objective}
    position_unverified = Signal(dict)  # {reason}: a hand move was seen
    position_verified = Signal(dict)  # {job_id}: a re-localization set the position
    homed = Signal(dict)  # {job_id, axes, position_verified}
    camera = Signal(dict)  # the camera's health: {state, message, since_s, reconnects, frames}
    lease = Signal(dict)  # {lease: {client, name, since_s} or None}
    estop = Signal(dict)  # {cancelled, finished, elapsed_ms}
    objective = Signal(dict)  # {objective}: the active objective changed
    objective_suggestion = Signal(dict)  # the objective-change watcher's guess
    settings = Signal(dict)  # {what}: settings changed (e.g. "motion")
    log = Signal(dict)  # {level, logger, message}: a log record of the instrument's


def event_json(name: str, payload: dict[str, Any]) -> dict[str, Any]:
    return {"type": name, **payload}


class EventHub:
    """Fan-out of JSON events to WebSocket clients: a subscriber of every declared event (`subscribe`).
    Thread-safe publish; a slow client loses its oldest events."""

    def __init__(self, maxsize: int = 256) -> None:
        self._lock = threading.Lock()
        self._clients: dict[str, tuple[asyncio.AbstractEventLoop, asyncio.Queue]] = {}
        self._maxsize = maxsize

    def subscribe(self, events: InstrumentEvents) -> None:
        events.all.connect(lambda info: self.publish(event_json(info.signal.name, info.args[0])))

    def add(self, loop: asyncio.AbstractEventLoop) -> tuple[str, asyncio.Queue]:
        cid = uuid.uuid4().hex[:8]
        q: asyncio.Queue = asyncio.Queue(self._maxsize)
        with self._lock:
            self._clients[cid] = (loop, q)
        return cid, q

    def remove(self, cid: str) -> None:
        with self._lock:
            self._clients.pop(cid, None)

    @property
    def clients(self) -> int:
        return len(self._clients)

    def publish(self, event: dict) -> None:
        event.setdefault("time_s", time.time())
        with self._lock:
            clients = list(self._clients.values())
        for loop, q in clients:
            try:
                loop.call_soon_threadsafe(_put_dropping_oldest, q, event)
            except RuntimeError:
                pass  # that client's loop is gone


def _put_dropping_oldest(q: asyncio.Queue, item: dict) -> None:
    if q.full():
        try:
            q.get_nowait()
        except asyncio.QueueEmpty:
            pass
    q.put_nowait(item)


class EventLogHandler(logging.Handler):
    """The instrument's log records (INFO and above) as `log` events."""

    def __init__(self, events: InstrumentEvents) -> None:
        super().__init__(logging.INFO)
        self.events = events

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.events.log.emit({"level": record.levelname.lower(), "logger": record.name,
                                  "message": record.getMessage()})
        except Exception:  # never let logging break the caller
            pass


class StatusBroadcaster:
    """While a WebSocket client listens: `position` when the stage's status changes (and every 2 s), `camera`
    when the camera's health changes state (the live view says "camera lost" instead of freezing)."""

    def __init__(self, events: InstrumentEvents, hub: EventHub, stage_status: Callable[[], dict],
                 camera_health: Callable[[], dict], objective: Callable[[], str]) -> None:
        self._events, self._hub = events, hub
        self._stage_status, self._camera_health, self._objective = stage_status, camera_health, objective
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="retroscope-position", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._closed.set()
        self._thread.join(2.0)

    def _loop(self) -> None:
        last: dict | None = None
        last_t = 0.0
        camera_state = None
        while not self._closed.wait(POSITION_PERIOD_S):
            if self._hub.clients == 0:
                camera_state = None  # a client that connects later is told the camera's state
                continue
            try:
                st = self._stage_status()
            except Exception as exc:
                st = {"error": str(exc)}
            now = time.monotonic()
            if st != last or now - last_t > POSITION_REPEAT_S:
                self._events.position.emit({"stage": st, "objective": self._objective()})
                last, last_t = st, now
            cam = self._camera_health()
            if cam["state"] != camera_state:
                camera_state = cam["state"]
                self._events.camera.emit(cam)


def events_router(hub: EventHub, status: Callable[[], dict], clients, control, token_ok: Callable[[Any], bool]
                  ) -> APIRouter:
    """`WS /api/v1/events`: a `hello` with the status, then every event. The page may jog over the socket (as
    its client: the secret cookie or header, as a request); the jog ends when the socket does."""
    from retroscope.server.control import JogBody
    from retroscope.server.errors import ServerError

    api = APIRouter(prefix="/api/v1")

    @api.websocket("/events")
    async def events(ws: WebSocket):
        if not token_ok(ws):
            await ws.close(code=4401)
            return
        await ws.accept()
        client = clients.caller(ws, strict=False).id
        hub_id, queue = hub.add(asyncio.get_running_loop())
        loop = asyncio.get_running_loop()

        async def sender():
            await ws.send_text(json.dumps({"type": "hello", "status": await loop.run_in_executor(None, status)}))
            while True:
                ev = await queue.get()
                await ws.send_text(json.dumps(ev, default=str))

        async def receiver():
            while True:
                msg = await ws.receive_text()
                try:
                    data = json.loads(msg)
                    if isinstance(data, dict) and data.get("type") == "jog":
                        body = JogBody.model_validate({k: v for k, v in data.items() if k != "type"})
                        await loop.run_in_executor(None, control.jog, client, body.vx_um_s, body.vy_um_s,
                                                   body.vz_um_s)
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
            hub.remove(hub_id)
            control.jog_release(client)

    return api
