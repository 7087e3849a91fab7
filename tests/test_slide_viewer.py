"""Issue 18: the slide viewer's Deep Zoom (DZI) tiles, as OpenSeadragon asks for them."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import cv2
import numpy as np
from test_server_api import client, rt  # noqa: F401  (the same instrument server fixtures)


def _jpeg(content: bytes) -> np.ndarray:
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(content, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_dzi_levels_are_the_pyramid_counted_from_one_pixel(client, rt):  # noqa: F811
    yy, xx = np.mgrid[0:1500, 0:2100]
    img = np.stack([(xx // 7) % 256, (yy // 5) % 256, ((xx + yy) // 11) % 256], axis=-1).astype(np.uint8)
    rec = rt.library.save_snapshot(img, um_per_px=1.5, capture_type="scan", pyramid=True)
    r = client.get(f"/api/v1/captures/{rec.id}/slide.dzi")
    assert r.status_code == 200 and "xml" in r.headers["content-type"]
    root = ET.fromstring(r.text)
    ns = "{http://schemas.microsoft.com/deepzoom/2008}"
    size = root.find(f"{ns}Size")
    assert (int(size.get("Width")), int(size.get("Height"))) == (2100, 1500)
    t = int(root.get("TileSize"))
    assert root.get("Overlap") == "0" and root.get("Format") == "jpg"
    top = math.ceil(math.log2(2100))  # 12: full resolution
    full = _jpeg(client.get(f"/api/v1/captures/{rec.id}/slide_files/{top}/1_1.jpg").content)
    assert full.shape[:2] == (t, t) and np.abs(full.astype(int) - img[t:2 * t, t:2 * t]).mean() < 6
    half = _jpeg(client.get(f"/api/v1/captures/{rec.id}/slide_files/{top - 1}/0_0.jpg").content)
    ref = cv2.resize(img, (1050, 750), interpolation=cv2.INTER_AREA)[:t, :t]
    assert half.shape == ref.shape and np.abs(half.astype(int) - ref).mean() < 8
    # below the pyramid's coarsest level: that level reduced, down to one pixel
    for level, shape in ((3, (3, 5)), (0, (1, 1))):
        small = _jpeg(client.get(f"/api/v1/captures/{rec.id}/slide_files/{level}/0_0.jpg").content)
        assert small.shape[:2] == shape, (level, small.shape)
    for bad in (f"{top + 1}/0_0", f"{top}/99_0", "0/1_0"):
        r = client.get(f"/api/v1/captures/{rec.id}/slide_files/{bad}.jpg")
        assert r.status_code == 404 and r.json()["field"] in ("level", "col_row"), (bad, r.text)
    assert client.get("/api/v1/captures/nope/slide.dzi").status_code == 404
