"""The touch UI in a real browser: Debian's chromium, headless, driven by Playwright (never a downloaded browser).

`retroscope serve` runs as a subprocess on a free port (virtual microscope through the Sangaboard emulator,
`--sim-speed 50`). The test opens the page, sees live frames arrive, holds the jog pad and sees the stage and
the image move, taps to move, starts a snapshot job and finds it in the gallery, presses the e-stop, runs
autofocus and watches its progress and focus curve, runs a 3×3 scan and finds it in the gallery (measures on it
and goes to its position), and measures a distance on the live view.
Screenshots are kept in build/test-artifacts/ (or $RETROSCOPE_TEST_ARTIFACTS).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import httpx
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
def page(server):
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, timeout=60_000,
                                    args=["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                                          "--disable-component-update", "--disable-sync", "--no-first-run",
                                          "--disable-quic"])
        try:
            ctx = browser.new_context(viewport={"width": 800, "height": 480})  # the Pi touchscreen
            pg = ctx.new_page()
            pg.set_default_timeout(TIMEOUT_MS)
            pg.goto(server + "/")
            yield pg
        finally:
            browser.close()


def _truth(server) -> dict:
    return httpx.get(server + "/api/v1/sim/truth", timeout=10).json()["stage_um"]


def _wait_idle(server, timeout_s=15):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]["moving"]:
            return
        time.sleep(0.05)


def _frame_png(page) -> bytes:
    return page.locator("#live").screenshot()


def test_page_shows_live_frames(page):
    page.wait_for_function("window.retroscope && window.retroscope.frames >= 3", timeout=TIMEOUT_MS)
    first = page.evaluate("window.retroscope.lastFrameIndex")
    page.wait_for_function(f"window.retroscope.lastFrameIndex > {first}", timeout=TIMEOUT_MS)
    page.wait_for_function("document.getElementById('conn').textContent === 'online'", timeout=TIMEOUT_MS)
    assert page.locator("#mode").text_content() == "sim"
    assert "µm" in page.locator("#scalebar-label").text_content()
    page.screenshot(path=str(ARTIFACTS / "ui-live.png"))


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


def test_snapshot_button_starts_a_job_that_lands_in_the_gallery(page):
    page.click("#job-snapshot")
    page.wait_for_selector(".job[data-state='completed']", timeout=60_000)
    assert page.locator(".job[data-state='completed'] progress").first.get_attribute("max") == "1"
    page.wait_for_selector("#gallery a.capture img", timeout=TIMEOUT_MS)
    page.screenshot(path=str(ARTIFACTS / "ui-snapshot.png"))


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
    page.screenshot(path=str(ARTIFACTS / "ui-estop.png"))


def _client_headers(page) -> dict:
    return {"X-Client-Id": page.evaluate("localStorage.getItem('retroscope_client')")}


def test_autofocus_shows_progress_and_the_focus_curve(page, server):
    _wait_idle(server)
    r = httpx.post(server + "/api/v1/stage/move", json={"z_um": 60, "relative": True}, headers=_client_headers(page),
                   timeout=10)  # about one DOF off focus at 4x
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
    assert final["state"] == "completed", final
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
    thumb = page.locator("#gallery a.capture[data-type='scan']").first
    thumb.wait_for(timeout=TIMEOUT_MS)
    page.wait_for_function("[...document.querySelectorAll(\"#gallery a.capture[data-type='scan'] img\")]"
                           ".some(i => i.complete && i.naturalWidth > 0)", timeout=TIMEOUT_MS)
    thumb.scroll_into_view_if_needed()
    page.screenshot(path=str(ARTIFACTS / "ui-gallery-scan.png"))
    thumb.click()
    page.wait_for_selector("#viewer:not([hidden])", timeout=TIMEOUT_MS)
    page.wait_for_function("document.getElementById('viewer-img').naturalWidth > 0", timeout=TIMEOUT_MS)
    cap = page.evaluate("window.retroscope.viewer.cap")
    assert cap["type"] == "scan" and cap["um_per_px"] > 0
    # measure on the stored image: preview pixels × (capture width / preview width) × its µm/px
    page.click("#viewer-measure")
    box = page.locator("#viewer-img").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.2, box["y"] + box["height"] * 0.5)
    page.mouse.click(box["x"] + box["width"] * 0.7, box["y"] + box["height"] * 0.5)
    um = page.evaluate("window.retroscope.viewerMeasure.um")
    expected = 0.5 * cap["width"] * cap["um_per_px"]
    assert um == pytest.approx(expected, rel=0.03), (um, expected)
    page.screenshot(path=str(ARTIFACTS / "ui-gallery-viewer-measure.png"))
    before = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
    page.click("#viewer-goto")
    page.wait_for_selector("#viewer[hidden]", state="attached", timeout=TIMEOUT_MS)
    t_end = time.monotonic() + 30
    st = before
    while time.monotonic() < t_end:
        st = httpx.get(server + "/api/v1/status", timeout=10).json()["stage"]
        if not st["moving"] and abs(st["x_um"] - cap["x_um"]) < 5 and abs(st["y_um"] - cap["y_um"]) < 5:
            break
        time.sleep(0.1)
    assert abs(st["x_um"] - cap["x_um"]) < 5 and abs(st["y_um"] - cap["y_um"]) < 5, (before, st, cap)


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
