"""Which objective is in: compare a frame from before a nosepiece turn with one after it.

Turning the nosepiece blocks the light path for a moment (the brightness dips), and the new objective shows
the same specimen at another scale. For each candidate objective the expected scale ratio is known from the
profiles (µm/px before ÷ µm/px after); the frame of the higher magnification, shrunk by that ratio, must then
appear inside the other frame (normalised cross-correlation; the parcentric offset is a shift, which the
search absorbs). The candidate whose ratio gives the best match wins.
"""

from __future__ import annotations

import cv2
import numpy as np

WORK_WIDTH = 480  # the search frame is reduced to this width: enough texture, ~1 ms per candidate
CROP = 0.7  # the middle share of the higher-magnification frame that is searched for (borders vignette)
MIN_TEMPLATE_PX = 12


def gray_small(image: np.ndarray, width: int) -> np.ndarray:
    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    h, w = g.shape
    s = width / w
    return cv2.resize(g, (width, max(1, round(h * s))), interpolation=cv2.INTER_AREA).astype(np.float32)


def brightness(image: np.ndarray) -> float:
    """Mean grey level of a reduced copy (0..255): cheap enough to run on every frame."""
    return float(gray_small(image, 96).mean())


def scale_match(before: np.ndarray, after: np.ndarray, ratio: float) -> float:
    """How well `after` is `before` magnified by `ratio` (= µm/px before ÷ µm/px after): the peak of the
    normalised cross-correlation, −1..1."""
    if not ratio > 0:
        raise ValueError(f"ratio must be > 0 (got {ratio})")
    if ratio >= 1.0:  # after is magnified: shrink it and find it in before
        search, detail, r = before, after, ratio
    else:
        search, detail, r = after, before, 1.0 / ratio
    s = gray_small(search, WORK_WIDTH)
    d = gray_small(detail, WORK_WIDTH)  # same width as the search frame ...
    h, w = d.shape
    ch, cw = round(h * CROP), round(w * CROP)
    crop = d[(h - ch) // 2:(h - ch) // 2 + ch, (w - cw) // 2:(w - cw) // 2 + cw]
    tw, th = round(cw / r), round(ch / r)  # ... shrunk by the magnification ratio
    if min(tw, th) < MIN_TEMPLATE_PX or tw >= s.shape[1] or th >= s.shape[0]:
        return -1.0
    template = cv2.resize(crop, (tw, th), interpolation=cv2.INTER_AREA)
    if float(template.std()) < 1e-3:
        return -1.0  # no texture to match (blank glass)
    res = cv2.matchTemplate(s, template, cv2.TM_CCOEFF_NORMED)
    return float(res.max())


def identify_objective(before: np.ndarray, after: np.ndarray, before_um_per_px: float,
                       candidates: dict[str, float]) -> tuple[str | None, dict[str, float]]:
    """The candidate (name → µm/px in this camera mode) that `after` was most likely taken with, and every
    candidate's score. None when no candidate matches at all (the view changed: another slide, moved)."""
    scores = {name: scale_match(before, after, before_um_per_px / upp) for name, upp in candidates.items()}
    if not scores:
        return None, scores
    best = max(scores, key=scores.get)
    return (best if scores[best] > 0.3 else None), scores
