"""Image registration: how the content moved from image A to image B, in pixels.

`register(a, b)` answers "by how much did the content move from A to B?" as `(dx_px, dy_px)` in the image
frame (x = column to the right, y = row downwards): a feature at (x, y) in A is at (x + dx, y + dy) in B.
That is the frame of the camera↔stage matrix (`[dx_px, dy_px] = A · [dx_um, dy_um]`).

Method (two independent measurements):

- **phase correlation**, windowed (Hann) and subpixel: a coarse pass on 4×-reduced images over the whole
  frame finds the shift to a few pixels (it sees shifts up to about half the frame); a fine pass on the
  overlapping parts at full resolution refines it with Guizar-Sicairos upsampled-DFT peak location
  (`upsample` = 1/precision in px). Its `quality` is the height of the normalised correlation peak (0..1:
  1 for identical content, ≈ 0.01 for unrelated noise).
- **template matching** (normalised cross-correlation of a central patch of A over B, coarse then fine,
  parabolic subpixel peak) as a cross-check. `Registration.agree` says whether the two are within
  `agree_px`; callers reject measurements that disagree.

A `prior` (the expected shift, e.g. from the commanded move) resolves the wrap-around ambiguity of
the FFT for shifts beyond half the frame and places the template patch where it will overlap.
Pure functions: arrays in, numbers out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from retroscope.imaging.focus import texture_highpass, to_luma

COARSE_FACTOR = 4
FINE_MAX = (512, 384)  # largest fine-pass window (cols, rows)
MIN_OVERLAP_PX = 48


class RegistrationError(ValueError):
    """The images cannot be registered (shape mismatch, too small, no overlap at the given shift)."""


@dataclass(frozen=True)
class Shift:
    dx_px: float
    dy_px: float
    quality: float  # method's own confidence, 0..1
    method: str

    @property
    def vector(self) -> np.ndarray:
        return np.array([self.dx_px, self.dy_px])


@dataclass(frozen=True)
class Registration:
    """The phase-correlation result with the template-matching cross-check."""

    dx_px: float
    dy_px: float
    quality: float  # phase-correlation peak height, 0..1
    check: Shift | None  # template matching (None if it was not run)
    disagreement_px: float  # |phase − template| (0 when not checked)
    agree: bool

    @property
    def vector(self) -> np.ndarray:
        return np.array([self.dx_px, self.dy_px])

    def ok(self, min_quality: float = 0.02, min_check_quality: float | None = None) -> bool:
        """Both measurements agree and the correlation peak stands out of the noise, or (where
        `min_check_quality` is given) the template match is that good: views that differ in their detail
        (two objectives, one resampled) flatten the phase-correlation peak though they match."""
        if not self.agree:
            return False
        if self.quality >= min_quality:
            return True
        return min_check_quality is not None and self.check is not None and self.check.quality >= min_check_quality


# --- helpers ---------------------------------------------------------------------------------------------

def _prep(image: np.ndarray) -> np.ndarray:
    return to_luma(image)


def _window(shape: tuple[int, int]) -> np.ndarray:
    return cv2.createHanningWindow((shape[1], shape[0]), cv2.CV_32F)


def _cross_power(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalised cross-power spectrum of windowed, mean-removed a and b (its inverse peaks at the shift)."""
    win = _window(a.shape)
    fa = np.fft.fft2((a - a.mean()) * win)
    fb = np.fft.fft2((b - b.mean()) * win)
    r = fb * np.conj(fa)
    mag = np.abs(r)
    r /= mag + 1e-6 * mag.max() + 1e-12
    return r


def _peak_integer(corr: np.ndarray) -> tuple[int, int, float]:
    iy, ix = np.unravel_index(int(np.argmax(corr)), corr.shape)
    h, w = corr.shape
    dy = iy - h if iy > h // 2 else iy
    dx = ix - w if ix > w // 2 else ix
    return int(dx), int(dy), float(corr[iy, ix])


