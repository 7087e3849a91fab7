"""Re-localization: find the current view on an overview of the slide and set the stage position from it.

An **overview** is a finished scan (any objective, usually a quick low-magnification one): its tiles at
their solved positions are a map of the slide tied to the stage. A tile at stage position `s` has its origin
at `p = −A·s + c` in the overview's mosaic (`A` the overview objective's matrix, `c` the mean of `p + A·s`
over the tiles — the overview's frame is the stage frame it was scanned in). The current view is searched
on the overview (`retroscope.imaging.localize.locate`: coarse over the whole map, fine around the hit),
after mapping it into the overview's pixels with `A_overview · A_view⁻¹`; its centre `q` gives the stage
position for the overview objective `s = −A⁻¹(q − centre − c)`, and for the objective in use that plus the
difference of their parcentric offsets. The search scores the part of the view that lies on the overview
(a view may hang off its edge, or over a tile the scan did not take, by up to 1 − `localize.MIN_OVERLAP`).

A hand move leaves the slack of x and y anywhere, and a move planned with an unknown slack misses by up to
half the backlash (82-134 µm on the reference). So the view the user has is found first; then x and y are
taken up by a raw move longer than their backlash (`take_up_slack`, toward the overview's middle), which
lands short of its steps by what the unknown slack swallowed (0 to one backlash); the view there is found
near where that puts it, and the motion layer is given that position with the slack now known; a
compensated move (on that known slack) takes the view back to where the user had it, found there again
(near where it was: the return lands within a reversal's jitter), and that position is set.

A view that matches nowhere (off the scanned region, blank glass, ambiguous) is reported "not found" with
its best score; nothing has moved and the position is left as it was (unverified). A view found that is not
found again after the take-up (it should not happen: it is searched where the moves put it) leaves the
position unverified, with the reason.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel

from retroscope.jobs import Job, JobContext, JobParams, register_job
from retroscope.acquisition.scan import ScanError, load_pair_journal, load_scan, predicted_positions_px, read_tile
from retroscope.imaging.blend import mosaic_bounds, render_region
from retroscope.imaging.focus import to_luma
from retroscope.imaging.localize import Location, locate

COARSE_MAX_PX = 1600  # the coarse map's longer side


class RelocalizeError(RuntimeError):
    """The view was not found on the overview (the message gives the best score); nothing was changed."""


class Overview:
    """A scan folder as a map of the slide."""

    def __init__(self, folder: Path) -> None:
        from retroscope.imaging.stitch import stitch_positions

        self.folder = Path(folder)
        meta, recs = load_scan(self.folder)
        recs = [r for r in recs if r.kept]
        if not recs:
            raise ScanError(f"{self.folder}: the scan has no tiles; it cannot serve as an overview")
        self.objective = str(meta.get("objective", ""))
        self.matrix = np.asarray(meta["matrix"], float)
        self.tile_shape = tuple(int(v) for v in meta["tile_shape"])
        self._files = [self.folder / "tiles" / r.file for r in recs]
        pred = predicted_positions_px(recs, self.matrix)
        positions = self._solved(recs)
        if positions is None:
            al = stitch_positions(self._tile, pred, self.tile_shape, known=load_pair_journal(self.folder, recs))
            positions = al.positions
        origin, (self.width, self.height) = mosaic_bounds(positions, self.tile_shape)
        self.positions = np.asarray(positions, float) - origin
        self.c = (self.positions - pred).mean(axis=0)  # p = −A·s + c
        self.coarse_factor = max(1, int(math.ceil(max(self.width, self.height) / COARSE_MAX_PX)))
        self.coarse = self._render_coarse()
        k = self.coarse_factor
        self.coarse_covered = self._covered_by_tiles(self.positions / k, (self.tile_shape[0] / k,
                                                                          self.tile_shape[1] / k),
                                                     (0, 0, self.coarse.shape[1], self.coarse.shape[0]))

    def _solved(self, recs) -> np.ndarray | None:
        path = self.folder / "stitch.json"
        if not path.exists():
            return None
        try:
            per = {t["index"]: t["solved_px"] for t in json.loads(path.read_text(encoding="utf-8"))["per_tile"]}
            return np.array([per[r.index] for r in recs], float)
        except (KeyError, ValueError, TypeError):
            return None  # a stitch of other tiles (the scan was resumed since): solve again

    def _tile(self, i: int) -> np.ndarray:
        return read_tile(self._files[i])

    def _render_coarse(self) -> np.ndarray:
        k = self.coarse_factor
        h, w = self.tile_shape
        sh = (h // k, w // k)

        def small(i: int) -> np.ndarray:
            return cv2.resize(self._tile(i), (sh[1], sh[0]), interpolation=cv2.INTER_AREA)

        img = render_region(small, self.positions / k, sh, (0, 0, math.ceil(self.width / k), math.ceil(self.height / k)))
        return to_luma(img)

    @staticmethod
    def _covered_by_tiles(positions: np.ndarray, tile_shape: tuple[float, float],
                          region: tuple[int, int, int, int]) -> np.ndarray:
        """1 where a tile reaches over region (x0, y0, w, h), a pixel in from each tile's edge (its border
        pixels blend with the empty background), else 0."""
        x0, y0, w, h = region
        out = np.zeros((h, w), np.float32)
        th, tw = tile_shape
        for px, py in positions:
            xs, ys = max(0, int(math.ceil(px)) + 1 - x0), max(0, int(math.ceil(py)) + 1 - y0)
            xe, ye = min(w, int(math.floor(px + tw)) - 1 - x0), min(h, int(math.floor(py + th)) - 1 - y0)
            if xe > xs and ye > ys:
                out[ys:ye, xs:xe] = 1.0
        return out

    def covered(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        """Where the overview has tiles over (x0, y0, w, h), at full resolution (1: covered)."""
        return self._covered_by_tiles(self.positions, self.tile_shape, (int(x0), int(y0), int(w), int(h)))

    def window(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        """The overview's luma at full resolution over (x0, y0, w, h) (outside the map: blank)."""
        return to_luma(render_region(self._tile, self.positions, self.tile_shape, (int(x0), int(y0), int(w), int(h))))

    def stage_um(self, x_px: float, y_px: float) -> tuple[float, float]:
        """Stage position (overview objective) that puts overview pixel (x, y) at the field centre."""
        h, w = self.tile_shape
        p = np.array([x_px - (w - 1) / 2, y_px - (h - 1) / 2]) - self.c
        s = -np.linalg.solve(self.matrix, p)
        return float(s[0]), float(s[1])


