"""What the server holds while it runs: the instrument, the job runner, the jog dead-man, the live view, events.

The routes (`retroscope.server.app`) only validate and call these methods; these methods only call the
motion layer and the job runner. No workflow lives here: a manual move is one `Motion` call, everything
longer is a job. Missing hardware fails with a `ServerError` naming the device, never a fallback to the sim.
"""

from __future__ import annotations

import asyncio
import logging
import os
import secrets
import shutil
import tempfile
import threading
import time
import uuid
from pathlib import Path

from datetime import datetime

from retroscope.acquisition import JobEvent, JobRunner, JobState
from retroscope.atomic import remove_stale_temps
from retroscope.server.guard import objective_error, param_path_error, resolve_param_paths
from retroscope.devices.protocols import AXES, CameraLockedError, DeviceError
from retroscope.motion.controller import MotionError, SoftLimitError
from retroscope.server.captures import CaptureService
from retroscope.server.errors import ServerError
from retroscope.server.events import InstrumentEvents, event_json
from retroscope.server.reports import ReportService
from retroscope.server.jobsetup import JobSetup
from retroscope.server.stream import FrameBroadcaster

log = logging.getLogger(__name__)

JOG_DEADMAN_S = 0.5  # a jog expires this long after its last renewal
JOG_CHUNK_S = 0.1  # one coalesced jog move covers this much time
WATCH_PERIOD_S = 0.25  # the manual-motion watcher looks at the live view this often
POSITION_PERIOD_S = 0.25  # position events at most this often (and at least every 2 s)
PANEL = "panel"  # the client id of the instrument's own joystick, focus knob and buttons


# --- events ----------------------------------------------------------------------------------------------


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


class _EventLogHandler(logging.Handler):
    def __init__(self, events: InstrumentEvents) -> None:
        super().__init__(logging.INFO)
        self.events = events

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.events.log.emit({"level": record.levelname.lower(), "logger": record.name,
                                  "message": record.getMessage()})
        except Exception:  # never let logging break the caller
            pass


# --- the runtime -------------------------------------------------------------------------------------------


