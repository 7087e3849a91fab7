"""The touch UI in a real browser: Debian's chromium, headless, driven by Playwright (never a downloaded browser).

`retroscope serve` runs as a subprocess on a free port (virtual microscope through the Sangaboard emulator,
`--sim-speed 50`). At 800×480 (the Pi touchscreen) the tests open the page, see live frames arrive, hold the jog
pad and see the stage and the image move, tap to move, start a snapshot job and find it in the gallery, press
the e-stop, run autofocus and watch its progress and focus curve, run a 3×3 scan and find it in the gallery
(measure on it, go to its position), measure a distance, an angle and an area on the live view (zoomed, with
the grid, focus and histogram overlays), stitch the scan and zoom, pan and measure the mosaic from its tiles,
edit slide metadata and filter the gallery by it, record a video while jogging and play it, change motion,
camera and objective settings (and see a bad value refused at its field), and run the pixel-scale (by hand),
camera↔stage, stage-scale and objective-offsets wizards to their numbers and plots. A last test takes
desktop-size screenshots. Screenshots are kept in build/test-artifacts/ (or $RETROSCOPE_TEST_ARTIFACTS).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from serve_process import retroscope_serve

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(os.environ.get("RETROSCOPE_TEST_ARTIFACTS", Path(__file__).parents[1] / "build" / "test-artifacts"))
TIMEOUT_MS = 30_000

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed "
                                "('make test' installs it)")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with retroscope_serve(tmp_path_factory.mktemp("serve"), sim_speed=50, stream_fps=10) as (base, proc):
        yield base


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, timeout=60_000,
                              args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                                    "--disable-component-update", "--disable-sync", "--no-first-run",
                                    "--disable-quic"])
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(scope="module")
def page(server, browser):
    ctx = browser.new_context(viewport={"width": 800, "height": 480})  # the Pi touchscreen
    pg = ctx.new_page()
    pg.set_default_timeout(TIMEOUT_MS)
    pg.goto(server + "/")
    yield pg
    ctx.close()


def _truth(server) -> dict:
    return httpx.get(server + "/api/v1/sim/truth", timeout=10).json()["stage_um"]


def _wait_idle(server, timeout_s=15):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]["moving"]:
            return
        time.sleep(0.05)


def _tab(page, name: str) -> None:
    page.click(f"#tab-btn-{name}")
    page.wait_for_selector(f"#tab-{name}:not([hidden])", timeout=TIMEOUT_MS)


def _frame_png(page) -> bytes:
    return page.locator("#live").screenshot()


def test_page_shows_live_frames(page):
    page.wait_for_function("window.retroscope && window.retroscope.frames >= 3", timeout=TIMEOUT_MS)
    first = page.evaluate("window.retroscope.lastFrameIndex")
    page.wait_for_function(f"window.retroscope.lastFrameIndex > {first}", timeout=TIMEOUT_MS)
    page.wait_for_function("document.getElementById('conn').textContent === 'online'", timeout=TIMEOUT_MS)
    assert page.locator("#mode").text_content() == "sim"
    page.wait_for_function("document.getElementById('scalebar-label').textContent.includes('µm')")  # camera read
    # a fresh start: nothing measured the pixel scale, so the bar says it is nominal, and the Control tab names
    # what is uncalibrated in the wizards' order with the way to them
    assert "(nominal)" in page.locator("#scalebar-label").text_content()
    page.wait_for_selector("#calib-hint:not([hidden])")
    hint = page.locator("#calib-hint").inner_text()
    assert hint.index("Pixel scale") < hint.index("Camera ↔ stage") < hint.index("Backlash"), hint
    page.screenshot(path=str(ARTIFACTS / "ui-live.png"))


def test_control_buttons_are_in_view_at_800x480(page):
    """The jog pad, focus and job buttons are on screen without scrolling the panel, their words whole."""
    _tab(page, "control")
    ids = ["jog-up", "jog-left", "jog-right", "jog-down", "z-up-coarse", "z-up", "z-down", "z-down-coarse",
           "home-z", "job-snapshot", "job-autofocus", "job-stack", "job-scan"]
    boxes = page.evaluate("""(ids) => { const t = document.getElementById('tab-control'); t.scrollTop = 0;
        const tab = t.getBoundingClientRect();
        return ids.map(id => { const e = document.getElementById(id), r = e.getBoundingClientRect();
          return {id, top: r.top, bottom: r.bottom, tabBottom: tab.bottom,
                  fits: e.scrollWidth <= e.clientWidth}; }); }""", ids)
    # the log's newest line shows whole, cut short with an ellipsis, not half a second line under the screen
    page.evaluate("log('slide: the tissue section is on the stage, a line longer than the side panel is wide')")
    line = page.evaluate("""() => { const l = document.getElementById('log'), d = l.firstElementChild;
        return {line: d.getBoundingClientRect().height, room: l.clientHeight}; }""")
    # the acquisition summary's lines sit together when it wraps (no blank line between them)
    gaps = page.evaluate("""() => { const s = document.getElementById('acq-summary');
        s.textContent = '10x: scan 5×5, 15% overlap, focus map; stack 10 planes';
        const r = document.createRange(); r.selectNodeContents(s);
        const tops = [...new Set([...r.getClientRects()].map(q => Math.round(q.top)))].sort((a, b) => a - b);
        return {tops, font: parseFloat(getComputedStyle(s).fontSize)}; }""")
    page.screenshot(path=str(ARTIFACTS / "ui-control-800x480.png"))
    for b in boxes:
        assert b["top"] >= 0 and b["bottom"] <= min(480, b["tabBottom"]) + 0.5, f"{b['id']} needs scrolling: {b}"
        assert b["fits"], f"{b['id']}: its label does not fit the button"
    assert line["line"] <= line["room"] + 0.5, line
    assert len(gaps["tops"]) >= 2 and all(b - a <= 1.6 * gaps["font"] for a, b in zip(gaps["tops"], gaps["tops"][1:])), gaps


def test_jog_pad_moves_the_stage_and_the_image(page, server):
    page.wait_for_function("window.retroscope.frames >= 3")
    before_img = _frame_png(page)
    x0 = _truth(server)["x"]
    btn = page.locator("#jog-right")
    btn.hover()
    page.mouse.down()
    page.wait_for_timeout(1200)  # held: the page renews the jog every 200 ms
    page.mouse.up()
    _wait_idle(server)
    x1 = _truth(server)["x"]
    assert x1 - x0 > 100, (x0, x1)
    n = page.evaluate("window.retroscope.frames")
    page.wait_for_function(f"window.retroscope.frames > {n + 2}")
    assert _frame_png(page) != before_img
    time.sleep(0.8)  # released: nothing moves any more
    assert abs(_truth(server)["x"] - x1) < 1e-6
    page.screenshot(path=str(ARTIFACTS / "ui-after-jog.png"))


def test_tap_to_move(page, server):
    _wait_idle(server)  # the jog before may still be finishing its last chunk on a loaded machine
    t0 = _truth(server)
    box = page.locator("#live").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.8, box["y"] + box["height"] * 0.5)
    t_end = time.monotonic() + 30
    while time.monotonic() < t_end and abs(_truth(server)["x"] - t0["x"]) < 50:
        time.sleep(0.1)
    # the page's log says why a tap was refused
    assert abs(_truth(server)["x"] - t0["x"]) > 50, page.locator("#log").inner_text()
    _wait_idle(server)


def test_tap_and_scale_bar_are_in_full_frame_pixels_when_the_stream_is_smaller(page, server):
    """The live stream is sent smaller than the camera mode's frame (cheaper): a tap at a known point of the image
    asks /stage/move_image for that point's offset in full-frame pixels, and the scale bar is as long as its µm
    at the mode's µm/px, shown at the image's displayed scale."""
    _wait_idle(server)
    cam = page.evaluate("window.retroscope.camera")
    w, h, upp = cam["width"], cam["height"], cam["um_per_px"]
    natural = page.evaluate("[document.getElementById('live').naturalWidth, document.getElementById('live').naturalHeight]")
    assert natural[0] < w and natural[1] < h, (natural, w, h)  # the case under test: a smaller stream
    assert page.evaluate("window.retroscope.zoom") == 1
    box = page.locator("#live").bounding_box()
    fx, fy = 0.75, 0.3
    with page.expect_request(lambda r: r.url.endswith("/stage/move_image") and r.method == "POST") as req:
        page.mouse.click(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
    body = req.value.post_data_json
    tol = 1.5 * w / box["width"]  # a click lands on a whole CSS pixel: that many full-frame pixels
    assert body["dx_px"] == pytest.approx(fx * w - (w - 1) / 2, abs=tol), (body, w, h)
    assert body["dy_px"] == pytest.approx(fy * h - (h - 1) / 2, abs=tol), (body, w, h)
    _wait_idle(server)
    page.wait_for_timeout(400)  # the overlay (and the bar) redraw every 250 ms
    label = page.locator("#scalebar-label").text_content()
    bar_px = page.evaluate("document.getElementById('scalebar-bar').getBoundingClientRect().width")
    img_px = page.evaluate("document.getElementById('live').clientWidth")
    um = float(label.split()[0])
    assert bar_px == pytest.approx(um / upp * img_px / w, rel=0.02), (label, bar_px, img_px, w, upp)


def test_snapshot_button_starts_a_job_that_lands_in_the_gallery(page):
    page.click("#job-snapshot")
    page.wait_for_selector(".job[data-state='completed']", timeout=60_000)
    assert page.locator(".job[data-state='completed'] progress").first.get_attribute("max") == "1"
    _tab(page, "gallery")
    page.wait_for_selector("#gallery a.capture img", timeout=TIMEOUT_MS)
    page.screenshot(path=str(ARTIFACTS / "ui-snapshot.png"))
    _tab(page, "control")


def test_acquisition_settings_are_sent_and_kept_per_objective(page):
    _tab(page, "control")
    page.click("#acq summary")
    form = page.locator("#acq-form")
    form.locator("[name=rows]").fill("2")
    form.locator("[name=cols]").fill("4")
    form.locator("[name=focus_mode]").select_option("map")
    form.locator("[name=planes]").fill("7")
    form.locator("[name=planes]").dispatch_event("change")
    assert page.locator("#job-scan").text_content() == "Scan 2×4"
    scan = page.evaluate("jobParams('scan')")
    assert scan["plan"]["rows"] == 2 and scan["plan"]["cols"] == 4 and scan["focus"]["mode"] == "map", scan
    assert page.evaluate("jobParams('stack')")["planes"] == 7
    assert "step_um" not in page.evaluate("jobParams('stack')")  # left empty: the job's own default applies
    # another objective has its own settings; this one's come back with it (and after a reload)
    page.evaluate("() => { const s = document.getElementById('objective'); s.value = '10x'; showAcq(); }")
    assert page.locator("#job-scan").text_content() == "Scan 3×3"
    page.reload()
    page.wait_for_function("document.getElementById('job-scan').textContent === 'Scan 2×4'")
    page.screenshot(path=str(ARTIFACTS / "ui-acquisition-settings.png"))
    page.click("#acq summary")
    page.click("#acq-form button")  # Defaults
    assert page.locator("#job-scan").text_content() == "Scan 3×3"
    page.click("#acq summary")


def test_estop_stops_a_running_job(page, server):
    r = httpx.post(server + "/api/v1/jobs", json={"kind": "stack", "params": {"planes": 40}},
                   headers={"X-Client-Id": page.evaluate("localStorage.getItem('retroscope_client')")}, timeout=10)
    assert r.status_code == 201, r.text
    job = r.json()["id"]
    page.wait_for_selector(f"#job-{job}[data-state='running']", timeout=60_000)
    page.locator("#estop").dispatch_event("pointerdown")
    page.wait_for_selector(f"#job-{job}[data-state='cancelled']", timeout=TIMEOUT_MS)
    assert httpx.get(server + f"/api/v1/jobs/{job}", timeout=10).json()["state"] == "cancelled"
    assert not httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]["moving"]
    page.wait_for_function("document.getElementById('log').textContent.includes('stopped in')")
    # a banner says what was stopped, in the bench's words, until acknowledged
    page.wait_for_selector("#estop-banner:not([hidden])")
    assert "Cancelled: stack" in page.locator("#estop-banner").inner_text()
    page.screenshot(path=str(ARTIFACTS / "ui-estop.png"))
    page.click("#estop-ok")
    assert page.locator("#estop-banner").is_hidden()


def _client_headers(page) -> dict:
    return {"X-Client-Id": page.evaluate("localStorage.getItem('retroscope_client')")}


def test_autofocus_shows_progress_and_the_focus_curve(page, server):
    _wait_idle(server)
    # about one DOF off the true focus at 4x (the e-stopped stack before may have left z anywhere in its range)
    t = httpx.get(server + "/api/v1/sim/truth", timeout=10).json()
    r = httpx.post(server + "/api/v1/stage/move", json={"z_um": t["focus_z_um"] - t["stage_um"]["z"] + 60,
                                                       "relative": True}, headers=_client_headers(page), timeout=10)
    assert r.status_code == 200, r.text
    _wait_idle(server)
    page.evaluate("window.retroscope.afHistory = []")
    page.click("#job-autofocus")
    page.wait_for_function("window.retroscope.afJob && (window.retroscope.jobs[window.retroscope.afJob] || {}).state"
                           " === 'running' && (window.retroscope.afCurve || []).length >= 3", timeout=60_000)
    page.screenshot(path=str(ARTIFACTS / "ui-autofocus-running.png"))
    job = page.evaluate("window.retroscope.afJob")
    page.wait_for_function(f"['completed', 'failed', 'cancelled'].includes((window.retroscope.jobs['{job}'] || {{}})"
                           ".state)", timeout=90_000)
    final = httpx.get(f"{server}/api/v1/jobs/{job}", timeout=10).json()
    assert final["state"] == "completed", final["error"]
    page.wait_for_function("document.getElementById('af-info').textContent.startsWith('focus at z')",
                           timeout=TIMEOUT_MS)
    hist = page.evaluate("window.retroscope.afHistory")
    running = [h for h in hist if h["id"] == job and h["state"] == "running"]
    assert any(0 < h["progress"] < 1 and h["n"] >= 3 for h in running), running
    assert [h["progress"] for h in running] == sorted(h["progress"] for h in running)
    assert page.locator("#af-panel").is_visible()
    page.screenshot(path=str(ARTIFACTS / "ui-autofocus-done.png"))


def test_scan_lands_in_the_gallery_and_goes_to_its_position(page, server):
    _wait_idle(server)
    page.click("#job-scan")
    page.wait_for_function("Object.values(window.retroscope.jobs).some(j => j.kind === 'scan' && "
                           "j.state === 'running')", timeout=60_000)
    page.wait_for_function("Object.values(window.retroscope.jobs).some(j => j.kind === 'scan' && "
                           "['completed', 'failed', 'cancelled'].includes(j.state))", timeout=180_000)
    states = page.evaluate("Object.values(window.retroscope.jobs).filter(j => j.kind === 'scan').map(j => j.state)")
    assert "completed" in states, states
    _tab(page, "gallery")
    thumb = page.locator("#gallery a.capture[data-type='scan']").first
    thumb.wait_for(timeout=TIMEOUT_MS)
    page.wait_for_function("[...document.querySelectorAll(\"#gallery a.capture[data-type='scan'] img\")]"
                           ".some(i => i.complete && i.naturalWidth > 0)", timeout=TIMEOUT_MS)
    thumb.scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "ui-gallery-scan.png"))
    thumb.click()
    page.wait_for_selector("#viewer:not([hidden])", timeout=TIMEOUT_MS)
    page.wait_for_function("window.retroscope.tileViewer.info && window.retroscope.tileViewer.loaded > 0", timeout=TIMEOUT_MS)
    cap = page.evaluate("window.retroscope.viewer.cap")
    assert cap["type"] == "scan" and cap["um_per_px"] > 0
    # measure on the stored image: its own pixels (through the view's scale) × its µm/px
    page.click("#viewer-measure")
    box = page.locator("#viewer-canvas").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.5)
    page.mouse.click(box["x"] + box["width"] * 0.7, box["y"] + box["height"] * 0.5)
    um = page.evaluate("window.retroscope.viewerMeasure.um")
    scale = page.evaluate("window.retroscope.tileViewer.scale")
    expected = 0.4 * box["width"] / scale * cap["um_per_px"]
    assert um == pytest.approx(expected, rel=0.01), (um, expected)
    page.screenshot(path=str(ARTIFACTS / "ui-gallery-viewer-measure.png"))
    before = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
    jobs_before = page.evaluate("Object.keys(window.retroscope.jobs)")
    page.click("#viewer-goto")
    page.wait_for_selector("#viewer[hidden]", state="attached", timeout=TIMEOUT_MS)
    t_end = time.monotonic() + 180  # slow on a busy machine
    st = before
    while time.monotonic() < t_end:
        st = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
        if not st["moving"] and abs(st["x_um"] - cap["x_um"]) < 5 and abs(st["y_um"] - cap["y_um"]) < 5:
            break
        time.sleep(0.1)
    assert abs(st["x_um"] - cap["x_um"]) < 5 and abs(st["y_um"] - cap["y_um"]) < 5, (before, st, cap)
    # then it focuses there (never the stored z, which may be of another z frame): an autofocus job, in focus
    new_af = ("(before) => Object.values(window.retroscope.jobs).filter(j => j.kind === 'autofocus' && "
              "!before.includes(j.id))")
    page.wait_for_function(f"(before) => ({new_af})(before).some(j => "
                           "['completed', 'failed', 'cancelled'].includes(j.state))", arg=jobs_before, timeout=120_000)
    states = [j["state"] for j in page.evaluate(new_af, jobs_before)]
    assert states == ["completed"], states
    # before focusing, the view where the move ended was found on the scan and a short move corrected the rest
    relocs = page.evaluate("(before) => Object.values(window.retroscope.jobs).filter(j => j.kind === 'relocalize' "
                           "&& !before.includes(j.id)).map(j => j.state)", jobs_before)
    assert relocs == ["completed"], relocs
    st = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
    assert abs(st["x_um"] - cap["x_um"]) < 5 and abs(st["y_um"] - cap["y_um"]) < 5, (st, cap)
    truth = httpx.get(server + "/api/v1/sim/truth", timeout=10).json()
    objectives = httpx.get(server + "/api/v1/objectives", timeout=10).json()
    dof = next(o["dof_um"] for o in objectives["items"] if o["active"])
    assert abs(truth["stage_um"]["z"] - truth["focus_z_um"]) < dof, (truth, dof)
    _tab(page, "control")


def _open_newest_scan(page) -> dict:
    """The gallery filtered to scans, the newest one open in the viewer with its tiles shown: its capture."""
    _tab(page, "gallery")
    page.select_option("#gallery-type", "scan")
    page.wait_for_function("[...document.querySelectorAll('#gallery a.capture')].length > 0 && "
                           "[...document.querySelectorAll('#gallery a.capture')].every(a => a.dataset.type === 'scan')")
    page.locator("#gallery a.capture").first.click()
    page.wait_for_function("window.retroscope.tileViewer.info && window.retroscope.tileViewer.loaded > 0", timeout=TIMEOUT_MS)
    return page.evaluate("window.retroscope.viewer.cap")


def test_scan_an_area_drawn_on_the_overview(page, server):
    """Draw a rectangle on a scan's overview (two taps), Scan it: a scan job of that area at the objective in use."""
    _wait_idle(server)
    cap = _open_newest_scan(page)
    m = cap["params"]["params"]["px_to_stage_um"]
    page.click("#viewer-area")
    box = page.locator("#viewer-canvas").bounding_box()
    taps = [(0.35, 0.4), (0.6, 0.65)]
    for fx, fy in taps:
        page.mouse.click(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)
    page.wait_for_selector("#viewer-area-scan:not([hidden])")
    (x0, y0), (x1, y1) = page.evaluate("window.retroscope.scanArea.points")  # overview px
    page.screenshot(path=str(ARTIFACTS / "ui-scan-area-drawn.png"))

    def stage(x, y):
        return (m[0][0] * x + m[0][1] * y + m[0][2], m[1][0] * x + m[1][1] * y + m[1][2])

    corners = [stage(x0, y0), stage(x1, y0), stage(x1, y1), stage(x0, y1)]
    # the rectangle's size on the stage: the drawn screen size through the view's scale and the overview's µm/px
    scale = page.evaluate("window.retroscope.tileViewer.scale")
    side_um = sorted([0.25 * box["width"] / scale * cap["um_per_px"], 0.25 * box["height"] / scale * cap["um_per_px"]])
    xs, ys = [c[0] for c in corners], [c[1] for c in corners]
    assert sorted([max(xs) - min(xs), max(ys) - min(ys)]) == pytest.approx(side_um, rel=0.05), (corners, side_um)
    jobs_before = page.evaluate("Object.keys(window.retroscope.jobs)")
    page.click("#viewer-area-scan")
    new_scan = ("(before) => Object.values(window.retroscope.jobs).filter(j => j.kind === 'scan' && "
                "!before.includes(j.id))")
    page.wait_for_function(f"(before) => ({new_scan})(before).some(j => "
                           "['completed', 'failed', 'cancelled'].includes(j.state))", arg=jobs_before, timeout=180_000)
    job_id = page.evaluate(new_scan, jobs_before)[0]["id"]
    job = httpx.get(f"{server}/api/v1/jobs/{job_id}", timeout=10).json()
    assert job["state"] == "completed", job
    plan = job["params"]["plan"]
    assert plan["kind"] == "polygon" and np.allclose(plan["polygon_um"], corners, atol=0.01), plan
    # every tile's field centre lies within half a field (and a rotation's slack) of the drawn area: the plan takes
    # the tiles whose field touches it
    from retroscope.acquisition.scan import load_scan

    meta, recs = load_scan(Path(job["result"]["out"]))
    assert recs and len(recs) == job["result"]["tiles"]
    half_w, half_h = (0.6 * n * meta["um_per_px"] for n in meta["tile_shape"][::-1])
    for r in recs:
        x, y = r.commanded_um[:2]
        assert min(xs) - half_w <= x <= max(xs) + half_w and min(ys) - half_h <= y <= max(ys) + half_h, (r, corners)
    _tab(page, "control")


