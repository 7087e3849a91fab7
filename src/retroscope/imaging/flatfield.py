"""Flat-field (shading) correction for tile scans: from a blank-field reference, or estimated from the tiles.

The shading of a bright-field microscope (vignetting, uneven lamp) multiplies every tile alike; the specimen
differs from tile to tile and only ever takes light away. So, per pixel, the **brightest tiles** are the
witnesses of the shading: glass where the scan has any, the clearest tissue where it has none. On tiles
reduced 8×, per pixel the samples whose luma lies within `BRIGHT_BAND` of the upper envelope (the
`BRIGHT_PERCENTILE` over the tiles) are kept and their median log intensity is taken per colour channel; a
smooth surface (a 2-D polynomial, degree 4 by default; vignetting is smooth and nearly radial) is fitted to
it by least squares, so that what is left of the specimen and the noise do not end up in the correction.
(The plain median over all tiles, used before, follows the specimen where a scan is half tissue, half glass:
pink stroma absorbs green, so green was over-corrected and blank glass came out lime green.) Saturated
pixels are left out.

The result is a *flat* (the smooth expected blank-field image in DN), turned into a per-pixel gain with the
capture pipeline's own `retroscope.imaging.correction.flat_field_gain` and applied with `correct_frame`, so a
scan corrected from its own tiles and one corrected from a blank-field reference behave alike.
Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

from typing import Callable, Sequence

import cv2
import numpy as np

from retroscope.imaging.correction import correct_frame, flat_field_gain, flat_level, smooth_flat

REDUCE = 8
MIN_TILES = 8  # fewer tiles than this: the median still shows the specimen; no estimate
SATURATED_DN = 250.0
BRIGHT_PERCENTILE = 90.0  # the upper envelope of a pixel's luma over the tiles (robust to one bright outlier)
BRIGHT_BAND = 0.06  # log luma below the envelope still counted as a witness (noise, lamp flicker: < 1 %)


class FlatFieldError(ValueError):
    """The flat field cannot be estimated from these tiles (too few, or all saturated)."""


def _design(xs: np.ndarray, ys: np.ndarray, degree: int) -> np.ndarray:
    cols = []
    for d in range(degree + 1):
        for k in range(d + 1):
            cols.append(xs ** (d - k) * ys ** k)
    return np.stack(cols, axis=-1)


def fit_smooth(log_image: np.ndarray, valid: np.ndarray, degree: int = 4) -> Callable[[int, int], np.ndarray]:
    """Least-squares 2-D polynomial fit of a (h, w) image on its valid pixels; returns `f(h, w)` that
    evaluates it on a full-size grid (coordinates normalised to [−1, 1] on both grids)."""
    h, w = log_image.shape
    ys, xs = np.mgrid[0:h, 0:w]
    xn = (xs + 0.5) / w * 2 - 1
    yn = (ys + 0.5) / h * 2 - 1
    m = valid.ravel()
    if m.sum() < (degree + 1) * (degree + 2):
        raise FlatFieldError("flat field: too few usable pixels to fit the shading")
    a = _design(xn.ravel()[m], yn.ravel()[m], degree)
    coef, *_ = np.linalg.lstsq(a, log_image.ravel()[m], rcond=None)

    def evaluate(H: int, W: int) -> np.ndarray:
        x = ((np.arange(W) + 0.5) / W * 2 - 1).astype(np.float64)
        y = ((np.arange(H) + 0.5) / H * 2 - 1).astype(np.float64)
        # separable evaluation: Σ c_dk x^(d-k) y^k
        out = np.zeros((H, W))
        i = 0
        for d in range(degree + 1):
            for k in range(d + 1):
                out += coef[i] * np.outer(y ** k, x ** (d - k))
                i += 1
        return out

    return evaluate


def estimate_flat(tiles: Sequence[np.ndarray] | Callable[[int], np.ndarray], n: int | None = None, *,
                  degree: int = 4, max_tiles: int = 400, positions: np.ndarray | None = None) -> np.ndarray:
    """The smooth blank-field image (float32, (h, w, 3), DN) estimated from the tiles of a scan.

    With the tiles' `positions` (px, predicted from the stage is enough), the estimate is chosen by the
    overlaps: the same specimen seen at two places of the field must come out alike once corrected. Of the
    bright-witness estimate (glass), the median over all tiles (tissue everywhere) and no correction, the
    one whose corrected overlaps agree best is kept. Without positions: the median."""
    count = len(tiles) if n is None else n  # type: ignore[arg-type]
    if count < MIN_TILES:
        raise FlatFieldError(f"flat field: need at least {MIN_TILES} tiles to estimate it from the scan "
                             f"(got {count}); take a blank-field reference instead")
    idx = np.linspace(0, count - 1, min(count, max_tiles)).round().astype(int)
    small = []
    shape = None
    for i in idx:
        t = tiles(int(i)) if callable(tiles) else tiles[int(i)]
        if t.ndim != 3 or t.shape[2] != 3:
            raise FlatFieldError(f"flat field: tiles must be RGB (rows, cols, 3) (got {t.shape})")
        if shape is None:
            shape = t.shape
        elif t.shape != shape:
            raise FlatFieldError(f"flat field: all tiles must have one shape (got {t.shape} and {shape})")
        h, w = t.shape[:2]
        small.append(cv2.resize(t, (max(8, w // REDUCE), max(8, h // REDUCE)),
                                interpolation=cv2.INTER_AREA).astype(np.float32))
    assert shape is not None
    stack = np.stack(small)  # (n, h', w', 3)
    stack[stack >= SATURATED_DN] = np.nan  # saturated: says nothing about the shading
    stack[stack < 1.0] = np.nan
    log_stack = np.log(stack)

    def fitted(log_img: np.ndarray, H: int, W: int) -> np.ndarray:
        out = np.empty((H, W, 3), np.float32)
        for c in range(3):
            valid = np.isfinite(log_img[..., c])
            out[..., c] = fit_smooth(np.where(valid, log_img[..., c], 0.0), valid, degree)(H, W)
        return out

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(log_stack, axis=0)
    if positions is None:
        return np.exp(fitted(median, shape[0], shape[1]))
    sh, sw = stack.shape[1:3]
    candidates = {"glass": _bright_witness_log(log_stack), "median": median,
                  "median_one_shape": _one_shape(median, log_stack)}
    small_logs = {k: fitted(v, sh, sw) for k, v in candidates.items()}
    small_logs["none"] = np.zeros((sh, sw, 3), np.float32)
    pos = np.asarray(positions, float)[idx] * (sw / shape[1])
    score = {k: _overlap_disagreement(log_stack, pos, v) for k, v in small_logs.items()}
    best = min(score, key=lambda k: score[k]) if np.isfinite(min(score.values())) else "median"
    if best == "none":
        return np.full(shape, float(np.nanpercentile(stack, 98)), np.float32)
    return np.exp(fitted(candidates[best], shape[0], shape[1]))


def _one_shape(median: np.ndarray, log_stack: np.ndarray) -> np.ndarray:
    """The median's shape from the channel the specimen modulates least (the smallest spread over the tiles),
    at each channel's own level. Vignetting dims all three channels alike; the median of a channel the stain
    takes much of (green under eosin) carries the specimen's sampling noise into that channel's flat alone
    (on the 8×8 reference scan: green shading left over the field 0.81 % SD, red and blue 0.16 %)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanmean(np.nanstd(log_stack, axis=0).reshape(-1, 3), axis=0)
        calm = int(np.nanargmin(spread))
        shape = median[..., calm] - np.nanmean(median[..., calm])
        return shape[..., None] + np.nanmean(median.reshape(-1, 3), axis=0)


