"""Backlash width per axis, without an operator.

x and y (at a low-power objective, on any textured specimen): pre-move one way, then reverse in small
increments, imaging after each; the displacement (registration against a reference image, re-based when
it has moved a quarter field) stays flat while the backlash is taken up, then grows. The samples of each
reversal are fitted with a hysteresis branch with compliance — dead band to a knee `k`, then a smooth
(exponential) take-up over `c` steps towards the line `s·(u − b)` — and `b = k + c` is the lost motion.
Several reversals in both directions give the width (mean) and its jitter (SD).

z (at 20x or 40x): on the flank of the focus curve the focus score is a monotonic function of z. A
reference sweep with the slack taken up maps score → z; then the reversals are swept like x and y and
their scores turned into z displacements.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field, model_validator
from scipy.optimize import least_squares

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import (AxisShift, CalibrationError, CalibrationParams, NoFocusPeak, Session,
                                          now_iso, require_axes, takeup_steps, write_report)
from retroscope.imaging.focus import focus_score
from retroscope.motion.profiles import Calibrated


def branch_model(u: np.ndarray, k: float, c: float, s: float) -> np.ndarray:
    """Stage displacement after u steps of drive since a reversal: dead band to k, take-up over c."""
    t = np.maximum(np.asarray(u, float) - k, 0.0)
    c = max(c, 1e-6)
    return s * (t - c * (1.0 - np.exp(-t / c)))


def fit_branch(u: np.ndarray, disp: np.ndarray) -> dict:
    """Fit one reversal branch (u ≥ 0 steps since the reversal, displacement in the move's direction)."""
    u, disp = np.asarray(u, float), np.asarray(disp, float)
    moving = disp > 0.25 * disp.max()
    if disp.max() <= 0 or moving.sum() < 3:
        raise CalibrationError("backlash: the stage did not move after the reversal")
    tail = u >= np.percentile(u, 70)
    s0 = max(np.polyfit(u[tail], disp[tail], 1)[0], 1e-9)
    b0 = float(u[tail].mean() - disp[tail].mean() / s0)
    best = None
    for c0 in (1.0, 5.0, 15.0):
        x0 = [max(b0 - c0, 0.0), c0, s0]
        r = least_squares(lambda p: branch_model(u, *p) - disp, x0, bounds=([0, 0, 0], [u.max(), u.max(), np.inf]))
        if best is None or r.cost < best.cost:
            best = r
    k, c, s = best.x
    resid = branch_model(u, k, c, s) - disp
    return {"b_steps": float(k + c), "knee_steps": float(k), "compliance_steps": float(c), "slope": float(s),
            "rms": float(np.sqrt(np.mean(resid ** 2)))}


class BacklashParams(CalibrationParams):
    axes: list[str] = Field(["x", "y", "z"], description="axes to calibrate")
    increment_steps: int | None = Field(None, ge=1, description="sweep increment (default: x, y 4; z 3)")
    reversals: int = Field(4, ge=1, le=20, description="reversals measured per axis (alternating direction), "
                           "at least")
    se_target_pct: float = Field(4.0, gt=0, le=50, description="go on past `reversals` (in pairs, one each way) "
                                 "until the standard error of the width is within this (% of it), up to "
                                 "max_reversals")
    max_reversals: int = Field(20, ge=1, le=100, description="reversals per axis at most")
    max_sweep_steps: int = Field(800, ge=20, description="give up when no motion within this many steps")
    z_objective: str = Field("20x", description="objective for z (high NA: a steep focus curve)")
    z_search_um: float = Field(55.0, gt=0, le=500, description="z: focus of the z objective is searched "
                               "within ± this (µm) of where the stage is: the switch from the objective focused "
                               "last (in the chain: the z scale's) leaves it out by the difference of two "
                               "parfocal offsets, not yet calibrated (±25 µm each)")


class AxisBacklash(BaseModel):
    axis: str
    steps: float
    sd_steps: float
    branches: list[dict]
    objective: str


class BacklashResult(BaseModel):
    axes: list[AxisBacklash]
    report: str
    # per axis in the API's short form: {"steps", "sd"} (filled from `axes`)
    x: dict | None = None
    y: dict | None = None
    z: dict | None = None

    @model_validator(mode="after")
    def _by_axis(self) -> "BacklashResult":
        for a in self.axes:
            if a.axis in ("x", "y", "z") and getattr(self, a.axis) is None:
                setattr(self, a.axis, {"steps": a.steps, "sd": a.sd_steps})
        return self


class _XYSensor:
    """Displacement along an axis (in steps of nominal scale... in µm) from images."""

    def __init__(self, ses: Session, axis: str) -> None:
        self.ses = ses
        A = ses.require_matrix("backlash")
        self.sensor = AxisShift(A, axis, ses.stage_profile.axis(axis).um_per_step)
        self.um_per_px = 1.0 / math.sqrt(abs(np.linalg.det(A)))
        w, h = ses.camera.resolution
        self.rebase_px = 0.25 * min(w, h)

    def start(self) -> None:
        self.ref = self.ses.snap()
        self.base = 0.0
        self.last = 0.0

    def read(self) -> float | None:
        img = self.ses.snap()
        d = self.sensor.measure_um(self.ref, img)
        if d is None:
            return None
        self.last = self.base + d
        if self.sensor.image_px(d) > self.rebase_px:
            self.ref, self.base = img, self.last
        return self.last


class _ZSensor:
    """z displacement from the focus score on the flank of the focus curve, via a reference sweep."""

    def __init__(self, ses: Session, curve_u: np.ndarray, curve_score: np.ndarray, ups: float) -> None:
        self.ses = ses
        order = np.argsort(curve_score)
        self.score_sorted = curve_score[order]
        self.u_sorted = curve_u[order]
        self.ups = ups

    def start(self) -> None:
        self.u0 = self._z()

    def _z(self) -> float:
        s = np.mean([focus_score(self.ses.snap()) for _ in range(2)])
        return float(np.interp(s, self.score_sorted, self.u_sorted))

    def read(self) -> float:
        return (self._z() - self.u0) * self.ups


def _skip_steps(branches: list[dict], inc: int) -> int:
    """Steps of the dead band a sweep may cross in one command: short of the earliest knee seen by 3 SD of the
    width and two increments. Imaging every increment of a 230-step band cost ~60 frames and registrations a
    reversal, and a flat stretch tells the fit only that the knee is further on; the knee and the take-up
    are still sampled every increment. None before two reversals (no spread yet)."""
    if len(branches) < 2:
        return 0
    bs = np.array([b["b_steps"] for b in branches])
    knee = min(b["knee_steps"] for b in branches)
    skip = int(knee - 3.0 * float(bs.std(ddof=1)) - 2 * inc)
    return skip if skip >= 4 * inc else 0


def _sweep(ses: Session, axis: str, sensor, direction: int, inc: int, max_sweep: int, ups: float,
           onset_um: float, skip: int = 0) -> tuple[np.ndarray, np.ndarray] | tuple[int, None]:
    """One reversal: increments in `direction` until moving well past the take-up; returns (u, displacement).
    `skip`: steps of the dead band crossed in the first command; when the stage has already moved there (the
    jump went past the knee) the branch is unusable: returns (steps commanded, None)."""
    m = ses.motion
    sensor.start()
    us, ds = [0], [0.0]
    u, onset = 0, None
    post = None
    while u < max_sweep:
        step = skip if u == 0 and skip else inc
        m.move_raw_steps(**{"d" + axis: direction * step})
        u += step
        d = sensor.read()
        if d is None:
            continue
        d *= direction
        if u == skip and d > onset_um:
            # on past the take-up, as a measured sweep ends, so the next reversal starts from a full band
            m.move_raw_steps(**{"d" + axis: direction * 80})
            return u + 80, None
        us.append(u)
        ds.append(d)
        if onset is None and d > onset_um:
            onset = u
            post = max(80, int(0.8 * u))
        if onset is not None and u >= onset + post:
            break
    if onset is None:
        raise CalibrationError(f"backlash: {axis} did not move within {max_sweep} steps after the reversal "
                               "(stage not moving, blank field, or a larger backlash: raise max_sweep_steps)")
    return np.array(us, float), np.array(ds) / ups


TAKEUP_SETTLED = 5.0  # compliance lengths past the knee before reversing: e^-5, under 1 % of it left


def _finish_takeup(ses: Session, axis: str, direction: int, fit: dict, u: int) -> int:
    """Drive on (unimaged) until the take-up is complete, so the next reversal starts from a full band; the
    steps driven. A compliant stage takes the last of its band up exponentially over `compliance` steps: a
    sweep that ends 80 steps past the onset left a 44-step compliance 16 % short of its band, and the next
    reversal's lost motion came out that much short (bench generalize seed 0, microscope 6: y −15 %)."""
    extra = int(math.ceil(fit["knee_steps"] + TAKEUP_SETTLED * fit["compliance_steps"] - u))
    if extra > 0:
        ses.motion.move_raw_steps(**{"d" + axis: direction * extra})
    return max(extra, 0)


def _centre_sweeps(ses: Session, axis: str, direction: int, net: int, fit: dict, swept: int) -> int:
    """After the first reversal: on in its direction until the sweeps to come swing about the user's spot; the
    steps driven. Each sweep moves the stage by what it drove less the band, one way and then back, and the
    take-up before the first one put the stage 2-3 bands to one side, so the field walked up to a field from
    the spot, off the tissue found on a sparse section (bench generalize seed 1, microscope 4: x 211 steps,
    "did not move after the reversal"). Where the stage is, is the counter's guess: the user's slack is
    unknown, taken as half the band."""
    b = fit["b_steps"]
    here = direction * net - b / 2  # the stage's offset from the spot, in steps along `direction`
    on = int(round((swept - b) / 2 - here))
    if on > 0:
        ses.motion.move_raw_steps(**{"d" + axis: direction * on})
    return direction * max(on, 0)


def _enough(branches: list[dict], params: BacklashParams) -> bool:
    """`reversals` at least, then on in pairs until the width's standard error is within `se_target_pct` (or
    max_reversals): the lost motion varies from one reversal to the next by several steps, which four
    reversals leave at ±15% of a narrow band."""
    n = len(branches)
    if n < params.reversals:
        return False
    if n >= max(params.reversals, params.max_reversals):
        return True
    if n % 2 or n < 2:
        return False
    bs = np.array([b["b_steps"] for b in branches])
    return bool(bs.std(ddof=1) / math.sqrt(n) <= params.se_target_pct / 100 * max(abs(bs.mean()), 1.0))


def _return_to(ses: Session, axis: str, sensor: "_XYSensor", home: np.ndarray, net: int, take: int,
               width_steps: float) -> None:
    """Back to the spot the user centred: the sweeps walk the stage a field or more away, and the offsets step
    after this one needs that spot. By the counter first (approached from below), then by the view: the
    slack the user left is unknown, so the counter alone misses by up to the width; a few corrections, each
    backing off by the width just measured (a long take-up move errs by 2% of its length)."""
    m, ups = ses.motion, ses.stage_profile.axis(axis).um_per_step
    m.move_raw_steps(**{"d" + axis: -net - take})
    m.move_raw_steps(**{"d" + axis: take})
    back = int(math.ceil(1.5 * width_steps + 20))
    for _ in range(3):
        um = sensor.sensor.measure_um(home, ses.snap())
        steps = 0 if um is None else int(round(-um / ups))
        if steps > 0:  # on in the direction the slack is taken up
            m.move_raw_steps(**{"d" + axis: steps})
        elif steps < 0:  # past it, and back up to it
            m.move_raw_steps(**{"d" + axis: steps - back})
            m.move_raw_steps(**{"d" + axis: back})
        else:
            break


@register_job
class BacklashJob(Job):
    kind = "calibrate.backlash"
    Params = BacklashParams
    Result = BacklashResult

    def run(self, ctx: JobContext, params: BacklashParams) -> BacklashResult:
        require_axes("backlash", params.axes, "xyz")
        ses = Session(ctx, params)
        results: list[AxisBacklash] = []
        raw: dict[str, list] = {}
        n_axes = len(params.axes)
        for ai, axis in enumerate(params.axes):
            ax = ses.stage_profile.axis(axis)
            ups = ax.um_per_step
            if axis == "z":
                sensor, ses_z = self._z_setup(ctx, ses, params)
                inc = params.increment_steps or 3
                onset_um = 0.08 * ses_z.objective.dof_um
                objective = ses_z.objective_name
                use = ses_z
            else:
                use = ses
                sensor = _XYSensor(ses, axis)
                inc = params.increment_steps or 4
                upp = sensor.um_per_px
                onset_um = max(3.0 * upp, 3.0)
                objective = ses.objective_name
                take = int(min(params.max_sweep_steps, max(takeup_steps(ax), 3 * ax.backlash_steps)))
                home = ses.snap()
                ses.motion.move_raw_steps(**{"d" + axis: -take})
            branches, samples = [], []
            net = -take if axis != "z" else 0  # raw steps commanded since the user's spot
            direction = -1 if axis == "z" else 1  # z ends its reference sweep going up
            overshot = 0
            while not _enough(branches, params):
                k = len(branches)
                ctx.progress((ai + min(k, params.reversals - 1) / params.reversals) / n_axes * 0.95,
                             f"{axis}: reversal {k + 1}")
                skip = _skip_steps(branches, inc) if overshot < 2 else 0  # twice past the knee: no more jumps
                u, d = _sweep(use, axis, sensor, direction, inc, params.max_sweep_steps, ups, onset_um, skip)
                if d is None:  # the jump went past the knee: this reversal is not measured, the next one is
                    overshot += 1
                    net += direction * int(u)
                    direction = -direction
                    continue
                fit = fit_branch(u, d)
                fit["direction"] = direction
                branches.append(fit)
                samples.append({"u": u.tolist(), "d_steps": d.tolist(), "direction": direction})
                # (z: its sweeps stay on the focus flank the reference sweep mapped; its compliance is small)
                done = _finish_takeup(use, axis, direction, fit, int(u[-1])) if axis != "z" else 0
                net += direction * (int(u[-1]) + done)
                if axis != "z" and len(branches) == 1:
                    net += _centre_sweeps(ses, axis, direction, net, fit, int(u[-1]) + done)
                direction = -direction
            if axis != "z":
                _return_to(ses, axis, sensor, home, net, take, float(np.mean([b["b_steps"] for b in branches])))
            bs = np.array([b["b_steps"] for b in branches])
            mean = float(bs.mean())
            sd = float(bs.std(ddof=1)) if len(bs) > 1 else 0.0
            if not 0 <= mean < params.max_sweep_steps:
                raise CalibrationError(f"backlash: {axis} width {mean:.1f} steps is implausible")
            results.append(AxisBacklash(axis=axis, steps=mean, sd_steps=sd, branches=branches, objective=objective))
            raw[axis] = samples
            if axis == "z" and ses_z is not ses:
                ctx.instrument.nosepiece.set_active(ses.objective_name)

        def plot_loop(axp):
            for r in results:
                pos, cmd = 0.0, 0.0
                xs, ys = [], []
                for s in raw[r.axis]:
                    u, d, di = np.array(s["u"]), np.array(s["d_steps"]), s["direction"]
                    xs.extend(cmd + di * u)
                    ys.extend(pos + di * d)
                    cmd, pos = xs[-1], ys[-1]
                axp.plot(xs, ys, ".-", ms=3, label=f"{r.axis}: b = {r.steps:.1f} ± {r.sd_steps:.1f} steps")
            axp.set_xlabel("commanded (steps)")
            axp.set_ylabel("measured stage position (steps)")
            axp.set_title("hysteresis loops")
            axp.legend()

        def plot_fit(axp):
            for r in results:
                for s, b in zip(raw[r.axis], r.branches):
                    u, d = np.array(s["u"]), np.array(s["d_steps"])
                    line = axp.plot(u, d, ".", ms=3)[0]
                    uu = np.linspace(0, u.max(), 200)
                    axp.plot(uu, branch_model(uu, b["knee_steps"], b["compliance_steps"], b["slope"]),
                             color=line.get_color(), lw=1)
            axp.set_xlabel("steps since reversal")
            axp.set_ylabel("displacement (steps)")
            axp.set_title("reversal branches and fits")

        def plot_resid(axp):
            for r in results:
                for s, b in zip(raw[r.axis], r.branches):
                    u, d = np.array(s["u"]), np.array(s["d_steps"])
                    axp.plot(u, d - branch_model(u, b["knee_steps"], b["compliance_steps"], b["slope"]), ".", ms=3,
                             label=r.axis)
            axp.set_xlabel("steps since reversal")
            axp.set_ylabel("residual (steps)")
            axp.set_title("fit residuals")

        report = write_report(ses.store, "backlash", ses.objective_name,
                              {"axes": [r.model_dump() for r in results], "samples": raw},
                              {"hysteresis": plot_loop, "fits": plot_fit, "residuals": plot_resid})

        def update(p):
            for r in results:
                a = p.axis(r.axis)
                a.backlash_steps = r.steps
                a.backlash_sd_steps = r.sd_steps
                a.calibration["backlash"] = Calibrated(
                    value_kind="backlash", when=now_iso(),
                    confidence=float(max(0.0, 1 - (r.sd_steps / max(r.steps, 1)))), report=str(report),
                    detail={"reversals": len(r.branches), "objective": r.objective})

        ses.reload_and_save_stage(update)
        ctx.progress(1.0, "done")
        return BacklashResult(axes=results, report=str(report))

    def _z_setup(self, ctx: JobContext, ses: Session, params: BacklashParams):
        """Switch to the z objective, find focus, go to the flank, record score(z) with the slack taken up."""
        inst = ctx.instrument
        if params.z_objective not in inst.nosepiece.names:
            raise CalibrationError(f"backlash: z_objective {params.z_objective!r} is not one of {inst.nosepiece.names}")
        zp = CalibrationParams(objective=params.z_objective, config_dir=params.config_dir, write_profile=False)
        ses_z = Session(ctx, zp)
        ses_z.motion = ses.motion  # one motion model for the stage
        ax = ses.stage_profile.z
        ups = ax.um_per_step
        dof = ses_z.objective.dof_um
        m = ses.motion
        # ± the larger of 4 DOF and z_search_um (a fixed ±4 DOF is ±5 µm at 40x: a parfocal offset of 9 µm
        # left the peak outside it), in at most ~80 frames
        span_um = max(4 * dof, params.z_search_um)
        step = max(1, int(round(max(0.5 * dof, span_um / 40) / ups)))
        span = int(round(span_um / ups))
        take = takeup_steps(ax)
        m.move_raw_steps(dz=-(span + take))
        m.move_raw_steps(dz=take)
        zs, scores = [], []
        for k in range(2 * span // step + 1):
            ctx.check_cancelled()
            scores.append(focus_score(ses_z.snap()))
            zs.append(k * step)
            m.move_raw_steps(dz=step)
        scores = np.array(scores)
        if scores.max() <= 0 or scores.max() < 1.5 * np.median(scores):
            raise NoFocusPeak(f"backlash: no focus peak found for z within ±{span_um:.0f} µm with "
                              f"{params.z_objective} (blank field, or far from focus: focus on a textured "
                              "spot first, or raise z_search_um)")
        ipk = int(np.argmax(scores))
        # now at zs[-1] + step; the flank centre 1.5 DOF above the peak
        here = zs[-1] + step
        flank = zs[ipk] + int(round(1.5 * dof / ups))
        length = int(max(1.6 * ax.backlash_steps + 80, 0.8 * dof / ups))
        start = flank - length // 2
        m.move_raw_steps(dz=start - here - take)
        m.move_raw_steps(dz=take)
        inc = params.increment_steps or 3
        us, ss = [], []
        for k in range(length // inc + 1):
            us.append(k * inc)
            ss.append(np.mean([focus_score(ses_z.snap()) for _ in range(2)]))
            m.move_raw_steps(dz=inc)
        us, ss = np.array(us, float), np.array(ss)
        coef = np.polyfit(us, ss, 3)
        fine = np.linspace(0, us.max(), 400)
        smooth = np.polyval(coef, fine)
        if not np.all(np.diff(smooth) < 0):
            raise CalibrationError("backlash: the focus score is not monotonic on the flank used for z "
                                   "(too little texture, or the focus curve too flat)")
        sensor = _ZSensor(ses_z, fine, smooth, 1.0)  # displacement in steps
        # the sensor returns steps; _sweep divides by ups: give it ups=1 through a wrapper
        return _StepsToUm(sensor, ups), ses_z


class _StepsToUm:
    def __init__(self, sensor: _ZSensor, ups: float) -> None:
        self.sensor, self.ups = sensor, ups

    def start(self) -> None:
        self.sensor.start()

    def read(self) -> float:
        return self.sensor.read() * self.ups
