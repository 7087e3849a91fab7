"""Pixel scale (µm/px) per objective and camera mode.

Automatic: from an image of a stage micrometer. The strongest periodic component of the ruler's ticks is
found by FFT and refined by maximising the windowed DFT magnitude at non-integer frequency. It may be the
division, a harmonic of it or of the 100 µm marks: each candidate is tested on the ruler's own pixels
(`comb_evidence`: a tick at the same phase in every division, the longer marks every 5 and 10 divisions),
and the first that is a ruler's division is kept; its period is then fitted to the ticks' positions. A
field where no candidate passes (tissue, glass, dust) is refused with advice, never measured. Both rulers
of a crossed micrometer are measured; they must cross at a right angle and agree.

Manual fallback: two points on the image (px) and the known distance between them (µm).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from pydantic import BaseModel, Field, model_validator
from scipy.optimize import minimize

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import CalibrationError, CalibrationParams, Session, now_iso, write_report
from retroscope.imaging.focus import to_luma
from retroscope.motion.profiles import Calibrated

MIN_PERIOD_PX, MAX_PERIOD_PX = 2.2, 80.0
TICK_FIT_MIN_PERIOD_PX = 8.0  # see _fit_ticks


def _dft_mag(img: np.ndarray, kx: float, ky: float) -> float:
    h, w = img.shape
    ex = np.exp(-2j * np.pi * kx * np.arange(w))
    ey = np.exp(-2j * np.pi * ky * np.arange(h))
    return float(abs(ey @ img @ ex))


def _refine(gw: np.ndarray, k0: np.ndarray) -> tuple[np.ndarray, float]:
    """The frequency near k0 where the windowed DFT magnitude peaks (to ~1e-6 cycles/px)."""
    h, w = gw.shape
    k0 = np.asarray(k0, float)
    res = minimize(lambda k: -_dft_mag(gw, k[0], k[1]), k0, method="Nelder-Mead",
                   options={"xatol": 1e-7, "fatol": 1e-3, "maxiter": 400,
                            "initial_simplex": [k0, k0 + [0.5 / w, 0], k0 + [0, 0.5 / h]]})
    return res.x, float(-res.fun)


def _phase_map(shape: tuple[int, int], k: np.ndarray) -> np.ndarray:
    h, w = shape
    return np.arange(w)[None, :] * k[0] + np.arange(h)[:, None] * k[1]


def _ruler_band(g: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The pixels of the ruler whose ticks make the comb at frequency k: where the comb's local amplitude is
    high, widened by six divisions so the longer marks every 5 and 10 divisions are inside."""
    period = 1.0 / float(np.hypot(*k))
    z = g * np.exp(-2j * np.pi * _phase_map(g.shape, k))
    sigma = 1.5 * period
    amp = np.hypot(cv2.GaussianBlur(z.real, (0, 0), sigma), cv2.GaussianBlur(z.imag, (0, 0), sigma))
    core = (amp > 0.25 * float(np.percentile(amp, 99.5))).astype(np.uint8)
    r = int(math.ceil(6 * period))
    return cv2.dilate(core, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0


def comb_evidence(g: np.ndarray, k: np.ndarray, band: np.ndarray) -> dict:
    """Is 1/|k| one division of a ruler? The ruler's pixels cut into divisions of period 1/|k|, ten slots in
    turn, and each slot's tick measured as the slot's Fourier component at k (robust to the few phases a
    fine comb's pixels sample).

    On a micrometer every division has a tick at the same phase and the marks every 5 and 10 divisions are
    longer. A period of two divisions holds two ticks half a period apart that cancel, half a division
    leaves every other slot empty, and tissue's texture has no coherent comb: each is refused."""
    u = _phase_map(g.shape, k)[band]
    v = g[band] - g[band].mean()
    z = v * np.exp(-2j * np.pi * u)
    z0 = np.sum(z)
    near = np.rint(u + np.angle(z0) / (2 * np.pi))  # ticks at integer phase
    divisions = int(np.ptp(near)) + 1 if near.size else 0
    slot = np.mod(near, 10).astype(int)
    count = np.bincount(slot, minlength=10)
    if divisions < 20 or (count == 0).any():
        return {"ok": False, "divisions": divisions}
    zs = (np.bincount(slot, weights=z.real, minlength=10) + 1j * np.bincount(slot, weights=z.imag, minlength=10))
    zs = zs / count * np.exp(-1j * np.angle(z0))
    tick = np.abs(zs)
    n10 = int(np.argmax(tick))
    # the minor ticks between the 5 and 10 marks; the numbers beside the 10 mark reach its neighbours
    minor = float(np.median(tick[[(n10 + d) % 10 for d in (3, 4, 6, 7)]])) + 1e-12
    ev = {"divisions": divisions,
          "tick_contrast": float(np.median(tick) / (float(v.std()) + 1e-12)),
          "coherence": float(abs(zs.sum()) / tick.sum()),  # every tick at the same phase: 1
          "weakest_tick": float(tick.min() / minor),
          "marks_10": float(tick[n10] / minor), "marks_5": float(tick[(n10 + 5) % 10] / minor)}
    # Measured on drawn stands: a ruler's division 0.05-0.14 and 0.86-0.96, a wrong multiple of it or tissue
    # ≤ 0.02 or ≤ 0.62 (coherence).
    ev["ok"] = bool(ev["tick_contrast"] > 0.03 and ev["coherence"] > 0.8 and ev["marks_10"] > 1.3
                    and ev["marks_5"] > 1.15)
    return ev


def _fit_ticks(g: np.ndarray, k: np.ndarray, band: np.ndarray) -> np.ndarray:
    """k made exact from where each division's tick is: every tick's phase measured piece by piece along its
    length, and the drift of those phases across the ruler fitted (the period's error) with each piece along
    the ticks given an offset of its own. The spectrum's peak alone is pulled by the lines a tenth of a division
    away when few divisions are in view (0.2-0.3% at 40x). Its direction is off by up to ~1°, so a tick's phase
    changes along its length: where the field's edge cuts the ticks at a slant (a ruler near 45°) the part of
    each tick in view shifts from division to division, a drift across the ruler that is not the period's
    (−0.5% at 40x, 44.5°, when each division's phase was taken over the whole tick); compared piece by piece,
    the same stretch of every tick, the direction's error is a constant. Fine combs (many divisions, the pull
    negligible; few pixels a division to place a tick) keep k."""
    if 1.0 / float(np.hypot(*k)) < TICK_FIT_MIN_PERIOD_PX:
        return k
    ys, xs = np.nonzero(band)
    for _ in range(2):
        kn = float(np.hypot(*k))
        u = xs * k[0] + ys * k[1]
        t = (ys * k[0] - xs * k[1]) / kn  # along the ticks (px)
        v = g[ys, xs] - g[ys, xs].mean()
        z = v * np.exp(-2j * np.pi * u)
        z0 = np.sum(z)
        near = np.rint(u + np.angle(z0) / (2 * np.pi))
        idx = (near - near.min()).astype(int)
        zn = np.bincount(idx, weights=z.real) + 1j * np.bincount(idx, weights=z.imag)
        med = np.median(np.abs(zn[np.abs(zn) > 0]))
        tick = (np.abs(zn) > 0.3 * med) & (np.abs(zn) < 4 * med)  # a tick, not the crossing ruler's base line
        if tick.sum() < 10:
            return k
        piece = np.floor((t - t.min()) * kn).astype(int)  # one period long
        npieces = int(piece.max()) + 1
        keep = tick[idx]
        cell = idx[keep] * npieces + piece[keep]
        zc = np.bincount(cell, weights=z[keep].real) + 1j * np.bincount(cell, weights=z[keep].imag)
        used = np.nonzero(zc)[0]
        amp = np.abs(zc[used])
        used = used[amp > 0.25 * np.percentile(amp, 90)]  # past the ticks' ends: glass, noise of any phase
        n, j = used // npieces, used % npieces
        counts = np.bincount(j, minlength=npieces)
        used, n, j = used[counts[j] >= 3], n[counts[j] >= 3], j[counts[j] >= 3]  # a piece seen on ≥ 3 ticks
        if np.unique(n).size < 10:
            return k
        d = -np.angle(zc[used] * np.conj(z0)) / (2 * np.pi)  # each piece's tick offset from its integer (cycles)
        slots, jj = np.unique(j, return_inverse=True)
        design = np.zeros((used.size, slots.size + 1))
        design[np.arange(used.size), jj] = 1.0
        design[:, -1] = n
        w = np.abs(zc[used])
        fit = np.ones(used.size, bool)
        for _ in range(3):  # robust to the pieces the numbers or dust disturb
            coef = np.linalg.lstsq(design[fit] * w[fit, None], d[fit] * w[fit], rcond=None)[0]
            r = d - design @ coef
            fit = np.abs(r) < 4 * 1.4826 * (float(np.median(np.abs(r))) + 1e-9)
        eps = float(coef[-1])
        if abs(eps) > 0.005:  # more than the spectrum's peak can be off: not a tick drift
            return k
        k = k / (1.0 + eps)
    return k


# The strongest comb line is one division's frequency, or its 2nd or 3rd harmonic (narrow ticks), or the 5th
# harmonic of the 100 µm marks: the division is the first of these, coarsest first, that passes
# `comb_evidence` (a multiple of the division fails it; a third of one can pass, as a comb of its own).
DIVISION_CANDIDATES = (1.0 / 3.0, 0.5, 1.0, 2.0)
NO_RULER_ADVICE = "put the stage micrometer in, centre its rulers and focus"


def ruler_periods(image: np.ndarray, division_um: float = 10.0) -> dict:
    """Analyse a stage-micrometer image; returns µm/px and the evidence. Raises CalibrationError."""
    g = to_luma(image).astype(np.float64)
    h, w = g.shape
    g = g.max() - g  # ink high
    g -= g.mean()
    if g.std() < 1.0:
        raise CalibrationError(f"pixel scale: the field is blank (no ruler found: {NO_RULER_ADVICE})")
    win = np.outer(np.hanning(h), np.hanning(w))
    gw = g * win
    spec = np.abs(np.fft.fft2(gw))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    fr = np.hypot(fx, fy)
    valid = (fr >= 1.0 / MAX_PERIOD_PX) & (fr <= 1.0 / MIN_PERIOD_PX) & (fx >= 0)
    found, rejected = [], []
    masked = np.where(valid, spec * fr, 0.0)  # whitened: the fine comb, not the broad structure, stands out
    background = float(np.median(masked[valid]))
    tol = 2.0 / min(gw.shape)
    ang = np.degrees(np.arctan2(fy, fx))
    for _ in range(2):  # the two rulers
        iy, ix = np.unravel_index(int(np.argmax(masked)), masked.shape)
        k0 = np.array([fx[0, ix], fy[iy, 0]])
        peak = masked[iy, ix]
        if peak < 8 * background:
            break
        background_raw = background / float(fr[iy, ix])
        k, _ = _refine(gw, k0)
        if np.hypot(*(k - k0)) > tol:
            k = k0
        # suppress this comb's direction (everything within 20° of it) before looking for the other ruler
        diff = np.abs(((ang - math.degrees(math.atan2(k[1], k[0]))) + 90) % 180 - 90)
        masked = np.where(diff < 20, 0.0, masked)
        band = _ruler_band(g, k)
        for m in DIVISION_CANDIDATES:
            kd = k * m
            if not 1.0 / MAX_PERIOD_PX <= np.hypot(*kd) <= 1.0 / MIN_PERIOD_PX:
                continue
            ev = comb_evidence(g, kd, band)
            if ev["ok"]:
                break
        else:
            rejected.append(1.0 / float(np.hypot(*k)))
            continue
        kd = _fit_ticks(g, kd, band)
        mag = _dft_mag(gw, *kd)
        period = 1.0 / float(np.hypot(*kd))
        found.append({"period_px": period, "angle_deg": math.degrees(math.atan2(kd[1], kd[0])),
                      "peak_over_background": mag / (background_raw + 1e-12), **ev,
                      "um_per_px": division_um / period})
    if not found:
        seen = (f" (a periodic pattern of {', '.join(f'{p:.1f}' for p in rejected)} px is not a ruler's divisions "
                f"with longer marks every 5 and 10)") if rejected else ""
        raise CalibrationError(f"pixel scale: no ruler found{seen}: {NO_RULER_ADVICE}")
    if len(found) == 2:
        between = abs(((found[0]["angle_deg"] - found[1]["angle_deg"]) + 90) % 180 - 90)
        if abs(between - 90) > 3:
            raise CalibrationError(f"pixel scale: the two rulers cross at {between:.1f}°, not 90°: a bad image "
                                   f"or not a crossed micrometer; {NO_RULER_ADVICE}")
    scales = [f["um_per_px"] for f in found]
    spread = (max(scales) - min(scales)) / np.mean(scales) if len(scales) > 1 else 0.0
    if spread > 0.01:
        raise CalibrationError(f"pixel scale: the two rulers disagree by {spread * 100:.1f}% "
                               f"({', '.join(f'{s:.4f}' for s in scales)} µm/px); pixels not square or a bad image")
    weights = [f["divisions"] for f in found]  # the ruler across the longer side of the field holds more
    return {"um_per_px": float(np.average(scales, weights=weights)), "rulers": found, "spread": float(spread)}


class PixelScaleParams(CalibrationParams):
    division_um: float = Field(10.0, gt=0, description="micrometer division (µm)")
    points_px: list[tuple[float, float]] | None = Field(None, description="manual: two image points (px)")
    distance_um: float | None = Field(None, gt=0, description="manual: the distance between them (µm)")
    focus_search_um: float = Field(30.0, ge=0, le=500, description="no ruler in the first view: focus within ± "
                                   "this (µm) and look again (an objective switched to from the one the user "
                                   "focused with is out by its parfocal offset; 0: never)")

    @model_validator(mode="after")
    def _manual(self):
        if (self.points_px is None) != (self.distance_um is None):
            raise ValueError("the manual fallback needs both points_px and distance_um")
        if self.points_px is not None and len(self.points_px) != 2:
            raise ValueError("points_px must be two (x, y) points")
        return self


class PixelScaleResult(BaseModel):
    objective: str
    camera_mode: str
    um_per_px: float
    method: str
    confidence: float
    report: str
    detail: dict


def _refocus(ctx: JobContext, ses: Session, search_um: float, why: CalibrationError) -> np.ndarray:
    """Focus within ±search_um of where the stage is and return the new view; no focus peak: the first
    error (no ruler), whose advice is the right one."""
    from retroscope.calibration.offsets import best_focus, move_to_focus

    ctx.progress(0.45, f"no ruler in view: focusing {ses.objective_name} within ±{search_um:g} µm")
    try:
        z = best_focus(ses, ses.motion.position_um()[2], search_um, ses.objective.dof_um)
    except CalibrationError:
        raise why from None
    move_to_focus(ses, z)
    return ses.snap()


@register_job
class PixelScaleJob(Job):
    kind = "calibrate.pixel_scale"
    Params = PixelScaleParams
    Result = PixelScaleResult

    def run(self, ctx: JobContext, params: PixelScaleParams) -> PixelScaleResult:
        ses = Session(ctx, params)
        ctx.progress(0.05, f"pixel scale of {ses.objective_name} in mode {ses.mode}")
        if params.points_px is not None:
            (x1, y1), (x2, y2) = params.points_px
            dist_px = math.hypot(x2 - x1, y2 - y1)
            if dist_px < 20:
                raise CalibrationError(f"pixel scale: the two points are only {dist_px:.1f} px apart (need ≥ 20)")
            upp = params.distance_um / dist_px
            detail = {"distance_px": dist_px, "distance_um": params.distance_um}
            method, conf = "two_points", 0.5
            image = None
        else:
            image = ses.snap()
            ctx.progress(0.4, "finding the ruler period")
            try:
                detail = ruler_periods(image, params.division_um)
            except CalibrationError as exc:
                if not params.focus_search_um:
                    raise
                image = _refocus(ctx, ses, params.focus_search_um, exc)
                detail = ruler_periods(image, params.division_um)
            upp = detail["um_per_px"]
            method = "micrometer_fft"
            conf = float(min(1.0, 0.5 + 0.5 * len(detail["rulers"]) / 2) * (1 - min(detail["spread"] * 50, 0.5)))
        mag = ses.objective.magnification
        if not (0.5 / mag <= upp <= 200.0 / mag):
            raise CalibrationError(f"pixel scale: {upp:.4g} µm/px is implausible for a {mag:g}x objective")
        plots = {}
        if image is not None:
            def draw(ax, img=image, d=detail):
                ax.imshow(img)
                ax.set_title(f"{ses.objective_name} {ses.mode}: {d['um_per_px']:.4f} µm/px")
            plots["image"] = draw
        report = write_report(ses.store, "pixel_scale", ses.objective_name,
                              {"camera_mode": ses.mode, "um_per_px": upp, "method": method, "confidence": conf,
                               "detail": detail}, plots)
        cal = Calibrated(value_kind="pixel_scale", when=now_iso(), confidence=conf, report=str(report),
                         detail={"camera_mode": ses.mode, "method": method})

        def update(p):
            p.um_per_px[ses.mode] = upp
            p.calibration[f"pixel_scale.{ses.mode}"] = cal
            p.derived_from = ""

        ses.reload_and_save_objective(update)
        ctx.progress(1.0, f"{upp:.5f} µm/px")
        return PixelScaleResult(objective=ses.objective_name, camera_mode=ses.mode, um_per_px=upp, method=method,
                                confidence=conf, report=str(report), detail=detail)
