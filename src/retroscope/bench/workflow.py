"""`retroscope bench workflow`: a scripted newcomer's session through the UI only, beside a CPU hog.

Each run: a fresh `retroscope serve` on the virtual microscope (its own config and data dir), Debian's chromium
(headless, Playwright, never a downloaded browser) at 800×480, and only what a person does on the page: the
stage micrometer on (the Calibrate tab's slide swap), autofocus, the pixel-scale wizard, the tissue slide on,
autofocus, the camera ↔ stage, stage-scale, backlash and offsets wizards in their order, autofocus, a 5×5 scan
with a focus map (the Control tab's acquisition settings), stitch it (the gallery viewer), open the mosaic, go
to a tile's centre on it ("Go to a point"), snapshot. A step that fails is recorded with its message and is tried once more (a newcomer
taps "Run again"; counted in `retries`); the run goes on where it can. A screenshot is kept per step.

Scoring only (never set-up): after "Go to a point" on the mosaic, a tap on a tile's centre (where the stitch put
it: stitch.json; another tile each run), `go_to_tile_ncc` is the normalised cross-correlation of the live frame
(`/camera/snapshot.jpg`) and that tile (read from the scan folder on disk); the simulator's truth (`/sim/truth`) is recorded beside it. `false_unverified`
counts the times the server (and so the header) turned to 'position unverified': the script never moves the
stage by hand, so each one is false. `taps` are the clicks, fills and selections the script makes. Each step
also records `drift_um`: how far the instrument's believed x, y has moved from the simulator's true stage
position since the fresh start (a job that loses position without noticing shows here). `live_fps_scan` is the
page's own count of live frames received while the scan ran ÷ the scan's time (this one client).

The CPU hog: `hogs` busy-loop processes started here and stopped at the end whatever happens, so the load
average is ≥ 4 (sampled during the run: `load_min`, `load_max`).
"""

from __future__ import annotations

import json
import os
import signal
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from retroscope.bench.harness import CpuHog, start_sim_server, stop_server

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", "--disable-quic"]
VIEWPORT = {"width": 800, "height": 480}  # the Pi touchscreen
TARGETS = {"failed_steps": 0, "go_to_tile_ncc_min": 0.8, "false_unverified": 0, "taps_per_run": 60}
TERMINAL = ("completed", "failed", "cancelled")


class WorkflowBenchError(RuntimeError):
    pass


class StepFailed(Exception):
    pass


# --- the server ------------------------------------------------------------------------------------------------

def _http(base: str, method: str, path: str, timeout: float = 30.0) -> dict:
    req = urllib.request.Request(base + path, method=method, headers={"X-Client-Id": "bench-workflow-scorer"})
    with urllib.request.urlopen(req, timeout=timeout) as r:
        return json.loads(r.read() or b"null")


def _http_bytes(base: str, path: str, timeout: float = 30.0) -> bytes:
    with urllib.request.urlopen(base + path, timeout=timeout) as r:
        return r.read()


class _UnverifiedWatch:
    """Polls /status: every turn from verified to unverified is counted (with its reason)."""

    def __init__(self, base: str):
        self.base, self.events, self.loads = base, [], []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-workflow-watch", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(10)

    def _run(self) -> None:
        verified = True
        while not self._stop.wait(0.5):
            self.loads.append(os.getloadavg()[0])
            try:
                st = _http(self.base, "GET", "/api/v1/status", timeout=10)
            except (OSError, ValueError):
                continue
            now = bool(st.get("position_verified", True))
            if verified and not now:
                self.events.append(str(st.get("unverified_reason")))
            verified = now


# --- one run ---------------------------------------------------------------------------------------------------

@dataclass
class _Run:
    index: int
    out: Path
    steps: list[dict] = field(default_factory=list)
    taps: int = 0
    retries: int = 0
    ncc: float | None = None
    goto: dict = field(default_factory=dict)
    frame0: tuple[float, float] | None = None  # believed − true stage x, y at the fresh start
    unverified: list[str] = field(default_factory=list)  # the reasons, one per turn to unverified
    loads: list[float] = field(default_factory=list)
    scan_fps: float | None = None


