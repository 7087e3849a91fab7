"""Motion over the Sangaboard driver (the emulator on a real pty): what one move costs on the wire, and a move
while one is in flight refused at once.

A relative move used to pay >= 3 serial round trips before its `mr` (`moving?`, `p?`, `moving?`/`p?` again),
check the soft limits 4 times and write two state files."""

from __future__ import annotations

import time

import pytest

from retroscope.motion import Motion, ProfileStore, StageProfile
from retroscope.motion.controller import StageBusyError
from sangaboard_fixtures import bench  # noqa: F401


def verbs(commands: list[str]) -> list[str]:
    return [c.split(" ", 1)[0] for c in commands]


@pytest.fixture
def rig(bench, tmp_path):  # noqa: F811
    em = bench.emulator()
    drv = bench.driver(em)
    drv.zero()
    store = ProfileStore(tmp_path / "cfg")
    motion = Motion(drv, StageProfile(), store=store, restore=False)
    counts = {"writes": 0, "limit_checks": 0}
    save, check = store.save_state, motion._check_limits  # noqa: SLF001

    def counted_save(state):
        counts["writes"] += 1
        save(state)

    def counted_check(*a, **kw):
        counts["limit_checks"] += 1
        check(*a, **kw)

    store.save_state = counted_save
    motion._check_limits = counted_check  # noqa: SLF001
    motion.move_by_um(200.0, 150.0, 0.0, mode="slack_state", closed_loop=False)  # waited: its end was seen
    return em, drv, motion, counts


def one_move(em, counts, fn) -> tuple[list[str], int, int]:
    n, w, c = len(em.commands_seen), counts["writes"], counts["limit_checks"]
    fn()
    return verbs(em.commands_seen[n:]), counts["writes"] - w, counts["limit_checks"] - c


def test_a_relative_move_after_a_finished_one_is_one_mr(rig):
    em, drv, motion, counts = rig
    seen, writes, checks = one_move(em, counts, lambda: motion.move_by_um(-50.0, 30.0, 0.0, mode="slack_state",
                                                                         closed_loop=False, wait=False))
    assert (seen, writes, checks) == (["mr"], 1, 1)
    drv.wait_until_idle(5)
    assert drv.position_steps() == drv.known_position_steps()  # the counters it assumed are the board's


def test_an_absolute_move_after_a_finished_one_is_one_mr(rig):
    em, drv, motion, counts = rig
    seen, writes, checks = one_move(em, counts, lambda: motion.move_to_um(x_um=-100.0, y_um=40.0, mode="slack_state",
                                                                         closed_loop=False, wait=False))
    assert (seen, writes, checks) == (["mr"], 1, 1)


def test_a_move_after_one_not_waited_for_asks_once(rig):
    em, drv, motion, counts = rig
    motion.move_by_um(20.0, 0.0, 0.0, mode="slack_state", closed_loop=False, wait=False)
    t_end = time.monotonic() + 10
    while em.board_moving():  # it ends on the board; the driver has not asked
        assert time.monotonic() < t_end
        time.sleep(0.01)
    seen, writes, checks = one_move(em, counts, lambda: motion.move_to_um(x_um=0.0, mode="slack_state",
                                                                         closed_loop=False, wait=False))
    assert (seen, writes, checks) == (["moving?", "mr"], 1, 1)


def test_a_move_while_one_is_in_flight_is_refused_at_once(rig):
    em, drv, motion, counts = rig
    drv.set_step_delay_us(200_000)  # 10 ms per step on the wall clock: the move runs ~9 s
    motion.move_by_um(2000.0, 0.0, 0.0, mode="raw", closed_loop=False, wait=False)
    assert em.board_moving()

    def refused():
        with pytest.raises(StageBusyError, match="still moving"):
            motion.move_by_um(10.0, 0.0, 0.0, mode="raw", closed_loop=False, wait=False)

    seen, writes, _ = one_move(em, counts, refused)
    assert em.board_moving()  # refused while the move runs: not queued behind it
    assert seen == ["moving?"] and writes == 0  # nothing was sent but the question
    motion.stop_latch.clear("test")
    drv.stop()
    motion.move_by_um(-10.0, 0.0, 0.0, mode="raw", closed_loop=False)  # and then it moves again
