"""Tile stitching: pairwise registration of overlapping neighbours, then all positions solved at once.

Frames and conventions (DESIGN.md): a tile's **position** `p = (x_px, y_px)` is where its pixel (0, 0) lies in
the mosaic, in image pixels (x = column, y = row). When the stage moves by `d` µm the image content moves by
`A·d` px, so the field now shows what sat `A·d` px up-left of it: `p = −A·s` for a stage position `s` (up to a
constant). The caller gives the **predicted** positions (from the stage: commanded or measured µm through the
calibrated `A`) and the tiles; this module returns the **solved** positions.

1. **Candidate pairs**: tiles whose predicted footprints overlap by at least `min_overlap_px` along the
   shorter side (neighbours in the grid, diagonals only when they really overlap).
2. **Pairwise registration** (`register_pair`): the predicted overlap strips plus a margin are cropped from
   both tiles (flat-field corrected when a gain is given), shortened along the seam to the stretch with the
   most texture in *both* directions, and band-passed (difference of Gaussians, σ 1.5–12 px: nuclei-scale
   texture; shading, vignetting residue and tissue/glass edges removed; filtered with the tile around the
   crop, and replicating, not mirroring, the tile's own border). The integer shift maximises the
   **masked NCC** over the exact overlap of the two crops at each candidate shift (within a radius of the
   stage's prediction, at half resolution, then uphill at full resolution); it is refined on the common
   content by partially whitened phase correlation with upsampled-DFT peak location. The refinement must stay
   on the peak it refines: when it lands more than `AGREE_PX` from the NCC's own sub-pixel vertex (parabolas
   through the peak), it has followed noise (overlaps of glass with a few blurred specks: 3–4 px off) and the
   vertex is taken instead (`agree` False, `disagreement_px` recorded). (Windowed phase correlation of the
   raw strips, as in `retroscope.imaging.registration`, locks onto the window/shading pattern when one tile
   is defocused or the true overlap sits at the edge of the crops: 20–40 px errors with NCC > 0.9.) The
   **quality** is the NCC of the band-passed overlap at the measured (integer) shift. A pair is rejected
   when the band-passed overlap has no texture (empty glass, lumina), the coarse match is not significant
   (a second peak outside the best one's lobe reaches `MAX_SECOND_RATIO` of it, or the peak's robust z-score
   over the searched surface is under `MIN_SIGNIFICANCE`: a repetitive or near-empty overlap gives no
   measurement, never a wrong one), the quality is below `min_quality`, or the shift disagrees with the stage
   prediction by more than `max_stage_error_px`.
3. **Global alignment** (`solve_positions`): weighted least squares over all accepted pair offsets at once
   (`p_j − p_i = m_ij`, weight from the quality), with a weak prior tying every tile to its predicted
   position (weight `1/ANCHOR_SIGMA_PX²`, orders of magnitude below a registration's): it fixes the gauge
   and anchors a tile with no good neighbour at its stage position and a disconnected group at the mean of its
   stage positions (both then placed by the stage model). It is that weak because its pull adds up over a
   group: at 30 px, the 823 tiles a few pairs tied to the rest of a 50 × 50 scan pulled those pairs 1.7 px
   off, and the solve dropped them as outliers. Outliers are rejected iteratively,
   on **leave-one-out** residuals (closed form; a wrong pair in a loop of pairs shares its misfit with the
   loop, and its own residual can stay under any threshold): among the pairs sharing the largest one, those
   whose two estimators disagreed first, then the one the stage finds least plausible (disagreement in units
   of `stage_sigma_px`), the first whose leave-one-out residual exceeds `max(outlier_px, outlier_k · robust
   σ)` is dropped, and the system solved again. A pair no other pair checks (a bridge) cannot be tested:
   a tile that hangs on one *weak* pair (`_weak`) is placed by the stage model instead, and every tile
   placed by the stage is listed (`Alignment.stage_placed`) with its uncertainty (the stage's σ).

Pure functions: arrays in, numbers out; tiles may be given lazily (a callable `i → array`) so that a big scan
is never held in memory at once.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np
from scipy.fft import irfft2, next_fast_len, rfft2
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from retroscope.imaging.focus import to_luma
from retroscope.imaging.registration import RegistrationError, parabola_vertex
from retroscope.priority import lower_thread_priority, single_threaded_blas

TileSource = Callable[[int], np.ndarray] | Sequence[np.ndarray]

DEFAULT_MIN_QUALITY = 0.3  # NCC of the overlap at the measured shift
DEFAULT_MAX_STAGE_ERROR_PX = 250.0
STAGE_REFUSAL = "shift disagrees with the stage"  # the last check a pair fails: it passed all the others
DEFAULT_STAGE_SIGMA_PX = 30.0  # one stage move's error: the scale of its disagreement with a registration
ANCHOR_SIGMA_PX = 1000.0  # the solve's tie of each tile to its stage position: the gauge, not a measurement
MIN_TEXTURE_SD = 2.0  # DN: an overlap flatter than this (after flat-field) is empty glass
MIN_OVERLAP_PX = 48
DEFAULT_MARGIN_PX = 32  # crops grown by this across the seam: room for the stage's error
MIN_CROP_PX = 96
REGISTRAR_NICE = 10  # retroscope.imaging.registration registers images of at least this size each way


@dataclass(frozen=True)
class PairShift:
    """One measured pair: `offset` = p_j − p_i (px) as registered, beside the stage's prediction."""

    i: int
    j: int
    predicted: tuple[float, float]
    offset: tuple[float, float] | None  # None when registration failed outright
    quality: float  # NCC of the overlap at the measured offset (0..1)
    agree: bool  # the phase-correlation refinement stayed on the NCC's peak (else the NCC's vertex was used)
    disagreement_px: float
    accepted: bool
    reason: str = ""  # why rejected ("" when accepted)
    # the coarse search's peak against its surface: robust z-score, and the best value outside the peak's lobe
    # over the peak (None: measured before these were recorded)
    significance: float | None = None
    second_ratio: float | None = None

    @property
    def stage_error_px(self) -> float:
        if self.offset is None:
            return float("nan")
        return math.hypot(self.offset[0] - self.predicted[0], self.offset[1] - self.predicted[1])

    def as_dict(self) -> dict:
        d = asdict(self)
        d["stage_error_px"] = self.stage_error_px
        return d


@dataclass
class Alignment:
    """Solved positions (px, mosaic frame) and how they were obtained."""

    positions: np.ndarray  # (n, 2) x, y
    predicted: np.ndarray  # (n, 2)
    registered: np.ndarray  # (n,) bool: tied by accepted pairs to the main (largest) group
    pairs: list[PairShift]
    # tiles linked by accepted pairs, largest first; groups after the first are placed by their stage mean
    groups: list[list[int]] = field(default_factory=list)
    used: list[int] = field(default_factory=list)  # indices into pairs used in the final solve
    outliers: list[int] = field(default_factory=list)  # indices into pairs rejected by the global solve
    residual_rms_px: float = 0.0
    residual_max_px: float = 0.0
    register_s: float = 0.0
    solve_s: float = 0.0
    pairs_reused: int = 0  # pairs measured before (while the scan ran), not registered again
    # tiles whose place rests on the stage model, with its uncertainty: {"tile", "uncertainty_px", "why"}
    stage_placed: list[dict] = field(default_factory=list)
    bridged: list[int] = field(default_factory=list)  # refused pairs taken as bridges (_bridges)

    @property
    def unregistered(self) -> list[int]:
        """Tiles not tied to the main group: without any good pair, or in a detached group."""
        return [int(i) for i in np.flatnonzero(~self.registered)]

    @property
    def detached_groups(self) -> list[list[int]]:
        """Groups registered among themselves but not to the main group (their place rests on the stage)."""
        return [list(map(int, g)) for g in self.groups[1:]]

    def summary(self) -> dict:
        return {"tiles": int(len(self.positions)), "pairs": len(self.pairs), "pairs_used": len(self.used),
                "outliers": len(self.outliers), "unregistered": self.unregistered,
                "detached_groups": self.detached_groups,
                "residual_rms_px": self.residual_rms_px, "residual_max_px": self.residual_max_px,
                "register_s": self.register_s, "solve_s": self.solve_s, "pairs_reused": self.pairs_reused,
                "stage_placed": self.stage_placed}


