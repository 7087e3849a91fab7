"""Geometry and optics of the virtual microscope: where each pixel looks, and how blurred it is.

Conventions (DESIGN.md): `[dx_px, dy_px] = A · [dx_um, dy_um]` says how image content moves when the stage
moves; the specimen is fixed to the stage, so content moves with it and `A = R(θ)·F / µm_per_px`, θ the
camera rotation and F the flips. The field centre of an objective sits at its parcentric offset (stage
frame, µm) from the 4x centre, so at stage position `s` the centre shows specimen point `pc − s`.

The focus surface is a property of the slide. It is written in the stage frame: `focus_z_um(x, y)` is the
stage z that brings the section mid-plane into focus at the field centre when the stage is at (x, y) under
the 4x; other objectives add their parfocal offset and see it through their parcentric offset.
"""

from __future__ import annotations

import math

import numpy as np

from retroscope.sim.config import SimConfig


class Optics:
    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        th = math.radians(cfg.optics.camera_rotation_deg)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        flips = np.diag([-1.0 if cfg.optics.flip_x else 1.0, -1.0 if cfg.optics.flip_y else 1.0])
        self.rf = rot @ flips  # stage frame -> image frame, unit scale
        self.rf_inv = np.linalg.inv(self.rf)

    def um_per_px(self, objective: str, binning: int = 1) -> float:
        return self.cfg.optics.objectives[objective].um_per_px * binning

    def matrix(self, objective: str, binning: int = 1) -> np.ndarray:
        """The true camera↔stage matrix A (px per µm) of this objective and binning."""
        return self.rf / self.um_per_px(objective, binning)

    def centre_specimen_um(self, stage_xy: tuple[float, float], objective: str) -> np.ndarray:
        """Specimen point (µm) seen at the field centre."""
        pc = self.cfg.optics.objectives[objective].parcentric_um
        return np.array([pc[0] - stage_xy[0], pc[1] - stage_xy[1]])

    def surface_z_um(self, u_x: np.ndarray | float, u_y: np.ndarray | float) -> np.ndarray | float:
        """Focus of the mid-plane for slide coordinate u = −(specimen point), stage frame, µm."""
        fs = self.cfg.focus_surface
        xm, ym = np.asarray(u_x) / 1000.0, np.asarray(u_y) / 1000.0
        return fs.z0_um + fs.tilt_um_per_mm[0] * xm + fs.tilt_um_per_mm[1] * ym + \
            fs.curvature_um_per_mm2 * (xm * xm + ym * ym)

    def focus_z_um(self, x_um: float, y_um: float, objective: str = "4x") -> float:
        """Ground truth: stage z that focuses the mid-plane at the field centre with the stage at (x, y)."""
        obj = self.cfg.optics.objectives[objective]
        m = self.centre_specimen_um((x_um, y_um), objective)
        return float(self.surface_z_um(-m[0], -m[1])) + obj.parfocal_um

    def sigma_px(self, objective: str, defocus_um: np.ndarray | float, binning: int = 1) -> np.ndarray | float:
        """Gaussian blur (px) for a defocus: diffraction in quadrature with the geometric blur disc.

        The disc radius is |Δz|·tan(asin NA); its Gaussian equivalent has σ ≈ radius / 2. Diffraction:
        σ ≈ 0.21 λ / NA. At |Δz| = DOF the geometric term dominates at every NA.
        """
        obj = self.cfg.optics.objectives[objective]
        upp = obj.um_per_px * binning
        s0 = 0.21 * self.cfg.optics.wavelength_um / obj.na
        geo = 0.5 * np.abs(defocus_um) * math.tan(math.asin(min(obj.na, 0.99)))
        return np.sqrt(s0 * s0 + geo * geo) / upp
