"""`retroscope bench sim`: how fast the virtual microscope makes a frame.

For each sample (random position over the tissue, random objective, defocus uniform in ±3 DOF):
- cold: the first frame of that field (its specimen tiles are made on the way);
- warm: a frame a few µm away (tiles cached, the blurred region not: a live view on a moving stage);
- static: that field once more (a still live view: the blurred specimen region is reused, new noise);
- jpeg: the same warm frame with the HDMI capture JPEG round trip on.
All frames are made with the reference effects (noise, vignetting, per-pixel defocus) through `snap()`.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import SimConfig, load_sim_config
from retroscope.sim.microscope import VirtualMicroscope


def _stats(ms: list[float]) -> dict:
    return {"median": round(float(np.median(ms)), 2), "p95": round(float(np.percentile(ms, 95)), 2),
            "n": len(ms)}


def bench_sim(frames: int = 100, cfg: SimConfig | None = None, seed: int = 0,
              progress: Callable[[int, int], None] | None = None) -> dict:
    if frames < 1:
        raise ValueError(f"frames must be >= 1 (got {frames})")
    cfg = cfg or load_sim_config(None)
    vm = VirtualMicroscope(cfg, clock=VirtualClock())
    cam = vm.camera
    rng = np.random.default_rng(seed)
    objectives = list(cfg.optics.objectives)
    hx, hy = (e * 500.0 * 0.8 for e in cfg.specimen.extent_mm)
    cold, warm, jpeg, static = [], [], [], []

    def timed_snap(x, y, z, quality) -> float:
        vm.stage.place_um(x, y, z)
        cam.jpeg_quality = quality
        t0 = time.perf_counter()
        cam.snap()
        return (time.perf_counter() - t0) * 1000.0

    for i in range(frames):
        obj = objectives[int(rng.integers(len(objectives)))]
        vm.set_objective(obj)
        x, y = rng.uniform(-hx, hx), rng.uniform(-hy, hy)
        z = vm.truth_focus_z_um(x, y, obj) + rng.uniform(-3, 3) * cfg.dof_um(obj)
        cold.append(timed_snap(x, y, z, 0))
        dx, dy = rng.uniform(-20, 20, 2) * cfg.optics.objectives[obj].um_per_px
        vm.renderer.forget_blurred()
        warm.append(timed_snap(x + dx, y + dy, z, 0))
        static.append(timed_snap(x + dx, y + dy, z, 0))  # the same field again: a still live view
        vm.renderer.forget_blurred()
        jpeg.append(timed_snap(x + dx, y + dy, z, 85))
        if progress is not None:
            progress(i + 1, frames)
    w, h = cam.resolution
    return {"width": w, "height": h, "render_ms": _stats(warm), "render_cold_ms": _stats(cold),
            "render_jpeg_ms": _stats(jpeg), "render_static_ms": _stats(static), "frames": frames}
