"""What the benchmarks take from the simulator's truth: profiles equal to its mechanics and optics (a benchmark
measures a workflow, not the calibration), and a camera that records where the stage truly was per frame."""

from __future__ import annotations

import numpy as np


def truth_profiles(cfg, vm, reference: str = "4x"):
    """A stage profile with the simulator's µm/step, backlash and travel, and objective profiles with its true
    `A` (full-resolution mode), µm/px, NA and offsets (relative to `reference`)."""
    from retroscope.motion import AxisProfile, Limits, ObjectiveProfile, StageProfile

    st = cfg.stage
    axes = {a: AxisProfile(um_per_step=getattr(st, a).um_per_step, backlash_steps=getattr(st, a).backlash_steps,
                           backlash_sd_steps=getattr(st, a).backlash_jitter_steps) for a in "xyz"}
    limits = Limits(x_um=tuple(st.x.travel_um), y_um=tuple(st.y.travel_um), z_min_um=st.z.travel_um[0] + 10)
    stage = StageProfile(x=axes["x"], y=axes["y"], z=axes["z"], limits=limits)
    objs = {}
    for name, o in cfg.optics.objectives.items():
        objs[name] = ObjectiveProfile(name=name, magnification=float(name.rstrip("x")), na=o.na,
                                      um_per_px={"full": o.um_per_px},
                                      matrix={"full": vm.truth_matrix(name, "full").tolist()},
                                      parfocal_um=o.parfocal_um, parcentric_um=tuple(o.parcentric_um),
                                      offsets_reference=reference)
    return stage, objs


class TruthCamera:
    """The camera, recording the true stage position (x, y) at mid-exposure of every snapped frame, and how far
    the stage's z was from the section's focus there (`defocus_um`)."""

    def __init__(self, camera, vm) -> None:
        self._c, self._vm = camera, vm
        self.truth: list[tuple[float, float]] = []
        self.defocus_um: list[float] = []
        self._times: list[float] = []  # each frame's timestamp (a scan's tiles are found by theirs)

    def __getattr__(self, name):
        return getattr(self._c, name)

    def snap(self):
        f = self._c.snap()
        x, y, z = self._vm.stage.true_position_um(f.timestamp_s - self._c.settings.exposure_ms / 2000.0)
        self._times.append(f.timestamp_s)
        self.truth.append((x, y))
        self.defocus_um.append(z - self._vm.truth_focus_z_um(x, y))
        return f

    def of_tiles(self, records) -> tuple[list[tuple[float, float]], list[float]]:
        """The truth (x, y) and defocus of the frames a scan kept as its tiles, found by their timestamps: a
        scan also snaps frames between tiles (a focus map, an autofocus on the way), so the tiles are not
        simply the last frames."""
        times = np.array(self._times)
        k = [int(np.argmin(np.abs(times - r.time_s))) for r in records]
        if any(abs(times[i] - r.time_s) > 1e-6 for i, r in zip(k, records)):
            raise ValueError("a tile's frame was not snapped through this truth camera")
        return [self.truth[i] for i in k], [self.defocus_um[i] for i in k]
