"""A client nobody here wrote: pysangaboard (PyPI `sangaboard` 0.4.x) talks to the emulator over its pty.

Where it disagrees with the emulator, the emulator is wrong."""

from __future__ import annotations

import pytest

sangaboard = pytest.importorskip("sangaboard", minversion="0.4")

from sangaboard_fixtures import bench  # noqa: E402,F401


@pytest.mark.parametrize("personality,version", [("v1.0.4", (1, 0)), ("v0.5", (0, 5))])
def test_pysangaboard_reads_version_moves_and_queries_position(bench, personality, version):  # noqa: F811
    em = bench.emulator(personality=personality)
    sb = sangaboard.Sangaboard(em.path)
    try:
        assert sb.version_tuple == version
        assert sb.firmware == em.personality.version_string
        sb.zero_position()
        assert tuple(sb.position) == (0, 0, 0)
        sb.move_rel([200, -100, 50])  # blocking: returns when the move has ended
        assert tuple(sb.position) == (200, -100, 50)
        assert em.board_position() == (200, -100, 50) and not em.board_moving()
        sb.move_rel(-50, axis="x")
        assert tuple(sb.position) == (150, -100, 50)
        sb.move_abs([0, 0, 0])
        assert tuple(sb.position) == (0, 0, 0)
        assert sb.step_time == 1000
        sb.release_motors()
    finally:
        sb.close()


def test_pysangaboard_ramp_time_on_v05(bench):  # noqa: F811
    # pysangaboard expects "ramp time N", which is what v0.5 answers (some v1 builds answer "ramp_time N")
    em = bench.emulator(personality="v0.5")
    sb = sangaboard.Sangaboard(em.path)
    try:
        assert sb.ramp_time == 0
    finally:
        sb.close()


def test_pysangaboard_sees_modules(bench):  # noqa: F811
    em = bench.emulator(endstops=True, illumination=True)
    sb = sangaboard.Sangaboard(em.path)
    try:
        assert sb.endstops.installed == ["min"]
        assert tuple(sb.endstops.status) == (0, 0, 0)
        assert tuple(sb.illumination.channels) == (1, 2)
        sb.illumination.cc_led = 0.5
        assert sb.illumination.cc_led == pytest.approx(0.5)
    finally:
        sb.close()


def test_our_driver_after_pysangaboard_left_blocking_mode_on(bench):  # noqa: F811
    # pysangaboard turns `blocking_moves true` on (persisted in the board's EEPROM); our driver turns it off
    em = bench.emulator()
    sb = sangaboard.Sangaboard(em.path)
    sb.close()
    drv = bench.driver(em)
    drv.zero()
    drv.move_steps(100, 0, 0)
    drv.wait_until_idle(5)
    assert drv.position_steps() == (100, 0, 0)
