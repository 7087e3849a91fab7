"""Noticing a turned nosepiece from the live image, and offering to switch the active objective profile.

On a vintage microscope the nosepiece is turned by hand; the software is not told. The watcher keeps a
reference frame while the view is steady. A brightness dip (the turret between two objectives blocks the
light) followed by a steady view again triggers `identify_objective` on the reference and the new frame;
if another objective fits clearly better than the active one, `suggestion` names it (and `on_suggest` is
called). Switching stays the user's decision: a suggestion is only an offer.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Callable

import numpy as np

from retroscope.imaging.objective_change import brightness, identify_objective

log = logging.getLogger(__name__)


class ObjectiveChangeWatcher:
    def __init__(self, um_per_px: Callable[[], dict[str, float]], active: Callable[[], str], *,
                 dip_fraction: float = 0.5, settle_frames: int = 3, settle_tolerance: float = 0.05,
                 margin: float = 0.1, on_suggest: Callable[[dict], None] | None = None) -> None:
        self.um_per_px = um_per_px  # objective name → µm/px in the current camera mode (calibrated ones)
        self.active = active
        self.dip_fraction = dip_fraction
        self.settle_frames = settle_frames
        self.settle_tolerance = settle_tolerance
        self.margin = margin
        self.on_suggest = on_suggest
        self.suggestion: dict | None = None
        self._baseline: float | None = None
        self._reference: np.ndarray | None = None
        self._in_dip = False
        self._recent: list[float] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def observe(self, image: np.ndarray) -> dict | None:
        """Feed one frame; returns a new suggestion when this frame completes an objective change."""
        b = brightness(image)
        if self._baseline is None:
            self._baseline, self._reference = b, image
            return None
        if not self._in_dip:
            if b < self.dip_fraction * self._baseline:
                self._in_dip = True
                self._recent = []
                return None
            self._baseline = 0.8 * self._baseline + 0.2 * b
            self._reference = image
            return None
        # in a dip: wait for a bright, steady view again (its level may differ: another NA, another field)
        if b < self.dip_fraction * self._baseline:
            self._recent = []
            return None
        self._recent.append(b)
        if len(self._recent) < self.settle_frames:
            return None
        last = self._recent[-self.settle_frames:]
        if max(last) - min(last) > self.settle_tolerance * max(last):
            return None
        self._in_dip = False
        before, self._reference, self._baseline = self._reference, image, b
        return self._judge(before, image)

    def _judge(self, before: np.ndarray, after: np.ndarray) -> dict | None:
        active = self.active()
        upp = self.um_per_px()
        if active not in upp or len(upp) < 2:
            return None  # without pixel scales there is no expected ratio to test
        best, scores = identify_objective(before, after, upp[active], upp)
        if best is None or best == active or scores[best] < scores.get(active, -1.0) + self.margin:
            if best == active and self.suggestion is not None:
                self.suggestion = None  # turned back: the offer is void
            return None
        self.suggestion = {"objective": best, "from": active, "confidence": round(scores[best], 3),
                           "scores": {k: round(v, 3) for k, v in scores.items()}, "time_s": time.time()}
        log.info("the nosepiece seems to have turned from %s to %s (match %.2f vs %.2f); switch the profile if so",
                 active, best, scores[best], scores.get(active, float("nan")))
        if self.on_suggest is not None:
            self.on_suggest(self.suggestion)
        return self.suggestion

    def clear(self) -> None:
        self.suggestion = None

    # --- on a thread, from a camera ---------------------------------------------------------------------
    def start(self, camera, period_s: float = 0.2) -> "ObjectiveChangeWatcher":
        def run():
            last = -1
            while not self._stop.wait(period_s):
                try:
                    f = camera.latest_frame()
                    if f.index != last:
                        last = f.index
                        self.observe(f.image)
                except Exception as exc:  # a lost camera: nothing to watch until it is back
                    log.debug("objective watch: %s", exc)

        self._thread = threading.Thread(target=run, name="retroscope-objective-watch", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
