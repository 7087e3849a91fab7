"""`retroscope bench motion`: the paper's motion evaluation on the reference virtual microscope, and ours.

1. Calibrations, through the jobs, into a scratch profile folder: pixel scale (4x, on a stage-micrometer
   slide), camera↔stage matrix, backlash (x, y at 4x; z at 20x), stage scale (100 and 200 steps, n = 30;
   the 200-step value goes into the profile), all at 4x on tissue, 1280×720.
2. Motion trials, the paper's protocol: for axis `a`, size `d` steps, mode `m`: move −2b on `a` (so the
   forward move starts right after a reversal), image A; forward `d` in mode `m`, image B; back `d` in mode
   `m`, image C. Forward error = the A→B shift through the calibrated A⁻¹, along `a`, minus `d` × the
   calibrated µm/step (negative: under-travel). Reversal residual = |A→C| (µm, 2-D). The same two from
   the simulator's truth are reported beside them (truth displacement in place of the measured one; the
   reference length is the same `d` × calibrated µm/step, i.e. the move the software asked for).
   `closed_loop` = slack_state with the closed-loop flag. Each trial starts from the same true position
   (the simulator's `place_um`, benchmark only) so every trial sees a textured field.
Ground truth is read only here, through `instrument.sim`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from retroscope.acquisition import JobRunner, JobState
from retroscope.imaging.registration import RegistrationError, register
from retroscope.instrument import build_sim_instrument
from retroscope.instrument import session_of
from retroscope.motion.controller import matrix_for_mode
from retroscope.motion.profiles import ProfileStore
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import SimConfig, load_sim_config

PAPER_RAW_200 = {"x": -204.3, "y": -260.1}
MODES = ("raw", "sign", "slack_state", "closed_loop")
START_UM = (0.0, 0.0)


def _stats(v) -> dict:
    v = np.asarray(v, float)
    if v.size == 0:
        return {"mean": None, "sd": None}
    return {"mean": round(float(v.mean()), 3), "sd": round(float(v.std(ddof=1)) if v.size > 1 else 0.0, 3)}


def _job(inst, kind: str, params: dict) -> dict:
    with JobRunner(inst) as runner:
        info = runner.wait(runner.submit(kind, params))
    if info.state != JobState.completed:
        raise RuntimeError(f"{kind} {info.state.value}: {info.error}")
    return info.result


def bench_motion(trials: int = 10, cfg: SimConfig | None = None, scale_n: int = 30,
                 config_dir: str | Path | None = None,
                 progress: Callable[[str, float], None] | None = None, profiles: str = "calibrated") -> dict:
    """`profiles`: the motion trials with the profiles the calibrations (from the nominal ones) wrote
    (`calibrated`), or with the simulator's mechanics and optics (`truth`), or both comma separated."""
    from retroscope.bench.profiles import by_profiles, parse_profiles

    modes = parse_profiles(profiles)
    if trials < 1:
        raise ValueError(f"trials must be >= 1 (got {trials})")
    cfg = cfg or load_sim_config(None)
    say = progress or (lambda msg, f: None)

    def one(mode: str) -> dict:
        tmp = None
        folder = config_dir
        if folder is None:
            tmp = tempfile.TemporaryDirectory(prefix="retroscope-bench-")
            folder = tmp.name
        try:
            return _run(trials, cfg, scale_n, str(folder), say, mode)
        finally:
            if tmp is not None:
                tmp.cleanup()

    return by_profiles(modes, one)


