"""A lost serial reply during a move (the emulator on a real pty): the motion layer resolves the move's state
from the board's counters and retries it, a bounded number of times; a board that never answers is one clear
error with advice, the stage stopped."""

from __future__ import annotations

import logging
import time
from types import SimpleNamespace

import pytest
from pydantic import BaseModel

from retroscope.acquisition import Job, JobContext, JobParams, JobRunner, JobState, register_job
from retroscope.motion import Motion, StageProfile
from retroscope.motion.controller import REPLY_RETRIES, MotionError
from retroscope.sim.clock import RealClock
from sangaboard_fixtures import bench  # noqa: F401

SPEED = 4.0  # the emulator's clock runs 4x the wall
LONG = 5_000  # steps: about 1.25 s at SPEED, longer than a reply's deadline (0.3 s), inside the soft limits


@pytest.fixture
def rig(bench):  # noqa: F811
    em = bench.emulator(speed=SPEED)
    drv = bench.driver(em)  # reply_timeout_s 0.3
    drv.zero()
    return em, drv, Motion(drv, StageProfile(), restore=False)


@pytest.mark.parametrize("lost", ["mr", "moving?"])
def test_a_dropped_reply_is_retried_and_the_move_ends_at_its_target(rig, lost, caplog):
    """`mr`'s reply lost: the driver stops the board (a move in an unknown state); `moving?`'s lost while
    waiting: the same. Either way the counters say how far it got, and the rest of the move is sent."""
    em, drv, motion = rig
    start = em.board_position()
    em.silence_replies(count=1, on=lost)
    with caplog.at_level(logging.WARNING, logger="retroscope.motion.controller"):
        motion.move_raw_steps(LONG, 0, 0)
    assert not em.board_moving()
    assert em.board_position() == (start[0] + LONG, start[1], start[2])
    assert motion.retries == 1
    assert motion.state()["counters"] == {"x": start[0] + LONG, "y": start[1], "z": start[2]}
    assert motion.position_verified
    assert any("retry 1 of" in r.getMessage() for r in caplog.records)  # each retry is logged
    if lost == "mr":  # it was cut short by the stop and finished: two moves on the wire, in the same direction
        moves = [c for c in em.commands_seen if c.startswith("mr ")]
        assert len(moves) == 2 and all(int(c.split()[1]) > 0 for c in moves), moves


def test_a_board_that_never_answers_is_one_clear_error_and_the_stage_stops(rig):
    em, drv, motion = rig
    em.silence_replies(count=100_000)  # it carries out every command (the stop too) and answers none
    t0 = time.monotonic()
    with pytest.raises(MotionError) as info:
        motion.move_raw_steps(LONG, 0, 0)
    assert time.monotonic() - t0 < 60  # bounded: the retries end
    assert motion.retries == REPLY_RETRIES
    assert "did not answer" in str(info.value) and "stopped" in str(info.value)
    assert info.value.advice and "USB cable" in info.value.advice  # what to do, in one sentence
    assert not motion.position_verified
    assert not em.board_moving()
    here = em.board_position()
    time.sleep(0.5)
    assert em.board_position() == here and not em.board_moving()  # nothing moves after the error
    assert here[0] < LONG  # the stop cut the move short: it did not run on to its end


class _MoveParams(JobParams):
    dx: int = LONG


class _Moved(BaseModel):
    x_steps: int


@register_job
class _RetriedMoveJob(Job):
    """Drives the motion layer (as every job does, `ctx.drive`) through one long x move."""

    kind = "test.sangaboard-move"
    Params = _MoveParams
    Result = _Moved

    def run(self, ctx: JobContext, params: _MoveParams) -> _Moved:
        motion = ctx.drive(SimpleNamespace(motion=ctx.instrument.motion))
        motion.move_raw_steps(params.dx, 0, 0)
        return _Moved(x_steps=ctx.instrument.stage.position_steps()[0])


def test_a_job_reports_the_retries_of_its_moves(rig):
    em, drv, motion = rig
    runner = JobRunner(SimpleNamespace(stage=drv, motion=motion), clock=RealClock())
    try:
        em.silence_replies(count=1, on="mr")
        info = runner.wait(runner.submit("test.sangaboard-move"), timeout_s=60)
        assert info.state == JobState.completed, info.error
        assert info.result == {"x_steps": LONG} and info.retries == 1
        back = runner.wait(runner.submit("test.sangaboard-move", {"dx": -LONG}), timeout_s=60)  # nothing lost
        assert back.state == JobState.completed and back.retries == 0, back.error
        assert back.result == {"x_steps": 0}
    finally:
        runner.shutdown(timeout_s=30)
