"""`retroscope bench autofocus`: the autofocus job, default parameters, against the simulator's true focus.

Per objective and trial: a random field of a single-layer section that the truth shows covered by tissue,
on the tilted reference focus surface; the stage starts at a random offset within ±2 DOF of the true focus
of the section's mid-plane; the job runs with its defaults (no hint of where focus is) through the job
runner, the motion layer and the camera. Error = true stage z after the job − true focus z there.

The motion layer's stage profile comes from `--profiles` (bench.profiles): `calibrated` (the calibration
chain's results, from the nominal profiles) and/or `truth` (the simulator's configured mechanics).
`one_pass_s` = the time the z motor needs to pass through ±2 DOF (4 DOF at the configured step delay).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from retroscope.acquisition import JobRunner, JobState
from retroscope.instrument import build_sim_instrument
from retroscope.motion.controller import Motion
from retroscope.motion.profiles import AxisProfile, StageProfile
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import SimConfig, load_sim_config


def stage_profile_from_sim(cfg: SimConfig) -> StageProfile:
    axes = {a: AxisProfile(um_per_step=getattr(cfg.stage, a).um_per_step,
                           backlash_steps=getattr(cfg.stage, a).backlash_steps) for a in "xyz"}
    return StageProfile(**axes)


def start_at(inst, cfg: SimConfig, x_um: float, y_um: float, z_um: float,
             stage_profile: StageProfile | None = None) -> Motion:
    """Put the stage at a true (x, y, z) with a fresh motion layer (on `stage_profile`; default: the simulator's
    mechanics) whose z slack state is known, the way a running instrument's is: placed b steps low, a raw move
    up and one down (longer than b) leave it at z with the slack taken up downwards and the motion layer
    knowing so."""
    b = int(round(cfg.stage.z.backlash_steps))
    inst.sim.stage.place_um(x_um, y_um, z_um - b * cfg.stage.z.um_per_step)
    motion = Motion(inst.stage, stage_profile or stage_profile_from_sim(cfg), camera=inst.camera)
    motion.move_raw_steps(dz=b + 10)
    motion.move_raw_steps(dz=-(b + 10))
    inst.motion = motion
    return motion


def _tissue_field(vm, rng, objective: str) -> tuple[float, float]:
    pc = vm.cfg.optics.objectives[objective].parcentric_um
    upp = vm.cfg.optics.objectives[objective].um_per_px
    hw, hh = 320 * upp, 180 * upp  # the central half of the field, where the focus measure looks
    ox, oy = np.meshgrid(np.linspace(-hw, hw, 5), np.linspace(-hh, hh, 3))
    for _ in range(10_000):
        x, y = rng.uniform(-8000, 8000), rng.uniform(-6000, 6000)
        if vm.specimen.tissue_points(pc[0] - x + ox, pc[1] - y + oy).mean() >= 0.9:
            return float(x), float(y)
    raise RuntimeError("bench autofocus: no tissue-covered field found")


def bench_autofocus(objectives: list[str], trials: int = 50, cfg: SimConfig | None = None, seed: int = 0,
                    progress: Callable[[int, int], None] | None = None, profiles: str = "truth") -> dict:
    """`profiles`: `calibrated`, `truth` or both comma separated (bench.profiles.by_profiles)."""
    from retroscope.bench.profiles import bench_profiles, by_profiles, parse_profiles

    modes = parse_profiles(profiles)
    if trials < 1:
        raise ValueError(f"trials must be >= 1 (got {trials})")
    cfg = (cfg or load_sim_config(None)).with_overrides({"specimen": {"layers_um": [0.0]}})
    return by_profiles(modes, lambda mode: _bench_autofocus(
        objectives, trials, cfg, seed, progress, bench_profiles(mode, cfg, None)[0]))


def _bench_autofocus(objectives, trials, cfg, seed, progress, stage_profile) -> dict:
    for obj in objectives:
        if obj not in cfg.optics.objectives:
            raise ValueError(f"objective {obj!r} is not one of {list(cfg.optics.objectives)}")
    rng = np.random.default_rng(seed)
    total, done = len(objectives) * trials * 2, 0
    out: dict = {"objectives": {}}
    for obj in objectives:
        inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=obj)
        vm = inst.sim
        dof = cfg.dof_um(obj)
        z_speed = cfg.stage.z.um_per_step / (cfg.stage.step_delay_us * 1e-6)
        fields = []
        for _ in range(trials):
            x, y = _tissue_field(vm, rng, obj)
            fields.append((x, y, vm.truth_focus_z_um(x, y) + rng.uniform(-2, 2) * dof))
        modes = {}
        for mode in ("stepped", "sweep"):
            errors, frames, times, failures = [], [], [], 0
            for x, y, z_start in fields:
                start_at(inst, cfg, x, y, z_start, stage_profile)
                t0 = vm.clock.now()
                with JobRunner(inst, clock=vm.clock) as runner:
                    info = runner.wait(runner.submit("autofocus", {"mode": mode}))
                if info.state != JobState.completed:
                    failures += 1
                else:
                    times.append(vm.clock.now() - t0)
                    frames.append(info.result["frames"])
                    tx, ty, tz = vm.truth_stage_um()
                    errors.append(tz - vm.truth_focus_z_um(tx, ty))
                done += 1
                if progress is not None:
                    progress(done, total)
            err = np.abs(np.array(errors)) if errors else np.array([np.inf])
            modes[mode] = {
                "within_quarter_dof": round(float(np.sum(err <= dof / 4) / len(fields)), 4),
                "median_abs_error_um": round(float(np.median(err)), 4),
                "median_frames": float(np.median(frames)) if frames else 0.0,
                "median_sim_time_s": round(float(np.median(times)), 3) if times else 0.0,
                "failures": failures,
                "max_abs_error_dof": round(float(err.max() / dof), 4),
            }
        out["objectives"][obj] = {"dof_um": round(dof, 4), "trials": trials,
                                  "one_pass_s": round(4 * dof / z_speed, 3), "modes": modes}
        inst.close()
    return out