def test_measure_a_distance_on_the_live_view(page):
    cam = page.evaluate("window.retroscope.camera")
    page.click("#measure-btn")
    box = page.locator("#live").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.25, box["y"] + box["height"] * 0.5)
    page.mouse.click(box["x"] + box["width"] * 0.75, box["y"] + box["height"] * 0.5)
    um = page.evaluate("window.retroscope.liveMeasure.um")
    expected = 0.5 * cam["width"] * cam["um_per_px"]  # half the image width, in image pixels × µm/px
    assert um == pytest.approx(expected, rel=0.02), (um, expected)
    assert "µm" in page.locator("#measure-result").text_content()
    page.wait_for_timeout(400)  # the overlay redraws every 250 ms
    page.screenshot(path=str(ARTIFACTS / "ui-measure.png"))
    page.click("#measure-btn")  # off again: taps move the stage
    assert page.evaluate("window.retroscope.liveMeasure.active") is False


def _live_click(page, fx: float, fy: float) -> None:
    box = page.locator("#live").bounding_box()
    page.mouse.click(box["x"] + box["width"] * fx, box["y"] + box["height"] * fy)


def test_live_overlays_zoom_and_angle_and_area_measure(page):
    cam = page.evaluate("window.retroscope.camera")
    w, h, upp = cam["width"], cam["height"], cam["um_per_px"]
    page.check("#grid")
    page.check("#show-focus")
    page.check("#show-hist")
    page.wait_for_function("window.retroscope.focusScore > 0 && window.retroscope.histogram", timeout=TIMEOUT_MS)
    hist = page.evaluate("window.retroscope.histogram[3]")
    assert sum(hist) == 160 * 90  # every pixel of the downsampled frame counted once
    page.click("#zoom-in")
    page.click("#zoom-in")
    assert page.evaluate("window.retroscope.zoom") == 2
    page.select_option("#measure-mode", "angle")
    page.click("#measure-btn")
    # zoomed 2×, the image's box is twice the view: its visible part is the middle half (fractions 0.25–0.75).
    # A right angle on the screen is one in image pixels (square pixels, one scale)
    for fx, fy in ((0.4, 0.4), (0.4, 0.6), (0.6, 0.6)):
        _live_click(page, fx, fy)
    deg = page.evaluate("window.retroscope.liveMeasure.deg")
    pts = page.evaluate("window.retroscope.liveMeasure.points")
    assert len(pts) == 3 and all(0 <= x < w and 0 <= y < h for x, y in pts), pts
    (ax, ay), (vx, vy), (bx, by) = pts
    want = math.degrees(abs(math.atan2(ay - vy, ax - vx) - math.atan2(by - vy, bx - vx)))
    want = 360 - want if want > 180 else want
    assert deg == pytest.approx(want, abs=0.01), (deg, want)  # the angle of the tapped image points
    assert want == pytest.approx(90.0, abs=3.0), pts  # and a right angle on the screen is one in the image
    page.wait_for_timeout(400)
    page.screenshot(path=str(ARTIFACTS / "ui-live-angle-zoom2.png"))
    page.select_option("#measure-mode", "area")
    for fx, fy in ((0.35, 0.35), (0.65, 0.35), (0.65, 0.65), (0.35, 0.65)):
        _live_click(page, fx, fy)
    um2 = page.evaluate("window.retroscope.liveMeasure.um2")
    pts = page.evaluate("window.retroscope.liveMeasure.points")
    assert len(pts) == 4, pts
    px2 = abs(sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in zip(pts, pts[1:] + pts[:1]))) / 2
    assert um2 == pytest.approx(px2 * upp * upp, rel=1e-6)  # image pixels² × (µm/px)², never screen pixels
    # a rectangle over 0.3 of the image's width and height, whatever the zoom
    expected = (0.3 * w * upp) * (0.3 * h * upp)
    assert um2 == pytest.approx(expected, rel=0.05), (um2, expected, pts)
    assert "µm²" in page.locator("#measure-result").text_content() or "mm²" in page.locator("#measure-result").text_content()
    page.wait_for_timeout(400)
    page.screenshot(path=str(ARTIFACTS / "ui-live-area-overlays.png"))
    page.click("#measure-btn")
    page.select_option("#measure-mode", "distance")
    page.click("#zoom-out")
    page.click("#zoom-out")
    page.uncheck("#show-hist")


