"""The instrument's settings as the server serves them: objectives (profiles, the active one, the optics a job
needs from them), motion settings (compensation, limits, speed, idle release), camera settings, the live focus
score, storage and the network. Changes are validated as a whole (422 naming the field), saved in the profile
store and in use at once. `settings_router` holds the routes."""

from __future__ import annotations

import logging
import math
import shutil
from typing import Any, Literal, Optional

from fastapi import APIRouter, Depends, Request
from pydantic import Field, field_validator

from retroscope.devices.protocols import AXES, CameraLockedError
from retroscope.server.bodies import Body, finite
from retroscope.server.clients import client_id
from retroscope.server.errors import ServerError
from retroscope.server.guard import is_loopback_bind, objective_error

log = logging.getLogger(__name__)

COMPENSATIONS = ["raw", "sign", "overshoot", "slack_state"]


class SettingsService:
    def __init__(self, inst, session, control, events, stream, *, paths, host: str, token: str | None) -> None:
        self.inst = inst
        self.session = session
        self._control = control
        self._events = events
        self._stream = stream
        self._paths = paths  # data_dir, library_root, config_dir, library
        self.host = host
        self.token = token
        self.objective_watch = None  # the objective-change watcher (hardware with detect_changes)
        self._apply_stored_step_delay()

    # --- optics of the active objective -----------------------------------------------------------------
    def objective_profile(self, name: str):
        return self.session.objective_profile(name)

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

    def view_matrix(self, objective_profile):
        """A of an objective for the camera mode in use (scaled from another mode's when needed), or None."""
        from retroscope.motion.controller import matrix_for_mode

        modes = {m.name: (m.width, m.height) for m in self.inst.camera.modes}
        return matrix_for_mode(objective_profile, self.inst.camera.mode.name, modes)

    def field_of_view_um(self) -> float | None:
        """Width of the field of view in µm (µm/px × image width), None before a pixel-scale calibration."""
        try:
            return self.um_per_px() * self.inst.camera.resolution[0]
        except ServerError:
            return None

    def dof_um(self) -> float:
        return self.objective_profile(self.inst.nosepiece.active).dof_um

    def objective_scales(self) -> dict[str, float]:
        """µm/px in the current camera mode of every objective that has one (calibrated or nominal)."""
        out = {}
        mode = self.inst.camera.mode.name
        for name in self.inst.nosepiece.names:
            upp = self.objective_profile(name).um_per_px
            if mode in upp:
                out[name] = float(upp[mode])
        return out

    # --- objectives -------------------------------------------------------------------------------------
    def objectives(self) -> dict:
        items = []
        for name in self.inst.nosepiece.names:
            p = self.objective_profile(name)
            items.append({**p.model_dump(mode="json", exclude={"calibration"}), "dof_um": p.dof_um,
                          "source": self.session.objective_source(name), "active": name == self.inst.nosepiece.active,
                          "calibrated": sorted(p.calibration)})
        return {"active": self.inst.nosepiece.active, "items": items}

    def _known_objective(self, name: str) -> None:
        if name not in self.inst.nosepiece.names:
            raise ServerError(404, f"name: objective {name!r} is not one of {self.inst.nosepiece.names}", "name")

    def update_objective(self, client: str, name: str, changes: dict) -> dict:
        from pydantic import ValidationError

        from retroscope.motion.profiles import ObjectiveProfile, ProfileError

        self._control.check_control(client)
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
            self.session.store.save_objective(prof)
        except ProfileError as exc:
            raise ServerError(409, str(exc)) from None
        if name == self.inst.nosepiece.active:
            with self._control.lock:
                self._control.motion.objective = prof
        return self.objectives()

    def set_active_objective(self, client: str, name: str) -> dict:
        control = self._control
        control.check_idle_for_manual(client)
        self._known_objective(name)
        with control.lock:
            self.inst.nosepiece.set_active(name)
            prof = self.objective_profile(name)
            control.motion_call(lambda: control.motion.change_objective(prof))  # its parfocal/parcentric offsets
        if self.objective_watch is not None:
            self.objective_watch.clear()
        self._events.objective.emit({"objective": name})
        return {"active": name}

    def next_objective(self, client: str) -> dict:
        names = self.inst.nosepiece.names
        return self.set_active_objective(client, names[(names.index(self.inst.nosepiece.active) + 1) % len(names)])

    # --- motion settings --------------------------------------------------------------------------------
    def motion_settings(self) -> dict:
        """The stage profile's motion defaults and soft limits (editable), its calibrated mechanics (read-only),
        and the controller's step delay."""
        prof = self.session.stage_profile
        lim = prof.limits
        return {"compensation": prof.motion.compensation, "closed_loop": prof.motion.closed_loop,
                "tolerance_um": prof.motion.tolerance_um, "release_after_s": prof.motion.release_after_s,
                "limits": {"x_um": list(lim.x_um), "y_um": list(lim.y_um), "z_min_um": lim.z_min_um},
                "step_delay_us": getattr(self.inst.stage, "step_delay_us", None),
                "step_delay_settable": hasattr(self.inst.stage, "set_step_delay_us"),
                "axes": {a: {"um_per_step": prof.axis(a).um_per_step, "backlash_steps": prof.axis(a).backlash_steps,
                             "calibrated": sorted(prof.axis(a).calibration)} for a in AXES},
                "compensations": COMPENSATIONS}

    def set_motion_settings(self, client: str, changes: dict) -> dict:
        """Change the stage profile's motion defaults, soft limits and the step delay; validated as a whole
        (422 naming the field), saved, and in use at once. Refused while a job drives the hardware."""
        from pydantic import ValidationError

        from retroscope.motion.profiles import ProfileError, StageProfile

        control = self._control
        control.check_idle_for_manual(client)
        changes = dict(changes)
        delay = changes.pop("step_delay_us", None)
        limits = changes.pop("limits", None) or {}
        if delay is not None and not hasattr(self.inst.stage, "set_step_delay_us"):
            raise ServerError(422, "step_delay_us: this stage controller has no settable step delay",
                              "step_delay_us")
        cur = self.session.stage_profile.model_dump(mode="json")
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
        with control.lock:
            if self.inst.stage.is_moving():
                raise ServerError(409, "the stage is moving; change the settings when it stands still")
            try:
                self.session.store.save_stage(prof)
            except ProfileError as exc:
                raise ServerError(409, str(exc)) from None
            control.motion.adopt_profile(prof)  # a new µm/step re-expresses the stored positions
            if delay is not None:
                control.motion_call(lambda: self.inst.stage.set_step_delay_us(delay))
        self._events.settings.emit({"what": "motion"})
        return self.motion_settings()

    def _apply_stored_step_delay(self) -> None:
        delay = self.session.stage_profile.motion.step_delay_us
        if delay is not None and hasattr(self.inst.stage, "set_step_delay_us"):
            try:
                self.inst.stage.set_step_delay_us(delay)
            except Exception as exc:  # noqa: BLE001  (the board's own delay stays; say so)
                log.warning("step delay %s µs from the stage profile not applied: %s", delay, exc)

    # --- camera -----------------------------------------------------------------------------------------
    def live_focus(self) -> dict:
        """The focus score of the live view's newest frame (`FrameBroadcaster.focus`: cheap, no full frame)."""
        return self._stream.focus()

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
        # the objective's pixel scale scaled from another's measured one (the offsets calibration): not nominal
        derived = prof.derived_from if prof.derived_from in self.inst.nosepiece.names else None
        return {"um_per_px_calibrated": upp_calibrated, "um_per_px_derived_from": None if upp_calibrated else derived,
                "mode": cam.mode.name,
                "modes": [{"name": m.name, "width": m.width, "height": m.height, "fps": m.fps} for m in cam.modes],
                "width": w, "height": h, "exposure_ms": s.exposure_ms, "gain": s.gain,
                "white_balance": list(s.white_balance), "locked_by": cam.locked_by, "um_per_px": upp,
                "stream_fps": self._stream.fps or cam.mode.fps}

    def set_camera_settings(self, client: str, changes: dict) -> dict:
        self._control.check_control(client)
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

    # --- storage, network -------------------------------------------------------------------------------
    def storage_info(self) -> dict:
        p = self._paths
        du = shutil.disk_usage(p.library_root)
        return {"data_dir": str(p.data_dir), "library": str(p.library_root), "config_dir": str(p.config_dir),
                "free_bytes": du.free, "total_bytes": du.total, "captures": p.library.catalog.count()}

    def server_info(self, client_host: str | None) -> dict:
        """Whether a token is required; the token itself only to a client on this machine (the touchscreen)."""
        local = client_host is not None and is_loopback_bind(client_host)
        return {"host": self.host, "token_required": self.token is not None, "client_is_local": local,
                "token": self.token if (local and self.token is not None) else None}