class ServerRuntime:
    def __init__(self, inst, *, config_dir: Path, data_dir: Path, stream_fps: float | None = None,
                 objective_profiles: dict | None = None, stage_profile=None, host: str = "127.0.0.1",
                 token: str | None = None) -> None:
        from retroscope.acquisition.watch import MotionWatcher
        from retroscope.instrument import open_session
        from retroscope.motion.jog import Jogger

        self.inst = inst
        self.mode = inst.mode
        self.host = host
        self.token = token
        self.config_dir = Path(config_dir)
        self.data_dir = Path(data_dir)
        self.library_root = self.data_dir / "library"
        removed = remove_stale_temps(self.data_dir)  # a crash or a full disk left them (the library's own too)
        if removed:
            log.info("removed %d temp files of dead writers under %s", len(removed), self.data_dir)
        # the run's one session: the Motion every job and manual move shares, the profile store, the library
        self.session = inst.session or open_session(
            inst, config_dir=self.config_dir, stage_profile=stage_profile, nominal_objectives=objective_profiles,
            library_root=self.library_root)
        self.store = self.session.store
        self.library = self.session.library
        self._mlock = threading.RLock()  # one manual motion command at a time (and no status sync during one)
        self.motion = self.session.motion
        self.jogger = Jogger(self.motion, chunk_s=JOG_CHUNK_S)
        self._jog_deadline = 0.0
        self._jog_owner: str | None = None
        self._jog_last_chunk = 0.0
        self._jog_last_warning: str | None = None
        self.events = InstrumentEvents()
        self.hub = EventHub()  # the WebSocket clients: one subscriber of the events
        self.hub.subscribe(self.events)
        self.job_setup = JobSetup(self)
        self.gallery = CaptureService(self.library, self.events, self.check_control)  # captures
        self.reports = ReportService(self.store)  # calibration reports
        self.runner = JobRunner(inst, clock=inst.clock)
        self.runner.subscribe(self._on_job_event)
        self.stream = FrameBroadcaster(inst.camera, inst.clock, fps=stream_fps)
        self._lease: dict | None = None
        self._lease_lock = threading.Lock()
        self._closed = threading.Event()
        self._log_handler = _EventLogHandler(self.events)
        logging.getLogger("retroscope").addHandler(self._log_handler)
        self._threads = [threading.Thread(target=self._jog_loop, name="retroscope-jog", daemon=True),
                         threading.Thread(target=self._position_loop, name="retroscope-position", daemon=True),
                         threading.Thread(target=self._idle_release_loop, name="retroscope-release", daemon=True)]
        for t in self._threads:
            t.start()
        # the camera as a position sensor while the motors are idle: a hand move makes the position unverified
        cam = inst.camera
        self.watcher = MotionWatcher(
            cam, inst.stage, inst.clock, self._on_manual_motion,
            context=lambda: (self.inst.nosepiece.active, cam.mode.name, cam.settings.exposure_ms, cam.settings.gain),
            busy=lambda: self._job_holds_hardware() or self.jogger.velocity_um_s != (0.0, 0.0, 0.0))
        self.watcher.start(WATCH_PERIOD_S)
        self.motors_released = False
        self._last_activity = time.monotonic()
        self._apply_stored_step_delay()
        self._camera_state = None
        self.panel = None
        self.power = None
        self.objective_watch = None
        try:
            self._start_panel()
        except BaseException:
            self.close()
            raise

    def _start_panel(self) -> None:
        """The instrument's own joystick, focus knob, buttons and power sensor (hardware only)."""
        from retroscope.inputs.panel import build_panel, build_power_monitor

        self.power = build_power_monitor(self.inst)
        if self.power is not None:
            self.power.poll()
            self.power.start()
        self.panel = build_panel(self.inst, self.config_dir, jog=self._panel_jog, move_z=self._panel_move_z,
                                 field_of_view_um=self.field_of_view_um, dof_um=self._dof_um, actions={
                                     "snapshot": lambda: self.submit_job(PANEL, "snapshot", {}),
                                     "autofocus": lambda: self.submit_job(PANEL, "autofocus", {}),
                                     "emergency_stop": self.emergency_stop,
                                     "objective_next": self._next_objective})
        if self.panel is not None:
            self.panel.start()
        hw = self.inst.hardware
        if hw is not None and hw.nosepiece.detect_changes:
            from retroscope.inputs.objective_watch import ObjectiveChangeWatcher

            self.objective_watch = ObjectiveChangeWatcher(
                self._objective_scales, lambda: self.inst.nosepiece.active,
                on_suggest=self.events.objective_suggestion.emit).start(self.inst.camera)

    def _objective_scales(self) -> dict[str, float]:
        """µm/px in the current camera mode of every objective that has one (calibrated or nominal)."""
        out = {}
        mode = self.inst.camera.mode.name
        for name in self.inst.nosepiece.names:
            upp = self.objective_profile(name).um_per_px
            if mode in upp:
                out[name] = float(upp[mode])
        return out

    # --- the control panel's calls ----------------------------------------------------------------------
    def field_of_view_um(self) -> float | None:
        """Width of the field of view in µm (µm/px × image width), None before a pixel-scale calibration."""
        try:
            return self.um_per_px() * self.inst.camera.resolution[0]
        except ServerError:
            return None

    def _dof_um(self) -> float:
        return self.objective_profile(self.inst.nosepiece.active).dof_um

    def _panel_jog(self, vx: float, vy: float, vz: float) -> None:
        self.jog(PANEL, vx, vy, vz)

    def _panel_move_z(self, dz_um: float) -> bool:
        if self.inst.stage.is_moving():
            return False
        self.move(PANEL, None, None, dz_um, relative=True, compensation=None, closed_loop=False)
        return True

    def _next_objective(self) -> dict:
        names = self.inst.nosepiece.names
        nxt = names[(names.index(self.inst.nosepiece.active) + 1) % len(names)]
        return self.set_active_objective(PANEL, nxt)

    # --- lifecycle --------------------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        self.watcher.stop()
        logging.getLogger("retroscope").removeHandler(self._log_handler)
        for part in (self.__dict__.get("panel"), self.__dict__.get("power"), self.__dict__.get("objective_watch")):
            if part is not None:
                part.close()
        try:
            self.runner.shutdown(5.0)
        except Exception:
            log.exception("job runner shutdown")
        for t in self._threads:
            t.join(2.0)
        self.stream.close()
        self.inst.close()  # the session (its library) first, then the drivers

    # --- profiles ---------------------------------------------------------------------------------------
    @property
    def stage_profile(self):
        return self.session.stage_profile

    def objective_profile(self, name: str):
        return self.session.objective_profile(name)

    def objective_source(self, name: str) -> str:
        return self.session.objective_source(name)

    def um_per_px(self) -> float:
        prof = self.objective_profile(self.inst.nosepiece.active)
        mode = self.inst.camera.mode.name
        if mode in prof.um_per_px:
            return float(prof.um_per_px[mode])
        for other, v in prof.um_per_px.items():  # scale by the modes' widths (same field of view)
            widths = {m.name: m.width for m in self.inst.camera.modes}
            if other in widths:
                return float(v) * widths[other] / widths[mode]
        raise ServerError(409, f"objective {prof.name!r} has no pixel-scale calibration (run the "
                               "calibrate.pixel_scale job)")

    # --- lease ------------------------------------------------------------------------------------------
    @property
    def lease(self) -> dict | None:
        return dict(self._lease) if self._lease else None

    def take_lease(self, client: str, name: str | None, take_over: bool) -> dict:
        with self._lease_lock:
            cur = self._lease
            if cur is not None and cur["client"] != client and not take_over:
                raise ServerError(409, f"the control lease is held by {cur['name']!r} (client {cur['client']}); "
                                       "send take_over: true to take it over")
            self._lease = {"client": client, "name": name or client, "since_s": time.time()}
            lease = dict(self._lease)
        self.events.lease.emit({"lease": lease})
        return lease

    def release_lease(self, client: str) -> None:
        with self._lease_lock:
            cur = self._lease
            if cur is None:
                return
            if cur["client"] != client:
                raise ServerError(409, f"the control lease is held by {cur['name']!r} (client {cur['client']}), "
                                       "not by you")
            self._lease = None
        self.events.lease.emit({"lease": None})

    def check_control(self, client: str) -> None:
        cur = self._lease
        if cur is not None and cur["client"] != client:
            raise ServerError(409, f"the control lease is held by {cur['name']!r} (client {cur['client']}); "
                                   "only it may move or start jobs (take it over with POST /api/v1/lease)")

    # --- status -----------------------------------------------------------------------------------------
    def running_job(self):
        """The running job that holds the hardware, else any running one (a time-lapse between points, a recording)."""
        running = [i for i in self.runner.list(max_params_bytes=0) if i.state is JobState.running]
        return next((i for i in running if i.holding), running[0] if running else None)

    def _job_active(self):
        """The job that drives the hardware now, or will: a pending job, or a running one that holds it."""
        for info in self.runner.list(max_params_bytes=0):
            if info.state is JobState.pending or (info.state is JobState.running and info.holding):
                return info
        return None

    def _job_holds_hardware(self) -> bool:
        job = self.running_job()
        return job is not None and job.holding

    def _link(self) -> dict:
        status = getattr(self.inst.stage, "link_status", None)
        return status() if status is not None else {"state": "connected", "since_s": None}

    def _require_link(self) -> None:
        """Moves and jobs while the stage's link is down: 503 naming its state (never a misleading 409)."""
        link = self._link()
        if link["state"] != "connected":
            since = datetime.fromtimestamp(link["since_s"]).strftime("%H:%M:%S") if link.get("since_s") else "?"
            raise ServerError(503, f"the stage's serial link is {link['state']} (since {since}); moves and jobs "
                                   "wait until it is back (the driver keeps reconnecting)")

    def stage_status(self) -> dict:
        """Never raises: with the link down, the last known position and the link's state."""
        link = self._link()
        out = None
        if link["state"] == "connected":
            try:
                out = self._stage_status_live()
            except DeviceError as exc:
                link = {**self._link(), "error": str(exc)}
        if out is None:
            m = self.motion
            steps = link.get("last_position_steps") or [m._counter[a] for a in AXES]  # noqa: SLF001
            pos = tuple(m._q[a] * m._ups(a) for a in AXES)  # noqa: SLF001  (the estimate as last accounted)
            out = {"x_um": round(pos[0], 3), "y_um": round(pos[1], 3), "z_um": round(pos[2], 4),
                   "x_steps": steps[0], "y_steps": steps[1], "z_steps": steps[2], "moving": None,
                   "position_verified": False, "motors_released": self.motors_released, "watch": self.watcher.state,
                   "unverified_reason": f"the stage's serial link is {link['state']}: the last known position"}
        out["link"] = link
        out["estop"] = self.motion.stop_latch.status()
        return out

    def _stage_status_live(self) -> dict:
        stage = self.inst.stage
        steps = stage.position_steps()
        moving = bool(stage.is_moving())
        busy = moving or self._job_holds_hardware()
        m = self.motion
        pos = None
        if not busy and self._mlock.acquire(blocking=False):
            try:
                if not stage.is_moving():
                    pos = m.position_um()
            finally:
                self._mlock.release()
        if pos is None:  # while anything moves, the estimate as last accounted (a sync now would miscount)
            pos = tuple(m._q[a] * m._ups(a) for a in AXES)  # noqa: SLF001
        reasons = [r for r in (getattr(stage, "unverified_reason", "") if not getattr(stage, "position_verified", True)
                               else "", "" if m.position_verified else m.unverified_reason) if r]
        return {"x_um": round(pos[0], 3), "y_um": round(pos[1], 3), "z_um": round(pos[2], 4),
                "x_steps": steps[0], "y_steps": steps[1], "z_steps": steps[2], "moving": moving,
                "position_verified": bool(getattr(stage, "position_verified", True)) and m.position_verified,
                "unverified_reason": "; ".join(reasons), "motors_released": self.motors_released,
                "watch": self.watcher.state}

    def camera_health(self) -> dict:
        h = self.inst.camera.health
        return {"state": h.state, "message": h.message, "since_s": h.since_s, "reconnects": h.reconnects,
                "frames": h.frames}

    def status(self) -> dict:
        job = self.running_job()
        out = {"mode": self.mode, "stage": self.stage_status(), "objective": self.inst.nosepiece.active,
               "job": None if job is None else {"id": job.id, "kind": job.kind, "state": job.state.value,
                                                "progress": job.progress, "message": job.message},
               "lease": self.lease, "camera": self.camera_health()}
        if self.inst.stills is not None:
            h = self.inst.stills.health
            out["stills"] = {"state": h.state, "message": h.message}
        if self.power is not None:
            out["power"] = self.power.status()
        if self.panel is not None:
            out["inputs"] = self.panel.status()
        if self.objective_watch is not None:
            out["objective_suggestion"] = self.objective_watch.suggestion
        return out

    # --- manual motion ----------------------------------------------------------------------------------
    def _check_idle_for_manual(self, client: str) -> None:
        self.check_control(client)
        job = self._job_active()
        if job is not None:
            raise ServerError(409, f"job {job.id} ({job.kind}) is {job.state.value} and drives the hardware; "
                                   "manual moves wait until it ends (POST /api/v1/stage/stop stops it)")

    def _motion_call(self, fn):
        try:
            return fn()
        except SoftLimitError as exc:
            raise ServerError(422, str(exc)) from None
        except (MotionError, DeviceError) as exc:
            raise ServerError(409, str(exc)) from None

    def move(self, client: str, x_um, y_um, z_um, relative: bool, compensation: str | None,
             closed_loop: bool | None) -> dict:
        self._check_idle_for_manual(client)
        self._require_link()
        self._clear_stop(client)
        with self._mlock:
            self.jogger.set_velocity(0, 0, 0)
            if self.inst.stage.is_moving():  # a move in flight: refused at once, never queued behind it
                raise ServerError(409, "the stage is still moving; wait for it or stop it (POST /stage/stop)")
            wait = bool(closed_loop)
            kw = {"mode": compensation, "closed_loop": closed_loop, "wait": wait}
            if relative:
                rep = self._motion_call(lambda: self.motion.move_by_um(x_um or 0.0, y_um or 0.0, z_um or 0.0, **kw))
            else:
                rep = self._motion_call(lambda: self.motion.move_to_um(x_um, y_um, z_um, **kw))
        return _report(rep)

    def move_image(self, client: str, dx_px: float, dy_px: float) -> dict:
        """Bring the point (dx_px, dy_px) from the image centre to the centre: the content moves by −(dx, dy)."""
        w, h = self.inst.camera.resolution
        if abs(dx_px) > w or abs(dy_px) > h:
            raise ServerError(422, f"dx_px, dy_px: ({dx_px:g}, {dy_px:g}) lies outside the {w}×{h} image "
                                   f"(|dx_px| ≤ {w}, |dy_px| ≤ {h})", "dx_px")
        self._check_idle_for_manual(client)
        self._require_link()
        self._clear_stop(client)
        with self._mlock:
            self.jogger.set_velocity(0, 0, 0)
            if self.inst.stage.is_moving():
                raise ServerError(409, "the stage is still moving; wait for it or stop it (POST /stage/stop)")
            rep = self._motion_call(lambda: self.motion.move_by_px(-dx_px, -dy_px, wait=False))
        return _report(rep)

    def jog(self, client: str, vx: float, vy: float, vz: float) -> dict:
        self._check_idle_for_manual(client)
        if (vx, vy, vz) != (0.0, 0.0, 0.0):
            self._require_link()
            self._clear_stop(client)
        self.jogger.set_velocity(vx, vy, vz)
        self._jog_owner = client
        self._jog_deadline = time.monotonic() + JOG_DEADMAN_S
        return {"vx_um_s": vx, "vy_um_s": vy, "vz_um_s": vz, "expires_s": JOG_DEADMAN_S}

    def jog_release(self, client: str) -> None:
        """The jogging client went away: its jog ends now."""
        if self._jog_owner == client and self.jogger.velocity_um_s != (0.0, 0.0, 0.0):
            self.jogger.set_velocity(0, 0, 0)
            log.info("jog stopped: its client disconnected")

    def _jog_loop(self) -> None:
        while not self._closed.wait(0.02):
            v = self.jogger.velocity_um_s
            if v == (0.0, 0.0, 0.0):
                continue
            now = time.monotonic()
            if now > self._jog_deadline:
                self.jogger.set_velocity(0, 0, 0)  # dead-man: the chunk in flight (≤ JOG_CHUNK_S) ends the jog
                continue
            if now - self._jog_last_chunk < JOG_CHUNK_S or self._job_holds_hardware():
                continue
            if not self._mlock.acquire(timeout=0.05):
                continue
            try:
                if self.jogger.tick():
                    self._jog_last_chunk = now
                    self._jog_last_warning = None
                elif self.jogger.last_error:
                    if self.jogger.last_error != self._jog_last_warning:  # a joystick renews 20×/s: say it once
                        log.warning("jog: %s", self.jogger.last_error)
                    self._jog_last_warning = self.jogger.last_error
                    self.jogger.last_error = None
            except Exception as exc:
                self.jogger.set_velocity(0, 0, 0)
                log.warning("jog stopped: %s", exc)
            finally:
                self._mlock.release()

    def emergency_stop(self, by: str = "the control panel") -> dict:
        """Bypasses every queue: the jog ends, the stage stops, the running jobs are cancelled, the queue is
        cleared. A recording (which only reads the camera) is finished instead, keeping its video."""
        from retroscope.acquisition import job_class

        t0 = time.perf_counter()
        self.jogger.set_velocity(0, 0, 0)
        jobs = self.runner.list(max_params_bytes=0)
        # a recording reads the camera only: it ends and keeps its video (the moment of the stop is in it)
        kept = {i.id for i in jobs if i.state is JobState.running and not i.holding and job_class(i.kind).finishable}
        pending = [i.id for i in jobs if i.state in (JobState.pending, JobState.running) and i.id not in kept]
        # the jobs are flagged first (in memory: microseconds), so one that meets the latch ends cancelled
        self.runner.cancel_all(spare=kept, stop_stage=False)
        try:  # then latched: no job (nor its cancel handler) sends a motor command until a person acts
            self.motion.emergency_stop(by)
            unacknowledged = None
        except Exception as exc:  # noqa: BLE001  (said in the reply: the board did not acknowledge)
            unacknowledged = exc
        for jid in kept:
            try:
                self.runner.finish(jid)
            except ValueError:  # it ended meanwhile
                pass
        ms = (time.perf_counter() - t0) * 1000.0
        out = {"stopped": unacknowledged is None, "acknowledged": unacknowledged is None, "by": by,
               "cancelled": pending, "finished": sorted(kept), "elapsed_ms": round(ms, 2),
               "link": getattr(self.inst.stage, "link_state", "connected")}
        if unacknowledged is not None:
            out["detail"] = (f"link down: the stage may still be moving ({unacknowledged}); the stop is sent "
                             "again first thing when the link returns")
            log.error("emergency stop by %s NOT acknowledged (%.1f ms): %s; cancelled jobs: %s", by, ms,
                      unacknowledged, ", ".join(pending) or "none")
        else:
            log.warning("emergency stop by %s (%.1f ms); cancelled jobs: %s", by, ms, ", ".join(pending) or "none")
        self.events.estop.emit({**out, "elapsed_ms": ms})
        return out

    def _clear_stop(self, client: str) -> None:
        """A person's action (a manual move or jog, a job they start) clears a latched emergency stop, once the
        jobs it stopped have ended (their cancel handlers must still find it latched)."""
        if not self.motion.stop_latch.latched:
            return
        t_end = time.monotonic() + 5.0
        while any(i.state is JobState.running for i in self.runner.list()):
            if time.monotonic() > t_end:
                raise ServerError(409, "the jobs stopped by the emergency stop are still ending; try again")
            time.sleep(0.02)
        self.motion.clear_stop(client)

    # --- position integrity ------------------------------------------------------------------------------
    def _on_manual_motion(self, ev) -> None:
        with self._mlock:
            self.motion.manual_motion(ev.reason)
        self.events.position_unverified.emit({"reason": ev.reason})

    def confirm_position(self, client: str) -> dict:
        """The operator vouches for the position as it stands (e.g. the hand move was put back)."""
        self._check_idle_for_manual(client)
        with self._mlock:
            confirm = getattr(self.inst.stage, "confirm_position", None)
            if confirm is not None:  # the controller's own doubt (a link lost, no persisted position at start)
                confirm()
            self.motion.confirm_position()
        self.watcher.reset()
        return self.stage_status()

    def _idle_release_loop(self) -> None:
        """28BYJ-48s get hot holding: release the coils after `motion.release_after_s` of idleness (position and
        slack are kept; the next move re-energises them)."""
        counters = None
        while not self._closed.wait(0.5):
            try:
                after = float(getattr(self.stage_profile.motion, "release_after_s", 0.0) or 0.0)
                busy = self._job_active() is not None or self.jogger.velocity_um_s != (0.0, 0.0, 0.0)
                if not busy and after > 0:  # only then ask the controller (its link is the jobs' first)
                    now_counters = self.inst.stage.position_steps()
                    busy = self.inst.stage.is_moving() or now_counters != counters  # moved since the last look
                    counters = now_counters
                else:
                    counters = None
                now = time.monotonic()
                if busy:
                    self._last_activity = now
                    self.motors_released = False
                elif after > 0 and not self.motors_released and now - self._last_activity >= after:
                    with self._mlock:
                        self.motion.release()
                    self.motors_released = True
                    log.info("motors released after %.0f s idle (position and slack kept)", after)
            except Exception:
                log.exception("idle release")

    def _position_loop(self) -> None:
        last: dict | None = None
        last_t = 0.0
        while not self._closed.wait(POSITION_PERIOD_S):
            if self.hub.clients == 0:
                self._camera_state = None  # a client that connects later is told the camera's state
                continue
            try:
                st = self.stage_status()
            except Exception as exc:
                st = {"error": str(exc)}
            now = time.monotonic()
            if st != last or now - last_t > 2.0:
                self.events.position.emit({"stage": st, "objective": self.inst.nosepiece.active})
                last, last_t = st, now
            cam = self.camera_health()
            if cam["state"] != self._camera_state:  # the live view says "camera lost" instead of freezing
                self._camera_state = cam["state"]
                self.events.camera.emit(cam)

    # --- objectives -------------------------------------------------------------------------------------
    def objectives(self) -> dict:
        items = []
        for name in self.inst.nosepiece.names:
            p = self.objective_profile(name)
            items.append({**p.model_dump(mode="json", exclude={"calibration"}), "dof_um": p.dof_um,
                          "source": self.objective_source(name), "active": name == self.inst.nosepiece.active,
                          "calibrated": sorted(p.calibration)})
        return {"active": self.inst.nosepiece.active, "items": items}

    def _known_objective(self, name: str) -> None:
        if name not in self.inst.nosepiece.names:
            raise ServerError(404, f"name: objective {name!r} is not one of {self.inst.nosepiece.names}", "name")

    def update_objective(self, client: str, name: str, changes: dict) -> dict:
        from pydantic import ValidationError

        from retroscope.motion.profiles import ObjectiveProfile, ProfileError

        self.check_control(client)
        self._known_objective(name)
        if "name" in changes and changes["name"] != name:
            raise ServerError(422, f"name: the body's name {changes['name']!r} differs from the path's {name!r}",
                              "name")
        cur = self.objective_profile(name).model_dump(mode="json")
        try:
            prof = ObjectiveProfile.model_validate({**cur, **changes, "name": name})
        except ValidationError as exc:
            e = exc.errors()[0]
            field = ".".join(str(p) for p in e["loc"])
            raise ServerError(422, f"{field}: {e['msg']}", field) from None
        cams = [c for c in (self.inst.camera, self.inst.stills) if c is not None]
        bad = objective_error(changes, prof, [m.name for c in cams for m in c.modes])
        if bad is not None:
            raise ServerError(422, bad[1], bad[0])
        try:
            self.store.save_objective(prof)
        except ProfileError as exc:
            raise ServerError(409, str(exc)) from None
        if name == self.inst.nosepiece.active:
            with self._mlock:
                self.motion.objective = prof
        return self.objectives()

    def set_active_objective(self, client: str, name: str) -> dict:
        self._check_idle_for_manual(client)
        self._known_objective(name)
        with self._mlock:
            self.inst.nosepiece.set_active(name)
            prof = self.objective_profile(name)
            self._motion_call(lambda: self.motion.change_objective(prof))  # its parfocal/parcentric offsets
        if self.objective_watch is not None:
            self.objective_watch.clear()
        self.events.objective.emit({"objective": name})
        return {"active": name}

    # --- motion settings ----------------------------------------------------------------------------------
    def motion_settings(self) -> dict:
        """The stage profile's motion defaults and soft limits (editable), its calibrated mechanics (read-only),
        and the controller's step delay."""
        prof = self.stage_profile
        lim = prof.limits
        return {"compensation": prof.motion.compensation, "closed_loop": prof.motion.closed_loop,
                "tolerance_um": prof.motion.tolerance_um, "release_after_s": prof.motion.release_after_s,
                "limits": {"x_um": list(lim.x_um), "y_um": list(lim.y_um), "z_min_um": lim.z_min_um},
                "step_delay_us": getattr(self.inst.stage, "step_delay_us", None),
                "step_delay_settable": hasattr(self.inst.stage, "set_step_delay_us"),
                "axes": {a: {"um_per_step": prof.axis(a).um_per_step, "backlash_steps": prof.axis(a).backlash_steps,
                             "calibrated": sorted(prof.axis(a).calibration)} for a in AXES},
                "compensations": ["raw", "sign", "overshoot", "slack_state"]}

    def set_motion_settings(self, client: str, changes: dict) -> dict:
        """Change the stage profile's motion defaults, soft limits and the step delay; validated as a whole
        (422 naming the field), saved, and in use at once. Refused while a job drives the hardware."""
        from pydantic import ValidationError

        from retroscope.motion.profiles import ProfileError, StageProfile

        self._check_idle_for_manual(client)
        changes = dict(changes)
        delay = changes.pop("step_delay_us", None)
        limits = changes.pop("limits", None) or {}
        if delay is not None and not hasattr(self.inst.stage, "set_step_delay_us"):
            raise ServerError(422, "step_delay_us: this stage controller has no settable step delay",
                              "step_delay_us")
        cur = self.stage_profile.model_dump(mode="json")
        motion = {**cur["motion"], **changes}
        if delay is not None:
            motion["step_delay_us"] = delay
        try:
            prof = StageProfile.model_validate({**cur, "motion": motion, "limits": {**cur["limits"], **limits}})
        except ValidationError as exc:
            e = exc.errors()[0]
            loc = [str(x) for x in e["loc"]]
            field = ".".join(loc[1:] if loc[0] == "motion" else loc)
            raise ServerError(422, f"{field}: {e['msg'].removeprefix('Value error, ')}", field) from None
        with self._mlock:
            if self.inst.stage.is_moving():
                raise ServerError(409, "the stage is moving; change the settings when it stands still")
            try:
                self.store.save_stage(prof)
            except ProfileError as exc:
                raise ServerError(409, str(exc)) from None
            self.motion.set_profile(prof)
            if delay is not None:
                self._motion_call(lambda: self.inst.stage.set_step_delay_us(delay))
        self.events.settings.emit({"what": "motion"})
        return self.motion_settings()

    def _apply_stored_step_delay(self) -> None:
        delay = self.stage_profile.motion.step_delay_us
        if delay is not None and hasattr(self.inst.stage, "set_step_delay_us"):
            try:
                self.inst.stage.set_step_delay_us(delay)
            except Exception as exc:  # noqa: BLE001  (the board's own delay stays; say so)
                log.warning("step delay %s µs from the stage profile not applied: %s", delay, exc)

    # --- storage, network ---------------------------------------------------------------------------------
    def storage_info(self) -> dict:
        import shutil

        du = shutil.disk_usage(self.library_root)
        return {"data_dir": str(self.data_dir), "library": str(self.library_root), "config_dir": str(self.config_dir),
                "free_bytes": du.free, "total_bytes": du.total, "captures": self.library.catalog.count()}

    def server_info(self, client_host: str | None) -> dict:
        """Whether a token is required; the token itself only to a client on this machine (the touchscreen)."""
        local = client_host is not None and is_loopback(client_host)
        return {"host": self.host, "token_required": self.token is not None, "client_is_local": local,
                "token": self.token if (local and self.token is not None) else None}

    def finish_job(self, client: str, job_id: str) -> dict:
        self.check_control(client)
        try:
            return self.job_json(self.runner.finish(job_id))
        except ValueError as exc:
            raise ServerError(409, str(exc), "id") from None

    # --- camera -----------------------------------------------------------------------------------------
    def live_focus(self) -> dict:
        """The focus score (`retroscope.imaging.focus.focus_score`, centre region) of the newest camera frame."""
        from retroscope.imaging.focus import focus_score

        f = self.inst.camera.latest_frame()
        return {"score": float(focus_score(f.image)), "frame_index": f.index}

    def camera_settings(self) -> dict:
        cam = self.inst.camera
        s = cam.settings
        w, h = cam.resolution
        try:
            upp = self.um_per_px()
        except ServerError:
            upp = None
        prof = self.objective_profile(self.inst.nosepiece.active)
        upp_calibrated = any(k.startswith("pixel_scale") for k in prof.calibration)
        return {"um_per_px_calibrated": upp_calibrated, "mode": cam.mode.name,
                "modes": [{"name": m.name, "width": m.width, "height": m.height,
                                                  "fps": m.fps} for m in cam.modes],
                "width": w, "height": h, "exposure_ms": s.exposure_ms, "gain": s.gain,
                "white_balance": list(s.white_balance), "locked_by": cam.locked_by, "um_per_px": upp,
                "stream_fps": self.stream.fps or cam.mode.fps}

    def set_camera_settings(self, client: str, changes: dict) -> dict:
        self.check_control(client)
        cam = self.inst.camera
        try:
            if changes.get("mode") is not None:
                if cam.locked_by is not None:
                    raise CameraLockedError(f"camera settings are locked by {cam.locked_by!r}")
                cam.set_mode(changes["mode"])
            kw = {k: changes[k] for k in ("exposure_ms", "gain", "white_balance") if changes.get(k) is not None}
            if kw:
                cam.set_settings(**kw)
        except CameraLockedError as exc:
            raise ServerError(409, str(exc)) from None
        except ValueError as exc:
            field = next((k for k in ("exposure_ms", "gain", "white_balance", "mode") if str(exc).startswith(k)
                          or k in str(exc)), None)
            raise ServerError(422, str(exc), field) from None
        return self.camera_settings()

    # --- jobs -------------------------------------------------------------------------------------------
    def stills_um_per_px(self) -> float:
        """µm/px of the stills camera's mode in the active objective's profile (its own calibration: a DSLR's
        sensor and the live view's HDMI picture are not the same pixels)."""
        stills = self.inst.stills
        if stills is None:
            raise ServerError(422, "camera: no stills camera is configured ([stills] in the hardware "
                                   "configuration)", "camera")
        prof = self.objective_profile(self.inst.nosepiece.active)
        mode = stills.mode.name
        if mode not in prof.um_per_px:
            raise ServerError(409, f"objective {prof.name!r} has no um_per_px for the stills mode {mode!r} (calibrate "
                                   f"it, or set um_per_px.{mode} with PUT /api/v1/objectives/{prof.name})")
        return float(prof.um_per_px[mode])

    def prepare_params(self, kind: str, params: dict) -> dict:
        """Fill what the client need not know from the session (the job declares what: `Job.fill_defaults`)."""
        return self.job_setup.fill_defaults(kind, params)

    def submit_job(self, client: str, kind: str, params: dict) -> str:
        self.check_control(client)
        self._require_link()
        with self._mlock:
            self.jogger.set_velocity(0, 0, 0)
        try:
            self.inst.stage.wait_until_idle(2.0)  # a jog chunk or manual move in flight ends first
        except DeviceError:
            raise ServerError(409, "the stage is still moving; wait for it or stop it (POST /stage/stop)") from None
        from retroscope.acquisition import job_kinds

        if kind not in job_kinds():
            raise ServerError(422, f"kind: unknown job kind {kind!r}; known kinds: {', '.join(job_kinds())}",
                              "kind")
        bad_path = param_path_error(params, self.data_dir, self.config_dir)
        if bad_path is not None:
            raise ServerError(422, bad_path[1], bad_path[0])
        params = resolve_param_paths(params, self.data_dir)
        self._clear_stop(client)
        return self.runner.submit(kind, self.prepare_params(kind, params))

    def job_json(self, info) -> dict:
        from retroscope.jobs import job_class

        d = info.model_dump(mode="json")
        if isinstance(d.get("result"), dict):
            d["result"] = job_class(info.kind).describe_result(d["result"])
        return d

    def _view_matrix(self, objective_profile):
        """A of an objective for the camera mode in use (scaled from another mode's when needed), or None."""
        from retroscope.motion.controller import matrix_for_mode

        modes = {m.name: (m.width, m.height) for m in self.inst.camera.modes}
        return matrix_for_mode(objective_profile, self.inst.camera.mode.name, modes)

    def _on_job_event(self, ev: JobEvent) -> None:
        from retroscope.jobs import job_class

        out = {"id": ev.job_id, "kind": ev.kind, "event": ev.event, "state": ev.state.value,
               "progress": ev.progress, "message": ev.message}
        if ev.data is not None and ev.event == "progress":
            out["data"] = ev.data
        self.events.job.emit(out)
        if ev.event == "state" and ev.state is JobState.completed:
            cls = job_class(ev.kind)
            data = cls.describe_result(ev.data or {})
            for cid in data.get("capture_ids") or []:  # a time-lapse makes several
                self.events.capture_added.emit({"id": cid, "job_id": ev.job_id})
            try:
                cls.on_completed(data, self.job_setup.for_job(ev.job_id))
            except Exception:
                log.exception("after the %s job %s completed", ev.kind, ev.job_id)

    # --- simulator truth ---------------------------------------------------------------------------------
    def sim_truth(self) -> dict:
        vm = self.inst.sim
        if vm is None:
            raise ServerError(404, "/sim/truth exists only on the virtual microscope")
        x, y, z = vm.truth_stage_um()
        sx, sy, sz = vm.truth_slack_steps()
        return {"stage_um": {"x": x, "y": y, "z": z}, "slack_steps": {"x": sx, "y": sy, "z": sz},
                "focus_z_um": vm.truth_focus_z_um(x, y), "config": vm.cfg.model_dump(mode="json")}

    def sim_hand_move(self, client: str, dx_um: float, dy_um: float, dz_um: float) -> dict:
        """The virtual microscope's knobs turned by hand: the stage moves, the motors and counters do not."""
        vm = self.inst.sim
        if vm is None:
            raise ServerError(404, "/sim/hand_move exists only on the virtual microscope")
        self.check_control(client)
        vm.stage.move_by_hand(dx_um, dy_um, dz_um)
        return self.sim_truth()["stage_um"]

    def sim_load_slide(self, client: str, kind: str) -> dict:
        """Another slide clipped onto the virtual stage (the tissue section or the stage micrometer), as a person
        swaps slides on a real one: the stage, its counters and the optics stay; the view is the new slide's."""
        vm = self.inst.sim
        if vm is None:
            raise ServerError(404, "/sim/slide exists only on the virtual microscope")
        self.check_control(client)
        vm.load_slide({"kind": kind})
        self.watcher.reset()  # our own doing: the new picture is no hand move
        return {"slide": kind}


