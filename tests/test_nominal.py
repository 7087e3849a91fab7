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
