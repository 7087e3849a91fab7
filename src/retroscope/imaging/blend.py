"""Blending tiles into a mosaic, a region (strip) at a time, so memory does not grow with the mosaic.

- **Feathering**: every tile is weighted by a ramp that falls from 1 in its interior to ~0 at its edges (the
  product of 1-D ramps, `ramp_px` wide); the mosaic is Σ w·tile / Σ w. Tiles are placed at subpixel positions
  (bilinear shift of only the rows a region needs). Multiband blending was not implemented: with
  subpixel-registered, flat-field corrected tiles the feathered seams are already below the noise (see the
  seam contrast of `retroscope bench stitch`).
- **Registered tiles first**: a tile the registration could not place (placed by the stage, 15-40 px off on
  a sparse section) is weighted `STAGE_PLACED_WEIGHT` × its ramp (`tile_weights`): where a registered tile
  covers a pixel too, the registered one's pixels are shown, handed over within a few px of its edge. Feathered
  alike, the stage-placed tile's glass washed a registered neighbour's tissue out over the whole overlap (a
  ghosted fade 150 px wide) and its offset tissue doubled the edge.
- `seam_contrast`: the mean relative intensity step across tile borders of a blended mosaic — how visible
  the seams are (vignetting makes them dark lines; flat-field correction should remove them).

Positions are tile origins in mosaic pixels (see `retroscope.imaging.stitch`). Pure functions.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import cv2
import numpy as np

TileSource = Callable[[int], np.ndarray] | Sequence[np.ndarray]


def _get(tiles: TileSource, i: int) -> np.ndarray:
    return tiles(i) if callable(tiles) else tiles[i]


STAGE_PLACED_WEIGHT = 0.002  # against a registered tile's ramp ((k + 0.5)/ramp: 0.03 10 px in, on a 720-px tile)


def tile_weights(registered: Sequence[bool]) -> list[float] | None:
    """Each tile's blend weight: 1 for the registered, STAGE_PLACED_WEIGHT for the stage-placed; None (all
    alike) when every tile or none is registered."""
    if all(registered) or not any(registered):
        return None
    return [1.0 if r else STAGE_PLACED_WEIGHT for r in registered]


def feather_ramp(n: int, ramp_px: float) -> np.ndarray:
    """1-D weights: (k + 0.5)/ramp rising from each end, 1 in the middle (never exactly 0)."""
    k = np.arange(n, dtype=np.float32)
    d = np.minimum(k + 0.5, n - 0.5 - k)
    return np.clip(d / max(ramp_px, 1.0), 1e-3, 1.0).astype(np.float32)


def mosaic_bounds(positions: np.ndarray, tile_shape: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """The origin shift that puts the top-left tile at (0, 0), and the mosaic size (width, height)."""
    p = np.asarray(positions, float)
    h, w = tile_shape[:2]
    origin = np.floor(p.min(axis=0))
    ext = p.max(axis=0) - origin
    return origin, (int(math.ceil(ext[0])) + w, int(math.ceil(ext[1])) + h)


def render_region(tiles: TileSource, positions: np.ndarray, tile_shape: tuple[int, int],
                  region: tuple[int, int, int, int], *, gain: np.ndarray | None = None,
                  ramp_px: float | None = None, background: int | tuple[int, int, int] = 255,
                  skip: Sequence[bool] | None = None, weight: Sequence[float] | None = None) -> np.ndarray:
    """The blended mosaic over `region` = (x0, y0, width, height) in mosaic pixels, RGB uint8.

    `positions` are in the same mosaic frame (subtract `mosaic_bounds` origin first); `gain` a flat-field
    gain (h, w, 3) applied to every tile; `skip[i]` leaves tile i out (e.g. empty glass not acquired);
    `weight[i]` scales tile i's ramp (`tile_weights`); `background`: the fill (grey level or RGB) where no
    tile reaches."""
    x0, y0, rw, rh = region
    h, w = tile_shape[:2]
    if ramp_px is None:
        ramp_px = 0.5 * min(h, w)
    wy_full, wx_full = feather_ramp(h, ramp_px), feather_ramp(w, ramp_px)
    acc = np.zeros((rh, rw, 3), np.float32)
    wsum = np.zeros((rh, rw), np.float32)
    p = np.asarray(positions, float)
    for i in range(len(p)):
        if skip is not None and skip[i]:
            continue
        px, py = p[i]
        # rows/cols of the region this tile covers
        ix0, iy0 = int(math.floor(px)), int(math.floor(py))
        fx, fy = px - ix0, py - iy0
        rx0, rx1 = max(x0, ix0), min(x0 + rw, ix0 + w + 1)
        ry0, ry1 = max(y0, iy0), min(y0 + rh, iy0 + h + 1)
        if rx0 >= rx1 or ry0 >= ry1:
            continue
        tile = _get(tiles, i)
        # source rows needed (with one extra for the bilinear shift)
        sy0, sy1 = max(0, ry0 - iy0 - 1), min(h, ry1 - iy0 + 1)
        sx0, sx1 = max(0, rx0 - ix0 - 1), min(w, rx1 - ix0 + 1)
        src = tile[sy0:sy1, sx0:sx1].astype(np.float32)
        if gain is not None:
            src = cv2.multiply(src, gain[sy0:sy1, sx0:sx1].astype(np.float32))
        wt = np.outer(wy_full[sy0:sy1], wx_full[sx0:sx1]).astype(np.float32)
        if weight is not None:
            wt *= np.float32(weight[i])
        # place: output pixel (X, Y) of the region samples the tile at (X - px, Y - py)
        ow, oh = rx1 - rx0, ry1 - ry0
        m = np.float32([[1, 0, (sx0 + ix0 + fx) - rx0], [0, 1, (sy0 + iy0 + fy) - ry0]])
        # the weighted tile and the weights shifted alike (premultiplied): at a tile's own border the
        # interpolation reaches outside it, and both fall there together, so the last partial pixel of the
        # mosaic's outer edge keeps the tile's value (a shifted tile times shifted weights darkened it by 1 − f)
        shifted = cv2.warpAffine(src * wt[..., None], m, (ow, oh), flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        wsh = cv2.warpAffine(wt, m, (ow, oh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=0)
        acc[ry0 - y0:ry1 - y0, rx0 - x0:rx1 - x0] += shifted
        wsum[ry0 - y0:ry1 - y0, rx0 - x0:rx1 - x0] += wsh
    out = np.empty((rh, rw, 3), np.float32)
    out[:] = np.broadcast_to(np.asarray(background, np.float32), (3,))
    ok = wsum > 1e-6
    out[ok] = acc[ok] / wsum[ok][:, None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def render_mosaic(tiles: TileSource, positions: np.ndarray, tile_shape: tuple[int, int], **kw
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The whole blended mosaic in memory (small scans, tests) and the positions in its frame."""
    origin, (mw, mh) = mosaic_bounds(positions, tile_shape)
    p = np.asarray(positions, float) - origin
    return render_region(tiles, p, tile_shape, (0, 0, mw, mh), **kw), p


