"""Focus measure: one number per frame that peaks at best focus (the RetroScope paper's design).

On the luma of a region (default: the central 50 % × 50 % of the frame):

1. a light Gaussian blur (3×3, σ ≈ 0.8 px) so sensor noise does not pass for detail;
2. per pixel the squared Laplacian (variance of Laplacian) plus the gradient energy (3×3 Sobel/Scharr-type
   derivative, computed on OpenCV's int16 path for speed);
3. both pooled per tile (a grid over the region); tiles whose contrast (SD / mean luma) is below a gate
   are dropped, so blank glass or lumina do not dilute the score;
4. the mean over the strongest tiles (by default the top 25 %, at least one).

Everything is divided by the region's mean luma squared, so the score does not change when the exposure
or gain (or the lamp) change, as long as nothing clips. A region without any tile passing the gate scores 0.

Pure function: numpy/OpenCV in, numbers out. Budget: ≤ 3 ms for the default region of a 1280×720 frame.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np

DEFAULT_TILES = (8, 6)  # (columns, rows) of tiles over the region
DEFAULT_TOP_FRACTION = 0.25
DEFAULT_CONTRAST_GATE = 0.02  # tile luma SD / region mean luma
BLUR_SIGMA_PX = 0.8

Region = tuple[int, int, int, int]  # (x, y, width, height) in pixels


@dataclass(frozen=True)
class FocusMeasure:
    score: float  # the focus score (dimensionless; larger = sharper)
    tiles_used: int  # tiles pooled
    tiles_passing: int  # tiles above the contrast gate
    tiles_total: int
    mean_luma: float  # 0..255


def centre_region(width: int, height: int, fraction: float = 0.5) -> Region:
    """The central `fraction` × `fraction` of a frame, as (x, y, w, h)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"region fraction must be in (0, 1] (got {fraction})")
    w, h = max(1, int(round(width * fraction))), max(1, int(round(height * fraction)))
    return (width - w) // 2, (height - h) // 2, w, h


def to_luma(image: np.ndarray) -> np.ndarray:
    """Luma (Rec. 601) as float32; a grey image is converted to float32 as it is."""
    if image.ndim == 2:
        return image.astype(np.float32, copy=False)
    if image.ndim == 3 and image.shape[2] == 3:
        if image.dtype != np.uint8:
            image = np.clip(image, 0, 255).astype(np.uint8)
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32)
    if image.ndim == 3 and image.shape[2] == 1:
        return image[:, :, 0].astype(np.float32)
    raise ValueError(f"image must be (rows, cols) or (rows, cols, 3) (got shape {image.shape})")