# --- helpers ----------------------------------------------------------------------------------------------

def _get(tiles: TileSource, i: int) -> np.ndarray:
    return tiles(i) if callable(tiles) else tiles[i]


def _luma(tile: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    g = to_luma(tile)
    if gain is not None:
        g = cv2.multiply(g, gain)
    return g


def luma_gain(gain: np.ndarray | None) -> np.ndarray | None:
    """A single-channel gain for luma from a per-channel flat-field gain (h, w[, 3])."""
    if gain is None:
        return None
    g = np.asarray(gain, np.float32)
    return g.mean(axis=2).astype(np.float32) if g.ndim == 3 else g


def candidate_pairs(predicted: np.ndarray, tile_shape: tuple[int, int],
                    min_overlap_px: float = MIN_OVERLAP_PX, diagonals: bool = False) -> list[tuple[int, int]]:
    """Pairs (i < j) whose predicted footprints overlap by ≥ min_overlap_px in both directions; without
    `diagonals`, only pairs sharing a side (overlapping by more than half the tile along it), not corners."""
    p = np.asarray(predicted, float)
    out = []
    for i in range(len(p)):
        ok = _overlapping(p[i + 1:] - p[i], tile_shape, min_overlap_px, diagonals)
        for k in np.flatnonzero(ok):
            out.append((i, i + 1 + int(k)))
    return out


def _overlapping(d: np.ndarray, tile_shape: tuple[int, int], min_overlap_px: float, diagonals: bool) -> np.ndarray:
    """For offsets `d` (n, 2) between tile origins: do the footprints overlap as `candidate_pairs` asks?"""
    h, w = tile_shape[:2]
    d = np.asarray(d, float).reshape(-1, 2)
    ox = w - np.abs(d[:, 0])
    oy = h - np.abs(d[:, 1])
    ok = (ox >= min_overlap_px) & (oy >= min_overlap_px)
    if not diagonals:
        ok &= (ox > w / 2) | (oy > h / 2)
    return ok


def overlap_windows(offset: tuple[float, float], tile_shape: tuple[int, int], margin_px: int
                    ) -> tuple[tuple[slice, slice], tuple[slice, slice], tuple[float, float]] | None:
    """Crops of tile i and tile j holding their predicted overlap (tile j at `offset` from tile i), grown by
    `margin_px` along each axis where the overlap is thin (under half the tile), and the prior: the predicted
    shift of the content from crop i to crop j. None if the predicted overlap is too small."""
    h, w = tile_shape[:2]
    out = []
    for o_f, n in ((float(offset[0]), w), (float(offset[1]), h)):
        o = int(round(o_f))
        if n - abs(o) < MIN_OVERLAP_PX:
            return None
        m = max(margin_px, MIN_CROP_PX - (n - abs(o))) if n - abs(o) < n / 2 else 0  # registration needs ≥ 96
        if o >= 0:
            a0, b1 = max(0, o - m), min(n, n - o + m)
            length = min(n - a0, b1)
            b0 = 0
        else:
            b0, a1 = max(0, -o - m), min(n, n + o + m)
            length = min(n - b0, a1)
            a0 = 0
        # FFT-friendly length (2^a·3^b·5^c): trim both crops alike, half at each end (the prior is unchanged)
        trim = length - _smooth_below(length)
        a0, b0, length = a0 + trim // 2, b0 + trim // 2, length - trim
        # content at crop-i coordinate c (tile i: a0 + c) is at tile j: a0 + c − o, crop j: a0 + c − o − b0
        out.append((slice(a0, a0 + length), slice(b0, b0 + length), a0 - b0 - o_f))
    (xa, xb, px), (ya, yb, py) = out
    return (ya, xa), (yb, xb), (px, py)


def _smooth_below(n: int) -> int:
    """The largest 2^a·3^b·5^c ≤ n."""
    for m in range(n, 0, -1):
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
    return 1


SEGMENT_MAX = (640, 480)  # longest stretch of a seam registered (cols, rows): the most textured part of it


def _best_segment(la: np.ndarray, sa: tuple[slice, slice], sb: tuple[slice, slice]
                  ) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Shorten the crops along the seam to the most textured stretch (both crops alike: the prior holds)."""
    ya, xa = sa
    yb, xb = sb
    h, w = ya.stop - ya.start, xa.stop - xa.start
    if w >= h and w > SEGMENT_MAX[0]:
        n, axis = SEGMENT_MAX[0], 0
    elif h > w and h > SEGMENT_MAX[1]:
        n, axis = SEGMENT_MAX[1], 1
    else:
        return sa, sb
    # texture in both directions (the smaller of the x and y gradient energies of the band-passed crop), so
    # that a straight edge (tissue against glass) does not pick a stretch that fixes only one coordinate
    crop = _band(la[sa])
    gx = np.diff(crop, axis=1)[:-1, :] ** 2
    gy = np.diff(crop, axis=0)[:, :-1] ** 2
    ax = 0 if axis == 0 else 1
    ex = np.cumsum(np.concatenate([[0.0], gx.sum(axis=ax, dtype=np.float64)]))
    ey = np.cumsum(np.concatenate([[0.0], gy.sum(axis=ax, dtype=np.float64)]))
    length = len(ex) - 1
    starts = np.arange(0, max(1, length - n + 1), 16)
    score = np.minimum(ex[np.minimum(starts + n, length)] - ex[starts], ey[np.minimum(starts + n, length)] - ey[starts])
    best = int(starts[int(np.argmax(score))])
    if axis == 0:
        return (ya, slice(xa.start + best, xa.start + best + n)), (yb, slice(xb.start + best, xb.start + best + n))
    return (slice(ya.start + best, ya.start + best + n), xa), (slice(yb.start + best, yb.start + best + n), xb)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def register_pair(a: np.ndarray, b: np.ndarray, predicted: tuple[float, float], *, i: int = 0, j: int = 1,
                  gain: np.ndarray | None = None, margin_px: int = 0,
                  min_quality: float = DEFAULT_MIN_QUALITY,
                  max_stage_error_px: float = DEFAULT_MAX_STAGE_ERROR_PX, upsample: int = 10) -> PairShift:
    """Measure p_j − p_i from the overlap of tiles a (i) and b (j) whose predicted offset is `predicted`."""
    pred = (float(predicted[0]), float(predicted[1]))
    g = luma_gain(gain)
    la = a if a.ndim == 2 and a.dtype == np.float32 else _luma(a, g)
    lb = b if b.ndim == 2 and b.dtype == np.float32 else _luma(b, g)
    return _register_luma(la, lb, pred, i, j, margin_px, min_quality, max_stage_error_px, upsample)


# --- band-passed phase correlation of overlap strips -----------------------------------------------------

BAND_LOW_SIGMA = 12.0  # px: the smooth part removed before windowing (shading, tissue/glass edges)
BAND_HIGH_SIGMA = 1.5  # px: sensor noise removed
MIN_HP_SD = 1.0  # DN: band-passed SD below which an overlap has no texture (glass, lumen)...
# ...unless its coarse peak stands out this clearly (z, runner-up ratio): a few faint specks of debris on glass
# (0.5-0.8 DN) match at z 37-65, ratio 0.1-0.5, right to 0.1 px where textured pairs check them but off by
# 1-1.5 px at times; band-passed noise alone (0.4 DN) scores z 2-10. Such a pair only joins groups (`_bridges`)
CLEAR_SIGNIFICANCE = 24.0
CLEAR_SECOND_RATIO = 0.5
FAINT_REFUSAL = "faint texture in the overlap"  # a clear match on faint texture: every other check passed


def _band(x: np.ndarray) -> np.ndarray:
    """Band-pass (difference of Gaussians): keeps nuclei-scale texture, drops shading and noise. The image's
    border is replicated: mirrored, tissue cut by a tile's edge becomes a false edge that is not at the same
    place in the neighbour's tile (1.4 px off on the reference scan)."""
    # the wide Gaussian as three box passes (same variance; cost independent of σ)
    k = int(round(math.sqrt(4 * BAND_LOW_SIGMA ** 2 + 1))) | 1
    low = x
    for _ in range(3):
        low = cv2.blur(low, (k, k), borderType=cv2.BORDER_REPLICATE)
    return cv2.GaussianBlur(x, (0, 0), BAND_HIGH_SIGMA, borderType=cv2.BORDER_REPLICATE) - low


BAND_PAD_PX = 36  # the band-pass's reach (three box passes of the wide Gaussian: 3 · 12 px)


def _band_in(tile: np.ndarray, crop: tuple[slice, slice]) -> np.ndarray:
    """The band-passed crop of a tile, filtered with the tile around it: filtered alone, the crop's border
    would stand in for content the tile has, differently in the two tiles of a pair."""
    ys, xs = crop
    y0, x0 = max(0, ys.start - BAND_PAD_PX), max(0, xs.start - BAND_PAD_PX)
    y1, x1 = min(tile.shape[0], ys.stop + BAND_PAD_PX), min(tile.shape[1], xs.stop + BAND_PAD_PX)
    return _band(tile[y0:y1, x0:x1])[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]


FINE_WHITEN = 0.5


def _xpower(a: np.ndarray, b: np.ndarray, whiten: float = 1.0) -> np.ndarray:
    """Cross-power spectrum of windowed a, b (whitened to the power `whiten`: 1 = phase correlation, 0 =
    plain cross-correlation), without the lowest frequencies (period > 24 px)."""
    h, w = a.shape
    win = cv2.createHanningWindow((w, h), cv2.CV_32F)
    fa = np.fft.rfft2((a - a.mean()) * win)
    fb = np.fft.rfft2((b - b.mean()) * win)
    r = fb * np.conj(fa)
    mag = np.abs(r)
    if whiten > 0:
        r /= (mag + 1e-3 * float(mag.max()) + 1e-12) ** whiten
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    r[(fx * fx + fy * fy) < (1 / 24.0) ** 2] = 0
    return r


MIN_COMMON_PX = 32  # a candidate shift must leave the crops at least this much common content each way


def _masked_ncc_peak(a: np.ndarray, b: np.ndarray, prior: tuple[float, float], radius: tuple[float, float],
                     min_common_px: int = MIN_COMMON_PX) -> tuple[int, int, float, tuple[float, float, float]]:
    """Integer shift d of the content from a to b (b(x + d) = a(x)) maximising the normalised
    cross-correlation computed over the exact overlap of the two crops at d (masked NCC: Σab by one FFT
    correlation, the overlap sums Σa, Σa², Σb, Σb² from integral images; no window, so a shift that leaves only
    a thin common band is scored as fairly as one near the centre), searched within `radius` of `prior`."""
    h, w = a.shape
    rx = int(min(radius[0], w - min_common_px))
    ry = int(min(radius[1], h - min_common_px))
    px, py = int(round(prior[0])), int(round(prior[1]))
    xs = np.arange(max(px - rx, -(w - min_common_px)), min(px + rx, w - min_common_px) + 1)
    ys = np.arange(max(py - ry, -(h - min_common_px)), min(py + ry, h - min_common_px) + 1)
    if len(xs) == 0 or len(ys) == 0:
        raise RegistrationError("no admissible shift")
    H, W = next_fast_len(2 * h - 1, real=True), next_fast_len(2 * w - 1, real=True)
    a32 = np.ascontiguousarray(a, np.float32)
    b32 = np.ascontiguousarray(b, np.float32)
    cab = irfft2(np.conj(rfft2(a32, (H, W))) * rfft2(b32, (H, W)), (H, W))  # Σ_x a(x) b(x + d)
    sab = cab[np.ix_(ys % H, xs % W)].astype(np.float64)

    def integral(u):
        return cv2.integral(np.ascontiguousarray(u, np.float64))

    ia, iaa = integral(a), integral(a.astype(np.float64) ** 2)
    ib, ibb = integral(b), integral(b.astype(np.float64) ** 2)
    ax0, ax1 = np.maximum(0, -xs), np.minimum(w, w - xs)  # overlap in a (columns), per dx
    ay0, ay1 = np.maximum(0, -ys), np.minimum(h, h - ys)
    bx0, bx1, by0, by1 = ax0 + xs, ax1 + xs, ay0 + ys, ay1 + ys
    Y0, X0 = np.ix_(ay0, ax0)
    Y1, X1 = np.ix_(ay1, ax1)
    V0, U0 = np.ix_(by0, bx0)
    V1, U1 = np.ix_(by1, bx1)

    def rect(ii, y0, y1, x0, x1):
        return ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]

    n = ((ay1 - ay0)[:, None] * (ax1 - ax0)[None, :]).astype(np.float64)
    sa, saa = rect(ia, Y0, Y1, X0, X1), rect(iaa, Y0, Y1, X0, X1)
    sb, sbb = rect(ib, V0, V1, U0, U1), rect(ibb, V0, V1, U0, U1)
    num = sab - sa * sb / n
    den = np.sqrt(np.maximum((saa - sa * sa / n) * (sbb - sb * sb / n), 0.0))
    c = np.where(den > 1e-9, num / np.where(den > 1e-9, den, 1.0), -np.inf)
    iy, ix = np.unravel_index(int(np.argmax(c)), c.shape)
    if not np.isfinite(c[iy, ix]):
        raise RegistrationError("no texture at any admissible shift")
    # significance on the scale of the evidence, NCC · √(common pixels): a shift that leaves a thin common band
    # scores a high NCC by chance more easily than the true shift's wide one
    return int(xs[ix]), int(ys[iy]), float(c[iy, ix]), _peak_significance(c * np.sqrt(n), iy, ix)


