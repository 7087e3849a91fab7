"""ASHLAR's tile positions for tiles laid out by the stitch bench, run in ASHLAR's own environment
(`make bench-peers`); imports nothing from RetroScope: `.venv-ashlar/bin/python ashlar_positions.py FOLDER`.

FOLDER holds `r{row:03}_c{col:03}.tif` (grey) and `layout.json` ({"overlap": fraction, "um_per_px": …,
"max_shift_um": …, "order": [[row, col], …]} in the bench's tile order). ASHLAR reads them through its
file-pattern reader (the nominal grid from the overlap and µm/px), aligns with its EdgeAligner, and the
positions (x, y px, the bench's tile order) and the time are printed as JSON."""

import json
import sys
import time
from pathlib import Path

import numpy as np
from ashlar import reg
from ashlar.filepattern import FilePatternReader


def main(folder: str) -> None:
    layout = json.loads((Path(folder) / "layout.json").read_text())
    t0 = time.perf_counter()
    reader = FilePatternReader(folder, "r{row:03}_c{col:03}.tif", overlap=layout["overlap"],
                               pixel_size=layout["um_per_px"])
    aligner = reg.EdgeAligner(reader, channel=0, max_shift=layout["max_shift_um"], filter_sigma=1.0,
                              do_make_thumbnail=False, verbose=False)
    aligner.run()
    dt = time.perf_counter() - t0
    width = reader.metadata.width
    pos = np.asarray(aligner.positions, float)  # (y, x), tile index = row * width + col
    out = [[float(pos[r * width + c, 1]), float(pos[r * width + c, 0])] for r, c in layout["order"]]
    print(json.dumps({"positions": out, "stitch_s": dt}))


if __name__ == "__main__":
    main(sys.argv[1])
