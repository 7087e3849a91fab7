"""A stored image's tile pyramid as a Deep Zoom Image (DZI): what OpenSeadragon reads.

DZI numbers its levels the other way round from `retroscope.storage.tiles` (0 is one pixel, the last is
full resolution, each level half the next, rounded up), with the same tile grid at every level that both
have: DZI level L is our level M − L, where M = ⌈log2(longest side)⌉. The levels coarser than our coarsest
(which already fits in one tile) are that tile reduced. Overlap 0, JPEG tiles.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from retroscope.storage.tiles import ImageTiles, TileOutOfRange


def max_level(tiles: ImageTiles) -> int:
    lv0 = tiles.levels[0]
    return max(0, math.ceil(math.log2(max(lv0.width, lv0.height, 1))))


def descriptor(tiles: ImageTiles) -> str:
    """The .dzi XML."""
    lv0 = tiles.levels[0]
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<Image xmlns="http://schemas.microsoft.com/deepzoom/2008" Format="jpg" Overlap="0" '
            f'TileSize="{tiles.tile_px}"><Size Width="{lv0.width}" Height="{lv0.height}"/></Image>\n')


def tile(tiles: ImageTiles, level: int, col: int, row: int) -> np.ndarray:
    """DZI tile (level, col, row), RGB uint8."""
    top = max_level(tiles)
    if not 0 <= level <= top:
        raise TileOutOfRange(f"level: {level} is outside 0..{top}")
    ours = top - level
    if ours < len(tiles.levels):
        return tiles.tile(ours, col, row)
    lv0 = tiles.levels[0]
    w, h = -(-lv0.width // 2 ** ours), -(-lv0.height // 2 ** ours)
    if (col, row) != (0, 0):
        raise TileOutOfRange(f"col_row: {col}_{row} is outside level {level}'s 1×1 tiles")
    coarsest = tiles.tile(len(tiles.levels) - 1, 0, 0)
    return cv2.resize(coarsest, (w, h), interpolation=cv2.INTER_AREA)
