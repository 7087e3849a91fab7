"""Processes a benchmark runs beside itself: `retroscope serve` on the virtual microscope as a client sees it, and
a CPU hog that keeps the machine loaded (the Pi is never quiet). Both are stopped whatever happens."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Self, Sequence


class CpuHog:
    """`n` busy-loop processes, each in its own session, stopped by their pids."""

    def __init__(self, n: int):
        self.n, self.procs = n, []

    def __enter__(self) -> Self:
        for _ in range(self.n):
            self.procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True,
                                               stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                pass


def start_sim_server(work: Path, *, sim_speed: float, sim_config: Path | None = None, extra: Sequence[str] = (),
                     timeout_s: float = 180.0, error: type[Exception] = RuntimeError) -> tuple[subprocess.Popen, str]:
    """`retroscope serve` on any free port with its config and data under `work` (its log in work/serve.log);
    (the process, its base URL) once /status answers. `error` is raised if it exits or does not come up."""
    log_path = work / "serve.log"
    cmd = [sys.executable, "-m", "retroscope.cli", "serve", "--port", "0", "--sim-speed", f"{sim_speed:g}",
           "--config-dir", str(work / "cfg"), "--data-dir", str(work / "data"), *extra]
    if sim_config is not None:
        cmd += ["--sim-config", str(sim_config)]
    with open(log_path, "wb") as logf:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            text = log_path.read_text(errors="replace") if log_path.exists() else ""
            m = re.search(r"at http://([\d.]+):(\d+)/", text)
            if m:
                base = f"http://{m.group(1)}:{m.group(2)}"
                try:
                    with urllib.request.urlopen(base + "/api/v1/status", timeout=5) as r:
                        json.loads(r.read())
                    return proc, base
                except OSError:
                    pass
            if proc.poll() is not None:
                raise error(f"retroscope serve exited ({proc.returncode}): {text[-2000:]}")
            time.sleep(0.3)
        raise error(f"retroscope serve did not come up within {timeout_s:.0f} s")
    except BaseException:  # an interrupt while it starts too: never leave it running
        stop_server(proc)
        raise


def stop_server(proc: subprocess.Popen) -> None:
    """SIGTERM to the server's process group, SIGKILL if it has not ended within 20 s."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(20)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            pass
