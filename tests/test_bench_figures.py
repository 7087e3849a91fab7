"""The benchmarks' accuracy figures, protected: a short run of each (few trials) with calibrated profiles — the
calibration chain runs first from the nominal profiles (once for the module: the benchmarks share the
reference stand and find it cached) and each benchmark uses only what it measured. Accuracy is asserted, never
time; the bounds are the issue's targets where a few trials can show them, else the figure's own scale."""

from __future__ import annotations

import math

import pytest

from retroscope.bench.profiles import calibrated_profiles, parse_profiles
from retroscope.sim.config import load_sim_config


@pytest.fixture(scope="module")
def chain():
    """The chain on the reference stand (the benchmarks below find it cached)."""
    return calibrated_profiles(load_sim_config(None))


def test_profiles_option_names_what_is_allowed():
    assert parse_profiles("calibrated,truth") == ["calibrated", "truth"]
    with pytest.raises(ValueError, match="must be calibrated, truth or both"):
        parse_profiles("nominal")


def test_calibrated_profiles_are_measured_not_read(chain):
    stage, objs, result = chain
    assert result["summary"]["um_per_step"]["x"] == stage.x.um_per_step
    assert stage.x.calibration["stage_scale"] and stage.z.calibration["stage_scale"]
    assert stage.x.calibration["backlash"]
    assert objs["4x"].calibration["pixel_scale.full"] and objs["4x"].calibration["camera_stage.full"]
    assert objs["40x"].calibration["pixel_scale.full"]  # focused after the switch (it was skipped)


def test_the_chain_meets_its_targets_on_the_reference(chain):
    """Scored against the reference's truth: µm/px 0.2%, rotation 0.2°, µm/step 1% (z 3%), backlash 10%."""
    ref = load_sim_config(None)
    stage, objs, result = chain
    s = result["summary"]
    for name, upp in s["um_per_px"].items():
        assert upp == pytest.approx(ref.optics.objectives[name].um_per_px, rel=0.002), name
    assert abs(s["rotation_deg"] - ref.optics.camera_rotation_deg) <= 0.2 and not (s["flip_x"] or s["flip_y"])
    for a, tol in (("x", 0.01), ("y", 0.01), ("z", 0.03)):
        assert stage.axis(a).um_per_step == pytest.approx(getattr(ref.stage, a).um_per_step, rel=tol), a
    for a in "xy":
        assert stage.axis(a).backlash_steps == pytest.approx(getattr(ref.stage, a).backlash_steps, rel=0.1), a


def test_autofocus_with_calibrated_profiles(chain):
    from retroscope.bench.autofocus import bench_autofocus

    r = bench_autofocus(["4x", "40x"], trials=2, seed=1, profiles="calibrated")
    assert r["profiles"] == "calibrated"
    for obj, o in r["objectives"].items():
        for mode, m in o["modes"].items():
            assert m["failures"] == 0, (obj, mode)
            assert m["within_quarter_dof"] == 1.0, (obj, mode, m)  # the target: ≥ 95% over 50 trials
            assert m["median_abs_error_um"] <= o["dof_um"] / 4, (obj, mode, m)


def test_stitch_reference_with_calibrated_profiles(chain, tmp_path):
    from retroscope.bench.stitch import run_bench

    r = run_bench(3, 3, 15.0, work=tmp_path, peers=False, profiles="calibrated", variants=("reference",))
    ref = r["variants"]["reference"]
    assert ref["mean_abs_error_px"] <= 0.25 and ref["max_abs_error_px"] <= 1.0, ref
    c, s, f = ref["colour"], ref["strips"], ref["flatfield"]  # issue 18's slide-quality targets
    assert c["tissue_de_median"] <= 3 and c["tissue_de_p95"] <= 6, c
    assert c["glass_de_median"] <= 2 and c["glass_ab_max"] <= 2, c
    assert s["edge_delta"] <= s["interior_spread"], s
    assert f["ours_residual"] <= 0.2 * f["uncorrected_residual"], f


def test_stack_with_calibrated_profiles(chain):
    from retroscope.bench.stack import bench_stack

    r = bench_stack(profiles="calibrated")
    assert r["profiles"] == "calibrated" and r["unregistered"] == 0, r
    # the fused two-layer section is closer to the all-in-focus truth than any one plane (0.9755 with truth)
    assert r["ssim_fused"] >= max(0.95, r["ssim_best_plane"]), r


def test_relocalize_with_calibrated_profiles(chain, tmp_path):
    from retroscope.bench.relocalize import run_bench

    r = run_bench(2, work=tmp_path, session_s=10.0, profiles="calibrated")
    assert r["profiles"] == "calibrated" and r["trials"] == 4
    # the targets: median ≤ 1 µm, ≥ 95% within 2 µm (of 4 trials: every one)
    assert r["recovered"] == 1.0 and r["median_error_um"] <= 1.0, r
    assert r["false_alarms"] == 0, r


def test_motion_with_calibrated_profiles(tmp_path):
    """The motion bench runs the calibrations itself (it reports their figures): 2 trials per condition."""
    from retroscope.bench.motion import bench_motion, targets

    r = bench_motion(trials=2, scale_n=10, config_dir=tmp_path, profiles="calibrated")
    slack = "slack_state 200-step x |mean| ≤ 15 µm"
    missed = [(name, fig) for name, ok, fig in targets(r) if not ok and not name.startswith("realism gate")
              and name != slack]
    assert missed == [], missed
    # the slack-state mean is the target where the bench's 10 trials show it (4.5 µm, SD 13: 2 trials give 15.1);
    # 2 trials show it within two standard errors of their mean (a lost backlash compensation misses by ~200 µm)
    row = next(m for m in r["motion"] if (m["axis"], m["steps"], m["mode"]) == ("x", 200, "slack_state"))
    f = row["forward_error_um"]
    assert abs(f["mean"]) <= 15 + 2 * f["sd"] / math.sqrt(row["n"]), row
    cl = [row for row in r["motion"] if row["mode"] == "closed_loop"]
    assert cl and all(math.isfinite(row["forward_error_truth_um"]["mean"]) for row in cl)
