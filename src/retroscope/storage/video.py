"""MP4 video files (H.264, yuv420p, `+faststart`): what a browser's `<video>` plays, frame by frame from RGB arrays.

H.264 through PyAV's bundled FFmpeg (libx264): OpenCV's wheels only write MPEG-4 part 2 (`mp4v`), which no
browser plays. Frames are RGB uint8 `(rows, cols, 3)`; odd sizes are cropped by one pixel (4:2:0 needs even
sizes). The frame rate is fixed: frame k is shown at k / fps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

CODEC = "libx264"


class Mp4Writer:
    """`Mp4Writer(path, width, height, fps)`; `write(rgb)` per frame; `close()` flushes and finalizes the file."""

    def __init__(self, path: Path, width: int, height: int, fps: float, *, crf: int = 23) -> None:
        import av

        if not (1 <= fps <= 120):
            raise ValueError(f"fps: must be in [1, 120] (got {fps})")
        self.width, self.height = int(width) // 2 * 2, int(height) // 2 * 2
        if self.width < 2 or self.height < 2:
            raise ValueError(f"video size {width}×{height} is too small")
        self.path = Path(path)
        self.frames = 0
        # format given explicitly: the path may be a temp name without the .mp4 suffix
        self._c = av.open(str(self.path), "w", format="mp4", options={"movflags": "+faststart"})
        from fractions import Fraction

        self._s = self._c.add_stream(CODEC, rate=Fraction(fps).limit_denominator(1000))
        self._s.width, self._s.height, self._s.pix_fmt = self.width, self.height, "yuv420p"
        # threads=1: the Pi's cores belong to motion and the live view; veryfast keeps up with 1280×720 at 10 fps
        self._s.options = {"preset": "veryfast", "crf": str(int(crf)), "threads": "1"}
        self._av = av

    def write(self, rgb: np.ndarray) -> None:
        img = np.ascontiguousarray(rgb[: self.height, : self.width, :3], dtype=np.uint8)
        if img.shape[:2] != (self.height, self.width):
            raise ValueError(f"frame: {img.shape[1]}×{img.shape[0]} differs from the video's "
                             f"{self.width}×{self.height}")
        frame = self._av.VideoFrame.from_ndarray(img, format="rgb24")
        for packet in self._s.encode(frame):
            self._c.mux(packet)
        self.frames += 1

    def close(self) -> None:
        """Flush and finalize. The container is closed once only, even when this fails (a full disk): closing
        it a second time crashed the process (a segfault in FFmpeg)."""
        c, self._c = self._c, None
        if c is None:
            return
        try:
            for packet in self._s.encode():
                c.mux(packet)
        finally:
            c.close()

    def abort(self) -> None:
        """Give up the file (the caller removes it): close the container if it is still open, without flushing."""
        c, self._c = self._c, None
        if c is None:
            return
        try:
            c.close()
        except Exception:  # noqa: BLE001  (the file is thrown away anyway)
            pass


def probe_mp4(path: Path) -> dict:
    """Codec, size, frame count (decoded), fps and duration of a video file."""
    import av

    with av.open(str(path)) as c:
        v = c.streams.video[0]
        n = sum(1 for _ in c.decode(video=0))
        fps = float(v.average_rate) if v.average_rate else None
        return {"codec": v.codec_context.name, "width": v.width, "height": v.height, "frames": n, "fps": fps,
                "duration_s": n / fps if fps else None}
