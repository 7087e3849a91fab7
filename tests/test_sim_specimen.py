"""Specimens: deterministic tiles, levels that agree, the stage micrometer's unique marks, image slides."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config
from retroscope.sim.microscope import VirtualMicroscope
from retroscope.sim.specimen import TILE, TileCache, make_specimen


def specimen(kind="tissue", seed=1, **extra):
    cfg = load_sim_config(None, {"seed": seed, "specimen": {"kind": kind, **extra}})
    return make_specimen(cfg.specimen, cfg.seed)


def test_tiles_are_a_function_of_seed_and_place_only():
    a, b = specimen(seed=5), specimen(seed=5)
    assert np.array_equal(a.make_tile(0.8, 0, 3, -2), b.make_tile(0.8, 0, 3, -2))
    assert not np.array_equal(a.make_tile(0.8, 0, 3, -2), specimen(seed=6).make_tile(0.8, 0, 3, -2))
    # tiles join without seams: a region across a tile corner equals the tiles it is cut from
    cache = TileCache(a)
    region = cache.region(0.8, 0, TILE - 10, TILE - 10, 20, 20)
    assert np.array_equal(region[:10, :10], a.make_tile(0.8, 0, 0, 0)[-10:, -10:])
    assert np.array_equal(region[10:, 10:], a.make_tile(0.8, 0, 1, 1)[:10, :10])


@pytest.mark.parametrize("kind", ["tissue", "micrometer", "grid"])
def test_coarse_levels_agree_with_fine_ones_in_brightness(kind):
    """A coarse level (used for strong defocus) is the fine level area-averaged, within 2.5%."""
    cache = TileCache(specimen(kind))
    base = cache.region(2.0, 0, -1024, -1024, 2048, 2048).astype(np.float32)
    for f in (2, 4, 8):
        level = cache.region(2.0 * f, 0, -1024 // f, -1024 // f, 2048 // f, 2048 // f).astype(np.float32)
        down = cv2.resize(base, (2048 // f, 2048 // f), interpolation=cv2.INTER_AREA)
        assert np.abs(level.mean(axis=(0, 1)) - down.mean(axis=(0, 1))).max() < 0.025 * 255, f


def test_tissue_covers_its_share_of_the_extent():
    sp = specimen()
    hx, hy = sp.half_extent_um
    x, y = np.meshgrid(np.linspace(-hx, hx, 300), np.linspace(-hy, hy, 300))
    share = sp.tissue_points(x, y).mean()
    assert share == pytest.approx(0.7, abs=0.08)
    # glass outside the extent
    assert not sp.tissue_points(np.array([hx + 100.0]), np.array([0.0])).any()


def test_tissue_looks_like_h_and_e():
    """Stroma is pink (green absorbed most), nuclei purple-blue (red absorbed most), lumina clear."""
    sp = specimen()
    cache = TileCache(sp)
    img = cache.region(0.4, 0, -640, -360, 1280, 720).astype(np.float64)
    x = -256 + (np.arange(1280) + 0.5) * 0.4
    y = -144 + (np.arange(720) + 0.5) * 0.4
    tissue = sp.tissue_points(*np.meshgrid(x, y))
    od = -np.log(np.maximum(img, 1) / 255.0)
    stroma = od[tissue & (od.sum(axis=2) < np.quantile(od.sum(axis=2)[tissue], 0.5))].mean(axis=0)
    nuclei = od[tissue & (od.sum(axis=2) > np.quantile(od.sum(axis=2)[tissue], 0.97))].mean(axis=0)
    assert stroma[1] > stroma[0] and stroma[1] > stroma[2]  # eosin: pink
    assert nuclei[0] > nuclei[2] and nuclei.sum() > 2.5 * stroma.sum()  # haematoxylin: dark purple
    if (~tissue).any():
        assert od[~tissue].mean() < 0.1


def test_micrometer_marks_are_unique_every_100_um():
    """Two fields 100 µm apart along the ruler are not the same picture (the numbers differ)."""
    cache = TileCache(specimen("micrometer"))
    upp = 0.8
    a = cache.region(upp, 0, int(100 / upp) - 50, -20, 200, 120).astype(np.float64)
    b = cache.region(upp, 0, int(200 / upp) - 50, -20, 200, 120).astype(np.float64)
    ticks_a = a[:20]  # the ticks themselves repeat with the 10 µm period
    assert np.abs(ticks_a - b[:20]).mean() < 2.0
    assert np.abs(a - b).mean() > 2.0 and np.abs(a - b).max() > 150  # ... the numbers do not


def test_grid_has_its_pitch():
    cache = TileCache(specimen("grid"))
    row = cache.region(1.0, 0, 0, 10, 400, 1).astype(np.float64)[0, :, 0]
    lines = np.flatnonzero(row < 150)
    gaps = np.diff(lines)
    assert np.allclose(gaps[gaps > 1], 50, atol=1)


def test_layers_focus_at_their_depths():
    cfg = load_sim_config(None, {"specimen": {"layers_um": [-3.0, 3.0]}, "camera": {"noise": False}})
    vm = VirtualMicroscope(cfg, clock=VirtualClock(), objective="40x")
    assert vm.specimen.n_layers == 2
    x, y = 0.0, 0.0
    z0 = vm.truth_focus_z_um(x, y)
    views = {}
    for dz in (-3.0, 0.0, 3.0):
        views[dz] = vm.truth_render(x, y, z_um=z0 + dz).astype(np.float64)
    # focusing on one layer and on the other gives different pictures; the mid-plane is blurrier than both
    lap = {dz: cv2.Laplacian(cv2.GaussianBlur(v.mean(axis=2), (0, 0), 1.0), cv2.CV_64F).var()
           for dz, v in views.items()}
    assert np.abs(views[-3.0] - views[3.0]).mean() > 2.0
    assert lap[0.0] < lap[-3.0] and lap[0.0] < lap[3.0]


def test_any_picture_as_a_slide(tmp_path):
    pic = np.zeros((200, 300, 3), np.uint8)
    pic[:] = (250, 250, 250)
    cv2.rectangle(pic, (100, 50), (199, 149), (30, 60, 200), -1)  # BGR: a red square
    path = tmp_path / "slide.png"
    cv2.imwrite(str(path), pic)
    cfg = load_sim_config(None, {"specimen": {"kind": "image", "image_path": str(path), "image_um_per_px": 2.0}})
    sp = make_specimen(cfg.specimen, cfg.seed)
    cache = TileCache(sp)
    # the picture is centred on the origin: its pixel (250, 100) is at specimen (0, 0) -> inside the square
    centre = cache.region(2.0, 0, -2, -2, 4, 4).astype(np.float64).mean(axis=(0, 1))
    assert centre[0] > 150 and centre[2] < 80  # red, as in the picture (RGB)
    outside = cache.region(2.0, 0, -140, -90, 4, 4).astype(np.float64).mean()
    assert outside > 200


def _value_noise_points_per_point(x_um, y_um, cell_um, seed):
    """The value noise at points as defined: each point's 16 lattice neighbours hashed where it is."""
    from retroscope.sim import procedural as pn

    gx, gy = np.asarray(x_um, np.float64) / cell_um, np.asarray(y_um, np.float64) / cell_um
    bx, by = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    wx, wy = pn._cubic_weights(gx - bx), pn._cubic_weights(gy - by)
    out = np.zeros(gx.shape, np.float64)
    for j in range(4):
        for i in range(4):
            out += wy[..., j] * wx[..., i] * pn.hash01(bx - 1 + i, by - 1 + j, seed)
    return np.clip(out, 0.0, 1.0)


