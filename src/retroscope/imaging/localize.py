"""The camera as a position sensor: image motion between live frames, and where a view lies on an overview.

- `FrameShift` / `frame_shift`: the shift of a live frame against a reference frame, on frames reduced to
  about 320 px wide and band-passed (difference of Gaussians: lamp flicker, exposure and shading changes
  drop out, and a frame is normalised to zero mean and unit variance), by windowed phase correlation; the
  **similarity** is the normalised cross-correlation of the two frames over their common part at that shift
  (1: the same picture; about 0: unrelated pictures — a displacement beyond the field).
- `locate`: where a view lies on an overview mosaic, coarse to fine. The view is first mapped into the
  overview's pixel frame with `M = A_overview · A_view⁻¹` (scale and rotation between the two objectives and
  camera modes, from their calibrated matrices), then searched over the whole overview at a coarse scale by
  normalised cross-correlation, the hit refined at full resolution in small windows and to subpixel by a
  paraboloid through the correlation peak. The correlation is **masked**: each place is scored over the part
  of the view that lies on the overview (its edges, a tile the scan did not take), both sides' mean and
  variance over that overlap only, so a view half off the overview still scores what its half on it matches;
  a place counts when at least `MIN_OVERLAP` of the view lies on the overview, and coarse places are ranked
  by NCC·√overlap (a small overlap's chance correlation is wider). The result says how good the best match is
  and how much better than the best match elsewhere; `found` is false when either is too low (blank glass, a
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
    score: float  # NCC of the best match (band-passed, over the part of the view on the overview), full resolution
    second_score: float  # best full-resolution NCC of another candidate place (-1: none)
    coarse_score: float  # the coarse NCC of the place chosen
    found: bool
    reason: str = ""
    overlap: float = 0.0  # the fraction of the view that lies on the overview there


MIN_SCORE = 0.35
MIN_MARGIN = 0.12  # the best match must beat the best elsewhere by this much (NCC at full resolution)
CANDIDATES = 5  # coarse peaks verified at full resolution
MIN_OVERLAP = 0.3  # a place counts when at least this fraction of the view lies on the overview
MIN_SAMPLES = 400  # ... and its overlap holds this many independent samples (full-resolution px / SAMPLE_AREA_PX)
SAMPLE_AREA_PX = 16.0  # the band-pass (σ 1–8 px) correlates neighbours over about 4×4 px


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


def _box_sums(x: np.ndarray, th: int, tw: int) -> np.ndarray:
    """The sum of `x` over every th×tw placement (valid placements only), exact from the integral image."""
    s = cv2.integral(x.astype(np.float64, copy=False))
    return s[th:, tw:] - s[:-th, tw:] - s[th:, :-tw] + s[:-th, :-tw]


def _masked_ncc(image: np.ndarray, covered: np.ndarray, templ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NCC of `templ` at every placement over `image`, over the pixels `covered` only (both sides' mean and
    variance over that overlap: a view half off the overview scores what its half on it matches), and the
    overlap's size (px) per placement. `image` is zero where not covered."""
    th, tw = templ.shape
    m = covered.astype(np.float32)
    im = image.astype(np.float32) * m
    t = templ.astype(np.float32)
    n = _box_sums(m, th, tw)
    s_i = _box_sums(im, th, tw)
    s_ii = _box_sums(im * im, th, tw)

    def ccorr(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return cv2.matchTemplate(a, b, cv2.TM_CCORR).astype(np.float64)

    s_t, s_tt, s_it = ccorr(m, t), ccorr(m, t * t), ccorr(im, t)
    nn = np.maximum(n, 1.0)
    var_i = s_ii - s_i * s_i / nn
    var_t = s_tt - s_t * s_t / nn
    den = np.sqrt(np.maximum(var_i, 0.0) * np.maximum(var_t, 0.0))
    ok = (n >= 16) & (den > 1e-6 * nn)
    ncc = np.where(ok, (s_it - s_i * s_t / nn) / np.where(ok, den, 1.0), -1.0)
    return np.clip(ncc, -1.0, 1.0).astype(np.float32), n


def masked_band_pass(grey: np.ndarray, covered: np.ndarray, low_sigma: float, high_sigma: float) -> np.ndarray:
    """`band_pass` over the covered pixels only (normalised convolution: an edge of the overview is no
    texture), zero elsewhere."""
    m = covered.astype(np.float32)
    g = grey.astype(np.float32) * m

    def blur(sigma: float) -> np.ndarray:
        return cv2.GaussianBlur(g, (0, 0), sigma) / np.maximum(cv2.GaussianBlur(m, (0, 0), sigma), 1e-3)

    return (blur(low_sigma) - blur(high_sigma)) * m


def _subpixel_peak(c: np.ndarray, ix: int, iy: int) -> tuple[float, float]:
    """Peak of a correlation surface to subpixel: a parabola through the 3 values along each axis."""
    def vertex(m1: float, c0: float, p1: float) -> float:
        den = m1 - 2 * c0 + p1
        return 0.0 if den >= 0 else max(-0.5, min(0.5, 0.5 * (m1 - p1) / den))

    h, w = c.shape
    fx = vertex(c[iy, ix - 1], c[iy, ix], c[iy, ix + 1]) if 0 < ix < w - 1 else 0.0
    fy = vertex(c[iy - 1, ix], c[iy, ix], c[iy + 1, ix]) if 0 < iy < h - 1 else 0.0
    return ix + fx, iy + fy


def _inside(shape: tuple[int, int]) -> Callable[[int, int, int, int], np.ndarray]:
    """`covered` for an overview that covers its whole `shape` (h, w) (full-resolution px)."""
    full_h, full_w = shape

    def covered(x0: int, y0: int, w: int, h: int) -> np.ndarray:
        out = np.zeros((h, w), np.float32)
        xs, ys, xe, ye = max(0, x0), max(0, y0), min(full_w, x0 + w), min(full_h, y0 + h)
        if xe > xs and ye > ys:
            out[ys - y0:ye - y0, xs - x0:xe - x0] = 1.0
        return out

    return covered


def locate(view_rgb: np.ndarray, m: np.ndarray, coarse: np.ndarray, coarse_factor: float,
           window: Callable[[int, int, int, int], np.ndarray], *, min_score: float = MIN_SCORE,
           min_margin: float = MIN_MARGIN, coarse_covered: np.ndarray | None = None,
           covered: Callable[[int, int, int, int], np.ndarray] | None = None,
           near: tuple[float, float, float] | None = None) -> Location:
    """Find the view on an overview. `m`: overview px per view px (2×2); `coarse`: the whole overview's luma
    reduced by `coarse_factor`; `window(x0, y0, w, h)`: the overview's luma at full resolution over that
    region (overview px; outside the overview filled with its background). `coarse_covered` (the coarse map's
    shape) and `covered(x0, y0, w, h)` (full resolution) say where the overview has tiles (default: all of
    the coarse map's extent); the view may hang off it by up to 1 − `MIN_OVERLAP`, and is scored over the
    part that lies on it. `near` = (x, y, radius) in overview px: the view's centre is known to lie within
    radius of (x, y) (a move of known size from a place found before): only there is searched, at full
    resolution (no other place is compared: the prior is the significance)."""
    templ_full, mask = view_in_overview_frame(view_rgb, m)
    templ_full, (ox, oy) = _crop_valid(templ_full, mask)
    th, tw = templ_full.shape
    # centre of the view within the cropped template, in overview px
    cx = (mask.shape[1] - 1) / 2 - ox
    cy = (mask.shape[0] - 1) / 2 - oy
    k = coarse_factor
    if covered is None:
        covered = _inside((int(coarse.shape[0] * k), int(coarse.shape[1] * k)))

    sig = 1.0
    tc = cv2.resize(templ_full, (max(4, int(round(tw / k))), max(4, int(round(th / k)))), interpolation=cv2.INTER_AREA)
    if near is None and (tc.shape[0] >= coarse.shape[0] or tc.shape[1] >= coarse.shape[1]):
        return Location(0.0, 0.0, 0.0, 0.0, 0.0, False, "the view is larger than the overview")
    tbp, tsd = _normalise(band_pass(tc, sig, 6 * sig))
    if tsd < MIN_TEXTURE_SD:
        return Location(0.0, 0.0, 0.0, 0.0, 0.0, False, f"the view has nothing to match (texture sd {tsd:.2f})")

    # candidates: (coarse score, top-left of the template in full-resolution overview px)
    cands: list[tuple[float, float, float]] = []
    if near is None:
        # coarse: the whole overview, padded so the view can hang off its edges by up to 1 − MIN_OVERLAP
        cov = np.ones(coarse.shape, np.float32) if coarse_covered is None else coarse_covered.astype(np.float32)
        py, px = int(math.ceil((1 - MIN_OVERLAP) * tc.shape[0])), int(math.ceil((1 - MIN_OVERLAP) * tc.shape[1]))
        bp = cv2.copyMakeBorder(masked_band_pass(coarse, cov, sig, 6 * sig), py, py, px, px, cv2.BORDER_CONSTANT, 0)
        cov = cv2.copyMakeBorder(cov, py, py, px, px, cv2.BORDER_CONSTANT, 0)
        cc, n = _masked_ncc(bp, cov, tbp)
        frac = n / tc.size
        # ranked by NCC·√overlap (∝ its z-score): a small overlap's chance NCC is wider, so it must match better
        ex = np.where(frac >= MIN_OVERLAP, cc * np.sqrt(np.clip(frac, 0.0, 1.0)), -1.0).astype(np.float32)
        # the best few coarse peaks (each suppressing a template-sized neighbourhood) are each verified at full
        # resolution: a weakly textured view can rank the right place second at the coarse scale
        ry, rx = max(2, tc.shape[0] // 2), max(2, tc.shape[1] // 2)
        best = None
        for _ in range(CANDIDATES):
            iy, ix = np.unravel_index(int(np.argmax(ex)), ex.shape)
            z = float(ex[iy, ix])
            if z <= -1.0 or (best is not None and z < max(0.0, best - 0.3)):
                break
            best = z if best is None else best
            cands.append((float(cc[iy, ix]), (int(ix) - px) * k, (int(iy) - py) * k))
            ex[max(0, iy - ry):iy + ry + 1, max(0, ix - rx):ix + rx + 1] = -1.0
        margin = int(math.ceil(3 * k)) + 4
    else:
        cands.append((-1.0, near[0] - cx, near[1] - cy))
        margin = int(math.ceil(near[2])) + 4

    # fine: a window around each candidate at full resolution, searched a few coarse pixels around it
    tf, _ = _normalise(band_pass(templ_full, 1.0, 8.0))
    min_n = max(MIN_OVERLAP * tw * th, MIN_SAMPLES * SAMPLE_AREA_PX)
    found = []
    for c_score, tx, ty in cands:
        x0 = int(round(tx)) - margin
        y0 = int(round(ty)) - margin
        ww, wh = tw + 2 * margin, th + 2 * margin
        cov = covered(x0, y0, ww, wh)
        if float(cov.sum()) < min_n:
            continue
        region = window(x0, y0, ww, wh).astype(np.float32)
        if cov.min() > 0:  # all on the overview: the plain NCC is the masked one
            cf = _match(band_pass(region, 1.0, 8.0), tf)
            n = np.full(cf.shape, float(tw * th))
        else:
            cf, n = _masked_ncc(masked_band_pass(region, cov, 1.0, 8.0), cov, tf)
            cf = np.where(n >= min_n, cf, -1.0).astype(np.float32)
        fy, fx = np.unravel_index(int(np.argmax(cf)), cf.shape)
        if cf[fy, fx] <= -1.0:
            continue
        sx, sy = _subpixel_peak(cf, int(fx), int(fy))
        found.append((float(cf[fy, fx]), x0 + sx + cx, y0 + sy + cy, c_score, float(n[fy, fx]) / (tw * th)))
    if not found:
        return Location(0.0, 0.0, 0.0, -1.0, cands[0][0] if cands else 0.0, False,
                        f"the view lies on the overview nowhere (less than {MIN_OVERLAP:.0%} of it)")
    found.sort(key=lambda f: -f[0])
    score, x, y, coarse_score, overlap = found[0]
    # the best elsewhere: another candidate that did not converge onto the same place
    others = [f[0] for f in found[1:] if math.hypot(f[1] - x, f[2] - y) > 0.25 * min(tw, th)]
    second = max(others) if others else -1.0
    reason = ""
    if score < min_score:
        reason = f"best match too weak (NCC {score:.2f} < {min_score})"
    elif score - second < min_margin:
        reason = (f"ambiguous: the best match (NCC {score:.2f}) is not clearly better than another place "
                  f"({second:.2f})")
    return Location(float(x), float(y), score, second, coarse_score, not reason, reason, overlap)
