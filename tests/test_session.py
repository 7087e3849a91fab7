"""One instrument session: the jobs move the server's own Motion, so what they leave (position, slack) is the
server's, and what a scan stores is where its tiles were taken.

Through the API on a stand other than the reference (µm/step, backlash and camera rotation overridden), scored
with the simulator's truth. Before the session existed, the first absolute move after a calibration job missed
by 16–421 µm and after a re-localization by 82–154 µm, while moves between them were within a few µm.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from retroscope.acquisition.scan import load_scan, read_tile
from retroscope.server import build_runtime, create_app

STAND = """
[stage.x]
um_per_step = 1.9
backlash_steps = 120
[stage.y]
um_per_step = 3.4
backlash_steps = 60
[optics]
camera_rotation_deg = 3.0
"""
MOVE_UM = 100.0  # per axis; short, so the stage's 2 % scale noise stays ~2 µm
MISS_UM = 10.0  # a move that meets the slack the server believes in; the fault missed by ≥ 16 µm


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    d = tmp_path_factory.mktemp("session")
    (d / "stand.toml").write_text(STAND, encoding="utf-8")
    rt = build_runtime(sim=True, sim_speed=50, sim_config=d / "stand.toml", config_dir=d / "cfg",
                       data_dir=d / "data", stream_fps=5)
    try:
        with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as c:
            yield c
    finally:
        rt.close()


def run_job(client, kind: str, params: dict, timeout_s: float = 900.0) -> dict:
    r = client.post("/api/v1/jobs", json={"kind": kind, "params": params})
    assert r.status_code in (200, 201, 202), r.text
    job_id = r.json()["id"]
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        j = client.get(f"/api/v1/jobs/{job_id}").json()
        if j["state"] in ("completed", "failed", "cancelled"):
            assert j["state"] == "completed", (j.get("error"), j.get("message"))
            return j
        time.sleep(0.2)
    raise AssertionError(f"{kind} still running after {timeout_s} s")


def wait_idle(client, timeout_s: float = 120.0) -> dict:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        st = client.get("/api/v1/status").json()["stage"]
        if not st["moving"]:
            return st
        time.sleep(0.05)
    raise AssertionError("stage still moving")


def truth_xy(client) -> np.ndarray:
    t = client.get("/api/v1/sim/truth").json()
    return np.array([t["stage_um"]["x"], t["stage_um"]["y"]])


def absolute_move(client, d: np.ndarray) -> np.ndarray:
    """An absolute move by `d` (µm per axis) from where the server believes the stage is; its true displacement."""
    st = wait_idle(client)
    t0 = truth_xy(client)
    r = client.post("/api/v1/stage/move", json={"x_um": st["x_um"] + d[0], "y_um": st["y_um"] + d[1],
                                                "relative": False, "closed_loop": False})
    assert r.status_code == 200, r.text
    wait_idle(client)
    return truth_xy(client) - t0


def first_absolute_move_miss(client) -> float:
    """The first absolute move after a job against the move right after it, both of MOVE_UM per axis in the
    direction each axis's slack is truly taken up (truth, for scoring): a right slack estimate adds no take-up
    to the first, a wrong one up to the whole backlash. The second move carries the same scale error (the
    instrument starts from nominal µm/step, a few % off until the stage scale is calibrated), so the difference
    is what the job left wrong. Returns |first − second| true displacement (µm)."""
    wait_idle(client)
    truth = client.get("/api/v1/sim/truth").json()
    d = np.array([MOVE_UM if truth["slack_steps"][a] >= 0 else -MOVE_UM for a in "xy"])
    first = absolute_move(client, d)
    second = absolute_move(client, d)
    return float(np.hypot(*(first - second)))


@pytest.fixture(scope="module")
def misses(client) -> dict:
    """The calibrations a stand gets first, each followed by two absolute moves: how far the first missed."""
    base = {"objective": "4x"}
    nominal_upp = client.get("/api/v1/camera/settings").json()["um_per_px"]  # the stand description's, uncalibrated
    jobs = [("calibrate.camera_stage", {**base, "moves": 3, "um_per_px": nominal_upp}),
            ("calibrate.stage_scale", {**base, "n": 4, "steps": 120}),
            ("calibrate.backlash", {**base, "axes": ["x", "y"], "reversals": 1})]
    # the slack starts mid-band (a fresh slide): a move first takes it up at one end, as any use of the stage does
    assert client.post("/api/v1/stage/move", json={"x_um": 300, "y_um": 300, "relative": True}).status_code == 200
    out = {"before": round(first_absolute_move_miss(client), 1)}  # the fixture: moves between jobs land
    for kind, params in jobs:
        run_job(client, kind, params)
        out[kind] = round(first_absolute_move_miss(client), 1)
    return out


def test_the_first_absolute_move_after_each_calibration_lands_where_asked(misses):
    assert all(m < MISS_UM for m in misses.values()), misses


def ncc_peak(a: np.ndarray, b: np.ndarray, search_px: int = 25) -> float:
    """Best normalized cross-correlation of `a`'s centre within ±search_px of the same place in `b`."""
    ga = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float32)
    gb = cv2.cvtColor(b, cv2.COLOR_RGB2GRAY).astype(np.float32)
    h, w = ga.shape
    m = search_px
    tpl = ga[h // 4:3 * h // 4, w // 4:3 * w // 4]
    win = gb[h // 4 - m:3 * h // 4 + m, w // 4 - m:3 * w // 4 + m]
    return float(cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED).max())


@pytest.fixture(scope="module")
def scan_folder(client, misses) -> str:
    """A 2×2 scan on the calibrated stand (`misses`): an uncalibrated backlash puts the same estimate at places
    that differ with the direction of approach, whoever stores the tiles."""
    st = wait_idle(client)
    job = run_job(client, "scan", {"objective": "4x", "plan": {"kind": "grid", "rows": 2, "cols": 2,
                                                                "center_um": [st["x_um"], st["y_um"]],
                                                                "overlap_pct": 85},
                                   "focus": {"mode": "none"}, "store": None})  # no gallery overview: not asked
    return job["result"]["out"]


def test_scan_tiles_are_stored_where_they_were_taken(client, scan_folder):
    # 85 % overlap: short moves between tiles. The stage's own open-loop noise still puts a tile 10–35 µm from
    # its stored estimate (2 % of a move, a reversal's jitter, this quick calibration's errors), hence the
    # ±25 px (±50 µm at 4x) search; a scan stored in another frame than the instrument's was off by 100–480 µm.
    # The revisits are closed-loop: open-loop they add the same noise again per reversal (y backlash 204 µm
    # here, calibrated +9.5 % from one reversal, µm/step +4.3 % from n = 4: the last tile was 68 µm off in y
    # after two reversals, the xfail this test carried), which is the stage's, not where the tiles were stored
    _, recs = load_scan(scan_folder)
    for rec in (recs[0], recs[-1]):  # the first and the last tile (a reversal between them)
        r = client.post("/api/v1/stage/move", json={"x_um": rec.measured_um[0], "y_um": rec.measured_um[1],
                                                    "relative": False, "closed_loop": True})
        assert r.status_code == 200, r.text
        wait_idle(client)
        # a snapshot job's frame is exposed after it starts; the live view's newest may be older on a busy machine
        # (a 1 s wait for it read NCC 0.12 once at load ~25, while a debug run of the same sequence found the
        # stage within 1 µm of that tile)
        snap = run_job(client, "snapshot", {"out": f"revisit-{rec.index}.png"})
        live = cv2.cvtColor(cv2.imread(snap["result"]["path"], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        tile = read_tile(Path(scan_folder) / "tiles" / rec.file)
        ncc = ncc_peak(tile, live)
        assert ncc >= 0.8, (rec.index, ncc)


def test_relocalize_on_the_scan_keeps_the_frame(client, scan_folder):
    # The view is the scan's last tile, at the edge of this small overview. Relocalize takes the slack up (a raw
    # move: it lands short of its steps by what the unknown slack swallowed, up to one backlash) and comes back
    # compensated on the slack it then knows: the view stays where it was within a reversal's jitter and the
    # scale error over the way back (SD ~10 µm in x, ~20 µm in y here; 100 µm is over 3 SD of both). Before,
    # the return left it up to one backlash away (−273 µm in x measured), partly off the overview, not found.
    t0 = truth_xy(client)
    job = run_job(client, "relocalize", {"overview": scan_folder})
    moved = truth_xy(client) - t0
    print(f"relocalize moved the view by {moved.round(1)} µm")
    assert float(np.hypot(*moved)) < 100.0, moved
    st = wait_idle(client)
    assert st["position_verified"] and (st["x_um"], st["y_um"]) == pytest.approx(
        (job["result"]["x_um"], job["result"]["y_um"]), abs=0.01)
    assert first_absolute_move_miss(client) < MISS_UM
