"""`retroscope bench relocalize`: detect a hand move and recover the position from an overview.

On the reference virtual microscope (virtual clock): an overview scan at 4x (snake, 15% overlap, focus map,
through the motion layer) over tissue near the origin; then, per trial, the stage goes to a random start,
the watcher takes its reference, the stage is displaced "by hand" (the simulator moves it without motor
commands) by a random 0.1–5 mm in a random direction (start and end inside the overview), the watcher
checks the next frames, and the view is re-localized on the overview — 30 trials at 4x and 30 at 10x.

Error = distance between the position set and the true stage position **in the overview's frame**: the
overview is tied to the stage positions measured while it was scanned, so its frame is offset from the
simulator's truth by the mean of (true − measured) over its tiles; that offset is removed (as the stitch
benchmark removes the mean offset). `recovered` counts trials within 2 µm. Time = wall time of the
re-localization (snap, search, set). `detected` counts, over the trials whose displacement exceeds a
quarter of the field's shorter side, those the watcher flagged.

False alarms: a separate 10-minute simulated session of ordinary use with the watcher checking twice a
second: relative and absolute moves, jogs, focus moves and autofocus, lamp flicker and exposure changes,
objective changes, idle periods with the motors released.

The stage and objective profiles are built from the simulator's configuration (µm/step, backlash, true
`A`, parcentric offsets): the benchmark measures detection and re-localization, not calibration.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from retroscope.bench.truth import TruthCamera, truth_profiles

OVERVIEW_OBJECTIVE = "4x"


def _profiles(cfg, vm, mode: str = "truth"):
    from retroscope.bench.profiles import bench_profiles

    return bench_profiles(mode, cfg, vm, OVERVIEW_OBJECTIVE)


def _tissue_centre(vm, extent_um: tuple[float, float]) -> tuple[float, float]:
    """A stage position near the origin whose overview region is all tissue (the most, nearest)."""
    gx = np.linspace(-extent_um[0] / 2, extent_um[0] / 2, 40)
    gy = np.linspace(-extent_um[1] / 2, extent_um[1] / 2, 30)
    X, Y = np.meshgrid(gx, gy)
    best, score = (0.0, 0.0), -1e9
    for cy in np.arange(-4000, 4001, 500.0):
        for cx in np.arange(-6000, 6001, 500.0):
            frac = float(vm.specimen.tissue_points(-cx - X, -cy - Y).mean())
            s = frac - math.hypot(cx, cy) / 1e6
            if s > score:
                best, score = (float(cx), float(cy)), s
    return best


def overview_scan(inst, motion, objs, out: Path, rows: int, cols: int, centre: tuple[float, float],
                  mode: str = "full"):
    """The overview at 4x; returns the Overview and its frame offset (mean true − measured, µm)."""
    from retroscope.acquisition.relocalize import Overview
    from retroscope.acquisition.scan import FocusPlan, ScanParams, ScanPlan, load_scan, run_scan

    cam = TruthCamera(inst.camera, inst.sim)
    a = np.array(objs[OVERVIEW_OBJECTIVE].matrix[mode])
    params = ScanParams(plan=ScanPlan(rows=rows, cols=cols, center_um=centre, overlap_pct=15.0), out=out,
                        objective=OVERVIEW_OBJECTIVE, matrix=a.tolist(), focus=FocusPlan(mode="map"))
    run_scan(motion, cam, params, clock=inst.clock, dof_um=objs[OVERVIEW_OBJECTIVE].dof_um)
    _, recs = load_scan(out)
    truth = np.array(cam.of_tiles(recs)[0])
    measured = np.array([r.measured_um[:2] for r in recs])
    return Overview(out), (truth - measured).mean(axis=0)


def _field_um(objs, name: str, size: tuple[int, int]) -> tuple[float, float]:
    upp = objs[name].um_per_px["full"]
    return size[0] * upp, size[1] * upp


def run_bench(trials: int = 30, *, seed: int = 0, work: Path | None = None, session_s: float = 600.0,
              progress=lambda f, m: None, profiles: str = "truth") -> dict:
    """`profiles`: `calibrated`, `truth` or both comma separated (bench.profiles.by_profiles)."""
    from retroscope.bench.profiles import by_profiles, parse_profiles

    modes = parse_profiles(profiles)
    return by_profiles(modes, lambda mode: _run_bench(trials, seed, work, session_s, progress, mode))


def _run_bench(trials, seed, work, session_s, progress, mode) -> dict:
    if work is not None and mode != "truth":
        work = Path(work) / mode  # truth keeps the folders it always had
    from retroscope.acquisition.relocalize import relocalize
    from retroscope.acquisition.watch import MotionWatcher
    from retroscope.instrument import build_sim_instrument, open_session
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    rng = np.random.default_rng(seed)
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="retroscope-bench-relocalize-"))
    cfg = load_sim_config(None)
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, OVERVIEW_OBJECTIVE)
    vm = inst.sim
    stage_profile, objs = _profiles(cfg, vm, mode)
    motion = open_session(inst, stage_profile=stage_profile, objective=objs[OVERVIEW_OBJECTIVE]).motion
    size = inst.camera.resolution
    f4 = _field_um(objs, OVERVIEW_OBJECTIVE, size)
    rows, cols = 7, 5
    extent = (f4[0] * (1 + 0.85 * (cols - 1)), f4[1] * (1 + 0.85 * (rows - 1)))
    centre = _tissue_centre(vm, extent)
    vm.stage.place_um(centre[0] - extent[0] / 2 - 300, centre[1] - extent[1] / 2 - 300,
                      vm.truth_focus_z_um(*centre, OVERVIEW_OBJECTIVE))
    progress(0.02, f"overview scan {rows}×{cols} at {OVERVIEW_OBJECTIVE}")
    t0 = time.perf_counter()
    shutil.rmtree(work / "overview", ignore_errors=True)  # a fresh scan: its truth is recorded as it goes
    overview, offset = overview_scan(inst, motion, objs, work / "overview", rows, cols, centre)
    overview_s = time.perf_counter() - t0

    alarms: list = []
    watcher = MotionWatcher(inst.camera, inst.stage, clock, alarms.append,
                            context=lambda: (vm.objective, inst.camera.mode.name))

    per_objective = {}
    all_rows = []
    names = [OVERVIEW_OBJECTIVE, "10x"]
    for n_obj, name in enumerate(names):
        vm.set_objective(name)
        motion.objective = objs[name]
        field = _field_um(objs, name, size)
        quarter = min(field) / 4
        # starts and ends inside the overview, half a field and a margin from its edges
        half = (extent[0] / 2 - f4[0] / 2 - 200, extent[1] / 2 - f4[1] / 2 - 200)
        rows_out = []
        for k in range(trials):
            progress(0.1 + 0.8 * (n_obj * trials + k) / (len(names) * trials), f"{name}: trial {k + 1}/{trials}")
            for _ in range(1000):
                d = rng.uniform(100.0, 5000.0)
                ang = rng.uniform(0, 2 * math.pi)
                dx, dy = d * math.cos(ang), d * math.sin(ang)
                sx = rng.uniform(-half[0], half[0])
                sy = rng.uniform(-half[1], half[1])
                if abs(sx + dx) <= half[0] and abs(sy + dy) <= half[1]:
                    break
            start = (centre[0] + sx, centre[1] + sy)
            if not motion.position_verified:
                motion.confirm_position()
            motion.move_to_um(x_um=start[0], y_um=start[1], mode="slack_state")
            z = vm.truth_focus_z_um(*start, name)
            motion.move_to_um(z_um=motion.position_um()[2] + (z - vm.stage.true_position_um()[2]))
            watcher.reset()
            n_before = len(alarms)
            watch(clock, watcher, 2.0)  # settle and take the reference; no alarm expected
            early = len(alarms) - n_before
            vm.stage.move_by_hand(dx, dy)
            watch(clock, watcher, 1.5)
            detected = len(alarms) > n_before + early
            if detected:
                motion.manual_motion(alarms[-1].reason)
            t1 = time.perf_counter()
            res, loc = relocalize(motion, inst.camera, overview, np.array(objs[name].matrix["full"]),
                                  parcentric_um=objs[name].parcentric_um,
                                  overview_parcentric_um=objs[OVERVIEW_OBJECTIVE].parcentric_um)
            dt = time.perf_counter() - t1
            tx, ty, _ = vm.stage.true_position_um()
            expect = (tx - offset[0], ty - offset[1])
            err = math.hypot(res.x_um - expect[0], res.y_um - expect[1]) if res.found else None
            rows_out.append({"objective": name, "displacement_um": round(d, 1), "quarter_field_um": round(quarter, 1),
                             "detected": detected, "early_alarms": early, "found": res.found,
                             "error_um": None if err is None else round(err, 3), "score": res.score,
                             "coarse_score": round(loc.coarse_score, 3), "second_score": res.second_score,
                             "reason": res.reason, "start_um": [round(v, 1) for v in start],
                             "true_um": [round(tx, 1), round(ty, 1)], "time_s": round(dt, 3)})
        per_objective[name] = _summary(rows_out)
        all_rows += rows_out
    progress(0.9, "a 10-minute session of ordinary use")
    vm.set_objective(OVERVIEW_OBJECTIVE)
    motion.objective = objs[OVERVIEW_OBJECTIVE]
    if not motion.position_verified:
        motion.confirm_position()
    false_alarms, session = ordinary_session(inst, motion, objs, watcher, alarms, centre, session_s, rng)
    out = _summary(all_rows)
    out["false_alarms"] = false_alarms
    out["session"] = session
    out["per_objective"] = per_objective
    out["overview"] = {"rows": rows, "cols": cols, "objective": OVERVIEW_OBJECTIVE,
                       "frame_offset_um": [round(float(v), 2) for v in offset], "scan_wall_s": round(overview_s, 1),
                       "size_px": [overview.width, overview.height]}
    progress(0.95, "calibration health check: healthy, +2% x scale, +20 steps y backlash")
    out["health_check"] = health_check_trials(work / "health")
    (work / "trials.json").write_text(json.dumps(all_rows, indent=1), encoding="utf-8")
    out["trials_file"] = str(work / "trials.json")
    progress(1.0, "done")
    return out


def watch(clock, watcher, seconds: float, period_s: float = 0.5) -> None:
    """Let `seconds` of simulated time pass, the watcher checking every `period_s`."""
    end = clock.now() + seconds
    while clock.now() < end:
        clock.sleep(period_s)
        watcher.step()


def _summary(rows: list[dict]) -> dict:
    big = [r for r in rows if r["displacement_um"] > r["quarter_field_um"]]
    errs = [r["error_um"] for r in rows if r["error_um"] is not None]
    rec = [e for e in errs if e <= 2.0]
    times = [r["time_s"] for r in rows]
    return {"trials": len(rows), "detected": round(sum(r["detected"] for r in big) / max(1, len(big)), 3),
            "detected_all": round(sum(r["detected"] for r in rows) / max(1, len(rows)), 3),
            "false_alarms": sum(r["early_alarms"] for r in rows),
            "recovered": round(len(rec) / max(1, len(rows)), 3),
            "not_found": sum(not r["found"] for r in rows),
            "median_error_um": round(statistics.median(errs), 3) if errs else None,
            "max_error_um": round(max(errs), 3) if errs else None,
            "median_time_s": round(statistics.median(times), 3) if times else None}


def ordinary_session(inst, motion, objs, watcher, alarms, centre, duration_s: float, rng) -> tuple[int, dict]:
    """Ordinary use for `duration_s` simulated seconds, the watcher checking twice a second between actions."""
    from retroscope.acquisition.autofocus import AutofocusParams, MotionFocusAxis, run_autofocus

    clock, vm, cam = inst.clock, inst.sim, inst.camera
    n0 = len(alarms)
    t_end = clock.now() + duration_s
    counts: dict[str, int] = {}
    base_exposure = cam.settings.exposure_ms

    while clock.now() < t_end:
        action = rng.choice(["move", "move", "jog", "absolute", "focus", "autofocus", "lamp", "exposure",
                             "objective", "release"], p=[.2, .1, .15, .1, .1, .05, .1, .08, .06, .06])
        counts[str(action)] = counts.get(str(action), 0) + 1
        if action == "move":
            motion.move_by_um(float(rng.normal(0, 300)), float(rng.normal(0, 300)), mode="slack_state")
        elif action == "jog":  # a jog is a run of short moves
            vx, vy = rng.normal(0, 100, 2)
            for _ in range(int(rng.integers(3, 12))):
                motion.move_by_um(float(vx) * 0.1, float(vy) * 0.1)
                watcher.step()
        elif action == "absolute":
            motion.move_to_um(x_um=centre[0] + float(rng.uniform(-2000, 2000)),
                              y_um=centre[1] + float(rng.uniform(-1500, 1500)), mode="slack_state")
        elif action == "focus":
            motion.move_by_um(dz_um=float(rng.normal(0, 10)))
        elif action == "autofocus":
            dof = objs[vm.objective].dof_um
            try:
                run_autofocus(MotionFocusAxis(motion), cam.snap, dof, AutofocusParams())
            except Exception:  # blank field: no focus found, an ordinary outcome
                pass
        elif action == "lamp":  # flicker: a few frames at another level, then back
            for level in rng.uniform(0.8, 1.0, 4):
                vm.illumination.set_level(float(level))
                clock.sleep(0.1)
                watcher.step()
            vm.illumination.set_level(1.0)
        elif action == "exposure":
            cam.set_settings(exposure_ms=float(base_exposure * rng.uniform(0.7, 1.3)))
        elif action == "objective":
            name = "10x" if vm.objective == OVERVIEW_OBJECTIVE else OVERVIEW_OBJECTIVE
            vm.set_objective(name)
            motion.objective = objs[name]
        elif action == "release":
            motion.release()
            watch(clock, watcher, float(rng.uniform(5, 30)))
        watch(clock, watcher, float(rng.uniform(1.0, 8.0)))
    cam.set_settings(exposure_ms=base_exposure)
    return len(alarms) - n0, {"simulated_s": round(duration_s), "actions": counts}


def health_check_trials(work: Path) -> dict:
    """`calibrate.check` with profiles equal to the reference mechanics, on the reference simulator and on
    two that drifted: x µm/step +2%, y backlash +20 steps. Per case: flagged or not, the drifts, times."""
    import retroscope.calibration  # noqa: F401  (registers the jobs)
    from retroscope.acquisition import JobRunner, JobState
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import ProfileStore
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    ref = load_sim_config(None)
    cases = {"healthy": {}, "x_scale_plus_2pct": {"stage": {"x": {"um_per_step": ref.stage.x.um_per_step * 1.02}}},
             "y_backlash_plus_20_steps": {"stage": {"y": {"backlash_steps": ref.stage.y.backlash_steps + 20}}}}
    out = {}
    for name, overrides in cases.items():
        cfg = load_sim_config(None, overrides)
        inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=OVERVIEW_OBJECTIVE)
        vm = inst.sim
        centre = _tissue_centre(vm, (3000.0, 2000.0))
        vm.stage.place_um(centre[0], centre[1], vm.truth_focus_z_um(*centre))
        stage, objs = truth_profiles(ref, vm, OVERVIEW_OBJECTIVE)  # the profiles know the reference mechanics
        store = ProfileStore(work / name)
        store.save_stage(stage)
        store.save_objective(objs[OVERVIEW_OBJECTIVE])
        t_sim, t_wall = inst.clock.now(), time.perf_counter()
        with JobRunner(inst) as r:
            info = r.wait(r.submit("calibrate.check", {"config_dir": str(work / name)}))
        if info.state != JobState.completed:
            out[name] = {"error": info.error}
            continue
        res = info.result
        out[name] = {"flagged": not res["ok"], "recalibrate": res["recalibrate"],
                     "x_scale_drift_pct": round(res["axes"]["x"]["scale_drift_pct"], 2),
                     "y_scale_drift_pct": round(res["axes"]["y"]["scale_drift_pct"], 2),
                     "x_backlash_drift_steps": round(res["axes"]["x"]["backlash_drift_steps"], 1),
                     "y_backlash_drift_steps": round(res["axes"]["y"]["backlash_drift_steps"], 1),
                     "instrument_s": round(inst.clock.now() - t_sim, 1),
                     "wall_s": round(time.perf_counter() - t_wall, 1)}
    return out