class RelocalizeResult(BaseModel):
    found: bool
    x_um: float | None = None  # the stage position set (µm), when found
    y_um: float | None = None
    previous_x_um: float | None = None  # what the motion layer believed before
    previous_y_um: float | None = None
    score: float
    second_score: float
    reason: str = ""
    overview: str
    objective: str
    time_s: float


TAKE_UP_BACKLASH_FACTOR = 1.5  # the raw take-up is this many backlash widths (+ 10 steps): an under-calibrated
# width still leaves the slack fully taken up


def take_up_slack(motion, prefer: tuple[int, int] = (1, 1)) -> tuple[int, int]:
    """Take up the x and y slack with a raw move (in the `prefer` direction per axis, the other way where that
    would cross a soft limit) longer than the backlash, so the motion layer knows the slack whatever a hand
    move left; returns the steps."""
    from retroscope.motion.controller import SoftLimitError

    steps = {a: int(math.ceil(TAKE_UP_BACKLASH_FACTOR * motion.profile.axis(a).backlash_steps)) + 10 for a in "xy"}
    px, py = prefer
    for sx, sy in ((px, py), (-px, py), (px, -py), (-px, -py)):
        try:
            motion.move_raw_steps(dx=sx * steps["x"], dy=sy * steps["y"])
            return sx * steps["x"], sy * steps["y"]
        except SoftLimitError:
            continue
    return 0, 0


