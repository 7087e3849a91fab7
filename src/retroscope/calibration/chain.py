"""The calibration chain from scratch, as a user runs it on a newly mounted stand (`calibrate.all`).

Starting from the nominal profiles (what the stand's description says), in order, each step reading what the
ones before it measured:

1. pixel scale (µm/px) of every objective, on the stage micrometer;
   then the slide change: the job waits (hardware released, so the user can jog and focus) until it is told
   to go on (`finish`: POST /jobs/{id}/finish, or the CLI); with `slide_change` false it goes straight on;
2. camera↔stage matrix (rotation, flips) at the main objective, on tissue in focus;
3. stage scale x, y (at the main objective) and z (by defocus at `z_objective`);
4. backlash x, y (main objective) and z (`backlash_z_objective`);
5. parfocal and parcentric offsets of every other objective against the main one.

Each step is the calibration job of its own kind, run inside this one (one job holds the hardware), so each
writes its result, confidence and report into the profiles as it would alone. Where a step fails the chain
stops there with the step's message and advice on what to do; what the steps before it measured is kept, and
`from_step` resumes at the failed step.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from retroscope.acquisition.jobs import Job, JobCancelled, JobContext, job_class, register_job
from retroscope.calibration.common import CalibrationError, CalibrationParams, NoFocusPeak

Step = Literal["pixel_scale", "camera_stage", "stage_scale", "backlash", "offsets"]
STEPS: tuple[str, ...] = ("pixel_scale", "camera_stage", "stage_scale", "backlash", "offsets")
# share of the job's progress bar per step (the slide change waits inside pixel_scale's share)
WEIGHTS = {"pixel_scale": 0.15, "camera_stage": 0.1, "stage_scale": 0.35, "backlash": 0.25, "offsets": 0.15}
ADVICE = {
    "pixel_scale": "put the stage micrometer on, its rulers in view and in focus, and run the chain again (or give "
                   "µm/px by hand: retroscope calibrate pixel-scale --points x1,y1,x2,y2 --distance-um D)",
    "camera_stage": "centre a textured field of tissue in focus (a sparse field or blank glass cannot be "
                    "registered), then resume with from_step=camera_stage",
    "stage_scale": "centre textured tissue in focus; if the moves leave the field use fewer stage_scale_steps; "
                   "then resume with from_step=stage_scale",
    "backlash": "centre textured tissue in focus (z needs it at the backlash z objective too), then resume with "
                "from_step=backlash",
    "offsets": "centre a textured spot in focus at the main objective and check the objectives' engraved "
               "magnifications in the stand description, then resume with from_step=offsets",
}
SLIDE_CHANGE = "slide change"


class CalibrateAllParams(CalibrationParams):
    from_step: Step = Field("pixel_scale", description="start at this step (the ones before it are kept)")
    until_step: Step = Field("offsets", description="end after this step (e.g. pixel_scale alone, on the "
                                                    "micrometer, when the slide change is a restart)")
    slide_change: bool = Field(True, description="after the pixel scale, wait for the tissue slide to be put on "
                                                 "(go on with POST /jobs/{id}/finish)")
    stage_scale_steps: int = Field(200, ge=1, le=100000, description="x, y stage scale: steps per move")
    stage_scale_n: int = Field(10, ge=2, le=1000, description="x, y stage scale: moves per axis")
    z_objective: str = Field("10x", description="objective for the z stage scale by defocus")
    z_n: int = Field(3, ge=2, le=100, description="z stage scale: trials")
    backlash_reversals: int = Field(4, ge=1, le=20, description="backlash: reversals per axis")
    backlash_z_objective: str = Field("20x", description="objective for the z backlash (high NA)")
    offsets_objectives: list[str] | None = Field(None, description="objectives whose offsets against the main "
                                                                   "one are measured (default: every other one)")


class StepOutcome(BaseModel):
    step: str
    state: Literal["completed", "kept"]  # kept: before `from_step`, not run again
    results: list[dict] = Field(default_factory=list)  # the step's job results


class CalibrateAllResult(BaseModel):
    objective: str
    steps: list[StepOutcome]
    summary: dict


class _PhaseContext:
    """The chain's context seen by one step's job: its progress lands in the step's share of the bar."""

    def __init__(self, ctx: JobContext, lo: float, hi: float, label: str) -> None:
        self._ctx, self._lo, self._hi, self._label = ctx, lo, hi, label

    def __getattr__(self, name):
        return getattr(self._ctx, name)

    def progress(self, fraction: float, message: str = "", data=None) -> None:
        f = self._lo + (self._hi - self._lo) * min(max(float(fraction), 0.0), 1.0)
        last = self._ctx._rec.progress  # the step boundaries may differ from the last report by rounding
        self._ctx.progress(max(f, last), f"{self._label}: {message}" if message else self._label, data)


