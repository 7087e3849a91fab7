"""Issue 18: the mosaic's colour and shading on half-tissue, half-glass scans, and the declared fill."""

from __future__ import annotations

import cv2
import numpy as np

from retroscope.bench.mosaic_quality import colour_metrics, coverage_mask, shading_residual, strip_metrics
from retroscope.imaging.blend import render_mosaic
from retroscope.imaging.flatfield import estimate_flat, glass_fill, shading_from_tiles

H, W = 180, 320
LAMP = np.array([1.0, 0.95, 0.85], np.float32)


def vignetting(corner: float = 0.25) -> np.ndarray:
    x = (np.arange(W) - (W - 1) / 2) / ((W - 1) / 2)
    y = (np.arange(H) - (H - 1) / 2) / ((H - 1) / 2)
    return (1 - corner * (x[None, :] ** 2 + y[:, None] ** 2) / 2).astype(np.float32)


def he_slide(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Transmittance (0..1, RGB): pink stroma with purple nuclei on the left half-and-a-bit, glass elsewhere
    (a wavy boundary), like the sparse variant of the stitch bench."""
    rng = np.random.default_rng(seed)
    img = np.ones((h, w, 3), np.float32)
    yy, xx = np.mgrid[0:h, 0:w]
    tissue = xx < 0.55 * w + 0.1 * w * np.sin(yy / h * 6.0)
    stroma = np.array([0.91, 0.45, 0.88], np.float32)  # eosin absorbs green
    tex = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    tex = 0.8 + 0.4 * (tex - tex.min()) / np.ptp(tex)
    img[tissue] = np.clip(stroma[None] * tex[tissue][:, None], 0, 1)
    nuclei = (rng.random((h, w)) < 0.004) & tissue
    nuclei = cv2.dilate(nuclei.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & tissue
    img[nuclei] = np.array([0.35, 0.25, 0.6], np.float32)
    return img


def scan(rows=4, cols=4, overlap=0.2, seed=2, slide_of=he_slide):
    step = np.array([W * (1 - overlap), H * (1 - overlap)])
    slide = slide_of(int(H + step[1] * (rows - 1)) + 2, int(W + step[0] * (cols - 1)) + 2, seed)
    vig = vignetting()
    rng = np.random.default_rng(seed)
    tiles, twins, pos = [], [], []
    for r in range(rows):
        for c in range(cols):
            x, y = int(c * step[0]), int(r * step[1])
            t = slide[y:y + H, x:x + W]
            raw = t * vig[..., None] * LAMP * 217.0 + rng.normal(0, 1.5, t.shape)
            tiles.append(np.clip(np.rint(raw), 0, 255).astype(np.uint8))
            twins.append(np.clip(np.rint(t * 250.0), 0, 255).astype(np.uint8))
            pos.append((x, y))
    return tiles, twins, np.array(pos, float)


def test_flat_field_of_a_half_glass_scan_follows_the_glass_not_the_stroma():
    tiles, twins, pos = scan()
    flat = estimate_flat(tiles, positions=pos)
    vig = vignetting()
    for c in range(3):  # every channel's shape is the vignetting (the stroma absorbs green: it must not show)
        rel = flat[..., c] / flat[..., c].max()
        assert np.abs(rel - vig / vig.max()).max() < 0.03, c
    gain, _ = shading_from_tiles(tiles, positions=pos)
    assert shading_residual(tiles, twins, gain) < 0.2 * shading_residual(tiles, twins, None)


def test_mosaic_glass_keeps_the_cameras_colour_and_the_fill_is_the_glass():
    tiles, twins, pos = scan()
    gain, fill = shading_from_tiles(tiles, positions=pos)
    m, p = render_mosaic(tiles, pos, (H, W), gain=gain, background=fill)
    t, _ = render_mosaic(twins, pos, (H, W))
    covered = coverage_mask(p, (H, W), (m.shape[1], m.shape[0]))
    # beyond the scanned area: the colour of the mosaic's own glass (no frame along a ragged edge)
    glass = m[covered & (t.min(axis=2) >= 245)]
    assert np.abs(np.array(fill) - np.median(glass, axis=0)).max() <= 3, (fill, np.median(glass, axis=0))
    c = colour_metrics(m, t, covered)
    # the lamp is warm and this camera is not white-balanced: glass stays the lamp's cream (b* > 0), as in a
    # snapshot; it is not turned green (a* < 0) by a flat field that followed the stroma
    assert c["glass_b"] > 5 and abs(c["glass_a"]) < 2, c
    s = strip_metrics(m, t, covered, p, (H, W))
    assert s["edge_delta"] <= max(s["interior_spread"], 0.01), s


def test_white_balanced_tiles_give_neutral_glass_and_true_tissue():
    tiles, twins, pos = scan()
    balanced = [np.clip(np.rint(t.astype(np.float32) / LAMP), 0, 255).astype(np.uint8) for t in tiles]
    gain, fill = shading_from_tiles(balanced, positions=pos)
    m, p = render_mosaic(balanced, pos, (H, W), gain=gain, background=fill)
    t, _ = render_mosaic(twins, pos, (H, W))
    c = colour_metrics(m, t, coverage_mask(p, (H, W), (m.shape[1], m.shape[0])))
    assert c["glass_ab_max"] <= 2 and c["glass_de_median"] <= 2, c
    assert c["tissue_de_median"] <= 3 and c["tissue_de_p95"] <= 6, c


def stained_section(h: int, w: int, seed: int = 0) -> np.ndarray:
    """Transmittance of a section nine tenths tissue whose stain density varies over hundreds of px (Beer–Lambert:
    each channel's optical density scales with it, green's the most: eosin absorbs green), glass on the right."""
    rng = np.random.default_rng(seed)
    density = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 40.0)
    density = 0.4 + 1.2 * (density - density.min()) / np.ptp(density)
    od = -np.log(np.array([0.91, 0.45, 0.88], np.float32))
    img = np.exp(-density[..., None] * od[None, None])
    xx = np.arange(w)[None, :].repeat(h, axis=0)
    img[xx >= 0.9 * w] = 1.0
    return img.astype(np.float32)


def test_a_scan_mostly_tissue_keeps_its_glass_neutral():
    """A large slide's scan is mostly tissue: the flat field has one shape for the three channels (the
    vignetting is the same in each), so the stroma's green absorption cannot make green's correction deeper
    and the glass between the tissue mint (the 50 × 50 large scan: glass 213/220/213 from tiles at 208)."""
    tiles, twins, pos = scan(rows=6, cols=6, seed=4, slide_of=stained_section)
    balanced = [np.clip(np.rint(t.astype(np.float32) / LAMP), 0, 255).astype(np.uint8) for t in tiles]
    gain, fill = shading_from_tiles(balanced, positions=pos)
    means = gain.reshape(-1, 3).mean(axis=0)
    assert np.ptp(means) / means.mean() < 0.003, means
    m, p = render_mosaic(balanced, pos, (H, W), gain=gain, background=fill)
    t, _ = render_mosaic(twins, pos, (H, W))
    c = colour_metrics(m, t, coverage_mask(p, (H, W), (m.shape[1], m.shape[0])))
    assert c["glass_ab_max"] <= 1.0, c
    assert max(fill) - min(fill) <= 2, fill


def test_the_fill_of_a_scan_without_glass_is_its_brightest_tissue_not_a_dark_grey():
    """A 5 × 5 scan all in tissue (the newcomer's first scan): its flat field is the tissue's median, whose level
    (a dark grey) was the first fill; a grey frame showed round the mosaic in the viewer."""
    tiles, _, _ = scan(rows=2, cols=2)
    tissue_only = [tiles[k][:, :W // 3] for k in (0, 2)]  # the first column's left third: all stroma
    stack = np.concatenate([t.reshape(-1, 3) for t in tissue_only]).astype(np.float32)
    assert (stack[:, 1] < 0.8 * stack[:, 0]).mean() > 0.95  # (no glass in it: eosin absorbs green)
    fill = glass_fill(tissue_only, None, np.ones(tissue_only[0].shape, np.float32))
    luma = stack @ np.array([0.299, 0.587, 0.114], np.float32)
    assert np.dot(fill, [0.299, 0.587, 0.114]) > np.percentile(luma, 90)  # among the brightest tissue
    assert fill[1] < 0.8 * fill[0]  # still eosin's pink: not white, not grey
