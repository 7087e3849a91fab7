"""Shared by the issue-16 fault tests: the server on the virtual microscope (emulator + real serial driver), its
test client and module fixtures for them (`server_fixtures`), the emulator behind it, and waiting for a job."""

from __future__ import annotations

import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator

import pytest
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


def server_fixtures(name: str, sim_speed: float, *, data_dir: Callable[[pytest.FixtureRequest], Path] | None = None,
                    setup: Callable[[object], None] | None = None):
    """Module-scoped fixtures `server` ((runtime, client)), `rt` and `client` of one `sim_server` per test module:
    `server, rt, client = server_fixtures("estop", sim_speed=4)`. `data_dir(request)` puts the data elsewhere
    (a small file system); `setup(runtime)` runs before the first test."""

    @pytest.fixture(scope="module")
    def server(tmp_path_factory, request):
        d = tmp_path_factory.mktemp(name)
        data = data_dir(request) if data_dir is not None else d / "data"
        with sim_server(d / "cfg", data, sim_speed) as (runtime, client):
            if setup is not None:
                setup(runtime)
            yield runtime, client

    @pytest.fixture(scope="module")
    def rt(server):
        return server[0]

    @pytest.fixture(scope="module")
    def client(server):
        return server[1]

    return server, rt, client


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
