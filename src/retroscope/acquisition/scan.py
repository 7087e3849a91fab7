"""Tile scanning: a plan of stage positions, acquired through the calibrated motion layer, kept on disk.

**Plans** (`ScanPlan`, pure data that round-trips through JSON): `rows × cols` around the current position,
a rectangle from two corners, a polygon (the grid over its bounding box, tiles whose field touches the
polygon), or a list of points (multi-point); overlap in % (1–90, as useq-schema); raster or snake order.
A useq-schema `MDASequence` with a grid plan (`GridRowsColumns`, `GridFromEdges`) and/or stage positions is
accepted by `plan_from_useq`. Tile steps come from the objective's calibrated µm/px and the camera↔stage
matrix `A`: the field of view in stage µm is `A⁻¹` applied to the frame size.

**Focus**: `none` (keep z), `every` (autofocus every `every_n` tiles), or `map` (autofocus at a few points
spread over the plan — `map_points` per side — learn the slide's surface from them and from the in-scan
refocuses, `FocusTracker`; the default for scans of more than 9 tiles). Autofocus is the autofocus job's own `run_autofocus`.

**Empty glass**: a tile whose texture (SD of the luma after removing the smooth shading) is below
`empty_sd` is marked `empty`; with `skip_empty` its neighbours are still taken but it is not kept.

**On disk** (a folder per scan): `scan.json` (plan, calibration, camera settings), `tiles/tile_NNNN.tif`
(each written atomically), `tiles.jsonl` (one line per finished tile: index, row, col, commanded and
measured stage µm, z, time, focus, empty). A scan that is started again on a folder with the same plan
resumes after the last finished tile (`resume=True`, the default); a different plan is refused.
`TileConfiguration.txt` (Fiji Grid/Collection stitching, ASHLAR) lists the tiles at their stage positions.

Bad input is refused before anything moves: an overlap outside 1–90 %, a plan crossing the soft limits, a
missing calibration (no µm/step, no `A` for the camera mode).
"""

from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, Field, field_validator, model_validator

from retroscope.atomic import disk_full_error, is_disk_full, write_bytes_atomic
from retroscope.jobs import Job, JobContext, JobParams, register_job
from retroscope.acquisition.snapshot import SnapshotStore

log = logging.getLogger(__name__)

SCAN_FORMAT = 1


class ScanError(ValueError):
    """A scan cannot be planned or started as asked; the message names the problem."""


MAX_TILES = 10_000  # a plan beyond this is refused before anything is planned (±1e300 vertices planned forever)
MAX_POLYGON_VERTICES = 1_000
MAP_POINT_TILES = 4  # an autofocus of the focus map costs about as much as this many tiles (moves, frames)
MAX_COORD_UM = 100_000.0  # 10 cm: beyond any stage's travel; the soft limits are checked before the first move


def _check_coords(points) -> None:
    for p in points:
        if not all(math.isfinite(c) and abs(c) <= MAX_COORD_UM for c in p):
            raise ValueError(f"coordinates must be finite and within ±{MAX_COORD_UM:g} µm (got {list(p)})")


def _check_tile_count(rows: int, cols: int) -> None:
    if rows * cols > MAX_TILES:
        raise ScanError(f"plan: {rows} × {cols} = {rows * cols} tiles, more than the maximum {MAX_TILES}; "
                        "scan a smaller area or use a lower magnification")


class ScanPlan(JobParams):
    kind: Literal["grid", "corners", "polygon", "points"] = "grid"
    rows: int = Field(3, ge=1, le=500)
    cols: int = Field(3, ge=1, le=500)
    center_um: tuple[float, float] | None = None  # grid: centre (default: the current position)
    corner1_um: tuple[float, float] | None = None  # corners: two opposite field centres
    corner2_um: tuple[float, float] | None = None
    polygon_um: list[tuple[float, float]] = Field(default_factory=list, max_length=MAX_POLYGON_VERTICES)
    points_um: list[tuple[float, float]] = Field(default_factory=list, max_length=MAX_TILES)  # multi-point centres
    overlap_pct: float = 15.0
    order: Literal["snake", "raster"] = "snake"

    @field_validator("center_um", "corner1_um", "corner2_um")
    @classmethod
    def _point(cls, v):
        if v is not None:
            _check_coords([v])
        return v

    @field_validator("polygon_um", "points_um")
    @classmethod
    def _points(cls, v):
        _check_coords(v)
        return v

    @field_validator("overlap_pct")
    @classmethod
    def _overlap(cls, v: float) -> float:
        if not (math.isfinite(v) and 1.0 <= v <= 90.0):
            raise ValueError(f"overlap_pct must be between 1 and 90 % (got {v})")
        return v

    @model_validator(mode="after")
    def _complete(self) -> "ScanPlan":
        if self.kind == "corners" and (self.corner1_um is None or self.corner2_um is None):
            raise ValueError("a 'corners' plan needs corner1_um and corner2_um")
        if self.kind == "polygon" and len(self.polygon_um) < 3:
            raise ValueError("a 'polygon' plan needs at least 3 vertices in polygon_um")
        if self.kind == "points" and not self.points_um:
            raise ValueError("a 'points' plan needs at least one point in points_um")
        if self.kind == "grid" and self.rows * self.cols > MAX_TILES:
            raise ValueError(f"a grid of {self.rows} × {self.cols} = {self.rows * self.cols} tiles is more than "
                             f"the maximum {MAX_TILES}")
        return self


class FocusPlan(JobParams):
    mode: Literal["auto", "none", "every", "map"] = "auto"  # auto: map for > 9 tiles, else none
    every_n: int = Field(1, ge=1, le=10_000)
    map_points: int = Field(3, ge=2, le=10)  # per side of the map's grid (at least)
    # a large area gets more map points, at most this far apart: a slide's focus bends (the reference's by
    # 0.5 µm/mm²), so far apart the next point is beyond an autofocus window from the last one found
    map_spacing_mm: float = Field(4.0, gt=0, le=100)
    # xy travel after which a map scan autofocuses on the next tile and corrects the map by what it found
    # (FocusTracker): the stage's z wanders with xy travel (parasitic coupling), which no map measured
    # beforehand can know; 0: never
    refocus_mm: float = Field(20.0, ge=0, le=10_000)


class ScanParams(JobParams):
    plan: ScanPlan = ScanPlan()
    out: Path
    objective: str = "10x"
    focus: FocusPlan = FocusPlan()
    empty_sd: float = Field(3.0, ge=0)  # DN
    skip_empty: bool = False
    resume: bool = True
    # register overlapping tile pairs on a worker thread while the stage moves on (journal: pairs.jsonl);
    # `retroscope stitch` then only solves the positions (and registers any pair the journal lacks)
    register_while_scanning: bool = True
    # first check the calibration (calibrate.check at the current position); out of tolerance, the scan stops
    # before its first tile and says what to recalibrate
    health_check: bool = False
    # calibration, given by the caller from the profiles (ScanJob reads them from the ProfileStore if None)
    um_per_step: tuple[float, float, float] | None = None
    matrix: list[list[float]] | None = None  # A (px per µm) for the camera mode in use
    config_dir: Path | None = None
    # also store an overview (tiles placed at their stage positions, downsampled) in the capture library, so the
    # scan shows in the gallery; the tiles stay in `out` for stitching
    store: SnapshotStore | None = None

    @field_validator("out")
    @classmethod
    def _abs(cls, v: Path) -> Path:
        return v.expanduser().absolute()


