"""`retroscope bench stitch`: scan on the reference virtual microscope at 10x, stitch, compare with the truth.

Per variant (`reference`; `rough`: backlash jitter 20 / 24 steps; `sparse`: a region with lumina and glass)
a `rows × cols` snake scan is taken through the motion layer (slack-state compensation, closed loop off),
the tiles are stitched from their measured stage positions, and each tile's solved position is compared with
its true position (`−A_true · true stage position` at exposure): error = distance after removing the mean
offset. The peers (openflexure-stitching, m2stitch) run on the same tiles and stage positions, each in its
own subprocess (`python -m retroscope.bench.stitch peer NAME FOLDER`).

The stage and objective profiles (µm/step, backlash, `A`, the scan's matrix) come from `--profiles`
(bench.profiles): `calibrated` (the calibration chain's results from the nominal profiles) and/or `truth`
(the simulator's configuration); the tiles are scored against the truth either way.

`stitch_s`: pairwise registration + global alignment, tiles read from disk included. `mosaic_s`: flat-field
corrected feathered blending and pyramidal OME-TIFF writing (reference variant). `peak_rss_mb`: peak RSS of
a separate process that stitches and writes the reference scan (so the simulator's memory is not counted).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from retroscope.bench.truth import TruthCamera

OBJECTIVE = "10x"
SEAM_BLOCK = 8  # seam contrast over the central SEAM_BLOCK × SEAM_BLOCK tiles at most


# --- the scan ---------------------------------------------------------------------------------------------

def _profiles(cfg, vm, mode: str = "truth"):
    from retroscope.bench.profiles import bench_profiles

    stage, objs = bench_profiles(mode, cfg, vm)
    return stage, objs[OBJECTIVE]


def specimen_cache(folder: Path) -> Path:
    """Where the simulator keeps the specimen tiles it makes, beside the scan folders (`--work`): the
    variants that scan the same region, the truth twins and a later run read them instead of making them."""
    return Path(folder).parent / "specimen-cache"


def find_region(vm, extent_um: tuple[float, float], want: str, search_mm: float = 5.0):
    """A stage centre near the origin whose field region is all tissue (`full`), partly (`sparse`) or none
    (`glass`)."""
    pc = np.array(vm.cfg.optics.objectives[OBJECTIVE].parcentric_um)
    best, best_score = None, None
    gx = np.linspace(-extent_um[0] / 2, extent_um[0] / 2, 60)
    gy = np.linspace(-extent_um[1] / 2, extent_um[1] / 2, 36)
    X, Y = np.meshgrid(gx, gy)
    centres = [(cx, cy) for cy in np.arange(-search_mm, search_mm + 1e-6, 0.5) * 1000
               for cx in np.arange(-search_mm, search_mm + 1e-6, 0.5) * 1000]
    # every candidate's field in one call (the noise is pointwise: the same values as one call each, 8x faster)
    spec = pc[None, :] - np.array(centres)  # specimen point at each field centre
    inside = vm.specimen.tissue_points(spec[:, 0, None, None] - X, spec[:, 1, None, None] - Y)
    for (cx, cy), field in zip(centres, inside):
        frac = float(field.mean())
        d = float(np.hypot(cx, cy)) / 1e6
        score = {"full": frac - d, "sparse": -(abs(frac - 0.55) + d), "glass": -(frac + d)}[want]
        if best_score is None or score > best_score:
            best, best_score = (float(cx), float(cy), frac), score
    return best


# `large`: a 50 × 50 scan at 10x spans about 44 × 25 mm, past the reference stage's travel (±15 × ±10 mm) and
# its 25 × 25 mm specimen. Only these grow, to a standard 75 × 50 mm mechanical stage and a slide-sized section
# (a 75 × 25 mm slide under a 50 mm coverslip); mechanics, optics, noise, backlash and jitter stay the reference's.
LARGE_STAGE_TRAVEL_MM = (75.0, 50.0)
LARGE_SPECIMEN_EXTENT_MM = (50.0, 25.0)


def variant_overrides(variant: str) -> dict:
    """The keys a variant's virtual microscope changes from the pinned reference (none makes it gentler)."""
    if variant == "rough":
        return {"stage": {"x": {"backlash_jitter_steps": 20}, "y": {"backlash_jitter_steps": 24}}}
    if variant == "large":
        tx, ty = (t * 500.0 for t in LARGE_STAGE_TRAVEL_MM)
        return {"stage": {"x": {"travel_um": [-tx, tx]}, "y": {"travel_um": [-ty, ty]}},
                "specimen": {"extent_mm": list(LARGE_SPECIMEN_EXTENT_MM)}}
    return {}


