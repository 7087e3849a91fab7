"""The capture pipeline on the virtual microscope (locks, flat/dark references, white balance), the snapshot
job storing through it into the library, and the CLI (`retroscope snapshot`, `retroscope captures ...`)."""

from __future__ import annotations

import dataclasses
import errno
import json
from pathlib import Path

import numpy as np
import pytest
import tifffile
from typer.testing import CliRunner

from retroscope.acquisition import JobParamsError, JobRunner, JobState
from retroscope.acquisition.capture import CapturePipeline, ReferenceError, ReferenceStore
from retroscope.devices.protocols import CameraLockedError
from retroscope.sim.clock import VirtualClock
from retroscope.storage import CaptureLibrary, read_ome_tiff

BLANK_X = -(12500.0 + 2000.0)  # 2 mm beyond the reference specimen's edge: empty glass
T = 60.0


def corner_to_centre(img: np.ndarray) -> float:
    f = img.astype(np.float64).mean(axis=2)
    h, w = f.shape
    return f[: h // 10, : w // 10].mean() / f[2 * h // 5: 3 * h // 5, 2 * w // 5: 3 * w // 5].mean()


@pytest.fixture(scope="module")
def instrument():
    from retroscope.instrument import build_sim_instrument

    clock = VirtualClock()
    inst = build_sim_instrument(config=None, clock=clock, objective="4x")
    yield inst, clock
    inst.close()


@pytest.fixture
def sim(instrument):
    """The shared instrument restored to the reference settings after each test."""
    inst, clock = instrument
    yield inst, clock
    cam = inst.camera
    for owner in [cam.locked_by] if cam.locked_by else []:
        cam.unlock(owner)
    cam.set_mode("full")
    cam.set_settings(exposure_ms=10.0, gain=1.0, white_balance=(1.0, 1.0, 1.0))
    inst.illumination.set_level(1.0)


def place(inst, x: float, y: float) -> None:
    inst.sim.stage.place_um(x, y, inst.sim.truth_focus_z_um(x, y))


def pipeline(inst, tmp_path: Path, **kw) -> CapturePipeline:
    return CapturePipeline(inst.camera, objective="4x", references=ReferenceStore(tmp_path / "refs"),
                           illumination=inst.illumination, **kw)


# --- the pipeline -----------------------------------------------------------------------------------------


def test_without_references_the_frame_is_untouched(sim, tmp_path: Path):
    inst, _ = sim
    place(inst, 1000.0, -500.0)
    shot = pipeline(inst, tmp_path).snap()
    assert shot.image is shot.raw and shot.corrections == [] and shot.skipped == []
    assert shot.camera_meta()["exposure_ms"] == 10.0 and shot.mode == "full"


def test_flat_field_removes_the_vignetting(sim, tmp_path: Path):
    inst, _ = sim
    pipe = pipeline(inst, tmp_path)
    place(inst, BLANK_X, 0.0)
    ref = pipe.acquire_flat(frames=8)
    assert (tmp_path / "refs" / "4x" / "full" / "flat.npz").exists() and ref.frames == 8
    place(inst, BLANK_X, 3000.0)  # another empty field
    blank = pipe.snap()
    assert blank.corrections == ["flat"]
    assert corner_to_centre(blank.raw) < 0.85  # the reference optics lose 25 % in the corners
    assert corner_to_centre(blank.image) == pytest.approx(1.0, abs=0.02)
    # on tissue: corrected / noise-free transmittance is flat across the field, raw / truth is not
    place(inst, 1000.0, -500.0)
    shot = pipe.snap()
    truth = np.maximum(inst.sim.truth_render(1000.0, -500.0).astype(np.float64).mean(axis=2), 1.0)
    h, w = truth.shape

    def shading(img):
        r = img.astype(np.float64).mean(axis=2) / truth
        return np.median(r[: h // 6, : w // 6]) / np.median(r[2 * h // 5: 3 * h // 5, 2 * w // 5: 3 * w // 5])

    assert shading(shot.raw) < 0.88 and shading(shot.image) == pytest.approx(1.0, abs=0.03)


def test_white_balance_from_a_blank_field(sim, tmp_path: Path):
    inst, _ = sim
    pipe = pipeline(inst, tmp_path)
    place(inst, BLANK_X, 0.0)
    before = pipe.snap().raw[180:540, 320:960].reshape(-1, 3).mean(axis=0)
    assert before.max() / before.min() > 1.1  # the lamp is yellowish
    wb = pipe.balance_white(frames=4)
    assert inst.camera.settings.white_balance == pytest.approx(wb) and wb[0] == pytest.approx(1.0)
    after = pipe.snap().raw[180:540, 320:960].reshape(-1, 3).mean(axis=0)
    assert after.max() / after.min() == pytest.approx(1.0, abs=0.02)
    assert after.max() == pytest.approx(before.max(), rel=0.02)  # the brightest channel keeps its level


def test_dark_reference_and_when_it_is_skipped(sim, tmp_path: Path):
    inst, _ = sim
    pipe = pipeline(inst, tmp_path)
    place(inst, BLANK_X, 0.0)
    dark = pipe.acquire_dark(frames=4)
    assert dark.image.mean() < 2.0 and inst.illumination.level == 1.0  # lamp back on afterwards
    pipe.acquire_flat(frames=4)
    assert pipe.snap().corrections == ["dark", "flat"]
    inst.camera.set_settings(exposure_ms=8.0)
    shot = pipe.snap()
    assert shot.corrections == ["flat"]
    assert shot.skipped == ["dark: taken at 10 ms, gain 1; frame at 8 ms, gain 1"]
    inst.camera.set_mode("half")
    shot = pipe.snap()
    assert shot.corrections == [] and shot.skipped == []  # references are per camera mode: none for "half"
    store = pipe.references
    store.save(dataclasses.replace(store.load("flat", "4x", "full"), mode="half"))  # a flat of the wrong size
    assert "flat: taken at 1280x720, frame is 640x360" in pipe.snap().skipped
    assert pipeline(inst, tmp_path, correct=False).snap().corrections == []


def test_camera_lock_during_capture(sim, tmp_path: Path):
    inst, _ = sim
    pipe = pipeline(inst, tmp_path)
    with pipe.locked("job:a"):
        with pytest.raises(CameraLockedError):
            inst.camera.set_settings(gain=2.0)
        with pytest.raises(CameraLockedError):
            pipe.balance_white()
        with pytest.raises(CameraLockedError):
            with pipe.locked("job:b"):
                pass
        with pipe.locked("job:a"):  # nested: the inner one must not release the outer lock
            pass
        assert inst.camera.locked_by == "job:a"
        pipe.snap()
    assert inst.camera.locked_by is None


def test_reference_bad_input(sim, tmp_path: Path):
    inst, _ = sim
    pipe = pipeline(inst, tmp_path)
    with pytest.raises(ValueError, match=r"frames: must be an integer in \[1, 256\] \(got 0\)"):
        pipe.acquire_flat(frames=0)
    with pytest.raises(ValueError, match=r"frames: must be an integer in \[1, 256\] \(got 1000\)"):
        pipe.acquire_dark(frames=1000)
    inst.illumination.set_level(0.0)
    with pytest.raises(ReferenceError, match="flat: the field is dark"):
        pipe.acquire_flat(frames=1)
    with pytest.raises(ReferenceError, match="only letters, digits"):
        ReferenceStore(tmp_path).path("flat", "../4x", "full")
    assert not (tmp_path / "refs").exists()


# --- the snapshot job storing through the pipeline --------------------------------------------------------


def test_snapshot_job_stores_ome_tiff_and_catalog_row(sim, tmp_path: Path):
    inst, clock = sim
    place(inst, 1000.0, -500.0)
    lib_root = tmp_path / "lib"
    ReferenceStore(lib_root / "references")  # no references yet
    png = tmp_path / "snap.png"
    store = {"library": str(lib_root), "um_per_px": 2.0, "objective_na": 0.1,
             "position_um": {"x_um": 1000.0, "y_um": -500.0, "z_um": 4.0}, "tags": ["liver"],
             "slide": {"slide_id": "S-7", "stain": "H&E"}, "keep_raw": True, "name": "field A"}
    with JobRunner(inst, clock=clock) as runner:
        job = runner.submit("snapshot", {"out": str(png), "store": store})
        info = runner.wait(job, timeout_s=T)
    assert info.state is JobState.completed, info.error
    res = info.result
    assert res["path"] == str(png) and png.exists()  # the PNG path keeps working beside the store
    assert Path(res["ome_path"]).is_file() and Path(res["raw_path"]).is_file()
    assert inst.camera.locked_by is None  # the job's lock is gone with the job
    with CaptureLibrary(lib_root) as lib:
        rec = lib.get(res["capture_id"])
        assert rec.job_id == job and rec.tags == ["liver"] and rec.slide.slide_id == "S-7"
        assert (rec.x_um, rec.y_um, rec.z_um, rec.objective, rec.na, rec.magnification) == \
            (1000.0, -500.0, 4.0, "4x", 0.1, 4.0)
        assert (rec.width, rec.height) == (1280, 720) and rec.name == "field A"
    data, meta = read_ome_tiff(Path(res["ome_path"]))
    px = meta.ome.images[0].pixels
    assert px.physical_size_x == 2.0 and px.planes[0].position_x == 1000.0
    assert json.loads(meta.annotation("retroscope:workflow")["params"])["store"]["tags"] == ["liver"]


def test_snapshot_job_applies_references(sim, tmp_path: Path):
    inst, clock = sim
    lib_root = tmp_path / "lib"
    place(inst, BLANK_X, 0.0)
    CapturePipeline(inst.camera, objective="4x", references=ReferenceStore(lib_root / "references")).acquire_flat(4)
    place(inst, BLANK_X, 2000.0)
    with JobRunner(inst, clock=clock) as runner:
        info = runner.wait(runner.submit("snapshot", {"store": {"library": str(lib_root), "um_per_px": 2.0}}),
                           timeout_s=T)
        plain = runner.wait(runner.submit("snapshot", {"store": {"library": str(lib_root), "um_per_px": 2.0,
                                                                 "correct": False}}), timeout_s=T)
    assert info.result["corrections"] == ["flat"] and plain.result["corrections"] == []
    corrected, _ = read_ome_tiff(Path(info.result["ome_path"]))
    assert corner_to_centre(corrected[0]) == pytest.approx(1.0, abs=0.02)
    cam = json.loads(read_ome_tiff(Path(info.result["ome_path"]), pixels=False)[1]
                     .annotation("retroscope:camera")["corrections"])
    assert cam == ["flat"]


@pytest.mark.parametrize("store, message", [
    ({"um_per_px": 0}, "store.um_per_px: Input should be greater than 0"),
    ({}, "store.um_per_px: Field required"),
    ({"um_per_px": 1, "objective_na": 3}, "store.objective_na: Input should be less than or equal to 1.7"),
    ({"um_per_px": 1, "tags": [""]}, None),
    ({"um_per_px": 1, "colour": 1}, "store.colour: Extra inputs are not permitted"),
])
def test_snapshot_store_bad_params(sim, tmp_path: Path, store, message):
    inst, clock = sim
    with JobRunner(inst, clock=clock) as runner:
        if message is None:  # an empty tag gets past the params and fails in the catalog, storing nothing
            info = runner.wait(runner.submit("snapshot", {"store": {"library": str(tmp_path / "l"), **store}}),
                               timeout_s=T)
            assert info.state is JobState.failed and "a tag must not be empty" in info.error
            assert CaptureLibrary(tmp_path / "l").catalog.count() == 0
            return
        with pytest.raises(JobParamsError) as e:
            runner.submit("snapshot", {"store": store})
    assert message in str(e.value)


def test_snapshot_job_on_a_full_disk_fails_clearly_and_stores_nothing(sim, tmp_path: Path, monkeypatch):
    inst, clock = sim

    def full(self, *a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tifffile.TiffWriter, "write", full)  # the file-write boundary
    with JobRunner(inst, clock=clock) as runner:
        info = runner.wait(runner.submit("snapshot", {"store": {"library": str(tmp_path / "lib"), "um_per_px": 2,
                                                                "keep_raw": True}}), timeout_s=T)
    assert info.state is JobState.failed
    assert info.error.startswith("StorageFullError: disk full: ") and "MB free on" in info.error
    assert "nothing was stored" in info.error
    lib = CaptureLibrary(tmp_path / "lib")
    assert lib.catalog.count() == 0 and lib.last_reconcile.clean
    assert [p for p in (tmp_path / "lib" / "captures").rglob("*") if p.is_file()] == []


# --- the CLI ----------------------------------------------------------------------------------------------


def test_cli_snapshot_list_export(tmp_path: Path, monkeypatch):
    from retroscope.cli import app

    monkeypatch.setenv("RETROSCOPE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("RETROSCOPE_CONFIG_DIR", str(tmp_path / "config"))
    run = CliRunner().invoke
    r = run(app, ["captures", "reference", "--objective", "4x", "--frames", "4"])
    assert r.exit_code == 0, r.output
    assert "flat.npz" in r.output
    r = run(app, ["snapshot", "--x-um", "1000", "--y-um", "-500", "--tag", "liver", "--slide-id", "S-1",
                  "--stain", "H&E", "--keep-raw", "--json"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["corrections"] == ["flat"] and Path(res["ome_path"]).is_file() and Path(res["raw_path"]).is_file()
    assert str(tmp_path / "data" / "library") in res["ome_path"]
    # no calibrated profile: the stand description's nominal µm/px (17.4 µm pitch / (4 × 2.1 relay)), not the
    # simulator's true 2.0
    assert res["um_per_px"] == pytest.approx(17.4 / 8.4) and res["um_per_px_from"].startswith("nominal")
    r = run(app, ["captures", "list", "--json", "--tag", "liver"])
    assert r.exit_code == 0, r.output
    listed = json.loads(r.output)
    assert listed["total"] == 1 and listed["items"][0]["id"] == res["capture_id"]
    assert listed["items"][0]["slide"]["stain"] == "H&E" and listed["items"][0]["x_um"] == 1000.0
    r = run(app, ["captures", "list"])
    assert r.exit_code == 0 and "1 captures" in r.output
    r = run(app, ["captures", "export", "--qupath", str(tmp_path / "qp"), "--id", res["capture_id"][:8]])
    assert r.exit_code == 0, r.output
    project = json.loads((tmp_path / "qp" / "project.qpproj").read_text())
    assert [i["metadata"]["capture_id"] for i in project["images"]] == [res["capture_id"]]


def test_cli_snapshot_takes_the_pixel_size_from_the_calibrated_profile(tmp_path: Path, monkeypatch):
    from retroscope.cli import app
    from retroscope.motion.profiles import ObjectiveProfile, ProfileStore

    monkeypatch.setenv("RETROSCOPE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("RETROSCOPE_CONFIG_DIR", str(tmp_path / "config"))
    ProfileStore().save_objective(ObjectiveProfile(name="4x", magnification=4.0, na=0.1, um_per_px={"full": 1.987}))
    r = CliRunner().invoke(app, ["snapshot", "--json", "--no-correct"])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output.strip().splitlines()[-1])
    assert res["um_per_px"] == 1.987 and res["um_per_px_from"].startswith("profile")
    _, info = read_ome_tiff(Path(res["ome_path"]), pixels=False)
    assert info.ome.images[0].pixels.physical_size_x == 1.987


@pytest.mark.parametrize("args, message", [
    (["snapshot", "--objective", "7x"], "--objective: '7x' is not one of"),
    (["snapshot", "--x-um", "99999"], "x_um: 99999.0 is outside the travel"),
    (["snapshot", "--out", "a.jpg"], "--out: 'a.jpg' must end in .png"),
    (["captures", "list", "--sort", "colour"], "sort: 'colour' is not one of"),
    (["captures", "list", "--page-size", "0"], "page_size: must be an integer in [1, 1000]"),
    (["captures", "list", "--type", "photo"], "type: 'photo' is not one of"),
    (["captures", "list", "--since", "soon"], "since: 'soon' is not an ISO 8601 date"),
    (["captures", "export", "--qupath", "QP"], "selection: no captures match"),
    (["captures", "export", "--qupath", "QP", "--id", "abc"], "--id: 'abc' matches 0 captures"),
    (["captures", "reference", "--kind", "grey"], "--kind: 'grey' is not one of flat, dark"),
])
def test_cli_bad_input(tmp_path: Path, monkeypatch, args, message):
    from retroscope.cli import app

    monkeypatch.setenv("RETROSCOPE_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("RETROSCOPE_CONFIG_DIR", str(tmp_path / "config"))
    monkeypatch.chdir(tmp_path)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output
