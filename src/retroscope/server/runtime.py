"""The server's composition for one run: the instrument session and the services the routes call, each one job.

- `ManualControl` (`server/control.py`): the lease, moves, jogs, the emergency stop, position integrity, idle motors;
- `SettingsService` (`server/settings.py`): objectives, motion and camera settings, storage, network;
- `JobService` (`server/jobservice.py`): submitting, finishing and cancelling jobs, their events;
- `CaptureService`, `ReportService`, `SimService`, the live view (`FrameBroadcaster`), the events
  (`InstrumentEvents`, the WebSocket fan-out `EventHub`, `StatusBroadcaster`), the instrument's own panel.

`ServerRuntime` builds them, answers `/status` (a view across them) and closes them. Missing hardware fails with a
`ServerError` naming the device, never a fallback to the sim.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

from retroscope.acquisition import JobRunner
from retroscope.atomic import remove_stale_temps
from retroscope.devices.protocols import DeviceError
from retroscope.server.captures import CaptureService
from retroscope.server.clients import ClientKeys, load_or_create_secret
from retroscope.server.control import ManualControl
from retroscope.server.errors import ServerError
from retroscope.server.events import EventHub, EventLogHandler, InstrumentEvents, StatusBroadcaster
from retroscope.server.jobservice import JobService, running_job
from retroscope.server.jobsetup import JobSetup
from retroscope.server.lease import LeaseService
from retroscope.server.reports import ReportService
from retroscope.server.settings import SettingsService
from retroscope.server.sim import SimService
from retroscope.server.stream import FrameBroadcaster

log = logging.getLogger(__name__)

PANEL = "panel"  # the client id of the instrument's own joystick, focus knob and buttons

__all__ = ["ServerRuntime", "ServerError", "build_runtime", "is_loopback", "load_or_create_token", "sim_run_dir"]


class ServerRuntime:
    def __init__(self, inst, *, config_dir: Path, data_dir: Path, stream_fps: float | None = None,
                 objective_profiles: dict | None = None, stage_profile=None, host: str = "127.0.0.1",
                 token: str | None = None) -> None:
        from retroscope.instrument import open_session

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
        self.motion = self.session.motion
        self.events = InstrumentEvents()
        self.hub = EventHub()  # the WebSocket clients: one subscriber of the events
        self.hub.subscribe(self.events)
        self.clients = ClientKeys(self.config_dir)  # who is asking: secrets and public ids
        self.leases = LeaseService(self.config_dir, self.events)  # the control lease, bound to a secret
        self.runner = JobRunner(inst, clock=inst.clock)
        self.stream = FrameBroadcaster(inst.camera, inst.clock, fps=stream_fps)
        self.panel = self.power = None
        self._closed = False
        self.control = ManualControl(inst, self.motion, self.runner, self.events, self.leases, self.clients,
                                     lambda: self.session.stage_profile)
        self.settings = SettingsService(inst, self.session, self.control, self.events, self.stream, paths=self,
                                        host=host, token=token)
        self.job_setup = JobSetup(self)
        self.jobs = JobService(self.runner, self.control, self.job_setup, self.events, data_dir=self.data_dir,
                               config_dir=self.config_dir)
        self.gallery = CaptureService(self.library, self.events, self.control.check_control)  # captures
        self.reports = ReportService(self.store)  # calibration reports
        self.sim = SimService(inst, self.control)  # the virtual microscope's own routes
        self._log_handler = EventLogHandler(self.events)
        logging.getLogger("retroscope").addHandler(self._log_handler)
        self.broadcaster = StatusBroadcaster(self.events, self.hub, self.control.stage_status, self.camera_health,
                                             lambda: self.inst.nosepiece.active)
        try:
            self._start_panel()
        except BaseException:
            self.close()
            raise

    def _start_panel(self) -> None:
        """The instrument's own joystick, focus knob, buttons and power sensor (hardware only)."""
        from retroscope.inputs.panel import build_panel, build_power_monitor

        control, settings = self.control, self.settings
        self.power = build_power_monitor(self.inst)
        if self.power is not None:
            self.power.poll()
            self.power.start()
        self.panel = build_panel(
            self.inst, self.config_dir, jog=lambda vx, vy, vz: control.jog(PANEL, vx, vy, vz),
            move_z=lambda dz_um: control.move_z_by(PANEL, dz_um), field_of_view_um=settings.field_of_view_um,
            dof_um=settings.dof_um, actions={"snapshot": lambda: self.jobs.submit(PANEL, "snapshot", {}),
                                             "autofocus": lambda: self.jobs.submit(PANEL, "autofocus", {}),
                                             "emergency_stop": control.emergency_stop,
                                             "objective_next": lambda: settings.next_objective(PANEL)})
        if self.panel is not None:
            self.panel.start()
        hw = self.inst.hardware
        if hw is not None and hw.nosepiece.detect_changes:
            from retroscope.inputs.objective_watch import ObjectiveChangeWatcher

            settings.objective_watch = ObjectiveChangeWatcher(
                settings.objective_scales, lambda: self.inst.nosepiece.active,
                on_suggest=self.events.objective_suggestion.emit).start(self.inst.camera)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.control.close()
        self.broadcaster.close()
        logging.getLogger("retroscope").removeHandler(self._log_handler)
        for part in (self.panel, self.power, self.settings.objective_watch):
            if part is not None:
                part.close()
        try:
            self.runner.shutdown(5.0)
        except Exception:
            log.exception("job runner shutdown")
        self.stream.close()
        self.inst.close()  # the session (its library) first, then the drivers

    # --- the session's profiles (what jobs and benches read) ---------------------------------------------
    @property
    def stage_profile(self):
        return self.session.stage_profile

    def objective_profile(self, name: str):
        return self.session.objective_profile(name)

    # --- status: a view across the services ---------------------------------------------------------------
    def camera_health(self) -> dict:
        h = self.inst.camera.health
        return {"state": h.state, "message": h.message, "since_s": h.since_s, "reconnects": h.reconnects,
                "frames": h.frames}

    def status(self) -> dict:
        job = running_job(self.runner)
        out = {"mode": self.mode, "stage": self.control.stage_status(), "objective": self.inst.nosepiece.active,
               "job": None if job is None else {"id": job.id, "kind": job.kind, "state": job.state.value,
                                                "progress": job.progress, "message": job.message},
               "lease": self.leases.lease, "camera": self.camera_health()}
        if self.inst.stills is not None:
            h = self.inst.stills.health
            out["stills"] = {"state": h.state, "message": h.message}
        if self.power is not None:
            out["power"] = self.power.status()
        if self.panel is not None:
            out["inputs"] = self.panel.status()
        if self.settings.objective_watch is not None:
            out["objective_suggestion"] = self.settings.objective_watch.suggestion
        return out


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
    return load_or_create_secret(Path(config_dir) / "server-token")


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