def acquire(variant: str, out: Path, rows: int, cols: int, overlap: float, focus: str = "map",
            profiles: str = "truth") -> dict:
    from retroscope.acquisition.capture import CapturePipeline
    from retroscope.acquisition.scan import ScanParams, ScanPlan, FocusPlan, field_of_view_um, run_scan
    from retroscope.instrument import build_sim_instrument, open_session
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    done = out / "acquire.json"
    if done.exists() and (out / "truth.json").exists():  # --work with a finished scan: reuse it
        info = json.loads(done.read_text(encoding="utf-8"))
        if "white_balance" in info:  # (older scans were taken unbalanced: taken again)
            return info
        shutil.rmtree(out)
    cfg = load_sim_config(None, variant_overrides(variant))
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, OBJECTIVE)
    vm = inst.sim
    vm.tiles.disk_dir = specimen_cache(out)
    profile, obj = _profiles(cfg, vm, profiles)
    if variant == "large" and profiles != "truth":
        # the longer stage's travel is in its manual: the user types the soft limits into Settings, half a
        # millimetre inside the end stops (the nominal limits are the reference stand's)
        hx, hy = (t * 500.0 - 500.0 for t in LARGE_STAGE_TRAVEL_MM)
        profile = profile.model_copy(update={"limits": profile.limits.model_copy(
            update={"x_um": (-hx, hx), "y_um": (-hy, hy)})})
    a_true = vm.truth_matrix(OBJECTIVE, "full")
    w, h = inst.camera.resolution
    fov = field_of_view_um(a_true, w, h)
    f = 1 - overlap / 100
    extent = (fov[0] * (1 + f * (cols - 1)), fov[1] * (1 + f * (rows - 1)))
    cx, cy, frac = find_region(vm, extent, "sparse" if variant == "sparse" else "full")
    # white balance on blank glass first, as an operator does (the capture pipeline's own step): the
    # halogen lamp is warm, unbalanced glass is cream
    gx, gy, _ = find_region(vm, (fov[0] * 1.5, fov[1] * 1.5), "glass")
    vm.stage.place_um(gx, gy, vm.truth_focus_z_um(gx, gy, OBJECTIVE))
    white_balance = CapturePipeline(inst.camera, objective=OBJECTIVE).balance_white()
    x0 = cx - fov[0] * f * (cols - 1) / 2 - 300.0  # start a little before the first tile, taken up positively
    y0 = cy - fov[1] * f * (rows - 1) / 2 - 300.0
    vm.stage.place_um(x0, y0, vm.truth_focus_z_um(cx, cy, OBJECTIVE))
    cam = TruthCamera(inst.camera, vm)
    motion = open_session(inst, stage_profile=profile, objective=obj, camera=cam).motion
    params = ScanParams(plan=ScanPlan(kind="grid", rows=rows, cols=cols, center_um=(cx, cy), overlap_pct=overlap),
                        out=out, objective=OBJECTIVE, matrix=obj.matrix["full"],
                        focus=FocusPlan(mode=focus))
    from retroscope.priority import single_threaded_blas

    # the simulator's specimen noise is small matrix products: BLAS threads on a busy 2-core machine only
    # contend (value_noise_grid 50 → 25 ms per 512² tile at load 15); what it renders is the same
    with single_threaded_blas():
        res = run_scan(motion, cam, params, clock=clock, dof_um=obj.dof_um)
    # the truth of the tiles kept, in the scan's order
    from retroscope.acquisition.scan import load_scan

    _, recs = load_scan(out)
    tile_truth, defocus = cam.of_tiles(recs)
    truth_px = -(np.array(tile_truth) @ a_true.T)
    (out / "truth.json").write_text(json.dumps({"truth_px": truth_px.tolist(), "region_tissue_fraction": frac,
                                                "defocus_um": defocus,
                                                "centre_um": [cx, cy], "truth_stage_um": [list(t) for t in tile_truth],
                                                "variant": variant}), encoding="utf-8")
    info = {"scan_s": res.scan_s, "motor_bound_s": res.motor_bound_s, "tissue_fraction": frac,
            "tiles": res.tiles, "pairs_registered_while_scanning": res.pairs_registered,
            "register_busy_s": res.register_busy_s, "focus": focus, "white_balance": list(white_balance)}
    done.write_text(json.dumps(info), encoding="utf-8")
    return info


# --- ours ---------------------------------------------------------------------------------------------------