def test_mosaic_viewer_zooms_pans_and_measures_in_image_pixels(page, server):
    overview = _open_newest_scan(page)
    # the overview (tiles at their stage positions, downsampled) → the stitched full-resolution mosaic
    page.click("#viewer-stitch")
    page.wait_for_function(f"window.retroscope.viewer.cap.parent_id === '{overview['id']}' && "
                           "window.retroscope.tileViewer.info && window.retroscope.tileViewer.loaded > 0",
                           timeout=120_000)
    info = page.evaluate("window.retroscope.tileViewer.info")
    assert info["width"] > overview["width"] and len(info["levels"]) >= 3  # full resolution, a pyramid
    page.screenshot(path=str(ARTIFACTS / "ui-mosaic-stitched.png"))
    top = len(info["levels"]) - 1
    fit = page.evaluate("window.retroscope.tileViewer.scale")
    box = page.locator("#viewer-canvas").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    for _ in range(6):
        page.mouse.wheel(0, -300)
        page.wait_for_timeout(50)
    page.wait_for_function(f"window.retroscope.tileViewer.scale > {fit * 3}")
    level = page.evaluate("window.retroscope.tileViewer.level")
    assert level < top
    page.wait_for_function(f"(window.retroscope.tileViewer.loadedByLevel.get({level}) || 0) > 0", timeout=TIMEOUT_MS)
    page.wait_for_function("window.retroscope.tileViewer.settled")
    # the image point under the cursor stays under it while zooming
    ix, iy = page.evaluate(f"window.retroscope.tileViewer.toImage({box['width'] / 2}, {box['height'] / 2})")
    assert ix == pytest.approx(info["width"] / 2, abs=3) and iy == pytest.approx(info["height"] / 2, abs=3)
    page.screenshot(path=str(ARTIFACTS / "ui-mosaic-zoomed.png"))
    ox0 = page.evaluate("window.retroscope.tileViewer.ox")
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx - 120, cy, steps=6)
    page.mouse.up()
    page.wait_for_function("window.retroscope.tileViewer.settled")
    assert page.evaluate("window.retroscope.tileViewer.ox") == pytest.approx(ox0 - 120, abs=2)
    cap = page.evaluate("window.retroscope.viewer.cap")
    scale = page.evaluate("window.retroscope.tileViewer.scale")
    page.select_option("#viewer-measure-mode", "area")
    page.click("#viewer-measure")
    for dx, dy in ((-100, -60), (100, -60), (100, 60), (-100, 60)):
        page.mouse.click(cx + dx, cy + dy)
    um2 = page.evaluate("window.retroscope.viewerMeasure.um2")
    expected = (200 / scale * cap["um_per_px"]) * (120 / scale * cap["um_per_px"])
    assert um2 == pytest.approx(expected, rel=0.02), (um2, expected)
    page.wait_for_timeout(200)
    page.screenshot(path=str(ARTIFACTS / "ui-mosaic-measure-area.png"))
    # "Go to a point": a tap on the mosaic brings that point to the centre of the view, through the mosaic's own
    # map to the stage (its tiles where the scan solved them), then focuses there
    page.click("#viewer-measure")  # measuring off
    page.click("#viewer-point")
    tx, ty = box["width"] * 0.4, box["height"] * 0.6
    ix, iy = page.evaluate(f"window.retroscope.tileViewer.toImage({tx}, {ty})")
    m = cap["params"]["params"]["px_to_stage_um"]
    want = (m[0][0] * ix + m[0][1] * iy + m[0][2], m[1][0] * ix + m[1][1] * iy + m[1][2])
    jobs_before = page.evaluate("Object.keys(window.retroscope.jobs)")
    page.mouse.click(box["x"] + tx, box["y"] + ty)
    page.wait_for_selector("#viewer[hidden]", state="attached", timeout=TIMEOUT_MS)
    page.wait_for_function("(before) => Object.values(window.retroscope.jobs).some(j => j.kind === 'autofocus' && "
                           "!before.includes(j.id) && ['completed', 'failed', 'cancelled'].includes(j.state))",
                           arg=jobs_before, timeout=240_000)
    st = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
    assert abs(st["x_um"] - want[0]) < 5 and abs(st["y_um"] - want[1]) < 5, (st, want)
    _tab(page, "gallery")
    page.select_option("#gallery-type", "")


