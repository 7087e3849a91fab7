"""Every event the instrument server sends, declared once as a typed signal (psygnal, as pymmcore-plus declares
its events). Emitters call `events.<type>.emit(payload)`; the WebSocket fan-out (`EventHub`) is one subscriber
(`events.all`), and sends each as `{"type": <signal name>, **payload}` — the JSON of `WS /api/v1/events`."""

from __future__ import annotations

from typing import Any, TypedDict

from psygnal import Signal, SignalGroup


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
