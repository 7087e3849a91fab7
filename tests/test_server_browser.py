"""The touch UI in a real browser: Debian's chromium, headless, driven by Playwright (never a downloaded browser).

`retroscope serve` runs as a subprocess on a free port (virtual microscope through the Sangaboard emulator,
`--sim-speed 50`). The test opens the page, sees live frames arrive, holds the jog pad and sees the stage and
the image move, taps to move, starts a snapshot job and finds it in the gallery, and presses the e-stop.
Screenshots are kept in build/test-artifacts/ (or $RETROSCOPE_TEST_ARTIFACTS).
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(os.environ.get("RETROSCOPE_TEST_ARTIFACTS", Path(__file__).parents[1] / "build" / "test-artifacts"))
TIMEOUT_MS = 30_000

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed "
                                "('make test' installs it)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("serve")
    port = _free_port()
    exe = Path(sys.executable).with_name("retroscope")
    proc = subprocess.Popen([str(exe), "serve", "--port", str(port), "--sim-speed", "50", "--stream-fps", "10",
                             "--config-dir", str(d / "cfg"), "--data-dir", str(d / "data")],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        t_end = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/api/v1/status", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc.poll() is not None or time.monotonic() > t_end:
                out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
                pytest.fail(f"retroscope serve did not come up: {out}")
            time.sleep(0.2)
        yield base
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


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
    t0 = _truth(server)
    box = page.locator("#live").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.8, box["y"] + box["height"] * 0.5)
    t_end = time.monotonic() + 15
    while time.monotonic() < t_end and abs(_truth(server)["x"] - t0["x"]) < 50:
        time.sleep(0.1)
    assert abs(_truth(server)["x"] - t0["x"]) > 50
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
