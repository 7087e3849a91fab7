"""Manual control of the stage: who may act (the lease), move, move by image, jog with its dead-man, the
emergency stop and its latch, the stage's status, position integrity (the watcher, confirming the position) and
releasing idle motors. Each manual move is one `Motion` call; everything longer is a job.

`control_router` holds the routes: `/stage/*`, the client handshake (`/client`) and `/lease`.
"""

from __future__ import annotations

import logging
import threading
import time
from datetime import datetime
from typing import Any, Literal, Optional

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from pydantic import Field, field_validator

from retroscope.acquisition import JobState
from retroscope.devices.protocols import AXES, DeviceError
from retroscope.motion.controller import MotionError, SoftLimitError
from retroscope.server.bodies import Body, finite
from retroscope.server.clients import Caller, ClientKeys, client_id, current_caller, set_secret_cookie
from retroscope.server.errors import ServerError
from retroscope.server.jobservice import job_active, job_holds_hardware

log = logging.getLogger(__name__)

JOG_DEADMAN_S = 0.5  # a jog expires this long after its last renewal
JOG_CHUNK_S = 0.1  # one coalesced jog move covers this much time
JOG_TICK_S = 0.02  # while a jog runs, the next chunk is looked at this often
WATCH_PERIOD_S = 0.25  # the manual-motion watcher looks at the live view this often
RELEASE_RETRY_S = 5.0  # after a failed look at idle motors (a link down), the next one
MAX_SPEED_UM_S = 20000.0
STILL_MOVING = "the stage is still moving; wait for it or stop it (POST /stage/stop)"


