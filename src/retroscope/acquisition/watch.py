"""Manual-motion detection: the live view watched while the motors are idle (or released).

The watcher keeps a **reference frame**, taken once the stage has been still for `settle_s` (frames whose
exposure began after the last motion seen), and compares later frames with it
(`retroscope.imaging.localize.frame_shift`). Someone turning a knob shows as a consistent shift of the
content (more than `threshold_px`), or — a displacement beyond the field, or a fast one — as frames that no
longer resemble the reference at all. Either, seen on `confirm` consecutive checks, calls `on_motion` with a
reason (the motion layer then marks the position unverified).

What must not raise an alarm: the stage's own moves (any change of the step counters, or the stage moving,
drops the reference; a new one is taken after the settling time — focus moves included), a change of
objective, camera mode or camera settings (drops the reference too: `context()` is compared at each check),
lamp flicker and exposure changes (the comparison is on band-passed, normalised frames), slow focus drift
(the reference is renewed while the picture stays where it was, carrying any sub-threshold shift forward so
a slow hand drift still adds up), and blank glass (no texture on either side: nothing is concluded; glass
on one side and tissue on the other is a move).
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Callable

from retroscope.imaging.localize import MIN_TEXTURE_SD, FrameShift, frame_shift, prepare_watch_frame

log = logging.getLogger(__name__)

DEFAULT_THRESHOLD_PX = 4.0  # full-resolution px of consistent shift
LOST_SIMILARITY = 0.25  # NCC at the best shift below this: the picture is another one
RENEW_SIMILARITY = 0.6  # the reference is renewed (drift) only while the picture is this similar
TEXTURE_CHANGE = 4.0  # band-passed texture grown or shrunk this many times: other content (glass ↔ tissue)


@dataclass
class WatchEvent:
    reason: str
    shift: FrameShift
    time_s: float


class MotionWatcher:
    """`step()` does one check (call it a few times a second); `start()` runs it on a thread."""

    def __init__(self, camera, stage, clock, on_motion: Callable[[WatchEvent], None], *,
                 context: Callable[[], object] = lambda: None, threshold_px: float = DEFAULT_THRESHOLD_PX,
                 settle_s: float = 0.3, confirm: int = 2, renew_s: float = 5.0,
                 busy: Callable[[], bool] = lambda: False) -> None:
        self.camera, self.stage, self.clock = camera, stage, clock
        # a reset from another thread waits for a check in progress: else that check, holding a frame of the old
        # picture (before a slide swap, a re-localization), would take it as the new reference
        self._lock = threading.RLock()
        self.on_motion = on_motion
        self.context = context
        self.busy = busy  # e.g. a job holding the hardware: its moves are its own
        self.threshold_px = threshold_px
        self.settle_s = settle_s
        self.confirm = max(1, confirm)
        self.renew_s = renew_s
        self._ref = None
        self._ref_t = 0.0
        self._carry = (0.0, 0.0)  # shift of the current reference against the first one (drift renewals)
        self._counters = None
        self._ctx = None
        self._still_since = None
        self._hits = 0
        self.alarms = 0
        self.last: FrameShift | None = None
        self.state = "starting"  # starting / settling / watching / blind / alarm
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def reset(self) -> None:
        """Forget the reference (e.g. after the position was set again, or the slide swapped): the next one is
        taken from a frame exposed after the settling time counted from the next check, never from a frame that
        was already on its way (it would show the old picture and make the new one look like a hand move)."""
        with self._lock:
            self._ref = None
            self._still_since = None
            self._hits = 0
            self._carry = (0.0, 0.0)
            self.state = "settling"

    def step(self) -> str:
        with self._lock:
            return self._step()

    def _step(self) -> str:
        now = self.clock.now()
        if self.busy():  # a job's own moves: not even a look at the controller (its link is the job's)
            self._counters, self._still_since = None, now
            self.reset()
            return self.state
        counters = tuple(self.stage.position_steps())
        ctx = self.context()
        if self.stage.is_moving() or counters != self._counters or ctx != self._ctx:
            self._counters, self._ctx = counters, ctx
            self._still_since = now
            self.reset()
            return self.state
        if self._still_since is None:
            self._still_since = now
        frame = self.camera.latest_frame()
        exposure_s = self.camera.settings.exposure_ms / 1000.0
        if frame.timestamp_s - exposure_s < self._still_since + self.settle_s:
            self.state = "settling"
            return self.state
        cur = prepare_watch_frame(frame.image)
        if self._ref is None or self._ref.image.shape != cur.image.shape:
            self._ref, self._ref_t, self._carry = cur, frame.timestamp_s, (0.0, 0.0)
            self.state = "watching" if cur.texture_sd >= MIN_TEXTURE_SD else "blind"
            return self.state
        sh = frame_shift(self._ref, cur)
        self.last = sh
        lo, hi = sorted((self._ref.texture_sd, cur.texture_sd))
        # glass on one side, tissue on the other: the view has moved (exposure and gain changes re-reference,
        # flicker changes the texture by a fifth at most)
        appeared = hi >= 2 * MIN_TEXTURE_SD and hi > TEXTURE_CHANGE * max(lo, 0.25)
        if not sh.texture and not appeared:
            self.state, self._hits = "blind", 0
            return self.state
        total = (sh.dx_px + self._carry[0], sh.dy_px + self._carry[1])
        # the similarity of the overlap at the measured shift confirms it (a large shift leaves a small overlap
        # and a weak phase-correlation peak; an unrelated picture matches nowhere: similarity ≈ 0, "lost")
        shifted = sh.texture and sh.similarity >= LOST_SIMILARITY and math.hypot(*total) > self.threshold_px
        lost = appeared or sh.similarity < LOST_SIMILARITY
        if shifted or lost:
            self._hits += 1
            if self._hits >= self.confirm and self.state != "alarm":
                reason = (f"the view moved by ({total[0]:.0f}, {total[1]:.0f}) px with the motors idle" if shifted
                          else f"the view changed with the motors idle (similarity {sh.similarity:.2f})")
                self.state = "alarm"
                self.alarms += 1
                log.warning("manual motion: %s", reason)
                self.on_motion(WatchEvent(reason, sh, now))
            return self.state
        self._hits = 0
        if self.state != "alarm":
            self.state = "watching"
            if frame.timestamp_s - self._ref_t >= self.renew_s and sh.similarity >= RENEW_SIMILARITY:
                self._ref, self._ref_t, self._carry = cur, frame.timestamp_s, total  # follow slow drift
        return self.state

    # --- on a thread (the server) -------------------------------------------------------------------------
    def start(self, period_s: float = 0.25) -> None:
        def loop():
            while not self._stop.wait(period_s):
                try:
                    self.step()
                except Exception:  # a camera hiccup must not end the watch
                    log.exception("motion watcher step failed")

        self._stop.clear()
        self._thread = threading.Thread(target=loop, name="motion-watcher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
