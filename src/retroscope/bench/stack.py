"""`retroscope bench stack`: the focus-stacking job at 40x on a two-layer section, against the truth.

The section has two tissue layers 3 µm apart (`layers_um = [-1.5, 1.5]`), more than twice the 40x depth of
field, so no single plane has both in focus. A flat-field reference is taken on blank glass first (what a
user does once per objective); then the stack job runs with its defaults (planes and step from the DOF)
through the runner, the capture pipeline and the capture library. SSIM is computed on luma against the
simulator's noise-free all-in-focus render of the same field, after one linear gain that matches each
image's brightness to the render (exposure and lamp colour are not what fusion is judged on); the same is
done for every source plane (`ssim_best_plane`). `time_s` = the fusion of the planes (wall time), `align_s` = their alignment before it.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
from skimage.metrics import structural_similarity

from retroscope.acquisition import JobRunner, JobState
from retroscope.acquisition.capture import CapturePipeline, ReferenceStore
from retroscope.bench.autofocus import start_at
from retroscope.instrument import build_sim_instrument
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import SimConfig, load_sim_config
from retroscope.storage import CaptureLibrary


def _luma(rgb: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float64)


def ssim_to_truth(image: np.ndarray, truth: np.ndarray) -> float:
    a, t = _luma(image), _luma(truth)
    gain = float((a * t).sum() / max((a * a).sum(), 1e-9))
    return float(structural_similarity(np.clip(a * gain, 0, 255), t, data_range=255.0))


def bench_stack(cfg: SimConfig | None = None, objective: str = "40x", x_um: float = 300.0,
                y_um: float = -200.0, profiles: str = "truth") -> dict:
    """`profiles`: `calibrated`, `truth` or both comma separated (bench.profiles.by_profiles): the stage profile
    and the objective's µm/px the stack is stored with."""
    from retroscope.bench.profiles import bench_profiles, by_profiles, parse_profiles

    modes = parse_profiles(profiles)
    stand = cfg or load_sim_config(None)
    cfg = stand.with_overrides({"specimen": {"layers_um": [-1.5, 1.5]}})
    # the profiles are the stand's (calibrated once on it, as a user does), not the two-layer slide's
    return by_profiles(modes, lambda mode: _bench_stack(cfg, objective, x_um, y_um,
                                                       *bench_profiles(mode, stand, None)))


def _bench_stack(cfg, objective, x_um, y_um, stage_profile, objective_profiles) -> dict:
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective=objective)
    vm = inst.sim
    with tempfile.TemporaryDirectory(prefix="retroscope-bench-stack-") as tmp:
        lib_root = Path(tmp) / "library"
        library = CaptureLibrary(lib_root, reconcile=False)
        hx = cfg.specimen.extent_mm[0] * 500.0
        vm.stage.place_um(-(hx + 2000.0), 0.0, 0.0)  # blank glass beyond the section
        CapturePipeline(inst.camera, objective=objective,
                        references=ReferenceStore(library.references_dir)).acquire_flat()
        library.close()
        start_at(inst, cfg, x_um, y_um, vm.truth_focus_z_um(x_um, y_um), stage_profile)
        upp = objective_profiles[objective].um_per_px["full"]
        with JobRunner(inst, clock=vm.clock) as runner:
            info = runner.wait(runner.submit("stack", {"store": {"library": str(lib_root), "um_per_px": upp}}))
        if info.state != JobState.completed:
            raise RuntimeError(f"bench stack: the stack job {info.state.value}: {info.error}")
        res = info.result
        library = CaptureLibrary(lib_root, reconcile=False)
        try:
            fused = library.read(res["capture_id"], "main")
            planes = library.read(res["capture_id"], "planes")
        finally:
            library.close()
        truth = vm.truth_render(x_um, y_um)
        fused = fused.reshape(truth.shape) if fused.ndim == 3 else fused[0]
        best = max(ssim_to_truth(p, truth) for p in planes)
        return {"objective": objective, "planes": res["planes"], "ssim_fused": round(ssim_to_truth(fused, truth), 4),
                "ssim_best_plane": round(best, 4), "time_s": res["fuse_s"], "align_s": res["align_s"], "step_um": round(res["step_um"], 4),
                "dof_um": round(res["dof_um"], 4), "unregistered": len(res["unregistered"])}
