"""Pixel scale (µm/px) per objective and camera mode.

Automatic: from an image of a stage micrometer. The division period is found by FFT (the strongest
periodic component of the ruler's ticks, refined by maximising the windowed DFT magnitude at non-integer
frequency), and the longer marks every 5 and 10 divisions fix the count: the comb at a tenth of the
frequency must be there, and a strong component at half the frequency means the strongest one was a
harmonic. Both rulers of a crossed micrometer are measured; they must agree.

Manual fallback: two points on the image (px) and the known distance between them (µm).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, Field, model_validator
from scipy.optimize import minimize

from retroscope.acquisition.jobs import Job, JobContext, register_job
from retroscope.calibration.common import CalibrationError, CalibrationParams, Session, now_iso, write_report
from retroscope.imaging.focus import to_luma
from retroscope.motion.profiles import Calibrated

MIN_PERIOD_PX, MAX_PERIOD_PX = 2.2, 80.0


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


def ruler_periods(image: np.ndarray, division_um: float = 10.0) -> dict:
    """Analyse a stage-micrometer image; returns µm/px and the evidence. Raises CalibrationError."""
    g = to_luma(image).astype(np.float64)
    h, w = g.shape
    g = g.max() - g  # ink high
    g -= g.mean()
    if g.std() < 1.0:
        raise CalibrationError("pixel scale: the field is blank (no ruler visible)")
    win = np.outer(np.hanning(h), np.hanning(w))
    gw = g * win
    spec = np.abs(np.fft.fft2(gw))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.fftfreq(w)[None, :]
    fr = np.hypot(fx, fy)
    valid = (fr >= 1.0 / MAX_PERIOD_PX) & (fr <= 1.0 / MIN_PERIOD_PX) & (fx >= 0)
    found = []
    masked = np.where(valid, spec * fr, 0.0)  # whitened: the fine comb, not the broad structure, stands out
    background = float(np.median(masked[valid]))
    for _ in range(2):  # the two rulers
        iy, ix = np.unravel_index(int(np.argmax(masked)), masked.shape)
        k0 = np.array([fx[0, ix], fy[iy, 0]])
        peak = masked[iy, ix]
        if peak < 8 * background:
            break
        background_raw = background / float(fr[iy, ix])
        k, mag = _refine(gw, k0)
        if np.hypot(*(k - k0)) > 2.0 / min(gw.shape):
            k, mag = k0, _dft_mag(gw, *k0)
        for _ in range(3):  # a harmonic? then half the frequency is strong too
            kh, mh = _refine(gw, k / 2)
            if np.hypot(*(kh - k / 2)) > 2.0 / min(gw.shape):  # wandered off to another peak
                kh, mh = k / 2, _dft_mag(gw, *(k / 2))
            if mh <= 0.5 * mag or np.hypot(*kh) < 1.0 / MAX_PERIOD_PX:
                break
            k, mag = kh, mh
        tenth = _dft_mag(gw, *(k / 10))
        fifth = _dft_mag(gw, *(k / 5))
        period = 1.0 / float(np.hypot(*k))
        found.append({"period_px": period, "angle_deg": math.degrees(math.atan2(k[1], k[0])),
                      "peak_over_background": mag / (background_raw + 1e-12),
                      "marks_10": tenth / (background_raw * 10 + 1e-12),
                      "marks_5": fifth / (background_raw * 5 + 1e-12),
                      "um_per_px": division_um / period})
        # suppress this ruler's family (everything within 20° of its direction) and look for the other
        ang = np.degrees(np.arctan2(fy, fx))
        diff = np.abs(((ang - found[-1]["angle_deg"]) + 90) % 180 - 90)
        masked = np.where(diff < 20, 0.0, masked)
    if not found:
        raise CalibrationError("pixel scale: no periodic ruler found in the field (is a stage micrometer "
                               "in view and in focus?)")
    good = [f for f in found if f["marks_10"] > 3 and f["marks_5"] > 3]
    if not good:
        raise CalibrationError("pixel scale: a periodic pattern was found but not the longer marks every 5 "
                               "and 10 divisions, so the division count cannot be fixed (is it a micrometer?)")
    scales = [f["um_per_px"] for f in good]
    spread = (max(scales) - min(scales)) / np.mean(scales) if len(scales) > 1 else 0.0
    if spread > 0.01:
        raise CalibrationError(f"pixel scale: the two rulers disagree by {spread * 100:.1f}% "
                               f"({', '.join(f'{s:.4f}' for s in scales)} µm/px); pixels not square or a bad image")
    return {"um_per_px": float(np.mean(scales)), "rulers": found, "spread": float(spread)}


class PixelScaleParams(CalibrationParams):
    division_um: float = Field(10.0, gt=0, description="micrometer division (µm)")
    points_px: list[tuple[float, float]] | None = Field(None, description="manual: two image points (px)")
    distance_um: float | None = Field(None, gt=0, description="manual: the distance between them (µm)")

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
