"""retroscope cad build: both example sheets become parts, reports and pictures; the parts follow the sheet
(measured on the written files); the solid checks catch what they are meant to catch.

The builds are slow (OpenCascade booleans), so each is done once per module.
"""

from __future__ import annotations

import json
import math
import tomllib
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from retroscope.cad import checks as ck
from retroscope.cad import example_sheets
from retroscope.cad.build import build
from retroscope.cad.geometry import derive
from retroscope.cad.microscope import hardware_items, microscope_items
from retroscope.cad.parts import build_parts
from retroscope.cad.sheet import parse_sheet
from retroscope.cli import app

PART_KEYS = {"focus-shaft-coupler", "focus-motor-bracket", "z-endstop-bracket", "x-knob-sleeve-gear",
             "y-knob-sleeve-gear", "x-motor-pinion", "y-motor-pinion", "xy-gearbox-bracket", "feet-mounting-bracket",
             "camera-adapter-tube"}


def sheet_dict(name: str) -> dict:
    return tomllib.loads(example_sheets()[name].read_text())


@pytest.fixture(scope="module")
def nikon_cli(tmp_path_factory):
    """The Nikon example through the command line, pictures and all."""
    out = tmp_path_factory.mktemp("nikon")
    res = CliRunner().invoke(app, ["cad", "build", str(example_sheets()["nikon-optiphot-66"]), "--out", str(out)])
    return res, out


@pytest.fixture(scope="module")
def ch2(tmp_path_factory):
    return build(example_sheets()["olympus-ch2"], tmp_path_factory.mktemp("ch2"), pictures=False)


@pytest.fixture(scope="module")
def nikon_bigger_knobs(tmp_path_factory):
    """The Nikon sheet with a larger X knob and fine-focus knob (and room for them)."""
    d = sheet_dict("nikon-optiphot-66")
    d["stage_knobs"]["x"]["diameter_mm"] = 26.0
    d["fine_focus"]["knob_diameter_mm"] = 31.0
    return build(parse_sheet(d), tmp_path_factory.mktemp("bigger"), pictures=False)


def test_cli_builds_the_nikon_example(nikon_cli):
    res, out = nikon_cli
    assert res.exit_code == 0, res.output
    assert "checks: " in res.output and " 0 failed" in res.output
    for key in PART_KEYS:
        for ext in ("stl", "3mf", "step", "png"):
            assert (out / f"{key}.{ext}").stat().st_size > 1000, f"{key}.{ext}"
    for pic in ("assembly.png", "assembly-xy-drive.png", "assembly-focus-drive.png"):
        assert (out / pic).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads((out / "report.json").read_text())
    assert report["ok"] and report["checks_failed"] == 0
    names = {c["name"] for c in report["checks"]}
    assert names == {"closed manifold solid", "wall thickness", "bore uses the sheet's clearance",
                     "gear mesh without interference", "no interference"}
    md = (out / "report.md").read_text()
    for words in ("centre distance", "µm/step", "Bill of materials", "28BYJ-48", "Sangaboard", "Print settings"):
        assert words in md


def _read_3mf(path: Path) -> trimesh.Trimesh:
    """The mesh of a 3MF file, read with the standard library's XML parser (3MF core spec, one object)."""
    import xml.etree.ElementTree as ET

    ns = {"m": "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"}
    with zipfile.ZipFile(path) as z:
        root = ET.fromstring(z.read("3D/3dmodel.model"))
    v = [(float(e.get("x")), float(e.get("y")), float(e.get("z"))) for e in root.iterfind(".//m:vertex", ns)]
    t = [(int(e.get("v1")), int(e.get("v2")), int(e.get("v3"))) for e in root.iterfind(".//m:triangle", ns)]
    return trimesh.Trimesh(np.array(v), np.array(t))