def test_slide_metadata_edit_and_filter(page, server):
    _tab(page, "gallery")
    page.fill("#gallery-text", "")
    page.wait_for_selector("#gallery a.capture[data-type='snapshot']", timeout=TIMEOUT_MS)
    page.locator("#gallery a.capture[data-type='snapshot']").first.click()
    page.wait_for_function("window.retroscope.tileViewer.info && window.retroscope.viewer.cap.type === 'snapshot'")
    cid = page.evaluate("window.retroscope.viewer.cap.id")
    form = page.locator("#viewer-meta")
    form.locator("[name=tags]").fill("teaching, kidney")
    form.locator("[name=slide_id]").fill("T-2026-031 B2")
    form.locator("[name=specimen]").fill("kidney cortex")
    form.locator("[name=stain]").fill("PAS")
    form.locator("[name=notes]").fill("glomeruli: basement membrane")
    form.locator("button[type=submit]").click()
    page.wait_for_function("document.querySelector('#viewer-meta .msg').textContent === 'saved'")
    cap = httpx.get(f"{server}/api/v1/captures/{cid}", timeout=10).json()
    assert cap["tags"] == ["teaching", "kidney"]
    assert cap["slide"]["slide_id"] == "T-2026-031 B2" and cap["slide"]["specimen"] == "kidney cortex"
    assert cap["slide"]["stain"] == "PAS" and cap["slide"]["notes"] == "glomeruli: basement membrane"
    page.screenshot(path=str(ARTIFACTS / "ui-viewer-metadata.png"))
    page.click("#viewer-close")
    page.fill("#gallery-text", "kidney cortex")
    page.wait_for_function("document.getElementById('gallery-count').textContent.startsWith('1 of 1')")
    assert page.locator("#gallery a.capture").first.get_attribute("data-id") == cid
    page.fill("#gallery-text", "")
    page.fill("#gallery-tag", "teaching")
    page.wait_for_function("document.getElementById('gallery-count').textContent.startsWith('1 of 1')")
    page.screenshot(path=str(ARTIFACTS / "ui-gallery-filtered.png"))
    page.fill("#gallery-tag", "")
    # the next capture of the slide: its form offers the previous slide's metadata (not saved until Save) and
    # the tags in use as choices
    r = httpx.post(server + "/api/v1/jobs", json={"kind": "snapshot", "params": {}}, headers=_client_headers(page),
                   timeout=10)
    assert r.status_code == 201, r.text
    page.wait_for_function(f"(window.retroscope.jobs['{r.json()['id']}'] || {{}}).state === 'completed'",
                           timeout=60_000)
    page.wait_for_function(f"document.querySelector('#gallery a.capture').dataset.id !== '{cid}'")
    page.locator("#gallery a.capture").first.click()
    page.wait_for_function(f"window.retroscope.viewer.cap && window.retroscope.viewer.cap.id !== '{cid}'")
    page.wait_for_function("document.querySelector('#viewer-meta [name=slide_id]').value === 'T-2026-031 B2'")
    assert form.locator("[name=stain]").input_value() == "PAS" and form.locator("[name=notes]").input_value() == ""
    assert "check and Save" in form.locator(".msg").text_content()
    chips = page.locator("#viewer-tag-choices .tag-chip")
    page.wait_for_function("document.querySelectorAll('#viewer-tag-choices .tag-chip').length >= 2")
    assert {chips.nth(i).text_content() for i in range(chips.count())} >= {"teaching", "kidney"}
    new_id = page.evaluate("window.retroscope.viewer.cap.id")
    assert httpx.get(f"{server}/api/v1/captures/{new_id}", timeout=10).json()["slide"]["slide_id"] is None
    page.click("#viewer-close")