class TileRecord(BaseModel):
    index: int
    row: int
    col: int
    file: str
    commanded_um: tuple[float, float, float]
    measured_um: tuple[float, float, float]  # the motion layer's estimate after the move
    time_s: float
    focus_z_um: float | None = None
    texture_sd: float = 0.0
    empty: bool = False
    kept: bool = True
    # where the tile was, solved from the pairs registered while scanning, in the scan's frame (None: not
    # solved); measured_um stays the open-loop estimate, the stage model's prediction registration starts from
    solved_um: tuple[float, float] | None = None

    @property
    def stage_um(self) -> tuple[float, float]:
        """The tile's stage x, y as the instrument best knows it: solved where the scan solved it, else measured."""
        return self.solved_um if self.solved_um is not None else (self.measured_um[0], self.measured_um[1])


class ScanResult(BaseModel):
    out: Path
    tiles: int
    acquired: int  # this run
    resumed_from: int  # tiles already on disk when this run started
    empty: list[int]
    scan_s: float  # on the instrument's clock
    motor_bound_s: float  # Σ (moves + exposures)
    tile_shape: tuple[int, int]
    pairs_registered: int = 0  # pairs registered during the scan (journal pairs.jsonl)
    register_busy_s: float = 0.0  # wall time the registration worker spent on them
    capture_id: str | None = None  # the overview's catalog id when stored


# --- planning ---------------------------------------------------------------------------------------------

def field_of_view_um(matrix: np.ndarray, width: int, height: int) -> tuple[float, float]:
    """The field's length in stage µm along x and along y through its centre: the longest stage move along each
    axis that stays in the frame (A: px per µm). A neighbour stepped by less overlaps, however the camera is
    turned or flipped (the larger projected extent it took before left gaps between columns near ±90°)."""
    a = np.abs(np.asarray(matrix, float))
    with np.errstate(divide="ignore"):
        fx = min(width / a[0, 0], height / a[1, 0])
        fy = min(width / a[0, 1], height / a[1, 1])
    return float(fx), float(fy)


def to_useq(plan: ScanPlan, fov_um: tuple[float, float]):
    """The plan as useq-schema data: a grid plan (GridRowsColumns, GridFromEdges, GridFromPolygon) for the field
    size, or the positions of a multi-point plan. useq's y axis points up (row 0 at the top); ours points down
    (row 0 at the smallest y), so the grid is given in the mirrored frame y' = −y (see `plan_positions`)."""
    import useq

    mode = "row_wise_snake" if plan.order == "snake" else "row_wise"
    grid = {"overlap": plan.overlap_pct, "fov_width": fov_um[0], "fov_height": fov_um[1], "mode": mode}
    if plan.kind == "points":
        return [useq.AbsolutePosition(x=float(x), y=float(y)) for x, y in plan.points_um]
    if plan.kind == "grid":
        return useq.GridRowsColumns(rows=plan.rows, columns=plan.cols, relative_to="center", **grid)
    if plan.kind == "corners":  # two opposite field centres → the edges of the area the fields cover
        (x1, y1), (x2, y2) = plan.corner1_um, plan.corner2_um  # type: ignore[misc]
        hw, hh = fov_um[0] / 2, fov_um[1] / 2
        return useq.GridFromEdges(left=min(x1, x2) - hw, right=max(x1, x2) + hw, top=-min(y1, y2) + hh,
                                  bottom=-max(y1, y2) - hh, **grid)
    try:
        return useq.GridFromPolygon(vertices=[(float(x), -float(y)) for x, y in plan.polygon_um], **grid)
    except ValueError as exc:
        raise ScanError("plan: polygon_um must be a simple polygon (its edges may not cross): "
                        f"{str(exc).splitlines()[-1].strip()}") from None


def _check_area(plan: ScanPlan, fov_um: tuple[float, float]) -> None:
    """Refuse an area of more than MAX_TILES fields before useq plans it (its planning is not cancellable)."""
    if plan.kind == "grid":
        _check_tile_count(plan.rows, plan.cols)
    elif plan.kind in ("corners", "polygon"):
        pts = np.asarray([plan.corner1_um, plan.corner2_um] if plan.kind == "corners" else plan.polygon_um, float)
        f = 1.0 - plan.overlap_pct / 100.0
        (xa, ya), (xb, yb) = pts.min(axis=0), pts.max(axis=0)
        nc = max(1, int(math.ceil((xb - xa) / (fov_um[0] * f) - 1e-9)) + 1)
        nr = max(1, int(math.ceil((yb - ya) / (fov_um[1] * f) - 1e-9)) + 1)
        _check_tile_count(nr, nc)


AXIS_SNAP_DEG = 3.0  # a camera turned less than this off the stage axes scans along them: a row is one motor's move


def turned_off_axes(matrix: np.ndarray) -> bool:
    """Whether the image's axes lie more than AXIS_SNAP_DEG off the stage's (either way, flips aside)."""
    inv = np.linalg.inv(np.asarray(matrix, float))
    off = [abs((math.degrees(math.atan2(v[1], v[0])) + 45.0) % 90.0 - 45.0) for v in inv.T]
    return max(off) > AXIS_SNAP_DEG


def _plan_along_image(plan: ScanPlan, image: tuple[np.ndarray, int, int], current_um: tuple[float, float]
                      ) -> list[tuple[int, int, float, float]]:
    """The plan laid out in the mosaic's frame (px, rows and columns along the image's axes) and brought back to
    stage µm. Turned 20-25° (bench generalize: cameras at 156° and −161°), a grid along the stage axes left
    neighbours overlapping only at a corner and 12 of 16 tiles unregistered."""
    a, width, height = image
    m = -np.asarray(a, float)  # a tile's mosaic origin per stage µm
    to_px = lambda p: tuple(float(v) for v in m @ np.asarray(p, float))  # noqa: E731
    if plan.kind == "grid":
        centre = plan.center_um if plan.center_um is not None else current_um
        in_px = plan.model_copy(update={"center_um": to_px(centre)})
    elif plan.kind == "corners":  # the area the corner fields cover, as today's edges, then a polygon in px
        fx, fy = field_of_view_um(a, width, height)
        (x1, y1), (x2, y2) = plan.corner1_um, plan.corner2_um  # type: ignore[misc]
        lo_x, hi_x, lo_y, hi_y = min(x1, x2) - fx / 2, max(x1, x2) + fx / 2, min(y1, y2) - fy / 2, max(y1, y2) + fy / 2
        rect = [(lo_x, lo_y), (hi_x, lo_y), (hi_x, hi_y), (lo_x, hi_y)]
        in_px = plan.model_copy(update={"kind": "polygon", "polygon_um": [to_px(v) for v in rect]})
    else:
        in_px = plan.model_copy(update={"polygon_um": [to_px(v) for v in plan.polygon_um]})
    back = np.linalg.inv(m)
    return [(r, c, *(float(v) for v in back @ np.array([x, y])))
            for r, c, x, y in plan_positions(in_px, (float(width), float(height)))]