@pytest.mark.parametrize("spread_um", [300.0, 5e6])  # a box looked up from its hashed lattice; far apart
def test_noise_at_points_is_bit_identical_to_hashing_each_point(spread_um):
    from retroscope.sim import procedural as pn

    rng = np.random.default_rng(3)
    x, y = rng.uniform(-spread_um, spread_um, (2, 40, 50)) - 1234.5
    for cell in (10.0, 105.0, 3000.0):
        assert np.array_equal(pn.value_noise_points(x, y, cell, 77), _value_noise_points_per_point(x, y, cell, 77))
    assert pn.value_noise_points(x[:0], y[:0], 10.0, 77).shape == (0, 50)


def test_tiles_kept_on_disk_are_the_tiles_made(tmp_path):
    """A cache with a disk folder writes each tile it makes and a later cache reads it back, byte for byte;
    another seed or another specimen never reads them; a torn file is made again."""
    sp = specimen(seed=5)
    first = TileCache(sp, disk_dir=tmp_path)
    made = first.tile(0.8, 0, 2, -1)
    assert first.read_from_disk == 0 and len(list(tmp_path.rglob("*.npy"))) == 1
    again = TileCache(specimen(seed=5), disk_dir=tmp_path)
    assert np.array_equal(again.tile(0.8, 0, 2, -1), made) and again.read_from_disk == 1
    assert np.array_equal(made, specimen(seed=5).make_tile(0.8, 0, 2, -1))
    other = TileCache(specimen(seed=6), disk_dir=tmp_path)
    assert not np.array_equal(other.tile(0.8, 0, 2, -1), made) and other.read_from_disk == 0
    grid = TileCache(specimen("grid", seed=5), disk_dir=tmp_path)
    grid.tile(0.8, 0, 2, -1)
    assert grid.read_from_disk == 0 and len(list(tmp_path.rglob("*.npy"))) == 3
    path = first._disk_path(0.8, 0, 2, -1)
    assert path is not None
    path.write_bytes(path.read_bytes()[:100])  # torn
    torn = TileCache(specimen(seed=5), disk_dir=tmp_path)
    assert np.array_equal(torn.tile(0.8, 0, 2, -1), made) and torn.read_from_disk == 0