def stitch_folder(folder: Path, *, workers: int = 2, reuse_pairs: bool = False):
    """Positions from the tiles on disk: every pair registered again (`reuse_pairs=False`, the work the peers
    do), or the pairs the scan registered while it ran plus the solve (what `retroscope stitch` does)."""
    from retroscope.acquisition.scan import load_pair_journal, load_scan, predicted_positions_px, read_tile
    from retroscope.imaging.flatfield import FlatFieldError, gain_from_tiles
    from retroscope.imaging.stitch import candidate_pairs, stitch_positions

    meta, recs = load_scan(folder)
    pred = predicted_positions_px(recs, meta["matrix"])
    shape = tuple(meta["tile_shape"])
    load = lambda i: read_tile(folder / "tiles" / recs[i].file)  # noqa: E731

    def flat_gain():
        try:
            return gain_from_tiles(load, len(recs), max_tiles=64, positions=pred)  # (the fill is the mosaic's)
        except FlatFieldError:
            return None

    t0 = time.perf_counter()
    known = load_pair_journal(folder, recs) if reuse_pairs else None
    have = {(p.i, p.j) for p in known or []}
    # the flat field is needed here only to register pairs (it is estimated anyway for the mosaic)
    gain = flat_gain() if any(c not in have for c in candidate_pairs(pred, shape)) else None
    al = stitch_positions(load, pred, shape, gain=gain, workers=workers, known=known)
    dt = time.perf_counter() - t0
    return al, recs, meta, gain if gain is not None else flat_gain(), dt


def _errors(positions: np.ndarray, truth: np.ndarray, mask=None) -> tuple[float, float]:
    from retroscope.imaging.stitch import position_errors

    e = position_errors(positions, truth)
    if mask is not None:
        e = e[mask]
    return (float(e.mean()), float(e.max())) if len(e) else (0.0, 0.0)


def wrong_placements(al, truth: np.ndarray, limit_px: float = 2.0) -> int:
    """Tiles more than `limit_px` from their true place within their group (each group registered among
    itself, its mean offset removed): a false match accepted shows here; a tile the stage places does not."""
    from retroscope.imaging.stitch import position_errors

    return int(sum((position_errors(al.positions[g], truth[g]) > limit_px).sum() for g in al.groups if len(g) > 1))


# --- peers ------------------------------------------------------------------------------------------------

def _peer_inputs(folder: Path, work: Path):
    from retroscope.acquisition.scan import load_scan, predicted_positions_px

    meta, recs = load_scan(folder)
    pred = predicted_positions_px(recs, meta["matrix"])
    return meta, recs, pred


