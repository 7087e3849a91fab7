"""`retroscope bench stream`: three clients on the MJPEG live view while a 3×3 scan job runs.

`retroscope serve` runs as a subprocess on the reference virtual microscope (`--sim-speed 1` by default: real
mechanics timing, the 1280×720 30 fps camera mode). The clients are threads here, each on its own socket,
reading `GET /api/v1/camera/stream.mjpg` as bytes and part headers only (no JPEG is decoded).

- `latency` of a part = its receipt time (`time.time()` when its last byte arrived) − its `X-Timestamp` header
  (the frame's capture time on the wall clock). Server and clients share this machine's clock.
- `fps` of a client = parts it received during the loaded scan ÷ that scan's wall time; `fps_min` = the worst client.
- `scan_slowdown` = wall time of the 3×3 scan job with the clients ÷ without them, measured side by side in
  one run on one server: after one warm-up scan with the clients (it fills the simulator's specimen caches, the
  live view's coarser level too), scans without and with clients alternate (`pairs` times each); the ratio of
  the medians. Each scan covers the same grid
  (centred at the origin), so each starts with the same move. The wall time is the job's own
  `finished_s − started_s` (the runner's wall clock), free of any polling delay.
- `fps_median` = the median over the loaded scans of each scan's worst client (`fps_min` is the worst of all).
- `hogs` CPU hogs (`harness.CpuHog`, busy loops) run from before the server starts to the end, so every scan
  (with and without clients) sees the same load; `load_1min` = the median of the 1-minute load average
  (`os.getloadavg()`) sampled each second during the loaded scans: the load the figures were taken at.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import statistics
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from retroscope.bench.harness import CpuHog, start_sim_server, stop_server

STREAM_PATH = "/api/v1/camera/stream.mjpg"
TARGETS = {"fps_min": 25.0, "latency_ms_p95": 150.0, "scan_slowdown": 1.05}
# issue 17: the live view during a scan with one client on a loaded machine
LOADED_TARGET = {"clients": 1, "load_1min": 4.0, "fps_median": 15.0}


class StreamBenchError(RuntimeError):
    pass


@dataclass
class _Client:
    host: str
    port: int
    parts: list[tuple[float, float, int]] = field(default_factory=list)  # (receipt_s, capture_s, bytes)
    error: str | None = None
    connected: threading.Event = field(default_factory=threading.Event)
    stop: threading.Event = field(default_factory=threading.Event)
    thread: threading.Thread | None = None
    sock: socket.socket | None = None

    def start(self) -> None:
        self.thread = threading.Thread(target=self._run, name="bench-stream-client", daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        if self.sock is not None:
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self.thread is not None:
            self.thread.join(10)

    def _run(self) -> None:
        try:
            self.sock = socket.create_connection((self.host, self.port), timeout=30)
            # HTTP/1.0: the server sends the body as is until it closes (no chunked framing to undo)
            self.sock.sendall(f"GET {STREAM_PATH} HTTP/1.0\r\nHost: {self.host}:{self.port}\r\n"
                              "Accept: multipart/x-mixed-replace\r\n\r\n".encode())
            f = self.sock.makefile("rb", buffering=1 << 16)
            status = f.readline()
            if b" 200 " not in status:
                raise StreamBenchError(f"stream: HTTP status {status.decode(errors='replace').strip()!r}")
            while f.readline() not in (b"\r\n", b"\n", b""):
                pass  # response headers
            self.connected.set()
            while not self.stop.is_set():
                line = f.readline()
                if not line:
                    break
                if not line.startswith(b"--"):
                    continue  # the CRLF after a part, or noise before the first boundary
                length, stamp = None, None
                while True:
                    h = f.readline()
                    if h in (b"\r\n", b"\n", b""):
                        break
                    k, _, v = h.partition(b":")
                    k = k.strip().lower()
                    if k == b"content-length":
                        length = int(v)
                    elif k == b"x-timestamp":
                        stamp = float(v)
                if length is None or stamp is None:
                    raise StreamBenchError("stream: a part without Content-Length or X-Timestamp header")
                n = len(f.read(length))
                if n < length:
                    break
                self.parts.append((time.time(), stamp, n))
        except Exception as exc:  # noqa: BLE001  (reported by the benchmark, never swallowed)
            if not self.stop.is_set():
                self.error = f"{type(exc).__name__}: {exc}"
        finally:
            self.connected.set()


def _http(base: str, method: str, path: str, body: dict | None = None, timeout: float = 30.0) -> dict:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, data=data, method=method,
                                 headers={"Content-Type": "application/json", "X-Client-Id": "bench-stream"})
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return json.loads(r.read() or b"null")
    except urllib.error.HTTPError as exc:
        raise StreamBenchError(f"{method} {path}: HTTP {exc.code}: {exc.read().decode(errors='replace')[:300]}") \
            from None


def _scan(base: str, rows: int, cols: int, timeout_s: float) -> tuple[float, float, float]:
    """Run one scan job to completion; (wall time of the job, its start, its end) on the wall clock."""
    params = {"plan": {"kind": "grid", "rows": rows, "cols": cols, "overlap_pct": 15, "center_um": [0.0, 0.0]},
              "focus": {"mode": "none"}}
    job = _http(base, "POST", "/api/v1/jobs", {"kind": "scan", "params": params})
    t_end = time.monotonic() + timeout_s
    while True:
        info = _http(base, "GET", f"/api/v1/jobs/{job['id']}")
        if info["state"] in ("completed", "failed", "cancelled"):
            break
        if time.monotonic() > t_end:
            _http(base, "POST", "/api/v1/stage/stop", {})
            raise StreamBenchError(f"scan job {job['id']} still {info['state']} after {timeout_s:.0f} s")
        time.sleep(0.1)
    if info["state"] != "completed":
        raise StreamBenchError(f"scan job {job['id']} {info['state']}: {info.get('error') or info.get('message')}")
    return info["finished_s"] - info["started_s"], info["started_s"], info["finished_s"]


def _scan_with_clients(base: str, rows: int, cols: int, timeout_s: float, clients: int) \
        -> tuple[tuple[float, float, float], list[_Client]]:
    """One scan (`_scan`) while `clients` stream clients read the live view, each with its first frame before the
    scan starts; the scan's figures and the clients (closed)."""
    host, port = base.removeprefix("http://").rsplit(":", 1)
    cs = [_Client(host, int(port)) for _ in range(clients)]
    for c in cs:
        c.start()
    try:
        for c in cs:
            c.connected.wait(30)
        t_first = time.monotonic() + 30
        while any(not c.parts and c.error is None for c in cs) and time.monotonic() < t_first:
            time.sleep(0.05)
        errs = [c.error for c in cs if c.error] + [f"client {i}: no frame within 30 s"
                                                   for i, c in enumerate(cs) if not c.parts]
        if errs:
            raise StreamBenchError("stream: " + "; ".join(errs))
        scan = _scan(base, rows, cols, timeout_s)
    finally:
        for c in cs:
            c.close()
    for c in cs:
        if c.error:
            raise StreamBenchError(f"stream: {c.error}")
    return scan, cs


