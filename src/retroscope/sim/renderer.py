"""Noise-free image formation: the specimen's transmittance as the objective sees it, blurred by defocus.

One frame costs one region fetch from the tile cache, one Gaussian blur and one affine warp per blur level
(rotation, flips, sub-pixel position). A large blur is taken from a coarser level of the same specimen
(µm/px × 2^k), so defocus never makes the work grow. When the defocus varies across the field (a tilted
or curved slide at high NA) a few blur levels are blended per pixel.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict

import cv2
import numpy as np

from retroscope.sim.optics import Optics
from retroscope.sim.specimen import TileCache

SIGMA_NONE_PX = 0.3  # below this a blur is not worth doing
SIGMA_SPREAD_PX = 0.15  # defocus variation across the field above which blur levels are blended ...
SIGMA_SPREAD_FRAC = 0.1  # ... and above this share of the blur
SIGMA_DIRECT_MAX_PX = 2.0  # above this, blur from a coarser specimen level
MAX_BLUR_LEVELS = 3
GRID = (9, 5)  # where the defocus is evaluated across the field (cols, rows)


class Renderer:
    def __init__(self, optics: Optics, tiles: TileCache) -> None:
        self.optics = optics
        self.tiles = tiles
        self.layers_um = list(tiles.specimen.layer_depths_um())
        self._blurred: OrderedDict[tuple, np.ndarray] = OrderedDict()  # last blurred regions (static live view)
        self._lock = threading.Lock()
        self._local = threading.local()  # per-thread scratch images: fresh 3-11 MB arrays per frame cost page faults

    def _scratch(self, name: str, shape: tuple, dtype=np.uint8) -> np.ndarray:
        bufs = self._local.__dict__.setdefault("bufs", {})
        b = bufs.get(name)
        if b is None or b.shape != shape or b.dtype != dtype:
            b = bufs[name] = np.empty(shape, dtype)
        return b

    def forget_blurred(self) -> None:
        """Drop the cached blurred regions (benchmarks that must not profit from a static view)."""
        with self._lock:
            self._blurred.clear()

    def defocus_grid_um(self, stage_xyz: tuple[float, float, float], objective: str, binning: int,
                        size: tuple[int, int], layer_um: float) -> np.ndarray:
        """Defocus (stage z − focus z) of one layer on a GRID over the field, (rows, cols)."""
        w, h = size
        upp = self.optics.um_per_px(objective, binning)
        c = self.optics.centre_specimen_um(stage_xyz[:2], objective)
        jj, ii = np.meshgrid(np.linspace(0, w - 1, GRID[0]) - (w - 1) / 2,
                             np.linspace(0, h - 1, GRID[1]) - (h - 1) / 2)
        mx, my = np.einsum("ab,bij->aij", upp * self.optics.rf_inv, np.stack([jj, ii])) + c[:, None, None]
        parfocal = self.optics.cfg.optics.objectives[objective].parfocal_um
        return stage_xyz[2] - (self.optics.surface_z_um(-mx, -my) + parfocal + layer_um)

    def render(self, stage_xyz: tuple[float, float, float], objective: str, binning: int,
               size: tuple[int, int], in_focus: bool = False, scratch: bool = False) -> np.ndarray:
        """RGB uint8 transmittance of the field of view, (h, w, 3); `in_focus`: diffraction blur only.

        `scratch`: the result may live in this thread's scratch memory, valid until the next render (the
        camera passes it straight to the sensor); otherwise it is a fresh array."""
        out = None
        n = len(self.layers_um)
        for layer, depth in enumerate(self.layers_um):
            if in_focus:
                sig = np.full(GRID[::-1], float(self.optics.sigma_px(objective, 0.0, binning)))
            else:
                dz = self.defocus_grid_um(stage_xyz, objective, binning, size, depth)
                sig = np.asarray(self.optics.sigma_px(objective, dz, binning))
            img = self._render_layer(stage_xyz, objective, binning, size, layer, sig)
            if out is None:
                out = img if n == 1 else img.copy()  # the next layer reuses the scratch images
            else:  # layers absorb in turn: transmittances multiply
                out = cv2.multiply(out, img, scale=1.0 / 255.0)
        return out if scratch or n > 1 else out.copy()

    # ------------------------------------------------------------------------------------------------
    def _render_layer(self, stage_xyz, objective, binning, size, layer, sig_grid) -> np.ndarray:
        s_lo, s_hi = float(sig_grid.min()), float(sig_grid.max())
        # Blend levels only where the spread matters: above 0.15 px, and above 10% of the blur itself
        # (far from focus a few % of σ change nothing a focus measure or an eye can tell).
        if s_hi - s_lo <= max(SIGMA_SPREAD_PX, SIGMA_SPREAD_FRAC * float(np.median(sig_grid))):
            sigmas = [float(np.median(sig_grid))]
        else:
            k = min(MAX_BLUR_LEVELS, max(2, math.ceil((s_hi - s_lo) / 1.5) + 1))
            sigmas = list(np.linspace(s_lo, s_hi, k))
        # One specimen level for every blur level, the one the sharpest needs (measured faster than warping
        # each level from its own coarser level and blending the warped images, and no resampling between).
        f = _level_factor(sigmas[0])
        # One region for every blur level; blend in its frame, then warp once.
        geo = self._geometry(stage_xyz, objective, binning, size, f, sigmas[-1] / f)
        regions = [self._blurred_region(stage_xyz, objective, binning, size, layer, s, f, geo)[0] for s in sigmas]
        w, h = size
        if len(regions) == 1:
            return self._warp(regions[0], geo, size, dst=self._scratch("warp0", (h, w, 3)))
        lin, off, col0, row0, cols, rows = geo
        # Region pixel (c, r) -> output pixel: invert L = lin·(j, i) + off.
        inv = np.linalg.inv(lin)
        to_out = np.hstack([inv, (inv @ (np.array([col0, row0]) - off))[:, None]])
        return self._warp(self._blend(sig_grid, sigmas, size, regions, to_out, (cols, rows)), geo, size,
                          dst=self._scratch("warp0", (h, w, 3)))

    def _blend(self, sig_grid, sigmas, size, images, to_out=None, image_size=None) -> np.ndarray:
        """Per-pixel blend of blur levels by the defocus at each pixel (piecewise linear in σ)."""
        w, h = size
        k = len(sigmas)
        grid_pos = ((sig_grid - sigmas[0]) / ((sigmas[-1] - sigmas[0]) / (k - 1))).astype(np.float32)
        # Output pixel -> grid coordinate (the grid nodes span the field), composed with image -> output.
        to_grid = np.array([[(GRID[0] - 1) / (w - 1), 0, 0], [0, (GRID[1] - 1) / (h - 1), 0], [0, 0, 1]])
        if to_out is not None:
            to_grid = to_grid @ np.vstack([to_out, [0, 0, 1]])
        bw, bh = image_size or size
        pos = cv2.warpAffine(grid_pos, to_grid[:2], (bw, bh), dst=self._scratch("pos", (bh, bw), np.float32),
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        t = self._scratch("t", (bh, bw), np.float32)
        u = self._scratch("u", (bh, bw), np.float32)
        out = images[0]
        for i in range(1, k):  # pixels past level i take it; between i-1 and i they mix
            cv2.subtract(pos, float(i - 1), dst=t)  # OpenCV's passes run on both cores; numpy's on one
            cv2.threshold(t, 1.0, 1.0, cv2.THRESH_TRUNC, dst=t)
            cv2.threshold(t, 0.0, 0.0, cv2.THRESH_TOZERO, dst=t)
            cv2.subtract(1.0, t, dst=u)
            out = cv2.blendLinear(out, images[i], u, t, dst=self._scratch(f"blend{i % 2}", images[i].shape))
        return out

    def _geometry(self, stage_xyz, objective, binning, size, f: int, s_level: float) -> tuple:
        """Where the output lands on specimen level µm/px × f: (lin, off, col0, row0, cols, rows)."""
        w, h = size
        upp = self.optics.um_per_px(objective, binning) * f
        c = self.optics.centre_specimen_um(stage_xyz[:2], objective)
        # Output pixel (j, i) -> level pixel L = lin·(j, i) + off (pixel centres at (n + 0.5)·upp).
        lin = self.optics.rf_inv / f
        off = c / upp - lin @ np.array([(w - 1) / 2, (h - 1) / 2]) - 0.5
        corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float)
        pts = corners @ lin.T + off
        margin = int(math.ceil(3 * s_level)) + 2
        col0, row0 = (np.floor(pts.min(axis=0)) - margin).astype(int)
        col1, row1 = (np.ceil(pts.max(axis=0)) + margin).astype(int)
        return lin, off, int(col0), int(row0), int(col1 - col0 + 1), int(row1 - row0 + 1)

    def _blurred_region(self, stage_xyz, objective, binning, size, layer, sigma: float, f: int,
                        geo: tuple | None = None) -> tuple[np.ndarray, tuple]:
        s_level = sigma / f
        if geo is None:
            geo = self._geometry(stage_xyz, objective, binning, size, f, s_level)
        _, _, col0, row0, cols, rows = geo
        key = (objective, binning, layer, f, round(s_level, 4), col0, row0, cols, rows)
        with self._lock:
            region = self._blurred.get(key)
            if region is not None:
                self._blurred.move_to_end(key)
        if region is None:
            blur = s_level > SIGMA_NONE_PX
            region = self.tiles.region(self.optics.um_per_px(objective, binning) * f, layer, col0, row0, cols, rows,
                                       out=self._scratch("region", (rows, cols, 3)) if blur else None)
            if blur:  # the blurred copy is what the cache keeps
                region = cv2.GaussianBlur(region, (0, 0), s_level, borderType=cv2.BORDER_REPLICATE)
            with self._lock:
                self._blurred[key] = region
                while len(self._blurred) > 8:
                    self._blurred.popitem(last=False)
        return region, geo

    @staticmethod
    def _warp(region: np.ndarray, geo: tuple, size: tuple[int, int], dst: np.ndarray | None = None) -> np.ndarray:
        lin, off, col0, row0, _, _ = geo
        m = np.hstack([lin, (off - np.array([col0, row0]))[:, None]])
        return cv2.warpAffine(region, m, size, dst=dst, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)


def _level_factor(sigma: float) -> int:
    """Coarser specimen level for large blurs: f = 2^k with sigma / f <= SIGMA_DIRECT_MAX_PX."""
    f = 1
    while sigma / f > SIGMA_DIRECT_MAX_PX:
        f *= 2
    return f


def motion_blur(img: np.ndarray, d_px: np.ndarray) -> np.ndarray:
    """Smear an image along the image-frame displacement `d_px` covered during the exposure."""
    length = float(np.hypot(*d_px))
    if length < 0.5:
        return img
    n = int(math.ceil(length)) | 1
    kernel = np.zeros((n, n), np.float32)
    centre = (n - 1) / 2
    u = d_px / length
    # Sample the segment densely so the kernel is an anti-aliased line of the true length.
    for t in np.linspace(-length / 2, length / 2, 4 * n):
        x, y = centre + t * u[0], centre + t * u[1]
        x0, y0 = int(math.floor(x)), int(math.floor(y))
        fx, fy = x - x0, y - y0
        for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy),
                            (1, 1, fx * fy)):
            if 0 <= x0 + dx < n and 0 <= y0 + dy < n:
                kernel[y0 + dy, x0 + dx] += wgt
    kernel /= kernel.sum()
    return cv2.filter2D(img, -1, kernel, borderType=cv2.BORDER_REPLICATE)