MAX_SECOND_RATIO = 0.8  # the best value outside the peak's lobe over the peak, above which a match is ambiguous
MIN_SIGNIFICANCE = 8.0  # robust z-score of the coarse peak over its surface (true matches: 18-41 on the bench)
SECOND_PEAK_EXCLUSION_PX = 12  # at the search's resolution: the band-passed correlation's main lobe
LOCAL_MAX_PX = 3  # a runner-up peak is the largest value within this radius


def _peak_significance(c: np.ndarray, iy: int, ix: int) -> tuple[float, float, float]:
    """How far the surface's peak at (iy, ix) stands out: (z, second, peak) with z = (peak − median) / (1.4826 · MAD)
    over the searched surface, and `second` the best local maximum outside the peak's main lobe (a
    repetitive pattern or a few specks on glass give another peak almost as high)."""
    finite = c[np.isfinite(c)]
    med = float(np.median(finite))
    mad = 1.4826 * float(np.median(np.abs(finite - med)))
    peak = float(c[iy, ix])
    z = (peak - med) / mad if mad > 1e-9 else float("inf")
    # the runner-up is a local maximum of its own (a ridge running out of the peak, as fibres give, is not)
    from scipy.ndimage import maximum_filter

    filled = np.where(np.isfinite(c), c, -1.0)
    local = (filled == maximum_filter(filled, size=2 * LOCAL_MAX_PX + 1, mode="nearest")) & np.isfinite(c)
    r = SECOND_PEAK_EXCLUSION_PX
    local[max(0, iy - r):iy + r + 1, max(0, ix - r):ix + r + 1] = False
    second = float(c[local].max()) if local.any() else -1.0
    return z, second, peak


