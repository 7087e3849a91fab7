"""The Sangaboard driver passes the shared Stage conformance checks against the emulator over a real pty."""

from __future__ import annotations

import pytest

from conformance import StageConformance
from sangaboard_fixtures import bench  # noqa: F401  (fixture)


class TestSangaboardStageConformance(StageConformance):
    @pytest.fixture
    def device(self, bench):  # noqa: F811
        em = bench.emulator()
        drv = bench.driver(em)
        drv.zero()  # a fresh install has no persisted position: define the origin
        yield drv
