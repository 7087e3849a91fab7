"""Tile stitching: pairwise registration of overlapping neighbours, then all positions solved at once.

Frames and conventions (DESIGN.md): a tile's **position** `p = (x_px, y_px)` is where its pixel (0, 0) lies in
the mosaic, in image pixels (x = column, y = row). When the stage moves by `d` µm the image content moves by
`A·d` px, so the field now shows what sat `A·d` px up-left of it: `p = −A·s` for a stage position `s` (up to a
constant). The caller gives the **predicted** positions (from the stage: commanded or measured µm through the
calibrated `A`) and the tiles; this module returns the **solved** positions.

1. **Candidate pairs**: tiles whose predicted footprints overlap by at least `min_overlap_px` along the
   shorter side (neighbours in the grid, diagonals only when they really overlap).
2. **Pairwise registration** (`register_pair`): the predicted overlap strips plus a margin are cropped from
   both tiles (flat-field corrected when a gain is given) and registered with
   `retroscope.imaging.registration.register` (windowed subpixel phase correlation, template-matching
   cross-check), with the predicted offset as prior. The **quality** is the normalised cross-correlation
   (mean-subtracted) of the overlapping pixels at the measured shift. A pair is rejected when the quality
   is below `min_quality`, the two methods disagree, the overlap has no texture (empty glass), or the shift
   disagrees with the stage prediction by more than `max_stage_error_px`.
3. **Global alignment** (`solve_positions`): weighted least squares over all accepted pair offsets at once
   (`p_j − p_i = m_ij`, weight from the quality), with a weak prior tying every tile to its predicted
   position (weight `1/stage_sigma_px²`, orders of magnitude below a registration's): it fixes the gauge,
   anchors a tile with no good neighbour at its stage position and a disconnected group at the mean of its
   stage positions, and biases connected tiles by far less than 0.01 px. Outliers are rejected iteratively:
   the pair with the largest residual is dropped while that residual exceeds `max(outlier_px,
   outlier_k · robust σ)`, and the system solved again.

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

from retroscope.imaging.focus import to_luma
from retroscope.imaging.registration import RegistrationError, register

TileSource = Callable[[int], np.ndarray] | Sequence[np.ndarray]

DEFAULT_MIN_QUALITY = 0.3  # NCC of the overlap at the measured shift
DEFAULT_MAX_STAGE_ERROR_PX = 250.0
DEFAULT_STAGE_SIGMA_PX = 30.0
MIN_TEXTURE_SD = 2.0  # DN: an overlap flatter than this (after flat-field) is empty glass
MIN_OVERLAP_PX = 48
MIN_CROP_PX = 96  # retroscope.imaging.registration registers images of at least this size each way


@dataclass(frozen=True)
class PairShift:
    """One measured pair: `offset` = p_j − p_i (px) as registered, beside the stage's prediction."""

    i: int
    j: int
    predicted: tuple[float, float]
    offset: tuple[float, float] | None  # None when registration failed outright
    quality: float  # NCC of the overlap at the measured offset (0..1)
    agree: bool  # phase correlation and template matching agree
    disagreement_px: float
    accepted: bool
    reason: str = ""  # why rejected ("" when accepted)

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
    registered: np.ndarray  # (n,) bool: tied to at least one accepted pair
    pairs: list[PairShift]
    used: list[int] = field(default_factory=list)  # indices into pairs used in the final solve
    outliers: list[int] = field(default_factory=list)  # indices into pairs rejected by the global solve
    residual_rms_px: float = 0.0
    residual_max_px: float = 0.0
    register_s: float = 0.0
    solve_s: float = 0.0

    @property
    def unregistered(self) -> list[int]:
        return [int(i) for i in np.flatnonzero(~self.registered)]

    def summary(self) -> dict:
        return {"tiles": int(len(self.positions)), "pairs": len(self.pairs), "pairs_used": len(self.used),
                "outliers": len(self.outliers), "unregistered": self.unregistered,
                "residual_rms_px": self.residual_rms_px, "residual_max_px": self.residual_max_px,
                "register_s": self.register_s, "solve_s": self.solve_s}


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
    h, w = tile_shape[:2]
    out = []
    for i in range(len(p)):
        d = p[i + 1:] - p[i]
        ox = w - np.abs(d[:, 0])
        oy = h - np.abs(d[:, 1])
        ok = (ox >= min_overlap_px) & (oy >= min_overlap_px)
        if not diagonals:
            ok &= (ox > w / 2) | (oy > h / 2)
        for k in np.flatnonzero(ok):
            out.append((i, i + 1 + int(k)))
    return out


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
    crop = la[sa]
    energy = np.abs(np.diff(crop, axis=1)).sum(axis=0) if axis == 0 else np.abs(np.diff(crop, axis=0)).sum(axis=1)
    c = np.concatenate([[0.0], np.cumsum(energy, dtype=np.float64)])
    length = len(energy)
    starts = np.arange(0, length - n + 1, 16)
    best = int(starts[int(np.argmax(c[starts + n] - c[starts]))])
    if axis == 0:
        return (ya, slice(xa.start + best, xa.start + best + n)), (yb, slice(xb.start + best, xb.start + best + n))
    return (slice(ya.start + best, ya.start + best + n), xa), (slice(yb.start + best, yb.start + best + n), xb)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    den = math.sqrt(float((a * a).sum()) * float((b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def _overlap_ncc(la: np.ndarray, lb: np.ndarray, dx: float, dy: float) -> tuple[float, float]:
    """NCC and texture SD of the pixels of a and b showing the same content when it moved by (dx, dy)."""
    h, w = la.shape
    ix, iy = int(round(dx)), int(round(dy))
    x0, x1 = max(0, -ix), min(w, w - ix)
    y0, y1 = max(0, -iy), min(h, h - iy)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return 0.0, 0.0
    pa = la[y0:y1, x0:x1]
    pb = lb[y0 + iy:y1 + iy, x0 + ix:x1 + ix]
    # texture: the SD after removing the smooth shading (lumina and glass are flat; tissue is not)
    sd = float(min(pa.std(), pb.std()))
    return _ncc(pa, pb), sd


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


def _register_luma(la, lb, pred, i, j, margin_px, min_quality, max_stage_error_px, upsample) -> PairShift:
    win = overlap_windows(pred, la.shape, margin_px)
    if win is None:
        return PairShift(i, j, pred, None, 0.0, False, 0.0, False, "no overlap")
    (sa, sb, prior) = win
    sa, sb = _best_segment(la, sa, sb)
    ca, cb = la[sa], lb[sb]
    # the crop offsets: crop i starts at (xa0, ya0) in tile i, crop j at (xb0, yb0) in tile j
    ya0, xa0 = sa[0].start, sa[1].start
    yb0, xb0 = sb[0].start, sb[1].start
    try:
        reg = register(ca, cb, prior=prior, upsample=upsample, check=False)
    except RegistrationError as exc:
        return PairShift(i, j, pred, None, 0.0, False, 0.0, False, f"registration failed: {exc}")
    # content moved by (dx, dy) from crop i to crop j: a point at (xa0 + u) in tile i is at (xb0 + u + dx) in
    # tile j; so p_j - p_i = xa0 - xb0 - dx
    off = (float(xa0 - xb0 - reg.dx_px), float(ya0 - yb0 - reg.dy_px))
    ncc, sd = _overlap_ncc(ca, cb, reg.dx_px, reg.dy_px)
    quality = max(0.0, ncc)
    err = math.hypot(off[0] - pred[0], off[1] - pred[1])
    reason = ""
    if sd < MIN_TEXTURE_SD:
        reason = f"no texture in the overlap (sd {sd:.1f} DN)"
    elif quality < min_quality:
        reason = f"low quality (NCC {quality:.2f} < {min_quality})"
    elif err > max_stage_error_px:
        reason = f"shift disagrees with the stage by {err:.0f} px (> {max_stage_error_px:.0f})"
    return PairShift(i, j, pred, off, quality, bool(reg.agree), float(reg.disagreement_px), not reason, reason)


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
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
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


# --- global alignment -------------------------------------------------------------------------------------

def _solve(n: int, edges: list[tuple[int, int, float, float, float]], predicted: np.ndarray,
           w_prior: float) -> np.ndarray:
    L = np.zeros((n, n))
    b = np.zeros((n, 2))
    idx = np.arange(n)
    L[idx, idx] = w_prior
    b += w_prior * predicted
    for i, j, mx, my, w in edges:
        L[i, i] += w
        L[j, j] += w
        L[i, j] -= w
        L[j, i] -= w
        b[j, 0] += w * mx
        b[j, 1] += w * my
        b[i, 0] -= w * mx
        b[i, 1] -= w * my
    return np.linalg.solve(L, b)


def solve_positions(predicted: np.ndarray, pairs: list[PairShift], *,
                    stage_sigma_px: float = DEFAULT_STAGE_SIGMA_PX, pair_sigma_px: float = 0.1,
                    outlier_px: float = 1.5, outlier_k: float = 4.0, max_rejections: int | None = None
                    ) -> Alignment:
    """Weighted least squares of all accepted pair offsets, weakly anchored to the predicted positions."""
    t0 = time.perf_counter()
    pred = np.asarray(predicted, float)
    n = len(pred)
    active = [k for k, p in enumerate(pairs) if p.accepted and p.offset is not None]
    w_prior = 1.0 / stage_sigma_px ** 2
    outliers: list[int] = []
    limit = max_rejections if max_rejections is not None else max(1, len(active) // 3)
    def edges_of(ks):
        return [(pairs[k].i, pairs[k].j, pairs[k].offset[0], pairs[k].offset[1],  # type: ignore[index]
                 max(pairs[k].quality, 0.05) ** 2 / pair_sigma_px ** 2) for k in ks]

    def residuals(pos, ks):
        return np.array([math.hypot(pos[pairs[k].j, 0] - pos[pairs[k].i, 0] - pairs[k].offset[0],  # type: ignore
                                    pos[pairs[k].j, 1] - pos[pairs[k].i, 1] - pairs[k].offset[1])  # type: ignore
                         for k in ks])

    pos = _solve(n, edges_of(active), pred, w_prior)
    res = residuals(pos, active)
    while len(active) and len(outliers) < limit:
        worst = int(np.argmax(res))
        if res[worst] <= outlier_px:
            break
        # leave-one-out: what the other pairs say about this one
        rest = active[:worst] + active[worst + 1:]
        pos_loo = _solve(n, edges_of(rest), pred, w_prior)
        r_loo = float(residuals(pos_loo, [active[worst]])[0])
        res_rest = residuals(pos_loo, rest)
        sigma = 1.4826 * float(np.median(res_rest)) if len(res_rest) else 0.0
        if r_loo <= max(outlier_px, outlier_k * sigma):
            break
        outliers.append(active[worst])
        active, pos, res = rest, pos_loo, res_rest
    registered = np.zeros(n, bool)
    for k in active:
        registered[pairs[k].i] = registered[pairs[k].j] = True
    return Alignment(positions=pos, predicted=pred, registered=registered, pairs=list(pairs), used=active,
                     outliers=outliers, residual_rms_px=float(np.sqrt(np.mean(res ** 2))) if len(res) else 0.0,
                     residual_max_px=float(res.max()) if len(res) else 0.0,
                     solve_s=time.perf_counter() - t0)


def stitch_positions(tiles: TileSource, predicted: np.ndarray, tile_shape: tuple[int, int], *,
                     gain: np.ndarray | None = None, stage_sigma_px: float = DEFAULT_STAGE_SIGMA_PX,
                     max_stage_error_px: float = DEFAULT_MAX_STAGE_ERROR_PX,
                     min_quality: float = DEFAULT_MIN_QUALITY, margin_px: int | None = None,
                     workers: int = 2) -> Alignment:
    """Pairwise registration of all overlapping neighbours, then the global solve."""
    t0 = time.perf_counter()
    if margin_px is None:
        margin_px = 0
    pairs = register_pairs(tiles, predicted, tile_shape, gain=gain, margin_px=margin_px,
                           min_quality=min_quality, max_stage_error_px=max_stage_error_px, workers=workers)
    t1 = time.perf_counter()
    al = solve_positions(predicted, pairs, stage_sigma_px=stage_sigma_px)
    al.register_s = t1 - t0
    return al


def grid_positions(predicted: np.ndarray) -> np.ndarray:
    """The deterministic "grid mosaic": tiles where the stage said they were, no registration."""
    return np.asarray(predicted, float).copy()


def position_errors(solved: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-tile error (px): distance between solved and true positions after removing the mean offset."""
    d = np.asarray(solved, float) - np.asarray(truth, float)
    d -= d.mean(axis=0)
    return np.hypot(d[:, 0], d[:, 1])
