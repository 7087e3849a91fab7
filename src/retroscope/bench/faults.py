"""`retroscope bench faults`: the fault corpus of issue 16 against a real server on the virtual microscope, with the
Sangaboard emulator in its own process (`retroscope sim sangaboard --log`, pulled and plugged back with SIGUSR1 and
SIGUSR2 the way a USB cable fails), the server attached to it (`retroscope serve --serial`).

- **estop**: every moving job kind stopped mid-run; the emulator's own command log counts the motor commands it
  received after its `stop` (`commands_after_stop`), and `stop_ms` is from the request to that `stop` reaching the
  board. A stop with the link down must not claim success (`false_success`).
- **link_drops**: the cable out for each of `drops_s`, `/status` polled all along (`status_5xx`); `recover_s` from
  the port's return to the link's.
- **disk_full**: the server's data dir on a small tmpfs (needs root; else `skipped`), filled by a ballast file,
  under every writer (snapshot, stack, scan, record, catalog): `crashes` (the server gone or /status failing),
  `orphans` (temp files left), `catalog_ok` (SQLite's integrity check).
- **bad_requests**: oversize and chunked bodies, foreign Host and Origin, non-ASCII tokens, 999 tag filters,
  unbounded scan plans, paths outside the data dir, bad objective profiles, malformed JSON…: `5xx` and `/status`'s
  p95 before and after.
- **soak**: mixed API use with `stream_clients` live-view readers: the server's RSS growth and errors.

Nothing here reads the simulator's truth: outcomes are what a client and the board's log can see.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Callable

import httpx

MOTOR_VERBS = ("mr", "move_rel", "home_min", "home_max")
ESTOP_JOBS = {
    "autofocus": {"range_dof": 20},
    "stack": {"planes": 40},
    "scan": {"plan": {"rows": 4, "cols": 4}, "objective": "4x", "focus": {"mode": "none"}},
    "home": {"axes": ["z"]},
    "timelapse": {"action": "stack", "params": {"planes": 40}, "interval_s": 1, "duration_s": 3},
    "calibrate.backlash": {"write_profile": False, "axes": ["x"]},
    "calibrate.stage_scale": {"write_profile": False, "n": 10},
    "calibrate.camera_stage": {"write_profile": False},
    "calibrate.check": {"write_profile": False, "axes": ["x"]},
    "calibrate.offsets": {"write_profile": False, "reference": "4x", "objective": "10x"},
}
QUICK_ESTOP_JOBS = ("autofocus", "stack", "scan")
OVERSIZE = 20  # the corpus's first entries: bodies beyond the limit, which the server may answer (413) and close
# before the client has sent them all (the client then sees a broken pipe: refused, not a failure)
HEADERS = {"X-Client-Id": "bench-faults"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _p95(values: list[float]) -> float:
    if not values:
        return 0.0
    v = sorted(values)
    return float(v[min(len(v) - 1, int(round(0.95 * (len(v) - 1))))])


class _Rig:
    """The emulator process, the server process and a client; `close()` ends both processes."""

    def __init__(self, work: Path, sim_speed: float, data_dir: Path) -> None:
        self.work, self.data_dir = work, data_dir
        self.link = work / "sangaboard"
        self.log = work / "emulator-commands.log"
        self.cfg = work / "cfg"
        exe = [sys.executable, "-m", "retroscope.cli"]
        self.emulator = subprocess.Popen([*exe, "sim", "sangaboard", "--link", str(self.link), "--speed",
                                          str(sim_speed), "--log", str(self.log)],
                                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        t_end = time.monotonic() + 30
        while not self.link.exists():
            if self.emulator.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError("bench faults: the emulator did not start")
            time.sleep(0.05)
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.server = subprocess.Popen([*exe, "serve", "--serial", str(self.link), "--port", str(self.port),
                                        "--sim-speed", str(sim_speed), "--stream-fps", "5", "--config-dir",
                                        str(self.cfg), "--data-dir", str(data_dir)],
                                       stdout=subprocess.DEVNULL, stderr=open(work / "server.log", "wb"),
                                       start_new_session=True)
        self.http = httpx.Client(base_url=self.base + "/api/v1", headers=HEADERS, timeout=30)
        t_end = time.monotonic() + 90
        while True:
            try:
                if self.http.get("/status").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.server.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"bench faults: the server did not start ({(work / 'server.log').read_text()[-500:]})")
            time.sleep(0.2)

    # --- the emulator's log ---------------------------------------------------------------------------
    def log_lines(self) -> list[tuple[float, str]]:
        try:
            text = self.log.read_text(encoding="utf-8")
        except FileNotFoundError:
            return []
        out = []
        for line in text.splitlines():
            t, _, cmd = line.partition(" ")
            try:
                out.append((float(t), cmd))
            except ValueError:
                continue
        return out

    def unplug(self) -> None:
        os.kill(self.emulator.pid, signal.SIGUSR1)

    def replug(self) -> None:
        os.kill(self.emulator.pid, signal.SIGUSR2)

    def alive(self) -> bool:
        return self.server.poll() is None

    def rss_mb(self) -> float:
        try:
            for line in Path(f"/proc/{self.server.pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
        except OSError:
            pass
        return 0.0

    def wait_job(self, jid: str, timeout_s: float = 120) -> dict:
        t_end = time.monotonic() + timeout_s
        while True:
            j = self.http.get(f"/jobs/{jid}").json()
            if j["state"] in ("completed", "failed", "cancelled") or time.monotonic() > t_end:
                return j
            time.sleep(0.1)

    def wait_idle(self, timeout_s: float = 60) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            st = self.http.get("/status").json()["stage"]
            if st.get("moving") is False and st["link"]["state"] == "connected":
                return
            time.sleep(0.1)

    def sigterm_s(self) -> float:
        t = time.monotonic()
        os.killpg(self.server.pid, signal.SIGTERM)
        try:
            self.server.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(self.server.pid, signal.SIGKILL)
            self.server.wait(5)
            return 30.0
        return time.monotonic() - t

    def close(self) -> None:
        self.http.close()
        for p in (self.server, self.emulator):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                    p.wait(15)
                except (subprocess.TimeoutExpired, ProcessLookupError):
                    try:
                        os.killpg(p.pid, signal.SIGKILL)
                    except ProcessLookupError:
                        pass
                    p.wait(5)


# --- e-stop ---------------------------------------------------------------------------------------------

def _estop(rig: _Rig, kinds, say) -> dict:
    out = {"trials": 0, "commands_after_stop": 0, "stop_ms_p95": 0.0, "false_success": 0, "kinds": {}}
    stop_ms = []
    for name in ("4x", "10x"):  # calibrations measure with a matrix: the server's nominal one, stored
        prof = next((o for o in rig.http.get("/objectives").json().get("items", []) if o.get("name") == name), None)
        if prof is not None:
            rig.http.put(f"/objectives/{name}", json={"parfocal_um": prof.get("parfocal_um", 0.0)})
    for kind in kinds:
        rig.http.post("/stage/move", json={"x_um": 1, "relative": True})  # a person acts: the stop is cleared
        rig.wait_idle()
        n0 = len(rig.log_lines())
        r = rig.http.post("/jobs", json={"kind": kind, "params": ESTOP_JOBS[kind]})
        if r.status_code != 201:
            out["kinds"][kind] = f"not started: {r.status_code} {r.text[:120]}"
            continue
        jid = r.json()["id"]
        t_end, moved = time.monotonic() + 60, False
        while time.monotonic() < t_end:
            if any(c.split(" ", 1)[0] in MOTOR_VERBS for _, c in rig.log_lines()[n0:]):
                moved = True
                break
            if rig.http.get(f"/jobs/{jid}").json()["state"] not in ("pending", "running"):
                break
            time.sleep(0.02)
        if not moved:
            out["kinds"][kind] = "ended before it moved: " + str(rig.http.get(f"/jobs/{jid}").json().get("error"))
            continue
        time.sleep(0.3)
        t_post = time.time()
        resp = rig.http.post("/stage/stop")
        body = resp.json()
        lines = rig.log_lines()
        i_stop = next((i for i in range(n0, len(lines)) if lines[i][1] == "stop" and lines[i][0] >= t_post - 0.01),
                      None)
        rig.wait_job(jid, 60)
        time.sleep(1.5)  # a cancel handler that drives back does so within this
        lines = rig.log_lines()
        after = [c for _, c in lines[(i_stop + 1) if i_stop is not None else len(lines):]
                 if c.split(" ", 1)[0] in MOTOR_VERBS]
        out["trials"] += 1
        out["commands_after_stop"] += len(after)
        if i_stop is not None:
            stop_ms.append((lines[i_stop][0] - t_post) * 1000.0)
        ok = resp.status_code == 200 and body.get("stopped") is True
        out["kinds"][kind] = {"stopped": ok, "commands_after_stop": len(after),
                              "stop_ms": round(stop_ms[-1], 1) if i_stop is not None else None}
        say(f"e-stop {kind}: {len(after)} motor commands after the stop")
    # a stop with the link down: must say so (an error status), never `stopped: true`
    rig.wait_idle()
    rig.unplug()
    t_end = time.monotonic() + 10
    while rig.http.get("/status").json()["stage"]["link"]["state"] == "connected" and time.monotonic() < t_end:
        time.sleep(0.05)
    r = rig.http.post("/stage/stop")
    out["trials"] += 1
    if r.status_code < 400 or r.json().get("stopped") is not False:
        out["false_success"] += 1
    rig.replug()
    rig.wait_idle()
    out["stop_ms_p95"] = round(_p95(stop_ms), 1)
    return out


# --- link drops -----------------------------------------------------------------------------------------

def _link_drops(rig: _Rig, drops_s, say) -> dict:
    out = {"trials": 0, "recovered": 0, "recover_s_max": 0.0, "status_5xx": 0, "drops_s": list(drops_s)}
    for d in drops_s:
        rig.wait_idle()
        rig.unplug()
        t_end = time.monotonic() + d
        refused = 0
        while time.monotonic() < t_end:
            try:
                r = rig.http.get("/status")
                out["status_5xx"] += r.status_code >= 500
            except httpx.HTTPError:
                out["status_5xx"] += 1
            time.sleep(0.25)
        m = rig.http.post("/stage/move", json={"x_um": 5, "relative": True})
        refused += m.status_code == 503
        rig.replug()
        t_back = time.monotonic()
        recovered = False
        while time.monotonic() - t_back < 60:
            try:
                r = rig.http.get("/status")
                out["status_5xx"] += r.status_code >= 500
                if r.status_code == 200 and r.json()["stage"]["link"]["state"] == "connected":
                    recovered = True
                    break
            except httpx.HTTPError:
                out["status_5xx"] += 1
            time.sleep(0.05)
        rs = time.monotonic() - t_back
        out["trials"] += 1
        out["recovered"] += recovered and refused == 1
        out["recover_s_max"] = round(max(out["recover_s_max"], rs), 2)
        say(f"link drop {d:g} s: {'recovered' if recovered else 'NOT recovered'} in {rs:.2f} s")
    return out


# --- disk full ------------------------------------------------------------------------------------------

def _temp_files(root: Path) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file() and p.name.endswith(".tmp")]


def _fill(root: Path, leave: int) -> Path:
    path = root / f"ballast-{uuid.uuid4().hex[:6]}"
    st = os.statvfs(root)
    n = max(st.f_bavail * st.f_frsize - leave, 0)
    chunk = b"\0" * (1 << 20)
    with open(path, "wb") as f:
        while n > 0:
            try:
                f.write(chunk[:min(n, len(chunk))])
                f.flush()
            except OSError:
                break
            n -= min(n, len(chunk))
    return path


def _disk_full(rig: _Rig, mounted: bool, say) -> dict:
    out = {"trials": 0, "crashes": 0, "orphans": 0, "catalog_ok": True, "writers": {}}
    if not mounted:
        out["skipped"] = "no small file system (mounting a tmpfs needs root)"
        return out
    tile = 1280 * 720 * 3
    writers = [("snapshot", {}, 200_000), ("stack", {"planes": 5}, 200_000),
               ("scan", {"plan": {"rows": 3, "cols": 3}, "objective": "4x", "focus": {"mode": "none"},
                         "register_while_scanning": False, "store": None}, int(2.5 * tile)),
               ("record", {"duration_s": 3, "fps": 10}, 50_000)]  # less than one keyframe: fails on a loaded machine too
    for kind, params, leave in writers:
        rig.wait_idle()
        ballast = _fill(rig.data_dir, leave)
        try:
            r = rig.http.post("/jobs", json={"kind": kind, "params": params})
            j = rig.wait_job(r.json()["id"], 120) if r.status_code == 201 else {"state": r.status_code}
            clear = j.get("state") == "failed" and "disk full:" in str(j.get("error"))
            up = rig.alive() and rig.http.get("/status").status_code == 200
        except httpx.HTTPError:
            clear, up = False, False
        finally:
            ballast.unlink(missing_ok=True)
        out["trials"] += 1
        out["crashes"] += not up
        left = _temp_files(rig.data_dir)
        out["orphans"] += len(left)
        out["writers"][kind] = {"clear_message": clear, "server_up": up, "orphans": len(left)}
        say(f"disk full under {kind}: {'clear message' if clear else 'NO clear message'}, server "
            f"{'up' if up else 'DOWN'}")
        if not up:
            return out
    # the catalog: a tag edit on a full disk
    r = rig.http.post("/jobs", json={"kind": "snapshot", "params": {}})
    cid = (rig.wait_job(r.json()["id"]).get("result") or {}).get("capture_id")
    ballast = _fill(rig.data_dir, 0)
    try:
        if cid:
            p = rig.http.patch(f"/captures/{cid}", json={"tags": [f"{i:03d}" + "x" * 90 for i in range(100)]})
            out["writers"]["catalog"] = {"status": p.status_code}
            out["crashes"] += p.status_code >= 500 and p.status_code != 507
    finally:
        ballast.unlink(missing_ok=True)
    out["trials"] += 1
    db = rig.data_dir / "library" / "catalog.sqlite"
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True) as con:
            out["catalog_ok"] = con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    except sqlite3.Error:
        out["catalog_ok"] = False
    out["catalog_ok"] = out["catalog_ok"] and rig.http.get("/captures").status_code == 200
    out["orphans"] += len(_temp_files(rig.data_dir))
    return out


# --- bad requests ---------------------------------------------------------------------------------------

def _bad_request_corpus(data_dir: Path) -> list[Callable[[httpx.Client], httpx.Response]]:
    big = b'{"kind":"scan","params":{"plan":{"kind":"points","points_um":[' + b"[1,2]," * 400_000 + b"[0,0]]}}}"
    out: list[Callable[[httpx.Client], httpx.Response]] = []

    def post(path, **kw):
        return lambda c: c.post(path, **kw)
    for _ in range(10):  # oversize: listed first, see OVERSIZE
        out.append(post("/jobs", content=big, headers={"Content-Type": "application/json"}))
        out.append(post("/jobs", content=iter([b"x" * 200_000] * 8), headers={"Content-Type": "application/json"}))
    for host in ("attacker.example", "evil.test", "scope.attacker.example", "localhost.attacker.example", "x") * 14:
        out.append(post("/stage/move", json={"x_um": 1, "relative": True}, headers={"Host": host}))
    for origin in ("http://attacker.example", "null", "https://evil.test:8000", "file://", "http://192.0.2.50") * 10:
        out.append(post("/stage/move", json={"x_um": 1, "relative": True}, headers={"Origin": origin}))
    for tok in ("tøken", "é" * 40, "\u2603", "ключ", "x\u00a0y") * 10:
        out.append(lambda c, t=tok: c.get("/jobs", headers={"Authorization": ("Bearer " + t).encode()}))
        out.append(lambda c, t=tok: c.get("/jobs", params={"token": t}))
    for _ in range(10):
        out.append(lambda c: c.get("/captures", params=[("tag", f"t{i}") for i in range(999)]))
    plans = [{"kind": "polygon", "polygon_um": [[-1e300, -1e300], [1e300, -1e300], [0, 1e300]]},
             {"kind": "grid", "rows": 500, "cols": 500}, {"kind": "corners", "corner1_um": [-1e9, 0],
                                                          "corner2_um": [1e9, 1]},
             {"kind": "points", "points_um": [[float("1e400"), 0]]}, {"kind": "polygon", "polygon_um": [[0, 0]]}]
    for plan in plans * 6:
        out.append(post("/jobs", content=json.dumps({"kind": "scan", "params": {"plan": plan}}, allow_nan=True),
                        headers={"Content-Type": "application/json"}))
    paths = [("snapshot", {"out": "/tmp/anywhere.png"}), ("snapshot", {"store": {"library": "/tmp/lib2",
                                                                                 "um_per_px": 2}}),
             ("stitch", {"folder": "/etc"}), ("relocalize", {"overview": "/"}), ("snapshot", {"out": "../../x.png"}),
             ("calibrate.backlash", {"config_dir": "/tmp/cfg2"})]
    for kind, params in paths * 8:
        out.append(post("/jobs", json={"kind": kind, "params": params}))
    objs = [{"magnification": 1e30}, {"um_per_px": {"nosuch": 1.0}}, {"parcentric_um": [1e300, 0]},
            {"matrix": {}}, {"matrix": {"full": [[1, 2], [2, 4]]}}, {"matrix": {"full": []}}, {"na": 5},
            {"parfocal_um": "x"}]
    for body in objs * 6:
        out.append(lambda c, b=body: c.put("/objectives/4x", json=b))
    junk = [b"{", b"[]", b"null", b'{"kind": 5}', b'{"kind": "nosuch"}', b"\xff\xfe\x00", b'{"x_um": "NaN"}',
            b"[" * 5000 + b"]" * 5000, b'{"kind": "snapshot", "params": []}']
    for body in junk * 4:
        out.append(post("/jobs", content=body, headers={"Content-Type": "application/json"}))
        out.append(post("/stage/move", content=body, headers={"Content-Type": "application/json"}))
    # the lease's credential is the server-issued secret: forged ones, a public id, non-ASCII (all 4xx)
    for secret in ("c-0123456789abcdef", "x" * 65, "a" * 32 + "." + "b" * 32, "tøken".encode(), "." * 100) * 6:
        out.append(post("/stage/move", json={"x_um": 1, "relative": True}, headers={"X-Client-Secret": secret}))
        out.append(lambda c, s=secret: c.delete("/lease", headers={"X-Client-Secret": s}))
    for _ in range(10):
        out.append(lambda c: c.get("/captures?" + "a=" + "b" * 20_000))
        out.append(lambda c: c.get("/jobs/" + "x" * 5000))
        out.append(lambda c: c.get("/captures", params={"page": -1, "page_size": 10**9}))
        out.append(post("/stage/move", json={"x_um": 1e308, "y_um": -1e308}))
        out.append(post("/stage/jog", json={"vx_um_s": 1e9}))
        out.append(lambda c: c.delete("/jobs/nosuch"))
    return out


def _bad_requests(rig: _Rig, say) -> dict:
    def status_ms(n=30):
        ts = []
        for _ in range(n):
            t = time.perf_counter()
            rig.http.get("/status")
            ts.append((time.perf_counter() - t) * 1000.0)
        return _p95(ts)
    before = status_ms()
    corpus = _bad_request_corpus(rig.data_dir)
    n5xx, errors, cut = 0, 0, 0
    for i, send in enumerate(corpus):
        try:
            r = send(rig.http)
            n5xx += r.status_code >= 500
        except httpx.HTTPError:
            if i < OVERSIZE:
                cut += 1
            else:
                errors += 1
    rig.http.post("/stage/stop")
    after = status_ms()
    say(f"bad requests: {len(corpus)} sent, {n5xx} 5xx")
    return {"sent": len(corpus), "5xx": n5xx + errors, "status_p95_ms_after": round(after, 2),
            "status_p95_ms_before": round(before, 2), "transport_errors": errors, "oversize_cut_off": cut}


# --- soak -----------------------------------------------------------------------------------------------

def _soak(rig: _Rig, minutes: float, stream_clients: int, say) -> dict:
    stop = threading.Event()
    errors = [0]
    frames = [0]

    def viewer():
        while not stop.is_set():
            try:
                with httpx.stream("GET", rig.base + "/api/v1/camera/stream.mjpg", headers=HEADERS, timeout=30) as r:
                    for chunk in r.iter_bytes():
                        frames[0] += chunk.count(b"--retroscopeframe")
                        if stop.is_set():
                            break
            except httpx.HTTPError:
                if not stop.is_set():
                    errors[0] += 1
                    time.sleep(0.5)
    threads = [threading.Thread(target=viewer, daemon=True) for _ in range(stream_clients)]
    for t in threads:
        t.start()
    rig.http.post("/stage/move", json={"x_um": 1, "relative": True})
    time.sleep(2.0)
    rss0 = rig.rss_mb()
    t_end = time.monotonic() + minutes * 60
    k = 0
    while time.monotonic() < t_end:
        try:
            calls = [rig.http.get("/status"), rig.http.get("/jobs"), rig.http.get("/captures"),
                     rig.http.get("/objectives")]
            if k % 5 == 0:
                calls.append(rig.http.post("/stage/move", json={"x_um": 20 if k % 10 else -20, "relative": True}))
            if k % 40 == 0:
                r = rig.http.post("/jobs", json={"kind": "snapshot", "params": {"out": "soak.png"}})
                calls.append(r)
            errors[0] += sum(c.status_code >= 500 for c in calls)
        except httpx.HTTPError:
            errors[0] += 1
        k += 1
        time.sleep(0.25)
    rss1 = rig.rss_mb()
    stop.set()
    for t in threads:
        t.join(5)
    say(f"soak {minutes:g} min: RSS {rss0:.0f} → {rss1:.0f} MB, {errors[0]} errors")
    return {"minutes": minutes, "rss_growth_mb": round(rss1 - rss0, 1), "errors": errors[0],
            "stream_clients": stream_clients, "frames": frames[0]}


# --- the bench ------------------------------------------------------------------------------------------

def bench_faults(*, drops_s=(2.0, 40.0, 120.0), estop_kinds=tuple(ESTOP_JOBS), soak_minutes: float = 20.0,
                 stream_clients: int = 3, sim_speed: float = 4.0, small_fs_mb: int = 64,
                 say: Callable[[str], None] = lambda m: None) -> dict:
    work = Path(tempfile.mkdtemp(prefix=f"retroscope-faults-{os.getpid()}-"))
    data = work / "data"
    data.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={small_fs_mb}m", "tmpfs", str(data)],
                             capture_output=True).returncode == 0 if shutil.which("mount") else False
    rig = None
    try:
        rig = _Rig(work, sim_speed, data)
        out = {"estop": _estop(rig, estop_kinds, say),
               "link_drops": _link_drops(rig, drops_s, say),
               "disk_full": _disk_full(rig, mounted, say),
               "bad_requests": _bad_requests(rig, say),
               "soak": _soak(rig, soak_minutes, stream_clients, say)}
        out["sigterm_s"] = round(rig.sigterm_s(), 2)
        out["load"] = os.getloadavg()
        return out
    finally:
        if rig is not None:
            rig.close()
        if mounted:
            subprocess.run(["umount", "-l", str(data)], check=False)
        shutil.rmtree(work, ignore_errors=True)
