"""The control panel: joystick → jog, encoder → focus steps, buttons → actions.

It decides nothing about motion itself: the joystick's velocity goes to a `jog(vx, vy, vz)` callable (the
server's jog with its dead-man, over the motion layer's `Jogger`), each encoder detent becomes a relative z
move of `step_dof` × the objective's DOF through `move_z(dz_um)`, and buttons call the actions the server
gives (snapshot, autofocus, emergency stop, next objective). The emergency stop runs on gpiozero's own
thread the moment the button closes; the other actions run on the panel's thread.

A device that fails (a loose joystick wire, an I2C error) is reported in `status()` and the log once, and
retried every `retry_s`; the rest of the panel keeps working.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Callable

from retroscope.devices.protocols import DeviceError
from retroscope.instrument_config import EncoderConfig, JoystickConfig
from retroscope.inputs.joystick import JoystickMapper

log = logging.getLogger(__name__)


class InputController:
    def __init__(self, *, jog: Callable[[float, float, float], None], move_z: Callable[[float], bool],
                 field_of_view_um: Callable[[], float | None], dof_um: Callable[[], float],
                 actions: dict[str, Callable[[], object]], joystick=None, joystick_cfg: JoystickConfig | None = None,
                 mapper: JoystickMapper | None = None, encoder=None, encoder_cfg: EncoderConfig | None = None,
                 buttons=None, poll_hz: float = 20.0, retry_s: float = 2.0) -> None:
        self.jog = jog
        self.move_z = move_z
        self.field_of_view_um = field_of_view_um
        self.dof_um = dof_um
        self.actions = dict(actions)
        self.joystick = joystick
        self.joystick_cfg = joystick_cfg
        self.mapper = mapper
        self.encoder = encoder
        self.encoder_cfg = encoder_cfg or EncoderConfig()
        self.buttons = buttons
        self.period_s = 1.0 / poll_hz
        self.retry_s = retry_s
        self._jogging = False
        self._z_pending = 0
        self._queue: queue.Queue[str] = queue.Queue()
        self._errors: dict[str, str] = {}
        self._retry_at: dict[str, float] = {}
        self.last_velocity = (0.0, 0.0)
        self.last_action: dict | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if buttons is not None:
            buttons.on_press = self._pressed

    # --- buttons --------------------------------------------------------------------------------------------
    def _pressed(self, action: str) -> None:
        if action == "emergency_stop":  # at once, on the GPIO callback thread: nothing queues in front of it
            self._run_action(action)
        else:
            self._queue.put(action)

    def _run_action(self, action: str) -> None:
        fn = self.actions.get(action)
        if fn is None:
            log.warning("button %s: no action configured", action)
            return
        try:
            result = fn()
            self.last_action = {"action": action, "ok": True, "result": result, "time_s": time.time()}
        except Exception as exc:  # a refused action (a job running, a lease) is reported, never fatal
            self.last_action = {"action": action, "ok": False, "error": str(exc), "time_s": time.time()}
            log.warning("button %s: %s", action, exc)

    # --- one step of the loop --------------------------------------------------------------------------------
    def _fail(self, what: str, exc: Exception) -> None:
        if self._errors.get(what) != str(exc):
            log.warning("%s: %s (retrying every %g s)", what, exc, self.retry_s)
        self._errors[what] = str(exc)
        self._retry_at[what] = time.monotonic() + self.retry_s

    def _ok(self, what: str) -> None:
        if what in self._errors:
            log.info("%s: working again", what)
            del self._errors[what]

    def _due(self, what: str) -> bool:
        return time.monotonic() >= self._retry_at.get(what, 0.0)

    def poll(self) -> None:
        while True:
            try:
                self._run_action(self._queue.get_nowait())
            except queue.Empty:
                break
        if self.joystick is not None and self.mapper is not None and self._due("joystick"):
            try:
                vx, vy = self.mapper.velocity_um_s(*self.joystick.read_volts(), self.field_of_view_um())
                self._ok("joystick")
            except DeviceError as exc:
                vx = vy = 0.0
                self._fail("joystick", exc)
            self.last_velocity = (vx, vy)
            if vx or vy or self._jogging:
                try:
                    self.jog(vx, vy, 0.0)  # renewed every poll while deflected: the server's dead-man holds
                    self._jogging = bool(vx or vy)
                    self._ok("jog")
                except Exception as exc:
                    self._jogging = False
                    self._fail("jog", exc)
        if self.encoder is not None:
            self._z_pending += self.encoder.take()
            if self._z_pending:
                dz = self._z_pending * self.encoder_cfg.step_dof * self.dof_um()
                try:
                    if self.move_z(dz):  # False: the stage is busy, the detents wait for the next poll
                        self._z_pending = 0
                    self._ok("focus")
                except Exception as exc:
                    self._z_pending = 0  # a refused focus move is dropped, not replayed later
                    self._fail("focus", exc)

    def status(self) -> dict:
        return {"joystick": None if self.joystick is None else
                {"velocity_um_s": [round(v, 2) for v in self.last_velocity], "error": self._errors.get("joystick")},
                "encoder": None if self.encoder is None else {"pending_detents": self._z_pending,
                                                              "error": self._errors.get("focus")},
                "buttons": None if self.buttons is None else {"mapping": self.buttons.mapping,
                                                              "presses": dict(self.buttons.presses)},
                "last_action": self.last_action, "errors": dict(self._errors)}

    # --- thread ---------------------------------------------------------------------------------------------
    def start(self) -> "InputController":
        self._thread = threading.Thread(target=self._run, name="retroscope-panel", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.poll()
            except Exception:
                log.exception("control panel")

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
