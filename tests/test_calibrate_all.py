"""`calibrate.all`: the chain from the nominal profiles on the virtual microscope, as a user runs it (the test
plays the user: it swaps the micrometer for the tissue slide when the job asks), scored against the truth."""

from __future__ import annotations

import threading

import numpy as np
import pytest

import retroscope.calibration  # noqa: F401  (registers the jobs)
from retroscope.acquisition import JobRunner, JobState
from retroscope.calibration.chain import SLIDE_CHANGE
from retroscope.instrument import build_sim_instrument
from retroscope.motion.nominal import nominal_stage_profile, packaged_stand
from retroscope.motion.profiles import ProfileStore
from retroscope.sim.clock import VirtualClock
from retroscope.sim.config import load_sim_config

SHORT = {"stage_scale_n": 4, "z_n": 2, "backlash_reversals": 4}


def _chain(tmp_path, cfg, params: dict):
    tissue = cfg.specimen.model_dump(mode="python")
    inst = build_sim_instrument(cfg.with_overrides({"specimen": {"kind": "micrometer"}}), clock=VirtualClock(),
                                objective="4x")
    wanted = threading.Event()
    messages = []

    def on_event(ev):
        if ev.event == "progress":
            messages.append((ev.progress, ev.message))
            if (ev.data or {}).get("waiting_for") == SLIDE_CHANGE:
                wanted.set()

    with JobRunner(inst) as runner:
        runner.subscribe(on_event)
        job = runner.submit("calibrate.all", {"config_dir": str(tmp_path), **params})
        assert wanted.wait(600), "the chain never asked for the slide change"
        assert runner.info(job).state is JobState.running and not runner.info(job).holding  # the user may jog
        inst.sim.load_slide(tissue)
        runner.finish(job)
        info = runner.wait(job, timeout_s=1800)
    return info, messages


def test_the_chain_from_nominal_measures_the_reference(tmp_path):
    cfg = load_sim_config(None)
    info, messages = _chain(tmp_path, cfg, {**SHORT, "until_step": "backlash"})
    assert info.state is JobState.completed, info.error
    fractions = [f for f, _ in messages]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert any(m.startswith("1/5 pixel scale") for _, m in messages)
    s = info.result["summary"]
    assert s["um_per_px"]["4x"] == pytest.approx(cfg.optics.objectives["4x"].um_per_px, rel=0.002)
    assert s["rotation_deg"] == pytest.approx(cfg.optics.camera_rotation_deg, abs=0.2)
    assert (s["flip_x"], s["flip_y"]) == (cfg.optics.flip_x, cfg.optics.flip_y)
    for a in "xyz":
        assert s["um_per_step"][a] == pytest.approx(getattr(cfg.stage, a).um_per_step, rel=0.02 if a == "z" else 0.01)
    for a in "xy":
        assert s["backlash_steps"][a] == pytest.approx(getattr(cfg.stage, a).backlash_steps, rel=0.1)
    stored = ProfileStore(tmp_path).load_stage()
    nominal = nominal_stage_profile(packaged_stand())
    for a in "xyz":  # what is stored is the measurement, not the nominal value it started from
        assert stored.axis(a).um_per_step == pytest.approx(s["um_per_step"][a])
        assert stored.axis(a).um_per_step != nominal.axis(a).um_per_step
    A = np.array(ProfileStore(tmp_path).load_objective("4x").matrix["full"])
    assert np.allclose(A, np.array(load_sim_config(None).optics.objectives["4x"].um_per_px) ** -1 * np.array(
        [[np.cos(np.radians(0.7)), -np.sin(np.radians(0.7))], [np.sin(np.radians(0.7)), np.cos(np.radians(0.7))]]),
        rtol=0.01, atol=0.002)


