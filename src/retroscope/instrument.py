"""The composition root: builds the instrument from configuration, real drivers or the virtual microscope,
and the one session of a run over it (`open_session`: the one `Motion`, profile store and capture library).

Nothing else in RetroScope asks whether it is simulated, and nothing else constructs a `Motion`: the server,
the CLI, the jobs and the benchmarks all receive the session's. Ground truth is reached only through
`Instrument.sim` (tests, benchmarks and the sim-only server endpoint).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from retroscope.devices.protocols import Camera, Endstop, Illumination, Stage

if TYPE_CHECKING:
    from retroscope.instrument_config import HardwareConfig
    from retroscope.motion.controller import FrameChange, Motion
    from retroscope.motion.profiles import ObjectiveProfile, ProfileStore, StageProfile
    from retroscope.sim.clock import Clock
    from retroscope.sim.config import SimConfig
    from retroscope.sim.microscope import VirtualMicroscope

log = logging.getLogger(__name__)

class Nosepiece:
    """The objective in use. On a vintage microscope it is turned by hand; the software is told."""

    def __init__(self, names: list[str], active: str, on_change=None, na: dict[str, float] | None = None) -> None:
        if active not in names:
            raise ValueError(f"objective {active!r} is not one of {names}")
        self.names = list(names)
        self._active = active
        self._on_change = on_change
        self.na = dict(na or {})  # numerical aperture per objective, where known

    def dof_um(self, name: str | None = None) -> float:
        """Depth of field of an objective (default: the active one): 0.55 µm / NA²."""
        name = name or self._active
        if name not in self.na:
            raise ValueError(f"objective {name!r}: NA unknown (known for {sorted(self.na)})")
        return 0.55 / self.na[name] ** 2

    @property
    def active(self) -> str:
        return self._active

    def set_active(self, name: str) -> None:
        if name not in self.names:
            raise ValueError(f"objective: {name!r} is not one of {self.names}")
        self._active = name
        if self._on_change is not None:
            self._on_change(name)


@dataclass
class Instrument:
    mode: Literal["sim", "hardware"]
    stage: Stage
    camera: Camera
    nosepiece: Nosepiece
    endstop: Endstop | None = None
    illumination: Illumination | None = None
    sim: "VirtualMicroscope | None" = None
    clock: Any = None  # what frame timestamps and stage times are on (`now()`); the virtual clock in sim
    motion: Any = None  # retroscope.motion.Motion over `stage`, when a stage profile is configured
    stills: Camera | None = None  # full-resolution stills (a DSLR over gphoto2) beside the live `camera`
    joystick: Any = None  # retroscope.inputs.joystick.AdcJoystick (volts of both axes)
    encoder: Any = None  # retroscope.devices.gpio.FocusEncoder
    buttons: Any = None  # retroscope.devices.gpio.ButtonPanel
    power_sensor: Any = None  # retroscope.devices.ina219.INA219 on the motor supply
    hardware: "HardwareConfig | None" = None  # the configuration the hardware was built from
    session: "Session | None" = None  # the run's one session over this instrument (`open_session`)
    closers: list = field(default_factory=list)  # called in order by close(): drivers, then emulators

    def close(self) -> None:
        for closer in self.closers:
            closer()
        self.closers = []


class Session:
    """One instrument session: the instrument and the one `Motion` (position, slack, "verified"), profile
    store and capture library every job, route and verb of the run shares. Built by `open_session` only."""

    def __init__(self, instrument: Instrument, store: "ProfileStore", motion: "Motion",
                 nominal_objectives: "dict[str, ObjectiveProfile] | None" = None,
                 library_root: Path | None = None) -> None:
        self.instrument = instrument
        self.store = store
        self.motion = motion
        # what a user knows before calibrating, for objectives without a stored profile (e.g. the simulator's)
        self.nominal_objectives = dict(nominal_objectives or {})
        self.library_root = library_root
        self._library: Any = None

    @property
    def config_dir(self) -> Path:
        return self.store.root

    @property
    def stage_profile(self) -> "StageProfile":
        return self.motion.profile

    @property
    def library(self):
        """The capture library (opened on first use; None when the session has no library root)."""
        if self._library is None and self.library_root is not None:
            from retroscope.storage import CaptureLibrary

            self._library = CaptureLibrary(self.library_root)
        return self._library

    def objective_profile(self, name: str) -> "ObjectiveProfile":
        """The stored profile of an objective; where none is stored, the nominal one or an uncalibrated one."""
        if self.store.has_objective(name) or name not in self.nominal_objectives:
            return self.store.load_objective(name)
        return self.nominal_objectives[name]

    def objective_source(self, name: str) -> str:
        if self.store.has_objective(name):
            return "profile"
        return "sim-nominal" if name in self.nominal_objectives else "default"

    def reload_profiles(self) -> None:
        """The stored profiles changed (a calibration): the motion layer takes them up, slack and position kept."""
        if self.store.stage_path.exists():
            self.motion.adopt_profile(self.store.load_stage())
        self.motion.objective = self.objective_profile(self.instrument.nosepiece.active)

    def reexpress_captures(self, change: "FrameChange") -> None:
        """The stage's frame changed: the stored captures' positions follow it (or are flagged where they cannot),
        so "Go to position" goes where each was taken."""
        lib = self.library
        if lib is None:
            return
        if change.uncertain:
            n = lib.catalog.flag_positions(change.reason)
        else:
            n = lib.catalog.reexpress_positions(change.scale, change.offset_um)
        log.info("frame change (%s): %d stored capture positions %s", change.reason, n,
                 "flagged" if change.uncertain else "re-expressed")

    def close(self) -> None:
        if self._library is not None:
            self._library.close()
            self._library = None


def open_session(inst: Instrument, *, config_dir: str | Path | None = None,
                 stage_profile: "StageProfile | None" = None, objective: "ObjectiveProfile | None" = None,
                 nominal_objectives: "dict[str, ObjectiveProfile] | None" = None,
                 library_root: str | Path | None = None, camera: Camera | None = None) -> Session:
    """The session of a run over `inst`: its one `Motion` on `stage_profile` (default: the stored one) with
    `objective` (default: the active objective's profile), seeing through `camera` (default: the instrument's),
    attached as `inst.session` and `inst.motion`.
    A motion layer already on the instrument (a test's own) is kept rather than built again."""
    from retroscope.motion.controller import Motion
    from retroscope.motion.profiles import ProfileStore

    if getattr(inst, "session", None) is not None:
        raise RuntimeError("the instrument already has a session (one per run)")
    store = ProfileStore(config_dir)
    session = Session(inst, store, inst.motion, nominal_objectives,
                      Path(library_root) if library_root is not None else None)
    if inst.motion is None:
        profile = stage_profile if stage_profile is not None else store.load_stage()
        # Motion persists the position in the config dir (issue 16: never in a run folder); a real board's counters
        # outlive the run, so its saved state is checked against them at the next start, while a virtual stage is
        # built afresh every run (nothing to restore)
        session.motion = inst.motion = Motion(
            inst.stage, profile, camera=camera if camera is not None else inst.camera,
            objective=objective if objective is not None else session.objective_profile(inst.nosepiece.active),
            store=store, restore=inst.mode == "hardware")
    session.motion.frame_listeners.append(session.reexpress_captures)
    inst.session = session
    inst.closers.insert(0, session.close)
    return session


def session_of(inst: Instrument, config_dir: str | Path | None = None) -> Session:
    """The instrument's session; one is opened on the stored profiles of `config_dir` if it has none yet
    (a job run on a bare instrument, as the tests and the CLI's one-shot verbs do)."""
    session = getattr(inst, "session", None)
    return session if session is not None else open_session(inst, config_dir=config_dir)


def build_sim_instrument(config: "SimConfig | str | Path | None" = None,
                         clock: "Clock | None" = None, objective: str | None = None, *,
                         serial: bool = False, link_path: str | Path | None = None,
                         state_path: str | Path | None = None, serial_port: str | None = None) -> Instrument:
    """The virtual microscope behind the device protocols.

    `serial=False`: the stage is driven in-process. `serial=True`: the way it runs on a Pi — the Sangaboard
    firmware emulator on a pty, driven by the virtual stage, and the real serial driver talking to it (the
    clock must then be a real-time `RealClock(speed)`, since the driver polls a real port). `state_path` is unused
    (kept for callers): the session's `Motion` persists the position, in the config dir."""
    from retroscope.sim.config import SimConfig, load_sim_config
    from retroscope.sim.microscope import VirtualMicroscope

    cfg = config if isinstance(config, SimConfig) else load_sim_config(config)
    if serial and clock is None:
        from retroscope.sim.clock import RealClock

        clock = RealClock()
    vm = VirtualMicroscope(cfg, clock=clock, objective=objective)
    nosepiece = Nosepiece(list(cfg.optics.objectives), vm.objective, on_change=vm.set_objective,
                          na={k: o.na for k, o in cfg.optics.objectives.items()})
    inst = Instrument(mode="sim", stage=vm.stage, camera=vm.camera, nosepiece=nosepiece,
                      endstop=vm.endstop, illumination=vm.illumination, sim=vm, clock=vm.clock)
    if serial and serial_port:
        # the emulator runs as its own process (`retroscope sim sangaboard`), so it can be killed or unplugged; the
        # camera then shows the virtual slide where this process's virtual stage is (it does not follow the board)
        from retroscope.devices.sangaboard import SangaboardConfig, SangaboardStage

        driver = SangaboardStage(SangaboardConfig(port=serial_port))
        inst.stage = driver
        inst.closers = [driver.close]
    elif serial:
        from retroscope.devices.sangaboard import SangaboardConfig, SangaboardStage
        from retroscope.sim.sangaboard_emulator import SangaboardEmulator

        emulator = SangaboardEmulator(vm.stage, link_path=link_path, endstop=vm.endstop).start()
        try:
            driver = SangaboardStage(SangaboardConfig(port=emulator.path))
        except BaseException:
            emulator.close()
            raise
        inst.stage = driver
        inst.closers = [driver.close, emulator.close]
    return inst


def _sim_nominal_profiles(vm) -> dict:
    """Objective profiles from the virtual stand's description (what its owner could type), for objectives
    nobody calibrated yet. Nothing is read from the simulator but its camera modes."""
    from retroscope.motion.nominal import camera_mode_widths, nominal_objective_profiles, packaged_stand

    return nominal_objective_profiles(packaged_stand(), camera_mode_widths(vm.camera))


def open_sim_session(cfg: "SimConfig", *, clock: "Clock", serial: bool, run_dir: Path, config_dir: Path,
                     library_root: Path | None = None, nominal_profiles: bool = True,
                     serial_port: str | None = None) -> Session:
    """The virtual microscope as `retroscope serve` runs it (behind the Sangaboard emulator and the real serial
    driver when `serial`), on a fresh slide in focus at the origin, and its session; objectives and the stage
    start from nominal profiles where nothing is stored."""
    import shutil

    # a fresh virtual stage each run (zeroed below): nothing persisted to restore, no state file in the run folder
    inst = build_sim_instrument(cfg, clock=clock, serial=serial, link_path=run_dir / "sangaboard",
                                serial_port=serial_port)
    inst.closers.append(lambda: shutil.rmtree(run_dir, ignore_errors=True))  # the emulator's link folder
    try:
        vm = inst.sim
        z = vm.truth_focus_z_um(0.0, 0.0)
        vm.stage.place_um(0.0, 0.0, z)  # a fresh virtual slide: in focus at the centre ...
        inst.stage.zero()  # ... and that is the origin (the position is then verified)
        inst.camera.latest_frame()  # warm the specimen tiles: the first live frame comes at once
        profiles = _sim_nominal_profiles(vm) if nominal_profiles else {}
        stage_profile = None
        from retroscope.motion.profiles import ProfileStore

        store = ProfileStore(config_dir)
        if not store.stage_path.exists() and nominal_profiles:
            from retroscope.motion.nominal import nominal_stage_profile, packaged_stand

            stage_profile = nominal_stage_profile(packaged_stand())
        return open_session(inst, config_dir=config_dir, stage_profile=stage_profile, nominal_objectives=profiles,
                            library_root=library_root)
    except BaseException:
        inst.close()
        raise


def build_hardware_instrument(cfg: "HardwareConfig", *, objective_na: dict[str, float] | None = None,
                              open_i2c=None, pin_factory=None) -> Instrument:
    """The real microscope from its hardware configuration. A device that is configured but missing raises
    `DeviceError` naming it (everything opened so far is closed again); nothing is ever simulated instead.

    `open_i2c(bus)` and `pin_factory` default to smbus2's `/dev/i2c-N` and gpiozero's own choice (tests
    pass a fake bus and `MockFactory`)."""
    from retroscope.devices.cameras.base import StreamingCamera
    from retroscope.devices.protocols import CameraMode, DeviceError
    from retroscope.devices.sangaboard import SangaboardStage
    from retroscope.sim.clock import RealClock

    clock = RealClock()
    closers: list = []

    def opened(device, closer=None):
        closers.insert(0, closer or device.close)  # closed in reverse order of opening
        return device

    try:
        port = cfg.sangaboard.port
        if not Path(port).exists():
            raise DeviceError(f"Sangaboard: serial device {port} not found (is the board plugged in and powered? "
                              "`ls /dev/ttyACM* /dev/serial*`)")
        try:
            stage = opened(SangaboardStage(cfg.sangaboard))
        except DeviceError as exc:
            raise DeviceError(f"Sangaboard on {port}: {exc}") from None

        cam_cfg = cfg.camera
        modes = [CameraMode(m.name, m.width, m.height, m.fps) for m in cam_cfg.all_modes()]
        kw = dict(clock=clock.now, lost_after_s=cam_cfg.lost_after_s, reconnect_min_s=cam_cfg.reconnect_min_s,
                  reconnect_max_s=cam_cfg.reconnect_max_s)
        if cam_cfg.driver == "opencv":
            from retroscope.devices.cameras.opencv import OpenCVCamera

            camera: StreamingCamera = OpenCVCamera(cam_cfg.device, modes, fourcc=cam_cfg.fourcc, **kw)
        else:
            from retroscope.devices.cameras.pi_camera import PiCamera

            camera = PiCamera(cam_cfg.camera_num, modes, **kw)
        if cam_cfg.exposure_ms is not None or cam_cfg.gain is not None:
            camera.set_settings(exposure_ms=cam_cfg.exposure_ms, gain=cam_cfg.gain)
        opened(camera.start())
        camera.wait_first_frame(cam_cfg.start_timeout_s)

        inst = Instrument(mode="hardware", stage=stage, camera=camera, nosepiece=Nosepiece(
            cfg.nosepiece.objectives, cfg.nosepiece.active or cfg.nosepiece.objectives[0], na=objective_na),
            clock=clock, hardware=cfg)

        if cfg.stills is not None:
            from retroscope.devices.cameras.dslr import DslrCamera

            st = cfg.stills
            inst.stills = opened(DslrCamera(CameraMode(st.mode_name, st.width, st.height, 0.2), model=st.model,
                                            keep_on_card=st.keep_on_card, clock=clock.now).open())

        if cfg.joystick is not None or cfg.power is not None:
            if open_i2c is None:
                from retroscope.devices.i2c import open_bus as open_i2c
            bus = opened(open_i2c(cfg.i2c.bus))
            if cfg.joystick is not None:
                from retroscope.devices.ads1115 import ADS1115
                from retroscope.inputs.joystick import AdcJoystick

                j = cfg.joystick
                adc = ADS1115(bus, j.address, pga_v=j.pga_v, data_rate_sps=j.data_rate_sps)
                adc.probe()
                inst.joystick = AdcJoystick(adc, j)
            if cfg.power is not None:
                from retroscope.devices.ina219 import INA219

                pw = cfg.power
                inst.power_sensor = INA219(bus, pw.address, shunt_ohms=pw.shunt_ohms, max_current_a=pw.max_current_a,
                                           bus_range_v=pw.bus_range_v)

        from retroscope.devices.gpio import ButtonPanel, FocusEncoder, GpioEndstop

        if cfg.endstop is not None:
            inst.endstop = opened(GpioEndstop({"z": cfg.endstop.z_pin}, normally_closed=cfg.endstop.normally_closed,
                                              pin_factory=pin_factory))
        if cfg.encoder is not None:
            inst.encoder = opened(FocusEncoder(cfg.encoder.pin_a, cfg.encoder.pin_b, invert=cfg.encoder.invert,
                                               pin_factory=pin_factory))
        if cfg.buttons is not None and cfg.buttons.mapping():
            inst.buttons = opened(ButtonPanel(cfg.buttons.mapping(), bounce_ms=cfg.buttons.bounce_ms,
                                              pin_factory=pin_factory))
    except BaseException:
        for close in closers:
            try:
                close()
            except Exception:
                pass
        raise
    inst.closers = closers
    return inst
