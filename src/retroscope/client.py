"""A Python client of the instrument server (`retroscope serve`): the same REST API the touch UI uses.

    from retroscope.client import Microscope

    with Microscope("http://raspberrypi.local:8000", token="…") as scope:
        scope.take_lease("my script")
        scope.move(x_um=500, y_um=-200)                # relative by default; waits until the stage is idle
        img = scope.snapshot()                         # numpy (row, col, 3) uint8 RGB, the live view's frame
        result = scope.run("autofocus", progress=lambda f, msg: print(f"{f:.0%} {msg}"))
        page = scope.captures(type="snapshot")
        scope.download(page["items"][0]["id"], "out/")

The client only calls routes: every workflow runs on the instrument as a job (`run`, `start_job`,
`wait_job`). Errors come back as `MicroscopeError` carrying the server's status, message and field.
"""

from __future__ import annotations

import re
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import httpx

API = "/api/v1"
FINAL_STATES = ("completed", "failed", "cancelled")


class MicroscopeError(RuntimeError):
    """The server refused a request (4xx/5xx): `status`, the server's `detail` message, the `field` it names."""

    def __init__(self, status: int, detail: str, field: str | None = None, method: str = "", path: str = "") -> None:
        super().__init__(f"{method} {path}: HTTP {status}: {detail}".strip())
        self.status = status
        self.detail = detail
        self.field = field


class JobFailed(MicroscopeError):
    """A job ended `failed` or `cancelled`; `job` is its last JSON."""

    def __init__(self, job: dict) -> None:
        msg = job.get("error") or job.get("message") or job["state"]
        super().__init__(0, f"job {job['id']} ({job['kind']}) {job['state']}: {msg}")
        self.job = job