def test_written_files_are_what_slicers_and_cad_read(nikon_cli):
    _, out = nikon_cli
    from build123d import import_step

    for key in PART_KEYS:
        mesh = trimesh.load_mesh(str(out / f"{key}.stl"))
        assert mesh.is_watertight and mesh.volume > 0
        with zipfile.ZipFile(out / f"{key}.3mf") as z:
            model = z.read("3D/3dmodel.model").decode()
        assert 'unit="millimeter"' in model and "<triangle " in model
        three = _read_3mf(out / f"{key}.3mf")
        assert three.is_watertight and three.volume == pytest.approx(mesh.volume, rel=0.01)
        solid = import_step(str(out / f"{key}.step"))
        assert solid.is_valid and len(solid.solids()) == 1
        assert solid.volume == pytest.approx(mesh.volume, rel=0.01)
        # On the bed: nothing below z = 0, something at z = 0.
        assert mesh.bounds[0][2] == pytest.approx(0, abs=1e-6)


def test_nikon_derived_figures_follow_the_gear_and_motor_math(nikon_cli):
    _, out = nikon_cli
    rep = json.loads((out / "report.json").read_text())
    d = rep["derived"]
    sheet = rep["sheet_values"]
    steps = sheet["drive"]["motor"]["steps_per_revolution"]
    for axis in ("x", "y"):
        ax = d["axes"][axis]
        m = ax["module_mm"]
        assert ax["pinion"]["pitch_diameter_mm"] == pytest.approx(12 * m)
        assert ax["sleeve_gear"]["pitch_diameter_mm"] == pytest.approx(24 * m)
        assert ax["centre_distance_mm"] == pytest.approx(18 * m + 0.15 / (2 * math.tan(math.radians(20))), abs=1e-4)
        travel = sheet["stage_knobs"][axis]["travel_per_turn_mm"]
        assert ax["um_per_step"] == pytest.approx(travel * 1000 / (steps * 2), abs=1e-4)
    # The sheet's knob travels were taken from the paper's calibration: the figures come back.
    assert d["axes"]["x"]["um_per_step"] == pytest.approx(2.223, abs=0.005)
    assert d["axes"]["y"]["um_per_step"] == pytest.approx(3.136, abs=0.005)
    # Module 1.25 is the smallest ISO 54 module whose sleeve root clears the 22 mm X knob with 2 mm walls.
    assert d["gear_module"]["module_mm"] == 1.25
    assert (22.15 + 4) / 21.5 > 1.0 and (22.15 + 4) / 21.5 <= 1.25


def test_second_body_builds_and_passes_its_checks(ch2):
    assert ch2.ok, [c for c in ch2.report["checks"] if not c["passed"]]
    d = ch2.report["derived"]
    # 15:30 teeth on smaller knobs: the printable minimum module (2 x 0.4 mm nozzle) is the binding bound.
    assert d["gear_module"]["module_mm"] == 0.8
    assert d["axes"]["x"]["pinion"]["teeth"] == 15 and d["axes"]["x"]["sleeve_gear"]["teeth"] == 30
    assert ch2.report["derived"]["camera"]["flange_focal_distance_mm"] == 55.0


def _loop_diameters(stl: Path, axis: int, at: float) -> list[float]:
    """Diameters of the closed loops where a plane across `axis` at `at` cuts the mesh (a least-squares
    circle through each loop's points), smallest first: the bore. The mesh's facets cut chords at most the
    STL tolerance (0.01 mm) inside the true surface."""
    mesh = trimesh.load_mesh(str(stl))
    normal = np.zeros(3)
    normal[axis] = 1
    origin = np.zeros(3)
    origin[axis] = at
    planar, _ = mesh.section(plane_origin=origin, plane_normal=normal).to_2D()
    out = []
    for p in planar.discrete:
        a = np.column_stack([2 * p[:, 0], 2 * p[:, 1], np.ones(len(p))])
        cx, cy, c = np.linalg.lstsq(a, (p**2).sum(axis=1), rcond=None)[0]
        out.append(2 * math.sqrt(c + cx**2 + cy**2))
    return sorted(out)


def _tip_diameter(stl: Path) -> float:
    b = trimesh.load_mesh(str(stl)).bounds
    return float(max(b[1][0] - b[0][0], b[1][1] - b[0][1]))


