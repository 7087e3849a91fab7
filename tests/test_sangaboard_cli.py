"""`retroscope sim sangaboard` runs the emulator standalone; `retroscope bench serial --json` prints the targets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys

from typer.testing import CliRunner

from retroscope.cli import app
from retroscope.devices.sangaboard import SangaboardConfig, SangaboardStage


def test_sim_sangaboard_standalone_prints_pty_then_link(tmp_path):
    link = tmp_path / "ttySANGA"
    proc = subprocess.Popen([sys.executable, "-m", "retroscope.cli", "sim", "sangaboard", "--link", str(link),
                             "--speed", "20"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline().strip()
        second = proc.stdout.readline().strip()
        assert first.startswith("/dev/pts/") and second == str(link)
        assert os.path.realpath(link) == first
        with SangaboardStage(SangaboardConfig(port=str(link), state_path=tmp_path / "s.json")) as drv:
            drv.zero()
            drv.move_steps(0, 0, 100)
            drv.wait_until_idle(5)
            assert drv.position_steps() == (0, 0, 100)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=5)
    assert proc.returncode == 0, proc.stderr.read()
    assert not link.is_symlink()  # it cleans up


def test_sim_sangaboard_bad_personality_is_a_clear_error():
    res = CliRunner().invoke(app, ["sim", "sangaboard", "--personality", "v9"])
    assert res.exit_code == 2 and "v9" in res.output


def test_bench_serial_json():
    res = CliRunner().invoke(app, ["bench", "serial", "--json", "--estop-trials", "2", "--reconnect-trials", "1",
                                   "--roundtrips", "20"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout.strip().splitlines()[-1])
    assert set(data) == {"estop_ms", "reconnect_s", "roundtrip_ms"}
    assert set(data["estop_ms"]) == {"median", "max"} and set(data["reconnect_s"]) == {"median"}
    assert set(data["roundtrip_ms"]) == {"median", "p95"}
    assert data["estop_ms"]["max"] <= 100 and data["reconnect_s"]["median"] <= 2
    assert data["roundtrip_ms"]["median"] <= 5
