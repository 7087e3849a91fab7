"""The composition root: builds the instrument from configuration, real drivers or the virtual microscope.

Nothing else in RetroScope asks whether it is simulated. Ground truth is reached only through
`Instrument.sim` (tests, benchmarks and the sim-only server endpoint).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from retroscope.devices.protocols import Camera, Endstop, Illumination, Stage

if TYPE_CHECKING:
    from retroscope.sim.clock import Clock
    from retroscope.sim.config import SimConfig
    from retroscope.sim.microscope import VirtualMicroscope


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
    closers: list = field(default_factory=list)  # called in order by close(): drivers, then emulators

    def close(self) -> None:
        for closer in self.closers:
            closer()
        self.closers = []


def build_sim_instrument(config: "SimConfig | str | Path | None" = None,
                         clock: "Clock | None" = None, objective: str | None = None, *,
                         serial: bool = False, link_path: str | Path | None = None,
                         state_path: str | Path | None = None) -> Instrument:
    """The virtual microscope behind the device protocols.

    `serial=False`: the stage is driven in-process. `serial=True`: the way it runs on a Pi — the Sangaboard
    firmware emulator on a pty, driven by the virtual stage, and the real serial driver talking to it (the
    clock must then be a real-time `RealClock(speed)`, since the driver polls a real port)."""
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
    if serial:
        from retroscope.devices.sangaboard import SangaboardConfig, SangaboardStage
        from retroscope.sim.sangaboard_emulator import SangaboardEmulator

        emulator = SangaboardEmulator(vm.stage, link_path=link_path, endstop=vm.endstop).start()
        try:
            driver = SangaboardStage(SangaboardConfig(port=emulator.path,
                                                      state_path=Path(state_path) if state_path else None))
        except BaseException:
            emulator.close()
            raise
        inst.stage = driver
        inst.closers = [driver.close, emulator.close]
    return inst