def _take_up_reach_um(motion, taken: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Where a raw take-up of `taken` steps moved the stage (µm, x and y) and within what radius: it loses
    between 0 and one backlash width to the unknown slack (the width itself known to a fifth or so), plus its
    jitter."""
    mean, half = [], []
    for a, n in zip("xy", taken):
        ax = motion.profile.axis(a)
        b = ax.backlash_steps
        sd_b = ax.backlash_sd_steps if ax.backlash_sd_steps > 0 else 0.1 * b
        mean.append((n - math.copysign(b / 2, n)) * ax.um_per_step if n else 0.0)
        half.append((0.75 * b + 3 * sd_b + 0.05 * abs(n) + 5) * ax.um_per_step if n else 0.0)
    return np.array(mean), math.hypot(*half)


def _return_reach_um(motion, taken: tuple[int, int]) -> float:
    """How far a compensated move back over the take-up may land from where it was planned (µm): a reversal's
    jitter and the scale error over its length, on each axis, and the take-up end's location error."""
    half = []
    for a, n in zip("xy", taken):
        ax = motion.profile.axis(a)
        sd_b = ax.backlash_sd_steps if ax.backlash_sd_steps > 0 else 0.1 * ax.backlash_steps
        frac = ax.um_per_step_sd / ax.um_per_step if ax.um_per_step_sd > 0 else 0.03
        half.append((3 * sd_b + 3 * frac * abs(n) + 5) * ax.um_per_step)
    return math.hypot(*half) + 10.0


def relocalize(motion, camera, overview: Overview, view_matrix, *, parcentric_um=(0.0, 0.0),
               overview_parcentric_um=(0.0, 0.0), apply: bool = True) -> tuple[RelocalizeResult, Location]:
    """Find the view on the overview, and (`apply`) give the motion layer the position found with the x/y slack
    known, the view back where the user had it.

    The view the user has is searched first (not found: nothing has moved). The slack is then taken up
    toward the overview's middle (a raw move longer than the backlash: it lands up to one backlash short of
    its steps, by the slack a hand move left), the view there found near where that puts it, the position
    set from it with the slack now known, and the stage moved back (compensated: that slack is known) to the
    position the view was found at; the view there is found again and gives the position set. A view at the
    take-up's end that cannot be found (blank glass there) falls back on a compensated move back by the
    take-up's steps, which lands within one backlash of the start: searched there."""
    t0 = time.perf_counter()
    m = overview.matrix @ np.linalg.inv(np.asarray(view_matrix, float))
    a_ov = overview.matrix
    px_per_um = float(np.linalg.norm(a_ov, 2))
    before = motion.position_um()

    def find(near=None) -> Location:
        return locate(camera.snap().image, m, overview.coarse, overview.coarse_factor, overview.window,
                      coarse_covered=overview.coarse_covered, covered=overview.covered, near=near)

    def stage_xy(loc: Location) -> tuple[float, float]:
        sx, sy = overview.stage_um(loc.x_px, loc.y_px)
        return sx + parcentric_um[0] - overview_parcentric_um[0], sy + parcentric_um[1] - overview_parcentric_um[1]

    def result(loc: Location) -> RelocalizeResult:
        common = {"score": round(loc.score, 4), "second_score": round(loc.second_score, 4), "reason": loc.reason,
                  "overview": str(overview.folder),
                  "objective": getattr(getattr(motion, "objective", None), "name", ""),
                  "previous_x_um": before[0], "previous_y_um": before[1]}
        if not loc.found:
            return RelocalizeResult(found=False, time_s=time.perf_counter() - t0, **common)
        x, y = stage_xy(loc)
        return RelocalizeResult(found=True, x_um=x, y_um=y, time_s=time.perf_counter() - t0, **common)

    loc = find()  # the view the user has
    if not loc.found or not apply:
        return result(loc), loc
    here_px = np.array([loc.x_px, loc.y_px])
    here_um = stage_xy(loc)
    # toward the overview's middle, so the view at the take-up's end stays on it: p = −A·s + c
    to_middle = -np.linalg.solve(a_ov, np.array([overview.width / 2, overview.height / 2]) - here_px)
    taken = take_up_slack(motion, (1 if to_middle[0] >= 0 else -1, 1 if to_middle[1] >= 0 else -1))
    if any(taken):
        moved_um, reach_um = _take_up_reach_um(motion, taken)
        at = here_px - a_ov @ moved_um
        end = find(near=(float(at[0]), float(at[1]), reach_um * px_per_um))
        if end.found:  # the slack known and the position: back to where the view was, compensated on both
            from retroscope.motion.controller import SoftLimitError

            motion.set_position_um(*stage_xy(end), keep_slack=True)
            try:
                motion.move_to_um(x_um=here_um[0], y_um=here_um[1], mode="slack_state", closed_loop=False)
            except SoftLimitError:  # the view stays at the take-up's end, found there
                motion.set_position_um(*stage_xy(end), keep_slack=True)
                return result(end), end
            radius_um = _return_reach_um(motion, taken)
        else:  # back by the same steps: short of the start by what the take-up lost (0 to one backlash)
            motion.move_by_steps(dx=-taken[0], dy=-taken[1], mode="slack_state", closed_loop=False)
            radius_um = reach_um
            here_px = here_px - a_ov @ (moved_um - np.array([taken[0] * motion.profile.x.um_per_step,
                                                             taken[1] * motion.profile.y.um_per_step]))
        loc = find(near=(float(here_px[0]), float(here_px[1]), radius_um * px_per_um))
        if not loc.found:
            motion.mark_unverified(f"re-localization: the view was found, but not again after the slack "
                                   f"take-up ({loc.reason})")
            return result(loc), loc
    motion.set_position_um(*stage_xy(loc), keep_slack=True)
    return result(loc), loc


class RelocalizeParams(JobParams):
    overview: Path  # a scan folder (its tiles and stitch)
    objective: str | None = None  # the objective in use (default: the active one)
    config_dir: Path | None = None
    # the profiles' values, when the caller has them (the server's, e.g. the simulator's nominal profiles);
    # otherwise read from the profile store
    matrix: list[list[float]] | None = None  # A of the objective in use, for the camera mode in use
    parcentric_um: tuple[float, float] | None = None
    overview_parcentric_um: tuple[float, float] | None = None


@register_job
class RelocalizeJob(Job):
    kind = "relocalize"
    Params = RelocalizeParams
    Result = RelocalizeResult

    request_fields = {"capture_id": "a scan in the gallery to re-localize against (default: the newest)"}

    @classmethod
    def fill_defaults(cls, params: dict, env) -> dict:
        """The overview: a scan capture's folder (`capture_id`), or the newest scan whose folder still exists;
        the profiles of the objective in use and the overview's, as the session knows them."""
        p = super().fill_defaults(params, env)
        session = env.session
        cid = p.pop("capture_id", None)
        if "overview" not in p:
            recs = [env.capture(cid)] if isinstance(cid, str) else \
                session.library.query(type="scan", sort="-created", page_size=200).items
            for rec in recs:
                folder = (rec.params.get("params") or {}).get("folder") or (rec.params.get("params") or {}).get("out")
                if folder and (Path(folder) / "scan.json").exists():
                    p["overview"] = folder
                    break
            else:
                raise ValueError("params.overview: no scan to re-localize against (scan an overview of the slide "
                                 "first, at a low magnification)")
        names = session.instrument.nosepiece.names
        obj = session.objective_profile(p.setdefault("objective", session.instrument.nosepiece.active))
        m = env.view_matrix(obj)
        if m is not None:
            p.setdefault("matrix", m.tolist())
        p.setdefault("parcentric_um", list(obj.parcentric_um))
        try:
            ov_name = json.loads((Path(p["overview"]) / "scan.json").read_text(encoding="utf-8")).get("objective")
        except (OSError, ValueError, TypeError):
            ov_name = None
        if ov_name in names:
            p.setdefault("overview_parcentric_um", list(session.objective_profile(ov_name).parcentric_um))
        return p

    @classmethod
    def on_completed(cls, result: dict, env) -> None:
        """The position was set from the view: watch again from here."""
        env.position_set()
        env.publish({"type": "position_verified"})

    def run(self, ctx: JobContext, params: RelocalizeParams) -> RelocalizeResult:
        from retroscope.motion import ProfileStore, matrix_for_mode

        inst = ctx.instrument
        motion = ctx.require_motion()
        ctx.progress(0.05, "loading the overview")
        try:
            overview = Overview(params.overview)
        except (ScanError, OSError, KeyError, ValueError) as exc:
            raise RelocalizeError(f"overview {params.overview}: {exc}") from None
        store = ProfileStore(params.config_dir)
        name = params.objective or inst.nosepiece.active
        obj = store.load_objective(name) if (params.matrix is None or params.parcentric_um is None) else None
        a_view = np.asarray(params.matrix, float) if params.matrix is not None else \
            matrix_for_mode(obj, inst.camera.mode.name, {m.name: (m.width, m.height) for m in inst.camera.modes})
        if a_view is None:
            raise RelocalizeError(f"objective {name!r}: no camera↔stage matrix (run 'retroscope calibrate "
                                  f"camera-stage --objective {name}' first)")
        parc = params.parcentric_um if params.parcentric_um is not None else obj.parcentric_um
        # both offsets are relative to the same reference objective (which has none)
        ov_parc = params.overview_parcentric_um if params.overview_parcentric_um is not None else \
            (store.load_objective(overview.objective).parcentric_um if overview.objective else (0.0, 0.0))
        ctx.check_cancelled()
        ctx.progress(0.3, "searching the view on the overview")
        res, _ = relocalize(motion, inst.camera, overview, a_view, parcentric_um=parc, overview_parcentric_um=ov_parc)
        if not res.found:
            raise RelocalizeError(f"not found on the overview: {res.reason} (best NCC {res.score:.2f}); the "
                                  "position stays unverified")
        ctx.progress(1.0, f"position set to ({res.x_um:.1f}, {res.y_um:.1f}) µm")
        return res
