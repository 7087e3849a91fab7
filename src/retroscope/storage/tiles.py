"""Tiles of a stored image for a zoomable viewer: level 0 is full resolution, level k is halved k times.

A pyramidal tiled OME-TIFF (mosaics, scan overviews: `write_ome_tiff(pyramid=True)`, `write_pyramid_strips`)
is read tile by tile straight from its levels (one compressed tile decoded per request, never the image).
Any other stored image (a snapshot, a stack's main plane) is read once and halved in memory, with the same
tile grid. Tiles at the right and bottom edges are cropped to the image (not padded).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import tifffile

DEFAULT_TILE_PX = 256  # tile size for images that are not tiled in the file
MEMORY_CACHE = 4  # untiled images kept decoded (all their levels)


class TileOutOfRange(LookupError):
    """The level, column or row lies outside the image; the message says what exists."""


@dataclass(frozen=True)
class Level:
    level: int
    width: int
    height: int
    tile: int

    @property
    def cols(self) -> int:
        return -(-self.width // self.tile)

    @property
    def rows(self) -> int:
        return -(-self.height // self.tile)

    def as_dict(self) -> dict:
        return {"level": self.level, "width": self.width, "height": self.height, "cols": self.cols,
                "rows": self.rows, "downsample": 2 ** self.level}


def _rgb(a: np.ndarray) -> np.ndarray:
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.dtype != np.uint8:
        a = (a.astype(np.float64) / max(float(a.max()), 1.0) * 255).astype(np.uint8)
    return a[:, :, :3]


class ImageTiles:
    """The tile pyramid of one file. `levels` lists the levels; `tile(level, col, row)` is RGB uint8."""

    def __init__(self, path: Path, *, page: int = 0) -> None:
        self.path = Path(path)
        with tifffile.TiffFile(self.path) as tif:
            s = tif.series[0]
            kf = s.levels[0].keyframe
            self.tiled = bool(kf.is_tiled) and kf.tilewidth == kf.tilelength and kf.samplesperpixel in (1, 3)
            lv0 = s.levels[0]
            self.planes = int(np.prod([n for a, n in zip(lv0.axes, lv0.shape) if a not in "YXS"]))
            if self.tiled and len(s.levels) > 1 and self.planes == 1:
                self.tile_px = int(kf.tilewidth)
                self._from_file = True
                self.levels = [Level(k, int(lv.keyframe.imagewidth), int(lv.keyframe.imagelength), self.tile_px)
                               for k, lv in enumerate(s.levels)]
            else:
                self._from_file = False
                self.tile_px = DEFAULT_TILE_PX
                w, h = int(kf.imagewidth), int(kf.imagelength)
                self.levels = [Level(0, w, h, self.tile_px)]
                while max(w, h) > self.tile_px:
                    w, h = (w + 1) // 2, (h + 1) // 2
                    self.levels.append(Level(len(self.levels), w, h, self.tile_px))
        self._arrays: list[np.ndarray] | None = None
        self._page = page

    def info(self) -> dict:
        return {"tile_size": self.tile_px, "levels": [lv.as_dict() for lv in self.levels],
                "width": self.levels[0].width, "height": self.levels[0].height}

    def _check(self, level: int, col: int, row: int) -> Level:
        if not 0 <= level < len(self.levels):
            raise TileOutOfRange(f"level: {level} is outside 0..{len(self.levels) - 1}")
        lv = self.levels[level]
        if not (0 <= col < lv.cols and 0 <= row < lv.rows):
            raise TileOutOfRange(f"col_row: {col}_{row} is outside level {level}'s {lv.cols}×{lv.rows} tiles")
        return lv

    def tile(self, level: int, col: int, row: int) -> np.ndarray:
        lv = self._check(level, col, row)
        t = lv.tile
        w, h = min(t, lv.width - col * t), min(t, lv.height - row * t)
        if self._from_file:
            with tifffile.TiffFile(self.path) as tif:
                page = tif.series[0].levels[level].keyframe
                i = row * lv.cols + col
                fh = tif.filehandle
                fh.seek(page.dataoffsets[i])
                data = fh.read(page.databytecounts[i])
                seg, _, _ = page.decode(data, i, jpegtables=page.jpegtables)
            return _rgb(np.asarray(seg).reshape(t, t, -1)[:h, :w])
        arr = self._level_arrays()[level]
        return arr[row * t:row * t + h, col * t:col * t + w]

    def _level_arrays(self) -> list[np.ndarray]:
        if self._arrays is None:
            with tifffile.TiffFile(self.path) as tif:
                a = tif.series[0].levels[0].asarray()
            if a.ndim == 4 or (a.ndim == 3 and a.shape[-1] not in (1, 3)):
                a = a[a.shape[0] // 2]  # a stack: its middle plane
            arrays = [_rgb(a)]
            for lv in self.levels[1:]:
                arrays.append(cv2.resize(arrays[-1], (lv.width, lv.height), interpolation=cv2.INTER_AREA))
            self._arrays = arrays
        return self._arrays


_cache: OrderedDict[tuple[str, float], ImageTiles] = OrderedDict()
_cache_lock = threading.Lock()


def image_tiles(path: Path) -> ImageTiles:
    """The (cached) tile pyramid of a file; a file changed on disk is read afresh."""
    path = Path(path)
    key = (str(path), path.stat().st_mtime)
    with _cache_lock:
        hit = _cache.get(key)
        if hit is not None:
            _cache.move_to_end(key)
            return hit
    tiles = ImageTiles(path)
    with _cache_lock:
        _cache[key] = tiles
        while len(_cache) > MEMORY_CACHE:
            _cache.popitem(last=False)
    return tiles


def encode_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("could not encode the tile as JPEG")
    return buf.tobytes()
