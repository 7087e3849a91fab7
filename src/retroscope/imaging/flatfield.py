"""Flat-field (shading) correction for tile scans: from a blank-field reference, or estimated from the tiles.

The shading of a bright-field microscope (vignetting, uneven lamp) multiplies every tile alike; the specimen
differs from tile to tile. So, per pixel and colour channel, the **median over many tiles** of the log
intensity is the log shading plus a constant (plus what is left of the specimen, which a median over
independent fields mostly removes). That median is taken on tiles reduced 8×, and a smooth surface (a 2-D
polynomial, degree 4 by default; vignetting is smooth and nearly radial) is fitted to it by least squares,
so that what is left of the specimen and the noise do not end up in the correction. Empty tiles (glass) are
the best witnesses of the shading: they are used like the others, and saturated pixels are left out.

The result is a *flat* (the smooth expected blank-field image in DN), turned into a per-pixel gain with the
capture pipeline's own `retroscope.imaging.correction.flat_field_gain` and applied with `correct_frame`, so a
scan corrected from its own tiles and one corrected from a blank-field reference behave alike.
Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

from typing import Callable, Sequence

import cv2
import numpy as np

from retroscope.imaging.correction import correct_frame, flat_field_gain, smooth_flat

REDUCE = 8
MIN_TILES = 8  # fewer tiles than this: the median still shows the specimen; no estimate
SATURATED_DN = 250.0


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
                  degree: int = 4, max_tiles: int = 400) -> np.ndarray:
    """The smooth blank-field image (float32, (h, w, 3), DN) estimated from the tiles of a scan."""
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
    log_med = np.nanmedian(np.log(stack), axis=0)  # (h', w', 3)
    out = np.empty(shape, np.float32)
    for c in range(3):
        valid = np.isfinite(log_med[..., c])
        f = fit_smooth(np.where(valid, log_med[..., c], 0.0), valid, degree)
        out[..., c] = np.exp(f(shape[0], shape[1]))
    return out


def gain_from_tiles(tiles, n: int | None = None, **kw) -> np.ndarray:
    """Per-pixel gain (float32, (h, w, 3)) that flattens the shading estimated from the tiles."""
    return flat_field_gain(estimate_flat(tiles, n, **kw))


def gain_from_reference(flat: np.ndarray, dark: np.ndarray | None = None, sigma_px: float = 8.0) -> np.ndarray:
    """Per-pixel gain from a blank-field reference (the capture pipeline's flat), smoothed."""
    return flat_field_gain(smooth_flat(flat, sigma_px), dark)


def apply_gain(tile: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    """The tile with the gain applied (RGB uint8)."""
    return tile if gain is None else correct_frame(tile, gain=gain)
