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

**Refined on the overlaps** (with positions): a polynomial fitted over the whole field is least sure at the
field's edges, and at the mosaic's outer edge nothing blends those pixels away (the 8×8 reference scan: the
outermost 32 px of the mosaic 0.07 % off the next 32 px, twice the tile-to-tile spread). Where two tiles
overlap, the same specimen lies under two places of the field, so their log ratio is the shading's difference
alone (plus the pair's exposure difference, left free). Up to `OVERLAP_PAIRS` pairs are aligned on their
overlap (phase correlation, 4× reduced then full size: the stage's guess is tens of px off), reduced 8× and a
smooth correction (degree 2..`REFINE_DEGREE`; a tilt is one exposure difference to a pair) is fitted to their
differences by least squares, each pair's exposure difference free, held to the estimate by `REFINE_PRIOR`
(the overlaps alone pin the edges, not the centre). Then the tilt, from the pairs' levels: a scan's tiles share
one exposure. Pairs with too little texture to align are left out.

What the overlaps cannot see is a shading that repeats with the scan step (they compare field points a step
apart), and on a scan all tissue the witnesses carry exactly that: the specimen's average under each field
point. So the estimate the refinement starts from is fitted at the degree the witnesses can afford, chosen
by cross-validation over the tiles (`_held_out_degree`): high over glass, low over tissue.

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
BRIGHT_PERCENTILE = 90.0  # the upper envelope of a pixel's luma over the tiles (robust to one bright outlier)
BRIGHT_BAND = 0.06  # log luma below the envelope still counted as a witness (noise, lamp flicker: < 1 %)
OVERLAP_PAIRS = 64  # overlapping pairs the refinement looks at (spread over the scan)
REFINE_DEGREE = 6  # the refined estimate's polynomial degree (a degree-4 log fit misses the edges by ~0.1 %)
REFINE_PRIOR = 0.1  # weight of the estimate against the overlaps, per pixel (tried 0.003-0.1 on a 6×6 scan)
ALIGN_REDUCE = 4
MIN_ALIGN_RESPONSE = 0.05  # phase correlation peak below which an overlap is not aligned (glass, lumen)
MIN_REFINE_PAIRS = 4
HELD_OUT_BLOCKS = 4  # the field in 4 × 4 blocks for the held-out error's standard error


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
    from retroscope.priority import single_threaded_blas

    # small least-squares problems: BLAS threads only contend on a busy machine (9 → 3 CPU s, the same flat)
    with single_threaded_blas():
        return _estimate_flat(tiles, n, degree=degree, max_tiles=max_tiles, positions=positions)


def _estimate_flat(tiles, n: int | None, *, degree: int, max_tiles: int, positions: np.ndarray | None
                   ) -> np.ndarray:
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

    median = _median_log(log_stack)
    if positions is None:
        return np.exp(fitted(median, shape[0], shape[1]))
    sh, sw = stack.shape[1:3]
    # one shape for the three channels (vignetting and the lamp's unevenness dim them alike), from the channel
    # the specimen modulates least: a per-channel median of a scan mostly tissue left green 2.3 % deeper than
    # red and blue on the 50 × 50 large scan, and its glass mint (213/220/213 from tiles at 208/208/208)
    witness = {"glass": _bright_witness_log, "median": _median_log}
    candidates = {k: _one_shape(f(log_stack), log_stack) for k, f in witness.items()}
    small_logs = {k: fitted(v, sh, sw) for k, v in candidates.items()}
    small_logs["none"] = np.zeros((sh, sw, 3), np.float32)
    pos = np.asarray(positions, float)[idx] * (sw / shape[1])
    score = {k: _overlap_disagreement(log_stack, pos, v) for k, v in small_logs.items()}
    best = min(score, key=lambda k: score[k]) if np.isfinite(min(score.values())) else "median"
    if best == "none":
        return np.full(shape, float(np.nanpercentile(stack, 98)), np.float32)
    get = tiles if callable(tiles) else (lambda i: tiles[i])  # type: ignore[index]
    overlaps = _pair_overlaps(get, np.asarray(positions, float), shape)
    if len(overlaps) < MIN_REFINE_PAIRS:
        return np.exp(fitted(candidates[best], shape[0], shape[1]))
    prior = _held_out_degree(log_stack, witness[best], range(2, REFINE_DEGREE + 1))
    log_flat = fit_smooth(*_calm(candidates[best]), prior)(shape[0], shape[1])[..., None] + \
        _levels(candidates[best])
    log_flat = _refine_on_overlaps(log_flat, overlaps, max(degree, REFINE_DEGREE))
    return np.exp(_tilt_on_overlaps(log_flat, overlaps)).astype(np.float32)


def _median_log(log_stack: np.ndarray) -> np.ndarray:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmedian(log_stack, axis=0)


def _calm(shaped: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The one shape of a `_one_shape` estimate (its first channel, mean out) and where it is known."""
    s = shaped[..., 0] - np.nanmean(shaped[..., 0])
    valid = np.isfinite(s)
    return np.where(valid, s, 0.0), valid


def _levels(shaped: np.ndarray) -> np.ndarray:
    return np.nanmean(shaped.reshape(-1, 3), axis=0)


def _held_out_degree(log_stack: np.ndarray, witness: Callable[[np.ndarray], np.ndarray], degrees) -> int:
    """The polynomial degree the estimate can afford, by two-fold cross-validation over the tiles: the witness
    of every other tile, fitted, against the raw witness of the rest. Over glass the witness is the shading
    and noise, and a high degree follows real shading (an off-centre lamp); over a scan all tissue it is the
    shading times the specimen's average under each field point, which repeats with the scan step, the one
    error the overlaps cannot see (the overlaps compare field points a step apart): a high degree fits it,
    and the mosaic's outer columns came out 0.04 % off the next ones (the 8×8 reference scan). The lowest
    degree within one standard error of the best is taken (the error's spread over blocks of the field)."""
    halves = [_calm(_one_shape(witness(log_stack[k::2]), log_stack[k::2])) for k in (0, 1)]
    h, w = halves[0][0].shape
    both = halves[0][1] & halves[1][1]
    if both.sum() < 64:
        return min(degrees)
    by, bx = np.mgrid[0:h, 0:w]
    block = ((by * HELD_OUT_BLOCKS // h) * HELD_OUT_BLOCKS + bx * HELD_OUT_BLOCKS // w)[both]
    per_block = {}
    for d in degrees:
        sq = np.zeros(int(both.sum()))
        for (a, va), (b, _) in (halves, halves[::-1]):
            try:
                r = fit_smooth(a, va, d)(h, w)[both] - b[both]
            except FlatFieldError:
                return min(degrees)
            sq += (r - r.mean()) ** 2
        per_block[d] = np.bincount(block, sq, HELD_OUT_BLOCKS ** 2) / np.maximum(
            np.bincount(block, minlength=HELD_OUT_BLOCKS ** 2), 1)
    best = min(per_block, key=lambda d: per_block[d].mean())
    for d in sorted(per_block):
        diff = per_block[d] - per_block[best]
        if diff.mean() <= diff.std() / np.sqrt(len(diff)):
            return d
    return best


def _overlap_slices(dx: int, dy: int, w: int, h: int):
    """The overlap of two tiles whose origins are (dx, dy) apart, in whole reduced pixels: (slices in the
    first tile, slices in the second), or None when it is too thin."""
    x0, x1 = max(0, dx), min(w, w + dx)
    y0, y1 = max(0, dy), min(h, h + dy)
    x0 += (x1 - x0) % REDUCE
    y0 += (y1 - y0) % REDUCE
    if x1 - x0 < 4 * REDUCE or y1 - y0 < 4 * REDUCE:
        return None
    return (slice(y0, y1), slice(x0, x1)), (slice(y0 - dy, y1 - dy), slice(x0 - dx, x1 - dx))


def _shift_on(a: np.ndarray, b: np.ndarray, reduce: int) -> tuple[float, float, float]:
    """Phase correlation of two RGB crops' high-passed luma, `reduce`× smaller: (dx, dy) in full px, peak."""
    ga, gb = (cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float32) for x in (a, b))
    if reduce > 1:
        size = (ga.shape[1] // reduce, ga.shape[0] // reduce)
        ga, gb = (cv2.resize(g, size, interpolation=cv2.INTER_AREA) for g in (ga, gb))
    if min(ga.shape) < 8:
        return 0.0, 0.0, 0.0
    ga, gb = (g - cv2.GaussianBlur(g, (0, 0), 3.0) for g in (ga, gb))  # the shading itself out
    (sx, sy), peak = cv2.phaseCorrelate(ga, gb, cv2.createHanningWindow((ga.shape[1], ga.shape[0]), cv2.CV_32F))
    return sx * reduce, sy * reduce, float(peak)


def _pair_overlaps(get: Callable[[int], np.ndarray], positions: np.ndarray, shape: tuple[int, ...]) -> list:
    """Up to OVERLAP_PAIRS side-by-side pairs aligned on their overlap: (crop of the first tile, of the second,
    slices in the first, slices in the second), full size."""
    from retroscope.imaging.stitch import candidate_pairs

    h, w = shape[:2]
    pairs = candidate_pairs(positions, (h, w))
    if len(pairs) > OVERLAP_PAIRS:
        pairs = [pairs[k] for k in np.linspace(0, len(pairs) - 1, OVERLAP_PAIRS).round().astype(int)]
    cache: dict[int, np.ndarray] = {}

    def load(i: int) -> np.ndarray:
        if i not in cache:
            if len(cache) >= 8:  # pairs come in scan order: a tile is wanted again soon or never
                cache.pop(next(iter(cache)))
            cache[i] = get(i)
        return cache[i]

    out = []
    for a, b in pairs:
        ta, tb = load(a), load(b)
        dx, dy = (int(round(v)) for v in positions[b] - positions[a])
        for reduce in (ALIGN_REDUCE, 1):
            sl = _overlap_slices(dx, dy, w, h)
            if sl is None:
                break
            sx, sy, peak = _shift_on(ta[sl[0]], tb[sl[1]], reduce)
            if peak < MIN_ALIGN_RESPONSE or (reduce == 1 and max(abs(sx), abs(sy)) > 2 * ALIGN_REDUCE):
                sl = None
                break
            dx, dy = int(round(dx - sx)), int(round(dy - sy))
        sl = _overlap_slices(dx, dy, w, h) if sl is not None else None
        if sl is not None:
            out.append((ta[sl[0]], tb[sl[1]], sl[0], sl[1]))
    return out


def _poly_terms(xn: np.ndarray, yn: np.ndarray, degree: int, lowest: int) -> np.ndarray:
    return np.stack([xn ** (d - k) * yn ** k for d in range(lowest, degree + 1) for k in range(d + 1)], axis=-1)


def _reduced(x: np.ndarray) -> np.ndarray:
    """An overlap (or the flat over it) REDUCE× smaller, area-averaged: the scale the overlap fits work at."""
    return cv2.resize(x, (x.shape[1] // REDUCE, x.shape[0] // REDUCE), interpolation=cv2.INTER_AREA)


def _refine_on_overlaps(log_flat: np.ndarray, overlaps: list, degree: int) -> np.ndarray:
    """`log_flat` (h, w, 3) plus the smooth correction (degree 2..degree) that the overlaps' log differences
    ask for, each pair's exposure difference free, held to the estimate by REFINE_PRIOR: fitted per channel,
    applied to all three from the channel whose overlaps agree best (the shading has one shape)."""
    h, w = log_flat.shape[:2]

    def centres(sl: tuple[slice, slice]) -> tuple[np.ndarray, np.ndarray]:
        xs = (np.arange(sl[1].start, sl[1].stop, REDUCE) + REDUCE / 2) / w * 2 - 1
        ys = (np.arange(sl[0].start, sl[0].stop, REDUCE) + REDUCE / 2) / h * 2 - 1
        return np.meshgrid(xs, ys)

    rows: list[list[np.ndarray]] = [[], [], []]
    rhs: list[list[np.ndarray]] = [[], [], []]
    for ta, tb, sa, sb in overlaps:
        ra, rb = _reduced(ta.astype(np.float32)), _reduced(tb.astype(np.float32))
        fa, fb = _reduced(log_flat[sa]), _reduced(log_flat[sb])
        phi = _poly_terms(*centres(sa), degree, 2) - _poly_terms(*centres(sb), degree, 2)
        phi = phi.reshape(-1, phi.shape[-1])
        for c in range(3):
            ok = ((ra[..., c] < SATURATED_DN) & (rb[..., c] < SATURATED_DN) & (ra[..., c] >= 1.0)
                  & (rb[..., c] >= 1.0)).ravel()
            if ok.sum() < 16:
                continue
            d = (np.log(np.maximum(ra[..., c], 1.0)) - np.log(np.maximum(rb[..., c], 1.0))
                 - (fa[..., c] - fb[..., c])).ravel()[ok]
            p = phi[ok]
            rows[c].append(p - p.mean(axis=0))  # the pair's exposure difference out
            rhs[c].append(d - d.mean())
    hs, ws = h // REDUCE, w // REDUCE
    gx, gy = np.meshgrid((np.arange(ws) + 0.5) / ws * 2 - 1, (np.arange(hs) + 0.5) / hs * 2 - 1)
    field = _poly_terms(gx, gy, degree, 2).reshape(hs * ws, -1)
    field -= field.mean(axis=0)
    xf = (np.arange(w) + 0.5) / w * 2 - 1
    yf = (np.arange(h) + 0.5) / h * 2 - 1
    fits = []  # (the residual's spread, coefficients) per channel
    for c in range(3):
        if not rows[c]:
            continue
        a, y = np.concatenate(rows[c]), np.concatenate(rhs[c])
        prior = field.T @ field * (REFINE_PRIOR * len(y) / len(field))  # the correction's size over the field

        def solve(a: np.ndarray, y: np.ndarray) -> np.ndarray:
            return np.linalg.solve(a.T @ a + prior + 1e-9 * np.eye(a.shape[1]), a.T @ y)

        coef = solve(a, y)
        res = y - a @ coef
        mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        keep = np.abs(res) <= 4 * max(mad, 1e-6)  # dust, a misaligned stretch
        fits.append((mad, solve(a[keep], y[keep])))
    out = log_flat.copy()
    if not fits:
        return out
    coef = min(fits, key=lambda f: f[0])[1]  # one shape: the channel the specimen disturbs least says it
    i = 0
    for d in range(2, degree + 1):
        for k in range(d + 1):
            out += (coef[i] * np.outer(yf ** k, xf ** (d - k)))[..., None]
            i += 1
    return out


def _tilt_on_overlaps(log_flat: np.ndarray, overlaps: list) -> np.ndarray:
    """`log_flat` plus the tilt (degree 1; one for the three channels, from the channel whose pairs agree best)
    that the overlaps' levels ask for. The refinement leaves
    each pair's exposure difference free, and a tilt is exactly that to a pair, so it keeps the estimate's tilt
    (the 8×8 reference scan: 0.1 % per half field in x, the mosaic's outer 32 px off the next 32 px by it).
    A scan's tiles share one exposure, so a pair's median log difference on its overlap is the tilt times
    the pair's offset in the field; fitted over the pairs, those 4 MADs off (a flicker, dust) left out."""
    h, w = log_flat.shape[:2]

    def centre(sl: tuple[slice, slice]) -> tuple[float, float]:  # normalised field coordinates, like the fit's
        return (sl[1].start + sl[1].stop) / w - 1, (sl[0].start + sl[0].stop) / h - 1

    offsets: list[list[tuple[float, float]]] = [[], [], []]
    levels: list[list[float]] = [[], [], []]
    for ta, tb, sa, sb in overlaps:
        ra, rb = _reduced(ta.astype(np.float32)), _reduced(tb.astype(np.float32))
        fa, fb = _reduced(log_flat[sa].astype(np.float32)), _reduced(log_flat[sb].astype(np.float32))
        (xa, ya), (xb, yb) = centre(sa), centre(sb)
        for c in range(3):
            ok = ((ra[..., c] < SATURATED_DN) & (rb[..., c] < SATURATED_DN) & (ra[..., c] >= 1.0)
                  & (rb[..., c] >= 1.0))
            if ok.sum() < 16:
                continue
            d = np.log(ra[..., c][ok]) - np.log(rb[..., c][ok]) - (fa[..., c][ok] - fb[..., c][ok])
            offsets[c].append((xa - xb, ya - yb))
            levels[c].append(float(np.median(d)))
    xf = (np.arange(w) + 0.5) / w * 2 - 1
    yf = (np.arange(h) + 0.5) / h * 2 - 1
    fits = []
    for c in range(3):
        if len(levels[c]) < MIN_REFINE_PAIRS:
            continue
        a, y = np.asarray(offsets[c]), np.asarray(levels[c])
        coef = np.linalg.lstsq(a, y, rcond=None)[0]
        res = y - a @ coef
        mad = 1.4826 * float(np.median(np.abs(res - np.median(res))))
        keep = np.abs(res) <= 4 * max(mad, 1e-6)
        if keep.sum() < MIN_REFINE_PAIRS or np.linalg.matrix_rank(a[keep]) < 2:
            continue  # pairs in one direction only (a single row or column): the other tilt is not seen
        fits.append((mad, np.linalg.lstsq(a[keep], y[keep], rcond=None)[0]))
    out = log_flat.copy()
    if fits:  # one tilt for the three channels, from the one the specimen disturbs least
        coef = min(fits, key=lambda f: f[0])[1]
        out += (coef[0] * xf[None, :] + coef[1] * yf[:, None])[..., None]
    return out


def _one_shape(estimate: np.ndarray, log_stack: np.ndarray) -> np.ndarray:
    """The estimate's shape (log, (h', w', 3)) from the channel the specimen modulates least (the smallest
    spread over the tiles), at each channel's own level. Vignetting dims all three channels alike; a channel
    the stain takes much of (green under eosin) carries the specimen's sampling noise into that channel's flat
    alone (on the 8×8 reference scan: green shading left over the field 0.81 % SD, red and blue 0.16 %)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        spread = np.nanmean(np.nanstd(log_stack, axis=0).reshape(-1, 3), axis=0)
        calm = int(np.nanargmin(spread))
        shape = estimate[..., calm] - np.nanmean(estimate[..., calm])
        return shape[..., None] + np.nanmean(estimate.reshape(-1, 3), axis=0)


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


def nanpercentile_axis0(x: np.ndarray, percent: float) -> np.ndarray:
    """`np.nanpercentile(x, percent, axis=0)` (linear method), the same bits, by one sort: numpy's own runs a
    Python quantile per pixel when NaNs are present (14,400 of them for a scan's reduced tiles: 6 of the flat
    field's 9 CPU seconds)."""
    s = np.sort(x, axis=0)  # NaNs last
    n = np.isfinite(x).sum(axis=0)
    q = percent / 100.0
    virtual = (n - 1) * q  # numpy's virtual index for the linear method
    prev = np.floor(virtual)
    gamma = virtual - prev
    last = np.maximum(n - 1, 0)
    lo = np.clip(prev, 0, last).astype(np.intp)[None]
    hi = np.clip(prev + 1, 0, last).astype(np.intp)[None]
    a, b = np.take_along_axis(s, lo, 0)[0], np.take_along_axis(s, hi, 0)[0]
    d = b - a
    # numpy's lerp, with gamma as its per-pixel Python float (a weak scalar: the arithmetic in x's dtype)
    out = np.asarray(a + d * gamma.astype(x.dtype))
    np.subtract(b, d * (1 - gamma).astype(x.dtype), out=out, where=gamma >= 0.5)
    return np.where(n > 0, out, np.nan).astype(x.dtype)


def _bright_witness_log(log_stack: np.ndarray) -> np.ndarray:
    """Per pixel and channel, the median log intensity of the samples (axis 0) near the upper envelope of
    their luma: the shading, with as little of the specimen as the scan allows."""
    import warnings

    with warnings.catch_warnings():  # all-NaN pixels (saturated everywhere) stay NaN and are not fitted
        warnings.simplefilter("ignore", RuntimeWarning)
        luma = np.nanmean(log_stack, axis=3)  # (n, h', w')
        upper = nanpercentile_axis0(luma, BRIGHT_PERCENTILE)
        witness = luma >= upper[None] - BRIGHT_BAND
        return np.nanmedian(np.where(witness[..., None], log_stack, np.nan), axis=0)


def gain_from_tiles(tiles, n: int | None = None, **kw) -> np.ndarray:
    """Per-pixel gain (float32, (h, w, 3)) that flattens the shading estimated from the tiles."""
    return flat_field_gain(estimate_flat(tiles, n, **kw))


def shading_from_tiles(tiles, n: int | None = None, **kw) -> tuple[np.ndarray, tuple[int, int, int]]:
    """The flat-field gain estimated from the tiles and the mosaic's declared fill (`glass_fill`)."""
    gain = flat_field_gain(estimate_flat(tiles, n, **kw))
    return gain, glass_fill(tiles, n, gain)


GLASS_FILL_TILES = 16  # tiles sampled for the glass colour
GLASS_PERCENTILE = 99.0  # glass is the brightest thing on a slide (saturated pixels left out)


def glass_fill(tiles, n: int | None, gain: np.ndarray) -> tuple[int, int, int]:
    """The declared fill of a mosaic beyond its scanned area: the colour glass has in the corrected tiles (the
    median colour of their brightest pixels), so the unscanned slivers along a mosaic's ragged edges read as
    the slide's background, not as a frame (a tissue-filled scan's flat-field level, its first fill, was a
    grey 60 DN darker than its glass). A scan with no glass gives its brightest tissue: never white, never
    specimen-dark."""
    count = len(tiles) if n is None else n
    get = tiles if callable(tiles) else (lambda i: tiles[i])
    h, w = gain.shape[:2]
    size = (max(8, w // REDUCE), max(8, h // REDUCE))
    small_gain = cv2.resize(gain, size, interpolation=cv2.INTER_AREA)
    pix = []
    for i in np.linspace(0, count - 1, min(count, GLASS_FILL_TILES)).round().astype(int):
        t = cv2.resize(get(int(i)), size, interpolation=cv2.INTER_AREA).astype(np.float32)
        unsaturated = (t < SATURATED_DN).all(axis=2)
        pix.append((t * small_gain)[unsaturated])
    p = np.concatenate(pix)
    if not len(p):  # every pixel saturated: the lamp is too bright for any colour to be known
        return (255, 255, 255)
    luma = p @ np.array([0.299, 0.587, 0.114], np.float32)
    glass = p[luma >= np.percentile(luma, GLASS_PERCENTILE)]
    r, g, b = (int(v) for v in np.clip(np.rint(np.median(glass, axis=0)), 0, 255))
    return (r, g, b)


def gain_from_reference(flat: np.ndarray, dark: np.ndarray | None = None, sigma_px: float = 8.0) -> np.ndarray:
    """Per-pixel gain from a blank-field reference (the capture pipeline's flat), smoothed."""
    return flat_field_gain(smooth_flat(flat, sigma_px), dark)


def apply_gain(tile: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    """The tile with the gain applied (RGB uint8)."""
    return tile if gain is None else correct_frame(tile, gain=gain)