def plan_positions(plan: ScanPlan, fov_um: tuple[float, float], current_um: tuple[float, float] = (0.0, 0.0),
                   image: tuple[np.ndarray, int, int] | None = None) -> list[tuple[int, int, float, float]]:
    """(row, col, x_um, y_um) of every field centre in acquisition order, planned by useq-schema. With `image`
    (the camera↔stage matrix and the frame's size) and a camera turned off the stage axes, the rows and columns
    follow the image's axes."""
    if plan.kind == "points":
        return [(0, k, float(x), float(y)) for k, (x, y) in enumerate(plan.points_um)]
    if image is not None and turned_off_axes(image[0]):
        return _plan_along_image(plan, image, current_um)
    _check_area(plan, fov_um)
    grid = to_useq(plan, fov_um)
    if plan.kind == "grid":  # relative to the centre: around the given one or the current position
        cx, cy = plan.center_um if plan.center_um is not None else current_um
        return [(p.grid_row, p.grid_col, cx + (p.x or 0.0), cy - (p.y or 0.0)) for p in grid]
    return [(p.grid_row, p.grid_col, p.x or 0.0, -(p.y or 0.0)) for p in grid]


def plan_from_useq(seq, objective: str = "10x") -> ScanPlan:
    """A ScanPlan from a useq-schema MDASequence (its grid plan and/or stage positions)."""
    gp = getattr(seq, "grid_plan", None)
    positions = list(getattr(seq, "stage_positions", []) or [])
    if gp is not None:
        overlap = gp.overlap[0] if isinstance(gp.overlap, (tuple, list)) else gp.overlap
        order = "snake" if "snake" in str(getattr(gp, "mode", "row_wise_snake")) else "raster"
        name = type(gp).__name__
        if name == "GridRowsColumns":
            centre = (positions[0].x, positions[0].y) if positions and positions[0].x is not None else None
            return ScanPlan(kind="grid", rows=gp.rows, cols=gp.columns, center_um=centre,
                            overlap_pct=float(overlap) or 15.0, order=order)
        if name == "GridFromEdges":
            return ScanPlan(kind="corners", corner1_um=(gp.left, gp.top), corner2_um=(gp.right, gp.bottom),
                            overlap_pct=float(overlap) or 15.0, order=order)
        raise ScanError(f"useq grid plan {name} is not supported (use GridRowsColumns or GridFromEdges)")
    if positions:
        return ScanPlan(kind="points", points_um=[(p.x, p.y) for p in positions])
    raise ScanError("the MDASequence has neither a grid plan nor stage positions")


def check_limits(positions: list[tuple[int, int, float, float]], limits, fov_um=(0.0, 0.0)) -> None:
    lo_x, hi_x = limits.x_um
    lo_y, hi_y = limits.y_um
    for r, c, x, y in positions:
        if not (lo_x <= x <= hi_x and lo_y <= y <= hi_y):
            raise ScanError(f"plan: tile (row {r}, col {c}) at ({x:.0f}, {y:.0f}) µm is outside the soft limits "
                            f"x_um = [{lo_x:g}, {hi_x:g}], y_um = [{lo_y:g}, {hi_y:g}]; nothing was moved")


def texture_sd(image: np.ndarray) -> float:
    """SD of the luma after removing the smooth shading (empty glass: only noise)."""
    from retroscope.imaging.focus import texture_highpass

    return float(texture_highpass(image).std())


MAX_MAP_SIDE = 16  # map points per side at most (256 autofocus runs)


def focus_map_grid(xs, ys, focus: FocusPlan) -> list[tuple[float, float]]:
    """The map's points: a grid over the tiles' centres, `map_points` per side or more, so that neighbours are
    at most `map_spacing_mm` apart."""
    spacing = focus.map_spacing_mm * 1000

    def side(v) -> np.ndarray:
        span = float(np.ptp(v))
        n = min(MAX_MAP_SIDE, max(focus.map_points, math.ceil(span / spacing) + 1))
        return np.unique(np.linspace(float(np.min(v)), float(np.max(v)), n))

    return [(float(gx), float(gy)) for gy in side(ys) for gx in side(xs)]


def predict_focus_z(found: list[tuple[float, float, float]], x: float, y: float, reach_um: float) -> float:
    """z at (x, y) from the focus points found so far within `reach_um`: the quadric through them where they
    determine one (a slide bends), else their plane, else the nearest point's z."""
    p = np.asarray(found, float)
    d = np.hypot(p[:, 0] - x, p[:, 1] - y)
    near = p[d <= reach_um]
    u, v = (near[:, 0] - x) / 1000, (near[:, 1] - y) / 1000
    for terms in ([np.ones(len(near)), u, v, u * u, u * v, v * v], [np.ones(len(near)), u, v]):
        a = np.stack(terms, axis=1)
        if len(near) >= len(terms) + 1 and np.linalg.matrix_rank(a) == len(terms):
            coef, *_ = np.linalg.lstsq(a, near[:, 2], rcond=None)
            return float(coef[0])
    return float(p[np.argmin(d), 2])


def walk_focus_map(points: list[tuple[float, float]], start_xyz: tuple[float, float, float], focus_at,
                   reach_um: float, on_point=lambda n: None) -> list[tuple[float, float, float]]:
    """Autofocus at every map point, outwards from where the stage is (in focus), ring by ring: each point's
    autofocus starts at the z that the points found nearer the start predict there, so the search stays
    within its window however far the slide's focus bends across the area. `focus_at(x, y, z_start)`
    returns the focus z or None (glass: that point is left out)."""
    pts = np.asarray(points, float)
    order = np.argsort(np.hypot(pts[:, 0] - start_xyz[0], pts[:, 1] - start_xyz[1]), kind="stable")
    found: list[tuple[float, float, float]] = []
    for n, k in enumerate(order):
        on_point(n)
        gx, gy = float(pts[k, 0]), float(pts[k, 1])
        z0 = predict_focus_z(found, gx, gy, reach_um) if found else start_xyz[2]
        z = focus_at(gx, gy, z0)
        if z is not None:
            found.append((gx, gy, z))
    return found


class FocusTracker:
    """The slide's focus z(x, y) as the scan goes: a quadric whose coefficients a Kalman filter learns from the
    focus map's points and then from every in-scan autofocus. The stage's z wanders with every xy move
    (parasitic coupling), so each point was measured in a frame that had wandered since the one before: the
    filter lets the constant random-walk by ±Z_WANDER_UM_PER_MM per mm of each move and the tilt by
    ±SLOPE_WANDER per mm of travel, so old points count less for the offset and the local tilt than recent ones
    but all of them shape the surface. One quadric fitted to the map and a plane through the last refocuses
    (the tracker before) left a 50 × 50 scan at 10x 2.7 / 8.8 µm out of focus (median / p95; the DOF is 8.8):
    the map's points had wandered by up to 20 µm while it was walked, and its quadric was off by that at the
    scan's x edges; on the same scan's journal this filter gives 1.0 / 3.8 µm."""

    Z_WANDER_UM_PER_MM = 0.5  # a printed stage's z wanders by about this per mm of a move, either way
    SLOPE_WANDER = 0.05  # µm/mm of tilt per mm of travel
    MAP_NOISE_UM = 3.0  # a map point: its autofocus and the wander while the map was walked
    NOISE_UM = 1.5  # an in-scan autofocus's error
    PRIOR_SD = (1e3, 10.0, 10.0, 1.0, 1.0, 1.0)  # µm, µm/mm, µm/mm²: loose, but a 2 × 2 map stays a plane
    LEARN = 3  # refocuses taken at a quarter of the distance first: the map's tilt is learnt in the first row

    def __init__(self, map_points: list[tuple[float, float, float]]):
        pts = np.asarray(map_points, float)
        self.centre = pts[:, :2].mean(axis=0)
        self.coef = np.zeros(6)
        self.cov = np.diag(np.square(self.PRIOR_SD))
        self.points: list[tuple[float, float, float]] = []  # (x, y, z) of each in-scan autofocus
        self._wander = np.zeros(6)  # the variance the moves since the last point added
        here = None
        for x, y, z in pts:  # in the order they were measured (the walk outwards)
            if here is not None:
                self.travelled(math.hypot(x - here[0], y - here[1]))
            self._update(x, y, z, self.MAP_NOISE_UM)
            here = (x, y)

    def _terms(self, x: float, y: float) -> np.ndarray:
        u, v = (x - self.centre[0]) / 1000, (y - self.centre[1]) / 1000
        return np.array([1.0, u, v, u * u, u * v, v * v])

    def travelled(self, move_um: float) -> None:
        """One xy move of this length (µm): the frame the next point is measured in has wandered."""
        mm = move_um / 1000
        self._wander += np.square([self.Z_WANDER_UM_PER_MM * mm, self.SLOPE_WANDER * mm, self.SLOPE_WANDER * mm,
                                   0.0, 0.0, 0.0])

    def _update(self, x: float, y: float, z: float, noise_um: float) -> None:
        self.cov = self.cov + np.diag(self._wander)
        self._wander[:] = 0.0
        h = self._terms(x, y)
        gain = self.cov @ h / (h @ self.cov @ h + noise_um ** 2)
        self.coef = self.coef + gain * (z - h @ self.coef)
        self.cov = self.cov - np.outer(gain, h @ self.cov)

    def refocus_after_um(self, refocus_um: float) -> float:
        """The xy travel after which the next refocus is due."""
        return refocus_um if len(self.points) >= self.LEARN else refocus_um / 4

    def refocus_due(self, travel_um: float, refocus_um: float) -> bool:
        return travel_um >= self.refocus_after_um(refocus_um)

    def refocused(self, x: float, y: float, z: float) -> None:
        self.points.append((x, y, z))
        self._update(x, y, z, self.NOISE_UM)

    def z(self, x: float, y: float) -> float:
        return float(self._terms(x, y) @ self.coef)


