"""Nominal profiles: the instrument starts from what a user can know about the stand (its description), never
from the simulator's truth or config."""

from __future__ import annotations

import numpy as np
import pytest

from retroscope.instrument_config import HardwareConfigError, load_hardware_config, parse_hardware_config
from retroscope.motion.nominal import (NOMINAL_SOURCE, NominalError, load_stand, nominal_objective_profiles,
                                       nominal_stage_profile, packaged_stand)
from retroscope.motion.profiles import ProfileStore, StageProfile
from retroscope.sim.config import load_sim_config
from sangaboard_fixtures import bench  # noqa: F401
from shared_paths import REPO

WIDTHS = {"full": 1280, "half": 640}

# A virtual microscope whose truth is far from any nominal: 1.5× the scales, the camera turned 90° and
# flipped, other backlash; if any of it reached the instrument's starting profiles, this test would see it.
FAR_TOML = """
[stage.x]
um_per_step = 3.3345
backlash_steps = 200
[stage.y]
um_per_step = 4.704
backlash_steps = 30
[stage.z]
um_per_step = 0.03675
backlash_steps = 90
[optics]
camera_rotation_deg = 90.0
flip_x = true
[optics.objectives]
"4x"  = { na = 0.10, um_per_px = 3.0, parfocal_um = 0.0,  parcentric_um = [0.0, 0.0] }
"10x" = { na = 0.25, um_per_px = 1.2, parfocal_um = 20.0,  parcentric_um = [30.0, -30.0] }
"20x" = { na = 0.40, um_per_px = 0.6, parfocal_um = -20.0, parcentric_um = [-35.0, 30.0] }
"40x" = { na = 0.65, um_per_px = 0.3, parfocal_um = 25.0,  parcentric_um = [40.0, 35.0] }
"""


def test_the_virtual_stand_states_what_its_owner_would_type():
    stand = packaged_stand()
    ref = load_sim_config(None)
    stage = nominal_stage_profile(stand)
    # 28BYJ-48 as quoted (4096 half-steps), not the true 4076; the manual's round travel per knob turn
    assert {getattr(stand.stage, a).motor_steps_per_turn for a in "xyz"} == {4096}
    for a in "xyz":
        nominal, true = stage.axis(a).um_per_step, getattr(ref.stage, a).um_per_step
        assert nominal != true and abs(nominal / true - 1) < 0.05  # a few % off, as a real stand is
    objs = nominal_objective_profiles(stand, WIDTHS)
    for name, o in objs.items():
        true = ref.optics.objectives[name].um_per_px
        assert o.um_per_px["full"] != true and abs(o.um_per_px["full"] / true - 1) < 0.05
        assert o.um_per_px["half"] == pytest.approx(2 * o.um_per_px["full"])
        A = np.array(o.matrix["full"])
        assert A[0, 1] == A[1, 0] == 0 and A[0, 0] == A[1, 1] > 0  # no rotation, no flips
        assert o.na == ref.optics.objectives[name].na  # engraved
        assert o.derived_from == NOMINAL_SOURCE


def test_stage_profile_defaults_are_the_nominal_description_not_the_reference_truth():
    ref = load_sim_config(None)
    p = StageProfile()
    assert p == nominal_stage_profile(packaged_stand())
    for a in "xyz":
        assert p.axis(a).um_per_step != getattr(ref.stage, a).um_per_step


def test_truth_never_reaches_the_instrument(tmp_path):
    """`serve` on a virtual microscope whose truth is deliberately far from nominal starts from the same
    nominal profiles as on the reference: the sim config changes nothing the instrument starts with."""
    from retroscope.server.runtime import build_runtime

    far = tmp_path / "far.toml"
    far.write_text(FAR_TOML, encoding="utf-8")
    assert load_sim_config(far).optics.camera_rotation_deg == 90.0  # the file says what it should
    starts = {}
    for label, sim_config in (("reference", None), ("far", far)):
        rt = build_runtime(sim=True, sim_speed=50, sim_config=sim_config, config_dir=tmp_path / label / "cfg",
                           data_dir=tmp_path / label / "data")
        try:
            names = rt.inst.nosepiece.names
            starts[label] = (rt.stage_profile.model_dump(),
                             {n: rt.objective_profile(n).model_dump() for n in names},
                             ProfileStore(rt.config_dir).load_stage().model_dump())  # what a job starts from
        finally:
            rt.close()
    stand = packaged_stand()
    nominal_stage = nominal_stage_profile(stand).model_dump()
    nominal_objs = {n: p.model_dump() for n, p in nominal_objective_profiles(stand, WIDTHS).items()}
    for label, (stage, objs, job_stage) in starts.items():
        assert stage == nominal_stage, label
        assert job_stage == nominal_stage, label
        assert objs == nominal_objs, label


