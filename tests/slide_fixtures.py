"""Stitched slides for the telepathology tests: a pyramidal OME-TIFF of the virtual microscope's H&E tissue,
cataloged the way the stitch job catalogs a mosaic (type "scan", workflow "stitch")."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from retroscope.storage import CaptureLibrary, ImageMeta, ObjectiveInfo, SlideInfo, StagePosition
from retroscope.storage.mosaic import write_pyramid_strips

UM_PER_PX_10X = 0.55  # about what a 10x objective gives on the reference camera


def tissue(width: int, height: int, um_per_px: float = UM_PER_PX_10X, seed: int = 3) -> np.ndarray:
    """H&E-like pixels from the simulator's procedural specimen (content only; no instrument truth)."""
    from retroscope.sim.config import load_sim_config
    from retroscope.sim.specimen import TileCache, make_specimen

    cfg = load_sim_config()
    cache = TileCache(make_specimen(cfg.specimen, seed))
    t = cache.region(um_per_px, 0, 200, 200, width, height)
    if t.dtype != np.uint8:
        t = np.clip(np.asarray(t, np.float32) * 235.0, 0, 255).astype(np.uint8)
    return t


def make_slide(library: CaptureLibrary, *, width: int = 1500, height: int = 1100, slide_id: str | None = "S-001",
               stain: str | None = "H&E", specimen: str | None = "colon", operator: str | None = "A. Student",
               tile: int = 512, seed: int = 3, name: str = "mosaic test") -> tuple:
    """(record, pixels): a stitched slide in `library`."""
    img = tissue(width, height, seed=seed)
    folder = library.root / "scans" / f"{name.replace(' ', '-')}-{seed}-{slide_id}"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "mosaic.ome.tif"
    meta = ImageMeta(name=name, um_per_px=UM_PER_PX_10X, workflow="scan",
                     objective=ObjectiveInfo(name="10x", magnification=10, na=0.25))
    write_pyramid_strips(path, width, height, lambda y0, n: img[y0:y0 + n], meta, tile=tile)
    rec = library.add_existing(
        "scan", path, name=name, um_per_px=UM_PER_PX_10X, position=StagePosition(x_um=0, y_um=0, z_um=0),
        objective=ObjectiveInfo(name="10x", magnification=10, na=0.25),
        slide=SlideInfo(slide_id=slide_id, stain=stain, specimen=specimen, operator=operator),
        params={"workflow": "stitch", "params": {"folder": str(folder), "grid": False}})
    return rec, img


@pytest.fixture()
def library(tmp_path):
    """A capture library in the test's temp folder."""
    lib = CaptureLibrary(tmp_path / "lib")
    yield lib
    lib.close()