def _drift_um(base: str, run: _Run) -> list[float] | None:
    """Scoring only: how far the instrument's belief of x, y has moved from the stage's truth since the start."""
    try:
        st = _http(base, "GET", "/api/v1/status")["stage"]
        t = _http(base, "GET", "/api/v1/sim/truth")["stage_um"]
    except (OSError, ValueError, KeyError):
        return None
    d = (st["x_um"] - t["x"], st["y_um"] - t["y"])
    if run.frame0 is None:
        run.frame0 = d
    return [round(d[0] - run.frame0[0], 1), round(d[1] - run.frame0[1], 1)]


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float64) - a.mean()
    b = b.astype(np.float64) - b.mean()
    d = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / d) if d > 0 else 0.0


def _gray(img: np.ndarray) -> np.ndarray:
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3], cv2.COLOR_RGB2GRAY) if img.shape[2] >= 3 else img[..., 0]
    return img.astype(np.float32)


class _Newcomer:
    """The page and what a person does on it; every tap counted."""

    def __init__(self, page, base: str, run: _Run, progress: Callable[[str], None]):
        self.page, self.base, self.run, self.progress = page, base, run, progress

    # taps
    def click(self, sel: str, **kw) -> None:
        self.run.taps += 1
        self.page.click(sel, **kw)

    def fill(self, sel: str, value: str) -> None:
        self.run.taps += 1
        self.page.fill(sel, value)

    def select(self, sel: str, value: str) -> None:
        self.run.taps += 1
        self.page.select_option(sel, value)

    def tab(self, name: str) -> None:
        if self.page.evaluate("window.retroscope.tab") == name and \
                self.page.locator(f"#tab-{name}").is_visible():
            return
        self.click(f"#tab-btn-{name}")
        self.page.wait_for_selector(f"#tab-{name}:not([hidden])")

    # waits
    def job_ids(self) -> set[str]:
        return set(self.page.evaluate("Object.keys(window.retroscope.jobs)"))

    def wait_new_job(self, kind: str, before: set[str], timeout_s: float) -> dict:
        """The job of `kind` the last tap started, once finished (the page's own job list, from its events)."""
        js = ("([kind, before]) => Object.values(window.retroscope.jobs).find(j => j.kind === kind && "
              "!before.includes(j.id) && ['completed', 'failed', 'cancelled'].includes(j.state)) || null")
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            j = self.page.evaluate(js, [kind, sorted(before)])
            if j:
                full = _http(self.base, "GET", f"/api/v1/jobs/{j['id']}")  # its error text, for the report
                return full
            self.page.wait_for_timeout(500)
        raise StepFailed(f"no {kind} job finished within {timeout_s:.0f} s of the tap")

    def stage_idle(self, timeout_s: float = 60) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if not _http(self.base, "GET", "/api/v1/status")["stage"]["moving"]:
                return
            time.sleep(0.2)
        raise StepFailed(f"the stage still moving after {timeout_s:.0f} s")


def _step(nc: _Newcomer, name: str, fn: Callable[[], str | None], retry: bool = True) -> bool:
    run = nc.run
    t0 = time.monotonic()
    attempts, msg, ok = 0, "", False
    while True:
        attempts += 1
        try:
            msg = fn() or ""
            ok = True
        except Exception as exc:  # noqa: BLE001  (a failed step is a finding: recorded, the run goes on)
            msg = f"{type(exc).__name__}: {exc}".splitlines()[0][:400] if not isinstance(exc, StepFailed) \
                else str(exc)[:600]
        if ok or not retry or attempts >= 2:
            break
        run.retries += 1
        nc.progress(f"run {run.index + 1}: {name} failed ({msg[:80]}); once more")
    shot = run.out / f"run{run.index + 1}-{len(run.steps) + 1:02d}-{name}.png"
    ui_log: list[str] = []
    try:
        nc.page.wait_for_timeout(700)  # the page's own refresh after the step (lists re-read, ticks) is in the shot
        nc.page.screenshot(path=str(shot))
        # what the page told the newcomer meanwhile (its log's newest lines): a failed step's own words
        ui_log = nc.page.evaluate("[...document.querySelectorAll('#log > *')].slice(0, 8).map(e => e.textContent)")
    except Exception:  # noqa: BLE001  (a page that is gone has no screenshot)
        shot = None
    run.steps.append({"step": name, "ok": ok, "s": round(time.monotonic() - t0, 1), "attempts": attempts,
                      "message": msg, "screenshot": shot.name if shot else None,
                      "drift_um": _drift_um(nc.base, run), "ui_log": ui_log})
    nc.progress(f"run {run.index + 1}: {name} {'ok' if ok else 'FAILED'} ({time.monotonic() - t0:.0f} s)")
    return ok


