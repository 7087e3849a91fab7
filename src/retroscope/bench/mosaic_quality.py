"""What a pathologist sees in a mosaic, measured against the simulator's shading-free truth twin.

The twin is the same mosaic blended from the simulator's truth renders of the tiles (transmittance only: no
vignetting, lamp colour or noise; glass at 250 DN in every channel). A camera's exposure sets where glass
lands (near 217 DN at the reference settings), so the twin is brought to the mosaic's exposure by **one**
scalar for all three channels (the median luma ratio on the twin's glass, or on everything covered when
there is no glass): a brightness difference is not a colour error, a colour cast still is.

- `colour_metrics`: CIEDE2000 ΔE per pixel (`skimage.color.deltaE_ciede2000`) on tissue and on glass, and the
  glass chromaticity (CIELAB a*, b*; 0 is neutral).
- `strip_metrics`: the mosaic's luma ÷ the twin's (the specimen divided out: what is left is shading), its
  mean over the outermost `EDGE_PX` of the scanned area against the next `EDGE_PX` inward on each side
  (`edge_delta`, the largest side), and the spread of the per-tile means of that ratio in the interior
  (`interior_spread`); both relative to the interior's mean ratio.
- `shading_residual`: the twin ÷ the flat-field corrected tile, averaged over the tiles per pixel of the
  field: the shading a correction left; its spread (SD ÷ mean) over the field.
"""

from __future__ import annotations

import numpy as np

EDGE_PX = 32
GLASS_TWIN_DN = 240.0  # a twin pixel this bright in every channel is glass (tissue absorbs at least one)
TISSUE_TWIN_DN = 225.0  # a twin pixel darker than this in some channel is tissue


def _luma(img: np.ndarray) -> np.ndarray:
    x = img.astype(np.float32)
    return 0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]