def _p95(values: list[float]) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(round(0.95 * (len(s) - 1))))]


class _LoadSampler:
    """The 1-minute load average, sampled each `period_s` while sampling is on."""

    def __init__(self, period_s: float = 1.0) -> None:
        self.period_s = period_s
        self.samples: list[float] = []
        self._on = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-stream-load", daemon=True)

    def __enter__(self) -> "_LoadSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)

    @contextlib.contextmanager
    def sampling(self):
        self.samples.append(os.getloadavg()[0])
        self._on.set()
        try:
            yield
        finally:
            self._on.clear()
            self.samples.append(os.getloadavg()[0])

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            if self._on.is_set():
                self.samples.append(os.getloadavg()[0])


def bench_stream(clients: int = 3, rows: int = 3, cols: int = 3, *, pairs: int = 2, sim_config: Path | None = None,
                 sim_speed: float = 1.0, scan_timeout_s: float = 600.0, hogs: int = 0,
                 progress: Callable[[str], None] = lambda msg: None, details: dict | None = None) -> dict:
    """The figures `{"clients", "fps_min", "latency_ms_p95", "scan_slowdown", "fps_median", "hogs", "load_1min"}`;
    `details` (if given) gets the rest."""
    if clients < 1:
        raise ValueError(f"clients: must be ≥ 1 (got {clients})")
    if pairs < 1:
        raise ValueError(f"pairs: must be ≥ 1 (got {pairs})")
    if hogs < 0:
        raise ValueError(f"hogs: must be ≥ 0 (got {hogs})")
    with tempfile.TemporaryDirectory(prefix="retroscope-bench-stream-") as tmp, CpuHog(hogs), \
            _LoadSampler() as load:
        work = Path(tmp)
        progress("starting retroscope serve")
        proc, base = start_sim_server(work, sim_speed=sim_speed, sim_config=sim_config, timeout_s=120,
                                      error=StreamBenchError)
        try:
            cam = _http(base, "GET", "/api/v1/camera/settings")
            progress("warm-up scan (with the stream clients)")
            _scan_with_clients(base, rows, cols, scan_timeout_s, clients)
            bare, loaded, fps, lat, scan_fps = [], [], [], [], []
            for k in range(pairs):
                progress(f"scan {2 * k + 1}/{2 * pairs}: no stream clients")
                bare.append(_scan(base, rows, cols, scan_timeout_s)[0])
                progress(f"scan {2 * k + 2}/{2 * pairs}: {clients} stream clients")
                with load.sampling():
                    (wall, t0, t1), cs = _scan_with_clients(base, rows, cols, scan_timeout_s, clients)
                loaded.append(wall)
                this_scan = []
                for c in cs:
                    inside = [p for p in c.parts if t0 <= p[0] <= t1]
                    this_scan.append(len(inside) / wall)
                    lat.extend((p[0] - p[1]) * 1000.0 for p in inside)
                fps.extend(this_scan)
                scan_fps.append(min(this_scan))
        finally:
            progress("stopping the server")
            stop_server(proc)
    slowdown = statistics.median(loaded) / statistics.median(bare)
    result = {"clients": clients, "fps_min": round(min(fps), 1), "latency_ms_p95": round(_p95(lat), 1),
              "scan_slowdown": round(slowdown, 3), "fps_median": round(statistics.median(scan_fps), 1),
              "hogs": hogs, "load_1min": round(statistics.median(load.samples), 2)}
    if details is not None:
        details.update({"width": cam["width"], "height": cam["height"], "camera_fps": cam["stream_fps"],
                        "sim_speed": sim_speed, "scan_s_without": bare, "scan_s_with": loaded,
                        "fps_per_scan": [round(f, 1) for f in scan_fps],
                        "load_1min_range": [round(min(load.samples), 2), round(max(load.samples), 2)],
                        "fps_per_client": [round(f, 1) for f in fps], "parts": len(lat),
                        "latency_ms_median": round(statistics.median(lat), 1) if lat else None})
    return result


def loaded_target_met(result: dict) -> bool:
    """Issue 17's live view: with one client at load ≥ 4, a median of ≥ 15 fps over the loaded scans."""
    return (result["clients"] == LOADED_TARGET["clients"] and result["load_1min"] >= LOADED_TARGET["load_1min"]
            and result["fps_median"] >= LOADED_TARGET["fps_median"])


def targets_met(result: dict, width: int | None = None, height: int | None = None) -> dict[str, bool]:
    met = {"fps_min": result["fps_min"] >= TARGETS["fps_min"],
           "latency_ms_p95": result["latency_ms_p95"] <= TARGETS["latency_ms_p95"],
           "scan_slowdown": result["scan_slowdown"] <= TARGETS["scan_slowdown"]}
    if width is not None and height is not None:
        met["fps_min"] = met["fps_min"] and (width, height) == (1280, 720)
    return met
