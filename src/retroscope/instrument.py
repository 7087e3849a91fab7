"""The composition root: builds the instrument from configuration, real drivers or the virtual microscope.

Nothing else in RetroScope asks whether it is simulated. Ground truth is reached only through
`Instrument.sim` (tests, benchmarks and the sim-only server endpoint).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from retroscope.devices.protocols import Camera, Endstop, Illumination, Stage

if TYPE_CHECKING:
    from retroscope.sim.clock import Clock
    from retroscope.sim.config import SimConfig
    from retroscope.sim.microscope import VirtualMicroscope


class Nosepiece:
    """The objective in use. On a vintage microscope it is turned by hand; the software is told."""

    def __init__(self, names: list[str], active: str, on_change=None) -> None:
        if active not in names:
            raise ValueError(f"objective {active!r} is not one of {names}")
        self.names = list(names)
        self._active = active
        self._on_change = on_change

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

    def close(self) -> None:
        closer = getattr(self.stage, "close", None)
        if closer is not None:
            closer()


def build_sim_instrument(config: "SimConfig | str | Path | None" = None,
                         clock: "Clock | None" = None, objective: str | None = None) -> Instrument:
    """The virtual microscope behind the device protocols (stage driven in-process)."""
    from retroscope.sim.config import SimConfig, load_sim_config
    from retroscope.sim.microscope import VirtualMicroscope

    cfg = config if isinstance(config, SimConfig) else load_sim_config(config)
    vm = VirtualMicroscope(cfg, clock=clock, objective=objective)
    nosepiece = Nosepiece(list(cfg.optics.objectives), vm.objective, on_change=vm.set_objective)
    return Instrument(mode="sim", stage=vm.stage, camera=vm.camera, nosepiece=nosepiece,
                      endstop=vm.endstop, illumination=vm.illumination, sim=vm)
