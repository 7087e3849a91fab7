"""MP4 video files (H.264, yuv420p, `+faststart`): what a browser's `<video>` plays, frame by frame from RGB arrays.

H.264 through PyAV's bundled FFmpeg (libx264): OpenCV's wheels only write MPEG-4 part 2 (`mp4v`), which no
browser plays. Frames are RGB uint8 `(rows, cols, 3)`; odd sizes are cropped by one pixel (4:2:0 needs even
sizes). Frame times are slots of 1 / fps: `write(rgb, slot=k)` shows the frame at k / fps, so a recorder that fell
behind (a loaded Pi) leaves slots out and the video still plays at its real duration.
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
        self._next_slot = 0
        # format given explicitly: the path may be a temp name without the .mp4 suffix
        self._c = av.open(str(self.path), "w", format="mp4", options={"movflags": "+faststart"})
        from fractions import Fraction

        self._s = self._c.add_stream(CODEC, rate=Fraction(fps).limit_denominator(1000))
        self._s.width, self._s.height, self._s.pix_fmt = self.width, self.height, "yuv420p"
        # threads=1: the Pi's cores belong to motion and the live view; veryfast keeps up with 1280×720 at 10 fps.
        # bf=0 (no B-frames): packets leave the encoder in presentation order, so each one's duration (to the next frame's
        # slot) is known when the next arrives — the MP4 muxer times samples by their durations, not their pts
        # (frames in slots 0-29 and 35 played as 3.1 s, not 3.6 s)
        self._s.options = {"preset": "veryfast", "crf": str(int(crf)), "threads": "1", "bf": "0"}
        self._held = None  # the last packet from the encoder, muxed once the next one says where it ends
        self._av = av

    def write(self, rgb: np.ndarray, slot: int | None = None) -> None:
        """The frame shown from `slot` / fps (default: the slot after the last one written)."""
        img = np.ascontiguousarray(rgb[: self.height, : self.width, :3], dtype=np.uint8)
        if img.shape[:2] != (self.height, self.width):
            raise ValueError(f"frame: {img.shape[1]}×{img.shape[0]} differs from the video's "
                             f"{self.width}×{self.height}")
        slot = self._next_slot if slot is None else int(slot)
        if slot < self._next_slot:
            raise ValueError(f"slot {slot}: frames go forward in time (next free slot {self._next_slot})")
        frame = self._av.VideoFrame.from_ndarray(img, format="rgb24")
        frame.pts = slot  # in the stream's time base, 1 / fps
        self._next_slot = slot + 1
        for packet in self._s.encode(frame):
            self._mux_timed(packet)
        self.frames += 1

    def _mux_timed(self, packet) -> None:
        """Mux the held packet with its duration up to this one's start (slots left empty count), hold this one."""
        held, self._held = self._held, packet
        if held is not None:
            if held.pts is not None and packet.pts is not None and packet.pts > held.pts:
                held.duration = packet.pts - held.pts
            self._c.mux(held)

    def close(self) -> None:
        """Flush and finalize. The container is closed once only, even when this fails (a full disk): closing
        it a second time crashed the process (a segfault in FFmpeg)."""
        c, self._c = self._c, None
        if c is None:
            return
        try:
            self._c = c  # for the packets still in the encoder
            for packet in self._s.encode():
                self._mux_timed(packet)
            if self._held is not None:  # the last frame: one slot
                c.mux(self._held)
                self._held = None
        finally:
            self._c = None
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
        times = [float(f.pts * f.time_base) for f in c.decode(video=0) if f.pts is not None]
        rate = v.base_rate or v.guessed_rate  # the slot rate (average_rate counts frames, not time)
        fps = float(rate) if rate else None
        # played until the last frame's slot ends
        duration = (max(times) + 1 / fps) if times and fps else None
        return {"codec": v.codec_context.name, "width": v.width, "height": v.height, "frames": len(times),
                "fps": fps, "duration_s": duration}