@register_job
class CalibrateAllJob(Job):
    kind = "calibrate.all"
    Params = CalibrateAllParams
    Result = CalibrateAllResult
    finishable = True  # finish = "the slide is changed, go on" while it waits for the slide change

    def run(self, ctx: JobContext, params: CalibrateAllParams) -> CalibrateAllResult:
        nose = ctx.instrument.nosepiece
        main = params.objective or nose.active
        for what, name in (("objective", main), ("z_objective", params.z_objective),
                           ("backlash_z_objective", params.backlash_z_objective)):
            if name not in nose.names:
                raise CalibrationError(f"calibrate.all: {what} {name!r} is not one of {nose.names}")
        base = {"config_dir": params.config_dir, "camera_mode": params.camera_mode,
                "write_profile": params.write_profile}
        others = [o for o in nose.names if o != main]
        offsets = others if params.offsets_objectives is None else params.offsets_objectives
        for name in offsets:
            if name not in others:
                raise CalibrationError(f"calibrate.all: offsets_objectives: {name!r} is not one of {others} (the "
                                       f"objectives other than the main one, {main!r})")
        plan = {
            "pixel_scale": [("calibrate.pixel_scale", {**base, "objective": o}) for o in [main] + others],
            "camera_stage": [("calibrate.camera_stage", {**base, "objective": main})],
            "stage_scale": [("calibrate.stage_scale", {**base, "objective": main, "axes": ["x", "y"],
                                                       "steps": params.stage_scale_steps, "n": params.stage_scale_n}),
                            ("calibrate.stage_scale", {**base, "objective": params.z_objective, "axes": ["z"],
                                                       "z_n": params.z_n})],
            "backlash": [("calibrate.backlash", {**base, "objective": main, "axes": ["x", "y", "z"],
                                                 "reversals": params.backlash_reversals,
                                                 "z_objective": params.backlash_z_objective})],
            "offsets": [("calibrate.offsets", {**base, "objective": o, "reference": main}) for o in offsets],
        }
        outcomes: list[StepOutcome] = []
        start, end = STEPS.index(params.from_step), STEPS.index(params.until_step)
        if end < start:
            raise CalibrationError(f"calibrate.all: until_step {params.until_step!r} comes before from_step "
                                   f"{params.from_step!r} (the order is {', '.join(STEPS)})")
        lo = 0.0
        for i, step in enumerate(STEPS):
            hi = lo + WEIGHTS[step]
            if i < start:
                outcomes.append(StepOutcome(step=step, state="kept"))
                lo = hi
                continue
            if i > end:
                break
            if step != "pixel_scale" and (i == start or step == "camera_stage"):  # a resumed chain too
                self._centre_on_tissue(ctx, params, main, lo, i)
            if step == "stage_scale":
                _pixel_scale_for(ctx, params, params.z_objective, main)
                plan["stage_scale"][0][1]["steps"] = _stage_scale_steps(ctx, params, main)
            results = []
            jobs = plan[step]
            for j, (kind, p) in enumerate(jobs):
                sub_lo = lo + (hi - lo) * j / len(jobs)
                sub_hi = lo + (hi - lo) * (j + 1) / len(jobs)
                label = f"{i + 1}/{len(STEPS)} {step.replace('_', ' ')} ({p.get('objective')})"
                results.append(self._run_step(ctx, step, kind, p, sub_lo, sub_hi, label,
                                              required=(step != "pixel_scale" or j == 0),
                                              spot=_higher_objective(kind, p, main)))
            if nose.active != main:
                nose.set_active(main)
            outcomes.append(StepOutcome(step=step, state="completed", results=[r for r in results if r]))
            if step == "pixel_scale" and params.slide_change and end > i:
                self._wait_for_slide(ctx, hi)
            lo = hi
        ctx.progress(1.0, "calibration chain completed")
        return CalibrateAllResult(objective=main, steps=outcomes, summary=_summary(outcomes))

    def _run_step(self, ctx, step, kind, params, lo, hi, label, required: bool,
                  spot: tuple[str, str] | None = None) -> dict | None:
        """One step's job. `spot` (main objective, higher one): where the higher one's sweep sees no focus peak,
        a textured spot for it is centred at the main one and the job runs once more."""
        cls = job_class(kind)
        sub = _PhaseContext(ctx, lo, hi, label)
        z0 = ctx.session(params.get("config_dir")).motion.position_um()[2] if spot else None

        def run():
            return cls().run(sub, cls.Params.model_validate({k: v for k, v in params.items() if v is not None}))

        try:
            try:
                result = run()
            except NoFocusPeak as exc:
                if spot is None:
                    raise
                self._centre_spot(sub, params, spot, exc, z0)
                result = run()
        except JobCancelled:
            raise
        except Exception as exc:  # noqa: BLE001  (every failure stops the chain with its message and advice)
            if not required:  # another objective's pixel scale: the offsets step derives it from the main one
                ctx.progress(hi, f"{label}: skipped ({exc}); derived from the main objective later")
                return None
            raise CalibrationError(f"calibration chain stopped at step {STEPS.index(step) + 1} of {len(STEPS)}, "
                                   f"{step} ({params.get('objective')}): {exc}. What to do: {ADVICE[step]}. "
                                   "The steps before it are saved.") from None
        out = result.model_dump(mode="json") if isinstance(result, BaseModel) else dict(result)
        out["kind"] = kind
        return out

    def _centre_spot(self, ctx, params: dict, spot: tuple[str, str], why: NoFocusPeak, z_um: float | None) -> None:
        """At the main objective, the most textured spot for the higher one to the centre, at the z where the
        step began (or the step's error, with what was seen)."""
        from retroscope.calibration.common import Session
        from retroscope.calibration.find_tissue import centre_for_objective

        main, higher = spot
        ses = Session(ctx, CalibrationParams(objective=main, config_dir=params.get("config_dir"),
                                             camera_mode=params.get("camera_mode")))
        try:
            done = centre_for_objective(ses, higher, z_um)
        except CalibrationError as exc:
            raise CalibrationError(f"{why}; {exc}") from None
        ctx.progress(0.0, f"{why}: centred a textured spot for {higher} ({done['moved_px']} px in the {main} view) "
                          "and trying again")

    def _centre_on_tissue(self, ctx: JobContext, params: CalibrateAllParams, main: str, at: float, i: int) -> None:
        from retroscope.calibration.common import Session
        from retroscope.calibration.find_tissue import centre_on_tissue

        step = STEPS[i]
        ses = Session(_PhaseContext(ctx, at, at, f"{i + 1}/{len(STEPS)} {step.replace('_', ' ')}"),
                      CalibrationParams(objective=main, config_dir=params.config_dir, camera_mode=params.camera_mode))
        try:
            found = centre_on_tissue(ses)
        except CalibrationError as exc:
            raise CalibrationError(f"calibration chain stopped at step {i + 1} of {len(STEPS)}, {step} ({main}): "
                                   f"{exc}. What to do: {ADVICE[step]}. The steps before it are saved.") from None
        if found["moved"]:
            ctx.progress(at, f"moved to textured tissue ({found['offset_steps']} steps from where the stage was)")

    def _wait_for_slide(self, ctx: JobContext, at: float) -> None:
        """Hand the stage to the user (jog, focus) until told to go on."""
        ctx.progress(at, f"{SLIDE_CHANGE}: put the tissue slide on, centre and focus it, then go on (finish this job's "
                         "wait: POST /jobs/{id}/finish)", {"waiting_for": SLIDE_CHANGE})
        ctx.release_hardware()
        try:
            while not ctx.finish_requested:
                ctx.wait_wall(0.05)
        finally:
            ctx.acquire_hardware()
        ctx.progress(at, "slide changed: going on")