class ManualControl:
    def __init__(self, inst, motion, runner, events, leases, clients: ClientKeys, stage_profile) -> None:
        from retroscope.acquisition.watch import MotionWatcher
        from retroscope.motion.jog import Jogger

        self.inst = inst
        self.motion = motion
        self.runner = runner
        self.leases = leases
        self.clients = clients
        self._stage_profile = stage_profile  # () -> the session's stage profile (it changes on calibration)
        self.events = events
        self.lock = threading.RLock()  # one manual motion command at a time (and no status sync during one)
        self.jogger = Jogger(motion, chunk_s=JOG_CHUNK_S)
        self._jog_deadline = 0.0
        self._jog_owner: str | None = None
        self._jog_last_chunk = 0.0
        self._jog_last_warning: str | None = None
        self._jog_wake = threading.Event()  # set when a jog starts: no polling while nobody jogs
        self._activity = threading.Event()  # set by anything that moves, and by settings changes
        self._release_lock = threading.Lock()  # the last activity and motors_released change together
        self.motors_released = False
        self._last_activity = time.monotonic()
        self._closed = threading.Event()
        self._threads = [threading.Thread(target=self._jog_loop, name="retroscope-jog", daemon=True),
                         threading.Thread(target=self._idle_release_loop, name="retroscope-release", daemon=True)]
        runner.subscribe(self._note_activity)  # a job's events: it moves, or just ended
        events.settings.connect(lambda _: self._activity.set())  # release_after_s may have changed
        for t in self._threads:
            t.start()
        # the camera as a position sensor while the motors are idle: a hand move makes the position unverified
        cam = inst.camera
        self.watcher = MotionWatcher(
            cam, inst.stage, inst.clock, self._on_manual_motion,
            context=lambda: (self.inst.nosepiece.active, cam.mode.name, cam.settings.exposure_ms, cam.settings.gain),
            busy=lambda: job_holds_hardware(self.runner) or self.jogger.velocity_um_s != (0.0, 0.0, 0.0))
        self.watcher.start(WATCH_PERIOD_S)

    def close(self) -> None:
        self._closed.set()
        self._jog_wake.set()
        self._activity.set()
        self.watcher.stop()
        for t in self._threads:
            t.join(2.0)

    # --- who may act ------------------------------------------------------------------------------------
    def check_control(self, client: str) -> None:
        self.leases.check(client)

    def check_idle_for_manual(self, client: str) -> None:
        self.check_control(client)
        job = job_active(self.runner)
        if job is not None:
            raise ServerError(409, f"job {job.id} ({job.kind}) is {job.state.value} and drives the hardware; "
                                   "manual moves wait until it ends (POST /api/v1/stage/stop stops it)")

    def stop_jog_for_job(self) -> None:
        """A job is about to start: the jog ends and a chunk or manual move in flight ends first."""
        with self.lock:
            self.jogger.set_velocity(0, 0, 0)
        try:
            self.inst.stage.wait_until_idle(2.0)
        except DeviceError:
            raise ServerError(409, STILL_MOVING) from None

    # --- the link ---------------------------------------------------------------------------------------
    def link(self) -> dict:
        status = getattr(self.inst.stage, "link_status", None)
        return status() if status is not None else {"state": "connected", "since_s": None}

    def require_link(self) -> None:
        """Moves and jobs while the stage's link is down: 503 naming its state (never a misleading 409)."""
        link = self.link()
        if link["state"] != "connected":
            since = datetime.fromtimestamp(link["since_s"]).strftime("%H:%M:%S") if link.get("since_s") else "?"
            raise ServerError(503, f"the stage's serial link is {link['state']} (since {since}); moves and jobs "
                                   "wait until it is back (the driver keeps reconnecting)")

    # --- status -----------------------------------------------------------------------------------------
    def _estimate_um(self) -> tuple[float, ...]:
        m = self.motion
        return tuple(m._q[a] * m._ups(a) for a in AXES)  # noqa: SLF001  (the estimate as last accounted)

    def stage_status(self) -> dict:
        """Never raises: with the link down, the last known position and the link's state."""
        link = self.link()
        out = None
        if link["state"] == "connected":
            try:
                out = self._stage_status_live()
            except DeviceError as exc:
                link = {**self.link(), "error": str(exc)}
            except Exception as exc:  # noqa: BLE001  (a driver caught mid-drop by another error: /status never fails)
                log.warning("stage status read failed (%s: %s): the last known position is shown", type(exc).__name__,
                            exc, exc_info=True)
                link = {**self.link(), "error": f"{type(exc).__name__}: {exc}"}
        if out is None:
            m = self.motion
            steps = link.get("last_position_steps") or [m._counter[a] for a in AXES]  # noqa: SLF001
            pos = self._estimate_um()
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
        busy = moving or job_holds_hardware(self.runner)
        m = self.motion
        pos = None
        if not busy and self.lock.acquire(blocking=False):
            try:
                if not stage.is_moving():
                    pos = m.position_um()
            finally:
                self.lock.release()
        if pos is None:  # while anything moves, the estimate as last accounted (a sync now would miscount)
            pos = self._estimate_um()
        reasons = [] if m.position_verified else [m.unverified_reason]  # Motion: the one owner of "verified"
        return {"x_um": round(pos[0], 3), "y_um": round(pos[1], 3), "z_um": round(pos[2], 4),
                "x_steps": steps[0], "y_steps": steps[1], "z_steps": steps[2], "moving": moving,
                "position_verified": m.position_verified,
                "unverified_reason": "; ".join(reasons), "motors_released": self.motors_released,
                "watch": self.watcher.state}

    # --- manual motion ----------------------------------------------------------------------------------
    def motion_call(self, fn):
        """A manual motion command: refusals as 4xx; its activity delays the idle release."""
        self._note_activity()
        try:
            return fn()
        except SoftLimitError as exc:
            raise ServerError(422, str(exc)) from None
        except (MotionError, DeviceError) as exc:
            raise ServerError(409, str(exc)) from None

    def _manual_move(self, client: str, fn) -> dict:
        """One manual move: the client may act, the link is up; a move in flight refuses it at once (Motion's
        StageBusyError, a 409: never queued behind it)."""
        self.check_idle_for_manual(client)
        self.require_link()
        self.clear_stop(client)
        with self.lock:
            self.jogger.set_velocity(0, 0, 0)
            rep = self.motion_call(fn)
        return _report(rep)

    def move(self, client: str, x_um, y_um, z_um, relative: bool, compensation: str | None,
             closed_loop: bool | None) -> dict:
        kw = {"mode": compensation, "closed_loop": closed_loop, "wait": bool(closed_loop)}
        if relative:
            return self._manual_move(client, lambda: self.motion.move_by_um(x_um or 0.0, y_um or 0.0, z_um or 0.0,
                                                                            **kw))
        return self._manual_move(client, lambda: self.motion.move_to_um(x_um, y_um, z_um, **kw))

    def move_image(self, client: str, dx_px: float, dy_px: float) -> dict:
        """Bring the point (dx_px, dy_px) from the image centre to the centre: the content moves by −(dx, dy)."""
        w, h = self.inst.camera.resolution
        if abs(dx_px) > w or abs(dy_px) > h:
            raise ServerError(422, f"dx_px, dy_px: ({dx_px:g}, {dy_px:g}) lies outside the {w}×{h} image "
                                   f"(|dx_px| ≤ {w}, |dy_px| ≤ {h})", "dx_px")
        return self._manual_move(client, lambda: self.motion.move_by_px(-dx_px, -dy_px, wait=False))

    def move_z_by(self, client: str, dz_um: float) -> bool:
        """The panel's focus knob: a relative z move, skipped (False) while the stage still moves."""
        if self.inst.stage.is_moving():
            return False
        self.move(client, None, None, dz_um, relative=True, compensation=None, closed_loop=False)
        return True

    def jog(self, client: str, vx: float, vy: float, vz: float) -> dict:
        self.check_idle_for_manual(client)
        if (vx, vy, vz) != (0.0, 0.0, 0.0):
            self.require_link()
            self.clear_stop(client)
        self.jogger.set_velocity(vx, vy, vz)
        self._jog_owner = client
        self._jog_deadline = time.monotonic() + JOG_DEADMAN_S
        self._jog_wake.set()
        return {"vx_um_s": vx, "vy_um_s": vy, "vz_um_s": vz, "expires_s": JOG_DEADMAN_S}

    def jog_release(self, client: str) -> None:
        """The jogging client went away: its jog ends now."""
        if self._jog_owner == client and self.jogger.velocity_um_s != (0.0, 0.0, 0.0):
            self.jogger.set_velocity(0, 0, 0)
            log.info("jog stopped: its client disconnected")

    def _jog_loop(self) -> None:
        while not self._closed.is_set():
            if self.jogger.velocity_um_s == (0.0, 0.0, 0.0):
                self._jog_wake.wait()  # until a jog starts (or the server closes)
                self._jog_wake.clear()
                continue
            if self._closed.wait(JOG_TICK_S):
                return
            now = time.monotonic()
            if now > self._jog_deadline:
                self.jogger.set_velocity(0, 0, 0)  # dead-man: the chunk in flight (≤ JOG_CHUNK_S) ends the jog
                continue
            if now - self._jog_last_chunk < JOG_CHUNK_S or job_holds_hardware(self.runner):
                continue
            if not self.lock.acquire(timeout=0.05):
                continue
            try:
                if self.jogger.tick():
                    self._note_activity()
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
                self.lock.release()

    # --- the emergency stop -----------------------------------------------------------------------------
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

    def clear_stop(self, client: str) -> None:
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
        with self.lock:
            self.motion.manual_motion(ev.reason)
        self.events.position_unverified.emit({"reason": ev.reason})

    def confirm_position(self, client: str) -> dict:
        """The operator vouches for the position as it stands (e.g. the hand move was put back); what was stored
        before a doubted position is flagged (the frame may have shifted by the hand move)."""
        self.check_idle_for_manual(client)
        with self.lock:
            self.motion.keep_position()
        self.watcher.reset()
        return self.stage_status()

    # --- idle motors ------------------------------------------------------------------------------------
    def _note_activity(self, *_) -> None:
        """Something moved or will (a manual motion call, a jog chunk, a job's event): the idle time starts
        again, and the coils are energised by the next move."""
        with self._release_lock:
            self._last_activity = time.monotonic()
            self.motors_released = False
        self._activity.set()

    def _idle_release_loop(self) -> None:
        """28BYJ-48s get hot holding: release the coils after `motion.release_after_s` of idleness (position and
        slack are kept; the next move re-energises them). Woken by activity and settings events: the controller
        is asked once, when the time is up, never polled meanwhile."""
        while not self._closed.is_set():
            try:
                after = float(getattr(self._stage_profile().motion, "release_after_s", 0.0) or 0.0)
                due = self._last_activity + after - time.monotonic()
                if after <= 0 or self.motors_released or due > 0:
                    # until the time is up, or activity, or the settings change (release_after_s may have)
                    self._activity.wait(due if after > 0 and not self.motors_released else None)
                    self._activity.clear()
                    continue
                if job_active(self.runner) is not None or self.jogger.velocity_um_s != (0.0, 0.0, 0.0) \
                        or self.inst.stage.is_moving():
                    self._note_activity()
                    continue
                with self.lock, self._release_lock:  # no activity between the last look and the release
                    if self._last_activity + after > time.monotonic():
                        continue
                    self.motion.release()
                    self.motors_released = True
                log.info("motors released after %.0f s idle (position and slack kept)", after)
            except Exception:
                log.exception("idle release")
                self._closed.wait(RELEASE_RETRY_S)