class Microscope:
    def __init__(self, url: str = "http://127.0.0.1:8000", token: str | None = None, *,
                 client_id: str | None = None, timeout_s: float = 30.0) -> None:
        # `client_id` is the label the server shows beside this client's public id; the credential is the secret
        # the server issues with the lease (`take_lease`), sent back as `X-Client-Secret`
        headers = {"X-Client-Id": client_id or f"py-{uuid.uuid4().hex[:8]}"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self.url = url.rstrip("/")
        self.client_id = headers["X-Client-Id"]  # the public id once the server has issued a secret
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout_s)

    # --- plumbing ---------------------------------------------------------------------------------------
    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> "Microscope":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _request(self, method: str, path: str, **kw) -> httpx.Response:
        r = self._http.request(method, API + path, **kw)
        if r.status_code >= 400:
            try:
                body = r.json()
                detail, field = body.get("detail", r.text), body.get("field")
            except ValueError:
                detail, field = r.text[:500], None
            raise MicroscopeError(r.status_code, str(detail), field, method, path)
        return r

    def _json(self, method: str, path: str, **kw) -> Any:
        r = self._request(method, path, **kw)
        return r.json() if r.content else None

    # --- status and motion ------------------------------------------------------------------------------
    def status(self) -> dict:
        return self._json("GET", "/status")

    def position(self) -> dict:
        """The stage: x_um, y_um, z_um, steps, moving, position_verified."""
        return self.status()["stage"]

    def wait_idle(self, timeout_s: float = 120.0, poll_s: float = 0.05) -> dict:
        """Until the stage has stopped; returns its position."""
        t_end = time.monotonic() + timeout_s
        while True:
            st = self.position()
            if not st["moving"]:
                return st
            if time.monotonic() > t_end:
                raise TimeoutError(f"the stage still moves after {timeout_s:g} s")
            time.sleep(poll_s)

    def move(self, x_um: float | None = None, y_um: float | None = None, z_um: float | None = None, *,
             relative: bool = True, compensation: str | None = None, closed_loop: bool | None = None,
             wait: bool = True, timeout_s: float = 120.0) -> dict:
        """Move the stage (µm; relative unless `relative=False`); with `wait`, returns the position reached."""
        body: dict[str, Any] = {"relative": relative}
        for k, v in (("x_um", x_um), ("y_um", y_um), ("z_um", z_um), ("compensation", compensation),
                     ("closed_loop", closed_loop)):
            if v is not None:
                body[k] = v
        rep = self._json("POST", "/stage/move", json=body)
        return self.wait_idle(timeout_s) if wait else rep

    def move_to(self, x_um: float | None = None, y_um: float | None = None, z_um: float | None = None,
                **kw) -> dict:
        return self.move(x_um, y_um, z_um, relative=False, **kw)

    def move_image(self, dx_px: float, dy_px: float, *, wait: bool = True, timeout_s: float = 120.0) -> dict:
        """Bring the image point (dx_px, dy_px) from the centre to the centre."""
        rep = self._json("POST", "/stage/move_image", json={"dx_px": dx_px, "dy_px": dy_px})
        return self.wait_idle(timeout_s) if wait else rep

    def stop(self) -> dict:
        """Emergency stop: the stage stops, the running job is cancelled, the queue cleared."""
        return self._json("POST", "/stage/stop")

    # --- camera -----------------------------------------------------------------------------------------
    def snapshot(self):
        """The newest live-view frame as a numpy array (row, col, 3) uint8 RGB (decoded from its JPEG)."""
        import cv2
        import numpy as np

        r = self._request("GET", "/camera/snapshot.jpg")
        img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise MicroscopeError(r.status_code, "snapshot.jpg: the server sent no decodable JPEG")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)

    def camera_settings(self) -> dict:
        return self._json("GET", "/camera/settings")

    def set_camera_settings(self, **changes) -> dict:
        return self._json("PUT", "/camera/settings", json=changes)

    # --- objectives and lease ---------------------------------------------------------------------------
    def objectives(self) -> dict:
        return self._json("GET", "/objectives")

    def set_objective(self, name: str) -> dict:
        return self._json("POST", "/objectives/active", json={"name": name})

    def take_lease(self, name: str | None = None, take_over: bool = False) -> dict:
        """Take the control lease; the server issues this client's secret with it (kept for every next call)."""
        body: dict[str, Any] = {"take_over": take_over}
        if name:
            body["name"] = name
        out = self._json("POST", "/lease", json=body)
        if out.get("secret"):
            self._http.headers["X-Client-Secret"] = out["secret"]
        self.client_id = out.get("client", self.client_id)
        return out["lease"]

    def release_lease(self) -> None:
        self._json("DELETE", "/lease")

    # --- jobs -------------------------------------------------------------------------------------------
    def start_job(self, kind: str, params: dict | None = None) -> str:
        """Submit a job (`snapshot`, `autofocus`, `stack`, `scan`, `calibrate.*`, …); returns its id."""
        return self._json("POST", "/jobs", json={"kind": kind, "params": params or {}})["id"]

    def job(self, job_id: str) -> dict:
        return self._json("GET", f"/jobs/{job_id}")

    def jobs(self) -> list[dict]:
        return self._json("GET", "/jobs")["items"]

    def cancel(self, job_id: str) -> dict:
        return self._json("DELETE", f"/jobs/{job_id}")

    def wait_job(self, job_id: str, progress: Callable[[float, str], None] | None = None,
                 timeout_s: float | None = None, poll_s: float = 0.2) -> dict:
        """Until the job ends; `progress(fraction, message)` on each change. Returns the job's JSON when it
        completed; raises `JobFailed` when it failed or was cancelled, `TimeoutError` (job left running) on timeout."""
        t_end = None if timeout_s is None else time.monotonic() + timeout_s
        last = None
        while True:
            j = self.job(job_id)
            now = (j["progress"], j["message"])
            if progress is not None and now != last:
                progress(*now)
                last = now
            if j["state"] in FINAL_STATES:
                if j["state"] != "completed":
                    raise JobFailed(j)
                return j
            if t_end is not None and time.monotonic() > t_end:
                raise TimeoutError(f"job {job_id} ({j['kind']}) still {j['state']} after {timeout_s:g} s")
            time.sleep(poll_s)

    def run(self, kind: str, params: dict | None = None, progress: Callable[[float, str], None] | None = None,
            timeout_s: float | None = None) -> dict:
        """Start a job and wait for it; returns its result."""
        return self.wait_job(self.start_job(kind, params), progress, timeout_s)["result"]

    # --- captures ---------------------------------------------------------------------------------------
    def captures(self, *, type: str | None = None, tags: list[str] | None = None, text: str | None = None,
                 sort: str = "-created", page: int = 1, page_size: int = 50) -> dict:
        """`{"total", "items": [...]}`: the capture library, filtered and paginated."""
        q: dict[str, Any] = {"sort": sort, "page": page, "page_size": page_size}
        if type:
            q["type"] = type
        if tags:
            q["tag"] = list(tags)
        if text:
            q["text"] = text
        return self._json("GET", "/captures", params=q)

    def capture(self, capture_id: str) -> dict:
        return self._json("GET", f"/captures/{capture_id}")

    def update_capture(self, capture_id: str, *, tags: list[str] | None = None, name: str | None = None,
                       **slide: str | None) -> dict:
        """Tags, name and slide metadata (slide_id, specimen, stain, operator, notes; only those given change)."""
        body: dict[str, Any] = {}
        if tags is not None:
            body["tags"] = list(tags)
        if name is not None:
            body["name"] = name
        if slide:
            body["slide"] = slide
        return self._json("PATCH", f"/captures/{capture_id}", json=body)

    def finish(self, job_id: str) -> dict:
        """End a finishable job (a recording) early, keeping its result."""
        return self._json("POST", f"/jobs/{job_id}/finish")

    def download(self, capture_id: str, dest: str | Path = ".") -> Path:
        """Save a capture's file: into `dest` if it is a folder (under the server's file name), else as `dest`."""
        dest = Path(dest)
        with self._http.stream("GET", f"{API}/captures/{capture_id}/file") as r:
            if r.status_code >= 400:
                r.read()
                try:
                    detail, field = r.json().get("detail", r.text), r.json().get("field")
                except ValueError:
                    detail, field = r.text[:500], None
                raise MicroscopeError(r.status_code, str(detail), field, "GET", f"/captures/{capture_id}/file")
            if dest.is_dir() or str(dest).endswith(("/", "\\")):
                m = re.search(r'filename\*?=(?:UTF-8\'\')?"?([^";]+)"?', r.headers.get("content-disposition", ""))
                name = Path(m.group(1)).name if m else f"{capture_id}.bin"
                dest.mkdir(parents=True, exist_ok=True)
                dest = dest / name
            else:
                dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(dest.name + ".part")
            with open(tmp, "wb") as f:
                for chunk in r.iter_bytes(1 << 16):
                    f.write(chunk)
            tmp.replace(dest)
        return dest
