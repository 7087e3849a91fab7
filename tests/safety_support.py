"""Shared by the issue-16 fault tests: the server on the virtual microscope (emulator + real serial driver), its
test client, the emulator behind it, and waiting for a job."""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from fastapi.testclient import TestClient

from retroscope.server import build_runtime, create_app
from retroscope.sim.sangaboard_emulator import SangaboardEmulator


@contextmanager
def sim_server(cfg: Path, data: Path, sim_speed: float) -> Iterator[tuple[object, TestClient]]:
    """(runtime, client) of a server on the virtual microscope; closed on exit."""
    rt = build_runtime(sim=True, sim_speed=sim_speed, config_dir=cfg, data_dir=data, stream_fps=5)
    try:
        with TestClient(create_app(rt), headers={"X-Client-Id": "tester"}) as client:
            yield rt, client
    finally:
        rt.close()


def emulator_of(rt) -> SangaboardEmulator:
    return next(c.__self__ for c in rt.inst.closers if isinstance(getattr(c, "__self__", None), SangaboardEmulator))


def wait_job(client, job_id, timeout_s=60):
    t_end = time.monotonic() + timeout_s
    while True:
        j = client.get(f"/api/v1/jobs/{job_id}").json()
        if j["state"] in ("completed", "failed", "cancelled"):
            return j
        assert time.monotonic() < t_end, f"job {job_id} still {j['state']} after {timeout_s} s"
        time.sleep(0.05)
