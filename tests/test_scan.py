"""Scan planning, bad input, acquisition on the virtual microscope, resume, stitching a scan folder."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import tifffile

from retroscope.acquisition.scan import (FocusPlan, FocusTracker, ScanError, ScanParams, ScanPlan, check_limits,
                                         field_of_view_um, focus_map_grid, implausible_move, load_scan,
                                         plan_from_useq, walk_focus_map,
                                         overview, plan_positions, run_scan, stitch_scan_folder, to_useq)
from retroscope.motion import Limits

A10 = np.array([[1.2499, -0.0153], [0.0153, 1.2499]])


def test_grid_plan_snake_and_steps():
    fov = field_of_view_um(A10, 1280, 720)
    assert fov[0] == pytest.approx(1280 / 1.25, rel=0.02)
    pos = plan_positions(ScanPlan(rows=2, cols=3, overlap_pct=10, center_um=(100.0, 50.0)), fov)
    assert [(r, c) for r, c, _, _ in pos] == [(0, 0), (0, 1), (0, 2), (1, 2), (1, 1), (1, 0)]
    xs = sorted({round(x, 6) for _, _, x, _ in pos})
    assert xs[1] - xs[0] == pytest.approx(0.9 * fov[0])
    assert np.mean(xs) == pytest.approx(100.0)
    raster = plan_positions(ScanPlan(rows=2, cols=2, order="raster"), fov)
    assert [(r, c) for r, c, _, _ in raster] == [(0, 0), (0, 1), (1, 0), (1, 1)]


@pytest.mark.parametrize("deg, flip", [(0.7, 1), (-1.2, -1), (45.0, 1), (90.0, 1), (-107.0, -1), (180.0, 1)])
def test_neighbouring_tiles_overlap_however_the_camera_is_turned(deg, flip):
    """A stage step of the field's length less the overlap keeps a common strip between neighbours in the image:
    at 108° and −107° the columns of a drawn stand did not overlap (12 of 16 tiles unregistered)."""
    t = math.radians(deg)
    a = 0.5 * np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]) @ np.diag([1.0, flip])
    fx, fy = field_of_view_um(a, 1280, 720)
    for step in (np.array([0.9 * fx, 0.0]), np.array([0.0, 0.9 * fy])):
        dx, dy = np.abs(a @ step)  # the neighbour's shift in the image, px
        assert dx < 1280 and dy < 720 and (1280 - dx) * (720 - dy) > 0.02 * 1280 * 720, (deg, step, dx, dy)


def _turned(deg: float, flip: float, um_per_px: float = 2.0) -> np.ndarray:
    t = math.radians(deg)
    return np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]) @ np.diag([1.0, flip]) / um_per_px


@pytest.mark.parametrize("deg, flip", [(156.3, 1), (-161.3, 1), (24.0, -1), (-107.0, -1)])
def test_a_turned_camera_scans_along_the_image_axes(deg, flip):
    """Rows and columns follow the image: each neighbour is a field less the overlap away along the image's x or
    y, so every pair overlaps by a full strip (a grid along the stage axes overlapped only at corners)."""
    a, (w, h) = _turned(deg, flip), (1280, 960)
    fov = field_of_view_um(a, w, h)
    pos = plan_positions(ScanPlan(rows=3, cols=4, overlap_pct=15, center_um=(500.0, -200.0)), fov, image=(a, w, h))
    assert [(r, c) for r, c, _, _ in pos][:5] == [(0, 0), (0, 1), (0, 2), (0, 3), (1, 3)]
    xy = {(r, c): np.array([x, y]) for r, c, x, y in pos}
    for (r, c), p in xy.items():
        if (r, c + 1) in xy:
            assert np.abs(a @ (xy[r, c + 1] - p)) == pytest.approx([0.85 * w, 0.0], abs=1e-6)
        if (r + 1, c) in xy:
            assert np.abs(a @ (xy[r + 1, c] - p)) == pytest.approx([0.0, 0.85 * h], abs=1e-6)
    assert np.mean([p for p in xy.values()], axis=0) == pytest.approx([500.0, -200.0])
    # an area: every point of it lies in some field (a turned rectangle in stage µm)
    tri = [(0.0, 0.0), (4000.0, 0.0), (0.0, 3000.0)]
    for plan in (ScanPlan(kind="polygon", polygon_um=tri), ScanPlan(kind="corners", corner1_um=(0, 0),
                                                                     corner2_um=(3000, 2000))):
        centres = np.array([(x, y) for _, _, x, y in plan_positions(plan, fov, image=(a, w, h))])
        rng = np.random.default_rng(1)
        u, v = rng.random((2, 400))
        pts = [(4000 * s, 3000 * t) for s, t in zip(u, v) if s + t <= 1] if plan.kind == "polygon" else \
            [(3000 * s, 2000 * t) for s, t in zip(u, v)]
        for p in pts:
            inside = np.abs((np.asarray(p) - centres) @ a.T) <= np.array([w / 2, h / 2])
            assert inside.all(axis=1).any(), (plan.kind, p)


def test_a_camera_near_the_stage_axes_scans_along_them():
    """Within a few degrees a row stays one motor's move (the reference camera is turned 0.7°)."""
    a, (w, h) = _turned(0.7, 1), (1280, 960)
    fov = field_of_view_um(a, w, h)
    pos = plan_positions(ScanPlan(rows=2, cols=3, center_um=(0.0, 0.0)), fov, image=(a, w, h))
    assert pos == plan_positions(ScanPlan(rows=2, cols=3, center_um=(0.0, 0.0)), fov)
    assert len({round(y, 9) for r, _, _, y in pos if r == 0}) == 1