def _job_button(nc: _Newcomer, button: str, kind: str, timeout_s: float) -> str:
    nc.tab("control")
    before = nc.job_ids()
    nc.click(f"#{button}")
    j = nc.wait_new_job(kind, before, timeout_s)
    if j["state"] != "completed":
        raise StepFailed(f"{kind} {j['state']}: {j.get('error') or j.get('message') or ''}")
    return j.get("message") or ""


def _slide(nc: _Newcomer, kind: str) -> str:
    nc.tab("calibrate")
    nc.page.wait_for_selector("#sim-slide:not([hidden])")
    nc.click(f"#sim-slide button[data-slide={kind}]")
    nc.page.wait_for_function(f"document.querySelector('#sim-slide button[data-slide={kind}]')"
                              ".classList.contains('active')")
    return ""


def _wizard(nc: _Newcomer, wid: str, timeout_s: float) -> str:
    nc.tab("calibrate")
    page = nc.page
    if page.locator("#wizard").is_visible():  # a wizard left open by a step before: close it as a person would
        if page.locator("#wizard-done").is_visible():
            nc.click("#wizard-done")
        elif page.locator("#wizard-cancel").is_visible():
            nc.click("#wizard-cancel")
            page.wait_for_selector("#wizard-done", timeout=120_000)
            nc.click("#wizard-done")
        else:
            nc.run.taps += 1
            page.locator("#wizard button.small", has_text="Back").first.click()
    page.wait_for_selector(f"#wizard-{wid}")
    nc.click(f"#wizard-{wid}")
    page.wait_for_selector(f"#wizard[data-wizard='{wid}'][data-step='prepare']")
    nc.click("#wizard-start")
    from playwright.sync_api import TimeoutError as PageTimeout

    try:
        page.wait_for_selector("#wizard[data-step='result'] #wizard-result", timeout=timeout_s * 1000)
    except PageTimeout:
        raise StepFailed(f"wizard {wid}: no result within {timeout_s:.0f} s; it shows: "
                         + page.locator("#wizard").inner_text().strip().replace("\n", " | ")[:300]) from None
    text = page.locator("#wizard-result").inner_text().strip()
    bad = "bad" in (page.locator("#wizard-result").get_attribute("class") or "")
    nc.click("#wizard-done")
    if bad:
        raise StepFailed(f"wizard {wid}: {text}")
    return " | ".join(text.splitlines())


def _scan(nc: _Newcomer, rows: int, cols: int, timeout_s: float) -> str:
    nc.tab("control")
    page = nc.page
    if not page.locator("#acq-form").is_visible():
        nc.click("#acq summary")
    nc.fill("#acq-form [name=rows]", str(rows))
    nc.fill("#acq-form [name=cols]", str(cols))
    nc.select("#acq-form [name=focus_mode]", "map")  # the change event saves the settings
    page.wait_for_function(f"document.getElementById('job-scan').textContent === 'Scan {rows}×{cols}'")
    nc.click("#acq summary")  # folded again: the job buttons stay in view
    frames0, t0 = page.evaluate("window.retroscope.frames"), time.monotonic()
    try:
        return _job_button(nc, "job-scan", "scan", timeout_s)
    finally:  # the live view's frame rate in this one client while the scan ran (the issue's ≥ 15 fps)
        nc.run.scan_fps = round((page.evaluate("window.retroscope.frames") - frames0) / (time.monotonic() - t0), 2)