def test_record_a_video_while_jogging_and_play_it(page, server):
    _tab(page, "control")
    page.select_option("#record-duration", "30")
    page.click("#record-btn")
    page.wait_for_function("window.retroscope.recordJob && (window.retroscope.jobs[window.retroscope.recordJob] || {})"
                           ".progress > 0", timeout=TIMEOUT_MS)
    job = page.evaluate("window.retroscope.recordJob")
    x0 = _truth(server)["x"]
    page.locator("#jog-left").hover()
    page.mouse.down()
    page.wait_for_timeout(800)  # the stage is free while recording: the jog moves it
    page.mouse.up()
    _wait_idle(server)
    assert _truth(server)["x"] < x0 - 50
    page.wait_for_timeout(500)
    page.click("#record-btn")  # stop: the video is kept
    page.wait_for_function(f"(window.retroscope.jobs['{job}'] || {{}}).state === 'completed'", timeout=TIMEOUT_MS)
    res = httpx.get(f"{server}/api/v1/jobs/{job}", timeout=10).json()["result"]
    assert 5 <= res["frames"] < 300
    _tab(page, "gallery")
    page.wait_for_selector("#gallery a.capture[data-type='video']", timeout=TIMEOUT_MS)
    page.locator("#gallery a.capture[data-type='video']").first.click()
    try:  # the viewer covers the page: closed whatever happens, or every later test on this page fails too
        page.wait_for_function("document.getElementById('viewer-video').readyState >= 2 && "
                               "document.getElementById('viewer-video').videoWidth > 0", timeout=TIMEOUT_MS)
        dur = page.evaluate("document.getElementById('viewer-video').duration")
        page.screenshot(path=str(ARTIFACTS / "ui-video-in-gallery.png"))
        # the video keeps real time: slots left empty under load count (frames / fps would not)
        assert dur == pytest.approx(res["duration_s"], abs=0.25), res
    finally:
        page.click("#viewer-close")
        _tab(page, "control")


