"""The camera as a position sensor: image motion between live frames, and where a view lies on an overview.

- `FrameShift` / `frame_shift`: the shift of a live frame against a reference frame, on frames reduced to
  about 320 px wide and band-passed (difference of Gaussians: lamp flicker, exposure and shading changes
  drop out, and a frame is normalised to zero mean and unit variance), by windowed phase correlation; the
  **similarity** is the normalised cross-correlation of the two frames over their common part at that shift
  (1: the same picture; about 0: unrelated pictures — a displacement beyond the field).
- `locate`: where a view lies on an overview mosaic, coarse to fine. The view is first mapped into the
  overview's pixel frame with `M = A_overview · A_view⁻¹` (scale and rotation between the two objectives and
  camera modes, from their calibrated matrices), then searched over the whole overview at a coarse scale by
  normalised cross-correlation (`cv2.matchTemplate`), the hit refined at finer scales in small windows and
  to subpixel by a paraboloid through the correlation peak. The result says how good the best match is and
  how much better than the best match elsewhere; `found` is false when either is too low (blank glass, a
  view off the overview), never a silently accepted wrong place.

Pure functions on arrays; coordinates are image (x = column, y = row).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from retroscope.imaging.focus import to_luma

WATCH_WIDTH_PX = 320  # live frames are compared at about this width
MIN_TEXTURE_SD = 1.0  # DN (luma at the reduced scale, before normalising): flatter than this, nothing to see


def band_pass(grey: np.ndarray, low_sigma: float, high_sigma: float) -> np.ndarray:
    """Difference of Gaussians (float32): texture between the two scales, shading and offsets removed."""
    g = grey.astype(np.float32, copy=False)
    return cv2.GaussianBlur(g, (0, 0), low_sigma) - cv2.GaussianBlur(g, (0, 0), high_sigma)


def _normalise(x: np.ndarray) -> tuple[np.ndarray, float]:
    sd = float(x.std())
    return ((x - float(x.mean())) / sd if sd > 0 else x - float(x.mean())).astype(np.float32), sd


@dataclass(frozen=True)
class WatchFrame:
    """A live frame prepared for `frame_shift`: reduced, band-passed, normalised."""

    image: np.ndarray
    scale: float  # full-resolution px per reduced px
    texture_sd: float  # band-passed sd before normalising (DN): how much there is to see


def prepare_watch_frame(rgb: np.ndarray, width_px: int = WATCH_WIDTH_PX) -> WatchFrame:
    grey = to_luma(rgb)
    h, w = grey.shape
    f = max(1, int(round(w / width_px)))
    small = cv2.resize(grey, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else grey
    bp = band_pass(small, 1.0, 8.0)
    norm, sd = _normalise(bp)
    return WatchFrame(norm, float(f), sd)


@dataclass(frozen=True)
class FrameShift:
    dx_px: float  # full-resolution px: the content moved by (dx, dy) from the reference to this frame
    dy_px: float
    response: float  # phase-correlation peak (0..1)
    similarity: float  # NCC over the common part at the shift (1: same picture)
    texture: bool  # both frames have something to see

    @property
    def magnitude_px(self) -> float:
        return math.hypot(self.dx_px, self.dy_px)


def _window(shape: tuple[int, int]) -> np.ndarray:
    return cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)


def frame_shift(ref: WatchFrame, cur: WatchFrame) -> FrameShift:
    """How the content of `cur` moved against `ref` (both from `prepare_watch_frame`, same size)."""
    a, b = ref.image, cur.image
    if a.shape != b.shape:
        raise ValueError(f"frames differ in size ({a.shape} vs {b.shape}); re-reference after a mode change")
    texture = min(ref.texture_sd, cur.texture_sd) >= MIN_TEXTURE_SD
    (dx, dy), response = cv2.phaseCorrelate(a, b, _window(a.shape))
    ix, iy = int(round(dx)), int(round(dy))
    h, w = a.shape
    if abs(ix) >= w // 2 or abs(iy) >= h // 2:
        sim = 0.0
    else:
        pa = a[max(0, -iy):h - max(0, iy), max(0, -ix):w - max(0, ix)]
        pb = b[max(0, iy):h - max(0, -iy), max(0, ix):w - max(0, -ix)]
        pa, _ = _normalise(pa)
        pb, _ = _normalise(pb)
        sim = float((pa * pb).mean())
    return FrameShift(dx * ref.scale, dy * ref.scale, float(response), sim, texture)


# --- a view on an overview ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Location:
    """Where the view's centre lies on the overview (overview px), and how sure that is."""

    x_px: float
    y_px: float
    score: float  # NCC of the best match (band-passed), at full resolution
    second_score: float  # best full-resolution NCC of another candidate place (-1: none)
    coarse_score: float  # the coarse NCC of the place chosen
    found: bool
    reason: str = ""


