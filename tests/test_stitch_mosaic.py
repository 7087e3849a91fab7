"""The streaming pyramidal OME-TIFF writer for mosaics."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from shared_paths import shared_file
import tifffile

from retroscope.storage.metadata import ImageMeta
from retroscope.storage.mosaic import write_pyramid_strips

TOOL = shared_file("tools", "bioformats-info") or Path("/nonexistent/bioformats-info")


def _image(h, w):
    y, x = np.mgrid[0:h, 0:w]
    return np.dstack([(x % 256), (y % 256), ((x + y) // 3 % 256)]).astype(np.uint8)


@pytest.mark.parametrize("compression", ["zlib", "none"])
def test_strips_give_the_image_and_its_levels(tmp_path, compression):
    img = _image(1000, 1300)
    calls = []

    def render(y0, n):
        calls.append((y0, n))
        return img[y0:y0 + n]

    p = write_pyramid_strips(tmp_path / "m.ome.tif", 1300, 1000, render, ImageMeta(name="m", um_per_px=0.8),
                             tile=256, compression=compression)
    assert max(n for _, n in calls) == 256  # never more than a strip at a time
    with tifffile.TiffFile(p) as tf:
        s = tf.series[0]
        assert [lv.shape for lv in s.levels] == [(1000, 1300, 3), (500, 650, 3), (250, 325, 3), (125, 163, 3)]
        assert np.array_equal(s.levels[0].asarray(), img)
        assert "<OME" in tf.pages[0].description


def test_jpeg_compression_and_bad_input(tmp_path):
    img = _image(300, 400)
    p = write_pyramid_strips(tmp_path / "j.ome.tif", 400, 300, lambda y0, n: img[y0:y0 + n],
                             ImageMeta(name="j", um_per_px=0.8), tile=128, compression="jpeg")
    with tifffile.TiffFile(p) as tf:
        assert tf.pages[0].compression == 7  # JPEG
    with pytest.raises(ValueError, match="compression"):
        write_pyramid_strips(tmp_path / "x.ome.tif", 10, 10, lambda y0, n: img[:n, :10],
                             ImageMeta(name="x", um_per_px=1), compression="lzma9")
    assert not (tmp_path / "x.ome.tif").exists()


@pytest.mark.skipif(not TOOL.exists() or shutil.which("java") is None, reason="bioformats-info or java missing")
def test_bioformats_reads_the_pyramid(tmp_path):
    img = _image(1100, 1500)
    p = write_pyramid_strips(tmp_path / "b.ome.tif", 1500, 1100, lambda y0, n: img[y0:y0 + n],
                             ImageMeta(name="b", um_per_px=0.8), tile=256)
    r = subprocess.run([str(TOOL), str(p), "-noflat"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:]
    assert "Series count = 1" in r.stdout and "Resolutions = 4" in r.stdout
    assert 'PhysicalSizeX="0.8"' in r.stdout


def test_mosaic_outer_edge_keeps_the_tiles_value_at_subpixel_positions():
    """The last partial pixel along the mosaic's outer edge is the tile's, not darkened toward the fill (a
    shifted tile times shifted weights gave (1 − f) of it there: a dark line around every mosaic)."""
    from retroscope.imaging.blend import render_mosaic

    tile = np.full((40, 60, 3), 200, np.uint8)
    m, _ = render_mosaic([tile, tile], np.array([[0.5, 0.3], [50.5, 0.3]]), (40, 60), background=0)
    covered = m[..., 0] > 0
    assert covered.sum() > 0.9 * m.shape[0] * m.shape[1]
    assert int(m[..., 0][covered].min()) == 200, np.unique(m[..., 0])


def test_a_stage_placed_tile_does_not_wash_out_a_registered_one():
    """Tile 1 is placed by the stage, 20 px from where it was (its overlaps unmeasurable): in the overlap the
    registered tile 0's pixels are shown, up to a few px from its edge. Feathered alike, the two blended into a
    doubled image over the whole overlap; where tile 1 alone covers, it is shown as it is."""
    import cv2

    from retroscope.imaging.blend import render_mosaic, tile_weights

    rng = np.random.default_rng(2)
    scene = cv2.GaussianBlur(rng.uniform(0, 255, (300, 1100)).astype(np.float32), (0, 0), 2.0)
    scene = np.repeat(np.clip((scene - scene.mean()) * 6 + 128, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    t0, t1 = scene[:, 0:600], scene[:, 400:1000]  # truly 400 px apart, overlapping 200 px
    positions = np.array([[0.0, 0.0], [420.0, 0.0]])  # tile 1 where the stage put it: 20 px off
    weight = tile_weights([True, False])
    assert weight is not None and weight[0] == 1.0 and weight[1] < 0.1
    plain, _ = render_mosaic([t0, t1], positions, (300, 600))
    kept, _ = render_mosaic([t0, t1], positions, (300, 600), weight=weight)
    overlap = (slice(20, 280), slice(440, 592))  # tile 0's part of the overlap, 8 px short of its edge
    err = lambda m: float(np.abs(m[overlap].astype(float) - t0[overlap].astype(float)).mean())  # noqa: E731
    assert err(kept) < 1.0 and err(plain) > 10.0, (err(kept), err(plain))
    alone = (slice(20, 280), slice(650, 1000))  # tile 1 alone: its own pixels, unchanged by the weights
    assert np.array_equal(kept[alone], plain[alone])
    assert tile_weights([True, True]) is None and tile_weights([False, False]) is None  # all alike: plain