def test_a_failing_step_stops_the_chain_with_advice(tmp_path):
    """On blank glass the camera↔stage step cannot register anything: the chain stops there, says what to do,
    and keeps the pixel scale it measured before. (A small section, 14 mm from the stage: further than the
    search for tissue goes.)"""
    cfg = load_sim_config(None).with_overrides({"specimen": {"extent_mm": [2.0, 2.0]}})
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="4x")
    inst.sim.stage.place_um(-14_000.0, 0.0, 0.0)  # beyond the section: glass
    store = ProfileStore(tmp_path)
    o = store.load_objective("4x")
    o.um_per_px["full"] = 2.0
    store.save_objective(o)
    with JobRunner(inst) as runner:
        info = runner.wait(runner.submit("calibrate.all", {"config_dir": str(tmp_path), "from_step": "camera_stage",
                                                           **SHORT}), timeout_s=600)
    assert info.state is JobState.failed
    assert "stopped at step 2 of 5, camera_stage (4x)" in info.error
    assert "What to do: centre a textured field of tissue" in info.error and "from_step=camera_stage" in info.error
    assert ProfileStore(tmp_path).load_objective("4x").um_per_px["full"] == 2.0


def test_bad_chain_parameters_are_refused_naming_the_field(tmp_path):
    inst = build_sim_instrument(None, clock=VirtualClock(), objective="4x")
    with JobRunner(inst) as runner:
        info = runner.wait(runner.submit("calibrate.all", {"config_dir": str(tmp_path), "from_step": "offsets",
                                                           "until_step": "pixel_scale"}))
        assert info.state is JobState.failed and "until_step 'pixel_scale' comes before from_step 'offsets'" in info.error
        info = runner.wait(runner.submit("calibrate.all", {"config_dir": str(tmp_path), "z_objective": "60x"}))
        assert info.state is JobState.failed and "z_objective '60x' is not one of" in info.error


def _camera_stage_alone(tmp_path, inst, um_per_px: float):
    """The chain's camera↔stage step alone (a pixel scale of 4x on record), and its progress messages."""
    store = ProfileStore(tmp_path)
    o = store.load_objective("4x")
    o.um_per_px["full"] = um_per_px
    store.save_objective(o)
    messages = []
    with JobRunner(inst) as runner:
        runner.subscribe(lambda ev: messages.append(ev.message) if ev.event == "progress" else None)
        info = runner.wait(runner.submit("calibrate.all", {"config_dir": str(tmp_path), "from_step": "camera_stage",
                                                           "until_step": "camera_stage", **SHORT}), timeout_s=600)
    return info, messages


def test_the_chain_finds_textured_tissue_near_a_glass_start(tmp_path):
    """A sparse section with the stage left over glass beside it (bench generalize's microscope 5 of seed 0: the
    chain stopped at camera_stage there, "only 1 of 4 x moves could be measured"): the chain looks around, moves
    to tissue and measures the matrix there."""
    from retroscope.calibration.find_tissue import GOOD_BLOCKS, textured_blocks

    cfg = load_sim_config(None).with_overrides({"seed": 822374, "specimen": {"tissue_fraction": 0.3}})
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="4x")
    vm = inst.sim
    vm.stage.place_um(0.0, 0.0, 0.0)
    assert textured_blocks(vm.camera.snap().image, 0.6).sum() < 8  # (the start: mostly glass)
    info, messages = _camera_stage_alone(tmp_path, inst, cfg.optics.objectives["4x"].um_per_px)
    assert info.state is JobState.completed, info.error
    assert any(m.startswith("2/5 camera stage: looking for textured tissue") for m in messages), messages
    assert any("moved to textured tissue" in m for m in messages), messages
    assert info.result["summary"]["rotation_deg"] == pytest.approx(cfg.optics.camera_rotation_deg, abs=0.2)
    assert textured_blocks(vm.camera.snap().image, 0.6).sum() >= GOOD_BLOCKS  # left where it measured


