"""A small video file that stands in for a V4L2 device (the OpenCV backend reads both the same way)."""

from __future__ import annotations

import cv2
import numpy as np

W, H, FPS = 160, 120, 30.0


def write_video(path, n_frames: int, w: int = W, h: int = H, fps: float = FPS) -> None:
    """Frame k: a left-to-right gradient plus a red square whose column shows k (what the reader must deliver)."""
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened()
    for k in range(n_frames):
        img = np.zeros((h, w, 3), np.uint8)
        img[:, :, 1] = np.linspace(0, 200, w, dtype=np.uint8)[None, :]
        x = 4 + (k * 5) % (w - 12)
        img[10:20, x:x + 8] = (0, 0, 255)  # BGR: red
        vw.write(img)
    vw.release()