def test_a_bad_stand_description_names_the_key(tmp_path):
    bad = tmp_path / "stand.toml"
    text = (packaged_stand_text().replace("um_per_knob_turn = 18000", "um_per_knob_turn = -5"))
    bad.write_text(text, encoding="utf-8")
    with pytest.raises(NominalError, match=r"stage\.x\.um_per_knob_turn: Input should be greater than 0"):
        load_stand(bad)
    with pytest.raises(NominalError, match="no such file"):
        load_stand(tmp_path / "missing.toml")


def packaged_stand_text() -> str:
    from importlib import resources

    return resources.files("retroscope.motion").joinpath("stands", "virtual-optiphot.toml").read_text("utf-8")


def test_the_hardware_config_takes_the_same_stand_keys():
    c = load_hardware_config(REPO / "deploy" / "hardware.example.toml")
    assert c.stand is not None and c.stand.stage.x.um_per_step == pytest.approx(18000 / 8192)
    base = {"sangaboard": {"port": "/dev/ttyACM0"}, "camera": {"driver": "opencv"}}
    stand = packaged_stand().model_dump()
    with pytest.raises(HardwareConfigError, match=r"stand\.stage\.z\.motor_steps_per_turn"):
        parse_hardware_config({**base, "stand": {**stand, "stage": {**stand["stage"], "z": {
            "um_per_knob_turn": 100, "motor_steps_per_turn": 0}}}}, "hw.toml")
    with pytest.raises(HardwareConfigError, match=r"no engraved magnification/NA for \['60x'\]"):
        parse_hardware_config({**base, "nosepiece": {"objectives": ["4x", "60x"]}, "stand": stand}, "hw.toml")


# --- truth stays out of the production code --------------------------------------------------------------------