def test_a_bigger_knob_changes_the_parts_measured_on_the_files(nikon_cli, nikon_bigger_knobs):
    _, base_out = nikon_cli
    big_out = nikon_bigger_knobs.out_dir
    sleeve = "x-knob-sleeve-gear.stl"
    h0 = trimesh.load_mesh(str(base_out / sleeve)).bounds[1][2]
    holes_before = _loop_diameters(base_out / sleeve, 2, h0 / 2)
    holes_after = _loop_diameters(big_out / sleeve, 2, h0 / 2)
    assert holes_before[0] == pytest.approx(22 + 0.15, abs=0.02)
    assert holes_after[0] == pytest.approx(26 + 0.15, abs=0.02)
    # A 26 mm knob needs module 1.5 under 24 teeth: the teeth grow (tip diameter 26 x 1.5 = 39 mm).
    assert _tip_diameter(base_out / sleeve) == pytest.approx(32.5, abs=0.2)
    assert _tip_diameter(big_out / sleeve) == pytest.approx(39.0, abs=0.2)
    # The coupler prints standing on its shaft end, so its knob bore is a hole in a horizontal section.
    c = "focus-shaft-coupler.stl"
    top = trimesh.load_mesh(str(big_out / c)).bounds[1][2]
    assert _loop_diameters(base_out / c, 2, trimesh.load_mesh(str(base_out / c)).bounds[1][2] - 4)[0] == \
        pytest.approx(28 + 0.4, abs=0.02)
    assert _loop_diameters(big_out / c, 2, top - 4)[0] == pytest.approx(31 + 0.4, abs=0.02)
    # The pinion meshing with the bigger gear sits further out: measured on the STEP of the gearbox bracket.
    big = nikon_bigger_knobs.report["derived"]["axes"]["x"]
    assert big["centre_distance_mm"] == pytest.approx(18 * 1.5 + 0.15 / (2 * math.tan(math.radians(20))), abs=1e-4)
    assert nikon_bigger_knobs.ok


def test_measurements_read_the_solids_not_the_sheet(nikon_bigger_knobs):
    """A bore check against another sheet's clearances fails: it measures the solid."""
    part = next(p for p in nikon_bigger_knobs.parts if p.key == "x-knob-sleeve-gear")
    from build123d import import_step

    solid = import_step(str(nikon_bigger_knobs.out_dir / "x-knob-sleeve-gear.step"))
    good = ck.check_bores(part, solid)
    assert all(c.passed for c in good) and good[0].figures["measured_mm"] == pytest.approx(26.15, abs=1e-3)
    from dataclasses import replace

    wrong = replace(part, bores=[replace(b, clearance_mm=0.3) for b in part.bores])
    bad = ck.check_bores(wrong, solid)
    assert not bad[0].passed and "expected 26 + print.press_fit_clearance_mm 0.3" in bad[0].message
    # Wall under the tooth roots: root radius (1.5 x 21.5 / 2) less the bore radius.
    walls = ck.check_walls(part, solid)
    assert walls[0].figures["measured_mm"] == pytest.approx(1.5 * 21.5 / 2 - 26.15 / 2, abs=1e-3)
    thick = replace(part, walls=[replace(w, min_mm=3.5) for w in part.walls])
    assert not ck.check_walls(thick, solid)[0].passed


def test_manifold_check_rejects_an_open_or_split_mesh(tmp_path, nikon_bigger_knobs):
    part = next(p for p in nikon_bigger_knobs.parts if p.key == "y-motor-pinion")
    from build123d import import_step

    solid = import_step(str(nikon_bigger_knobs.out_dir / "y-motor-pinion.step"))
    assert ck.check_manifold(part, nikon_bigger_knobs.out_dir / "y-motor-pinion.stl", solid).passed
    mesh = trimesh.load_mesh(str(nikon_bigger_knobs.out_dir / "y-motor-pinion.stl"))
    open_mesh = mesh.copy()
    open_mesh.update_faces(np.arange(len(mesh.faces)) > 5)  # a hole in the skin
    open_mesh.export(tmp_path / "open.stl")
    c = ck.check_manifold(part, tmp_path / "open.stl", solid)
    assert not c.passed and c.figures["watertight"] is False
    two = trimesh.util.concatenate([mesh, mesh.copy().apply_translation((50, 0, 0))])
    two.export(tmp_path / "two.stl")
    c = ck.check_manifold(part, tmp_path / "two.stl", solid)
    assert not c.passed and c.figures["mesh_bodies"] == 2