def _common(shape: tuple[int, int], dx: int, dy: int) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    h, w = shape
    x0, x1 = max(0, -dx), min(w, w - dx)
    y0, y1 = max(0, -dy), min(h, h - dy)
    return (slice(y0, y1), slice(x0, x1)), (slice(y0 + dy, y1 + dy), slice(x0 + dx, x1 + dx))


def _subpixel(a: np.ndarray, b: np.ndarray, upsample: int) -> tuple[float, float]:
    """Residual subpixel shift from a to b (already aligned to the pixel): partially whitened phase
    correlation, its integer peak within ±2 px, then upsampled-DFT refinement (Guizar-Sicairos) ±0.75 px."""
    h, w = a.shape
    r = _xpower(np.asarray(a, np.float32), np.asarray(b, np.float32), FINE_WHITEN)
    corr = np.fft.irfft2(r, s=(h, w))
    near = np.roll(np.roll(corr, 2, axis=0), 2, axis=1)[:5, :5]  # shifts −2..2
    iy, ix = np.unravel_index(int(np.argmax(near)), near.shape)
    dx0, dy0 = ix - 2, iy - 2
    # the real part of the inverse DFT from the half spectrum (Hermitian): columns other than 0 and Nyquist
    # count twice
    alpha = np.full(r.shape[1], 2.0)
    alpha[0] = 1.0
    if w % 2 == 0:
        alpha[-1] = 1.0
    half = (r * alpha[None, :]).astype(np.complex64)
    fy, fx = np.fft.fftfreq(h), np.fft.rfftfreq(w)
    cx, cy = float(dx0), float(dy0)
    for step, n_half in ((0.25, 3), (1.0 / max(upsample, 4), 3)):  # ±0.75 px at 1/4, then ±3/upsample
        grid = np.arange(-n_half, n_half + 1) * step
        ky = np.exp(2j * np.pi * np.outer(cy + grid, fy)).astype(np.complex64)
        kx = np.exp(2j * np.pi * np.outer(fx, cx + grid)).astype(np.complex64)
        cc = (ky @ half @ kx).real
        iy, ix = np.unravel_index(int(np.argmax(cc)), cc.shape)
        cx, cy = cx + grid[ix], cy + grid[iy]
    return float(cx), float(cy)


AGREE_PX = 0.5  # px: phase correlation further than this from the NCC's sub-pixel peak has followed noise


def _ncc_peak(a: np.ndarray, b: np.ndarray, dx: int, dy: int) -> tuple[int, int, float, tuple[float, float]]:
    """The full-resolution integer maximum of the overlap NCC reached uphill from (dx, dy) (a half-resolution
    search lands within a pixel of it), its NCC, and its sub-pixel position by parabolas through the peak and
    its four neighbours."""
    seen: dict[tuple[int, int], float] = {}

    def ncc(x: int, y: int) -> float:
        if (x, y) not in seen:
            ca, cb = _common(a.shape, x, y)
            seen[(x, y)] = _ncc(a[ca], b[cb]) if min(a[ca].shape) >= 2 else -1.0
        return seen[(x, y)]

    for _ in range(6):  # uphill through the four neighbours (a diagonal step is two of them, near a peak)
        best = max(((dx, dy), (dx - 1, dy), (dx + 1, dy), (dx, dy - 1), (dx, dy + 1)), key=lambda s: ncc(*s))
        if best == (dx, dy):
            break
        dx, dy = best
    c = ncc(dx, dy)
    sx = parabola_vertex(ncc(dx - 1, dy), c, ncc(dx + 1, dy))
    sy = parabola_vertex(ncc(dx, dy - 1), c, ncc(dx, dy + 1))
    return dx, dy, c, (dx + sx, dy + sy)


