"""Issue 18: a stitched mosaic's pyramidal OME-TIFF read back through OpenSlide, tiffslide and Bio-Formats
(the readers QuPath uses), pixels compared at two levels, microns per pixel checked."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from shared_paths import shared_file

from retroscope.imaging.blend import render_mosaic
from retroscope.storage.mosaic import write_mosaic

TOOL = shared_file("tools", "bioformats-info") or Path("/nonexistent/bioformats-info")
UM_PER_PX = 0.65
H, W = 300, 420


@pytest.fixture(scope="module")
def mosaic(tmp_path_factory):
    rng = np.random.default_rng(5)
    step = (int(W * 0.85), int(H * 0.85))
    big = cv2.GaussianBlur(rng.integers(0, 255, (H + 3 * step[1] + 8, W + 4 * step[0] + 8, 3), np.uint8),
                           (0, 0), 2.0)
    tiles, pos = [], []
    for r in range(4):
        for c in range(5):
            x, y = c * step[0] + rng.uniform(0, 3), r * step[1] + rng.uniform(0, 3)
            tiles.append(big[int(y):int(y) + H, int(x):int(x) + W].copy())
            pos.append((int(x), int(y)))
    pos = np.array(pos, float)
    path = tmp_path_factory.mktemp("readers") / "mosaic.ome.tif"
    _, (mw, mh) = write_mosaic(path, tiles, pos, (H, W), um_per_px=UM_PER_PX, tile=256, fill=(200, 200, 200))
    expected, _ = render_mosaic(tiles, pos, (H, W), background=(200, 200, 200))
    with tifffile.TiffFile(path) as tf:
        level1 = tf.series[0].levels[1].asarray()
    return path, expected, level1


def _crop(level: int):
    return (57, 41, 300, 200) if level == 0 else (31, 23, 250, 180)  # x, y, w, h in that level's pixels


def _same_pixels_at_two_levels(slide, expected, level1):
    """An OpenSlide-like reader's `read_region` (level-0 location) against the written levels."""
    for level, ref in ((0, expected), (1, level1)):
        x, y, w, h = _crop(level)
        d = slide.level_downsamples[level]
        got = np.asarray(slide.read_region((int(round(x * d)), int(round(y * d))), level, (w, h)))[..., :3]
        assert np.array_equal(got, ref[y:y + h, x:x + w]), level


def test_written_levels_are_the_blend_and_its_halving(mosaic):
    _, expected, level1 = mosaic
    with tifffile.TiffFile(mosaic[0]) as tf:
        assert np.array_equal(tf.series[0].levels[0].asarray(), expected)
    half = cv2.resize(expected, ((expected.shape[1] + 1) // 2, (expected.shape[0] + 1) // 2),
                      interpolation=cv2.INTER_AREA)
    assert np.abs(level1.astype(int) - half.astype(int)).max() <= 2  # halved strip by strip


def test_openslide_reads_levels_and_mpp(mosaic):
    openslide = pytest.importorskip("openslide")
    path, expected, level1 = mosaic
    with openslide.OpenSlide(str(path)) as s:
        assert float(s.properties["openslide.mpp-x"]) == pytest.approx(UM_PER_PX, rel=1e-6)
        assert float(s.properties["openslide.mpp-y"]) == pytest.approx(UM_PER_PX, rel=1e-6)
        assert s.level_count >= 2 and s.dimensions == (expected.shape[1], expected.shape[0])
        _same_pixels_at_two_levels(s, expected, level1)


def test_tiffslide_reads_levels_and_mpp(mosaic):
    tiffslide = pytest.importorskip("tiffslide")
    path, expected, level1 = mosaic
    with tiffslide.TiffSlide(str(path)) as s:
        assert float(s.properties["tiffslide.mpp-x"]) == pytest.approx(UM_PER_PX, rel=1e-6)
        assert float(s.properties["tiffslide.mpp-y"]) == pytest.approx(UM_PER_PX, rel=1e-6)
        _same_pixels_at_two_levels(s, expected, level1)


@pytest.mark.skipif(not TOOL.exists() or shutil.which("java") is None, reason="bioformats-info or java missing")
def test_bioformats_reads_levels_mpp_and_pixels(mosaic, tmp_path):
    path, expected, level1 = mosaic
    r = subprocess.run([str(TOOL), str(path), "-noflat"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:]
    assert "Series count = 1" in r.stdout and f'PhysicalSizeX="{UM_PER_PX}"' in r.stdout
    assert "Resolutions = 4" in r.stdout, r.stdout[:2000]  # 1850 → 925 → 463 → 232 with 256 px tiles
    # the pixels: Bio-Formats' own converter crops each level (flattened: level k is series k)
    jar = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bioformats-info" / "bioformats_package.jar"
    assert jar.exists(), "bioformats-info keeps the Bio-Formats jar there"
    for level, ref in ((0, expected), (1, level1)):
        x, y, w, h = _crop(level)
        out = tmp_path / f"crop{level}.tif"
        c = subprocess.run(["java", "-cp", str(jar), "loci.formats.tools.ImageConverter", "-series", str(level),
                            "-crop", f"{x},{y},{w},{h}", str(path), str(out)], capture_output=True, text=True,
                           timeout=600)
        assert c.returncode == 0, c.stdout[-1000:] + c.stderr[-1000:]
        got = tifffile.imread(out)
        got = got if got.shape[-1] == 3 else np.moveaxis(got, 0, -1)
        assert np.array_equal(got, ref[y:y + h, x:x + w]), level