def test_the_scan_verb_never_seeds_its_profile_from_the_truth(tmp_path):
    """The scan verb's parameters come from the calibrated profiles alone: refused without a calibration (the
    `--sim-truth-profile` option is gone), and the same on the reference and on a stand far from it."""
    import subprocess
    import sys

    from retroscope.acquisition.scan import scan_params_for_cli
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion.profiles import ObjectiveProfile
    from retroscope.sim.clock import VirtualClock

    far = tmp_path / "far.toml"
    far.write_text(FAR_TOML, encoding="utf-8")
    kw = dict(out=tmp_path / "scan", rows=2, cols=2, overlap=15.0, order="snake", objective="10x",
              centre=(0.0, 0.0), focus="none", skip_empty=False)
    calibrated = tmp_path / "calibrated"
    ProfileStore(calibrated).save_objective(ObjectiveProfile(
        name="10x", magnification=10, na=0.25, um_per_px={"full": 0.83}, matrix={"full": [[1.2, 0.01], [-0.01, 1.2]]},
        derived_from="calibrate camera-stage"))
    params = {}
    for label, cfg in (("reference", None), ("far", far)):
        inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="10x")
        try:
            with pytest.raises(ValueError, match=r"no camera↔stage calibration \(run 'retroscope calibrate "
                                                 r"camera-stage --objective 10x' first\); nothing was moved"):
                scan_params_for_cli(inst, config_dir=tmp_path / f"empty-{label}", **kw)
            params[label] = scan_params_for_cli(inst, config_dir=calibrated, **kw)
        finally:
            inst.close()
    assert params["reference"] == params["far"]
    assert params["far"]["matrix"] == [[1.2, 0.01], [-0.01, 1.2]] and "um_per_step" not in params["far"]
    r = subprocess.run([sys.executable, "-m", "retroscope.cli", "scan", str(tmp_path / "s"), "--sim-truth-profile"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "No such option" in r.stderr


# The simulator's truth accessors and its config: outside sim/ and bench/ (scoring), only these may read them:
# placing the virtual slide in focus (the simulator's own set-up), the sim-only /sim/truth route, and the CLI's
# printing of a result's truth error next to it (scoring shown, never fed back).
TRUTH_READERS_ALLOWED = {
    ("cli.py", "truth_focus_z_um"), ("cli.py", "truth_stage_um"), ("instrument.py", "truth_focus_z_um"),
    ("server/sim.py", "truth_stage_um"), ("server/sim.py", "truth_slack_steps"),  # the sim-only routes' service
    ("server/sim.py", "truth_focus_z_um"), ("server/sim.py", "cfg"), ("server/sim.py", "frames_truth"),
}
TRUTH_ATTRS = {"truth_stage_um", "truth_slack_steps", "truth_matrix", "truth_focus_z_um", "truth_render",
               "frames_truth"}


def test_no_production_module_reads_the_simulators_truth():
    """An AST scan of the package: no server, CLI, job, calibration, motion or acquisition code calls a truth
    accessor or reads the simulator's config (`<sim>.cfg`), except the set-up and scoring uses listed above."""
    import ast

    root = REPO / "src" / "retroscope"
    found = set()
    for path in root.rglob("*.py"):
        rel = path.relative_to(root).as_posix()
        if rel.startswith(("sim/", "bench/")):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.Attribute):
                continue
            if node.attr in TRUTH_ATTRS:
                found.add((rel, node.attr))
            elif node.attr == "cfg" and isinstance(node.value, (ast.Name, ast.Attribute)) and \
                    (getattr(node.value, "id", None) == "vm" or getattr(node.value, "attr", None) == "sim"):
                found.add((rel, "cfg"))
    assert found - TRUTH_READERS_ALLOWED == set()
    assert ("cli.py", "truth_matrix") not in found  # the scan verb's --sim-truth-profile read it


HW_STAND = """
[stand]
name = "a user's own stand"
[stand.objectives]
"4x"  = { magnification = 4,  na = 0.12 }
"10x" = { magnification = 10, na = 0.30 }
[stand.camera]
pixel_pitch_um = 5.6
relay_magnification = 0.5
[stand.stage]
default_backlash_steps = 70
[stand.stage.x]
um_per_knob_turn = 30000
motor_turns_per_knob_turn = 3
[stand.stage.y]
um_per_knob_turn = 20000
[stand.stage.z]
um_per_knob_turn = 200
backlash_steps = 40
"""


def test_a_hardware_stand_starts_from_its_own_stand_description(tmp_path, bench):  # noqa: F811
    """`serve --config` on real hardware (the driver on the firmware emulator, a video as camera) starts from the
    `[stand]` of its configuration: nominal µm/step, backlash, µm/px and NA are the stand's, not the packaged
    virtual stand's; a stored calibration still wins."""
    from retroscope.server.runtime import build_runtime
    from video_source import write_video

    em = bench.emulator(speed=20)
    video = tmp_path / "cam.avi"
    write_video(video, 300)
    cfg = tmp_path / "hardware.toml"
    cfg.write_text(f"""
[sangaboard]
port = "{em.path}"
state_path = "{tmp_path / 'sb-state.json'}"
reply_timeout_s = 0.3
connect_timeout_s = 1.0
[camera]
driver = "opencv"
device = "{video}"
width = 160
height = 120
fps = 30
[nosepiece]
objectives = ["4x", "10x"]
{HW_STAND}""", encoding="utf-8")
    rt = build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    try:
        stage = rt.stage_profile
        assert stage.x.um_per_step == pytest.approx(30000 / (3 * 4096))
        assert stage.y.um_per_step == pytest.approx(20000 / 4096)
        assert stage.z.um_per_step == pytest.approx(200 / 4096)
        assert (stage.x.backlash_steps, stage.y.backlash_steps, stage.z.backlash_steps) == (70, 70, 40)
        o10 = rt.objective_profile("10x")
        assert o10.um_per_px[rt.inst.camera.mode.name] == pytest.approx(5.6 / (10 * 0.5))
        assert o10.na == 0.30 and rt.inst.nosepiece.na["10x"] == 0.30
        assert o10.derived_from == NOMINAL_SOURCE
        assert rt.objective_profile("4x").matrix[rt.inst.camera.mode.name] == [[4 * 0.5 / 5.6, 0.0],
                                                                                [0.0, 4 * 0.5 / 5.6]]
    finally:
        rt.close()
    # a calibrated stage profile is kept as it was stored
    store = ProfileStore(tmp_path / "cfg")
    measured = nominal_stage_profile(packaged_stand())
    measured.x.um_per_step = 2.5
    store.save_stage(measured)
    rt = build_runtime(sim=False, config_file=cfg, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    try:
        assert rt.stage_profile.x.um_per_step == 2.5
    finally:
        rt.close()