def _open_scan(nc: _Newcomer) -> dict:
    nc.tab("gallery")
    page = nc.page
    thumb = page.locator("#gallery a.capture[data-type='scan']").first
    thumb.wait_for()
    nc.run.taps += 1
    thumb.click()
    page.wait_for_function("window.retroscope.viewer.cap && window.retroscope.tileViewer.info && "
                           "window.retroscope.tileViewer.loaded > 0")
    return page.evaluate("window.retroscope.viewer.cap")


def _stitch(nc: _Newcomer, overview: dict, timeout_s: float) -> dict:
    page = nc.page
    page.wait_for_selector("#viewer-stitch:not([hidden])")
    nc.click("#viewer-stitch")
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        cap = page.evaluate("window.retroscope.viewer.cap")
        if cap and cap.get("parent_id") == overview["id"] and page.evaluate(
                "!!(window.retroscope.tileViewer.info && window.retroscope.tileViewer.loaded > 0)"):
            return cap
        err = page.locator("#viewer-stitch-msg.bad")
        if err.count() and err.inner_text().strip():
            raise StepFailed("stitch: " + err.inner_text().strip())
        page.wait_for_timeout(500)
    raise StepFailed(f"the stitched mosaic did not open within {timeout_s:.0f} s "
                     f"({page.locator('#viewer-stitch-msg').inner_text()})")