def _report(rep) -> dict:
    return {"requested_um": list(rep.requested_um), "mode": rep.mode, "closed_loop": rep.closed_loop,
            "commands": [list(c) for c in rep.commands], "converged": rep.converged,
            "residual_um": None if rep.residual_um is None else list(rep.residual_um)}


# --- building ----------------------------------------------------------------------------------------------


def sim_run_dir() -> Path:
    """A fresh `retroscope-serve-<pid>-*` folder in the temp dir; the folders of servers no longer running go."""
    from retroscope.atomic import pid_alive

    tmp = Path(tempfile.gettempdir())
    for old in tmp.glob("retroscope-serve-*"):
        parts = old.name.split("-")
        pid = parts[2] if len(parts) > 3 else ""
        if old.is_dir() and pid.isdigit() and not pid_alive(int(pid)):  # without a pid: maybe alive, kept
            shutil.rmtree(old, ignore_errors=True)
    return Path(tempfile.mkdtemp(prefix=f"retroscope-serve-{os.getpid()}-"))


def is_loopback(host: str) -> bool:
    """Whether `host` is loopback by the addresses it resolves to (not by how its name looks)."""
    from retroscope.server.guard import is_loopback_bind

    return is_loopback_bind(host)


def load_or_create_token(config_dir: Path) -> tuple[str, bool]:
    """The server token (created on first start with mode 0600); returns (token, created)."""
    path = Path(config_dir) / "server-token"
    if path.exists():
        tok = path.read_text(encoding="utf-8").strip()
        if tok:
            return tok, False
    path.parent.mkdir(parents=True, exist_ok=True)
    tok = secrets.token_hex(24)  # never starts with "-" (a command line would read it as an option)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(tok + "\n", encoding="utf-8")
    tmp.chmod(0o600)
    tmp.replace(path)
    return tok, True