def _report(rep) -> dict:
    return {"requested_um": list(rep.requested_um), "mode": rep.mode, "closed_loop": rep.closed_loop,
            "commands": [list(c) for c in rep.commands], "converged": rep.converged,
            "residual_um": None if rep.residual_um is None else list(rep.residual_um)}


# --- routes ------------------------------------------------------------------------------------------------



class MoveBody(Body):
    x_um: Optional[float] = Field(None, ge=-1e6, le=1e6)
    y_um: Optional[float] = Field(None, ge=-1e6, le=1e6)
    z_um: Optional[float] = Field(None, ge=-1e6, le=1e6)
    relative: bool = True
    compensation: Optional[Literal["raw", "sign", "overshoot", "slack_state"]] = None
    closed_loop: Optional[bool] = None

    _f = field_validator("x_um", "y_um", "z_um")(lambda cls, v: finite(v))


class MoveImageBody(Body):
    dx_px: float = Field(..., ge=-1e5, le=1e5)
    dy_px: float = Field(..., ge=-1e5, le=1e5)

    _f = field_validator("dx_px", "dy_px")(lambda cls, v: finite(v))


class JogBody(Body):
    vx_um_s: float = Field(0.0, ge=-MAX_SPEED_UM_S, le=MAX_SPEED_UM_S)
    vy_um_s: float = Field(0.0, ge=-MAX_SPEED_UM_S, le=MAX_SPEED_UM_S)
    vz_um_s: float = Field(0.0, ge=-MAX_SPEED_UM_S, le=MAX_SPEED_UM_S)

    _f = field_validator("vx_um_s", "vy_um_s", "vz_um_s")(lambda cls, v: finite(v))