def test_corners_polygon_points_plans():
    fov = (1000.0, 600.0)
    pos = plan_positions(ScanPlan(kind="corners", corner1_um=(0, 0), corner2_um=(1700, 1000), overlap_pct=15), fov)
    assert len(pos) == 3 * 3
    tri = plan_positions(ScanPlan(kind="polygon", polygon_um=[(0, 0), (4000, 0), (0, 4000)], overlap_pct=10), fov)
    full = plan_positions(ScanPlan(kind="corners", corner1_um=(0, 0), corner2_um=(4000, 4000), overlap_pct=10), fov)
    assert 0 < len(tri) < len(full)
    pts = plan_positions(ScanPlan(kind="points", points_um=[(1, 2), (3, 4)]), fov)
    assert [(x, y) for _, _, x, y in pts] == [(1, 2), (3, 4)]


def test_plans_are_planned_by_useq_and_cover_their_area():
    import useq

    fov = (1000.0, 600.0)
    grid = to_useq(ScanPlan(rows=2, cols=3, overlap_pct=10), fov)
    assert isinstance(grid, useq.GridRowsColumns) and grid.num_positions() == 6
    # a drawn area: every point of the polygon lies in some field of the plan
    tri = [(0.0, 0.0), (4000.0, 0.0), (0.0, 3000.0)]
    pos = plan_positions(ScanPlan(kind="polygon", polygon_um=tri, overlap_pct=10), fov)
    rng = np.random.default_rng(0)
    a, b = rng.random((2, 500))
    inside = [(4000 * u, 3000 * v) for u, v in zip(a, b) if u + v <= 1]
    for x, y in inside:
        assert any(abs(x - px) <= fov[0] / 2 and abs(y - py) <= fov[1] / 2 for _, _, px, py in pos), (x, y)
    with pytest.raises(ScanError, match="simple polygon"):
        plan_positions(ScanPlan(kind="polygon", polygon_um=[(0, 0), (1000, 1000), (1000, 0), (0, 1000)]), fov)


def test_useq_sequence_is_accepted():
    useq = pytest.importorskip("useq")
    seq = useq.MDASequence(grid_plan=useq.GridRowsColumns(rows=2, columns=4, overlap=20),
                           stage_positions=[(100.0, 200.0, 0.0)])
    plan = plan_from_useq(seq)
    assert (plan.rows, plan.cols, plan.overlap_pct, plan.center_um) == (2, 4, 20.0, (100.0, 200.0))
    seq2 = useq.MDASequence(stage_positions=[(1.0, 2.0, 0.0), (3.0, 4.0, 0.0)])
    assert plan_from_useq(seq2).kind == "points"


@pytest.mark.parametrize("bad", [0.5, 95.0, float("nan")])
def test_overlap_outside_range_is_refused(bad):
    with pytest.raises(ValueError, match="overlap_pct must be between 1 and 90"):
        ScanPlan(overlap_pct=bad)


def test_plan_outside_soft_limits_is_refused():
    pos = plan_positions(ScanPlan(rows=1, cols=3, center_um=(11800.0, 0.0)), (1000.0, 600.0))
    with pytest.raises(ScanError, match="outside the soft limits"):
        check_limits(pos, Limits())