def _register_luma(la, lb, pred, i, j, margin_px, min_quality, max_stage_error_px, upsample) -> PairShift:
    win = overlap_windows(pred, la.shape, margin_px)
    if win is None:
        return PairShift(i, j, pred, None, 0.0, False, 0.0, False, "no overlap")
    (sa, sb, prior) = win
    sa, sb = _best_segment(la, sa, sb)
    ba, bb = _band_in(la, sa), _band_in(lb, sb)
    # the crop offsets: crop i starts at (xa0, ya0) in tile i, crop j at (xb0, yb0) in tile j
    ya0, xa0 = sa[0].start, sa[1].start
    yb0, xb0 = sb[0].start, sb[1].start
    h, w = ba.shape
    # searched a little beyond the plausible range, so that an implausible shift is seen and named as such
    radius = (1.5 * max_stage_error_px + 16, 1.5 * max_stage_error_px + 16)
    try:
        if min(h, w) >= 4 * MIN_COMMON_PX:  # the search at half resolution (the band is below Nyquist/3)
            ha = cv2.resize(ba, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            hb = cv2.resize(bb, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
            dx, dy, _, (z, second, peak_evidence) = _masked_ncc_peak(ha, hb, (prior[0] / 2, prior[1] / 2),
                                                           (radius[0] / 2, radius[1] / 2), MIN_COMMON_PX // 2)
            dx, dy = 2 * dx, 2 * dy
        else:
            dx, dy, _, (z, second, peak_evidence) = _masked_ncc_peak(ba, bb, prior, radius)
    except RegistrationError as exc:
        return PairShift(i, j, pred, None, 0.0, False, 0.0, False, f"registration failed: {exc}")
    second_ratio = second / peak_evidence if peak_evidence > 1e-9 else 1.0
    dx, dy, quality, ncc_xy = _ncc_peak(ba, bb, dx, dy)
    ca, cb = _common(ba.shape, dx, dy)
    pa, pb = ba[ca], bb[cb]
    if min(pa.shape) < 16:
        return PairShift(i, j, pred, None, 0.0, False, 0.0, False, "overlap too small at the measured shift")
    fx, fy = _subpixel(pa, pb, upsample)
    rdx, rdy = dx + fx, dy + fy
    disagreement = math.hypot(rdx - ncc_xy[0], rdy - ncc_xy[1])
    agree = disagreement <= AGREE_PX
    if not agree:
        # a refinement that leaves the peak it refines has found another one: partially whitened phase
        # correlation follows noise where the overlap is glass with a few blurred specks (3-4 px off at NCC
        # 0.7-0.8, the NCC's vertex within 0.1 px); the NCC's own vertex is the measurement
        rdx, rdy = ncc_xy
    sd = float(min(pa.std(), pb.std()))
    # content moved by (rdx, rdy) from crop i to crop j: a point at (xa0 + u) in tile i is at (xb0 + u + rdx)
    # in tile j; so p_j - p_i = xa0 - xb0 - rdx
    off = (float(xa0 - xb0 - rdx), float(ya0 - yb0 - rdy))
    quality = max(0.0, quality)
    err = math.hypot(off[0] - pred[0], off[1] - pred[1])
    reason = ""
    clear = z >= CLEAR_SIGNIFICANCE and second_ratio <= CLEAR_SECOND_RATIO
    if sd < MIN_HP_SD and not clear:
        reason = f"no texture in the overlap (band-passed sd {sd:.2f} DN)"
    elif second_ratio > MAX_SECOND_RATIO or z < MIN_SIGNIFICANCE:
        # no measurement rather than a wrong one: a repetitive or near-empty overlap matches elsewhere
        # about as well (a pair 215 px off at NCC 0.93 on a sparse scan; the bench's false matches score
        # 0.95-0.99 of their peak elsewhere, true ones at most 0.45)
        reason = (f"ambiguous match (second peak {second_ratio:.2f} of the best, > {MAX_SECOND_RATIO}; "
                  f"significance {z:.1f}, at least {MIN_SIGNIFICANCE} wanted)")
    elif quality < min_quality:
        reason = f"low quality (NCC {quality:.2f} < {min_quality})"
    elif err > max_stage_error_px:
        reason = f"{STAGE_REFUSAL} by {err:.0f} px (> {max_stage_error_px:.0f})"
    elif sd < MIN_HP_SD:
        reason = f"{FAINT_REFUSAL} (band-passed sd {sd:.2f} DN, a clear match: taken only to join groups)"
    return PairShift(i, j, pred, off, quality, agree, disagreement, not reason, reason, round(z, 2),
                     round(second_ratio, 3))


def register_pairs(tiles: TileSource, predicted: np.ndarray, tile_shape: tuple[int, int], *,
                   pairs: list[tuple[int, int]] | None = None, gain: np.ndarray | None = None,
                   margin_px: int = 0, min_quality: float = DEFAULT_MIN_QUALITY,
                   max_stage_error_px: float = DEFAULT_MAX_STAGE_ERROR_PX, workers: int = 2,
                   upsample: int = 10) -> list[PairShift]:
    """Register all candidate pairs. Tiles are loaded (and converted to corrected luma) once each, in index
    order, and dropped when no later pair needs them; pairs are measured on `workers` threads."""
    predicted = np.asarray(predicted, float)
    if pairs is None:
        pairs = candidate_pairs(predicted, tile_shape)
    g = luma_gain(gain)
    last_use: dict[int, int] = {}
    for k, (i, j) in enumerate(pairs):
        last_use[i] = max(last_use.get(i, -1), k)
        last_use[j] = max(last_use.get(j, -1), k)
    cache: dict[int, np.ndarray] = {}

    def luma(idx: int) -> np.ndarray:
        if idx not in cache:
            cache[idx] = _luma(_get(tiles, idx), g)
        return cache[idx]

    results: list[PairShift | None] = [None] * len(pairs)
    order = sorted(range(len(pairs)), key=lambda k: (max(pairs[k]), min(pairs[k])))
    with single_threaded_blas(), ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        futures = []
        for k in order:
            i, j = pairs[k]
            la, lb = luma(i), luma(j)
            pred = (float(predicted[j, 0] - predicted[i, 0]), float(predicted[j, 1] - predicted[i, 1]))
            args = (la, lb, pred, i, j, margin_px, min_quality, max_stage_error_px, upsample)
            if workers <= 1:
                results[k] = _register_luma(*args)
            else:
                futures.append((k, pool.submit(_register_luma, *args)))
            # bound the memory: collect finished work and drop tiles no longer needed
            if len(futures) >= 4 * max(1, workers):
                for kk, f in futures:
                    results[kk] = f.result()
                futures = []
                done = max(pairs[k])
                for idx in [t for t in cache if last_use[t] <= k and t < done]:
                    del cache[idx]
        for kk, f in futures:
            results[kk] = f.result()
    return [r for r in results if r is not None]


class PairRegistrar:
    """Registers tile pairs as the tiles arrive, on its own thread, so that registration runs while the stage
    moves to the next tile (a scan hands each tile over as soon as it is snapped).

    Tiles are keyed by any increasing integer (a scan's plan index). A new tile is paired with every tile
    already added whose predicted footprint overlaps it (the `candidate_pairs` rule on the same predicted
    positions, so the pairs are exactly those an offline stitch would register). Memory stays bounded: with
    the `planned` positions of all tiles, a tile's luma is dropped once every tile that may overlap it has
    arrived (a raster or snake scan keeps about one row); and `add` waits while more than `max_pending`
    tiles are queued, so a slow machine slows the scan instead of filling memory. No flat-field gain is
    applied (none is known until the scan ends): the band-pass removes vignetting's low frequencies, and
    offline stitching of the reference scan measured 0.049 / 0.11 px (mean / max) without the gain against
    0.034 / 0.097 px with it."""

    def __init__(self, tile_shape: tuple[int, int], *, planned: dict[int, tuple[float, float]] | None = None,
                 margin_px: int = DEFAULT_MARGIN_PX, min_quality: float = DEFAULT_MIN_QUALITY,
                 max_stage_error_px: float = DEFAULT_MAX_STAGE_ERROR_PX, upsample: int = 10,
                 max_pending: int = 4) -> None:
        import threading

        self.tile_shape = (int(tile_shape[0]), int(tile_shape[1]))
        self._args = (margin_px, min_quality, max_stage_error_px, upsample)
        # below the live view and the motion: registration only has to be done by the scan's end
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="pair-registrar",
                                        initializer=lower_thread_priority, initargs=(REGISTRAR_NICE,))
        self._slots = threading.BoundedSemaphore(max(1, max_pending))
        self._lock = threading.Lock()
        self._luma: dict[int, np.ndarray] = {}
        self._pos: dict[int, tuple[float, float]] = {}
        self._done: list[PairShift] = []
        self._taken = 0
        self._error: BaseException | None = None
        self.busy_s = 0.0  # time spent registering (the worker's wall time)
        self._last_needed: dict[int, int] = {}
        if planned:
            keys = sorted(planned)
            pts = np.array([planned[k] for k in keys], float)
            for a, k in enumerate(keys):  # loosened rule: a measured position may differ from the plan
                ok = _overlapping(pts - pts[a], self.tile_shape, MIN_OVERLAP_PX / 2, True)
                self._last_needed[k] = max(keys[b] for b in np.flatnonzero(ok))

    @property
    def held_tiles(self) -> int:
        """Tiles whose luma is kept for pairs with tiles still to come."""
        return len(self._luma)

    def last_overlapping(self, key: int) -> float:
        """The last planned key that may overlap tile `key` (infinity without a plan)."""
        return self._last_needed.get(int(key), math.inf)

    def add(self, key: int, image: np.ndarray, predicted_xy: tuple[float, float], *, register: bool = True) -> None:
        """Hand over a tile (RGB or grey) at its predicted position (px). `register=False` only keeps it for
        the pairs with later tiles (a resumed scan re-adds the tiles it already registered)."""
        self._raise_if_failed()
        self._slots.acquire()
        try:
            self._pool.submit(self._work, int(key), image, (float(predicted_xy[0]), float(predicted_xy[1])),
                              register)
        except BaseException:
            self._slots.release()
            raise

    def _work(self, key: int, image: np.ndarray, xy: tuple[float, float], register: bool) -> None:
        t0 = time.perf_counter()
        try:
            lum = _luma(image, None)
            found = []
            if register and self._pos:
                keys = sorted(self._pos)
                d = np.array(xy) - np.array([self._pos[k] for k in keys])
                for b in np.flatnonzero(_overlapping(d, self.tile_shape, MIN_OVERLAP_PX, False)):
                    i = keys[b]
                    if i not in self._luma:
                        continue  # dropped: the plan said no later tile overlaps it
                    pred = (xy[0] - self._pos[i][0], xy[1] - self._pos[i][1])
                    with single_threaded_blas():
                        found.append(_register_luma(self._luma[i], lum, pred, i, key, *self._args))
            self._pos[key] = xy
            self._luma[key] = lum
            for k in [k for k in self._luma if self.last_overlapping(k) <= key]:
                del self._luma[k]
            with self._lock:
                self._done.extend(found)
        except BaseException as exc:  # reported to the scan at its next add() or at finish()
            self._error = exc
        finally:
            self.busy_s += time.perf_counter() - t0
            self._slots.release()

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"pair registration failed: {self._error}") from self._error

    def take_new(self) -> list[PairShift]:
        """The pairs finished since the last call (for a journal)."""
        with self._lock:
            new = self._done[self._taken:]
            self._taken = len(self._done)
        return new

    def finish(self) -> list[PairShift]:
        """Wait for the queued tiles; all pairs measured (keys as given)."""
        self._pool.shutdown(wait=True)
        self._raise_if_failed()
        with self._lock:
            return list(self._done)

    def cancel(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


# --- global alignment -------------------------------------------------------------------------------------

def _normal_equations(n: int, edges: list[tuple[int, int, float, float, float]], predicted: np.ndarray,
                      w_prior: float):
    """The weighted graph Laplacian plus the stage prior (sparse, CSC: a grid's tiles have four neighbours,
    and a 50 × 50 scan's dense matrix and its inverse per rejection round would be 50 MB and seconds each),
    and the right-hand side (n, 2)."""
    from scipy.sparse import csc_matrix

    b = w_prior * np.asarray(predicted, float).copy()
    if len(edges) == 0:
        return csc_matrix((np.full(n, w_prior), (np.arange(n), np.arange(n))), shape=(n, n)), b
    e = np.asarray(edges, float)
    i, j, w = e[:, 0].astype(int), e[:, 1].astype(int), e[:, 4]
    idx = np.arange(n)
    rows = np.concatenate([idx, i, j, i, j])
    cols = np.concatenate([idx, i, j, j, i])
    vals = np.concatenate([np.full(n, w_prior), w, w, -w, -w])
    L = csc_matrix((vals, (rows, cols)), shape=(n, n))  # duplicates summed
    m = e[:, 2:4] * w[:, None]
    np.add.at(b, j, m)
    np.subtract.at(b, i, m)
    return L, b


MIN_REDUNDANCY = 1e-3  # below: a pair no other pair checks (a bridge: only the stage prior is in parallel)
LOO_BATCH = 256  # pairs whose effective resistance is solved for at once (memory: n × LOO_BATCH floats)


def _factor(L):
    # tile order (raster or snake) keeps the grid's Laplacian banded; SuperLU's solve with a fill-reducing
    # column permutation is 7× slower per right-hand side here than without one
    return splu(L, permc_spec="NATURAL")


def _resistances(n: int, edges: list[tuple[int, int, float, float, float]], w_prior: float) -> np.ndarray:
    """Each pair's effective resistance in the weighted pair graph with the stage prior, (e_i − e_j)ᵀ L⁻¹
    (e_i − e_j): the entries of L⁻¹ on the pairs' pattern by selected inversion (Takahashi's recurrence on the
    banded Cholesky factor after a bandwidth-reducing order, O(n·band²)), never a dense inverse (a 50 × 50
    scan: 0.2 s, where solving for the 4,900 pairs' columns took 18 s)."""
    if len(edges) == 0:
        return np.zeros(0)
    from scipy.linalg import cholesky_banded
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    L = _normal_equations(n, edges, np.zeros((n, 2)), w_prior)[0].tocsr()
    order = reverse_cuthill_mckee(L, symmetric_mode=True)
    rank = np.empty(n, int)
    rank[order] = np.arange(n)
    e = np.asarray(edges, float)
    a, c = rank[e[:, 0].astype(int)], rank[e[:, 1].astype(int)]
    band = int(np.abs(a - c).max())
    coo = L.tocoo()
    r, q = rank[coo.row], rank[coo.col]
    low = r >= q
    ab = np.zeros((band + 1, n))
    np.add.at(ab, (r[low] - q[low], q[low]), coo.data[low])  # LAPACK lower band: ab[d, k] = A[k + d, k]
    chol = cholesky_banded(ab, lower=True)
    diag = np.empty(n)
    zband = np.zeros((n, band + 1))  # zband[k, d] = (L⁻¹)[k, k + d] in the banded order
    block = np.zeros((band, band))  # (L⁻¹)[k+1 : k+1+band] × the same, the previous step's
    for k in range(n - 1, -1, -1):
        m = min(band, n - 1 - k)
        col = chol[1:m + 1, k]  # the factor's column k below its diagonal
        z = -(block[:m, :m] @ col) / chol[0, k]
        diag[k] = (1.0 / chol[0, k] - col @ z) / chol[0, k]
        zband[k, 0] = diag[k]
        zband[k, 1:m + 1] = z
        row = np.zeros(band)
        row[0], row[1:] = diag[k], np.pad(z, (0, band - m))[:band - 1]
        nxt = np.empty((band, band))  # the window moved up one row and column
        nxt[0, :] = nxt[:, 0] = row
        nxt[1:, 1:] = block[:band - 1, :band - 1]
        block = nxt
    lo, hi = np.minimum(a, c), np.maximum(a, c)
    return diag[a] + diag[c] - 2.0 * zband[lo, hi - lo]


def _resistances_without(n: int, edges, resistance: np.ndarray, drop: int, w_prior: float,
                         x: np.ndarray | None = None) -> np.ndarray:
    """The other pairs' effective resistances once pair `drop` is left out (Sherman–Morrison: one solve, not
    a new factorisation per pair): R'_ab = R_ab + w (x_a − x_b)² / (1 − w R_drop), x = L⁻¹(e_i − e_j) (given,
    or solved here)."""
    e = np.asarray(edges, float)
    i, j = e[:, 0].astype(int), e[:, 1].astype(int)
    w = e[drop, 4]
    if x is None:
        u = np.zeros(n)
        u[i[drop]], u[j[drop]] = 1.0, -1.0
        x = _factor(_normal_equations(n, edges, np.zeros((n, 2)), w_prior)[0]).solve(u)
    denom = max(1.0 - w * resistance[drop], 1e-12)
    updated = resistance + w * (x[i] - x[j]) ** 2 / denom
    return np.delete(updated, drop)


def _loo_residuals(edges: list[tuple[int, int, float, float, float]], res: np.ndarray,
                   resistance: np.ndarray) -> np.ndarray:
    """Each pair's residual were it left out of the solve, in closed form: r / (1 − h), with h its leverage
    (w · effective resistance between its tiles). A wrong pair in a loop of pairs shares its misfit with the
    loop's other pairs (a 4-loop: a quarter each, under any residual threshold); left out, it shows it whole.
    Pairs no other pair checks get 0: their misfit is only the stage's error."""
    if len(edges) == 0:
        return np.zeros(0)
    w = np.asarray(edges, float)[:, 4]
    redundancy = 1.0 - w * resistance
    return np.where(redundancy > MIN_REDUNDANCY, res / np.maximum(redundancy, MIN_REDUNDANCY), 0.0)


def solve_positions(predicted: np.ndarray, pairs: list[PairShift], *,
                    stage_sigma_px: float = DEFAULT_STAGE_SIGMA_PX, pair_sigma_px: float = 0.1,
                    outlier_px: float = 1.5, outlier_k: float = 4.0, max_rejections: int | None = None
                    ) -> Alignment:
    """Weighted least squares of all accepted pair offsets, weakly anchored to the predicted positions."""
    t0 = time.perf_counter()
    pred = np.asarray(predicted, float)
    n = len(pred)
    active = [k for k, p in enumerate(pairs) if p.accepted and p.offset is not None]
    # a tile held by one weak pair alone: nothing can check that pair, so the stage places the tile
    count = np.bincount(np.array([pairs[k].i for k in active] + [pairs[k].j for k in active], int), minlength=n)
    weak_sole = {k for k in active if _weak(pairs[k]) and min(count[pairs[k].i], count[pairs[k].j]) == 1}
    active = [k for k in active if k not in weak_sole]
    w_prior = 1.0 / ANCHOR_SIGMA_PX ** 2
    outliers: list[int] = []
    limit = max_rejections if max_rejections is not None else max(1, len(active) // 3)
    # the pairs as arrays: each rejection round looks at all of them (4,900 at 50 × 50)
    pi = np.array([p.i for p in pairs], int)
    pj = np.array([p.j for p in pairs], int)
    off = np.array([p.offset if p.offset is not None else (np.nan, np.nan) for p in pairs], float).reshape(-1, 2)
    wt = np.array([max(p.quality, 0.05) ** 2 / pair_sigma_px ** 2 for p in pairs], float)

    def edges_of(ks):
        ks = np.asarray(ks, int)
        return np.column_stack([pi[ks], pj[ks], off[ks], wt[ks]]) if len(ks) else np.zeros((0, 5))

    def residuals(pos, ks):
        ks = np.asarray(ks, int)
        d = pos[pj[ks]] - pos[pi[ks]] - off[ks]
        return np.hypot(d[:, 0], d[:, 1])

    L, b = _normal_equations(n, edges_of(active), pred, w_prior)
    lu = _factor(L)
    pos = lu.solve(b)
    bridged: list[int] = []
    for _ in range(3):  # a bridge may join a group to one that is bridged to the main group only then
        more = _bridges(n, pairs, active, pos, off)
        if not more:
            break
        bridged += more
        active = active + more
        L, b = _normal_equations(n, edges_of(active), pred, w_prior)
        lu = _factor(L)
        pos = lu.solve(b)
    res = residuals(pos, active)
    resistance = _resistances(n, edges_of(active), w_prior)
    while len(active) and len(outliers) < limit:
        loo = _loo_residuals(edges_of(active), res, resistance)
        top = float(loo.max())
        if top <= outlier_px:
            break
        # The pairs sharing the largest misfit left out (in a loop of pairs every pair shows the loop's whole
        # misfit; a tile with two conflicting pairs splits it between them): tried first if their two
        # estimators disagreed (the shift is less certain), then by that misfit in steps of a tenth of the
        # largest (the wrong pair of a tile shows its error whole, the tile's right pairs a share of it: a
        # 27 px false match beside two right pairs 37 and 48 px from the stage's guess, which the stage order
        # alone dropped first), then in order of how implausible the stage finds them (a registration that
        # disagrees with the stage far beyond its error is the likely culprit where the misfits tie, as round
        # one loop), then by residual; the first that the others contradict (leave-one-out, solved again) is
        # dropped.
        cand = [m for m in range(len(active)) if loo[m] >= max(outlier_px, 0.5 * top)]
        cand.sort(key=lambda m: (pairs[active[m]].agree, -int(10 * loo[m] / top),
                                 -round(pairs[active[m]].stage_error_px / stage_sigma_px), -res[m]))
        dropped = False
        for worst in cand[:8]:
            k = active[worst]
            rest = active[:worst] + active[worst + 1:]
            # the solve without this pair from the current factorisation (Sherman–Morrison, a rank-one
            # downdate: pos' = pos − w/(1 − w R) · x rᵀ, x = L⁻¹(e_i − e_j), r its residual vector)
            u = np.zeros(n)
            u[pi[k]], u[pj[k]] = 1.0, -1.0
            x = lu.solve(u)
            r_vec = pos[pj[k]] - pos[pi[k]] - off[k]
            pos_loo = pos - (wt[k] / max(1.0 - wt[k] * resistance[worst], 1e-12)) * np.outer(x, r_vec)
            r_loo = float(residuals(pos_loo, [k])[0])
            res_rest = residuals(pos_loo, rest)
            sigma = 1.4826 * float(np.median(res_rest)) if len(res_rest) else 0.0
            if r_loo > max(outlier_px, outlier_k * sigma):
                outliers.append(k)
                resistance = _resistances_without(n, edges_of(active), resistance, worst, w_prior, x=x)
                active = rest
                L, b = _normal_equations(n, edges_of(active), pred, w_prior)
                lu = _factor(L)  # solved afresh: the downdates do not pile up
                pos = lu.solve(b)
                res = residuals(pos, active)
                dropped = True
                break
        if not dropped:
            break
    groups = _groups(n, [(pairs[k].i, pairs[k].j) for k in active])
    used = set(active)  # the pairs left after the outlier rounds
    registered = np.zeros(n, bool)
    if groups:
        registered[groups[0]] = True
    weak_tiles = {t for k in weak_sole for t in (pairs[k].i, pairs[k].j) if count[t] == 1}
    in_group = {t for g in groups for t in g}
    pos, sigma_of = place_by_stage_model(pos, pred, groups, stage_sigma_px)
    stage_placed = []
    for t in range(n):
        if t in in_group and registered[t]:
            continue
        if t in in_group:
            why = "detached group"
        else:
            why = "one weak pair" if t in weak_tiles else "no accepted pair"
        stage_placed.append({"tile": t, "uncertainty_px": round(float(sigma_of[t]), 1), "why": why})
    return Alignment(positions=pos, predicted=pred, registered=registered, groups=groups, pairs=list(pairs),
                     used=active, stage_placed=stage_placed, bridged=[k for k in bridged if k in used],
                     outliers=outliers, residual_rms_px=float(np.sqrt(np.mean(res ** 2))) if len(res) else 0.0,
                     residual_max_px=float(res.max()) if len(res) else 0.0,
                     solve_s=time.perf_counter() - t0)


STAGE_MODEL_MIN_TILES = 12  # registered tiles below which the stage model is not fitted (the prior stands)
STAGE_MODEL_SPAN = 0.5  # share of the scan's extent (each axis) the registered tiles must span for an affine


def place_by_stage_model(pos: np.ndarray, pred: np.ndarray, groups: list[list[int]], stage_sigma_px: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Tiles outside the main group placed by the stage as the main group measured it, and each tile's
    uncertainty (px; 0 for the main group's). The tiles are in the order they were taken.

    An open-loop stage's error is a walk along the scan: every move adds its own (a percent or two of its
    length, a missed step now and then), and nothing takes it back. So a tile between registered ones (in the
    order taken) gets their residual from the stage model interpolated, the walk's best estimate (its
    variance that of a bridge: q·k₁k₂/(k₁+k₂), k the tiles to each registered one), and one beyond the last
    keeps the last one's (q·k). q, the walk's variance per tile, is measured on the main group's consecutive
    tiles. The model under the walk is the affine map from predicted to solved positions over the main group:
    the calibrated scale is a fraction of a percent off, hundreds of px over a 50 × 50 scan (the raw
    prediction left a large slide's glass tiles 380 px from the tissue around them)."""
    n = len(pred)
    pos = np.array(pos, float)
    sigma = np.zeros(n)
    main = np.sort(np.asarray(groups[0] if groups else [], int))
    others = np.setdiff1d(np.arange(n), main)
    if not len(others):
        return pos, sigma
    if len(main) < STAGE_MODEL_MIN_TILES:
        sigma[others] = stage_sigma_px
        for g in groups[1:]:
            sigma[g] = stage_sigma_px / math.sqrt(len(g))
        return pos, sigma
    spans = np.ptp(pred[main], axis=0) >= STAGE_MODEL_SPAN * np.maximum(np.ptp(pred, axis=0), 1.0)
    if spans.all():
        x = np.column_stack([pred, np.ones(n)])
        coef, *_ = np.linalg.lstsq(x[main], pos[main], rcond=None)
        model = x @ coef
    else:  # too narrow a group to measure a scale from: the prediction, shifted
        model = pred + np.mean(pos[main] - pred[main], axis=0)
    resid = pos[main] - model[main]
    q = float(np.mean(np.sum(np.diff(resid, axis=0) ** 2, axis=1) / np.diff(main))) if len(main) > 1 else 0.0
    q = max(q, 1e-6)
    # a detached group first: moved as one (it keeps its own registered shape) by the walk's estimate at its
    # tiles, weighted by their certainty (those taken just before or after registered ones hold its place)
    anchors, anchor_resid, anchor_sigma = [main], [resid], [np.zeros(len(main))]
    for g in groups[1:]:
        g = np.asarray(g, int)
        est, sd = _walk_estimate(main, resid, np.zeros(len(main)), g, q)
        w = 1.0 / np.maximum(sd, 1e-3) ** 2
        pos[g] += np.sum(w[:, None] * (model[g] + est - pos[g]), axis=0) / np.sum(w)
        sigma[g] = float(np.min(sd))  # the walk's errors at neighbouring tiles are one error, not independent
        anchors.append(g)
        anchor_resid.append(pos[g] - model[g])
        anchor_sigma.append(sigma[g])
    # then each tile registered to none, from the placed tiles nearest it in the scan
    order = np.argsort(np.concatenate(anchors))
    at, ar, asd = (np.concatenate(v)[order] for v in (anchors, anchor_resid, anchor_sigma))
    single = np.setdiff1d(others, at)
    if len(single):
        est, sd = _walk_estimate(at, ar, asd, single, q)
        pos[single] = model[single] + est
        sigma[single] = sd
    return pos, sigma


def _walk_estimate(at: np.ndarray, resid: np.ndarray, sd: np.ndarray, targets: np.ndarray, q: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The stage's walk at `targets` (tile order) from its values `resid` ± `sd` at the sorted tiles `at`:
    between two, the bridge (linear, variance q·k₁k₂/(k₁+k₂) plus theirs); beyond the ends, the end's (q·k)."""
    hi = np.searchsorted(at, targets)
    est = np.zeros((len(targets), 2))
    out = np.zeros(len(targets))
    for n, (t, h) in enumerate(zip(targets, hi)):
        lo = h - 1
        if lo >= 0 and h < len(at):
            k1, k2 = t - at[lo], at[h] - t
            est[n] = (k2 * resid[lo] + k1 * resid[h]) / (k1 + k2)
            var = q * k1 * k2 / (k1 + k2) + ((k2 * sd[lo] + k1 * sd[h]) / (k1 + k2)) ** 2
        else:
            j = lo if lo >= 0 else h
            est[n] = resid[j]
            var = q * abs(int(t) - int(at[j])) + sd[j] ** 2
        out[n] = math.sqrt(var)
    return est, out


WEAK_QUALITY = 0.6  # NCC below which a pair nothing else checks is not trusted to place a tile
WEAK_SECOND_RATIO = 0.6


BRIDGE_PAIRS = 3  # pairs the stage alone refused that agree on where one group lies against another
BRIDGE_PX = 2.0  # how closely they must agree
FAINT_BRIDGE_PAIRS = 2  # faint-texture pairs that agree likewise (one alone: if it is not weak)


def _bridges(n: int, pairs: list[PairShift], active: list[int], pos: np.ndarray, off: np.ndarray) -> list[int]:
    """Pairs refused by the stage's gate alone (`STAGE_REFUSAL`: every other check passed), taken where at
    least BRIDGE_PAIRS of them between the same two groups (or lone tiles) agree on how far the one group lies
    from the other. The gate's 250 px is one stage's error for one move, but vertical neighbours of a serpentine
    are up to a row of moves apart, and the open-loop walk between them grew past it: on a 50 × 50 scan the
    pairs between two rows, significance 20-26, were 275-363 px from the stage's guess, and the lower 22 rows
    (823 tiles) were placed by the stage as a detached group. A false match agrees with no other.

    Pairs of faint texture (`FAINT_REFUSAL`: a clear match, every other check passed) join two groups where
    they agree (within BRIDGE_PX), two or more of them, or one that is not weak: on a sparse section's 4 × 4
    scan a few specks of debris were all that tied a column of tiles to the rest, and the stage placed it 10-14
    px off. Within a group they are not taken: textured pairs measure it better."""
    groups = _groups(n, [(pairs[k].i, pairs[k].j) for k in active])
    label = np.arange(n) + len(groups)  # a lone tile is its own group
    for g_index, g in enumerate(groups):
        label[g] = g_index
    taken = set(active)
    links: dict[tuple[int, int, bool], list[tuple[int, np.ndarray]]] = {}  # (group, group, faint): pairs
    for k, p in enumerate(pairs):
        if k in taken or p.accepted or p.offset is None:
            continue
        faint = p.reason.startswith(FAINT_REFUSAL)
        if not (faint or (p.reason.startswith(STAGE_REFUSAL) and not _weak(p))):
            continue
        gi, gj = int(label[p.i]), int(label[p.j])
        if gi == gj:
            continue
        misfit = pos[p.j] - pos[p.i] - off[k]  # how far j's group would move against i's for this pair
        key, m = ((gi, gj, faint), misfit) if gi < gj else ((gj, gi, faint), -misfit)
        links.setdefault(key, []).append((k, m))
    out = []
    for (_, _, faint), items in links.items():
        med = np.median(np.array([m for _, m in items]), axis=0)
        close = [k for k, m in items if math.hypot(*(m - med)) <= BRIDGE_PX]
        if len(close) >= (FAINT_BRIDGE_PAIRS if faint else BRIDGE_PAIRS) or (faint and len(items) == 1
                                                                           and not _weak(pairs[close[0]])):
            out.extend(close)
    return out


def _weak(p: PairShift) -> bool:
    """A pair too uncertain to hang a tile on alone: low NCC, or a runner-up peak not far below its own."""
    return p.quality < WEAK_QUALITY or (p.second_ratio is not None and p.second_ratio > WEAK_SECOND_RATIO)


def _groups(n: int, edges: list[tuple[int, int]]) -> list[list[int]]:
    """Tiles connected by accepted pairs, largest group first (ties: the lower tile index first); tiles
    without any accepted pair are in no group."""
    if not edges:
        return []
    e = np.array(edges)
    _, label = connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)),
                                    directed=False)
    linked = np.zeros(n, bool)
    linked[e.ravel()] = True
    groups = [np.flatnonzero((label == g) & linked).tolist() for g in np.unique(label[linked])]
    return sorted(groups, key=lambda g: (-len(g), g[0]))


def stitch_positions(tiles: TileSource, predicted: np.ndarray, tile_shape: tuple[int, int], *,
                     gain: np.ndarray | None = None, stage_sigma_px: float = DEFAULT_STAGE_SIGMA_PX,
                     max_stage_error_px: float = DEFAULT_MAX_STAGE_ERROR_PX,
                     min_quality: float = DEFAULT_MIN_QUALITY, margin_px: int | None = None,
                     workers: int = 2, known: list[PairShift] | None = None) -> Alignment:
    """Pairwise registration of all overlapping neighbours, then the global solve. `known`: pairs already
    measured (e.g. while the scan ran); only the candidate pairs they lack are registered here."""
    t0 = time.perf_counter()
    if margin_px is None:
        margin_px = DEFAULT_MARGIN_PX
    candidates = candidate_pairs(predicted, tile_shape)
    wanted = set(candidates)
    have = {(p.i, p.j): p for p in known or [] if (p.i, p.j) in wanted}
    missing = [c for c in candidates if c not in have]
    new = register_pairs(tiles, predicted, tile_shape, pairs=missing, gain=gain, margin_px=margin_px,
                         min_quality=min_quality, max_stage_error_px=max_stage_error_px,
                         workers=workers) if missing else []
    found = {**have, **{(p.i, p.j): p for p in new}}
    pairs = [found[c] for c in candidates if c in found]
    t1 = time.perf_counter()
    al = solve_positions(predicted, pairs, stage_sigma_px=stage_sigma_px)
    al.register_s = t1 - t0
    al.pairs_reused = len(have)
    return al


def grid_positions(predicted: np.ndarray) -> np.ndarray:
    """The deterministic "grid mosaic": tiles where the stage said they were, no registration."""
    return np.asarray(predicted, float).copy()


def position_errors(solved: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-tile error (px): distance between solved and true positions after removing the mean offset."""
    d = np.asarray(solved, float) - np.asarray(truth, float)
    d -= d.mean(axis=0)
    return np.hypot(d[:, 0], d[:, 1])