def _tile_to_visit(folder: Path, run_index: int):
    """The scan's tile this run goes to (another each run: the middle one first), its file, and where its centre
    lies in the mosaic image, from the stitch's own solved positions (stitch.json) — scoring only."""
    from retroscope.acquisition.scan import load_scan
    from retroscope.imaging.blend import mosaic_bounds

    meta, recs = load_scan(folder)
    stitched = json.loads((folder / "stitch.json").read_text(encoding="utf-8"))["per_tile"]
    if not recs or not stitched:
        raise StepFailed(f"no tiles stitched in {folder}")
    h, w = meta["tile_shape"]
    solved = np.array([t["solved_px"] for t in stitched], float)
    origin, _ = mosaic_bounds(solved, (h, w))
    k = (len(stitched) // 2 + 7 * run_index) % len(stitched)
    t = stitched[k]
    rec = next(r for r in recs if r.index == t["index"])
    centre = solved[k] - np.asarray(origin, float) + np.array([w / 2, h / 2])
    return rec, folder / "tiles" / rec.file, (float(centre[0]), float(centre[1]))


def _go_to_tile(nc: _Newcomer, mosaic: dict, overview: dict, data_dir: Path) -> str:
    """In the mosaic viewer: "Go to a point", a tap on a tile's centre; the live view must then show that tile."""
    import cv2
    import tifffile

    page = nc.page
    folder = Path(((overview.get("params") or {}).get("params") or {}).get("folder") or "")
    if not folder.is_absolute():
        folder = data_dir / folder
    rec, tile_path, (cx, cy) = _tile_to_visit(folder, nc.run.index)
    page.wait_for_selector("#viewer-point:not([hidden])")
    before = nc.job_ids()
    nc.click("#viewer-point")
    sx, sy = page.evaluate(f"window.retroscope.tileViewer.toScreen({cx}, {cy})")
    box = page.locator("#viewer-canvas").bounding_box()
    if not (0 <= sx <= box["width"] and 0 <= sy <= box["height"]):
        raise StepFailed(f"tile {rec.index}'s centre is not on the viewer's screen ({sx:.0f}, {sy:.0f})")
    nc.run.taps += 1
    page.mouse.click(box["x"] + sx, box["y"] + sy)
    page.wait_for_selector("#viewer", state="hidden")
    focused = nc.wait_new_job("autofocus", before, 300)  # the point goes to the centre, then focuses there
    if focused.get("state") != "completed":
        raise StepFailed(f"the autofocus after go to a point: {focused.get('state')} {focused.get('error') or ''}")
    nc.stage_idle(120)
    time.sleep(1.0)  # a fresh frame after the stop
    st = _http(nc.base, "GET", "/api/v1/status")["stage"]
    truth = _http(nc.base, "GET", "/api/v1/sim/truth")["stage_um"]  # scoring only
    tile = _gray(tifffile.imread(tile_path))
    live = cv2.imdecode(np.frombuffer(_http_bytes(nc.base, "/api/v1/camera/snapshot.jpg"), np.uint8),
                        cv2.IMREAD_GRAYSCALE).astype(np.float32)
    if live.shape != tile.shape:
        live = cv2.resize(live, (tile.shape[1], tile.shape[0]), interpolation=cv2.INTER_AREA)
    nc.run.ncc = _ncc(live, tile)
    # the jobs the go-to ran (the re-localization that corrects the move, the autofocus): their ends, for the report
    jobs = [_http(nc.base, "GET", f"/api/v1/jobs/{i}") for i in sorted(nc.job_ids() - before)]
    nc.run.goto = {"jobs": [{"kind": j.get("kind"), "state": j.get("state"), "error": j.get("error"),
                             "result": j.get("result")} for j in jobs],
                   "tile_centre_mosaic_px": [cx, cy], "stage_um": [st["x_um"], st["y_um"], st["z_um"]],
                   "truth_um": [truth["x"], truth["y"], truth["z"]],
                   "tile": {"index": rec.index, "row": rec.row, "col": rec.col},
                   "tile_stage_um": list(rec.stage_um), "ncc": round(nc.run.ncc, 4)}
    cv2.imwrite(str(nc.run.out / f"run{nc.run.index + 1}-goto-live-vs-tile.png"),
                np.hstack([np.clip(live, 0, 255), np.clip(tile * (255.0 / max(tile.max(), 1)) if tile.max() > 255
                                                          else tile, 0, 255)]).astype(np.uint8))
    msg = f"NCC {nc.run.ncc:.3f} with tile {rec.index} (row {rec.row}, col {rec.col})"
    if nc.run.ncc < TARGETS["go_to_tile_ncc_min"]:
        raise StepFailed(msg + f" < {TARGETS['go_to_tile_ncc_min']}; stage {st['x_um']:.1f}, {st['y_um']:.1f}; "
                               f"tile {rec.stage_um[0]:.1f}, {rec.stage_um[1]:.1f}")
    return msg


def _one_run(browser, index: int, out: Path, sim_speed: float, sim_config: Path | None, rows: int, cols: int,
             progress: Callable[[str], None], results: list[_Run]) -> None:
    run = _Run(index, out)
    results.append(run)  # an interrupted run still counts what it did
    work = Path(tempfile.mkdtemp(prefix=f"bench-workflow-{index + 1}-"))
    proc, base = start_sim_server(work, sim_speed=sim_speed, sim_config=sim_config, error=WorkflowBenchError)
    watch = _UnverifiedWatch(base)
    run.unverified = watch.events
    ctx = None
    try:
        watch.start()
        ctx = browser.new_context(viewport=VIEWPORT)
        page = ctx.new_page()
        page.set_default_timeout(60_000)
        nc = _Newcomer(page, base, run, progress)
        long = 900.0

        def start() -> str:
            page.goto(base + "/")
            page.wait_for_function("window.retroscope && window.retroscope.frames >= 3")
            page.wait_for_selector("#calib-hint:not([hidden])")
            return page.locator("#calib-hint span").inner_text()

        if not _step(nc, "fresh-start", start, retry=False):
            return
        _step(nc, "slide-micrometer", lambda: _slide(nc, "micrometer"))
        _step(nc, "autofocus-micrometer", lambda: _job_button(nc, "job-autofocus", "autofocus", 300))
        _step(nc, "wizard-pixel_scale", lambda: _wizard(nc, "pixel_scale", long))
        _step(nc, "slide-tissue", lambda: _slide(nc, "tissue"))
        _step(nc, "autofocus-tissue", lambda: _job_button(nc, "job-autofocus", "autofocus", 300))
        for wid in ("camera_stage", "stage_scale", "backlash", "offsets"):
            _step(nc, f"wizard-{wid}", lambda wid=wid: _wizard(nc, wid, long))

        def after_calibration() -> str:
            nc.tab("control")
            page.wait_for_timeout(1500)
            hint = page.locator("#calib-hint")
            if hint.is_visible():
                raise StepFailed("the Control tab still says: " + hint.inner_text().strip())
            return "no 'not calibrated' hint"

        _step(nc, "calibrated", after_calibration, retry=False)
        _step(nc, "autofocus", lambda: _job_button(nc, "job-autofocus", "autofocus", 300))
        _step(nc, f"scan-{rows}x{cols}-focus-map", lambda: _scan(nc, rows, cols, 1800))
        opened: dict = {}

        def open_scan() -> str:
            opened["overview"] = _open_scan(nc)
            return f"{opened['overview']['name']}: {opened['overview']['width']}×{opened['overview']['height']} px"

        if _step(nc, "open-scan", open_scan):
            def stitch() -> str:
                opened["mosaic"] = _stitch(nc, opened["overview"], long)
                m = opened["mosaic"]
                return f"{m['name']}: {m['width']}×{m['height']} px"

            if _step(nc, "stitch-and-open-mosaic", stitch):
                _step(nc, "go-to-tile", lambda: _go_to_tile(nc, opened["mosaic"], opened["overview"],
                                                            work / "data"), retry=False)
        if not page.locator("#viewer").is_hidden():
            nc.click("#viewer-close")
        _step(nc, "snapshot", lambda: _job_button(nc, "job-snapshot", "snapshot", 120))
    finally:
        watch.stop()
        if ctx is not None:
            ctx.close()
        stop_server(proc)
        run.loads = watch.loads


def bench_workflow(runs: int = 1, out: Path | None = None, sim_speed: float = 5.0, sim_config: Path | None = None,
                   hogs: int = 4, rows: int = 5, cols: int = 5,
                   progress: Callable[[str], None] = lambda m: None) -> dict:
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        raise WorkflowBenchError(f"Debian's chromium is not at {CHROMIUM} (apt-get install chromium)")
    out = Path(out or tempfile.mkdtemp(prefix="bench-workflow-shots-"))
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    results: list[_Run] = []
    interrupted = False

    def on_term(signum, frame):  # SIGTERM as Ctrl-C: the hog, the server and the browser are stopped all the same
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_term)
    try:
        with CpuHog(hogs), sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, timeout=120_000,
                                        args=CHROMIUM_ARGS)
            try:
                for i in range(runs):
                    progress(f"run {i + 1}/{runs}")
                    _one_run(browser, i, out, sim_speed, sim_config, rows, cols, progress, results)
            except KeyboardInterrupt:
                interrupted = True
            finally:
                browser.close()
    finally:
        signal.signal(signal.SIGTERM, old_term)
    steps = [s for r in results for s in r.steps]
    nccs = [r.ncc for r in results if r.ncc is not None]
    loads = [v for r in results for v in r.loads]
    return {
        "steps": len(steps),
        "failed_steps": sum(not s["ok"] for s in steps),
        "retries": sum(r.retries for r in results),
        "wall_s": round(time.monotonic() - t0, 1),
        "taps_per_run": max((r.taps for r in results), default=0),
        "go_to_tile_ncc_min": round(min(nccs), 4) if nccs else None,
        "false_unverified": sum(len(r.unverified) for r in results),
        "runs": len(results), "interrupted": interrupted, "sim_speed": sim_speed, "hogs": hogs, "scan": f"{rows}x{cols}",
        "live_fps_scan_min": min((r.scan_fps for r in results if r.scan_fps is not None), default=None),
        "load_min": round(min(loads), 2) if loads else None, "load_max": round(max(loads), 2) if loads else None,
        "screenshots": str(out),
        "failures": [{"run": r.index + 1, "step": s["step"], "message": s["message"]}
                     for r in results for s in r.steps if not s["ok"]],
        "unverified_reasons": [e for r in results for e in r.unverified],
        "per_run": [{"taps": r.taps, "retries": r.retries, "go_to": r.goto, "live_fps_scan": r.scan_fps,
                     "steps": [{k: s[k] for k in ("step", "ok", "s", "attempts", "message", "drift_um", "ui_log")}
                               for s in r.steps]}
                    for r in results],
    }