def test_focus_tracker_fits_the_maps_surface():
    """From the map alone: a plane from four points (its curvature stays at its prior, 0), a quadric from 3 × 3."""
    plane = [(x, y, 2 + 0.003 * x - 0.002 * y) for x in (-1000, 1000) for y in (-500, 500)]
    assert FocusTracker(plane).z(300, 200) == pytest.approx(2 + 0.9 - 0.4, abs=0.05)
    bent = [(x, y, _bent_slide(x, y)) for x in (-4000, 0, 4000) for y in (-3000, 0, 3000)]
    assert FocusTracker(bent).z(2500, -1200) == pytest.approx(_bent_slide(2500, -1200), abs=0.5)  # 3 µm noise


def test_focus_map_grid_densifies_a_large_area():
    small = focus_map_grid([-3000, 3000], [-1700, 1700], FocusPlan(map_points=3))
    assert len(small) == 9  # 6 × 3.4 mm: the asked 3 × 3
    large = focus_map_grid([-24000, 19000], [-12500, 12500], FocusPlan(map_points=3))
    xs, ys = sorted({p[0] for p in large}), sorted({p[1] for p in large})
    assert (len(xs), len(ys)) == (12, 8) and max(np.diff(xs).max(), np.diff(ys).max()) <= 4000
    assert len(focus_map_grid([0, 0], [-500, 500], FocusPlan(map_points=3))) == 3  # one column: no repeats


def _bent_slide(x, y):  # the reference's focus surface: tilt 3, −2 µm/mm and 0.5 µm/mm² of bend
    return 3e-3 * x - 2e-3 * y + 0.5e-6 * (x * x + y * y)


def test_focus_map_walk_follows_a_slide_bending_beyond_the_autofocus_window():
    """44 × 25 mm of the reference's slide: its focus differs by ~300 µm between the centre and the ends,
    an autofocus finds focus only within ±130 µm of where it starts (its window, widened twice)."""
    grid = focus_map_grid([-24000, 19000], [-12500, 12500], FocusPlan())
    glass = set(grid[5::3])  # a third of the points on glass: their autofocus finds nothing
    misses = []

    def autofocus(x, y, z_start):
        z = _bent_slide(x, y)
        misses.append(abs(z - z_start))
        return z if abs(z - z_start) <= 130 and (x, y) not in glass else None

    centre = (-2500.0, 0.0)
    found = walk_focus_map(grid, (*centre, _bent_slide(*centre)), autofocus, reach_um=16_000)
    assert len(found) == len(grid) - len(glass)
    assert all(z == pytest.approx(_bent_slide(x, y)) for x, y, z in found)
    # each search started close to its focus: within the window before it widens (±5 DOF, 44 µm at 10x)
    assert max(misses) < 44
    # the grid in reading order, each search from the z of the last point found, loses the ends
    z, lost = _bent_slide(*centre), 0
    for x, y in grid:
        f = autofocus(x, y, z)
        lost += f is None
        z = f if f is not None else z
    assert lost > len(grid) // 4


# --- on the virtual microscope (2×2 tiles at half resolution keeps it quick) --------------------------------

@pytest.fixture()
def sim_scan_setup():
    from retroscope.bench.stitch import _profiles
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import Motion
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    cfg = load_sim_config()
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, "10x")
    inst.camera.set_mode("half")
    vm = inst.sim
    x0, y0 = -2600.0, 700.0  # tissue there (see the bench's region search)
    vm.stage.place_um(x0 - 300, y0 - 300, vm.truth_focus_z_um(x0, y0, "10x"))
    profile, obj = _profiles(cfg, vm)
    motion = Motion(inst.stage, profile, camera=inst.camera, objective=obj)
    a = vm.truth_matrix("10x", "half")
    return inst, motion, clock, a, (x0, y0)