def test_a_higher_objective_over_a_lumen_is_given_a_textured_spot(tmp_path):
    """The field the chain works on is textured at 4x, but at its centre, where the 20x looks, lies a lumen:
    glass (bench generalize seed 1, microscope 16: "no focus peak found for z within ±55 µm with 20x"). Where a
    step's sweep at the higher objective finds no peak, the chain centres the 4x view's most textured spot for
    it, back at the z where the step began, and runs the step again."""
    from retroscope.calibration.find_tissue import GOOD_BLOCKS, _score, textured_blocks
    from retroscope.imaging.focus import texture_highpass
    from retroscope.motion import default_objective

    cfg = load_sim_config(None)
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="4x")
    vm = inst.sim
    at = (0.0, 2800.0)
    vm.stage.place_um(*at, vm.truth_focus_z_um(*at))
    view = vm.camera.snap().image
    centre, count = _score(textured_blocks(view, 0.6))
    assert centre and count >= GOOD_BLOCKS  # (a field the chain takes as it is)
    hp = texture_highpass(view)
    h, w = hp.shape
    assert hp[int(h * 0.42):int(h * 0.58), int(w * 0.42):int(w * 0.58)].std() < 1.0  # (the 20x's: glass)
    store = ProfileStore(tmp_path)
    for name in ("4x", "20x"):  # what a user can write: engraved magnification, nominal µm/px, no rotation
        o = default_objective(name)
        o.um_per_px["full"] = 2.0 * 4.0 / o.magnification
        o.matrix["full"] = (np.eye(2) / o.um_per_px["full"]).tolist()
        store.save_objective(o)
    messages = []
    with JobRunner(inst) as runner:
        runner.subscribe(lambda ev: messages.append(ev.message) if ev.event == "progress" else None)
        info = runner.wait(runner.submit("calibrate.all", {"config_dir": str(tmp_path), "from_step": "offsets",
                                                           "offsets_objectives": ["20x"], **SHORT}), timeout_s=600)
    assert info.state is JobState.completed, info.error
    assert any("no focus peak" in m and "centred a textured spot for 20x" in m for m in messages), messages
    measured = info.result["summary"]["offsets"]["20x"]["parfocal_um"]
    truth = cfg.optics.objectives["20x"].parfocal_um - cfg.optics.objectives["4x"].parfocal_um
    assert abs(measured - truth) <= cfg.dof_um("20x"), (measured, truth)


# bench generalize seed 1, microscope 15: a sparse section whose tissue lies more than 2 fields from the start
FAR_TISSUE = {"seed": 424464, "specimen": {"tissue_fraction": 0.3},
              "stage": {"x": {"um_per_step": 1.4123, "backlash_steps": 108.7},
                        "y": {"um_per_step": 3.5572, "backlash_steps": 77.5}},
              "optics": {"camera_rotation_deg": -158.97, "flip_y": True}}


def test_the_search_for_tissue_goes_on_past_two_fields_where_none_will_do(tmp_path):
    """Within 2 fields of the start, no field of this sparse section will do (8 of 16 blocks at best, the
    centre blank: the chain stopped there); the search goes on, ring by ring, and the matrix is measured on
    the tissue it finds further out."""
    from retroscope.calibration.find_tissue import RINGS

    cfg = load_sim_config(None).with_overrides(FAR_TISSUE)
    inst = build_sim_instrument(cfg, clock=VirtualClock(), objective="4x")
    inst.sim.stage.place_um(0.0, 0.0, 0.0)
    info, messages = _camera_stage_alone(tmp_path, inst, 1.988)  # µm/px as the pixel scale step measured it
    assert info.state is JobState.completed, info.error
    visited = [int(m.split("field ")[1].split(" of")[0]) for m in messages if "looking for textured tissue" in m]
    assert max(visited) > (2 * RINGS + 1) ** 2 - 1, visited  # past the first two rings
    assert any("moved to textured tissue" in m for m in messages), messages
    s = info.result["summary"]  # −158.97° with y flipped is 21.03° with x flipped (the smaller angle is said)
    assert s["rotation_deg"] == pytest.approx(-158.97 + 180.0, abs=0.2) and s["flip_x"] and not s["flip_y"]