def test_gear_check_sees_interference_when_pushed_closer(nikon_bigger_knobs):
    r = nikon_bigger_knobs
    mesh = [c for c in r.report["checks"] if c["name"] == "gear mesh without interference"]
    assert len(mesh) == 2 and all(c["passed"] for c in mesh)
    for c in mesh:  # free at the centre distance through a pitch; cutting into each other 0.25 module closer
        assert c["figures"]["max_overlap_mm3"] < ck.VOLUME_TOL_MM3 < 1.0 < c["figures"]["overlap_0.25_module_closer_mm3"]
        assert 1.2 < c["figures"]["contact_ratio"] < 2
    # Pushed in by the backlash stretch alone (to the standard centre distance) the flanks only touch.
    parts = {p.key: p for p in r.parts}
    sheet = parse_sheet(r.report["sheet_values"])
    ax = r.derived.axes["x"]
    stretch = ax.centre_distance_mm - ax.standard_centre_distance_mm
    at_standard = ck._mesh_volumes(sheet, r.derived, parts["x-knob-sleeve-gear"], parts["x-motor-pinion"], "x",
                                   stretch, 1)
    assert at_standard[0] < 1.0 < mesh[0]["figures"]["overlap_0.25_module_closer_mm3"]


def test_interference_found_only_where_the_stage_travel_takes_the_gearbox():
    """Knob block riding with y, moved back so that at the back of its travel the X motor runs into the
    focus motor bracket: clear at mid-travel, caught at +y."""
    d = sheet_dict("nikon-optiphot-66")
    d["stage_knobs"].update(axis_y_mm=35.0, moves_with_x=False, moves_with_y=True)
    d["stage"]["travel_y_mm"] = 60.0
    d["stage"]["centre_y_mm"] = -40.0
    sheet = parse_sheet(d)
    der = derive(sheet)
    parts = build_parts(sheet, der)
    bodies = ck.bodies_for_checks(parts, hardware_items(sheet, der), microscope_items(sheet))
    checks, summary = ck.check_interference(sheet, bodies)
    failed = [c for c in checks if not c.passed]
    assert failed, checks[0].message
    assert any("focus-motor-bracket" in c.subject for c in failed)
    assert all(c.figures["stage_offset_mm"][1] > 0 for c in failed), [c.message for c in failed]
    assert "intersects" in failed[0].message and "mm3 with the stage at" in failed[0].message


def test_a_switch_above_the_stage_underside_is_caught():
    d = sheet_dict("nikon-optiphot-66")
    d["z_endstop"]["trigger_z_mm"] = 155.0  # above the stage's underside (150)
    sheet = parse_sheet(d)
    der = derive(sheet)
    checks, _ = ck.check_interference(sheet, ck.bodies_for_checks([], hardware_items(sheet, der),
                                                                  microscope_items(sheet)))
    failed = [c.subject for c in checks if not c.passed]
    assert failed == ["z-endstop-switch / stage"]


def test_shipped_examples_are_package_data():
    names = set(example_sheets())
    assert {"nikon-optiphot-66", "olympus-ch2"} <= names
    res = CliRunner().invoke(app, ["cad", "examples"])
    assert res.exit_code == 0 and "olympus-ch2" in res.output


def test_docs_describe_every_sheet_field():
    from retroscope.cad import sheet as sh

    doc = (Path(__file__).parent.parent / "docs" / "cad.md").read_text()
    models = [sh.Sheet, sh.Base, sh.Foot, sh.Stand, sh.FineFocus, sh.Stage, sh.StageKnobs, sh.Knob, sh.Camera,
              sh.Drive, sh.Motor, sh.ZEndstop, sh.Print]
    missing = [f"{m.__name__}.{f}" for m in models for f in m.model_fields if f"`{f}`" not in doc]
    assert not missing, missing

