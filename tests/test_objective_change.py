"""Objective-change detection on the virtual microscope: the nosepiece is turned "by hand" (the simulator's
objective changes, the software's Nosepiece is not told), with the light dipping while the turret turns."""

from __future__ import annotations

import pytest

from retroscope.imaging.objective_change import identify_objective, scale_match
from retroscope.instrument import build_sim_instrument
from retroscope.inputs.objective_watch import ObjectiveChangeWatcher
from retroscope.sim.clock import VirtualClock

MODE = "half"


@pytest.fixture(scope="module")
def scope():
    inst = build_sim_instrument(clock=VirtualClock(), objective="4x")
    inst.camera.set_mode(MODE)
    vm = inst.sim
    vm.stage.place_um(300.0, -200.0, vm.truth_focus_z_um(300.0, -200.0))
    upp = {name: o.um_per_px * 2 for name, o in vm.cfg.optics.objectives.items()}  # half mode: 2x2 binned
    yield inst, vm, upp
    inst.close()


def turn_nosepiece(inst, vm, watcher, to: str, dip_frames: int = 3, after_frames: int = 5):
    """Frames while the turret turns: light blocked, the new objective clicks in, the view settles."""
    out = []
    for _ in range(3):
        out.append(watcher.observe(inst.camera.snap().image))
    vm.illumination.set_level(0.05)
    for _ in range(dip_frames):
        out.append(watcher.observe(inst.camera.snap().image))
    vm.set_objective(to)  # by hand: inst.nosepiece still says the old one
    vm.illumination.set_level(1.0)
    for _ in range(after_frames):
        out.append(watcher.observe(inst.camera.snap().image))
    return [s for s in out if s is not None]


@pytest.mark.parametrize("start,to", [("4x", "10x"), ("10x", "4x"), ("4x", "40x"), ("20x", "10x")])
def test_a_turned_nosepiece_is_noticed(scope, start, to):
    inst, vm, upp = scope
    vm.set_objective(start)
    inst.nosepiece._active = start  # the software believes `start`  # noqa: SLF001
    offered = []
    w = ObjectiveChangeWatcher(lambda: upp, lambda: inst.nosepiece.active, on_suggest=offered.append)
    got = turn_nosepiece(inst, vm, w, to)
    assert len(got) == 1 and got[0]["objective"] == to and got[0]["from"] == start, got
    assert offered == got
    assert got[0]["scores"][to] > got[0]["scores"][start] + 0.1


def test_a_dip_without_a_turn_offers_nothing(scope):
    inst, vm, upp = scope
    vm.set_objective("4x")
    inst.nosepiece._active = "4x"  # noqa: SLF001
    w = ObjectiveChangeWatcher(lambda: upp, lambda: inst.nosepiece.active)
    assert turn_nosepiece(inst, vm, w, "4x") == []
    assert w.suggestion is None


def test_a_turn_without_a_dip_is_not_judged(scope):
    """Only a dip triggers the comparison (a focus change or a stage move never does)."""
    inst, vm, upp = scope
    vm.set_objective("4x")
    inst.nosepiece._active = "4x"  # noqa: SLF001
    w = ObjectiveChangeWatcher(lambda: upp, lambda: inst.nosepiece.active)
    got = turn_nosepiece(inst, vm, w, "10x", dip_frames=0)
    assert got == []


def test_scale_match_is_best_at_the_true_ratio(scope):
    inst, vm, upp = scope
    a = vm.truth_render(0.0, 0.0, "4x", MODE)
    b = vm.truth_render(0.0, 0.0, "10x", MODE)
    true_ratio = upp["4x"] / upp["10x"]
    s_true = scale_match(a, b, true_ratio)
    assert s_true > 0.6
    assert s_true > scale_match(a, b, 1.0) + 0.2 and s_true > scale_match(a, b, true_ratio * 2) + 0.2
    best, scores = identify_objective(a, b, upp["4x"], upp)
    assert best == "10x"
    with pytest.raises(ValueError, match="ratio"):
        scale_match(a, b, 0.0)
