"""The stack viewer: a stack's planes, each with its z, one at a time beside the fused image — through the API
(each plane read alone from the planes file) and in the gallery's viewer at 800×480 (Debian's chromium)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from serve_process import retroscope_serve

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARTIFACTS = Path(os.environ.get("RETROSCOPE_TEST_ARTIFACTS", Path(__file__).parents[1] / "build" / "test-artifacts"))


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """(server URL, the stack capture) after one 3-plane stack job."""
    with retroscope_serve(tmp_path_factory.mktemp("stack"), sim_speed=50, stream_fps=5) as (base, _):
        with httpx.Client(base_url=base + "/api/v1", timeout=30) as c:
            r = c.post("/jobs/stack", json={"planes": 3})
            assert r.status_code == 201, r.text
            t_end = time.monotonic() + 180
            while (j := c.get(f"/jobs/{r.json()['id']}").json())["state"] not in ("completed", "failed", "cancelled"):
                assert time.monotonic() < t_end, j
                time.sleep(0.2)
            assert j["state"] == "completed", j
            cap = c.get(f"/captures/{j['result']['capture_id']}").json()
            yield base, cap


def test_each_plane_is_served_with_its_z(stack):
    base, cap = stack
    api = base + "/api/v1/captures/" + cap["id"]
    info = httpx.get(api + "/planes", timeout=30).json()
    assert info["planes"] == 3 and len(info["z_um"]) == 3 and info["z_um"] == sorted(info["z_um"])
    means = []
    for k in range(3):
        r = httpx.get(f"{api}/planes/{k}.jpg", timeout=30)
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (cap["height"], cap["width"])
        means.append(float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var()))
    assert len(set(round(m, 3) for m in means)) == 3  # three planes, three focus levels: not one image thrice
    missing = httpx.get(f"{api}/planes/3.jpg", timeout=30)
    assert missing.status_code == 404 and "plane" in missing.text


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed ('make test' does)")
def test_the_viewer_steps_through_the_planes(stack):
    from playwright.sync_api import sync_playwright

    base, cap = stack
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-gpu", "--disable-background-networking"])
        try:
            page = b.new_context(viewport={"width": 800, "height": 480}).new_page()
            page.set_default_timeout(30_000)
            page.goto(base + "/")
            page.click("#tab-btn-gallery")
            page.locator(f"#gallery a.capture[data-id='{cap['id']}']").click()
            page.wait_for_selector("#viewer-planes:not([hidden])")
            assert "fused image (3 planes)" in page.locator("#viewer-plane-label").text_content()
            page.click("#viewer-plane-next")
            page.click("#viewer-plane-next")
            page.wait_for_function("document.getElementById('viewer-plane-img').complete && "
                                   "document.getElementById('viewer-plane-img').naturalWidth > 0")
            label = page.locator("#viewer-plane-label").text_content()
            assert label.startswith("plane 2 of 3 · z ") and label.endswith(" µm"), label
            assert page.locator("#viewer-plane-img").is_visible()
            page.screenshot(path=str(ARTIFACTS / "ui-stack-plane-800x480.png"))
            page.click("#viewer-plane-prev")
            page.click("#viewer-plane-prev")  # back to the fused image
            assert page.locator("#viewer-plane-img").is_hidden()
            assert "fused" in page.locator("#viewer-plane-label").text_content()
        finally:
            b.close()


@pytest.mark.parametrize("planes, step", [(2, 27.5), (7, 0.65), (10, 0.1), (40, 0.3)])
def test_stack_planes_are_a_useq_z_plan_around_the_focus(planes, step):
    from retroscope.acquisition.stack import plane_positions

    zs = plane_positions(100.0, planes, step)
    assert len(zs) == planes and zs == sorted(zs)
    assert np.mean(zs) == pytest.approx(100.0) and np.diff(zs) == pytest.approx([step] * (planes - 1))
