"""Impossible sheets fail before any solid is made, with a message naming the conflicting measurements
and by how much; bad sheets fail naming the key. No CAD kernel needed: derive() is pure."""

from __future__ import annotations

import math
import tomllib

import pytest
from typer.testing import CliRunner

from retroscope.cad import example_sheets
from retroscope.cad.geometry import SheetConflict, derive
from retroscope.cad.sheet import SheetError, load_sheet, parse_sheet
from retroscope.cli import app

STRETCH = 0.15 / (2 * math.tan(math.radians(20)))  # the Nikon sheet's backlash stretch of the centre distance


def nikon() -> dict:
    return tomllib.loads(example_sheets()["nikon-optiphot-66"].read_text())


def conflicts(d: dict) -> list[str]:
    with pytest.raises(SheetConflict) as exc:
        derive(parse_sheet(d))
    return exc.value.conflicts


def one(d: dict, *words: str) -> str:
    found = [c for c in conflicts(d) if all(w in c for w in words)]
    assert found, conflicts(d)
    return found[0]


def test_examples_have_no_conflict():
    for path in example_sheets().values():
        derive(load_sheet(path))


def test_knob_too_large_for_the_gear_clearance():
    d = nikon()
    d["stage_knobs"]["x"]["diameter_mm"] = 48.0
    msg = one(d, "stage_knobs.x.diameter_mm 48", "stage_knobs.x.clearance_radius_mm is 40")
    # (48.15 + 4) / 21.5 = 2.43 -> module 2.5; the pinion then reaches 2.5 x (18 + 7) + stretch + 1 mm.
    short = 2.5 * 25 + STRETCH + 1.0 - 40
    assert "module 2.5" in msg and f"{short:.3f}".rstrip("0") + " mm short" in msg


def test_motor_cannot_fit_below_the_knobs():
    d = nikon()
    d["stage_knobs"]["x"]["z_bottom_mm"] = 80.0  # the base top is at 8 + 55 = 63
    d["stage_knobs"]["y"]["z_bottom_mm"] = 94.0
    msg = one(d, "XY gearbox needs", "stage_knobs.x.z_bottom_mm 80")
    needed = 2 * 0.5 + 3 + 19 + 1
    assert f"needs {needed:g} mm" in msg and "base.height_mm 55" in msg
    assert f"{needed - (80 - 63):g} mm short" in msg


def test_wall_thinner_than_two_nozzles():
    d = nikon()
    d["print"]["wall_thickness_mm"] = 0.6
    msg = one(d, "print.wall_thickness_mm 0.6")
    assert "2 x print.nozzle_mm 0.4 = 0.8: 0.2 mm short" in msg


def test_knobs_too_close_for_the_pinions():
    d = nikon()
    d["stage_knobs"]["y"]["z_bottom_mm"] = 107.5  # x knob ends at 107
    assert "0.5 mm short" in one(d, "stage_knobs.y.z_bottom_mm 107.5", "leaves 0.5 mm")


def test_housing_too_short_for_the_clamp():
    d = nikon()
    d["stage_knobs"]["housing_length_mm"] = 5.0
    assert "mm short" in one(d, "stage_knobs.housing_length_mm 5", "clamp ring")


def test_housing_above_the_stage():
    d = nikon()
    d["stage_knobs"]["housing_length_mm"] = 40.0  # upper knob top 119 + 40 > stage underside 150
    assert "by 9 mm" in one(d, "stage.underside_z_mm 150", "housing")


def test_fine_knob_length_reaches_the_coarse_knob():
    d = nikon()
    d["fine_focus"]["knob_length_mm"] = 25.0  # from x 97 inwards to 72; the coarse face is at 76
    assert "5 mm too long" in one(d, "fine_focus.knob_length_mm 25", "coarse_knob_face_x_mm 76")


def test_coupler_does_not_fit_round_the_fine_knob():
    d = nikon()
    d["fine_focus"]["clearance_radius_mm"] = 18.0
    # swept radius 28.4 / 2 + 6 = 20.2, + 1 clearance = 21.2
    assert "3.2 mm short" in one(d, "fine_focus.clearance_radius_mm is 18", "focus coupler")