def coverage_mask(positions: np.ndarray, tile_shape: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """Mosaic pixels (height, width) under at least one tile (positions in the mosaic's frame)."""
    w, h = size
    th, tw = tile_shape[:2]
    m = np.zeros((h, w), bool)
    for x, y in np.asarray(positions, float):
        x0, y0 = int(np.ceil(x)), int(np.ceil(y))
        m[max(0, y0):max(0, y0 + th - 1), max(0, x0):max(0, x0 + tw - 1)] = True
    return m


def exposure_matched_twin(mosaic: np.ndarray, twin: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """The twin scaled by one scalar to the mosaic's exposure (float32 RGB)."""
    lt, lm = _luma(twin), _luma(mosaic)
    glass = covered & (twin.min(axis=2) >= GLASS_TWIN_DN)
    use = glass if glass.sum() >= 0.01 * covered.sum() else covered & (lt > 20)
    scale = float(np.median(lm[use] / np.maximum(lt[use], 1.0))) if use.any() else 1.0
    return twin.astype(np.float32) * scale


def colour_metrics(mosaic: np.ndarray, twin: np.ndarray, covered: np.ndarray, stride: int = 2) -> dict:
    """ΔE2000 medians/p95 on tissue and glass, and the glass's largest |a*|, |b*| (median over its pixels)."""
    from skimage.color import deltaE_ciede2000, rgb2lab

    ref = exposure_matched_twin(mosaic, twin, covered)
    sl = (slice(None, None, stride), slice(None, None, stride))  # every other pixel: half the memory, same figures
    m, r, cov, tw = mosaic[sl], ref[sl], covered[sl], twin[sl]
    lab_m = rgb2lab(m.astype(np.float32) / 255.0)
    lab_r = rgb2lab(np.clip(r / 255.0, 0, 1))
    de = deltaE_ciede2000(lab_r, lab_m)
    glass = cov & (tw.min(axis=2) >= GLASS_TWIN_DN)
    tissue = cov & (tw.min(axis=2) < TISSUE_TWIN_DN)
    out: dict = {"tissue_fraction": round(float(tissue.sum() / max(cov.sum(), 1)), 3)}
    if tissue.any():
        out["tissue_de_median"] = round(float(np.median(de[tissue])), 2)
        out["tissue_de_p95"] = round(float(np.percentile(de[tissue], 95)), 2)
    else:
        out["tissue_de_median"] = out["tissue_de_p95"] = None
    if glass.sum() >= 100:
        out["glass_de_median"] = round(float(np.median(de[glass])), 2)
        a, b = float(np.median(lab_m[..., 1][glass])), float(np.median(lab_m[..., 2][glass]))
        out["glass_a"], out["glass_b"] = round(a, 2), round(b, 2)
        out["glass_ab_max"] = round(max(abs(a), abs(b)), 2)
    else:  # a scan all tissue: no glass to judge
        out["glass_de_median"] = out["glass_ab_max"] = None
    return out


def strip_metrics(mosaic: np.ndarray, twin: np.ndarray, covered: np.ndarray, positions: np.ndarray,
                  tile_shape: tuple[int, int], sides: tuple[str, ...] = ("top", "bottom", "left", "right")) -> dict:
    """`edge_delta` (largest side) and `interior_spread`, relative to the interior's mean shading ratio."""
    ref = exposure_matched_twin(mosaic, twin, covered)
    lr = _luma(ref)
    ok = covered & (lr > 20)
    ratio = np.where(ok, _luma(mosaic) / np.maximum(lr, 1.0), np.nan)
    h, w = ratio.shape
    th, tw = tile_shape[:2]
    per_tile = []
    for x, y in np.asarray(positions, float):
        x0, y0 = int(round(x)), int(round(y))
        if x0 < EDGE_PX * 2 or y0 < EDGE_PX * 2 or x0 + tw > w - 2 * EDGE_PX or y0 + th > h - 2 * EDGE_PX:
            continue  # interior tiles only
        block = ratio[y0 + th // 4:y0 + 3 * th // 4, x0 + tw // 4:x0 + 3 * tw // 4]
        if np.isfinite(block).sum() > 100:
            per_tile.append(float(np.nanmean(block)))
    if len(per_tile) < 2:  # a scan too small for an interior: every tile's centre
        per_tile = [float(np.nanmean(ratio[int(round(y)) + th // 4:int(round(y)) + 3 * th // 4,
                                           int(round(x)) + tw // 4:int(round(x)) + 3 * tw // 4]))
                    for x, y in np.asarray(positions, float)]
    mean = float(np.nanmean(per_tile))
    spread = float(np.nanstd(per_tile)) / mean

    # per side: the scanned area's outermost band and the next, row by row (or column by column) from the
    # first covered pixel of each line, so a ragged edge (tiles placed a few px apart) is followed
    def bands(r: np.ndarray) -> tuple[float, float]:
        outer, inner = [], []
        for line in r:
            idx = np.flatnonzero(np.isfinite(line))
            if len(idx) < 4 * EDGE_PX:
                continue
            s = idx[0]
            outer.append(np.nanmean(line[s:s + EDGE_PX]))
            inner.append(np.nanmean(line[s + EDGE_PX:s + 2 * EDGE_PX]))
        return (float(np.nanmean(outer)), float(np.nanmean(inner))) if outer else (np.nan, np.nan)

    views = {"left": ratio, "right": ratio[:, ::-1], "top": ratio.T, "bottom": ratio[::-1].T}
    deltas = {}
    for side in sides:
        o, i = bands(views[side])
        deltas[side] = round(abs(o - i) / mean, 4) if np.isfinite(o) and np.isfinite(i) else None
    known = [d for d in deltas.values() if d is not None]
    return {"edge_delta": max(known) if known else None, "interior_spread": round(spread, 4),
            "edge_delta_per_side": deltas}


def shading_residual(tiles, twins, gain: np.ndarray | None, reduce: int = 8) -> float:
    """Spread (SD ÷ mean) over the field of the mean of twin ÷ corrected tile (luma), tiles reduced `reduce`×."""
    import cv2

    acc, n = None, 0
    for t, tw in zip(tiles, twins):
        x = t.astype(np.float32) * (gain if gain is not None else 1.0)
        lt, lx = _luma(tw.astype(np.float32)), _luma(x)
        h, w = lt.shape
        small = (max(8, w // reduce), max(8, h // reduce))
        lt = cv2.resize(lt, small, interpolation=cv2.INTER_AREA)
        lx = cv2.resize(lx, small, interpolation=cv2.INTER_AREA)
        r = lt / np.maximum(lx, 1.0)
        r /= float(np.median(r))  # each tile's exposure level out: the shading's shape is what is compared
        acc = r if acc is None else acc + r
        n += 1
    if acc is None:
        return float("nan")
    field = acc / n
    return float(field.std() / field.mean())