def seam_contrast(mosaic: np.ndarray, positions: np.ndarray, tile_shape: tuple[int, int],
                  pairs: Sequence[tuple[int, int]], band_px: int = 16, reference: np.ndarray | None = None) -> float:
    """Mean relative intensity step across tile borders: for each pair of side-by-side tiles, the mean
    luma of a band along the middle of their overlap against that of bands of the same width a quarter
    tile away on either side (inside each tile), both averaged along the shared length of the seam:
    `1 − band / flanks` (> 0: the seam is darker), averaged over all seams, absolute value. The specimen
    makes single seams brighter or darker at random; averaged over the seams of a scan that mostly cancels
    (an 8×8 scan of tissue in focus: standard error ≈ 0.007), while shading (vignetting makes every seam
    darker) does not. With a `reference` — the same mosaic without shading, e.g. from a simulator's truth —
    each band is measured as mosaic / reference per colour channel, which removes the specimen from the
    measure. 0: no systematic seam."""
    def planes(img):
        img = np.asarray(img)
        if reference is None:
            return [cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) if img.ndim == 3 else
                    img.astype(np.float32)]
        return [img[..., c].astype(np.float32) for c in range(3)] if img.ndim == 3 else [img.astype(np.float32)]

    mos = planes(mosaic)
    ref = planes(reference) if reference is not None else None
    H, W = mos[0].shape
    h, w = tile_shape[:2]
    p = np.asarray(positions, float)

    def band(c: int, rows: slice, cols: slice) -> float:
        m = float(mos[c][rows, cols].mean())
        return m if ref is None else m / max(float(ref[c][rows, cols].mean()), 1e-6)

    steps = []
    for i, j in pairs:
        d = p[j] - p[i]
        bands: list[tuple[slice, slice]] = []
        if abs(d[0]) > abs(d[1]) * (w / h):  # side by side in x
            a, b = (i, j) if d[0] > 0 else (j, i)
            seam_x = 0.5 * (p[b, 0] + p[a, 0] + w)  # middle of the overlap
            y0 = int(max(p[a, 1], p[b, 1])) + 8
            y1 = int(min(p[a, 1], p[b, 1]) + h) - 8
            for x in (seam_x - w / 4, seam_x, seam_x + w / 4):
                c0, c1 = int(round(x - band_px / 2)), int(round(x + band_px / 2))
                if c0 < 0 or c1 > W or y1 - y0 < 16:
                    break
                bands.append((slice(y0, y1), slice(c0, c1)))
        else:
            a, b = (i, j) if d[1] > 0 else (j, i)
            seam_y = 0.5 * (p[b, 1] + p[a, 1] + h)
            x0 = int(max(p[a, 0], p[b, 0])) + 8
            x1 = int(min(p[a, 0], p[b, 0]) + w) - 8
            for y in (seam_y - h / 4, seam_y, seam_y + h / 4):
                r0, r1 = int(round(y - band_px / 2)), int(round(y + band_px / 2))
                if r0 < 0 or r1 > H or x1 - x0 < 16:
                    break
                bands.append((slice(r0, r1), slice(x0, x1)))
        if len(bands) < 3:
            continue
        per_plane = []
        for c in range(len(mos)):
            left, mid, right = (band(c, *bb) for bb in bands)
            if left + right > 0:
                per_plane.append(1.0 - mid / (0.5 * (left + right)))
        if per_plane:
            steps.append(float(np.mean(per_plane)))
    return abs(float(np.mean(steps))) if steps else 0.0