class LeaseBody(Body):
    name: Optional[str] = Field(None, min_length=1, max_length=100)
    take_over: bool = False


def control_router(control: ManualControl) -> APIRouter:
    api = APIRouter(prefix="/api/v1")
    clients, leases = control.clients, control.leases

    @api.post("/stage/move")
    def stage_move(body: MoveBody, client: str = Depends(client_id)):
        if body.x_um is None and body.y_um is None and body.z_um is None:
            raise ServerError(422, "x_um, y_um, z_um: give at least one", "x_um")
        return control.move(client, body.x_um, body.y_um, body.z_um, body.relative, body.compensation,
                            body.closed_loop)

    @api.post("/stage/move_image")
    def stage_move_image(body: MoveImageBody, client: str = Depends(client_id)):
        return control.move_image(client, body.dx_px, body.dy_px)

    @api.post("/stage/jog")
    def stage_jog(body: JogBody, client: str = Depends(client_id)):
        return control.jog(client, body.vx_um_s, body.vy_um_s, body.vz_um_s)

    @api.post("/stage/confirm_position")
    def stage_confirm_position(client: str = Depends(client_id)):
        """The operator vouches for the position (after a hand move was put back): absolute moves work again."""
        return control.confirm_position(client)

    @api.post("/stage/stop")
    async def stage_stop(request: Request):
        # async: runs on the event loop at once, never behind the thread pool that blocking routes use; any
        # client may stop (a bad secret too), logged with who it is
        out = control.emergency_stop(by=clients.caller(request, strict=False).who())
        return out if out["acknowledged"] else JSONResponse(out, status_code=503)  # never a success not had

    # --- the client handshake and the lease (retroscope.server.clients, retroscope.server.lease) ------------
    def _secret_for(caller: Caller, response: Response) -> tuple[str, str | None]:
        """The caller's public id; an anonymous caller is issued a secret first (returned, and set as cookie)."""
        if not caller.anonymous:
            return caller.id, None
        secret = clients.issue()
        set_secret_cookie(response, secret)
        return ClientKeys.public_id(secret), secret

    @api.post("/client")
    def client_post(response: Response, caller: Caller = Depends(current_caller)):
        """First contact: a client without a secret is issued one (HttpOnly cookie, and `secret` here for API
        clients, to send back as `X-Client-Secret`); `client` is its public id (never a credential)."""
        cid, secret = _secret_for(caller, response)
        return {"client": cid, "secret": secret, "issued": secret is not None, "header": "X-Client-Secret",
                "lease": leases.lease}

    @api.get("/lease")
    def lease_get():
        return {"lease": leases.lease}

    @api.post("/lease")
    def lease_post(response: Response, body: LeaseBody | None = None, caller: Caller = Depends(current_caller)):
        """Take the lease; a client without a secret is issued one (`secret`, and the cookie) and holds it."""
        body = body or LeaseBody()
        cid, secret = _secret_for(caller, response)
        out: dict[str, Any] = {"lease": leases.take(cid, body.name or caller.label, body.take_over), "client": cid}
        if secret is not None:
            out["secret"] = secret
        return out

    @api.delete("/lease")
    def lease_delete(client: str = Depends(client_id)):
        leases.release(client)
        return {"lease": leases.lease}

    return api
