"""Issue 18/17: the gallery's slide viewer is OpenSeadragon, in Debian's chromium (headless), at the Pi's 800×480 and
at a desktop size.

A stitched-slide capture (the simulator's H&E tissue, 4000 × 3000 px at 0.55 µm/px, a pyramidal OME-TIFF) is put
in the server's library before it starts, with three green crosses stamped at known pixels. The test opens it,
finds the crosses in the browser's own screenshot (what the user sees, not the viewer's arithmetic), taps them
with the distance tool and reads µm; zooms to full resolution (double-tap, wheel, and a two-finger pinch on the
touchscreen), checks the scale bar's drawn length against the crosses, the minimap, that nothing white pads the
slide, and keeps the screenshots (overview, full zoom) in build/test-artifacts/.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from serve_process import retroscope_serve
from slide_fixtures import UM_PER_PX_10X, make_slide
from test_server_browser import ARTIFACTS, CHROMIUM, TIMEOUT_MS, browser  # noqa: F401  (its chromium)

from retroscope.storage import CaptureLibrary

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed "
                                "('make test' installs it)")

W, H = 4000, 3000
CROSSES = {"a": (1200, 1400), "b": (1500, 1400), "c": (3200, 1400)}  # image px: a–b 300 px, a–c 2000 px


def _stamp_crosses(img: np.ndarray) -> np.ndarray:
    out = img.copy()
    for x, y in CROSSES.values():
        out[y - 7:y + 8, x - 60:x + 61] = (0, 255, 0)  # bold enough to see at the overview's 1/7
        out[y - 60:y + 61, x - 7:x + 8] = (0, 255, 0)
    return out


@pytest.fixture(scope="module")
def slide_server(tmp_path_factory):
    folder = tmp_path_factory.mktemp("viewer")
    lib = CaptureLibrary(folder / "data" / "library")
    import slide_fixtures

    real_tissue = slide_fixtures.tissue
    slide_fixtures.tissue = lambda w, h, **kw: _stamp_crosses(real_tissue(w, h, **kw))
    try:
        rec, pixels = make_slide(lib, width=W, height=H, slide_id="VIEW-1", name="viewer test")
    finally:
        slide_fixtures.tissue = real_tissue
    lib.close()
    with retroscope_serve(folder, sim_speed=50, stream_fps=5) as (base, proc):
        yield base, rec.id, pixels


def _open(chromium, base, cid, size, touch=False):
    ctx = chromium.new_context(viewport=size, has_touch=touch)
    page = ctx.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(base + "/")
    page.click("#tab-btn-gallery")
    page.locator(f"#gallery a.capture[data-id='{cid}']").click()
    page.wait_for_function("window.retroscope.tileViewer.info && window.retroscope.tileViewer.loaded > 0")
    _settle(page)
    return ctx, page


def _settle(page, ms=400):
    """Until the view stops moving and every tile it asked for is drawn (OpenSeadragon's own state)."""
    page.wait_for_function("(() => { const v = window.retroscope.tileViewer; return v.settled && "
                           "v.osd.world.getItemAt(0) && v.osd.world.getItemAt(0).getFullyLoaded(); })()",
                           timeout=TIMEOUT_MS)
    page.wait_for_timeout(ms)


def _shot(page, name) -> np.ndarray:
    png = page.screenshot(path=str(ARTIFACTS / name))
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _box(page) -> dict:
    return page.locator("#viewer-canvas").bounding_box()


def _crosses_on_screen(img: np.ndarray, box: dict) -> list[tuple[float, float, int]]:
    """Centres (page px) and sizes of the green crosses visible in the viewer (not in its minimap)."""
    x0, y0 = int(box["x"]), int(box["y"])
    view = img[y0:y0 + int(box["height"]), x0:x0 + int(box["width"])].astype(int)
    mask = (view[..., 1] - np.maximum(view[..., 0], view[..., 2]) > 60).astype(np.uint8)
    n, _, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
    found = []
    for k in range(1, n):
        if stats[k, cv2.CC_STAT_AREA] >= 8:
            found.append((cent[k][0] + x0, cent[k][1] + y0, int(stats[k, cv2.CC_STAT_AREA])))
    return found


def _measure(page, p, q) -> float:
    page.evaluate("window.retroscope.viewerMeasure.clear()")
    page.mouse.click(*p)
    page.wait_for_timeout(150)
    page.mouse.click(*q)
    page.wait_for_function("window.retroscope.viewerMeasure.points.length === 2", timeout=10_000)
    return page.evaluate("window.retroscope.viewerMeasure.um")


def _overlays(page) -> list[dict]:
    """Page boxes of what is drawn over the slide on purpose: the zoom buttons, the minimap, the scale bar."""
    boxes = [page.locator(sel).bounding_box() for sel in ("#viewer-zoom", "#viewer-canvas .navigator")]
    b = page.locator("#viewer-canvas").bounding_box()
    boxes.append({"x": b["x"], "y": b["y"] + b["height"] - 50, "width": 260, "height": 50})
    return [x for x in boxes if x]


def _slide_as_shown(page, img: np.ndarray, pixels: np.ndarray) -> dict:
    """The overview as the user sees it against the slide's own pixels: outside the slide's rectangle only the
    viewer's black (no padding tiles, no white), inside it the slide (no tint, no strip along an edge)."""
    box = _box(page)
    x0, y0 = page.evaluate("window.retroscope.tileViewer.toScreen(0, 0)")
    x1, y1 = page.evaluate(f"window.retroscope.tileViewer.toScreen({W}, {H})")
    bx, by = int(box["x"]), int(box["y"])
    view = img[by:by + int(box["height"]), bx:bx + int(box["width"])].astype(float)
    keep = np.ones(view.shape[:2], bool)
    for o in _overlays(page):
        keep[max(0, int(o["y"]) - by):int(o["y"] + o["height"]) - by + 1,
             max(0, int(o["x"]) - bx):int(o["x"] + o["width"]) - bx + 1] = False
    inside = np.zeros_like(keep)
    r0, r1, c0, c1 = int(np.ceil(y0)), int(np.floor(y1)), int(np.ceil(x0)), int(np.floor(x1))
    inside[max(r0, 0):r1, max(c0, 0):c1] = True
    outside = keep & ~inside
    outside[max(r0 - 2, 0):r1 + 2, max(c0 - 2, 0):c1 + 2] = False  # the slide's own antialiased edge
    ref = cv2.resize(pixels, (c1 - max(c0, 0), r1 - max(r0, 0)), interpolation=cv2.INTER_AREA).astype(float)
    shown = view[max(r0, 0):r1, max(c0, 0):c1]
    k = keep[max(r0, 0):r1, max(c0, 0):c1]
    diff = np.abs(shown - ref).mean(axis=-1)
    band = np.zeros_like(k)
    band[:4], band[-4:], band[:, :4], band[:, -4:] = True, True, True, True
    return {"outside_max": float(view[outside].max()) if outside.any() else 0.0,
            "mean_abs_diff": float(diff[k].mean()), "edge_mean_abs_diff": float(diff[k & band].mean()),
            "mean_signed_diff": (shown[k] - ref[k]).mean(axis=0).tolist()}


@pytest.mark.parametrize("size", [{"width": 800, "height": 480}, {"width": 1366, "height": 800}],
                         ids=["pi-800x480", "desktop"])
def test_openseadragon_opens_the_slide_measures_and_zooms(slide_server, browser, size):  # noqa: F811
    base, cid, pixels = slide_server
    tag = f"{size['width']}x{size['height']}"
    ctx, page = _open(browser, base, cid, size)
    try:
        assert page.evaluate("typeof OpenSeadragon") == "function"
        assert page.evaluate("document.querySelector('#viewer-canvas .openseadragon-canvas') !== null")
        box = _box(page)
        # overview: the whole slide fits, the minimap is there, nothing white round it
        ov = _shot(page, f"viewer-osd-overview-{tag}.png")
        fit = page.evaluate("window.retroscope.tileViewer.scale")
        assert fit == pytest.approx(min(box["width"] / W, box["height"] / H), rel=0.05)
        assert page.locator("#viewer-canvas .navigator").is_visible()
        shown = _slide_as_shown(page, ov, pixels)
        assert shown["outside_max"] < 40, shown  # beyond the slide: the viewer's black, never white padding
        assert shown["mean_abs_diff"] < 20 and shown["edge_mean_abs_diff"] < 25, shown  # the slide, to its edge
        assert max(abs(v) for v in shown["mean_signed_diff"]) < 6, shown  # no tint
        # the known distance a–c (2000 px = 1100 µm), tapped where the screenshot shows the crosses
        # a few bright pixels at the slide's corner are no cross: the fresh-clone CI once took a 9 px spot (the real
        # ones 227) as the second cross, and its tap missed the slide; weights vary by run, so relative to the best
        found = _crosses_on_screen(ov, box)
        crosses = sorted(p for p in found if p[2] >= 0.3 * max((q[2] for q in found), default=0))
        assert len(crosses) >= 2, found
        a, c = crosses[0], crosses[-1]
        page.click("#viewer-measure")
        um = _measure(page, a[:2], c[:2])
        assert um == pytest.approx(2000 * UM_PER_PX_10X, rel=0.02), (um, a, c)
        # the scale bar's drawn length in the screenshot, by the crosses' screen distance
        page.evaluate("window.retroscope.viewerMeasure.clear()")
        page.wait_for_timeout(200)
        img = _shot(page, f"viewer-osd-scalebar-{tag}.png")
        bar_um = page.evaluate("window.retroscope.tileViewer.scaleBarUm")
        um_per_screen_px = 2000 * UM_PER_PX_10X / np.hypot(c[0] - a[0], c[1] - a[1])
        bx, by = int(box["x"]), int(box["y"] + box["height"])
        strip = img[by - 14:by - 10, bx:bx + 400]
        white = (strip.min(axis=-1) >= 245).all(axis=0)  # the bar's 4 rows, white over its dark box
        assert white[12:16].all(), "no scale bar drawn at the bottom left"
        bar_px = 12 + int(np.argmin(white[12:])) - 12
        assert bar_px * um_per_screen_px == pytest.approx(bar_um, rel=0.05), (bar_px, bar_um)
        # full zoom on cross a: double-click there, then the wheel, until one screen px per image px or more
        page.click("#viewer-measure")  # off: a click no longer measures
        page.mouse.dblclick(*a[:2])
        _settle(page, 100)
        assert page.evaluate("window.retroscope.tileViewer.scale") == pytest.approx(2 * fit, rel=0.1)
        page.mouse.move(*a[:2])
        for _ in range(12):
            page.mouse.wheel(0, -200)
            page.wait_for_timeout(60)
            if page.evaluate("window.retroscope.tileViewer.scale") >= 1.5:
                break
        _settle(page)
        scale = page.evaluate("window.retroscope.tileViewer.scale")
        assert scale >= 1.0 and page.evaluate("window.retroscope.tileViewer.level") == 0
        assert page.evaluate("window.retroscope.tileViewer.loadedByLevel.get(0) || 0") >= 1
        # the point under the cursor stayed under it: cross a is still about there
        full = _shot(page, f"viewer-osd-fullzoom-{tag}.png")
        near = [p for p in _crosses_on_screen(full, box) if p[2] > 200]
        assert near, "cross a left the view while zooming at it"
        ax, ay = min(near, key=lambda p: np.hypot(p[0] - a[0], p[1] - a[1]))[:2]
        assert np.hypot(ax - a[0], ay - a[1]) < 30 * scale / fit * 0.2 + 40
        # a–b at full resolution: 300 px = 165 µm, within one screen pixel's worth
        crosses = sorted(_crosses_on_screen(full, box))
        page.click("#viewer-measure")
        if len(crosses) >= 2 and crosses[-1][0] - crosses[0][0] > 100:
            um = _measure(page, crosses[0][:2], crosses[1][:2])
            assert um == pytest.approx(300 * UM_PER_PX_10X, abs=2 * UM_PER_PX_10X / scale + 0.6), um
        else:  # the desktop view at this zoom may hold only a: measure along its bar
            ex = page.evaluate(f"window.retroscope.tileViewer.toScreen({CROSSES['a'][0] - 50}, {CROSSES['a'][1]})")
            ex2 = page.evaluate(f"window.retroscope.tileViewer.toScreen({CROSSES['a'][0] + 50}, {CROSSES['a'][1]})")
            um = _measure(page, (box["x"] + ex[0], box["y"] + ex[1]), (box["x"] + ex2[0], box["y"] + ex2[1]))
            assert um == pytest.approx(100 * UM_PER_PX_10X, rel=0.03), um
        page.wait_for_timeout(200)
        _shot(page, f"viewer-osd-fullzoom-measure-{tag}.png")
        # fit brings the whole slide back
        page.click("#viewer-fit")
        _settle(page)
        assert page.evaluate("window.retroscope.tileViewer.scale") == pytest.approx(fit, rel=0.02)
    finally:
        ctx.close()


def test_touchscreen_pinch_and_double_tap_zoom(slide_server, browser):  # noqa: F811
    """On the Pi's touchscreen: a double tap zooms in twofold about the tap, two fingers spreading zoom in by
    their spread, one finger pans; a single tap with the measure tool on places a point."""
    base, cid, _ = slide_server
    ctx, page = _open(browser, base, cid, {"width": 800, "height": 480}, touch=True)
    try:
        cdp = ctx.new_cdp_session(page)
        box = _box(page)
        cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        fit = page.evaluate("window.retroscope.tileViewer.scale")

        def touch(kind, points):
            cdp.send("Input.dispatchTouchEvent", {"type": kind, "touchPoints": [
                {"x": x, "y": y, "id": i} for i, (x, y) in enumerate(points)]})

        for _ in range(2):  # double tap
            touch("touchStart", [(cx, cy)])
            touch("touchEnd", [])
            page.wait_for_timeout(60)
        _settle(page, 100)
        s1 = page.evaluate("window.retroscope.tileViewer.scale")
        assert s1 == pytest.approx(2 * fit, rel=0.1), (fit, s1)
        # pinch: the fingers from 60 px apart to 180 px apart → about 3× more
        touch("touchStart", [(cx - 30, cy), (cx + 30, cy)])
        for k in range(1, 11):
            d = 30 + 6 * k
            touch("touchMove", [(cx - d, cy), (cx + d, cy)])
            page.wait_for_timeout(30)
        touch("touchEnd", [])
        _settle(page, 100)
        s2 = page.evaluate("window.retroscope.tileViewer.scale")
        assert s2 / s1 == pytest.approx(3.0, rel=0.25), (s1, s2)
        # one finger pans: the image point under it follows it. The finger rests before it lifts: a finger that
        # lifts while moving flicks (the view glides on, OpenSeadragon's momentum, by a speed its interval timer
        # measures, which on a loaded machine is anywhere from 0 to several hundred px/s)
        before = page.evaluate(f"window.retroscope.tileViewer.toImage({cx - box['x']}, {cy - box['y']})")
        touch("touchStart", [(cx, cy)])
        for k in range(1, 9):
            touch("touchMove", [(cx - 10 * k, cy)])
            page.wait_for_timeout(30)
        page.wait_for_timeout(400)  # at rest: the tracked speed decays below the flick's 120 px/s
        touch("touchEnd", [])
        _settle(page, 100)
        after = page.evaluate(f"window.retroscope.tileViewer.toImage({cx - 80 - box['x']}, {cy - box['y']})")
        assert np.hypot(after[0] - before[0], after[1] - before[1]) < 25 / s2 + 2, (before, after)
        _shot(page, "viewer-osd-touch-zoomed-800x480.png")
        # a tap with the measure tool on is a point, not a zoom
        page.click("#viewer-measure")
        s3 = page.evaluate("window.retroscope.tileViewer.scale")
        touch("touchStart", [(cx, cy)])
        touch("touchEnd", [])
        page.wait_for_function("window.retroscope.viewerMeasure.points.length === 1")
        assert page.evaluate("window.retroscope.tileViewer.scale") == pytest.approx(s3, rel=0.01)
    finally:
        ctx.close()


def test_the_viewer_says_what_to_do_when_openseadragon_is_missing(slide_server, browser):  # noqa: F811
    base, cid, _ = slide_server
    ctx = browser.new_context(viewport={"width": 800, "height": 480})
    page = ctx.new_page()
    page.route("**/static/vendor/openseadragon/openseadragon.min.js", lambda route: route.fulfill(status=404))
    try:
        page.goto(base + "/")
        msg = page.locator("#viewer-canvas .viewer-missing")
        assert "make viewer" in msg.text_content() and "OpenSeadragon" in msg.text_content()
    finally:
        ctx.close()


def test_openseadragon_is_served_from_the_package(slide_server):
    base, _, _ = slide_server
    r = httpx.get(base + "/static/vendor/openseadragon/openseadragon.min.js", timeout=10)
    assert r.status_code == 200 and "OpenSeadragon" in r.text[:5000]