def _higher_objective(kind: str, params: dict, main: str) -> tuple[str, str] | None:
    """(main, the objective the job focuses at) for the jobs that focus at another objective than the main one."""
    if kind == "calibrate.backlash" and "z" in params.get("axes", []):
        higher = params.get("z_objective")
    elif (kind == "calibrate.stage_scale" and params.get("axes") == ["z"]) or kind == "calibrate.offsets":
        higher = params.get("objective")
    else:
        return None
    return (main, higher) if higher and higher != main else None


def _stage_scale_steps(ctx: JobContext, params: CalibrateAllParams, main: str) -> int:
    """`stage_scale_steps`, or fewer where a move that long would carry the image past 30% of the field on this
    stand (from the camera↔stage matrix and µm/step measured so far): the moves must stay measurable."""
    import numpy as np

    from retroscope.motion.controller import matrix_for_mode
    from retroscope.motion.profiles import ProfileStore

    store = ProfileStore(params.config_dir)
    cam = ctx.instrument.camera
    A = matrix_for_mode(store.load_objective(main), cam.mode.name, {m.name: (m.width, m.height) for m in cam.modes})
    if A is None:
        return params.stage_scale_steps
    stage = store.load_stage()
    px_per_step = max(float(np.hypot(*A[:, i])) * stage.axis(a).um_per_step for i, a in enumerate("xy"))
    steps = max(1, min(params.stage_scale_steps, int(0.3 * min(cam.resolution) / px_per_step)))
    if steps < params.stage_scale_steps:
        ctx.progress(ctx._rec.progress, f"stage scale: {steps} steps per move (not {params.stage_scale_steps}: "
                                        "the field would not hold the move)")
    return steps