# --- routes ------------------------------------------------------------------------------------------------



class ActiveObjectiveBody(Body):
    name: str = Field(..., min_length=1, max_length=100)


class CameraSettingsBody(Body):
    exposure_ms: Optional[float] = None
    gain: Optional[float] = None
    white_balance: Optional[tuple[float, float, float]] = None
    mode: Optional[str] = Field(None, min_length=1, max_length=50)

    _f = field_validator("exposure_ms", "gain")(lambda cls, v: finite(v))


class LimitsBody(Body):
    x_um: Optional[tuple[float, float]] = Field(None, description="[low, high] µm")
    y_um: Optional[tuple[float, float]] = Field(None, description="[low, high] µm")
    z_min_um: Optional[float] = Field(None, ge=-1e6, le=1e6, description="collision side: the lowest z (µm)")

    _f = field_validator("z_min_um")(lambda cls, v: finite(v))

    @field_validator("x_um", "y_um")
    @classmethod
    def _finite_pair(cls, v):
        if v is not None and not all(math.isfinite(c) and abs(c) <= 1e6 for c in v):
            raise ValueError("must be two finite numbers within ±1e6 µm")
        return v


class MotionSettingsBody(Body):
    compensation: Optional[Literal["raw", "sign", "overshoot", "slack_state"]] = None
    closed_loop: Optional[bool] = None
    tolerance_um: Optional[float] = Field(None, gt=0, le=1000)
    limits: Optional[LimitsBody] = None
    step_delay_us: Optional[int] = Field(None, ge=500, le=100_000, description="µs per motor step (speed)")
    release_after_s: Optional[float] = Field(None, ge=0, le=86_400,
                                             description="idle time before the motor coils are released (0: never)")

    _f = field_validator("tolerance_um", "release_after_s")(lambda cls, v: finite(v))