def test_scan_acquires_resumes_and_refuses_another_plan(sim_scan_setup, tmp_path):
    inst, motion, clock, a, (x0, y0) = sim_scan_setup
    out = tmp_path / "scan"
    params = ScanParams(plan=ScanPlan(rows=2, cols=2, center_um=(x0, y0), overlap_pct=20), out=out,
                        matrix=a.tolist(), focus=FocusPlan(mode="none"))
    calls = []

    def cancel_after_two():
        if len(list((out / "tiles").glob("tile_*.tif"))) >= 2:
            raise KeyboardInterrupt  # stands for a cancel / crash mid-scan

    with pytest.raises(KeyboardInterrupt):
        run_scan(motion, inst.camera, params, clock=clock, check_cancelled=cancel_after_two)
    _, recs = load_scan(out)
    assert len(recs) == 2
    res = run_scan(motion, inst.camera, params, clock=clock, progress=lambda f, m, d=None: calls.append(f))
    assert (res.tiles, res.acquired, res.resumed_from) == (4, 2, 2)
    assert calls[-1] == 1.0
    _, recs = load_scan(out)
    assert sorted(r.index for r in recs) == [0, 1, 2, 3]
    rec = recs[0]
    assert len(rec.commanded_um) == 3 and len(rec.measured_um) == 3
    assert res.scan_s <= 1.3 * res.motor_bound_s + 0.5
    text = (out / "TileConfiguration.txt").read_text()
    assert "dim = 2" in text and "tiles/tile_0000.tif" in text
    other = params.model_copy(update={"plan": ScanPlan(rows=3, cols=2, center_um=(x0, y0))})
    with pytest.raises(ScanError, match="another plan"):
        run_scan(motion, inst.camera, other, clock=clock)

    result = stitch_scan_folder(out, flat=False)
    assert result["tiles"] == 4 and result["unregistered"] == []
    # the pairs with the resumed tiles were registered while the scan ran (2 with the 3rd tile and the 4th), and
    # are reused; the first run's pair is in the journal or registered by the stitch
    assert res.pairs_registered == 3 and result["pairs_reused"] >= 3 and result["pairs_used"] >= 3
    reused = [t["solved_px"] for t in json.loads((out / "stitch.json").read_text())["per_tile"]]
    stitch_scan_folder(out, flat=False, reuse_pairs=False)
    again = [t["solved_px"] for t in json.loads((out / "stitch.json").read_text())["per_tile"]]
    assert np.allclose(reused, again, atol=1e-6)
    result = stitch_scan_folder(out, flat=False)
    with tifffile.TiffFile(result["mosaic"]) as tf:
        s = tf.series[0]
        assert s.shape[:2] == (result["height"], result["width"])
    data = json.loads((out / "stitch.json").read_text())
    assert len(data["per_tile"]) == 4 and all(t["registered"] for t in data["per_tile"])
    assert (out / "TileConfiguration.registered.txt").exists()
    grid = stitch_scan_folder(out, grid=True, flat=False, compression="jpeg")
    assert grid["mosaic"].endswith("grid.ome.tif")


def test_a_point_drawn_on_the_overview_is_where_the_stage_goes(tmp_path):
    """The gallery's 'scan an area' maps what the operator draws on a scan's overview to stage positions: going
    to the position of an overview point puts that point's content in the middle of the live view."""
    import cv2

    from retroscope.acquisition.scan import overview

    from retroscope.bench.stitch import _profiles
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import Motion
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    # exact mechanics (no lost motion, no scale noise): what is tested is the map, not the stage's open-loop
    # error, which the overview shows too (its tiles are pasted where the counter says they were taken)
    exact = {"backlash_steps": 0, "backlash_jitter_steps": 0, "compliance_steps": 0, "scale_noise_frac": 0,
             "missed_step_prob": 0}
    cfg = load_sim_config(None, {"stage": {"x": exact, "y": exact}})
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, "10x")
    inst.camera.set_mode("half")
    vm = inst.sim
    x0, y0 = -2600.0, 700.0  # tissue (as sim_scan_setup)
    vm.stage.place_um(x0 - 300, y0 - 300, vm.truth_focus_z_um(x0, y0, "10x"))
    profile, obj = _profiles(cfg, vm)
    motion = Motion(inst.stage, profile, camera=inst.camera, objective=obj)
    a = vm.truth_matrix("10x", "half")
    out = tmp_path / "scan"
    run_scan(motion, inst.camera, ScanParams(plan=ScanPlan(rows=2, cols=3, center_um=(x0, y0), overlap_pct=20),
                                             out=out, matrix=a.tolist(), focus=FocusPlan(mode="none")), clock=clock)
    ov = overview(out, a, max_px=900)
    assert ov.downsample > 1.5  # a downsampled preview, as stored in the gallery
    oh, ow = ov.image.shape[:2]
    gray = lambda im: cv2.cvtColor(im[:, :, :3], cv2.COLOR_RGB2GRAY).astype(np.float32)  # noqa: E731
    for fx, fy in ((0.3, 0.35), (0.68, 0.62)):
        u, v = fx * ow, fy * oh
        sx, sy = np.asarray(ov.px_to_stage_um) @ [u, v, 1.0]
        motion.move_to_um(x_um=float(sx), y_um=float(sy))
        frame = inst.camera.snap().image
        fh, fw = frame.shape[:2]
        small = gray(cv2.resize(frame, (round(fw / ov.downsample), round(fh / ov.downsample)),
                                interpolation=cv2.INTER_AREA))
        half = 48  # a window round the point, in overview px, inside the overview
        cy, cx = small.shape[0] / 2, small.shape[1] / 2
        live = small[round(cy) - half:round(cy) + half, round(cx) - half:round(cx) + half]
        there = gray(ov.image)[round(v) - half:round(v) + half, round(u) - half:round(u) + half]
        (dx, dy), response = cv2.phaseCorrelate(live.astype(np.float64), there.astype(np.float64))
        assert response > 0.3 and math.hypot(dx, dy) <= 1.0, (fx, fy, dx, dy, response)


