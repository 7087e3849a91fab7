"""The virtual camera sensor: light to electrons to 8-bit numbers, with shot and read noise.

Electrons per pixel = transmittance · vignetting · lamp colour · illumination · exposure/10 ms · 0.85 ·
full well, so clear glass at the reference settings sits near 217 DN in the centre. Noise is Gaussian with
the shot-plus-read variance, drawn afresh for every frame (seeded by the frame index, so runs repeat): no
two frames share any noise at any shift, since noise that moves with the image is what registration must
never be given. A frame's live-view copy (rendered smaller, `stream` > 0) draws its own noise, with the same
variance per pixel at its own size.
"""

from __future__ import annotations

import threading

import cv2
import numpy as np

from retroscope.sim.config import SimConfig

REFERENCE_EXPOSURE_MS = 10.0
GLASS_FILL = 0.85  # share of the full well that clear glass fills at the reference exposure


class Sensor:
    def __init__(self, cfg: SimConfig, seed: int) -> None:
        self.cfg = cfg
        self.seed = seed
        self._gain_maps: dict[tuple, np.ndarray] = {}
        self._local = threading.local()  # per-thread scratch buffers

    def _vignetting(self, w: int, h: int) -> np.ndarray:
        x = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / ((w - 1) / 2)
        y = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / ((h - 1) / 2)
        rho2 = (x[None, :] ** 2 + y[:, None] ** 2) / 2.0  # 1 in the corners
        return 1.0 - self.cfg.optics.vignetting_corner * rho2

    def electrons_per_dn_of_transmittance(self, w: int, h: int, exposure_ms: float, illumination: float) \
            -> np.ndarray:
        """(h, w, 3) float32: electrons collected per unit of uint8 transmittance."""
        key = (w, h, round(exposure_ms, 6), round(illumination, 6))
        g = self._gain_maps.get(key)
        if g is None:
            lamp = np.asarray(self.cfg.optics.lamp_rgb, np.float32)
            scale = (illumination * exposure_ms / REFERENCE_EXPOSURE_MS * GLASS_FILL
                     * self.cfg.camera.full_well_e / 255.0)
            g = (self._vignetting(w, h)[..., None] * lamp * np.float32(scale)).astype(np.float32)
            if len(self._gain_maps) > 16:
                self._gain_maps.clear()
            self._gain_maps[key] = g
        return g

    def expose(self, transmittance: np.ndarray, frame_index: int, exposure_ms: float, gain: float,
               white_balance: tuple[float, float, float], illumination: float, stream: int = 0) -> np.ndarray:
        """RGB uint8 frame from a uint8 transmittance image. `stream`: 0 for the frame itself, k for its live
        view rendered at 1/k of the size (noise independent of the frame's and of every other frame's)."""
        h, w = transmittance.shape[:2]
        dn_per_e = np.asarray(white_balance, np.float64) * gain * 255.0 / self.cfg.camera.full_well_e
        dn_map = self._dn_map(w, h, exposure_ms, illumination, tuple(dn_per_e))
        if not self.cfg.camera.noise:
            return cv2.multiply(transmittance, dn_map, dtype=cv2.CV_8U)
        # Noise-free DN rounded to 8 bits, then shot + read noise with sd looked up per DN value:
        # var_DN = k·DN + (k·read)² for k DN per electron. The rounding is far below the noise.
        buf = self._buffers(h, w)  # intermediates reused: fresh 11 MB arrays per frame cost page faults
        dn0 = cv2.multiply(transmittance, dn_map, dst=buf["dn0"], dtype=cv2.CV_8U)
        sd = cv2.LUT(dn0, self._sd_lut(tuple(dn_per_e)), dst=buf["sd"])
        noise = cv2.multiply(sd, self._noise(buf["normal"], frame_index, stream), dst=buf["noise"])
        return cv2.add(dn0, noise, dtype=cv2.CV_8U)  # a new array: frames are handed out

    def _buffers(self, h: int, w: int) -> dict[str, np.ndarray]:
        bufs = getattr(self._local, "bufs", None)
        if bufs is None or bufs["dn0"].shape[:2] != (h, w):
            bufs = {"dn0": np.empty((h, w, 3), np.uint8), "sd": np.empty((h, w, 3), np.float32),
                    "noise": np.empty((h, w, 3), np.float32), "normal": np.empty((h, w, 3), np.float32)}
            self._local.bufs = bufs
        return bufs

    def _dn_map(self, w, h, exposure_ms, illumination, dn_per_e) -> np.ndarray:
        key = ("dn", w, h, round(exposure_ms, 6), round(illumination, 6), dn_per_e)
        g = self._gain_maps.get(key)
        if g is None:
            g = (self.electrons_per_dn_of_transmittance(w, h, exposure_ms, illumination)
                 * np.asarray(dn_per_e, np.float32)).astype(np.float32)
            self._gain_maps[key] = g
        return g

    def _sd_lut(self, dn_per_e) -> np.ndarray:
        key = ("lut", dn_per_e)
        lut = self._gain_maps.get(key)
        if lut is None:
            k = np.asarray(dn_per_e, np.float32)[None, :]
            dn = np.arange(256, dtype=np.float32)[:, None]
            read = np.float32(self.cfg.camera.read_noise_e)
            lut = np.sqrt(k * dn + (k * read) ** 2).astype(np.float32).reshape(1, 256, 3)
            self._gain_maps[key] = lut
        return lut

    def _noise(self, out: np.ndarray, frame_index: int, stream: int = 0) -> np.ndarray:
        """Fresh standard normal noise for one frame into `out`. OpenCV's generator (per thread, seeded here
        for each frame) is about five times faster than numpy's for a 2.8 M-sample frame."""
        entropy = [self.seed, 11, frame_index] + ([stream] if stream else [])  # stream 0: the stills' seeds as ever
        state = np.random.SeedSequence(entropy).generate_state(1)[0]
        cv2.setRNGSeed(int(state) & 0x7FFFFFFF)
        cv2.randn(out.reshape(out.shape[0], -1), 0.0, 1.0)
        return out