def test_settings_motion_saved_and_bad_values_marked(page, server):
    _tab(page, "settings")
    form = page.locator("#set-motion")
    page.wait_for_function("document.querySelector('#set-motion [name=x_lo]').value !== ''")
    page.wait_for_function("document.querySelector('#set-storage .info').textContent.includes('free')")
    page.wait_for_function("document.querySelector('#set-network .info').textContent !== ''")  # its own request
    assert "no token" in page.locator("#set-network .info").text_content()
    form.locator("[name=compensation]").select_option("sign")
    form.locator("[name=x_lo]").fill("-8000")
    form.locator("[name=step_delay_us]").fill("1200")
    form.locator("button[type=submit]").click()
    page.wait_for_function("document.querySelector('#set-motion .msg').textContent === 'saved'")
    st = httpx.get(f"{server}/api/v1/motion/settings", timeout=10).json()
    assert st["compensation"] == "sign" and st["limits"]["x_um"][0] == -8000 and st["step_delay_us"] == 1200
    form.locator("[name=x_lo]").fill("13000")  # above the high limit (12000): refused, the field marked
    form.locator("button[type=submit]").click()
    page.wait_for_selector("#set-motion [name=x_lo].bad-field")
    msg = form.locator(".msg").text_content()  # named as the form names it, not as the API does
    assert msg.startswith("soft limit x (µm)") and "limits.x_um" not in msg, msg
    page.screenshot(path=str(ARTIFACTS / "ui-settings-motion-error.png"))
    form.locator("[name=x_lo]").fill("-12000")
    form.locator("[name=compensation]").select_option("slack_state")
    form.locator("[name=step_delay_us]").fill("1000")
    form.locator("button[type=submit]").click()
    page.wait_for_function("document.querySelector('#set-motion .msg').textContent === 'saved'")
    # camera: exposure saved; a bad gain refused and marked
    cam = page.locator("#set-camera")
    exp0 = httpx.get(f"{server}/api/v1/camera/settings", timeout=10).json()["exposure_ms"]
    cam.locator("[name=exposure_ms]").fill(f"{exp0 * 1.5:g}")
    cam.locator("button[type=submit]").click()
    page.wait_for_function("document.querySelector('#set-camera .msg').textContent === 'saved'")
    assert httpx.get(f"{server}/api/v1/camera/settings", timeout=10).json()["exposure_ms"] == pytest.approx(exp0 * 1.5)
    cam.locator("[name=gain]").fill("-3")
    cam.locator("button[type=submit]").click()
    page.wait_for_selector("#set-camera [name=gain].bad-field")
    cam.locator("[name=gain]").fill("1")
    cam.locator("[name=exposure_ms]").fill(f"{exp0:g}")
    cam.locator("button[type=submit]").click()
    page.wait_for_function("document.querySelector('#set-camera .msg').textContent === 'saved'")
    # objectives: the NA of one saved in its profile
    obj = page.locator("#set-objectives form[data-name='10x']")
    obj.locator("[name=na]").fill("0.3")
    obj.locator("button[type=submit]").click()
    page.wait_for_function("document.querySelector(\"#set-objectives form[data-name='10x'] .msg\").textContent === 'saved'")
    tenx = [o for o in httpx.get(f"{server}/api/v1/objectives", timeout=10).json()["items"] if o["name"] == "10x"][0]
    assert tenx["na"] == 0.3 and tenx["source"] == "profile"
    page.locator("#set-storage").scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "ui-settings-storage.png"))
    _tab(page, "control")


