"""BaSiCPy's flat field of a scan's tiles, run in BaSiCPy's own environment (`make bench-peers`): this file
imports nothing from RetroScope (`.venv-basicpy/bin/python basic_flatfield.py SCAN_FOLDER OUT.npy`).

Per colour channel BaSiC (Peng et al. 2017) is fitted on the tiles (no dark field, as our estimate); the
flat fields (h, w, 3, float32, mean 1) are saved, and the fit time printed as JSON."""

import json
import sys
import time
from pathlib import Path

import numpy as np
import tifffile
from basicpy import BaSiC


def main(folder: str, out: str, max_tiles: int = 64) -> None:
    files = sorted((Path(folder) / "tiles").glob("tile_*.tif"))
    idx = np.linspace(0, len(files) - 1, min(len(files), max_tiles)).round().astype(int)
    stack = np.stack([tifffile.imread(files[i]) for i in idx]).astype(np.float32)  # (n, h, w, 3)
    t0 = time.perf_counter()
    flats = []
    for c in range(3):
        b = BaSiC(get_darkfield=False)
        b.fit(stack[..., c])
        flats.append(np.asarray(b.flatfield, np.float32))
    dt = time.perf_counter() - t0
    flat = np.stack(flats, axis=-1)
    np.save(out, flat / flat.mean(axis=(0, 1), keepdims=True))
    print(json.dumps({"basic_s": dt, "tiles": int(len(idx))}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
