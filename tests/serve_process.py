"""`retroscope serve` as its users start it, for tests: a subprocess on a free port, stopped with its group."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import httpx
import pytest


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def retroscope_serve(folder: Path, sim_speed: float, stream_fps: float) -> Iterator[tuple[str, subprocess.Popen]]:
    """Start the server on the virtual microscope, wait until `/status` answers; yields (base URL, process)."""
    port = free_port()
    exe = Path(sys.executable).with_name("retroscope")
    proc = subprocess.Popen([str(exe), "serve", "--port", str(port), "--sim-speed", str(sim_speed),
                             "--stream-fps", str(stream_fps), "--config-dir", str(folder / "cfg"),
                             "--data-dir", str(folder / "data")],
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
        yield base, proc
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