def _to_textured_centre(server, page) -> None:
    """To a field that is all tissue (found from the server's own simulated specimen), in focus, by relative moves
    (allowed also while the position is unverified)."""
    from types import SimpleNamespace

    from retroscope.bench.relocalize import _tissue_centre
    from retroscope.sim.config import SimConfig
    from retroscope.sim.specimen import make_specimen

    _wait_idle(server)
    t = httpx.get(server + "/api/v1/sim/truth", timeout=10).json()
    cfg = SimConfig.model_validate(t["config"])
    cx, cy = _tissue_centre(SimpleNamespace(specimen=make_specimen(cfg.specimen, cfg.seed)), (3000.0, 1800.0))
    r = httpx.post(server + "/api/v1/stage/move", json={"x_um": cx - t["stage_um"]["x"], "y_um": cy - t["stage_um"]["y"],
                                                       "relative": True}, headers=_client_headers(page), timeout=10)
    assert r.status_code == 200, r.text
    _wait_idle(server)
    t = httpx.get(server + "/api/v1/sim/truth", timeout=10).json()
    r = httpx.post(server + "/api/v1/stage/move", json={"z_um": t["focus_z_um"] - t["stage_um"]["z"], "relative": True},
                   headers=_client_headers(page), timeout=10)
    assert r.status_code == 200, r.text
    _wait_idle(server)


def _run_wizard(page, wid: str, fill: dict | None = None, timeout_ms: int = 120_000) -> str:
    page.click(f"#wizard-{wid}")
    page.wait_for_selector("#wizard[data-step='prepare']")
    for name, value in (fill or {}).items():
        page.locator(f"#wizard-form [name={name}]").fill(str(value))
    page.click("#wizard-start")
    page.wait_for_selector("#wizard[data-step='result']", timeout=timeout_ms)
    return page.locator("#wizard-result").inner_text()


def test_calibration_wizards_show_numbers_and_plots(page, server):
    _to_textured_centre(server, page)
    cam = page.evaluate("window.retroscope.camera")
    _tab(page, "calibrate")
    page.wait_for_selector("#wizard-pixel_scale")
    page.screenshot(path=str(ARTIFACTS / "ui-calibrate-list.png"))
    # pixel scale by hand: two taps on the live image and the distance between them (here: the true one)
    page.click("#wizard-pixel_scale")
    page.wait_for_selector("#wizard[data-step='prepare']")
    page.check("#wizard-form [name=manual]")
    _live_click(page, 0.2, 0.5)
    _live_click(page, 0.8, 0.5)
    pts = page.evaluate("window.retroscope.liveMeasure.points")
    px = math.hypot(pts[1][0] - pts[0][0], pts[1][1] - pts[0][1])  # image px (the view may shift: a banner)
    page.fill("#wizard-form [name=distance_um]", f"{px * cam['um_per_px']:.3f}")
    page.screenshot(path=str(ARTIFACTS / "ui-wizard-pixel-scale-prepare.png"))
    page.click("#wizard-start")
    page.wait_for_selector("#wizard[data-step='result']", timeout=60_000)
    text = page.locator("#wizard-result").inner_text()
    assert f"{cam['um_per_px']:.3f}"[:-1] in text, text
    page.click("#wizard-done")
    assert page.locator("#wizard").is_hidden() and page.locator("#wizard-list").is_visible()  # result gone after Done
    page.wait_for_function("!document.getElementById('scalebar-label').textContent.includes('nominal')")  # measured
    # camera ↔ stage: the job moves and measures; the wizard shows the matrix and the report's plots
    text = _run_wizard(page, "camera_stage", {"moves": 3})
    assert "rotation" in text and "A = [" in text, text
    page.wait_for_function("[...document.querySelectorAll('#wizard-plots img')].some(i => i.naturalWidth > 0)",
                           timeout=TIMEOUT_MS)
    page.screenshot(path=str(ARTIFACTS / "ui-wizard-camera-stage-result.png"))
    page.locator("#wizard-plots img").first.click()
    page.wait_for_selector("#plot-view:not([hidden])")
    page.screenshot(path=str(ARTIFACTS / "ui-wizard-plot.png"))
    page.click("#plot-close")
    page.click("#wizard-done")
    # stage scale: progress while it runs, then µm/step ± sd per axis
    page.click("#wizard-stage_scale")
    page.locator("#wizard-form [name=n]").fill("3")
    page.locator("#wizard-form [name=max_n]").fill("3")  # no more than 3: the stage scale goes on to max_n
    page.click("#wizard-start")
    page.wait_for_selector("#wizard[data-step='run']", timeout=TIMEOUT_MS)
    page.screenshot(path=str(ARTIFACTS / "ui-wizard-stage-scale-running.png"))
    page.wait_for_selector("#wizard[data-step='result']", timeout=120_000)
    text = page.locator("#wizard-result").inner_text()
    assert "x:" in text and "µm/step" in text and "(n 3)" in text, text
    page.screenshot(path=str(ARTIFACTS / "ui-wizard-stage-scale-result.png"))
    page.click("#wizard-done")
    page.wait_for_function("document.querySelector('#wizard-stage_scale b').textContent.startsWith('✓')")
    assert page.locator("#wizard-camera_stage b").text_content().startswith("✓")
    # objective offsets: the job turns the (virtual) nosepiece to 10x, focuses and finds the spot again; the
    # numbers against the simulator's (parfocal 6 µm, parcentric (12, −8) µm). On a centred textured spot, as
    # the wizard asks
    _to_textured_centre(server, page)
    try:
        text = _run_wizard(page, "offsets")
        assert "10x vs 4x" in text, text
        m = re.search(r"parfocal (-?[\d.]+) µm.*parcentric x (-?[\d.]+), y (-?[\d.]+) µm", text, re.S)
        assert m, text
        parfocal, px, py = map(float, m.groups())
        assert abs(parfocal - 6.0) < 4.4 and abs(px - 12.0) < 1.5 and abs(py + 8.0) < 1.5, text
        page.screenshot(path=str(ARTIFACTS / "ui-wizard-offsets-result.png"))
        page.click("#wizard-done")
        # the nosepiece is on 10x now: its matrix is the 4x's scaled (same camera, same stage), said as such, and
        # the first-run hint does not ask for a camera ↔ stage calibration of the 10x
        page.wait_for_function("(document.querySelector('#wizard-camera_stage b') || {}).textContent === "
                               "'✓ Camera ↔ stage (from 4x)' && document.querySelector('#wizard-pixel_scale b')"
                               ".textContent === '✓ Pixel scale (from 4x)'", timeout=TIMEOUT_MS)
    finally:  # the next tests work at 4x
        r = httpx.post(server + "/api/v1/objectives/active", json={"name": "4x"}, headers=_client_headers(page),
                       timeout=10)
        assert r.status_code == 200, r.text
    _tab(page, "control")
    _to_textured_centre(server, page)  # where the next tests expect tissue


