"""Deterministic procedural noise in absolute specimen coordinates (µm).

Every value is a function of position and seed only, never of which tile or level asks for it, so tiles
join without seams and the 4x and 40x views show the same structures. Detail finer than two pixels of the
level being made is left out (an objective cannot resolve it, and it would alias).
"""

from __future__ import annotations

import cv2
import numpy as np

_M1 = np.uint64(0x9E3779B97F4A7C15)
_M2 = np.uint64(0xC2B2AE3D27D4EB4F)
_M3 = np.uint64(0x165667B19E3779F9)
_F1 = np.uint64(0xFF51AFD7ED558CCD)
_F2 = np.uint64(0xC4CEB9FE1A85EC53)
_S33 = np.uint64(33)
_S11 = np.uint64(11)


def hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Uniform [0, 1) per integer lattice point (a 64-bit mix), float64."""
    with np.errstate(over="ignore"):
        h = (np.asarray(ix, np.int64).astype(np.uint64) * _M1) ^ (np.asarray(iy, np.int64).astype(np.uint64) * _M2)
        h ^= np.uint64(seed & 0xFFFFFFFF) * _M3
        h ^= h >> _S33
        h *= _F1
        h ^= h >> _S33
        h *= _F2
        h ^= h >> _S33
    return (h >> _S11).astype(np.float64) * (1.0 / 9007199254740992.0)


def _cubic_weights(t: np.ndarray) -> np.ndarray:
    """OpenCV's bicubic kernel (a = -0.75) for the 4 neighbours at offsets -1, 0, 1, 2."""
    a = -0.75
    x = np.stack([1 + t, t, 1 - t, 2 - t], axis=-1)
    ax = np.abs(x)
    near = ((a + 2) * ax - (a + 3)) * ax * ax + 1
    far = ((a * ax - 5 * a) * ax + 8 * a) * ax - 4 * a
    return np.where(ax <= 1, near, np.where(ax < 2, far, 0.0))


def _axis_matrix(coords: np.ndarray, i0: int, n: int) -> np.ndarray:
    """Dense (len(coords), n) interpolation weights from lattice coordinate to lattice nodes i0..i0+n-1."""
    base = np.floor(coords).astype(np.int64)
    w = _cubic_weights(coords - base)
    mat = np.zeros((coords.size, n), np.float64)
    rows = np.arange(coords.size)
    for k in range(4):
        mat[rows, base - 1 + k - i0] = w[:, k]
    return mat


def value_noise_grid(x0_um: float, y0_um: float, um_per_px: float, shape: tuple[int, int],
                     cell_um: float, seed: int) -> np.ndarray:
    """Value noise in [0, 1] sampled at pixel centres of a (rows, cols) grid whose corner is (x0, y0)."""
    rows, cols = shape
    gx = (x0_um + (np.arange(cols) + 0.5) * um_per_px) / cell_um
    gy = (y0_um + (np.arange(rows) + 0.5) * um_per_px) / cell_um
    ix0, iy0 = int(np.floor(gx[0])) - 2, int(np.floor(gy[0])) - 2
    nx, ny = int(np.floor(gx[-1])) - ix0 + 4, int(np.floor(gy[-1])) - iy0 + 4
    lat_x, lat_y = np.meshgrid(np.arange(ix0, ix0 + nx), np.arange(iy0, iy0 + ny))
    lattice = hash01(lat_x, lat_y, seed)
    if cell_um / um_per_px >= 8:
        # Few lattice points, large magnification: exact separable interpolation (OpenCV's warp
        # quantises positions to 1/32 of a source pixel, which would show as steps here).
        out = _axis_matrix(gy, iy0, ny) @ lattice @ _axis_matrix(gx, ix0, nx).T
        return np.clip(out, 0.0, 1.0).astype(np.float32)
    s = um_per_px / cell_um
    m = np.array([[s, 0, gx[0] - ix0], [0, s, gy[0] - iy0]], np.float64)
    out = cv2.warpAffine(lattice.astype(np.float32), m, (cols, rows),
                         flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return np.clip(out, 0.0, 1.0)


def value_noise_points(x_um: np.ndarray, y_um: np.ndarray, cell_um: float, seed: int) -> np.ndarray:
    """The same value noise at scattered points."""
    gx, gy = np.asarray(x_um, np.float64) / cell_um, np.asarray(y_um, np.float64) / cell_um
    bx, by = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    wx, wy = _cubic_weights(gx - bx), _cubic_weights(gy - by)
    out = np.zeros(gx.shape, np.float64)
    lattice = None
    if bx.size:
        # points in a small box (a tile's nuclei, a field's samples): the box's lattice hashed once and looked
        # up, the same values as hashing each point's 16 neighbours (4-8x faster)
        x0, y0 = int(bx.min()) - 1, int(by.min()) - 1
        nx, ny = int(bx.max()) - x0 + 3, int(by.max()) - y0 + 3
        if nx * ny <= max(4 * bx.size, 4096):
            lx, ly = np.meshgrid(np.arange(x0, x0 + nx), np.arange(y0, y0 + ny))
            lattice = hash01(lx, ly, seed)
            rx, ry = bx - x0, by - y0
    for j in range(4):
        for i in range(4):
            h = hash01(bx - 1 + i, by - 1 + j, seed) if lattice is None else lattice[ry - 1 + j, rx - 1 + i]
            out += wy[..., j] * wx[..., i] * h
    return np.clip(out, 0.0, 1.0)


def octave_cells(base_cell_um: float, octaves: int, um_per_px: float) -> list[tuple[float, float]]:
    """(cell, weight) of the fBm octaves that the level resolves (cell ≥ 2 px)."""
    cells = [(base_cell_um / 2 ** k, 0.5 ** k) for k in range(octaves)]
    kept = [(c, w) for c, w in cells if c >= 2 * um_per_px]
    return kept or [cells[0]]


def fbm_grid(x0_um, y0_um, um_per_px, shape, base_cell_um, octaves, seed) -> np.ndarray:
    """Fractal sum of value noise, normalised by all octaves' weights so levels agree in contrast."""
    total = sum(0.5 ** k for k in range(octaves))
    acc = np.zeros(shape, np.float32)
    for k, (cell, w) in enumerate(octave_cells(base_cell_um, octaves, um_per_px)):
        acc += w * value_noise_grid(x0_um, y0_um, um_per_px, shape, cell, seed + 7919 * k)
    missing = total - sum(w for _, w in octave_cells(base_cell_um, octaves, um_per_px))
    return (acc + 0.5 * missing) / total  # unresolved octaves contribute their mean


def fbm_points(x_um, y_um, base_cell_um, octaves, seed) -> np.ndarray:
    total = sum(0.5 ** k for k in range(octaves))
    acc = np.zeros(np.shape(x_um), np.float64)
    for k in range(octaves):
        acc += 0.5 ** k * value_noise_points(x_um, y_um, base_cell_um / 2 ** k, seed + 7919 * k)
    return acc / total


def smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3 - 2 * t)
