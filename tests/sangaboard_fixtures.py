"""Shared fixtures for the Sangaboard tests: the emulator on a real pty and the driver on its symlink."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from retroscope.devices.sangaboard import SangaboardConfig, SangaboardStage
from retroscope.sim.clock import RealClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.mechanics import SimEndstop, SimStage
from retroscope.sim.sangaboard_emulator import EmulatorConfig, SangaboardEmulator

SPEED = 20.0  # the virtual board's clock runs 20x the wall: 5000 steps take 0.25 s


def make_stage(speed: float = SPEED, overrides: dict | None = None) -> SimStage:
    cfg = load_sim_config(None, overrides)
    return SimStage(cfg.stage, RealClock(speed), np.random.default_rng(cfg.seed))


class Bench:
    """An emulator plus drivers on it; everything is closed at teardown."""

    def __init__(self, tmp_path: Path) -> None:
        self.tmp_path = tmp_path
        self.emulators: list[SangaboardEmulator] = []
        self.drivers: list[SangaboardStage] = []

    def emulator(self, *, speed: float = SPEED, overrides: dict | None = None, **cfg) -> SangaboardEmulator:
        stage = make_stage(speed, overrides)
        endstop = SimEndstop(stage)
        em = SangaboardEmulator(stage, EmulatorConfig(**cfg), link_path=self.tmp_path / "ttySANGA",
                                endstop=endstop)
        em.start()
        self.emulators.append(em)
        return em

    def config(self, em: SangaboardEmulator, **kw) -> SangaboardConfig:
        base = dict(port=em.path, state_path=self.tmp_path / "state.json", reply_timeout_s=0.3,
                    connect_timeout_s=1.0, estop_timeout_s=0.3, reconnect_timeout_s=5.0)
        base.update(kw)
        return SangaboardConfig(**base)

    def driver(self, em: SangaboardEmulator, **kw) -> SangaboardStage:
        drv = SangaboardStage(self.config(em, **kw))
        self.drivers.append(drv)
        return drv

    def close(self) -> None:
        for d in self.drivers:
            d.close()
        for e in self.emulators:
            e.close()


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path)
    yield b
    b.close()