def test_desktop_layout_screenshots(server, browser):
    """The same page at a desktop size: live view, mosaic viewer, settings."""
    ctx = browser.new_context(viewport={"width": 1366, "height": 800})
    try:
        pg = ctx.new_page()
        pg.set_default_timeout(TIMEOUT_MS)
        pg.goto(server + "/")
        pg.wait_for_function("window.retroscope.frames >= 3")
        pg.check("#show-hist")
        pg.check("#show-focus")
        pg.wait_for_timeout(800)
        pg.screenshot(path=str(ARTIFACTS / "ui-desktop-live.png"))
        _tab(pg, "gallery")
        pg.wait_for_selector("#gallery a.capture[data-type='scan']")
        pg.locator("#gallery a.capture[data-type='scan']").first.click()
        pg.wait_for_function("window.retroscope.tileViewer.info && window.retroscope.tileViewer.loaded > 0")
        # a slide never sent to a PACS says so beside its Publish button, and is no error in the log
        pg.wait_for_function("document.querySelector('#viewer-publish-msg').textContent === 'not published'")
        assert "never published" not in pg.inner_text("#log")
        pg.wait_for_timeout(300)
        pg.screenshot(path=str(ARTIFACTS / "ui-desktop-mosaic.png"))
        pg.click("#viewer-close")
        _tab(pg, "settings")
        pg.wait_for_timeout(500)
        pg.screenshot(path=str(ARTIFACTS / "ui-desktop-settings.png"))
    finally:
        ctx.close()


def test_hand_move_shows_unverified_and_relocalize_clears_it(page, server):
    _tab(page, "control")
    _wait_idle(server)
    h = _client_headers(page)
    centre = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
    j = httpx.post(server + "/api/v1/jobs", json={"kind": "scan", "params": {"plan": {"rows": 3, "cols": 3}}},
                   headers=h, timeout=10)
    assert j.status_code == 201, j.text
    jid = j.json()["id"]
    page.wait_for_function(f"(window.retroscope.jobs['{jid}'] || {{}}).state === 'completed'", timeout=180_000)
    r = httpx.post(server + "/api/v1/stage/move", json={"x_um": centre["x_um"], "y_um": centre["y_um"],
                                                       "relative": False}, headers=h, timeout=10)
    assert r.status_code == 200, r.text
    _wait_idle(server)
    t_end = time.monotonic() + 20
    while httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]["watch"] != "watching":
        assert time.monotonic() < t_end, "the watcher never took its reference"
        time.sleep(0.1)
    r = httpx.post(server + "/api/v1/sim/hand_move", json={"dx_um": 250.0, "dy_um": -150.0}, headers=h, timeout=10)
    assert r.status_code == 200, r.text
    page.wait_for_selector("#unverified-banner:not([hidden])", timeout=TIMEOUT_MS)
    assert "idle" in page.locator("#unverified-reason").text_content()
    # the warning leaves the live view usable at 800×480: one line, well under 40% of the view
    banner, live = page.locator("#unverified-banner").bounding_box(), page.locator("#live-wrap").bounding_box()
    assert banner["height"] <= 0.15 * live["height"], (banner, live)
    page.screenshot(path=str(ARTIFACTS / "ui-position-unverified.png"))
    page.click("#relocalize")
    page.wait_for_selector("#unverified-banner", state="hidden", timeout=60_000)
    st = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
    assert st["position_verified"]
    page.screenshot(path=str(ARTIFACTS / "ui-position-relocalized.png"))


def test_home_z_button_asks_first_then_homes_z_on_its_switch(page, server):
    _tab(page, "control")
    _wait_idle(server)

    def home_jobs() -> list:
        return [j for j in httpx.get(server + "/api/v1/jobs", timeout=10).json()["items"] if j["kind"] == "home"]

    z0 = _truth(server)["z"]
    asked = []
    page.once("dialog", lambda d: (asked.append(d.message), d.dismiss()))
    page.click("#home-z")
    page.wait_for_timeout(500)
    assert asked and "limit switch" in asked[0]
    assert home_jobs() == []  # declined: nothing started
    page.once("dialog", lambda d: d.accept())
    page.click("#home-z")
    page.wait_for_function("Object.values(window.retroscope.jobs).some((j) => j.kind === 'home' && "
                           "j.state === 'completed')", timeout=60_000)
    (job,) = home_jobs()
    assert page.locator(f"#job-{job['id']} .title").text_content() == "home · completed"
    page.screenshot(path=str(ARTIFACTS / "ui-home-z.png"))
    # z now counts from the switch (the virtual microscope's is at −950 µm) and is back where it started (the
    # way down and up: ~1% move-length error)
    z = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]["z_um"]
    assert z == pytest.approx(z0 + 950.0, abs=0.03 * (z0 + 950.0) + 1.0), (z, z0)
    assert _truth(server)["z"] == pytest.approx(z0, abs=0.03 * (z0 + 950.0) + 1.0)