def build_runtime(*, sim: bool = True, sim_config: Path | None = None, sim_speed: float = 1.0,
                  serial: bool = True, config_file: Path | None = None, config_dir: Path | None = None,
                  data_dir: Path | None = None, stream_fps: float | None = None, host: str = "127.0.0.1",
                  nominal_profiles: bool = True, serial_port: str | None = None) -> ServerRuntime:
    """The instrument for `retroscope serve`: the virtual microscope behind the Sangaboard emulator and the real
    serial driver (`sim`), or the hardware named in `config_file`. Raises `ServerError` naming what is missing."""
    from retroscope.motion.profiles import default_config_dir
    from retroscope.storage import default_data_dir

    if sim:
        from retroscope.instrument import open_sim_session
        from retroscope.sim.clock import RealClock
        from retroscope.sim.config import SimConfigError, load_sim_config

        if not sim_speed > 0:
            raise ServerError(2, f"--sim-speed: must be > 0 (got {sim_speed})")
        try:
            cfg = load_sim_config(sim_config)
        except SimConfigError as exc:
            raise ServerError(2, str(exc)) from None
        # the virtual instrument keeps its calibrations apart from the real microscope's
        config_dir = Path(config_dir) if config_dir else default_config_dir() / "sim"
        data_dir = Path(data_dir) if data_dir else default_data_dir() / "sim"
        run_dir = sim_run_dir()  # the emulator's link; removed at close (and a dead server's at start)
        session = open_sim_session(cfg, clock=RealClock(sim_speed), serial=serial, run_dir=run_dir,
                                   config_dir=config_dir, library_root=data_dir / "library",
                                   nominal_profiles=nominal_profiles, serial_port=serial_port)
        inst = session.instrument
        try:
            token = None
            if not is_loopback(host):
                token, created = load_or_create_token(config_dir)
            rt = ServerRuntime(inst, config_dir=config_dir, data_dir=data_dir, stream_fps=stream_fps, host=host,
                               token=token)
        except BaseException:
            inst.close()
            raise
        return rt
    return _build_hardware(config_file, config_dir, data_dir, stream_fps, host)