def _overlap_disagreement(log_stack: np.ndarray, pos: np.ndarray, log_flat: np.ndarray) -> float:
    """Mean over overlapping tile pairs of the median |difference| of corrected log luma on their overlap
    (reduced tiles at reduced positions, rounded to the pixel: the shading is smooth)."""
    corr = np.nanmean(log_stack - log_flat[None], axis=3)  # (n, h', w')
    n, h, w = corr.shape
    out = []
    for a in range(n):
        for b in range(a + 1, n):
            dx, dy = (int(round(v)) for v in pos[b] - pos[a])
            if abs(dx) >= w - 2 or abs(dy) >= h - 2:
                continue
            ya, yb = slice(max(0, dy), min(h, h + dy)), slice(max(0, -dy), min(h, h - dy))
            xa, xb = slice(max(0, dx), min(w, w + dx)), slice(max(0, -dx), min(w, w - dx))
            d = np.abs(corr[a][ya, xa] - corr[b][yb, xb])
            if np.isfinite(d).sum() >= 16:
                out.append(float(np.nanmedian(d)))
    return float(np.mean(out)) if out else float("inf")


def _bright_witness_log(log_stack: np.ndarray) -> np.ndarray:
    """Per pixel and channel, the median log intensity of the samples (axis 0) near the upper envelope of
    their luma: the shading, with as little of the specimen as the scan allows."""
    import warnings

    with warnings.catch_warnings():  # all-NaN pixels (saturated everywhere) stay NaN and are not fitted
        warnings.simplefilter("ignore", RuntimeWarning)
        luma = np.nanmean(log_stack, axis=3)  # (n, h', w')
        upper = np.nanpercentile(luma, BRIGHT_PERCENTILE, axis=0)
        witness = luma >= upper[None] - BRIGHT_BAND
        return np.nanmedian(np.where(witness[..., None], log_stack, np.nan), axis=0)


def gain_from_tiles(tiles, n: int | None = None, **kw) -> np.ndarray:
    """Per-pixel gain (float32, (h, w, 3)) that flattens the shading estimated from the tiles."""
    return flat_field_gain(estimate_flat(tiles, n, **kw))


def shading_from_tiles(tiles, n: int | None = None, **kw) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The flat-field gain estimated from the tiles and the mosaic's declared fill (`blank_fill`)."""
    flat = estimate_flat(tiles, n, **kw)
    return flat_field_gain(flat), blank_fill(flat)


def blank_fill(flat: np.ndarray) -> tuple[int, int, int]:
    """The declared fill of a mosaic beyond its scanned area: a neutral grey at the corrected blank field's
    brightness (glass where the scan saw glass), so unscanned corners neither glare white nor pass for
    specimen."""
    v = int(round(float(np.mean(flat_level(flat)))))
    return (v, v, v)


def gain_from_reference(flat: np.ndarray, dark: np.ndarray | None = None, sigma_px: float = 8.0) -> np.ndarray:
    """Per-pixel gain from a blank-field reference (the capture pipeline's flat), smoothed."""
    return flat_field_gain(smooth_flat(flat, sigma_px), dark)


def apply_gain(tile: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    """The tile with the gain applied (RGB uint8)."""
    return tile if gain is None else correct_frame(tile, gain=gain)
