"""Extended depth of field: align the planes of a focus stack and fuse them into one sharp image.

Fusion is Laplacian-pyramid fusion (Burt & Adelson; as in RetroScope's predecessor and most EDF tools):
every plane is split into band-pass levels; at each level and pixel the plane whose detail is strongest
in a small neighbourhood (local energy of the luma band, not the single largest coefficient, which would
pick noise) gives the coefficient for all three colours; the coarsest level is averaged. The choice map
is smoothed per level so the seams between planes do not show. Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from retroscope.imaging.registration import phase_correlation

LUMA = np.array([0.299, 0.587, 0.114], np.float32)
MIN_DRIFT_PX = 0.3  # total drift over the stack below which the planes are not resampled
POWER = 4.0  # sharpness_power: how strongly the sharpest plane wins (measured on the two-layer bench)
ENERGY_SIGMA = 2.0  # px at each level: the neighbourhood over which detail energy is compared


@dataclass(frozen=True)
class Fused:
    image: np.ndarray  # RGB uint8
    choice: np.ndarray  # (h, w) index of the plane chosen at full resolution (a coarse depth map)


def _check_planes(planes: Sequence[np.ndarray]) -> None:
    if len(planes) < 1:
        raise ValueError("planes: a stack needs at least one plane")
    shape = planes[0].shape
    if len(shape) != 3 or shape[2] != 3 or planes[0].dtype != np.uint8:
        raise ValueError(f"planes: RGB uint8 images expected (got shape {shape}, dtype {planes[0].dtype})")
    for i, p in enumerate(planes):
        if p.shape != shape or p.dtype != np.uint8:
            raise ValueError(f"planes[{i}]: shape {p.shape} {p.dtype} differs from plane 0 ({shape} uint8)")


@dataclass(frozen=True)
class Alignment:
    planes: list[np.ndarray]
    shifts_px: list[tuple[float, float]]  # per plane: how its content was moved onto the reference
    unregistered: list[int]  # planes whose link to their neighbour gave no trustworthy shift (kept in place)


def align_planes(planes: Sequence[np.ndarray], reference: int | None = None,
                 max_step_px: float = 20.0, min_quality: float = 0.03) -> Alignment:
    """Translate every plane onto the reference plane (default: the middle one), subpixel.

    Neighbouring planes are registered to each other (they look most alike), so the most defocused planes
    are not compared with the sharpest. A link whose shift exceeds `max_step_px` or whose correlation peak
    is weaker than `min_quality` (neighbours focused on different layers share little) is not trusted and
    listed in `unregistered` (by the index of its upper plane)."""
    _check_planes(planes)
    n = len(planes)
    ref = n // 2 if reference is None else reference
    if not 0 <= ref < n:
        raise ValueError(f"reference: {ref} is not a plane index in [0, {n - 1}]")
    # Each neighbour pair gives one step of drift; a z stack drifts steadily (parasitic xy motion of the
    # focus drive), so the drift per plane is the median of the trusted steps. Subpixel noise of single
    # pairs (planes focused on different layers look different) then does not add up along the chain,
    # and a drift too small to matter is not resampled at all (resampling blurs).
    steps, unregistered = [], []
    # registered at half resolution (the subpixel peak keeps ~0.05 px there) — 4× less work per pair
    small = [cv2.pyrDown(cv2.cvtColor(p, cv2.COLOR_RGB2GRAY)) for p in planes]
    for i in range(1, n):
        s = phase_correlation(small[i - 1], small[i])
        step = 2.0 * np.array([s.dx_px, s.dy_px])
        if np.hypot(*step) > max_step_px or s.quality < min_quality:
            unregistered.append(i)
        else:
            steps.append(step)
    drift = np.median(np.array(steps), axis=0) if steps else np.zeros(2)
    if np.hypot(*drift) * (n - 1) < MIN_DRIFT_PX:
        drift = np.zeros(2)
    offsets = [drift * (i - ref) for i in range(n)]  # content position of plane i relative to the reference
    out, moved = [], []
    h, w = planes[0].shape[:2]
    for p, off in zip(planes, offsets):
        if np.hypot(*off) < 1e-3:
            out.append(p)
        else:
            m = np.float64([[1, 0, -off[0]], [0, 1, -off[1]]])
            out.append(cv2.warpAffine(p, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT))
        moved.append((float(-off[0]), float(-off[1])))
    return Alignment(out, moved, sorted(unregistered))


def _levels_for(h: int, w: int) -> int:
    return int(max(1, min(6, np.floor(np.log2(min(h, w))) - 4)))


def fuse_stack(planes: Sequence[np.ndarray], levels: int | None = None, sharpness_power: float = POWER,
               energy_sigma: float = ENERGY_SIGMA) -> Fused:
    """Laplacian-pyramid fusion of aligned RGB planes.

    Per level, each plane's band gets the weight (local energy)^p, normalised over the planes: where one
    plane is clearly sharpest it dominates; where all are alike (flat regions, pure noise) they are averaged,
    so the noise of the fused image falls instead of adding up the way a hard per-pixel maximum would."""
    _check_planes(planes)
    if len(planes) == 1:
        return Fused(planes[0].copy(), np.zeros(planes[0].shape[:2], np.int16))
    h, w = planes[0].shape[:2]
    n_levels = _levels_for(h, w) if levels is None else int(levels)
    if not 1 <= n_levels <= 10:
        raise ValueError(f"levels: {n_levels} is outside [1, 10]")
    if not 0 < sharpness_power <= 16:
        raise ValueError(f"sharpness_power: {sharpness_power} is outside (0, 16]")
    luma_m = LUMA[None, :].astype(np.float32)
    half_power = float(sharpness_power) / 2  # energy is a squared amplitude
    # weight_i = E_i^(p/2) / Σ_j E_j^(p/2): one pass over the planes with running sums per level, so only
    # one plane's pyramid is in memory at a time (fresh memory costs more here than the arithmetic)
    num: list[np.ndarray | None] = [None] * n_levels
    den: list[np.ndarray | None] = [None] * n_levels
    top_sum = None
    best_e = choice_full = None
    for i, plane in enumerate(planes):
        g = plane.astype(np.float32)
        for level in range(n_levels):
            smaller = cv2.pyrDown(g)
            band = cv2.subtract(g, cv2.pyrUp(smaller, dstsize=(g.shape[1], g.shape[0])))
            lum = cv2.transform(band, luma_m)
            e = cv2.GaussianBlur(cv2.multiply(lum, lum), (0, 0), energy_sigma)
            if level == 0:  # which plane is sharpest where: a coarse depth map
                if best_e is None:
                    best_e, choice_full = e.copy(), np.zeros(e.shape, np.int16)
                else:
                    better = e > best_e
                    choice_full[better] = i
                    np.copyto(best_e, e, where=better)
            w = cv2.multiply(e, e) if half_power == 2 else cv2.pow(e, half_power)
            w += np.float32(1e-20)  # flat everywhere: equal weights, no 0/0
            if num[level] is None:
                num[level] = np.zeros_like(band)
                den[level] = np.zeros_like(w)
            cv2.accumulateProduct(band, cv2.merge([w, w, w]), num[level])
            cv2.add(den[level], w, dst=den[level])
            g = smaller
        top_sum = g if top_sum is None else cv2.add(top_sum, g)
    fused_bands = [cv2.divide(nu, cv2.merge([d, d, d])) for nu, d in zip(num, den)]
    out = top_sum * np.float32(1.0 / len(planes))
    for band in reversed(fused_bands):
        out = cv2.pyrUp(out, dstsize=(band.shape[1], band.shape[0])) + band
    return Fused(np.clip(out + 0.5, 0, 255).astype(np.uint8), choice_full)