MIN_SCORE = 0.35
MIN_MARGIN = 0.12  # the best match must beat the best elsewhere by this much (NCC at full resolution)
CANDIDATES = 5  # coarse peaks verified at full resolution


def view_in_overview_frame(view_rgb: np.ndarray, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The view (luma) resampled into the overview's pixel frame with the 2×2 map `m` (overview px per view
    px), and a mask of the pixels it covers; the view's centre lands on the output's centre."""
    grey = to_luma(view_rgb)
    h, w = grey.shape
    m = np.asarray(m, float)
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [-w / 2, h / 2], [w / 2, h / 2]]) @ m.T
    ow = max(8, int(math.ceil(np.ptp(corners[:, 0]))))
    oh = max(8, int(math.ceil(np.ptp(corners[:, 1]))))
    # output = m · (input − centre_in) + centre_out; shrink with area averaging first so no aliasing
    s = math.sqrt(abs(np.linalg.det(m)))
    if s < 0.7:
        k = 1.0 / s
        grey = cv2.resize(grey, (max(8, int(round(w / k))), max(8, int(round(h / k)))), interpolation=cv2.INTER_AREA)
        m = m * (w / grey.shape[1])
        h, w = grey.shape
    c_in = np.array([(w - 1) / 2, (h - 1) / 2])
    c_out = np.array([(ow - 1) / 2, (oh - 1) / 2])
    aff = np.hstack([m, (c_out - m @ c_in)[:, None]]).astype(np.float32)
    out = cv2.warpAffine(grey, aff, (ow, oh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.warpAffine(np.ones_like(grey), aff, (ow, oh), flags=cv2.INTER_NEAREST,
                          borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.erode(mask, np.ones((5, 5), np.uint8))  # the edge pixels blend with the empty border
    return out, mask


def _crop_valid(template: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """The largest centred axis-aligned block of the template fully covered (a rotated view leaves its
    bounding box's corners empty): the bounding box, shrunk evenly until no empty pixel is left."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = int(ys.min()), int(ys.max()) + 1, int(xs.min()), int(xs.max()) + 1
    aspect = (x1 - x0) / max(1, y1 - y0)
    dx, dy = (max(1, round(aspect)), 1) if aspect >= 1 else (1, max(1, round(1 / aspect)))
    while (y1 - y0) > 8 and (x1 - x0) > 8 and mask[y0:y1, x0:x1].min() == 0:
        y0, y1, x0, x1 = y0 + dy, y1 - dy, x0 + dx, x1 - dx
    return template[y0:y1, x0:x1], (x0, y0)


def _match(image: np.ndarray, templ: np.ndarray) -> np.ndarray:
    return cv2.matchTemplate(image, templ, cv2.TM_CCOEFF_NORMED)


def _subpixel_peak(c: np.ndarray, ix: int, iy: int) -> tuple[float, float]:
    """Peak of a correlation surface to subpixel: a parabola through the 3 values along each axis."""
    def vertex(m1: float, c0: float, p1: float) -> float:
        den = m1 - 2 * c0 + p1
        return 0.0 if den >= 0 else max(-0.5, min(0.5, 0.5 * (m1 - p1) / den))

    h, w = c.shape
    fx = vertex(c[iy, ix - 1], c[iy, ix], c[iy, ix + 1]) if 0 < ix < w - 1 else 0.0
    fy = vertex(c[iy - 1, ix], c[iy, ix], c[iy + 1, ix]) if 0 < iy < h - 1 else 0.0
    return ix + fx, iy + fy


def locate(view_rgb: np.ndarray, m: np.ndarray, coarse: np.ndarray, coarse_factor: float,
           window: Callable[[int, int, int, int], np.ndarray], *, min_score: float = MIN_SCORE,
           min_margin: float = MIN_MARGIN) -> Location:
    """Find the view on an overview. `m`: overview px per view px (2×2); `coarse`: the whole overview's luma
    reduced by `coarse_factor`; `window(x0, y0, w, h)`: the overview's luma at full resolution over that
    region (overview px; outside the overview filled with its background)."""
    templ_full, mask = view_in_overview_frame(view_rgb, m)
    templ_full, (ox, oy) = _crop_valid(templ_full, mask)
    th, tw = templ_full.shape
    # centre of the view within the cropped template, in overview px
    cx = (mask.shape[1] - 1) / 2 - ox
    cy = (mask.shape[0] - 1) / 2 - oy

    # coarse: the whole overview
    k = coarse_factor
    sig = 1.0
    tc = cv2.resize(templ_full, (max(4, int(round(tw / k))), max(4, int(round(th / k)))), interpolation=cv2.INTER_AREA)
    if tc.shape[0] >= coarse.shape[0] or tc.shape[1] >= coarse.shape[1]:
        return Location(0.0, 0.0, 0.0, 0.0, 0.0, False, "the view is larger than the overview")
    tbp, tsd = _normalise(band_pass(tc, sig, 6 * sig))
    if tsd < MIN_TEXTURE_SD:
        return Location(0.0, 0.0, 0.0, 0.0, 0.0, False, f"the view has nothing to match (texture sd {tsd:.2f})")
    cc = _match(band_pass(coarse, sig, 6 * sig), tbp)
    # the best few coarse peaks (each suppressing a template-sized neighbourhood) are each verified at full
    # resolution: a weakly textured view can rank the right place second at the coarse scale
    ry, rx = max(2, tc.shape[0] // 2), max(2, tc.shape[1] // 2)
    peaks = []
    ex = cc.copy()
    for _ in range(CANDIDATES):
        iy, ix = np.unravel_index(int(np.argmax(ex)), ex.shape)
        if peaks and ex[iy, ix] < max(0.0, peaks[0][0] - 0.3):
            break
        peaks.append((float(ex[iy, ix]), int(ix), int(iy)))
        ex[max(0, iy - ry):iy + ry + 1, max(0, ix - rx):ix + rx + 1] = -1.0
    best_coarse = peaks[0][0]

    # fine: a window around each candidate at full resolution, searched a few coarse pixels around it
    margin = int(math.ceil(3 * k)) + 4
    tf, _ = _normalise(band_pass(templ_full, 1.0, 8.0))
    found = []
    for c_score, ix, iy in peaks:
        x0 = int(round(ix * k)) - margin
        y0 = int(round(iy * k)) - margin
        region = window(x0, y0, tw + 2 * margin, th + 2 * margin).astype(np.float32)
        cf = _match(band_pass(region, 1.0, 8.0), tf)
        fy, fx = np.unravel_index(int(np.argmax(cf)), cf.shape)
        sx, sy = _subpixel_peak(cf, int(fx), int(fy))
        found.append((float(cf[fy, fx]), x0 + sx + cx, y0 + sy + cy, c_score))
    found.sort(key=lambda f: -f[0])
    score, x, y, coarse_score = found[0]
    # the best elsewhere: another candidate that did not converge onto the same place
    others = [f[0] for f in found[1:] if math.hypot(f[1] - x, f[2] - y) > 0.25 * min(tw, th)]
    second = max(others) if others else -1.0
    reason = ""
    if score < min_score:
        reason = f"best match too weak (NCC {score:.2f} < {min_score})"
    elif score - second < min_margin:
        reason = (f"ambiguous: the best match (NCC {score:.2f}) is not clearly better than another place "
                  f"({second:.2f})")
    return Location(float(x), float(y), score, second, coarse_score, not reason, reason)
