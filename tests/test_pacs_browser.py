"""The gallery's telepathology in a real browser (Debian's chromium, headless): a published slide shows its
state, the PACS's slides are listed and open in the tile viewer; and the same slide in Orthanc's own WSI viewer.
Screenshots go to build/test-artifacts (pacs-*.png)."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import pytest

from orthanc_server import PASSWORD, USER, OrthancServer
from serve_process import retroscope_serve
from slide_fixtures import make_slide
from test_server_browser import ARTIFACTS, CHROMIUM, TIMEOUT_MS, browser  # noqa: F401  (browser: a fixture)

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed "
                                "('make test' installs it)")
WAIT_S = 180  # a busy machine


@pytest.fixture(scope="module")
def orthanc(tmp_path_factory):
    with OrthancServer(tmp_path_factory.mktemp("orthanc")) as server:
        yield server


@pytest.fixture(scope="module")
def published(tmp_path_factory, orthanc):
    """A server with a PACS configured and one stitched slide sent to it: (base URL, publication)."""
    from retroscope.storage import CaptureLibrary

    folder = tmp_path_factory.mktemp("serve")
    with retroscope_serve(folder, sim_speed=50, stream_fps=5) as (base, proc):
        lib = CaptureLibrary(folder / "data" / "library")
        try:
            rec, _ = make_slide(lib, width=2600, height=1800, slide_id="TEACH-12", name="mosaic colon")
        finally:
            lib.close()
        h = {"X-Client-Id": "setup"}
        viewer = orthanc.url + "/wsi/app/viewer.html?series={orthanc_series}"
        r = httpx.put(base + "/api/v1/pacs", headers=h, timeout=30, json={
            "url": orthanc.dicomweb, "username": USER, "password": PASSWORD, "station_name": "Optiphot 66",
            "viewer_url": viewer})
        assert r.status_code == 200, r.text
        assert httpx.post(f"{base}/api/v1/captures/{rec.id}/publish", headers=h, timeout=30).status_code == 202
        t_end = time.monotonic() + WAIT_S
        while (pub := httpx.get(f"{base}/api/v1/captures/{rec.id}/publication", timeout=30).json())["state"] != "sent":
            assert pub["state"] != "failed" and time.monotonic() < t_end, pub
            time.sleep(0.5)
        yield base, pub


def test_gallery_shows_the_state_and_opens_the_pacs_slide(published, browser):  # noqa: F811
    base, pub = published
    ctx = browser.new_context(viewport={"width": 800, "height": 480})
    page = ctx.new_page()
    page.set_default_timeout(TIMEOUT_MS * 3)
    try:
        page.goto(base + "/")
        page.click("#tab-btn-gallery")
        badge = page.locator('#gallery .pacs-badge[data-state="sent"]')
        badge.first.wait_for()
        assert badge.first.inner_text() == "✓ PACS"
        page.locator("#gallery a.capture", has=page.locator('.pacs-badge[data-state="sent"]')).first.click()
        page.wait_for_function("() => document.querySelector('#viewer-publish-msg').textContent.startsWith('sent')")
        assert page.locator("#viewer-pacs-open").get_attribute("href").startswith("http")
        page.screenshot(path=str(ARTIFACTS / "pacs-viewer-local.png"))
        page.click("#viewer-close")
        item = page.locator(f'#pacs-slides a[data-series="{pub["series_uid"]}"]')
        item.wait_for()
        assert "TEACH-12" in item.inner_text() and "Optiphot 66" in item.inner_text()
        page.wait_for_function("(s) => { const i = document.querySelector(`#pacs-slides a[data-series='${s}'] img`);"
                               " return i && i.complete && i.naturalWidth > 0; }", arg=pub["series_uid"])
        page.screenshot(path=str(ARTIFACTS / "pacs-gallery.png"), full_page=True)
        item.click()
        page.wait_for_selector("#viewer.pacs-mode:not([hidden])")
        page.wait_for_function("() => state.tileViewer.loaded >= 1 && state.tileViewer.info.width === 2600")
        assert page.locator("#viewer-stitch").is_hidden() and page.locator("#viewer-delete").is_hidden()
        assert "TEACH-12" in page.inner_text("#viewer-info")
        page.click("#viewer-zoom-in")
        page.click("#viewer-zoom-in")
        page.wait_for_function("() => state.tileViewer.level === 0 && state.tileViewer.loaded >= 3")
        page.wait_for_timeout(500)
        page.screenshot(path=str(ARTIFACTS / "pacs-viewer-remote.png"))
    finally:
        ctx.close()


def test_the_slide_opens_in_orthancs_own_wsi_viewer(published, orthanc, browser):  # noqa: F811
    _, pub = published
    ctx = browser.new_context(viewport={"width": 1000, "height": 700},
                              http_credentials={"username": USER, "password": PASSWORD})
    page = ctx.new_page()
    page.set_default_timeout(TIMEOUT_MS * 3)
    tiles = []
    page.on("response", lambda r: tiles.append(r) if "/wsi/tiles/" in r.url else None)
    try:
        page.goto(pub["viewer_url"])
        t_end = time.monotonic() + WAIT_S
        while not any(r.status == 200 for r in tiles):
            assert time.monotonic() < t_end, [(r.url, r.status) for r in tiles]
            page.wait_for_timeout(250)
        page.wait_for_timeout(2000)  # the rest of the visible tiles
        page.screenshot(path=str(ARTIFACTS / "pacs-orthanc-wsi-viewer.png"))
        ok = [r for r in tiles if r.status == 200]
        assert ok and all(r.headers.get("content-type", "").startswith("image/") for r in ok)
    finally:
        ctx.close()