def _run(trials, cfg, scale_n, config_dir, say, mode="calibrated") -> dict:
    objective = "4x"
    base = {"config_dir": config_dir, "objective": objective, "camera_mode": "full"}
    # 1. pixel scale on a stage micrometer (a slide change: same microscope, another specimen)
    say("pixel scale (micrometer)", 0.0)
    micro = build_sim_instrument(cfg.with_overrides({"specimen": {"kind": "micrometer"}}), clock=VirtualClock(),
                                 objective=objective)
    micro.sim.stage.place_um(0.0, 0.0, micro.sim.truth_focus_z_um(0.0, 0.0))
    ps = _job(micro, "calibrate.pixel_scale", base)
    truth_upp = cfg.optics.objectives[objective].um_per_px
    # 2. on tissue
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    vm = inst.sim
    z0 = vm.truth_focus_z_um(*START_UM)
    vm.stage.place_um(*START_UM, z0)
    say("camera-stage matrix", 0.05)
    cs = _job(inst, "calibrate.camera_stage", base)
    say("backlash x, y (4x), z (20x)", 0.1)
    bl = _job(inst, "calibrate.backlash", {**base, "axes": ["x", "y", "z"]})
    inst.nosepiece.set_active(objective)
    vm.stage.place_um(*START_UM, z0)
    scale_rows = []
    for steps in (100, 200):
        say(f"stage scale {steps} steps", 0.3 + 0.05 * (steps // 100))
        vm.stage.place_um(*START_UM, z0)
        ss = _job(inst, "calibrate.stage_scale", {**base, "steps": steps, "n": scale_n,
                                                  "write_profile": steps == 200})
        for a in ss["axes"]:
            scale_rows.append({"axis": a["axis"], "steps": steps, "n": a["n"],
                               "mean_um_per_step": round(a["mean_um_per_step"], 5),
                               "sd_um_per_step": round(a["sd_um_per_step"], 5),
                               "truth_um_per_step": getattr(cfg.stage, a["axis"]).um_per_step})
    scale_rows.sort(key=lambda r: (r["axis"], r["steps"]))
    # 3. motion trials with the calibrated profiles
    store = ProfileStore(config_dir)
    stage_prof = store.load_stage()
    obj_prof = store.load_objective(objective)
    if mode == "truth":  # the same trials with perfect calibration, for comparison
        from retroscope.bench.profiles import bench_profiles

        stage_prof, objs = bench_profiles("truth", cfg, vm, objective)
        obj_prof = objs[objective]
    motion = session_of(inst, config_dir).motion  # the session the calibrations drove
    motion.set_profile(stage_prof)
    motion.objective = obj_prof
    A = matrix_for_mode(obj_prof, "full")
    A_inv = np.linalg.inv(A)
    rows = []
    conditions = [(a, d, m) for a in ("x", "y") for d in (100, 200) for m in MODES]
    for ci, (axis, d, mode) in enumerate(conditions):
        say(f"motion {axis} {d} steps {mode}", 0.45 + 0.55 * ci / len(conditions))
        i = "xy".index(axis)
        ups = stage_prof.axis(axis).um_per_step
        b = int(round(stage_prof.axis(axis).backlash_steps))
        fe, rr, fe_t, rr_t, its = [], [], [], [], []
        for _ in range(trials):
            vm.stage.place_um(*START_UM, z0)
            motion.restart()  # each trial from a fresh start: the slack unknown
            motion.move_raw_steps(**{"d" + axis: -2 * b})
            p0 = np.array(vm.truth_stage_um())
            img_a = inst.camera.snap().image
            kw = {"mode": "slack_state", "closed_loop": True} if mode == "closed_loop" else \
                {"mode": mode, "closed_loop": False}
            rep = motion.move_by_steps(**{"d" + axis: d}, **kw)
            p1 = np.array(vm.truth_stage_um())
            img_b = inst.camera.snap().image
            motion.move_by_steps(**{"d" + axis: -d}, **kw)
            p2 = np.array(vm.truth_stage_um())
            img_c = inst.camera.snap().image
            its.append(rep.iterations)
            target = d * ups
            fe_t.append(float(p1[i] - p0[i] - target))
            rr_t.append(float(np.hypot(*(p2 - p0)[:2])))
            prior = A @ (np.eye(2)[i] * target)
            try:
                r_ab = register(img_a, img_b, prior=(float(prior[0]), float(prior[1])))
                r_ac = register(img_a, img_c)
            except RegistrationError:
                continue
            if r_ab.ok() and r_ac.ok():
                fe.append(float((A_inv @ r_ab.vector)[i] - target))
                rr.append(float(np.hypot(*(A_inv @ r_ac.vector))))
        rows.append({"axis": axis, "steps": d, "mode": mode, "n": len(fe),
                     "forward_error_um": _stats(fe), "reversal_residual_um": _stats(rr),
                     "forward_error_truth_um": _stats(fe_t), "reversal_residual_truth_um": _stats(rr_t),
                     "iterations": {"median": float(np.median(its))}})
    say("done", 1.0)
    return {
        "pixel_scale": [{"objective": objective, "um_per_px": round(ps["um_per_px"], 6),
                         "truth_um_per_px": truth_upp}],
        "camera_stage": {"objective": objective, "rotation_deg": round(cs["rotation_deg"], 4),
                         "truth_rotation_deg": cfg.optics.camera_rotation_deg, "flip_x": cs["flip_x"],
                         "flip_y": cs["flip_y"]},
        "backlash": [{"axis": a["axis"], "steps": round(a["steps"], 2),
                      "truth_steps": getattr(cfg.stage, a["axis"]).backlash_steps} for a in bl["axes"]],
        "stage_scale": scale_rows,
        "motion": rows,
    }


def targets(result: dict, cfg: SimConfig | None = None) -> list[tuple[str, bool, str]]:
    """The issue's targets, each (name, met, figures)."""
    cfg = cfg or load_sim_config(None)
    out = []
    mot = {(r["axis"], r["steps"], r["mode"]): r for r in result["motion"]}
    for a in ("x", "y"):
        r = mot.get((a, 200, "raw"))
        if r and r["forward_error_um"]["mean"] is not None:
            v = r["forward_error_um"]["mean"]
            out.append((f"realism gate: raw 200-step {a} within 25% of {PAPER_RAW_200[a]}",
                        abs(v / PAPER_RAW_200[a] - 1) <= 0.25, f"{v:.1f} µm"))
    p = result["pixel_scale"][0]
    out.append(("pixel scale within 0.2%", abs(p["um_per_px"] / p["truth_um_per_px"] - 1) <= 0.002,
                f"{(p['um_per_px'] / p['truth_um_per_px'] - 1) * 100:+.3f}%"))
    c = result["camera_stage"]
    out.append(("rotation within 0.2°, flips right",
                abs(c["rotation_deg"] - c["truth_rotation_deg"]) <= 0.2 and c["flip_x"] == cfg.optics.flip_x
                and c["flip_y"] == cfg.optics.flip_y, f"{c['rotation_deg'] - c['truth_rotation_deg']:+.3f}°"))
    for r in result["stage_scale"]:
        if r["steps"] == 200:
            e = r["mean_um_per_step"] / r["truth_um_per_step"] - 1
            out.append((f"stage scale {r['axis']} within 1% (200 steps, n={r['n']})", abs(e) <= 0.01, f"{e * 100:+.2f}%"))
    for r in result["backlash"]:
        tol = 0.2 if r["axis"] == "z" else 0.1
        e = r["steps"] / r["truth_steps"] - 1
        out.append((f"backlash {r['axis']} within {tol:.0%}", abs(e) <= tol, f"{e * 100:+.1f}%"))
    r = mot.get(("x", 200, "slack_state"))
    if r:
        v = r["forward_error_um"]["mean"]
        out.append(("slack_state 200-step x |mean| ≤ 15 µm", v is not None and abs(v) <= 15, f"{v} µm"))
    for a in ("x", "y"):
        for d in (100, 200):
            r = mot.get((a, d, "closed_loop"))
            if not r:
                continue
            f, rv = r["forward_error_truth_um"], r["reversal_residual_truth_um"]
            ok = abs(f["mean"]) + f["sd"] <= 2.5 and rv["mean"] <= 2.5 and r["iterations"]["median"] <= 3
            out.append((f"closed_loop {a} {d}: truth |mean|+SD ≤ 2.5, reversal ≤ 2.5, median it ≤ 3", ok,
                        f"{abs(f['mean']) + f['sd']:.2f} µm, {rv['mean']:.2f} µm, {r['iterations']['median']:g}"))
    return out


def bench_focus(frames: int = 200, seed: int = 0) -> dict:
    """Focus-measure time per 1280×720 frame (default centre region and whole frame), median."""
    from retroscope.imaging.focus import focus_score

    inst = build_sim_instrument(None, clock=VirtualClock(), objective="4x")
    vm = inst.sim
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(4):
        x, y = rng.uniform(-500, 500, 2)
        vm.stage.place_um(x, y, vm.truth_focus_z_um(x, y) + rng.uniform(-1, 1) * vm.cfg.dof_um("4x"))
        images.append(inst.camera.snap().image)
    out = {}
    for name, region in (("centre_ms", "centre"), ("full_frame_ms", None)):
        for img in images:
            focus_score(img, region)  # warm
        ts = []
        for k in range(frames):
            img = images[k % len(images)]
            t = time.perf_counter()
            focus_score(img, region)
            ts.append((time.perf_counter() - t) * 1000)
        out[name] = {"median": round(float(np.median(ts)), 3), "p95": round(float(np.percentile(ts, 95)), 3)}
    w, h = inst.camera.resolution
    return {"width": w, "height": h, "frames": frames, **out, "target_ms": 3.0}