# --- files ------------------------------------------------------------------------------------------------

def write_tile(path: Path, image: np.ndarray) -> None:
    import tifffile

    from retroscope.atomic import atomic_file

    with atomic_file(path) as f:  # the temp file goes on any failure (a full disk left a 2 MB one for good)
        tifffile.imwrite(f, image, photometric="rgb")


def read_tile(path: Path) -> np.ndarray:
    import tifffile

    return tifffile.imread(path)


def load_scan(folder: Path) -> tuple[dict, list[TileRecord]]:
    folder = Path(folder)
    meta_path = folder / "scan.json"
    if not meta_path.exists():
        raise ScanError(f"{folder}: not a scan folder (no scan.json)")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    records: list[TileRecord] = []
    lines = folder / "tiles.jsonl"
    if lines.exists():
        for line in lines.read_text(encoding="utf-8").splitlines():
            if not line.strip():
                continue
            try:
                rec = TileRecord.model_validate_json(line)
            except ValueError:
                continue  # a line cut by a crash: that tile is taken again
            if (folder / "tiles" / rec.file).exists():
                records.append(rec)
    return meta, records


def write_tile_configuration(folder: Path, records: list[TileRecord], positions_px: np.ndarray,
                             name: str = "TileConfiguration.txt") -> Path:
    """Fiji (Grid/Collection stitching) / ASHLAR tile configuration: file; ; (x, y) in pixels."""
    lines = ["# Define the number of dimensions we are working on", "dim = 2", "",
             "# Define the image coordinates"]
    for rec, (x, y) in zip(records, positions_px):
        lines.append(f"tiles/{rec.file}; ; ({x:.3f}, {y:.3f})")
    path = Path(folder) / name
    tmp = path.with_name(f".{name}.tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def predicted_positions_px(records: list[TileRecord], matrix) -> np.ndarray:
    """Tile origins in mosaic px from the measured stage positions: p = −A·s (the stage model's prediction)."""
    a = np.asarray(matrix, float)
    s = np.array([r.measured_um[:2] for r in records], float)
    return -(s @ a.T)


def known_positions_px(records: list[TileRecord], matrix) -> np.ndarray:
    """Tile origins in mosaic px where the instrument best knows the tiles were (`TileRecord.stage_um`)."""
    a = np.asarray(matrix, float)
    return -(np.array([r.stage_um for r in records], float) @ a.T)


# --- acquisition ------------------------------------------------------------------------------------------

def run_scan(motion, camera, params: ScanParams, *, clock=None, progress=lambda f, m, d=None: None,
             check_cancelled=lambda: None, dof_um: float | None = None) -> ScanResult:
    """Acquire (or resume) a scan. `motion` is a `retroscope.motion.Motion`; `camera` the Camera."""
    out = Path(params.out)
    if params.matrix is None:
        raise ScanError(f"objective {params.objective!r}: no camera↔stage matrix (run 'retroscope calibrate "
                        f"camera-stage --objective {params.objective}' first); nothing was moved")
    a = np.asarray(params.matrix, float)
    if a.shape != (2, 2) or not np.all(np.isfinite(a)) or abs(np.linalg.det(a)) < 1e-9:
        raise ScanError(f"matrix: must be a finite, invertible 2×2 matrix (got {params.matrix})")
    width, height = camera.resolution
    fov = field_of_view_um(a, width, height)
    x0, y0, z0 = motion.position_um()
    plan = plan_positions(params.plan, fov, (x0, y0), (a, width, height))
    check_limits(plan, motion.profile.limits, fov)
    focus_mode = params.focus.mode
    if focus_mode == "auto":
        focus_mode = "map" if len(plan) > 9 else "none"

    meta = {"format": SCAN_FORMAT, "plan": params.plan.model_dump(mode="json"), "objective": params.objective,
            "matrix": a.tolist(), "tile_shape": [height, width], "um_per_px": float(1 / np.sqrt(abs(np.linalg.det(a)))),
            "camera": {"exposure_ms": camera.settings.exposure_ms, "gain": camera.settings.gain,
                       "mode": camera.mode.name}, "focus": params.focus.model_dump(mode="json"),
            "tiles": len(plan)}
    (out / "tiles").mkdir(parents=True, exist_ok=True)
    done: dict[int, TileRecord] = {}
    if (out / "scan.json").exists():
        old, records = load_scan(out)
        if old.get("plan") != meta["plan"] or old.get("tiles") != meta["tiles"]:
            if not params.resume:
                raise ScanError(f"{out} holds another scan; choose an empty folder")
            raise ScanError(f"{out} holds a scan with another plan; it cannot be resumed with this one")
        if not params.resume:
            raise ScanError(f"{out} already holds this scan; pass resume to continue it")
        done = {r.index: r for r in records}
        meta = {**meta, "plan_origin_um": old.get("plan_origin_um", [x0, y0])}
        if "plan_origin_um" in old and params.plan.kind == "grid" and params.plan.center_um is None:
            plan = plan_positions(params.plan, fov, tuple(old["plan_origin_um"]), (a, width, height))
    else:
        meta["plan_origin_um"] = [x0, y0]

    def write_meta() -> None:  # whole or not at all: a resume reads it
        tmp = out / ".scan.json.tmp"
        tmp.write_text(json.dumps(meta, indent=1), encoding="utf-8")
        os.replace(tmp, out / "scan.json")

    write_meta()

    now = (clock.now if clock is not None else __import__("time").monotonic)
    t_start = now()
    motor = [0.0]
    exposure_s = camera.settings.exposure_ms / 1000.0

    def timed_move(**kw):
        t = now()
        motion.move_to_um(**kw)
        motor[0] += now() - t

    def snap():
        t = now()
        frame = camera.snap()
        motor[0] += min(exposure_s, now() - t)  # the exposure itself is motor-bound work; waiting for a frame is not
        return frame

    # focus
    map_points: list[tuple[float, float, float]] = []
    af_points: list[tuple[float, float, float]] = []
    if focus_mode in ("map", "every"):
        try:
            from retroscope.acquisition.autofocus import (AutofocusError, AutofocusParams, MotionFocusAxis,
                                                          run_autofocus)
        except ImportError as exc:  # pragma: no cover - the autofocus module ships with the package
            raise ScanError(f"focus {focus_mode!r} needs autofocus ({exc})") from None
        axis = MotionFocusAxis(motion)
        dof = dof_um if dof_um is not None else 10.0

        def autofocus_here() -> float | None:
            t, before = now(), motor[0]
            try:
                res = run_autofocus(axis, snap, dof, AutofocusParams(), check_cancelled=check_cancelled)
            except AutofocusError:
                return None  # a flat curve (glass): the tile keeps the map's or the current z
            finally:  # autofocus is moves, settles and exposures: all of it motor-bound
                motor[0] = before + (now() - t)
            return res.z_um if res.confidence >= 0.3 else None

    # the focus map's share of the progress bar: an autofocus costs about as much as MAP_POINT_TILES tiles
    mapping = focus_mode == "map" and len(done) < len(plan)
    grid_points = focus_map_grid([p[2] for p in plan], [p[3] for p in plan], params.focus) if mapping else []
    n_map = len(grid_points)
    map_share = n_map * MAP_POINT_TILES / (n_map * MAP_POINT_TILES + len(plan)) if n_map else 0.0
    if n_map:
        def map_point(n: int) -> None:
            check_cancelled()
            progress(map_share * n / n_map, f"focus map: point {n + 1} of {n_map}")

        def focus_at(gx: float, gy: float, z_start: float) -> float | None:
            timed_move(x_um=gx, y_um=gy, z_um=z_start)
            return autofocus_here()

        af_points = walk_focus_map(grid_points, motion.position_um(), focus_at,
                                   reach_um=4 * params.focus.map_spacing_mm * 1000, on_point=map_point)
        map_points = af_points
        meta["focus_map_points"] = af_points
        write_meta()

    # take up the backlash before the first tile: approach it from below on x and y by more than the
    # backlash, so the slack state is known (and the same as for the moves that follow)
    todo = [p for k, p in enumerate(plan) if k not in done]
    if todo:
        _, _, fx, fy = todo[0]
        tx = 2 * motion.profile.x.backlash_steps * motion.profile.x.um_per_step + 20.0
        ty = 2 * motion.profile.y.backlash_steps * motion.profile.y.um_per_step + 20.0
        try:
            timed_move(x_um=fx - tx, y_um=fy - ty)
        except ValueError as exc:
            raise ScanError(f"plan: the backlash take-up before the first tile is refused: {exc}") from None
    records = dict(done)
    acquired = 0
    # the map corrected by the in-scan autofocuses (see FocusPlan.refocus_mm)
    tracker = FocusTracker(map_points) if map_points else None
    # the first tile refocuses too: the map's last point was measured far away and the z has wandered since
    refocus_um = params.focus.refocus_mm * 1000
    travel = refocus_um
    journal = PairJournal(out, plan, done, a, (height, width)) if params.register_while_scanning else None
    try:
        with open(out / "tiles.jsonl", "a", encoding="utf-8") as lines:
            for index, (r, c, x, y) in enumerate(plan):
                if index in done:
                    continue
                check_cancelled()
                here = motion.position_um()
                move_um = math.hypot(x - here[0], y - here[1])
                travel += move_um
                if tracker is not None:
                    tracker.travelled(move_um)
                z = here[2] if tracker is None else tracker.z(x, y)
                timed_move(x_um=x, y_um=y, z_um=z)
                focus_z = None
                if focus_mode == "every" and acquired % params.focus.every_n == 0:
                    focus_z = autofocus_here()
                elif tracker is not None and refocus_um and tracker.refocus_due(travel, refocus_um):
                    focus_z = autofocus_here()
                    if focus_z is not None:
                        tracker.refocused(x, y, focus_z)
                        travel = 0.0
                    else:  # glass here: try again a quarter of the way on
                        travel = 0.75 * tracker.refocus_after_um(refocus_um)
                frame = snap()
                image = frame.image
                sd = texture_sd(image)
                empty = sd < params.empty_sd
                kept = not (empty and params.skip_empty)
                name = f"tile_{index:04d}.tif"
                rec = TileRecord(index=index, row=r, col=c, file=name, commanded_um=(x, y, z),
                                 measured_um=tuple(motion.position_um()), time_s=frame.timestamp_s,
                                 focus_z_um=focus_z, texture_sd=sd, empty=empty, kept=kept)
                if kept:
                    if journal is not None:  # registered on the worker while the stage moves on
                        journal.add(rec, image)
                    try:
                        write_tile(out / "tiles" / name, image)
                        lines.write(rec.model_dump_json() + "\n")
                        lines.flush()
                        os.fsync(lines.fileno())
                    except OSError as exc:
                        if not is_disk_full(exc):
                            raise
                        k = len(records) + 1
                        raise disk_full_error(out / "tiles" / name, exc, f"tile {k} of {len(plan)} not stored; "
                                              f"the {k - 1} before it are kept") from exc
                records[index] = rec
                acquired += 1
                progress(map_share + (1 - map_share) * len(records) / len(plan),
                         f"tile {len(records)}/{len(plan)}",
                         {"index": index, "row": r, "col": c, "empty": empty})
        if journal is not None:
            journal.finish()
            _store_the_registration(out, a, (width, height))
    finally:
        if journal is not None:
            journal.close()
    kept_recs = [records[i] for i in sorted(records) if records[i].kept]
    write_tile_configuration(out, kept_recs, predicted_positions_px(kept_recs, a))
    return ScanResult(out=out, tiles=len(plan), acquired=acquired, resumed_from=len(done),
                      empty=[i for i, rr in sorted(records.items()) if rr.empty], scan_s=now() - t_start,
                      motor_bound_s=motor[0], tile_shape=(height, width),
                      pairs_registered=journal.written if journal is not None else 0,
                      register_busy_s=round(journal.busy_s, 3) if journal is not None else 0.0)


def implausible_move(solved_um: np.ndarray, measured_um: np.ndarray, field_um: tuple[float, float]
                     ) -> tuple[int, tuple[float, float]] | None:
    """The first tile (in the order taken) that a solve moves, against the tile before it, by more than half
    a field plus 5 % of the move between them (µm, per axis), and by how much; None when every move is
    plausible. The stage's wander adds up over a scan, one move's error does not reach that."""
    solved_um, measured_um = np.asarray(solved_um, float), np.asarray(measured_um, float)
    if not np.all(np.isfinite(solved_um)):
        return (int(np.flatnonzero(~np.isfinite(solved_um).all(axis=1))[0]), (math.nan, math.nan))
    jump = np.abs(np.diff(solved_um - measured_um, axis=0))
    limit = np.asarray(field_um, float) / 2 + 0.05 * np.abs(np.diff(measured_um, axis=0))
    over = np.flatnonzero((jump > limit).any(axis=1))
    return None if not len(over) else (int(over[0]) + 1, (float(jump[over[0], 0]), float(jump[over[0], 1])))


def _store_the_registration(out: Path, a: np.ndarray, tile_wh: tuple[int, int]) -> None:
    """The open-loop stage wanders by its scale noise (2 % of every move on the reference: 150–250 µm over a
    5×5 scan at 4x, measured through the API), so the tiles' measured positions do not say where they were
    relative to each other; the pairs registered while scanning do. The tiles' solved positions are stored in
    the scan's frame (the solve is anchored to the mean of the measured positions), and the overview, the mosaic
    and re-localization place the tiles by them. The stage's estimate is not moved here: re-localization on the
    scan brings it into that frame where it matters ("go to" on a scan). The wander adds up over a scan (the
    50 × 50 large scan: tiles truly 1.4 mm from where the stage measured them), but no one move errs by half a
    field plus 5 % of its length: a solve in which two tiles taken one after the other moved apart by more
    (a false match, a broken solve) is not stored."""
    from retroscope.imaging.stitch import solve_positions

    _, recs = load_scan(out)
    recs = [r for r in recs if r.kept]
    pairs = load_pair_journal(out, recs)
    if not pairs:
        return
    al = solve_positions(predicted_positions_px(recs, a), pairs)
    solved_um = -(al.positions @ np.linalg.inv(a).T)  # tile origins are −A·s
    measured = np.array([r.measured_um[:2] for r in recs], float)
    bad = implausible_move(solved_um, measured, field_of_view_um(a, *tile_wh))
    if bad is not None:
        k, jump = bad
        log.warning("scan %s: the registration would move tile %d by (%.0f, %.0f) µm against the one before "
                    "it: not stored", out, recs[k].index, *jump)
        return
    lines = "".join(r.model_copy(update={"solved_um": (float(sx), float(sy))}).model_dump_json() + "\n"
                    for r, (sx, sy) in zip(recs, solved_um))
    write_bytes_atomic(out / "tiles.jsonl", lines.encode("utf-8"))


PAIRS_JOURNAL = "pairs.jsonl"


class PairJournal:
    """A scan's pair registrar and its journal: each pair is appended to `pairs.jsonl` (keys = plan indices)
    once measured, so a resumed scan and `retroscope stitch` reuse it. On resume, the tiles on disk that a
    remaining tile may overlap are handed back to the registrar (not registered again among themselves)."""

    def __init__(self, out: Path, plan, done: dict[int, TileRecord], matrix: np.ndarray,
                 tile_shape: tuple[int, int]) -> None:
        from retroscope.imaging.stitch import PairRegistrar

        self._a = np.asarray(matrix, float)
        planned = {k: self._px(x, y) for k, (_, _, x, y) in enumerate(plan)}
        self._reg = PairRegistrar(tile_shape, planned=planned)
        self._file = open(Path(out) / PAIRS_JOURNAL, "a", encoding="utf-8")
        self.written = 0
        todo = [k for k in range(len(plan)) if k not in done]
        for k in sorted(done) if todo else []:
            if done[k].kept and self._reg.last_overlapping(k) >= todo[0]:
                self._reg.add(k, read_tile(Path(out) / "tiles" / done[k].file), self._px(*done[k].measured_um[:2]),
                              register=False)

    def _px(self, x_um: float, y_um: float) -> tuple[float, float]:
        p = -(self._a @ np.array([x_um, y_um], float))
        return float(p[0]), float(p[1])

    @property
    def busy_s(self) -> float:
        return self._reg.busy_s

    def add(self, rec: TileRecord, image: np.ndarray) -> None:
        self._reg.add(rec.index, image, self._px(*rec.measured_um[:2]))
        self._write(self._reg.take_new())

    def finish(self) -> None:
        self._reg.finish()
        self._write(self._reg.take_new())

    def close(self) -> None:
        self._reg.cancel()
        self._file.close()

    def _write(self, pairs) -> None:
        for p in pairs:
            self._file.write(json.dumps(p.as_dict()) + "\n")
        if pairs:
            self._file.flush()
            os.fsync(self._file.fileno())
            self.written += len(pairs)


def load_pair_journal(folder: Path, records: list[TileRecord]):
    """The pairs a scan registered while it ran, re-keyed to positions in `records` (pairs of tiles not in
    `records` are left out; a line cut by a crash is skipped; a pair measured twice keeps its last line)."""
    from dataclasses import replace

    from retroscope.imaging.stitch import PairShift

    path = Path(folder) / PAIRS_JOURNAL
    if not path.exists():
        return []
    pos = {r.index: k for k, r in enumerate(records)}
    found = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            d = json.loads(line)
            d.pop("stage_error_px", None)
            if "significance" not in d:  # measured before the coarse match was tested: registered again
                continue
            p = PairShift(**{**d, "predicted": tuple(d["predicted"]),
                             "offset": None if d["offset"] is None else tuple(d["offset"])})
        except (ValueError, TypeError, KeyError):
            continue
        if p.i in pos and p.j in pos:
            found[(pos[p.i], pos[p.j])] = replace(p, i=pos[p.i], j=pos[p.j])
    return [found[k] for k in sorted(found)]


@register_job
class ScanJob(Job):
    kind = "scan"
    Params = ScanParams
    Result = ScanResult

    @classmethod
    def fill_defaults(cls, params: dict, env) -> dict:
        """The objective in use, an overview in the gallery, a fresh folder; and for an objective nobody
        calibrated, the session's nominal matrix and stage scale."""
        if "out" in params and "plan" not in params and (Path(params["out"]) / "scan.json").is_file():
            params = {**resume_params(Path(params["out"])), **params}  # resume a scan folder as it was planned
        p = super().fill_defaults(params, env)
        session = env.session
        if "out" not in p:
            p["out"] = str(env.new_folder("scans", "scan"))
        obj = p["objective"]
        if isinstance(obj, str) and obj in session.instrument.nosepiece.names \
                and session.objective_source(obj) == "sim-nominal":
            m = env.view_matrix(session.nominal_objectives[obj])
            if m is not None:
                p.setdefault("matrix", m.tolist())
            p.setdefault("um_per_step", [session.stage_profile.axis(a).um_per_step for a in "xyz"])
        return p

    @classmethod
    def fill_store(cls, params: dict, env) -> None:
        active = env.session.instrument.nosepiece.active
        params.setdefault("objective", active)
        if params.setdefault("store", {}) is not None and isinstance(params["store"], dict) \
                and params["objective"] == active:  # the overview lands in the gallery
            params["store"] = env.store_defaults(params["store"])

    def run(self, ctx: JobContext, params: ScanParams) -> ScanResult:
        from retroscope.motion import ProfileStore, matrix_for_mode

        inst = ctx.instrument
        store = ProfileStore(params.config_dir)
        stage_profile = store.load_stage()
        if params.um_per_step is not None:
            stage_profile = stage_profile.model_copy(deep=True)
            for a, v in zip("xyz", params.um_per_step):
                stage_profile.axis(a).um_per_step = v
        obj = store.load_objective(params.objective)
        matrix = params.matrix
        if matrix is None:
            modes = {m.name: (m.width, m.height) for m in inst.camera.modes}
            m = matrix_for_mode(obj, inst.camera.mode.name, modes)
            matrix = None if m is None else m.tolist()
        params = params.model_copy(update={"matrix": matrix})
        share = 0.0
        if params.health_check:
            from retroscope.calibration.check import CheckParams, run_check

            share = 0.1
            chk = run_check(ctx, CheckParams(objective=params.objective, config_dir=params.config_dir,
                                             write_profile=False),
                            progress=lambda f, m: ctx.progress(share * f, f"health check: {m}"))
            if not chk.ok:
                raise ScanError(f"health check before the scan: {chk.message}; no tile was taken")
        ctx.lock_camera()
        # a scan around the current position needs no absolute position: it runs while a hand move has left the
        # position unverified (its tiles then in the frame as it stands), as it always has
        motion = ctx.drive(ctx.session(params.config_dir), timeout_s=60.0, profile=stage_profile, objective=obj,
                           frame_as_it_stands=params.plan.kind == "grid" and params.plan.center_um is None)
        try:
            res = run_scan(motion, inst.camera, params, clock=getattr(ctx, "_clock", None),
                           progress=lambda f, m, d=None: ctx.progress(share + (1 - share) * f, m, d),
                           check_cancelled=ctx.check_cancelled,
                           dof_um=obj.dof_um)
        except BaseException:  # cancelled, stopped or failed: the tiles taken show in the gallery, to resume
            self._store_partial(Path(params.out), params, obj, ctx.job_id)
            raise
        if params.store is not None and params.matrix is not None:
            res.capture_id = store_overview(Path(params.out), params, obj, ctx.job_id).id
        return res

    @staticmethod
    def _store_partial(folder: Path, params: ScanParams, obj, job_id: str | None) -> None:
        """Never moves anything (this runs after an e-stop too); a failure here must not hide the scan's own."""
        if params.store is None or not (folder / "tiles.jsonl").is_file():
            return
        try:
            meta, recs = load_scan(folder)
            if recs and len(recs) < int(meta.get("tiles", 0)):
                store_overview(folder, params, obj, job_id, partial=(len(recs), int(meta["tiles"])))
        except Exception as exc:  # noqa: BLE001 - e.g. the disk that failed the scan is still full
            log.warning("scan %s: its partial overview was not stored: %s", folder, exc)


def scan_centre_um(recs: list[TileRecord]) -> tuple[float, float, float]:
    """The mean of the tiles' positions (x, y as `stage_um`, z as measured): a scan's and its mosaic's position."""
    xy = np.mean([r.stage_um for r in recs], axis=0)
    return float(xy[0]), float(xy[1]), float(np.mean([r.measured_um[2] for r in recs]))


class Overview(NamedTuple):
    image: np.ndarray
    downsample: float
    centre_um: tuple[float, float, float]  # scan_centre_um
    # 2×3 affine: the stage x, y (µm) that brings an overview point (x, y, 1) to the field centre; x, y continuous
    # image coordinates (0, 0 is the top-left corner of the top-left pixel), as the viewer gives them
    px_to_stage_um: list[list[float]]


def overview(folder: Path, matrix, max_px: int = 2048, *, flat: bool = True) -> Overview:
    """The scan's tiles pasted at their known positions (−A·s, s solved or measured), downsampled so the longer side ≤ `max_px`.
    A preview, not a stitch; what is drawn on it maps to stage positions through `px_to_stage_um`."""
    import cv2

    from retroscope.imaging.flatfield import MIN_TILES, FlatFieldError, apply_gain, gain_from_tiles

    _, recs = load_scan(folder)
    recs = [r for r in recs if r.kept]
    if not recs:
        raise ScanError(f"{folder}: no tiles to show")
    pos = known_positions_px(recs, matrix)
    origin = pos.min(axis=0)
    pos -= origin
    first = read_tile(folder / "tiles" / recs[0].file)
    h, w = first.shape[:2]
    full_w, full_h = pos[:, 0].max() + w, pos[:, 1].max() + h
    f = max(1.0, max(full_w, full_h) / max_px)
    out = np.zeros((int(math.ceil(full_h / f)), int(math.ceil(full_w / f)), 3), np.uint8)
    small = []
    for rec in recs:
        t = read_tile(folder / "tiles" / rec.file)
        if t.ndim == 2:
            t = np.repeat(t[:, :, None], 3, axis=2)
        small.append(cv2.resize(t[:, :, :3], (max(1, int(round(w / f))), max(1, int(round(h / f)))),
                                interpolation=cv2.INTER_AREA))
    # the lamp's shading flattened as the stitch does it (estimated from the tiles themselves): uncorrected,
    # every tile's dark corners draw a grid of strips over the preview
    gain = None
    if flat and len(small) >= MIN_TILES:
        try:
            gain = gain_from_tiles(small, positions=pos / f)
        except FlatFieldError as exc:
            log.info("scan %s: overview without a flat field (%s)", folder, exc)
    for t, (px, py) in zip(small, pos):
        t = apply_gain(t, gain)
        x0, y0 = int(round(px / f)), int(round(py / f))
        hh, ww = min(t.shape[0], out.shape[0] - y0), min(t.shape[1], out.shape[1] - x0)
        out[y0:y0 + hh, x0:x0 + ww] = t[:hh, :ww]
    centre = scan_centre_um(recs)
    return Overview(out, f, centre, mosaic_to_stage_um(recs, matrix, pos + origin, origin, (h, w), f))


PARTIAL_MARK = ".partial-capture"  # in a scan folder: the catalog id of its partial overview


def store_overview(folder: Path, params: ScanParams, objective_profile, job_id: str | None = None, *,
                   partial: tuple[int, int] | None = None):
    """Catalog the scan's overview (type "scan") with the grid centre as its position; returns the record.
    `partial` (acquired, tiles): a scan cut short, shown in the gallery to resume or delete; the complete
    overview of a resumed scan replaces it."""
    from retroscope.storage import CaptureLibrary
    from retroscope.storage.metadata import ObjectiveInfo, StagePosition

    st = params.store
    ov = overview(folder, params.matrix)
    img, f, (x, y, z) = ov.image, ov.downsample, ov.centre_um
    lib = CaptureLibrary(st.library) if st.library is not None else CaptureLibrary()
    mark = folder / PARTIAL_MARK
    try:
        obj = ObjectiveInfo(name=objective_profile.name, magnification=objective_profile.magnification,
                            na=st.objective_na or objective_profile.na)
        name = st.name or f"scan {params.plan.rows}×{params.plan.cols} {folder.name}"
        extra = {}
        if partial is not None:
            name += f" (partial {partial[0]}/{partial[1]})"
            extra = {"partial": {"acquired": partial[0], "tiles": partial[1]}}
        rec = lib.save_snapshot(img, um_per_px=st.um_per_px * f, position=StagePosition(x_um=x, y_um=y, z_um=z),
                                objective=obj, slide=st.slide, name=name, tags=st.tags, job_id=job_id,
                                workflow="scan", params={"folder": str(folder), "downsample": f,
                                                                 "px_to_stage_um": ov.px_to_stage_um, **extra},
                                capture_type="scan", pyramid=True)  # tiled levels for the zoomable viewer
        old = mark.read_text(encoding="utf-8").strip() if mark.exists() else None
        if old:  # the scan's earlier partial overview: this one replaces it
            _forget_capture(lib, old)
        if partial is not None:
            mark.write_text(rec.id, encoding="utf-8")
        else:
            mark.unlink(missing_ok=True)
        return rec
    finally:
        lib.close()


def _forget_capture(lib, capture_id: str) -> None:
    """A capture's catalog entry and its own files gone (not the scan folder it points to)."""
    try:
        rec = lib.get(capture_id)
    except KeyError:
        return
    lib.catalog.delete(capture_id)
    for f in rec.files:
        lib.abspath(f.path).unlink(missing_ok=True)


def resume_params(folder: Path) -> dict:
    """What a scan folder says of its scan (plan, objective, focus, matrix): the params that resume it."""
    meta = json.loads((folder / "scan.json").read_text(encoding="utf-8"))
    return {k: meta[k] for k in ("plan", "objective", "focus", "matrix") if k in meta}


# --- entry points for the CLI -----------------------------------------------------------------------------

def scan_params_for_cli(inst, *, out: Path, rows: int, cols: int, overlap: float, order: str, objective: str,
                        centre: tuple[float, float], focus: str, skip_empty: bool,
                        config_dir: Path | None) -> dict:
    """Scan job parameters; refuses (ValueError naming the field) a bad plan or a missing calibration."""
    from retroscope.motion import ProfileStore, matrix_for_mode

    try:
        plan = ScanPlan(kind="grid", rows=rows, cols=cols, center_um=centre, overlap_pct=overlap, order=order)
        fp = FocusPlan(mode=focus)
    except ValueError as exc:
        raise ValueError(str(exc).replace("\n", " ")) from None
    params: dict = {"plan": plan.model_dump(mode="json"), "out": str(out), "objective": objective,
                    "focus": fp.model_dump(mode="json"), "skip_empty": skip_empty,
                    "config_dir": str(config_dir) if config_dir else None}
    store = ProfileStore(config_dir)
    obj = store.load_objective(objective)
    modes = {m.name: (m.width, m.height) for m in inst.camera.modes}
    m = matrix_for_mode(obj, inst.camera.mode.name, modes)
    if m is None:  # the scan's profile comes from calibration only, never from the simulator's truth
        raise ValueError(f"objective {objective!r} has no camera↔stage calibration (run 'retroscope calibrate "
                         f"camera-stage --objective {objective}' first); nothing was moved")
    params["matrix"] = np.asarray(m, float).tolist()
    return params


def mosaic_to_stage_um(recs: list[TileRecord], matrix, positions: np.ndarray, origin: np.ndarray,
                       tile_shape: tuple[int, int], downsample: float = 1.0) -> list[list[float]]:
    """The 2×3 affine from an image of the tiles placed at `positions` (px, less `origin`, shrunk by
    `downsample`) to the stage x, y (µm) that brings that point to the field centre, in the frame of the tiles'
    known positions (`TileRecord.stage_um`: the scan's frame, which re-localization on the scan brings the
    estimate into). A tile's origin is −A·s + c (c the mean of positions + A·s: 0 where the positions are the
    known ones), so the
    content at image px Q lay in the field's centre at s = −A⁻¹·(f·Q + origin − c − (w/2, h/2))."""
    a = np.asarray(matrix, float)
    h, w = tile_shape
    c = (np.asarray(positions, float) - known_positions_px(recs, a)).mean(axis=0)
    a_inv = np.linalg.inv(a)
    f = downsample
    affine = np.hstack([-a_inv * f, (-a_inv @ (origin - c - np.array([w / 2, h / 2])))[:, None]])
    return affine.tolist()


def stitch_scan_folder(folder: Path, *, out: Path | None = None, compression: str = "zlib", grid: bool = False,
                       flat: bool = True, progress=lambda f, m: None, workers: int = 2,
                       reuse_pairs: bool = True) -> dict:
    """Stitch a scan folder: positions (or the grid mosaic), tile configurations, result JSON, pyramid.
    `reuse_pairs`: take the pairs the scan registered while it ran (pairs.jsonl) instead of registering again."""
    import time

    from retroscope.imaging.blend import mosaic_bounds, tile_weights
    from retroscope.imaging.flatfield import FlatFieldError, shading_from_tiles
    from retroscope.imaging.stitch import grid_positions, stitch_positions
    from retroscope.storage.mosaic import COMPRESSIONS, DEFAULT_FILL_RGB, write_mosaic

    if compression not in COMPRESSIONS:
        raise ValueError(f"--compression: must be one of {', '.join(COMPRESSIONS)} (got {compression!r})")
    folder = Path(folder)
    meta, recs = load_scan(folder)
    if not recs:
        raise ScanError(f"{folder}: the scan has no tiles yet")
    shape = tuple(meta["tile_shape"])
    pred = predicted_positions_px(recs, meta["matrix"])
    load = lambda i: read_tile(folder / "tiles" / recs[i].file)  # noqa: E731
    progress(0.02, "flat field")
    gain = None
    fill = DEFAULT_FILL_RGB
    flat_note = "none"
    if flat:
        try:
            gain, fill = shading_from_tiles(load, len(recs), max_tiles=64, positions=pred)
            flat_note = "estimated from the tiles"
        except FlatFieldError as exc:
            flat_note = f"none ({exc})"
    t0 = time.perf_counter()
    per_tile = []
    if grid:
        positions = grid_positions(pred)
        summary: dict = {"mode": "grid"}
        registered = [False] * len(recs)
    else:
        progress(0.1, "registering")
        al = stitch_positions(load, pred, shape, gain=gain, workers=workers,
                              known=load_pair_journal(folder, recs) if reuse_pairs else None)
        positions = al.positions
        summary = {"mode": "registered", **al.summary()}
        registered = al.registered.tolist()
        summary["pairs_detail"] = [p.as_dict() for p in al.pairs]
    stitch_s = time.perf_counter() - t0
    for k, rec in enumerate(recs):
        per_tile.append({"index": rec.index, "row": rec.row, "col": rec.col, "file": rec.file,
                         "stage_px": pred[k].tolist(), "solved_px": positions[k].tolist(),
                         "registered": bool(registered[k]), "empty": rec.empty})
    write_tile_configuration(folder, recs, pred, "TileConfiguration.txt")
    write_tile_configuration(folder, recs, positions, "TileConfiguration.registered.txt")
    mosaic_path = Path(out) if out is not None else folder / ("grid.ome.tif" if grid else "mosaic.ome.tif")
    progress(0.5, "blending and writing the pyramid")
    t1 = time.perf_counter()
    _, (mw, mh) = write_mosaic(mosaic_path, load, positions, shape, um_per_px=meta["um_per_px"], gain=gain,
                               name=folder.name, objective=meta.get("objective"), fill=fill,
                               weight=tile_weights(registered),
                               compression=None if compression == "none" else compression,
                               workflow_params={"plan": meta.get("plan"), "stitch": summary.get("mode")},
                               progress=lambda f: progress(0.5 + 0.5 * f, "blending and writing the pyramid"))
    result = {"folder": str(folder), "mosaic": str(mosaic_path), "width": mw, "height": mh, "tiles": len(recs),
              "unregistered": [t["index"] for t in per_tile if not t["registered"]] if not grid else [],
              "flat_field": flat_note, "background_fill_rgb": list(fill), "stitch_s": stitch_s, "mosaic_s": time.perf_counter() - t1,
              "px_to_stage_um": mosaic_to_stage_um(recs, meta["matrix"], positions, mosaic_bounds(positions, shape)[0],
                                                  shape),
              "summary": summary, "per_tile": per_tile}
    tmp = folder / ".stitch.json.tmp"
    tmp.write_text(json.dumps(result, indent=1, default=str), encoding="utf-8")
    os.replace(tmp, folder / "stitch.json")
    progress(1.0, "done")
    return {k: v for k, v in result.items() if k not in ("per_tile", "summary")} | \
        {"outliers": summary.get("outliers"), "pairs_used": summary.get("pairs_used"),
         "pairs_reused": summary.get("pairs_reused"), "detached_groups": summary.get("detached_groups")}