def test_the_overview_is_flat_fielded_like_the_stitch(sim_scan_setup, tmp_path):
    """The gallery's overview of a scan: without the flat field each tile's dark corners drew a grid of strips."""
    from retroscope.acquisition.scan import overview

    inst, motion, clock, a, (x0, y0) = sim_scan_setup
    out = tmp_path / "scan"
    run_scan(motion, inst.camera, ScanParams(plan=ScanPlan(rows=3, cols=3, center_um=(x0, y0), overlap_pct=10),
                                             out=out, matrix=a.tolist(), focus=FocusPlan(mode="none")), clock=clock)
    _, recs = load_scan(out)

    def corner_to_centre(img: np.ndarray, f: float) -> float:
        """Mean luminance of the tiles' corner patches ÷ their centre patches, over the pasted tiles."""
        from retroscope.acquisition.scan import predicted_positions_px

        pos = predicted_positions_px(recs, a)
        pos = (pos - pos.min(axis=0)) / f
        th, tw = (np.array(inst.camera.resolution[::-1]) / f).astype(int)
        k = max(4, tw // 10)
        lum = img.astype(float).mean(axis=2)
        corners, centres = [], []
        for px, py in pos.round().astype(int):
            t = lum[py:py + th, px:px + tw]
            corners += [t[:k, :k].mean(), t[:k, -k:].mean(), t[-k:, :k].mean(), t[-k:, -k:].mean()]
            centres.append(t[th // 2 - k // 2:th // 2 + k // 2, tw // 2 - k // 2:tw // 2 + k // 2].mean())
        return float(np.mean(corners) / np.mean(centres))

    raw, flat = overview(out, a, max_px=1200, flat=False), overview(out, a, max_px=1200)
    r_raw, r_flat = corner_to_centre(raw.image, raw.downsample), corner_to_centre(flat.image, flat.downsample)
    assert r_raw < 0.95 and abs(r_flat - 1) < abs(r_raw - 1) / 2, (r_raw, r_flat)


def test_a_scan_with_a_turned_camera_registers_every_tile(tmp_path):
    """A camera turned 156° on the phototube (bench generalize seed 0, microscope 1): scanned along the stage
    axes, neighbours overlapped at a corner and 12 of 16 tiles were placed by the stage alone."""
    from retroscope.bench.stitch import _profiles
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import Motion
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    cfg = load_sim_config(overrides={"optics": {"camera_rotation_deg": 156.3}})
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, "4x")
    inst.camera.set_mode("half")
    vm = inst.sim
    x0, y0 = 243.0, 1745.0
    vm.stage.place_um(x0 - 300, y0 - 300, vm.truth_focus_z_um(x0, y0, "4x"))
    profile, obj = _profiles(cfg, vm)
    motion = Motion(inst.stage, profile, camera=inst.camera, objective=obj)
    a = vm.truth_matrix("4x", "half")
    out = tmp_path / "scan"
    run_scan(motion, inst.camera, ScanParams(plan=ScanPlan(rows=3, cols=3, center_um=(x0, y0), overlap_pct=15),
                                             out=out, matrix=a.tolist(), focus=FocusPlan(mode="none")), clock=clock)
    res = stitch_scan_folder(out, progress=lambda f, m: None)
    assert res["unregistered"] == [] and res["tiles"] == 9


def test_a_scan_stores_its_tiles_where_the_registration_puts_them(tmp_path):
    """The reference stage's moves err by 2 % of their length (scale noise): over a scan the open-loop estimate
    wanders away from where the tiles really were. The pairs registered while scanning say where they were
    relative to each other: the tiles are stored there, and the overview and the mosaic place them so."""
    from retroscope.bench.stitch import _profiles
    from retroscope.bench.truth import TruthCamera
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import Motion
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    cfg = load_sim_config()
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, "4x")
    inst.camera.set_mode("full")  # full fields: the moves are long, their 2 % is tens of µm
    vm = inst.sim
    x0, y0 = 243.0, 1745.0  # tissue, and a walk of ~70 µm over this scan (the rng is seeded)
    vm.stage.place_um(x0 - 300, y0 - 300, vm.truth_focus_z_um(x0, y0, "4x"))
    profile, obj = _profiles(cfg, vm)
    cam = TruthCamera(inst.camera, vm)
    motion = Motion(inst.stage, profile, camera=cam, objective=obj)
    a = vm.truth_matrix("4x", "full")
    out = tmp_path / "scan"
    run_scan(motion, cam, ScanParams(plan=ScanPlan(rows=5, cols=5, center_um=(x0, y0), overlap_pct=15), out=out,
                                     matrix=a.tolist(), focus=FocusPlan(mode="none")), clock=clock)
    _, recs = load_scan(out)
    truth_tiles = np.array(cam.of_tiles(recs)[0])
    # the walk of the open-loop estimate: what the counter alone says of the tiles against the truth
    measured = np.array([r.measured_um[:2] for r in recs])
    walk = np.abs((measured - measured.mean(axis=0)) - (truth_tiles - truth_tiles.mean(axis=0))).max()
    assert walk > 15.0  # the scale noise did wander (else this test shows nothing)
    # the tiles are stored where the solve put them, in the frame the estimate follows; the overview and the
    # mosaic place them there: their centres agree with the truth's relative positions
    assert all(r.solved_um is not None for r in recs)
    solved = np.array([r.stage_um for r in recs])
    rel_err = (solved - solved.mean(axis=0)) - (truth_tiles - truth_tiles.mean(axis=0))
    assert np.abs(rel_err).max() < 3.0, rel_err
    ov = overview(out, a, flat=False)
    assert ov.centre_um[:2] == pytest.approx(tuple(solved.mean(axis=0)), abs=1e-6)
    # re-localization's map of the scan places the tiles by that same solve (not by registering them again)
    from retroscope.acquisition.relocalize import Overview as SlideMap
    from retroscope.acquisition.scan import known_positions_px

    known = known_positions_px(recs, a)
    assert np.allclose(SlideMap(out).positions, known - np.floor(known.min(axis=0)), atol=1e-6)
    res = stitch_scan_folder(out, progress=lambda f, m: None)
    m = np.array(res["px_to_stage_um"])
    stitched = json.loads((out / "stitch.json").read_text())["per_tile"]
    h, w = load_scan(out)[0]["tile_shape"]
    from retroscope.imaging.blend import mosaic_bounds

    px = np.array([t["solved_px"] for t in stitched])
    origin, _ = mosaic_bounds(px, (h, w))
    for t, q in zip(stitched, px - origin + np.array([w / 2, h / 2])):  # each tile's centre in the mosaic image
        rec = next(r for r in recs if r.index == t["index"])
        assert m @ np.array([q[0], q[1], 1.0]) == pytest.approx(rec.stage_um, abs=1.5)


def test_focus_map_phase_shows_its_progress(sim_scan_setup, tmp_path):
    """The focus map's autofocus points take minutes on a Pi: each one is reported, and the bar moves on."""
    inst, motion, clock, a, (x0, y0) = sim_scan_setup
    params = ScanParams(plan=ScanPlan(rows=2, cols=2, center_um=(x0, y0), overlap_pct=20), out=tmp_path / "scan",
                        matrix=a.tolist(), focus=FocusPlan(mode="map", map_points=2))
    calls: list[tuple[float, str]] = []
    run_scan(motion, inst.camera, params, clock=clock, dof_um=8.0,
             progress=lambda f, m, d=None: calls.append((f, m)))
    map_msgs = [m for _, m in calls if m.startswith("focus map")]
    assert map_msgs == [f"focus map: point {n} of 4" for n in (1, 2, 3, 4)]
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # the tiles start where the map's share ends, not back at 0
    first_tile = next(f for f, m in calls if m.startswith("tile"))
    assert first_tile > fractions[len(map_msgs) - 1] > 0


def test_map_scan_refocuses_after_travel_and_shifts_the_map(sim_scan_setup, tmp_path):
    """The stage's z wanders with xy travel: after `refocus_mm` of it the scan autofocuses on the tile it is on
    and the tiles after it follow the map shifted by what that autofocus found."""
    from retroscope.bench.truth import TruthCamera

    inst, motion, clock, a, (x0, y0) = sim_scan_setup
    out = tmp_path / "scan"
    params = ScanParams(plan=ScanPlan(rows=2, cols=3, center_um=(x0, y0), overlap_pct=20), out=out,
                        matrix=a.tolist(), focus=FocusPlan(mode="map", map_points=2, refocus_mm=1.0))
    cam = TruthCamera(inst.camera, inst.sim)
    run_scan(motion, cam, params, clock=clock, dof_um=8.0)
    meta, recs = load_scan(out)
    # every tile in focus (the truth, found by the tiles' timestamps among the autofocus frames between them)
    truth_xy, defocus = cam.of_tiles(recs)
    assert len(truth_xy) == len(recs) and truth_xy != cam.truth[-len(recs):]
    assert max(abs(d) for d in defocus) < 8.0 / 2, defocus
    assert 3 <= len(meta["focus_map_points"]) <= 4  # stored with the scan (a point on glass finds nothing)
    recs.sort(key=lambda r: r.index)
    refocused = [k for k, r in enumerate(recs) if r.focus_z_um is not None]
    assert refocused[0] == 0 and len(refocused) < len(recs)  # the first tile, then after each 1 mm
    tracker, from_map = FocusTracker(meta["focus_map_points"]), FocusTracker(meta["focus_map_points"])
    here = None
    for r in recs:
        x, y, z = r.commanded_um
        if here is not None:
            tracker.travelled(math.hypot(x - here[0], y - here[1]))
        here = r.measured_um[:2]
        # (the travel to the first tile, from where the backlash was taken up, is not in the journal)
        assert z == pytest.approx(tracker.z(x, y), abs=0.01)
        if r.focus_z_um is not None:
            tracker.refocused(x, y, r.focus_z_um)
    assert tracker.points and tracker.z(x, y) != pytest.approx(from_map.z(x, y), abs=1e-3)  # the map was corrected


def _serpentine_scan(tracker_of, seed: int, refocus_mm: float = 20.0):
    """The 50 × 50 tiles at 10x (44 × 25 mm) of the reference's bent slide. The stage's z wanders with every xy
    move (±0.3 µm per mm of each, random sign), while the focus map's 12 × 8 points are walked outwards from the
    centre and on through the scan; an autofocus errs by ±0.3 µm; the tracker refocuses as it asks (every
    `refocus_mm` of travel, more often at first). Returns each tile's defocus."""
    rng = np.random.default_rng(seed)
    wander, here = 0.0, (-2500.0, 0.0)

    def go(x, y):
        nonlocal wander, here
        d = math.hypot(x - here[0], y - here[1])
        wander += 0.3e-3 * d * rng.choice([-1, 1])  # the stage's z, off by this from where it says
        here = (x, y)
        return d

    grid = focus_map_grid([-24000, 19000], [-12500, 12500], FocusPlan())
    walk = sorted(grid, key=lambda p: math.hypot(p[0] - here[0], p[1] - here[1]))
    found = []
    for x, y in walk:
        go(x, y)
        found.append((x, y, _bent_slide(x, y) - wander + rng.normal(0, 0.3)))
    tracker = tracker_of(found)
    xs, ys = np.linspace(-24000, 19000, 50), np.linspace(-12500, 12500, 50)
    travel, out = refocus_mm * 1000, []  # the first tile refocuses
    for r, y in enumerate(ys):
        for x in (xs if r % 2 == 0 else xs[::-1]):
            d = go(x, y)
            travel += d
            tracker.travelled(d)
            z = tracker.z(x, y)
            if tracker.refocus_due(travel, refocus_mm * 1000):
                z = _bent_slide(x, y) - wander + rng.normal(0, 0.3)  # where the stage says focus is
                tracker.refocused(x, y, z)
                travel = 0.0
            out.append(z + wander - _bent_slide(x, y))
    return np.abs(out)


class _QuadricShifted(FocusTracker):
    """The tracker before: the map's quadric fitted once, shifted by a plane through the last six refocuses."""

    def __init__(self, map_points):
        super().__init__(map_points)
        self.map = FocusTracker(map_points)
        self.map.travelled = lambda move_um: None  # noqa: E731 - the map's own points all count alike

    def refocused(self, x, y, z):
        self.points.append((x, y, z - self.map.z(x, y)))

    def z(self, x, y):
        p = np.asarray(self.points[-6:], float)
        if len(p) == 0:
            return self.map.z(x, y)
        c = p[:, :2].mean(axis=0)
        a = np.column_stack([np.ones(len(p)), (p[:, :2] - c) / 1000])
        coef = np.linalg.solve(a.T @ a + np.diag([0.0, 2.25, 2.25]), a.T @ p[:, 2])
        return self.map.z(x, y) + float(coef[0] + coef[1:] @ ((np.array([x, y]) - c) / 1000))


def test_focus_tracker_learns_the_surface_through_the_wander():
    """The map's points each carry the wander of the moment they were measured (up to ~20 µm over its walk):
    the filter weighs them and the in-scan refocuses by how far the stage has moved since, and keeps a 50 × 50
    scan well within half the DOF at 10x (8.8 µm), where the map's quadric shifted by the last refocuses did not
    (on the bench's large scan: 2.7 / 8.8 µm median / p95)."""
    ours = np.concatenate([_serpentine_scan(FocusTracker, s) for s in range(3)])
    before = np.concatenate([_serpentine_scan(_QuadricShifted, s) for s in range(3)])
    assert np.percentile(ours, 95) < 8.8 / 2, np.percentile(ours, 95)
    assert np.percentile(ours, 95) < 0.7 * np.percentile(before, 95), (np.percentile(ours, 95),
                                                                       np.percentile(before, 95))
    assert np.median(ours) < 0.7 * np.median(before), (np.median(ours), np.median(before))


def test_scan_without_calibration_is_refused_before_moving(sim_scan_setup, tmp_path):
    inst, motion, clock, a, _ = sim_scan_setup
    before = inst.sim.truth_stage_um()
    with pytest.raises(ScanError, match="no camera↔stage matrix"):
        run_scan(motion, inst.camera, ScanParams(out=tmp_path / "s", matrix=None), clock=clock)
    assert inst.sim.truth_stage_um() == before


def test_scan_crossing_soft_limits_moves_nothing(sim_scan_setup, tmp_path):
    inst, motion, clock, a, _ = sim_scan_setup
    before = inst.sim.truth_stage_um()
    params = ScanParams(plan=ScanPlan(rows=1, cols=4, center_um=(14000.0, 0.0)), out=tmp_path / "s",
                        matrix=a.tolist(), focus=FocusPlan(mode="none"))
    with pytest.raises(ScanError, match="soft limits"):
        run_scan(motion, inst.camera, params, clock=clock)
    assert inst.sim.truth_stage_um() == before
    assert math.isfinite(before[0])


def test_a_registration_may_follow_the_stages_wander_but_not_jump():
    """An open-loop stage wanders by 2 % of every move: over 2,500 tiles its error adds up to more than a
    field, which the registration must be allowed to follow; a tile moved half a field against the one taken
    before it is a false match or a broken solve, and the registration is not stored."""
    rng = np.random.default_rng(0)
    measured = np.column_stack([np.tile(np.r_[np.arange(50), np.arange(50)[::-1]], 25) * 1088.0,
                                np.repeat(np.arange(50), 50) * 612.0])
    wander = np.cumsum(rng.normal(0, 0.02 * 1088, measured.shape), axis=0)
    solved = measured + wander
    assert np.abs(wander).max() > 1024  # more than a field over the scan
    assert implausible_move(solved, measured, (1024.0, 576.0)) is None
    solved[1234:] += (0.0, 320.0)  # from tile 1234 on, 320 µm down: more than half the field's 576
    k, jump = implausible_move(solved, measured, (1024.0, 576.0))
    assert k == 1234 and jump[1] > 288
    solved[2000, 0] = np.nan  # a solve that did not converge is never stored
    assert implausible_move(solved, measured, (1024.0, 576.0))[0] == 2000
