"""The `retroscope` command's foundation verbs, run as a user runs them (a subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from retroscope.instrument import build_sim_instrument
from retroscope.sim.clock import VirtualClock


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "retroscope.cli", *args], capture_output=True, text=True,
                          timeout=300, cwd=cwd)


@pytest.mark.parametrize("verb", [[], ["demo"], ["sim"], ["sim", "snapshot"], ["bench"], ["bench", "sim"]])
def test_every_verb_has_help(verb):
    r = run(*verb, "--help")
    assert r.returncode == 0, r.stderr
    assert "Usage" in r.stdout


def test_snapshot_writes_an_h_and_e_frame(tmp_path):
    out = tmp_path / "field.png"
    r = run("sim", "snapshot", "--out", str(out), "--objective", "10x", "--x-um", "300", "--y-um", "-200")
    assert r.returncode == 0, r.stderr
    assert "wrote" in r.stdout
    img = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert img.shape == (720, 1280, 3)
    b, g, r_ = (img[..., i].astype(float).mean() for i in range(3))
    assert g < r_ and g < b  # pink-purple: green is absorbed most by H&E
    assert img.std() > 10  # structure, not a flat field


def test_snapshot_is_the_same_frame_as_the_library_renders(tmp_path):
    out = tmp_path / "a.png"
    assert run("sim", "snapshot", "--out", str(out), "--z-um", "12.5").returncode == 0
    inst = build_sim_instrument(None, clock=VirtualClock())
    inst.sim.stage.place_um(0.0, 0.0, 12.5)
    frame = inst.camera.snap().image
    assert np.array_equal(cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB), frame)


@pytest.mark.parametrize("args, needle", [
    (["--out", "x.jpg"], "must end in .png"),
    (["--out", "/nonexistent-dir/x.png"], "does not exist"),
    (["--out", "x.png", "--objective", "100x"], "not one of"),
    (["--out", "x.png", "--x-um", "99999"], "x_um"),
])
def test_snapshot_bad_input_is_named_and_nothing_is_written(tmp_path, args, needle):
    r = run("sim", "snapshot", *args, cwd=tmp_path)
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr
    assert not list(tmp_path.glob("*.png"))


def test_bad_sim_config_stops_before_anything_starts(tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[stage.x]\num_per_step = -1\nbogus = 2\n")
    out = tmp_path / "x.png"
    r = run("sim", "snapshot", "--out", str(out), "--sim-config", str(cfg))
    assert r.returncode == 2
    assert "stage.x.um_per_step" in r.stderr and "stage.x.bogus" in r.stderr
    assert not out.exists()


def test_bench_sim_prints_the_contract_json():
    r = run("bench", "sim", "--json", "--frames", "2")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert data["width"] == 1280 and data["height"] == 720
    for key in ("render_ms", "render_cold_ms", "render_jpeg_ms"):
        assert data[key]["median"] > 0
    assert data["render_ms"]["p95"] >= data["render_ms"]["median"]


def test_demo_renders_every_objective(tmp_path):
    r = run("demo", "--out-dir", str(tmp_path / "frames"))
    assert r.returncode == 0, r.stderr
    files = sorted((tmp_path / "frames").glob("*.png"))
    assert len(files) == 8
    assert str(files[0]) in r.stdout


def test_instrument_nosepiece_switches_the_virtual_objective():
    inst = build_sim_instrument(None, clock=VirtualClock())
    assert inst.mode == "sim" and inst.nosepiece.active == "4x"
    inst.nosepiece.set_active("40x")
    assert inst.sim.objective == "40x"
    with pytest.raises(ValueError, match="not one of"):
        inst.nosepiece.set_active("100x")