def texture_highpass(image: np.ndarray) -> np.ndarray:
    """The luma at a quarter of the size less its smooth shading (σ 8 px there): on empty glass only the noise
    is left, so its spread says how much there is to see (a tile's texture, a field's textured blocks)."""
    g = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    small = cv2.resize(g, (g.shape[1] // 4, g.shape[0] // 4), interpolation=cv2.INTER_AREA).astype(np.float32)
    return small - cv2.GaussianBlur(small, (0, 0), 8)


_local = threading.local()


def _buffers(h: int, w: int) -> dict[str, np.ndarray]:
    cache = getattr(_local, "buffers", None)
    if cache is None or cache["grey"].shape != (h, w):
        cache = {"grey": np.empty((h, w), np.uint8), "blur": np.empty((h, w), np.uint8),
                 "lap": np.empty((h, w), np.int16), "gx": np.empty((h, w), np.int16),
                 "gy": np.empty((h, w), np.int16), "f1": np.empty((h, w), np.float32),
                 "f2": np.empty((h, w), np.float32)}
        _local.buffers = cache
    return cache


def luma_u8(image: np.ndarray) -> np.ndarray:
    """Luma as uint8 (RGB uint8 through Rec. 601; other inputs clipped to 0..255)."""
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if image.ndim == 2 and image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    return np.clip(to_luma(image), 0, 255).astype(np.uint8)


def focus_measure(image: np.ndarray, region: Region | str | None = "centre", *,
                  tiles: tuple[int, int] = DEFAULT_TILES, top_fraction: float = DEFAULT_TOP_FRACTION,
                  contrast_gate: float = DEFAULT_CONTRAST_GATE) -> FocusMeasure:
    """The focus score of `image` (RGB uint8 or grey) over `region`: "centre" (default), None (whole frame)
    or (x, y, w, h) pixels."""
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be (rows, cols) or (rows, cols, 3) (got shape {image.shape})")
    h_img, w_img = image.shape[:2]
    if region == "centre":
        region = centre_region(w_img, h_img)
    elif region is None:
        region = (0, 0, w_img, h_img)
    elif isinstance(region, str):
        raise ValueError(f"region must be 'centre', None or (x, y, w, h) (got {region!r})")
    x, y, w, h = (int(v) for v in region)
    if w < 8 or h < 8 or x < 0 or y < 0 or x + w > w_img or y + h > h_img:
        raise ValueError(f"region (x={x}, y={y}, w={w}, h={h}) must lie inside the {w_img}×{h_img} frame "
                         "and be at least 8×8 px")
    if not 0 < top_fraction <= 1:
        raise ValueError(f"top_fraction must be in (0, 1] (got {top_fraction})")
    tx, ty = min(tiles[0], w // 4), min(tiles[1], h // 4)
    if tx < 1 or ty < 1:
        raise ValueError(f"tiles must be at least (1, 1) (got {tiles})")
    w, h = (w // tx) * tx, (h // ty) * ty  # whole tiles only
    n_tiles = tx * ty
    size = (tx, ty)
    buf = _buffers(h, w)  # reused per thread: fresh 1 MB arrays per call cost page faults, not arithmetic
    sub = image[y:y + h, x:x + w]
    if sub.ndim == 3 and sub.shape[2] == 3 and sub.dtype == np.uint8:
        grey = cv2.cvtColor(sub, cv2.COLOR_RGB2GRAY, dst=buf["grey"])
    else:
        grey = buf["grey"]
        grey[...] = luma_u8(sub)
    luma = buf["f1"]
    luma[...] = grey
    e_i = cv2.resize(luma, size, interpolation=cv2.INTER_AREA).reshape(-1)
    mean = float(e_i.mean())
    if mean <= 1e-3:
        return FocusMeasure(0.0, 0, 0, n_tiles, mean)
    e_i2 = cv2.resize(cv2.multiply(luma, luma, dst=buf["f2"]), size, interpolation=cv2.INTER_AREA).reshape(-1)
    # integer SIMD paths: 3×3 Gaussian (σ 0.8), Laplacian and Sobel gradients in int16
    g = cv2.GaussianBlur(grey, (3, 3), BLUR_SIGMA_PX, dst=buf["blur"])
    lap = cv2.Laplacian(g, cv2.CV_16S, dst=buf["lap"], ksize=1)
    gx, gy = cv2.spatialGradient(g, dx=buf["gx"], dy=buf["gy"])  # Sobel: 8 × dI/dx
    # per pixel: lap² + |∇I|²; per tile: E[that] − E[lap]² = Var(lap) + E|∇I|²
    energy = cv2.multiply(lap, lap, dst=buf["f1"], dtype=cv2.CV_32F)
    tmp = cv2.multiply(gx, gx, dst=buf["f2"], scale=1.0 / 64.0, dtype=cv2.CV_32F)
    energy = cv2.add(energy, tmp, dst=energy)
    tmp = cv2.multiply(gy, gy, dst=buf["f2"], scale=1.0 / 64.0, dtype=cv2.CV_32F)
    energy = cv2.add(energy, tmp, dst=energy)
    e_energy = cv2.resize(energy, size, interpolation=cv2.INTER_AREA).reshape(-1)
    lap_f = buf["f2"]
    lap_f[...] = lap
    e_lap = cv2.resize(lap_f, size, interpolation=cv2.INTER_AREA).reshape(-1)
    tile_sd = np.sqrt(np.maximum(e_i2 - e_i ** 2, 0.0))
    passing = tile_sd >= contrast_gate * mean
    n_pass = int(passing.sum())
    if n_pass == 0:
        return FocusMeasure(0.0, 0, 0, n_tiles, mean)
    tile_score = np.maximum(e_energy - e_lap ** 2, 0.0)[passing]
    k = max(1, int(round(top_fraction * n_pass)))
    top = np.partition(tile_score, n_pass - k)[n_pass - k:]
    return FocusMeasure(float(top.mean()) / (mean * mean), k, n_pass, n_tiles, mean)


def focus_score(image: np.ndarray, region: Region | str | None = "centre", **kw) -> float:
    """Just the score of `focus_measure`."""
    return focus_measure(image, region, **kw).score


def gaussian_peak(points: list[tuple[float, float]], step: float, half_width: int = 2) -> float:
    """Refine the peak: a parabola through log scores of the best point and `half_width` neighbours on each
    side (a Gaussian). A broad, flat-topped curve (a low-NA objective) wants a wider fit than a sharp one."""
    pts = sorted(points)
    zs = np.array([p[0] for p in pts])
    ss = np.array([p[1] for p in pts])
    i = int(np.argmax(ss))
    lo, hi = max(0, i - half_width), min(len(pts), i + half_width + 1)
    z, s = zs[lo:hi], ss[lo:hi]
    good = s > 0
    if good.sum() < 3 or i in (0, len(pts) - 1):
        return float(zs[i])
    z, ls = z[good], np.log(s[good])
    a, b, _ = np.polyfit(z - zs[i], ls, 2)
    if a >= 0:  # not a peak shape: keep the best sample
        return float(zs[i])
    offset = -b / (2 * a)
    return float(zs[i] + np.clip(offset, -step, step))
