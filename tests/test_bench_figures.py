"""The benchmarks' accuracy figures, protected: short runs (few trials) with calibrated profiles — the calibration
chain runs first from the nominal profiles (once for the module: the benchmarks share the reference stand) and
the benchmark uses only what it measured. Accuracy is asserted, never time."""

from __future__ import annotations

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


def test_autofocus_with_calibrated_profiles(chain):
    from retroscope.bench.autofocus import bench_autofocus

    r = bench_autofocus(["4x", "40x"], trials=3, seed=1, profiles="calibrated")
    assert r["profiles"] == "calibrated"
    for obj, o in r["objectives"].items():
        for mode, m in o["modes"].items():
            assert m["failures"] == 0, (obj, mode)
            assert m["within_quarter_dof"] >= 2 / 3, (obj, mode, m)  # the target: ≥ 95% over 50 trials
            assert m["median_abs_error_um"] <= o["dof_um"] / 4, (obj, mode, m)


def test_stitch_reference_with_calibrated_profiles(chain, tmp_path):
    from retroscope.bench.stitch import run_bench

    r = run_bench(3, 3, 15.0, work=tmp_path, peers=False, profiles="calibrated", variants=("reference",))
    ref = r["variants"]["reference"]
    assert ref["mean_abs_error_px"] <= 0.25 and ref["max_abs_error_px"] <= 1.0, ref
