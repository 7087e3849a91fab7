"""Streaming pyramidal OME-TIFF for mosaics: written in strips, so memory does not grow with the mosaic.

`retroscope.storage.ometiff.write_ome_tiff` takes the whole image in memory; a 20×20 scan at 10x is a
~22000 × 12500 RGB mosaic (0.8 GB) plus its levels. Here the full-resolution level is rendered one strip of
`tile` rows at a time by a callback (the blender) and written as tiles; each strip is also halved and
appended, as raw rows, to a temporary file that is the source of the next level, and so on down to one
tile. Peak memory: a strip per level, not the mosaic. The layout is the one `write_ome_tiff` writes (full
resolution in the main IFD, halvings as SubIFDs, OME-XML from `build_ome`), so Bio-Formats/QuPath read it
as resolution levels; the halvings are written again as top-level reduced-resolution pages, where OpenSlide
looks for a generic TIFF's levels, and every level carries its microns per pixel in the TIFF resolution tags
(OpenSlide and tiffslide read them). Compression: `zlib` (lossless, default), `jpeg` or None. The file appears whole or not
at all (`atomic_file`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import tifffile

from retroscope.atomic import atomic_file
from retroscope.storage.metadata import ImageMeta
from retroscope.storage.ometiff import DEFAULT_TILE, _levels, build_ome

COMPRESSIONS = ("zlib", "jpeg", "none")
RENDER_BLOCK_PX = 2048  # a strip is blended this many columns at a time
DEFAULT_FILL_RGB = (128, 128, 128)  # beyond the scanned area when the caller knows no blank level


def _halve(strip: np.ndarray) -> np.ndarray:
    h, w = strip.shape[:2]
    return cv2.resize(strip, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)


class _RawLevel:
    """A level kept as raw RGB rows in a temp file (plain reads and writes, no memory map)."""

    def __init__(self, width: int, height: int, folder: str) -> None:
        self.width, self.height = width, height
        fd, self.path = tempfile.mkstemp(prefix=".level-", suffix=".raw", dir=folder)
        self.f = os.fdopen(fd, "w+b")
        self.rows = 0

    def append(self, rows: np.ndarray) -> None:
        rows = rows[: self.height - self.rows]
        self.f.write(np.ascontiguousarray(rows, np.uint8).tobytes())
        self.rows += rows.shape[0]

    def read(self, y0: int, n: int) -> np.ndarray:
        n = min(n, self.height - y0)
        self.f.seek(y0 * self.width * 3)
        data = self.f.read(n * self.width * 3)
        return np.frombuffer(data, np.uint8).reshape(n, self.width, 3)

    def close(self) -> None:
        self.f.close()
        try:
            os.unlink(self.path)
        except FileNotFoundError:
            pass


def write_pyramid_strips(path: Path, width: int, height: int, render: Callable[[int, int], np.ndarray],
                         meta: ImageMeta, *, tile: int = DEFAULT_TILE, compression: str | None = "zlib",
                         jpeg_quality: int = 90, openslide_levels: bool = True,
                         progress: Callable[[float], None] = lambda f: None) -> Path:
    """Write a pyramidal tiled OME-TIFF of size width × height whose rows [y0, y0 + n) are `render(y0, n)`
    (RGB uint8, (n, width, 3)). `openslide_levels`: the halvings also as top-level pages, where OpenSlide
    looks for them (a third more data; False: Bio-Formats' layout alone)."""
    path = Path(path)
    if tile < 16 or tile % 16:
        raise ValueError(f"tile: must be a multiple of 16, at least 16 (got {tile})")
    comp_args: dict = {}
    if compression in (None, "none"):
        comp = None
    elif compression == "jpeg":
        comp, comp_args = "jpeg", {"level": jpeg_quality}
    elif compression == "zlib":
        comp = "zlib"
    else:
        raise ValueError(f"compression: must be one of {', '.join(COMPRESSIONS)} (got {compression!r})")
    if width < 1 or height < 1:
        raise ValueError(f"mosaic: width and height must be at least 1 (got {width}×{height})")
    n_sub = _levels(height, width, tile)

    def resolution(downsample: int) -> dict:
        # pixels per cm in the TIFF tags: OpenSlide and tiffslide take microns per pixel from them
        if not meta.um_per_px:
            return {}
        return {"resolution": (1e4 / (meta.um_per_px * downsample),
                               1e4 / ((meta.um_per_px_y or meta.um_per_px) * downsample)),
                "resolutionunit": "CENTIMETER"}

    xml = build_ome(meta, (1, height, width, 3)).to_xml().encode("utf-8")
    bigtiff = width * height * 3 * 4 // 3 > 2 ** 31 - 2 ** 26
    common = dict(photometric="rgb", planarconfig="contig", compression=comp, metadata=None, dtype=np.uint8)
    if comp_args:
        common["compressionargs"] = comp_args
    folder = str(path.parent)
    levels: list[_RawLevel] = []
    try:
        sizes = [(width, height)]
        for _ in range(n_sub):
            w0, h0 = sizes[-1]
            sizes.append(((w0 + 1) // 2, (h0 + 1) // 2))
        levels = [_RawLevel(w, h, folder) for (w, h) in sizes[1:]]
        total_rows = sum(h for _, h in sizes) + (sum(h for _, h in sizes[1:]) if openslide_levels else 0)
        done = [0]

        def tiles_of(get_strip: Callable[[int, int], np.ndarray], w: int, h: int, child: _RawLevel | None
                     ) -> Iterator[np.ndarray]:
            for y0 in range(0, h, tile):
                n = min(tile, h - y0)
                strip = get_strip(y0, n)
                if child is not None:
                    child.append(_halve(strip) if n % 2 == 0 or y0 + n == h else _halve(strip))
                done[0] += n
                progress(done[0] / total_rows)
                pad = np.zeros((tile, ((w + tile - 1) // tile) * tile, 3), np.uint8)
                pad[:n, :w] = strip
                for x0 in range(0, w, tile):
                    yield pad[:, x0:x0 + tile]

        with atomic_file(path) as f:
            with tifffile.TiffWriter(f, bigtiff=bigtiff, ome=False) as tif:
                w, h = sizes[0]
                tif.write(tiles_of(render, w, h, levels[0] if levels else None), shape=(h, w, 3),
                          description=xml, subifds=n_sub, tile=(tile, tile), **common, **resolution(1))
                for k, lvl in enumerate(levels):
                    child = levels[k + 1] if k + 1 < len(levels) else None
                    lvl.f.flush()
                    tif.write(tiles_of(lvl.read, lvl.width, lvl.height, child), shape=(lvl.height, lvl.width, 3),
                              subfiletype=1, tile=(tile, tile), **common, **resolution(2 ** (k + 1)))
                # OpenSlide reads a generic TIFF's levels from its top-level directories only (SubIFDs, where
                # Bio-Formats looks, it does not see): the halvings again, as reduced-resolution pages after
                # the OME image (Bio-Formats reads only the directories the OME-XML names)
                for k, lvl in enumerate(levels if openslide_levels else []):
                    tif.write(tiles_of(lvl.read, lvl.width, lvl.height, None), shape=(lvl.height, lvl.width, 3),
                              subfiletype=1, tile=(tile, tile), **common, **resolution(2 ** (k + 1)))
    finally:
        for lvl in levels:
            lvl.close()
    return path


def write_mosaic(path: Path, tiles, positions: np.ndarray, tile_shape: tuple[int, int], *, um_per_px: float,
                 gain: np.ndarray | None = None, name: str = "mosaic", objective: str | None = None,
                 compression: str | None = "zlib", tile: int = DEFAULT_TILE, workflow_params: dict | None = None,
                 skip=None, weight=None, fill: tuple[int, int, int] = DEFAULT_FILL_RGB,
                 progress: Callable[[float], None] = lambda f: None) -> tuple[Path, tuple[int, int]]:
    """Blend the tiles at their positions (feathered, flat-field gain applied; `weight` per tile, as
    `retroscope.imaging.blend.tile_weights`) and write the pyramid. Beyond
    the scanned area the mosaic is `fill` (RGB), declared in the file's workflow metadata
    (`background_fill_rgb`)."""
    from retroscope.imaging.blend import mosaic_bounds, render_region
    from retroscope.storage.metadata import ObjectiveInfo

    origin, (mw, mh) = mosaic_bounds(positions, tile_shape)
    p = np.asarray(positions, float) - origin
    # only the tiles a strip needs are read: sort by y so each strip looks at a window of them
    h = tile_shape[0]

    cache: dict[int, np.ndarray] = {}

    def get(i: int) -> np.ndarray:
        if i not in cache:
            cache[i] = tiles(i) if callable(tiles) else tiles[i]
        return cache[i]

    def render(y0: int, n: int) -> np.ndarray:
        need = {i for i in range(len(p)) if p[i, 1] < y0 + n + 1 and p[i, 1] + h + 1 > y0}
        for i in list(cache):
            if i not in need:
                del cache[i]
        sel = sorted(need)
        sk = None if skip is None else [skip[i] for i in sel]
        wt = None if weight is None else [weight[i] for i in sel]
        # rendered in column blocks: the float accumulators of a block, not of the whole strip width
        out = np.empty((n, mw, 3), np.uint8)
        for bx in range(0, mw, RENDER_BLOCK_PX):
            bw = min(RENDER_BLOCK_PX, mw - bx)
            out[:, bx:bx + bw] = render_region(lambda k: get(sel[k]), p[sel], tile_shape, (bx, y0, bw, n),
                                               gain=gain, skip=sk, weight=wt, background=fill)
        return out

    fill = tuple(int(v) for v in fill)
    if len(fill) != 3 or not all(0 <= v <= 255 for v in fill):
        raise ValueError(f"fill: must be three levels in [0, 255] (got {fill})")
    params = {**(workflow_params or {}), "background_fill_rgb": list(fill)}
    meta = ImageMeta(name=name, um_per_px=um_per_px, workflow="scan", workflow_params=params,
                     objective=ObjectiveInfo.from_name(objective) if objective else None)
    write_pyramid_strips(path, mw, mh, render, meta, tile=tile, compression=compression, progress=progress)
    return Path(path), (mw, mh)