def _pixel_scale_for(ctx: JobContext, params: CalibrateAllParams, name: str, main: str) -> None:
    """An objective whose own pixel scale could not be measured gets the main objective's, scaled by the engraved
    magnifications and marked `derived_from` it (as the offsets step does), so the z scale can use it."""
    from retroscope.motion.profiles import ProfileStore

    store = ProfileStore(params.config_dir)
    mode = params.camera_mode or ctx.instrument.camera.mode.name
    prof, ref = store.load_objective(name), store.load_objective(main)
    if prof.um_per_px.get(mode) or not ref.um_per_px.get(mode) or name == main or not params.write_profile:
        return
    prof.um_per_px[mode] = ref.um_per_px[mode] * ref.magnification / prof.magnification
    prof.derived_from = main
    store.save_objective(prof)
    ctx.progress(ctx._rec.progress, f"pixel scale {name}: derived from {main} by magnification (not measured)")


def _summary(outcomes: list[StepOutcome]) -> dict:
    """The chain's figures in one place (each step's own result has the rest)."""
    out: dict = {}
    for o in outcomes:
        for r in o.results:
            kind = r.get("kind")
            if kind == "calibrate.pixel_scale":
                out.setdefault("um_per_px", {})[r["objective"]] = r["um_per_px"]
            elif kind == "calibrate.camera_stage":
                out.update(rotation_deg=r["rotation_deg"], flip_x=r["flip_x"], flip_y=r["flip_y"])
            elif kind == "calibrate.stage_scale":
                for a in r["axes"]:
                    out.setdefault("um_per_step", {})[a["axis"]] = a["mean_um_per_step"]
            elif kind == "calibrate.backlash":
                for a in r["axes"]:
                    out.setdefault("backlash_steps", {})[a["axis"]] = a["steps"]
            elif kind == "calibrate.offsets":
                out.setdefault("offsets", {})[r["objective"]] = {"parfocal_um": r["parfocal_um"],
                                                                 "parcentric_um": r["parcentric_um"]}
    return out
