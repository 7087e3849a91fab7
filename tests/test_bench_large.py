"""The `large` variant of `retroscope bench stitch`: the reference microscope with only room enough for 50 × 50."""

from __future__ import annotations

from retroscope.bench.stitch import LARGE_SPECIMEN_EXTENT_MM, LARGE_STAGE_TRAVEL_MM, variant_overrides
from retroscope.sim.config import load_sim_config
from retroscope.sim.optics import Optics


def _leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def test_large_differs_from_the_reference_in_travel_and_specimen_extent_only():
    ref = _leaves(load_sim_config(None).model_dump(mode="python"))
    large = _leaves(load_sim_config(None, variant_overrides("large")).model_dump(mode="python"))
    changed = {k for k in ref if ref[k] != large[k]}
    assert changed == {"stage.x.travel_um", "stage.y.travel_um", "specimen.extent_mm"}
    # never smaller than the reference's (the mechanics are the same stage, only longer)
    for axis in ("x", "y"):
        lo, hi = large[f"stage.{axis}.travel_um"]
        rlo, rhi = ref[f"stage.{axis}.travel_um"]
        assert lo <= rlo and hi >= rhi


def test_a_50_by_50_scan_at_10x_fits_the_large_stage_and_specimen():
    cfg = load_sim_config(None, variant_overrides("large"))
    upp = Optics(cfg).um_per_px("10x", 1)
    w, h = cfg.camera.width, cfg.camera.height
    f = 1 - 0.15
    span_mm = (w * upp * (1 + f * 49) / 1000, h * upp * (1 + f * 49) / 1000)
    ref = load_sim_config(None)
    assert span_mm[0] > (ref.stage.x.travel_um[1] - ref.stage.x.travel_um[0]) / 1000  # why the variant exists
    # the scan (plus the 0.3 mm run-up and a field's parcentric offset) inside the travel and on the section
    assert span_mm[0] / 2 + 0.5 < LARGE_STAGE_TRAVEL_MM[0] / 2 and span_mm[1] / 2 + 0.5 < LARGE_STAGE_TRAVEL_MM[1] / 2
    assert span_mm[0] <= LARGE_SPECIMEN_EXTENT_MM[0] and span_mm[1] <= LARGE_SPECIMEN_EXTENT_MM[1]