def _build_hardware(config_file: Path | None, config_dir, data_dir, stream_fps, host) -> ServerRuntime:
    """Real hardware from the TOML file (retroscope.instrument_config; docs/raspberry-pi.md). A device that is
    configured but missing stops the start with a message naming it — never a fallback to the simulator."""
    from retroscope.instrument import build_hardware_instrument
    from retroscope.instrument_config import HardwareConfigError, load_hardware_config
    from retroscope.motion.profiles import ProfileError, ProfileStore, default_config_dir
    from retroscope.storage import default_data_dir

    if config_file is None:
        raise ServerError(2, "--config: give the hardware configuration file (or use --sim)")
    try:
        cfg = load_hardware_config(config_file)
    except HardwareConfigError as exc:
        raise ServerError(2, f"--config {exc}") from None
    config_dir = Path(config_dir) if config_dir else default_config_dir()
    data_dir = Path(data_dir) if data_dir else default_data_dir()
    store = ProfileStore(config_dir)
    stand = cfg.stand  # the stand's own description: the nominal profiles where nothing is calibrated yet
    try:
        na = {name: stand.objectives[name].na if stand is not None and not store.has_objective(name)
              else store.load_objective(name).na for name in cfg.nosepiece.objectives}
    except (ProfileError, ValueError) as exc:
        raise ServerError(2, f"objective profiles: {exc}") from None
    try:
        inst = build_hardware_instrument(cfg, objective_na=na)
    except DeviceError as exc:
        raise ServerError(2, f"{exc}; not falling back to the virtual microscope (`retroscope doctor --config "
                             f"{config_file}` checks every device)") from None
    try:
        token = None
        if not is_loopback(host):
            token, _ = load_or_create_token(config_dir)
        objective_profiles = stage_profile = None
        if stand is not None:
            from retroscope.motion.nominal import camera_mode_widths, nominal_objective_profiles, nominal_stage_profile

            objective_profiles = nominal_objective_profiles(stand, camera_mode_widths(inst.camera))
            if not store.stage_path.exists():
                stage_profile = nominal_stage_profile(stand)
        return ServerRuntime(inst, config_dir=config_dir, data_dir=data_dir, stream_fps=stream_fps, host=host,
                             token=token, objective_profiles=objective_profiles, stage_profile=stage_profile)
    except DeviceError as exc:
        inst.close()
        raise ServerError(2, f"{exc}; not falling back to the virtual microscope") from None
    except BaseException:
        inst.close()
        raise
