"""Pure image corrections of the capture pipeline: dark frame, flat field, white balance.

Arrays in, arrays out; no devices, no files. Frames are RGB uint8 `(rows, cols, 3)`; references are float32
averages of several frames (the noise of one frame would otherwise be printed into every corrected image).
"""

from __future__ import annotations

import cv2
import numpy as np

FLAT_FLOOR = 1.0  # DN: a flat darker than this (after the dark) is treated as this, not divided by ~0
FLAT_NORM_PERCENTILE = 98.0  # the flat's bright level that a corrected blank field is brought to


def average_frames(frames: list[np.ndarray]) -> np.ndarray:
    """float32 mean of equally shaped frames."""
    if not frames:
        raise ValueError("frames: need at least one frame")
    acc = np.zeros(frames[0].shape, np.float64)
    for f in frames:
        if f.shape != frames[0].shape:
            raise ValueError(f"frames: all frames must have one shape (got {f.shape} and {frames[0].shape})")
        acc += f
    return (acc / len(frames)).astype(np.float32)


def smooth_flat(flat: np.ndarray, sigma_px: float) -> np.ndarray:
    """Blur a flat so that dust on the slide and leftover noise do not end up in the correction.

    The shading (vignetting, uneven lamp) is smooth; dust on the sensor is not, and a strong blur also
    blurs it away: `sigma_px=0` keeps the flat as averaged.
    """
    if sigma_px < 0:
        raise ValueError(f"sigma_px: must be >= 0 (got {sigma_px})")
    if sigma_px == 0:
        return flat.astype(np.float32)
    return cv2.GaussianBlur(flat.astype(np.float32), (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def flat_field_gain(flat: np.ndarray, dark: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel, per-channel gain that makes the blank field uniform at its bright (98th percentile) level."""
    f = flat.astype(np.float32) - (dark.astype(np.float32) if dark is not None else 0.0)
    f = np.maximum(f, FLAT_FLOOR)
    return (flat_level(f) / f).astype(np.float32)


def flat_level(flat: np.ndarray) -> np.ndarray:
    """Per channel, the level a corrected blank field is brought to (the flat's bright percentile)."""
    f = np.asarray(flat, np.float32)
    return np.percentile(f.reshape(-1, f.shape[-1]), FLAT_NORM_PERCENTILE, axis=0).astype(np.float32)


def correct_frame(raw: np.ndarray, *, dark: np.ndarray | None = None, gain: np.ndarray | None = None) -> np.ndarray:
    """`(raw − dark) · gain`, rounded and clipped to uint8. Either correction may be absent."""
    if raw.dtype != np.uint8 or raw.ndim != 3 or raw.shape[2] != 3:
        raise ValueError(f"raw: must be RGB uint8 (rows, cols, 3) (got {raw.dtype} {raw.shape})")
    for name, ref in (("dark", dark), ("gain", gain)):
        if ref is not None and ref.shape != raw.shape:
            raise ValueError(f"{name}: shape {ref.shape} does not match the frame {raw.shape}")
    if dark is None and gain is None:
        return raw
    x = raw.astype(np.float32)
    if dark is not None:
        x = cv2.subtract(x, dark.astype(np.float32))
    if gain is not None:
        x = cv2.multiply(x, gain)
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def white_balance_gains(blank: np.ndarray, dark: np.ndarray | None = None,
                        max_gain: float = 8.0) -> tuple[float, float, float]:
    """Channel gains that make a blank field neutral: the brightest channel keeps 1, the others are raised
    to it (so a balanced blank field saturates no more than before). Uses the central half of the field,
    where vignetting is least. Raises if the field is too dark or saturated to judge."""
    b = blank.astype(np.float32) - (dark.astype(np.float32) if dark is not None else 0.0)
    h, w = b.shape[:2]
    centre = b[h // 4: h - h // 4, w // 4: w - w // 4].reshape(-1, 3)
    means = centre.mean(axis=0)
    if float(means.min()) < 5.0:
        raise ValueError(f"blank field: too dark to balance (channel means {np.round(means, 1).tolist()} DN); "
                         "is the lamp on and the field empty?")
    if float(means.max()) > 250.0:
        raise ValueError(f"blank field: saturated (channel means {np.round(means, 1).tolist()} DN); "
                         "lower the exposure or gain first")
    gains = float(means.max()) / means
    if float(gains.max()) > max_gain:
        raise ValueError(f"blank field: would need a channel gain of {gains.max():.2f} (> {max_gain}); "
                         "is the field blank?")
    return tuple(float(g) for g in gains)  # type: ignore[return-value]