def _mosaic_grid(recs, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tiles' rows and columns numbered the way the mosaic's y and x run (with a stage moving +x,
    p = −A·s runs the other way), for peers that place tiles on a grid of row and column numbers."""
    rows = np.array([r.row for r in recs])
    cols = np.array([r.col for r in recs])
    if np.corrcoef(cols, pred[:, 0])[0, 1] < 0:
        cols = cols.max() - cols
    if np.corrcoef(rows, pred[:, 1])[0, 1] < 0:
        rows = rows.max() - rows
    return rows, cols


OFS_CSM = [[0.0, 1.0], [1.0, 0.0]]


def peer_openflexure(folder: Path) -> dict:
    import cv2
    from retroscope.acquisition.scan import read_tile

    meta, recs, pred = _peer_inputs(folder, folder)
    work = Path(tempfile.mkdtemp(prefix="ofs-", dir=folder))
    names = []
    # whole-pixel stage positions in the file names (its overlap search reads them as pixels whatever the
    # matrix says), as (x, y) with the swap matrix [[0, 1], [1, 0]]: its pixel frame is (row, col)
    for rec, (x, y) in zip(recs, pred):
        name = f"img_{int(round(x))}_{int(round(y))}.png"
        cv2.imwrite(str(work / name), cv2.cvtColor(read_tile(folder / "tiles" / rec.file), cv2.COLOR_RGB2BGR),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
        names.append(name)
    from openflexure_stitching.pipeline import load_tile_and_stitch
    from openflexure_stitching.settings import (CorrelationSettings, LoadingSettings, OutputSettings,
                                                TilingSettings)

    t0 = time.perf_counter()
    out = load_tile_and_stitch(str(work), loading_settings=LoadingSettings(csm_matrix=OFS_CSM),
                               correlation_settings=CorrelationSettings(minimum_overlap=0.1),
                               tiling_settings=TilingSettings(),
                               output_settings=OutputSettings(output_dir=str(work), stitching_mode="return_positions"))
    dt = time.perf_counter() - t0
    shutil.rmtree(work, ignore_errors=True)  # 64 PNGs and its plots: not kept in the scan folder
    _, positions = out
    pos = np.array([positions[n] if n in positions else positions[os.path.splitext(n)[0]] for n in names], float)
    # openflexure returns (y, x)?  detect by correlation with the prediction
    if abs(np.corrcoef(pos[:, 0], pred[:, 0])[0, 1]) < abs(np.corrcoef(pos[:, 1], pred[:, 0])[0, 1]):
        pos = pos[:, ::-1]
    for k in range(2):  # its image frame may be flipped against ours: compare like with like
        if np.corrcoef(pos[:, k], pred[:, k])[0, 1] < 0:
            pos[:, k] = -pos[:, k]
    return {"positions": pos.tolist(), "stitch_s": dt}


M2_OVERLAP_DIFF_PCT = 20.0  # its search window around the stage guess, % of the tile (default 10: ±72 px in
# y, less than the reference stage's error across a snake reversal)
M2_NCC_THRESHOLD = 0.5  # its default; with mean-subtracted tiles good pairs score 0.7–0.97


def peer_m2stitch(folder: Path) -> dict:
    import cv2
    import m2stitch
    from retroscope.acquisition.scan import read_tile

    meta, recs, pred = _peer_inputs(folder, folder)
    t0 = time.perf_counter()
    imgs = []
    for rec in recs:
        g = cv2.cvtColor(read_tile(folder / "tiles" / rec.file), cv2.COLOR_RGB2GRAY).astype(np.float32)
        imgs.append(g - g.mean())
    imgs = np.array(imgs)
    # its grid model wants the "left" neighbour (col − 1) on the left and the "top" one (row − 1) above, in
    # the frame of the positions it is given
    rows, cols = _mosaic_grid(recs, pred)
    guess = pred - pred.min(axis=0)
    grid, _ = m2stitch.stitch_images(imgs, rows.tolist(), cols.tolist(), row_col_transpose=False,
                                     position_initial_guess=guess[:, ::-1],  # (y, x)
                                     overlap_diff_threshold=M2_OVERLAP_DIFF_PCT, ncc_threshold=M2_NCC_THRESHOLD)
    dt = time.perf_counter() - t0
    pos = np.stack([grid["x_pos"].to_numpy(float), grid["y_pos"].to_numpy(float)], axis=1)
    return {"positions": pos.tolist(), "stitch_s": dt}


ASHLAR_MAX_SHIFT_PX = 250.0  # its search around the nominal grid (default 15 µm): our stage's error and more


def peer_ashlar(folder: Path, timeout_s: float = 1800) -> dict:
    """ASHLAR in its own environment on the same tiles: grey tiles named by row and column (numbered the way
    the mosaic's x and y run, as for m2stitch), the nominal overlap and µm/px (bench/peers/ashlar_positions.py).
    The time counts ASHLAR's own reading and aligning, not our writing of its input."""
    import cv2
    from retroscope.acquisition.scan import read_tile

    py = peer_python("ashlar")
    if not py.exists():
        return {"error": f"{py} missing: run 'make bench-peers'"}
    meta, recs, pred = _peer_inputs(folder, folder)
    rows, cols = _mosaic_grid(recs, pred)
    work = Path(tempfile.mkdtemp(prefix="ashlar-", dir=folder))
    try:
        for rec, r, c in zip(recs, rows, cols):
            g = cv2.cvtColor(read_tile(folder / "tiles" / rec.file), cv2.COLOR_RGB2GRAY)
            cv2.imwrite(str(work / f"r{r:03d}_c{c:03d}.tif"), g)
        layout = {"overlap": float(meta["plan"]["overlap_pct"]) / 100.0, "um_per_px": float(meta["um_per_px"]),
                  "max_shift_um": ASHLAR_MAX_SHIFT_PX * float(meta["um_per_px"]),
                  "order": [[int(r), int(c)] for r, c in zip(rows, cols)]}
        (work / "layout.json").write_text(json.dumps(layout), encoding="utf-8")
        p = subprocess.run([str(py), str(Path(__file__).parent / "peers" / "ashlar_positions.py"), str(work)],
                           capture_output=True, text=True, timeout=timeout_s)
        if p.returncode != 0:
            return {"error": " | ".join((p.stderr or p.stdout).strip().splitlines()[-3:])}
        data = json.loads(p.stdout.strip().splitlines()[-1])
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    truth = np.array(json.loads((folder / "truth.json").read_text())["truth_px"])
    mean, mx = _errors(np.array(data["positions"]), truth)
    return {"mean_px": round(mean, 3), "max_px": round(mx, 3), "time_s": round(data["stitch_s"], 2)}


def run_peer(name: str, folder: Path, timeout_s: float = 1200) -> dict:
    """Run a peer in a subprocess; its positions compared with the truth here."""
    cmd = [sys.executable, "-m", "retroscope.bench.stitch", "peer", name, str(folder)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    if p.returncode != 0:
        tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
        return {"error": " | ".join(tail) or f"exit {p.returncode}"}
    data = json.loads(p.stdout.strip().splitlines()[-1])
    truth = np.array(json.loads((folder / "truth.json").read_text())["truth_px"])
    mean, mx = _errors(np.array(data["positions"]), truth)
    return {"mean_abs_error_px": round(mean, 3), "max_abs_error_px": round(mx, 3),
            "stitch_s": round(data["stitch_s"], 2)}


# --- the mosaic and memory ----------------------------------------------------------------------------------

def mosaic_child(folder: Path, out: Path) -> dict:
    """Stitch and write the pyramid (run in its own process to measure peak RSS)."""
    from retroscope.acquisition.scan import read_tile
    from retroscope.storage.mosaic import write_mosaic

    from retroscope.imaging.flatfield import shading_from_tiles

    al, recs, meta, _, stitch_s = stitch_folder(folder)
    t0 = time.perf_counter()
    load = lambda i: read_tile(folder / "tiles" / recs[i].file)  # noqa: E731
    gain, fill = shading_from_tiles(load, len(recs), max_tiles=64, positions=al.predicted)
    write_mosaic(out, load, al.positions, tuple(meta["tile_shape"]), um_per_px=meta["um_per_px"], gain=gain,
                 name=folder.name, objective=meta.get("objective"), fill=fill)
    mosaic_s = time.perf_counter() - t0
    return {"stitch_s": stitch_s, "mosaic_s": mosaic_s, "peak_rss_mb": peak_rss_mb()}


def peak_rss_mb() -> float:
    """Peak resident memory of this process, MB: VmHWM, the high-water mark of this process's own address
    space. (`getrusage(RUSAGE_SELF).ru_maxrss` survives execve on Linux: a child started from the benchmark
    reports the benchmark's own peak, 2.8 GB of simulator and in-memory mosaics, not its own.)"""
    import resource

    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:  # pragma: no cover - not Linux
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child(args: list[str], timeout_s: float = 3600) -> dict:
    p = subprocess.run([sys.executable, "-m", "retroscope.bench.stitch", *args], capture_output=True, text=True,
                       timeout=timeout_s)
    if p.returncode != 0:
        raise RuntimeError(f"{args[0]} failed: {(p.stderr or p.stdout).strip()[-800:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def truth_twin(folder: Path, recs, keep: list[int] | None = None) -> list[np.ndarray] | None:
    """The scan's tiles as the simulator's truth renders them (at each tile's true stage position, in focus,
    without shading, lamp colour or noise): blended at the same positions, the mosaic's specimen alone."""
    from retroscope.sim.config import load_sim_config
    from retroscope.sim.microscope import VirtualMicroscope

    truth = json.loads((folder / "truth.json").read_text(encoding="utf-8"))
    if "truth_stage_um" not in truth:  # a --work folder from an older run
        return None
    vm = VirtualMicroscope(load_sim_config(None), objective=OBJECTIVE)
    vm.tiles.disk_dir = specimen_cache(folder)
    stage = truth["truth_stage_um"]
    return [vm.truth_render(stage[k][0], stage[k][1], OBJECTIVE) for k in (keep if keep is not None else
                                                                          range(len(recs)))]


def seam_contrasts(folder: Path, al, recs, meta, gain) -> dict:
    """Seam contrast of the blended mosaic without and with the flat-field correction: measured against the
    truth twin (the specimen divided out), and plainly (the specimen's texture left in: its noise floor on an
    8×8 scan of tissue in focus is about 0.007)."""
    from retroscope.acquisition.scan import read_tile
    from retroscope.imaging.blend import render_mosaic, seam_contrast
    from retroscope.imaging.stitch import candidate_pairs

    shape = tuple(meta["tile_shape"])
    # at most the central 8×8 tiles: the measure holds whole mosaics in memory (a 20×20 scan's would be GBs)
    rows, cols = sorted({r.row for r in recs}), sorted({r.col for r in recs})
    r0, c0 = rows[max(0, (len(rows) - SEAM_BLOCK) // 2)], cols[max(0, (len(cols) - SEAM_BLOCK) // 2)]
    keep = [k for k, r in enumerate(recs) if r0 <= r.row < r0 + SEAM_BLOCK and c0 <= r.col < c0 + SEAM_BLOCK]
    recs = [recs[k] for k in keep]
    positions = np.asarray(al.positions)[keep]
    tiles = [read_tile(folder / "tiles" / r.file) for r in recs]
    pairs = candidate_pairs(positions, shape)
    twin = truth_twin(folder, recs, keep)
    ref = render_mosaic(twin, positions, shape)[0] if twin is not None else None
    out = {}
    for name, g in (("before", None), ("after", gain)):
        m, p = render_mosaic(tiles, positions, shape, gain=g)
        out[f"seam_contrast_plain_{name}"] = round(seam_contrast(m, p, shape, pairs), 4)
        out[f"seam_contrast_{name}"] = round(seam_contrast(m, p, shape, pairs, reference=ref), 4) \
            if ref is not None else out[f"seam_contrast_plain_{name}"]
        del m
    return out


def slide_quality(folder: Path, al, recs, meta) -> dict:
    """Colour (ΔE2000 against the truth twin), strips along the mosaic's edges and the flat field's residual
    shading, on the mosaic as `retroscope stitch` blends it (the flat field estimated from the tiles, the
    declared fill beyond the scanned area). At most SEAM_BLOCK × SEAM_BLOCK tiles from the top-left corner
    (the whole mosaic, all four edges, up to 8×8; its top and left edges beyond)."""
    from retroscope.acquisition.scan import read_tile
    from retroscope.bench.mosaic_quality import colour_metrics, coverage_mask, shading_residual, strip_metrics
    from retroscope.imaging.blend import render_mosaic, tile_weights
    from retroscope.imaging.flatfield import FlatFieldError, shading_from_tiles

    shape = tuple(meta["tile_shape"])
    load = lambda i: read_tile(folder / "tiles" / recs[i].file)  # noqa: E731
    t0 = time.perf_counter()
    try:
        gain, fill = shading_from_tiles(load, len(recs), max_tiles=64, positions=al.predicted)
    except FlatFieldError:
        gain, fill = None, (128, 128, 128)
    ours_s = time.perf_counter() - t0
    rows, cols = sorted({r.row for r in recs}), sorted({r.col for r in recs})
    whole = len(rows) <= SEAM_BLOCK and len(cols) <= SEAM_BLOCK
    keep = [k for k, r in enumerate(recs) if r.row in rows[:SEAM_BLOCK] and r.col in cols[:SEAM_BLOCK]]
    tiles = [load(k) for k in keep]
    twin = truth_twin(folder, recs, keep)
    if twin is None:
        return {}
    positions = np.asarray(al.positions)[keep]
    weight = tile_weights(np.asarray(al.registered)[keep])  # as `retroscope stitch` blends them
    m, p = render_mosaic(tiles, positions, shape, gain=gain, background=fill, weight=weight)
    t, _ = render_mosaic(twin, positions, shape, weight=weight)
    covered = coverage_mask(p, shape, (m.shape[1], m.shape[0]))
    # which mosaic edges the block holds: all four of a whole scan; else the ones at the first row/column
    # (the mosaic's frame runs with the stage's signs, so the block's own top/left may be the scan's bottom)
    if whole:
        sides = ("top", "bottom", "left", "right")
    else:
        allp, mine = np.asarray(al.positions), positions
        sides = ("left" if mine[:, 0].min() <= allp[:, 0].min() + 1 else "right",
                 "top" if mine[:, 1].min() <= allp[:, 1].min() + 1 else "bottom")
    colour = colour_metrics(m, t, covered)
    strips = strip_metrics(m, t, covered, p, shape, sides=sides)
    residual = shading_residual(tiles, twin, gain)
    del m, t
    flatfield = {"ours_residual": round(residual, 5), "ours_s": round(ours_s, 3),
                 "uncorrected_residual": round(shading_residual(tiles, twin, None), 5)}
    basic = peer_basicpy(folder)
    if "flat" in basic:
        flatfield.update(basic_residual=round(shading_residual(tiles, twin, 1.0 / basic["flat"]), 5),
                         basic_s=round(basic["basic_s"], 2))
    else:
        flatfield.update(basic_residual=None, basic_s=None, basic_error=basic["error"])
    return {"colour": colour, "strips": strips, "flatfield": flatfield, "background_fill_rgb": list(fill)}


REPO = Path(__file__).resolve().parents[3]  # src/retroscope/bench/ → the checkout (`make bench-peers`)


def peer_python(name: str) -> Path:
    """The interpreter of a peer that lives in its own environment (`make bench-peers` builds them; a peer's
    pins clash with ours): `RETROSCOPE_PEER_<NAME>` or `.venv-<name>` in the checkout."""
    env = os.environ.get(f"RETROSCOPE_PEER_{name.upper()}")
    return Path(env) if env else REPO / f".venv-{name}" / "bin" / "python"


def peer_basicpy(folder: Path, timeout_s: float = 1800) -> dict:
    """BaSiCPy's flat field of the scan's tiles, fitted in its own environment (bench/peers/basic_flatfield.py)."""
    py = peer_python("basicpy")
    if not py.exists():
        return {"error": f"{py} missing: run 'make bench-peers'"}
    out = Path(tempfile.mkdtemp(prefix="basic-", dir=folder)) / "flat.npy"
    try:
        p = subprocess.run([str(py), str(Path(__file__).parent / "peers" / "basic_flatfield.py"), str(folder),
                            str(out)], capture_output=True, text=True, timeout=timeout_s)
        if p.returncode != 0:
            return {"error": " | ".join((p.stderr or p.stdout).strip().splitlines()[-3:])}
        info = json.loads(p.stdout.strip().splitlines()[-1])
        return {"flat": np.load(out), "basic_s": info["basic_s"]}
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)


# --- the benchmark ------------------------------------------------------------------------------------------

def register_child(folder: Path) -> dict:
    """Every pair of the scan registered again from disk and the global solve, in a process of its own: its
    CPU time per tile (what registration while scanning must keep pace with) and its peak memory."""
    import resource

    al, recs, _, _, stitch_s = stitch_folder(folder, reuse_pairs=False)
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"tiles": len(recs), "stitch_s": stitch_s, "solve_s": al.solve_s, "cpu_s": ru.ru_utime + ru.ru_stime,
            "peak_rss_mb": peak_rss_mb(), "positions": np.asarray(al.positions).tolist(),
            "registered": np.asarray(al.registered).tolist(), "groups": al.groups, "stage_placed": len(al.stage_placed)}


def run_large(folder: Path, size: int, overlap: float, profiles: str = "calibrated") -> dict:
    """Variant `large`: a size × size scan at 10x on tissue; `solve_s` (the global solve with outlier
    rejection), `mosaic_s` (blending and the pyramid), `peak_rss_mb` (the larger of the registering and the
    mosaic processes) and `cpu_s_per_tile` (registration and solve, CPU seconds per tile)."""
    from retroscope.imaging.stitch import position_errors

    info = acquire("large", folder, size, size, overlap, profiles=profiles)
    reg = _child(["register", str(folder)])
    child = _child(["mosaic", str(folder), str(folder.parent / "large.ome.tif")])
    truth_file = json.loads((folder / "truth.json").read_text())
    truth = np.array(truth_file["truth_px"])
    defocus = np.abs(truth_file.get("defocus_um", [np.nan]))  # (scans kept from before it was recorded)
    positions = np.array(reg["positions"])
    mean, mx = _errors(positions, truth)
    registered = np.array(reg["registered"], bool)
    # the tiles tied to the main group apart: glass tiles without a pair sit where the stage put them, with its
    # error (a 20 × 20 scan: 31 tiles, up to 270 px), which says nothing about the registration
    reg_mean, reg_max = _errors(positions[registered], truth[registered])  # their own mean offset removed
    wrong = int(sum((position_errors(positions[g], truth[g]) > 2.0).sum() for g in reg["groups"] if len(g) > 1))
    return {"tiles": reg["tiles"], "grid": [size, size], "stage_travel_mm": list(LARGE_STAGE_TRAVEL_MM),
            "specimen_extent_mm": list(LARGE_SPECIMEN_EXTENT_MM),
            "differs_from_reference": ["stage.x.travel_um", "stage.y.travel_um", "specimen.extent_mm"],
            "solve_s": round(reg["solve_s"], 2), "mosaic_s": round(child["mosaic_s"], 2),
            "peak_rss_mb": round(max(reg["peak_rss_mb"], child["peak_rss_mb"]), 1),
            "cpu_s_per_tile": round(reg["cpu_s"] / max(reg["tiles"], 1), 3), "stitch_s": round(reg["stitch_s"], 2),
            "mean_abs_error_px": round(mean, 3), "max_abs_error_px": round(mx, 3),
            "registered": int(registered.sum()), "registered_mean_abs_error_px": round(reg_mean, 3),
            "registered_max_abs_error_px": round(reg_max, 3), "stage_placed": reg["stage_placed"],
            "wrong_placements": wrong, "scan_s": round(info["scan_s"], 1), "profiles": profiles,
            # the tiles' true distance from focus (DOF at 10x: 8.8 µm): a defocused tile has nothing to register
            "defocus_um_median": round(float(np.median(defocus)), 2),
            "defocus_um_p95": round(float(np.percentile(defocus, 95)), 2)}


def run_bench(rows: int = 8, cols: int = 8, overlap: float = 15.0, *, work: Path | None = None,
              peers: bool = True, progress=lambda f, m: None, focus: str = "auto", profiles: str = "truth",
              variants: tuple[str, ...] = ("reference", "rough", "sparse"), large: bool = False,
              large_size: int = 50) -> dict:
    """`profiles`: `calibrated`, `truth` or both comma separated (bench.profiles.by_profiles); the variant
    `large` (with `large`) runs once, with the first of them."""
    from retroscope.bench.profiles import by_profiles, parse_profiles

    modes = parse_profiles(profiles)
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="retroscope-bench-stitch-"))
    return by_profiles(modes, lambda mode: _run_bench(rows, cols, overlap, work, peers, progress, focus, mode,
                                                      list(variants), large and mode == modes[0], large_size))


def _run_bench(rows, cols, overlap, work, peers, progress, focus, mode, names, large, large_size) -> dict:
    variants = {}
    totals = {}
    for k, v in enumerate(names):
        folder = work / (v if mode == "truth" else f"{v}-{mode}")  # truth keeps the folders it always had
        progress(k / 3, f"{v} ({mode} profiles): scanning {rows}×{cols}")
        info = acquire(v, folder, rows, cols, overlap, focus=focus, profiles=mode)
        progress((k + 0.4) / 3, f"{v}: stitching")
        # the product's path: pairs registered while the scan ran, then the solve after it
        al, recs, meta, gain, after_scan_s = stitch_folder(folder, reuse_pairs=True)
        # every pair registered again from the tiles on disk: the same work as the peers, timed like theirs
        al_again, _, _, _, stitch_s = stitch_folder(folder, reuse_pairs=False)
        truth = np.array(json.loads((folder / "truth.json").read_text())["truth_px"])
        entry: dict = {"tiles": len(recs)}
        again = _errors(al_again.positions, truth)
        during = {"pairs_registered_while_scanning": info.get("pairs_registered_while_scanning", 0),
                  "pairs_reused": al.pairs_reused, "register_busy_s": round(info.get("register_busy_s", 0.0), 2),
                  "stitch_after_scan_s": round(after_scan_s, 2),
                  "registered_again": {"mean_abs_error_px": round(again[0], 3),
                                       "max_abs_error_px": round(again[1], 3)}}
        if v == "sparse":
            reg = al.registered
            mean, mx = _errors(al.positions, truth)
            entry.update({"unregistered": int((~reg).sum()),
                          "mean_abs_error_px": round(mean, 3), "max_abs_error_px": round(mx, 3),
                          "detached_groups": al.detached_groups,
                          "no_pair": int(len(recs) - sum(len(g) for g in al.groups)),
                          "wrong_placements": wrong_placements(al, truth),
                          "stage_placed": al.stage_placed})
            if (~reg).any():
                um, ux = _errors(al.positions, truth, ~reg)
                entry["unregistered_mean_error_px"] = round(um, 2)
                entry["unregistered_max_error_px"] = round(ux, 2)
            entry["tissue_fraction"] = round(info["tissue_fraction"], 3)
            entry.update(during)
        else:
            mean, mx = _errors(al.positions, truth)
            entry.update({"mean_abs_error_px": round(mean, 3), "max_abs_error_px": round(mx, 3),
                          "stitch_s": round(stitch_s, 2), **during})
            if peers:
                entry["peers"] = {}
                for j, peer in enumerate(("openflexure", "m2stitch")):
                    progress((k + 0.5 + 0.2 * j) / 3, f"{v}: peer {peer}")
                    entry["peers"][peer] = run_peer(peer, folder)
                progress((k + 0.7) / 3, f"{v}: peer ashlar")
                entry["peers"]["ashlar"] = peer_ashlar(folder)
        progress((k + 0.8) / 3, f"{v}: colour, strips, flat field")
        entry.update(slide_quality(folder, al, recs, meta))
        variants[v] = entry
        if v == "reference":
            totals["scan_s"] = round(info["scan_s"], 2)
            totals["motor_bound_s"] = round(info["motor_bound_s"], 2)
            progress((k + 0.9) / 3, "reference: seams and mosaic")
            totals.update(seam_contrasts(folder, al, recs, meta, gain))
            child = _child(["mosaic", str(folder), str(work / "reference.ome.tif")])
            totals["mosaic_s"] = round(child["mosaic_s"], 2)
            totals["peak_rss_mb"] = round(child["peak_rss_mb"], 1)
    if large:
        progress(0.95, f"large: scanning {large_size}×{large_size}")
        variants["large"] = run_large(work / "large", large_size, overlap, profiles=mode)
    progress(1.0, "done")
    return {"variants": variants, "mosaic_s": totals.get("mosaic_s"), "peak_rss_mb": totals.get("peak_rss_mb"),
            "scan_s": totals.get("scan_s"), "motor_bound_s": totals.get("motor_bound_s"),
            "seam_contrast_before": totals.get("seam_contrast_before"),
            "seam_contrast_after": totals.get("seam_contrast_after"),
            "seam_contrast_plain_before": totals.get("seam_contrast_plain_before"),
            "seam_contrast_plain_after": totals.get("seam_contrast_plain_after")}


def main(argv: list[str]) -> int:
    if len(argv) >= 3 and argv[0] == "peer":
        fn = {"openflexure": peer_openflexure, "m2stitch": peer_m2stitch}[argv[1]]
        print(json.dumps(fn(Path(argv[2]))))
        return 0
    if len(argv) >= 2 and argv[0] == "register":
        print(json.dumps(register_child(Path(argv[1]))))
        return 0
    if len(argv) >= 3 and argv[0] == "mosaic":
        print(json.dumps(mosaic_child(Path(argv[1]), Path(argv[2]))))
        return 0
    print("usage: python -m retroscope.bench.stitch peer NAME FOLDER | mosaic FOLDER OUT | register FOLDER",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