def settings_router(settings: SettingsService) -> APIRouter:
    api = APIRouter(prefix="/api/v1")

    @api.get("/objectives")
    def objectives():
        return settings.objectives()

    @api.put("/objectives/{name}")
    def objective_put(name: str, body: dict[str, Any], client: str = Depends(client_id)):
        return settings.update_objective(client, name, body)

    @api.post("/objectives/active")
    def objective_active(body: ActiveObjectiveBody, client: str = Depends(client_id)):
        return settings.set_active_objective(client, body.name)

    @api.get("/motion/settings")
    def motion_settings():
        return settings.motion_settings()

    @api.put("/motion/settings")
    def motion_settings_put(body: MotionSettingsBody, client: str = Depends(client_id)):
        changes = body.model_dump(exclude_unset=True, exclude_none=True)
        if body.limits is not None:
            changes["limits"] = body.limits.model_dump(exclude_unset=True)  # z_min_um: null removes the bound
        if not changes:
            raise ServerError(422, "body: give at least one of compensation, closed_loop, tolerance_um, limits, "
                                   "step_delay_us, release_after_s", "body")
        return settings.set_motion_settings(client, changes)

    @api.get("/camera/focus")
    def camera_focus():
        return settings.live_focus()

    @api.get("/camera/settings")
    def camera_settings():
        return settings.camera_settings()

    @api.put("/camera/settings")
    def camera_settings_put(body: CameraSettingsBody, client: str = Depends(client_id)):
        return settings.set_camera_settings(client, body.model_dump(exclude_none=True))

    @api.get("/storage")
    def storage():
        return settings.storage_info()

    @api.get("/server")
    def server_info(request: Request):
        return settings.server_info(request.client.host if request.client else None)

    return api