def _upsampled_peak(full: np.ndarray, shape: tuple[int, int], dx0: float, dy0: float,
                    upsample: int) -> tuple[float, float, float]:
    """Guizar-Sicairos: evaluate the inverse DFT of the cross-power spectrum on a fine grid (±0.75 px,
    1/upsample px spacing) around (dx0, dy0) by matrix products; return the refined peak and its height."""
    h, w = shape
    n = int(math.ceil(1.5 * upsample))
    grid = (np.arange(n) - n // 2) / upsample
    fy = np.fft.fftfreq(h)  # cycles per pixel
    fx = np.fft.fftfreq(w)
    ky = np.exp(2j * np.pi * np.outer(dy0 + grid, fy))  # (n, h)
    kx = np.exp(2j * np.pi * np.outer(fx, dx0 + grid))  # (w, n)
    cc = (ky @ full @ kx).real / (h * w)
    iy, ix = np.unravel_index(int(np.argmax(cc)), cc.shape)
    return dx0 + grid[ix], dy0 + grid[iy], float(cc[iy, ix])


def _overlap(shape: tuple[int, int], dx: int, dy: int, max_size: tuple[int, int] | None,
             texture: np.ndarray | None = None):
    """Slices of A and B covering the same content when it moved by (dx, dy); None if too small. A window
    of at most `max_size` is taken at the overlap's centre, or where A is most textured (`texture_map`)."""
    h, w = shape
    x0, x1 = max(0, -dx), min(w, w - dx)
    y0, y1 = max(0, -dy), min(h, h - dy)
    if x1 - x0 < MIN_OVERLAP_PX or y1 - y0 < MIN_OVERLAP_PX:
        return None
    if max_size is not None:
        cw, ch = min(max_size[0], x1 - x0), min(max_size[1], y1 - y0)
        if texture is None:
            cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
            x0, y0 = cx - cw // 2, cy - ch // 2
        else:
            x0, y0 = _most_textured(texture, (cw, ch), (x0, x1 - cw), (y0, y1 - ch))
        x1, y1 = x0 + cw, y0 + ch
    return (slice(y0, y1), slice(x0, x1)), (slice(y0 + dy, y1 + dy), slice(x0 + dx, x1 + dx))


TEXTURE_CELL = 4  # px per cell of the texture map (texture_highpass works at a quarter of the size)


def texture_map(luma: np.ndarray) -> np.ndarray:
    """High-pass energy of the luma per TEXTURE_CELL × TEXTURE_CELL cell: where the image has detail (on a
    sparse section, the tissue; not the glass, whose only pattern is the optics' shading, fixed in the frame)."""
    hp = texture_highpass(luma)
    return hp * hp


def _most_textured(texture: np.ndarray, size: tuple[int, int], xs: tuple[int, int], ys: tuple[int, int]
                   ) -> tuple[int, int]:
    """Origin (px, within xs × ys inclusive) of the size (cols, rows) window holding the most texture."""
    c = TEXTURE_CELL
    kw, kh = max(1, size[0] // c), max(1, size[1] // c)
    ii = cv2.integral(texture.astype(np.float64))
    sums = ii[kh:, kw:] - ii[:-kh, kw:] - ii[kh:, :-kw] + ii[:-kh, :-kw]  # [y, x]: window at cell (y, x)
    gx0, gx1 = -(-xs[0] // c), max(xs[1] // c, -(-xs[0] // c))
    gy0, gy1 = -(-ys[0] // c), max(ys[1] // c, -(-ys[0] // c))
    sub = sums[gy0:gy1 + 1, gx0:gx1 + 1]
    if not sub.size:
        return xs[0], ys[0]
    iy, ix = np.unravel_index(int(np.argmax(sub)), sub.shape)
    return (int(np.clip((gx0 + ix) * c, xs[0], xs[1])), int(np.clip((gy0 + iy) * c, ys[0], ys[1])))


def _check_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if a.shape[:2] != b.shape[:2]:
        raise RegistrationError(f"images differ in size: {a.shape[1]}×{a.shape[0]} vs {b.shape[1]}×{b.shape[0]}")
    if min(a.shape[:2]) < 4 * MIN_OVERLAP_PX // 2:
        raise RegistrationError(f"images too small to register ({a.shape[1]}×{a.shape[0]}; need ≥ "
                                f"{2 * MIN_OVERLAP_PX} px each way)")
    return _prep(a), _prep(b)


# --- phase correlation -----------------------------------------------------------------------------------

def phase_correlation(a: np.ndarray, b: np.ndarray, *, upsample: int = 20,
                      prior: tuple[float, float] | None = None) -> Shift:
    """Subpixel shift of the content from A to B by windowed phase correlation (coarse, then fine)."""
    la, lb = _check_pair(a, b)
    return _phase_correlation(la, lb, upsample, prior)


def _phase_correlation(la: np.ndarray, lb: np.ndarray, upsample: int,
                       prior: tuple[float, float] | None, texture: np.ndarray | None = None) -> Shift:
    if upsample < 1:
        raise ValueError(f"upsample must be ≥ 1 (got {upsample})")
    h, w = la.shape
    f = COARSE_FACTOR if min(h, w) >= 8 * MIN_OVERLAP_PX else 1
    sa = cv2.resize(la, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else la
    sb = cv2.resize(lb, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else lb
    corr = np.fft.ifft2(_cross_power(sa, sb)).real
    cdx, cdy, _ = _peak_integer(corr)
    if prior is not None:  # the FFT sees shifts modulo the frame: take the alias nearest the prior
        ph, pw = sa.shape
        cdx += pw * round((prior[0] / f - cdx) / pw)
        cdy += ph * round((prior[1] / f - cdy) / ph)
    dx, dy = cdx * f, cdy * f
    quality = 0.0
    for _ in range(2):  # fine pass; a second one if the residual moved the overlap a lot
        sl = _overlap((h, w), int(round(dx)), int(round(dy)), FINE_MAX, texture)
        if sl is None:
            raise RegistrationError(f"no usable overlap for a shift of ({dx:.0f}, {dy:.0f}) px in a "
                                    f"{w}×{h} frame")
        ia, ib = int(round(dx)), int(round(dy))
        pa, pb = la[sl[0]], lb[sl[1]]
        r = _cross_power(pa, pb)
        corr = np.fft.ifft2(r).real
        rdx, rdy, _ = _peak_integer(corr)
        fdx, fdy, quality = _upsampled_peak(r, pa.shape, rdx, rdy, upsample)
        dx, dy = ia + fdx, ib + fdy
        if abs(fdx) < 8 and abs(fdy) < 8:
            break
    return Shift(float(dx), float(dy), float(max(quality, 0.0)), "phase_correlation")


# --- template matching -----------------------------------------------------------------------------------

def parabola_vertex(v_m: float, v_0: float, v_p: float) -> float:
    """Sub-pixel offset (−0.5..0.5) of a peak from three samples at −1, 0, +1 (0 at the middle one)."""
    den = v_m - 2 * v_0 + v_p
    return 0.0 if abs(den) < 1e-12 else float(np.clip(0.5 * (v_m - v_p) / den, -0.5, 0.5))


def template_match(a: np.ndarray, b: np.ndarray, *, prior: tuple[float, float] | None = None,
                   patch_fraction: float = 0.4) -> Shift:
    """Shift of the content from A to B by normalised cross-correlation of a patch of A searched over B."""
    la, lb = _check_pair(a, b)
    return _template_match(la, lb, prior, patch_fraction)


def _template_match(la: np.ndarray, lb: np.ndarray, prior, patch_fraction: float,
                    texture: np.ndarray | None = None) -> Shift:
    h, w = la.shape
    f = COARSE_FACTOR if min(h, w) >= 8 * MIN_OVERLAP_PX else 1
    pw, ph = max(16, int(w * patch_fraction)), max(16, int(h * patch_fraction))
    px, py = (0.0, 0.0) if prior is None else prior
    # patch in A placed so that it lands near B's centre after the (expected) move, or (`texture`) on A's
    # most textured part that lands inside B
    x0 = int(np.clip(round((w - pw) / 2 - px), 0, w - pw))
    y0 = int(np.clip(round((h - ph) / 2 - py), 0, h - ph))
    if texture is not None:  # (its fine search, f + 2 px each way, inside B too)
        m = f + 2
        xs = (int(np.clip(m - px, 0, w - pw)), int(np.clip(w - pw - m - px, 0, w - pw)))
        ys = (int(np.clip(m - py, 0, h - ph)), int(np.clip(h - ph - m - py, 0, h - ph)))
        x0, y0 = _most_textured(texture, (pw, ph), xs, ys)
    sa = cv2.resize(la, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else la
    sb = cv2.resize(lb, (w // f, h // f), interpolation=cv2.INTER_AREA) if f > 1 else lb
    tpl = sa[y0 // f:(y0 + ph) // f, x0 // f:(x0 + pw) // f]
    res = cv2.matchTemplate(sb, tpl, cv2.TM_CCOEFF_NORMED)
    _, _, _, loc = cv2.minMaxLoc(res)
    cx, cy = loc[0] * f - (x0 // f) * f, loc[1] * f - (y0 // f) * f  # coarse shift
    # fine pass at full resolution, ±(f + 2) px around the coarse answer
    r = f + 2
    tpl = la[y0:y0 + ph, x0:x0 + pw]
    bx0, by0 = x0 + cx - r, y0 + cy - r
    bx0c, by0c = max(0, bx0), max(0, by0)
    bx1, by1 = min(w, x0 + cx + pw + r), min(h, y0 + cy + ph + r)
    region = lb[by0c:by1, bx0c:bx1]
    if region.shape[0] < ph or region.shape[1] < pw:
        return Shift(float(cx), float(cy), 0.0, "template_match")
    res = cv2.matchTemplate(region, tpl, cv2.TM_CCOEFF_NORMED)
    _, score, _, (mx, my) = cv2.minMaxLoc(res)
    sx = parabola_vertex(res[my, mx - 1], res[my, mx], res[my, mx + 1]) if 0 < mx < res.shape[1] - 1 else 0.0
    sy = parabola_vertex(res[my - 1, mx], res[my, mx], res[my + 1, mx]) if 0 < my < res.shape[0] - 1 else 0.0
    dx = bx0c + mx + sx - x0
    dy = by0c + my + sy - y0
    return Shift(float(dx), float(dy), float(max(score, 0.0)), "template_match")


# --- both ------------------------------------------------------------------------------------------------

def register(a: np.ndarray, b: np.ndarray, *, prior: tuple[float, float] | None = None, upsample: int = 20,
             check: bool = True, agree_px: float = 1.0) -> Registration:
    """How the content moved from A to B: phase correlation, cross-checked by template matching."""
    la, lb = _check_pair(a, b)
    pc = _phase_correlation(la, lb, upsample, prior)
    if not check:
        return Registration(pc.dx_px, pc.dy_px, pc.quality, None, 0.0, True)

    def checked(pc: Shift, texture: np.ndarray | None) -> Registration:
        tm = _template_match(la, lb, (pc.dx_px, pc.dy_px) if prior is None else prior, 0.4, texture)
        dis = float(math.hypot(pc.dx_px - tm.dx_px, pc.dy_px - tm.dy_px))
        return Registration(pc.dx_px, pc.dy_px, pc.quality, tm, dis, dis <= agree_px)

    first = checked(pc, None)
    if first.agree:
        return first
    # a second opinion from where A has detail: on a sparse section the centre (where the fine window and the
    # template sit) can be glass, whose only pattern is the shading fixed in the frame; the template then
    # matched that, 0 px away at NCC 0.93, where the tissue moved 250 px (bench generalize seed 1, microscope 9)
    texture = texture_map(la)
    second = checked(_phase_correlation(la, lb, upsample, prior, texture), texture)
    return second if second.agree else first