def test_focus_bracket_would_stand_on_the_base():
    d = nikon()
    d["base"]["width_mm"] = 230.0  # edge at 115 (+1); the bracket stands at x 97 + 0.5 + 2 + 6 + 0.5 = 106
    msg = one(d, "focus motor bracket stands at x 106", "base.width_mm 230")
    assert "10 mm short" in msg


def test_feet_too_low_for_the_feet_bracket():
    d = nikon()
    for f in d["feet"]:
        f["height_mm"] = 2.5
    assert "0.5 mm short" in one(d, "feet height_mm 2.5", "print.wall_thickness_mm 2")


def test_focus_axle_too_low_for_the_motor():
    d = nikon()
    d["fine_focus"]["axle_height_mm"] = 25.0  # can down to 25 - 8 - 14 = 3; pad 4.6 + 1
    assert "2.6 mm short" in one(d, "fine_focus.axle_height_mm 25")


def test_motor_shaft_too_short_for_a_pinion():
    d = nikon()
    d["drive"]["motor"]["shaft_length_mm"] = 6.0
    assert "0.5 mm short" in one(d, "drive.motor.shaft_length_mm 6", "leaves 2.5 mm")


def test_motors_too_close_in_azimuth():
    d = nikon()
    d["drive"]["y_motor_azimuth_deg"] = 30.0
    assert "30 degrees short" in one(d, "x_motor_azimuth_deg 0", "are 30 degrees apart")


def test_forced_module_out_of_bounds():
    d = nikon()
    d["drive"]["module_mm"] = 1.0
    one(d, "drive.module_mm 1 is below", "stage_knobs.x.diameter_mm 22")
    one(d, "drive.module_mm 1 is below", "upper (y) pinion's hub")
    d["drive"]["module_mm"] = 2.0
    msg = one(d, "drive.module_mm 2 needs")
    assert f"{2 * 25 + STRETCH + 1 - 40:.3f}".rstrip("0") + " mm short" in msg


def test_every_conflict_is_reported_at_once():
    d = nikon()
    d["print"]["wall_thickness_mm"] = 0.6
    d["fine_focus"]["clearance_radius_mm"] = 10.0
    assert len(conflicts(d)) >= 2


def test_sheet_errors_name_the_key(tmp_path):
    d = nikon()
    d["stage_knobs"]["x"]["diametre_mm"] = 3.0
    d["fine_focus"]["knob_diameter_mm"] = -1.0
    del d["camera"]["mount"]
    with pytest.raises(SheetError) as exc:
        parse_sheet(d, "x.toml")
    msg = str(exc.value)
    assert "stage_knobs.x.diametre_mm: unknown key" in msg
    assert "fine_focus.knob_diameter_mm: Input should be greater than 0" in msg
    assert "camera.mount: Field required" in msg
    d = nikon()
    d["camera"]["mount"] = "m42"
    with pytest.raises(SheetError, match="camera.mount"):
        parse_sheet(d)
    d = nikon()
    d["feet"][0]["x_mm"] = 300.0
    with pytest.raises(SheetError, match=r"feet\[0\] at \(300.0, -125.0\) is outside the base footprint"):
        parse_sheet(d)
    (tmp_path / "bad.toml").write_text("name = ")
    with pytest.raises(SheetError, match="not valid TOML"):
        load_sheet(tmp_path / "bad.toml")


def test_cli_refuses_an_impossible_sheet(tmp_path):
    text = example_sheets()["nikon-optiphot-66"].read_text().replace("diameter_mm = 22.0", "diameter_mm = 48.0")
    (tmp_path / "big.toml").write_text(text)
    res = CliRunner().invoke(app, ["cad", "build", str(tmp_path / "big.toml"), "--out", str(tmp_path / "out")])
    assert res.exit_code == 2
    assert "stage_knobs.x.diameter_mm 48" in res.output and "mm short" in res.output
    assert not (tmp_path / "out").exists()
    res = CliRunner().invoke(app, ["cad", "build", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o")])
    assert res.exit_code == 2 and "no such file" in res.output


def test_endstop_arm_below_the_table():
    d = nikon()
    d["z_endstop"]["trigger_z_mm"] = 15.0
    one(d, "z_endstop.trigger_z_mm 15", "below the table")


def test_no_standard_module_large_enough():
    d = nikon()
    d["stage_knobs"]["x"].update(diameter_mm=200.0, clearance_radius_mm=1000.0)
    one(d, "no standard module is large enough", "stage_knobs.x.diameter_mm 200")
