"""OME-TIFF writing (retroscope.storage.ometiff): metadata round trip, stacks, pyramids, atomic writes,
a full disk, bad input; and Bio-Formats opening every file type with no OME-XML validation errors."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest
from shared_paths import shared_file
import tifffile
from pydantic import ValidationError

from retroscope.storage import (
    CaptureLibrary,
    ImageMeta,
    ObjectiveInfo,
    PlaneInfo,
    SlideInfo,
    StagePosition,
    StorageFullError,
    read_ome_tiff,
    write_ome_tiff,
)
from retroscope import atomic as atomic_module
from retroscope.storage.ometiff import NS_CAMERA, NS_SLIDE, NS_SOFTWARE, NS_WORKFLOW, software_version

REPO = Path(__file__).resolve().parents[1]


def rgb(h: int = 48, w: int = 64, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def meta(**kw) -> ImageMeta:
    base = dict(name="field 1", um_per_px=2.0, objective=ObjectiveInfo.from_name("4x", 0.10),
                acquired=datetime(2025, 3, 1, 12, 30, 15, tzinfo=timezone.utc), workflow="snapshot",
                workflow_params={"exposure_ms": 10, "nested": {"a": [1, 2]}},
                slide=SlideInfo(slide_id="S-042", stain="H&E", operator="ada", notes="left lobe <b>&</b>"),
                planes=[PlaneInfo(position=StagePosition(x_um=1234.5, y_um=-800.25, z_um=3.5), delta_t_s=0.0,
                                  exposure_ms=10.0)],
                camera={"exposure_ms": 10.0, "gain": 1.0, "white_balance": [1.0, 1.0, 1.0]})
    base.update(kw)
    return ImageMeta(**base)


def stack_meta(n: int, dz: float = 1.3) -> ImageMeta:
    return meta(name="stack", z_step_um=dz, workflow="stack",
                planes=[PlaneInfo(position=StagePosition(x_um=10.0, y_um=20.0, z_um=100.0 + i * dz),
                                  delta_t_s=i * 0.1) for i in range(n)])


# --- metadata and pixels --------------------------------------------------------------------------------


def test_snapshot_round_trip(tmp_path: Path):
    img = rgb()
    p = write_ome_tiff(tmp_path / "a.ome.tif", img, meta())
    data, info = read_ome_tiff(p)
    assert data.shape == (1, 48, 64, 3) and np.array_equal(data[0], img)
    image = info.ome.images[0]
    px = image.pixels
    assert (px.physical_size_x, px.physical_size_y) == (2.0, 2.0)
    assert px.physical_size_x_unit.value == "µm"
    assert (px.size_x, px.size_y, px.size_z, px.size_c) == (64, 48, 1, 3)
    assert px.channels[0].samples_per_pixel == 3
    plane = px.planes[0]
    assert (plane.position_x, plane.position_y, plane.position_z) == (1234.5, -800.25, 3.5)
    assert plane.position_x_unit.value == plane.position_z_unit.value == "µm"
    assert plane.exposure_time == 10.0 and plane.exposure_time_unit.value == "ms"
    obj = info.ome.instruments[0].objectives[0]
    assert (obj.model, obj.nominal_magnification, obj.lens_na) == ("4x", 4.0, 0.10)
    assert image.objective_settings.id == obj.id
    assert image.acquisition_date.replace(tzinfo=timezone.utc) == datetime(2025, 3, 1, 12, 30, 15,
                                                                            tzinfo=timezone.utc)
    assert image.name == "field 1" and image.description == "left lobe <b>&</b>"
    assert info.ome.creator == f"RetroScope {software_version()}"
    assert info.annotation(NS_SLIDE) == {"slide_id": "S-042", "stain": "H&E", "operator": "ada",
                                         "notes": "left lobe <b>&</b>"}
    wf = info.annotation(NS_WORKFLOW)
    assert wf["workflow"] == "snapshot"
    assert json.loads(wf["params"]) == {"exposure_ms": 10, "nested": {"a": [1, 2]}}
    assert json.loads(info.annotation(NS_CAMERA)["gain"]) == 1.0
    assert info.annotation(NS_SOFTWARE)["version"] == software_version()
    with tifffile.TiffFile(p) as tif:  # RGB samples interleaved in the file (chunky), one IFD
        page = tif.pages[0]
        assert page.photometric == tifffile.PHOTOMETRIC.RGB
        assert page.planarconfig == tifffile.PLANARCONFIG.CONTIG
        assert len(tif.pages) == 1


def test_stack_has_z_spacing_and_positions_per_plane(tmp_path: Path):
    planes = np.stack([rgb(seed=i) for i in range(5)])
    p = write_ome_tiff(tmp_path / "s.ome.tif", planes, stack_meta(5))
    data, info = read_ome_tiff(p)
    assert np.array_equal(data, planes)
    px = info.ome.images[0].pixels
    assert px.size_z == 5 and px.physical_size_z == 1.3
    assert [pl.the_z for pl in px.planes] == [0, 1, 2, 3, 4]
    assert [pl.position_z for pl in px.planes] == pytest.approx([100.0 + i * 1.3 for i in range(5)])
    assert [pl.delta_t for pl in px.planes] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert px.tiff_data_blocks[0].plane_count == 5


def test_pyramid_levels_are_tiled_halvings(tmp_path: Path):
    img = rgb(1100, 700)
    p = write_ome_tiff(tmp_path / "p.ome.tif", img, meta(), pyramid=True, tile=256)
    data, info = read_ome_tiff(p)
    assert np.array_equal(data[0], img)
    with tifffile.TiffFile(p) as tif:
        levels = tif.series[0].levels
        assert [lv.shape[:2] for lv in levels] == [(1100, 700), (550, 350), (275, 175), (138, 88)]  # to one tile
        assert tif.pages[0].is_tiled and tif.pages[0].tilewidth == 256
        assert len(tif.pages) == 1  # sub-resolutions live in SubIFDs, not as extra images
    assert info.levels == 4


def test_pyramid_auto_only_for_big_images(tmp_path: Path, monkeypatch):
    from retroscope.storage import ometiff

    monkeypatch.setattr(ometiff, "PYRAMID_AUTO_PX", 600)
    write_ome_tiff(tmp_path / "small.ome.tif", rgb(100, 100), meta(), pyramid=None)
    write_ome_tiff(tmp_path / "big.ome.tif", rgb(700, 300), meta(), pyramid=None)
    assert read_ome_tiff(tmp_path / "small.ome.tif", pixels=False)[1].levels == 1
    assert read_ome_tiff(tmp_path / "big.ome.tif", pixels=False)[1].levels == 2


# --- bad input --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("data, message", [
    (np.zeros((8, 8, 3), np.uint16), "image: must be RGB uint8"),
    (np.zeros((8, 8), np.uint8), "image: must be"),
    (np.zeros((8, 8, 4), np.uint8), "image: must be"),
    (np.zeros((0, 8, 8, 3), np.uint8), r"planes: must be between 1 and 100000 \(got 0\)"),
])
def test_bad_image_is_refused_before_writing(tmp_path: Path, data, message):
    with pytest.raises(ValueError, match=message):
        write_ome_tiff(tmp_path / "x.ome.tif", data, meta())
    assert list(tmp_path.iterdir()) == []


def test_plane_metadata_must_match_the_planes(tmp_path: Path):
    with pytest.raises(ValueError, match="planes: metadata for 5 planes but the image has 3"):
        write_ome_tiff(tmp_path / "x.ome.tif", np.stack([rgb()] * 3), stack_meta(5))
    with pytest.raises(ValueError, match="tile: must be a multiple of 16"):
        write_ome_tiff(tmp_path / "x.ome.tif", rgb(), meta(), pyramid=True, tile=100)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("field, value", [("um_per_px", 0.0), ("um_per_px", -1.0), ("z_step_um", 0.0),
                                          ("name", "")])
def test_bad_metadata_names_the_field(field, value):
    with pytest.raises(ValidationError) as e:
        meta(**{field: value})
    assert field in str(e.value)


def test_bad_objective_and_position_name_the_field():
    with pytest.raises(ValidationError, match="na"):
        ObjectiveInfo(name="40x", na=2.5)
    with pytest.raises(ValidationError, match="x_um"):
        StagePosition(x_um=float("nan"), y_um=0.0)
    assert ObjectiveInfo.from_name("40x").magnification == 40.0
    assert ObjectiveInfo.from_name("plan apo").magnification is None


# --- atomic writes and a full disk ------------------------------------------------------------------------


def test_failed_write_leaves_the_old_file_and_no_temp(tmp_path: Path, monkeypatch):
    target = tmp_path / "a.ome.tif"
    write_ome_tiff(target, rgb(seed=1), meta())
    before = target.read_bytes()

    def boom(src, dst):
        raise OSError(errno.EIO, "I/O error")

    monkeypatch.setattr(atomic_module.os, "replace", boom)
    with pytest.raises(OSError, match="I/O error"):
        write_ome_tiff(target, rgb(seed=2), meta())
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.ome.tif"]


def test_disk_full_injected_at_the_write_call(tmp_path: Path, monkeypatch):
    """ENOSPC raised by the file write itself (what a full disk does), independent of root/tmpfs."""
    lib = CaptureLibrary(tmp_path / "lib")
    real_write = tifffile.TiffWriter.write

    def full(self, *a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tifffile.TiffWriter, "write", full)
    with pytest.raises(StorageFullError, match="disk full: .* MB free on .*not stored; nothing was stored"):
        lib.save_snapshot(rgb(), um_per_px=2.0, raw=rgb(seed=3))
    assert lib.catalog.count() == 0
    assert [p for p in (tmp_path / "lib" / "captures").rglob("*") if p.is_file()] == []
    monkeypatch.setattr(tifffile.TiffWriter, "write", real_write)
    assert lib.save_snapshot(rgb(), um_per_px=2.0).status == "ok"  # the library still works
    lib.close()


@pytest.fixture
def tiny_fs(tmp_path: Path):
    """A real 2 MiB tmpfs (needs root and mount rights; skipped with the reason otherwise)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a real tiny file system needs root and mount(8); the injected ENOSPC test covers the logic")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True,
                       text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}); the injected ENOSPC test covers the logic")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_disk_full_on_a_real_tiny_file_system(tiny_fs: Path):
    lib = CaptureLibrary(tiny_fs / "lib")
    small = lib.save_snapshot(rgb(32, 32), um_per_px=2.0, tags=["fits"])
    noise = rgb(720, 1280, seed=5)  # incompressible: ~2.7 MB does not fit in 2 MiB
    with pytest.raises(StorageFullError) as e:
        lib.save_snapshot(noise, um_per_px=2.0, tags=["too big"])
    assert e.value.errno == errno.ENOSPC
    assert "disk full" in str(e.value) and "MB free" in str(e.value)
    assert lib.catalog.ids() == [small.id]
    files = sorted(p.name for p in (tiny_fs / "lib" / "captures").rglob("*") if p.is_file())
    assert files == [Path(small.path).name]  # no temp file, no partial file
    lib.close()
    again = CaptureLibrary(tiny_fs / "lib")
    assert again.last_reconcile.clean and again.catalog.ids() == [small.id]
    again.close()


# --- Bio-Formats ------------------------------------------------------------------------------------------


def bioformats_tool() -> Path | None:
    return shared_file("tools", "bioformats-info")


@pytest.fixture(scope="module")
def bioformats(tmp_path_factory):
    """Every file type we write, each opened by Bio-Formats once (JVMs in parallel after the first)."""
    tool = bioformats_tool()
    if tool is None:
        pytest.skip("../shared/tools/bioformats-info is not there (set RETROSCOPE_SHARED_DIR)")
    if shutil.which("java") is None:
        pytest.fail("java is not installed: `make test` installs default-jre-headless; or apt-get install it")
    folder = tmp_path_factory.mktemp("bioformats")
    files = {
        "snapshot": write_ome_tiff(folder / "snapshot.ome.tif", rgb(720, 1280), meta()),
        "stack": write_ome_tiff(folder / "stack.ome.tif", np.stack([rgb(120, 160, i) for i in range(4)]),
                                stack_meta(4)),
        "pyramid": write_ome_tiff(folder / "pyramid.ome.tif", rgb(1500, 1100), meta(name="mosaic"),
                                  pyramid=True, tile=256),
        "pyramid_stack": write_ome_tiff(folder / "pyramid_stack.ome.tif",
                                        np.stack([rgb(300, 400, i) for i in range(3)]), stack_meta(3),
                                        pyramid=True, tile=128),
    }
    lib = CaptureLibrary(folder / "lib")
    rec = lib.save_stack(np.stack([rgb(100, 120, i) for i in range(3)]),
                         [StagePosition(x_um=5.0, y_um=6.0, z_um=z) for z in (0.0, 0.4, 0.8)], um_per_px=0.2,
                         objective=ObjectiveInfo.from_name("40x", 0.65), fused=rgb(100, 120, 9), tags=["t"])
    files["library_fused"] = lib.abspath(rec.path)
    files["library_planes"] = lib.abspath(next(f.path for f in rec.files if f.role == "planes"))
    lib.close()

    def run(path: Path) -> tuple[int, str]:
        r = subprocess.run([str(tool), str(path), "-noflat"], capture_output=True, text=True, timeout=300)
        return r.returncode, r.stdout + r.stderr

    names = list(files)
    out = {names[0]: run(files[names[0]])}  # first alone: it may fetch and cache the Bio-Formats jar
    with ThreadPoolExecutor(max_workers=3) as pool:
        for name, res in zip(names[1:], pool.map(run, [files[n] for n in names[1:]])):
            out[name] = res
    return out


@pytest.mark.parametrize("kind", ["snapshot", "stack", "pyramid", "pyramid_stack", "library_fused",
                                  "library_planes"])
def test_bioformats_opens_with_no_validation_errors(bioformats, kind):
    rc, text = bioformats[kind]
    assert "No validation errors found" in text, text[-3000:]
    assert rc == 0, text[-3000:]
    assert "RGB = true (3)" in text
    assert 'PhysicalSizeX="' in text and 'PhysicalSizeXUnit="µm"' in text
    assert 'PositionXUnit="µm"' in text and "LensNA=" in text


def test_bioformats_sees_stacks_and_pyramids(bioformats):
    assert "SizeZ = 4" in bioformats["stack"][1] and 'PhysicalSizeZ="1.3"' in bioformats["stack"][1]
    assert "Resolutions = 4" in bioformats["pyramid"][1]  # 1500 → 750 → 375 → 188 with 256 px tiles
    assert "Resolutions = 3" in bioformats["pyramid_stack"][1] and "SizeZ = 3" in bioformats["pyramid_stack"][1]
    assert "SizeZ = 3" in bioformats["library_planes"][1]


def test_mp4_frames_keep_their_slots_so_a_video_plays_its_real_duration(tmp_path):
    """A recorder that fell behind leaves slots empty: 6 frames in 10 slots of 0.1 s play for 1.0 s, each at its
    own time (they used to play back to back: 0.6 s)."""
    from retroscope.storage.video import Mp4Writer, probe_mp4

    w = Mp4Writer(tmp_path / "v.mp4", 64, 48, 10)
    for slot in (0, 1, 2, 5, 6, 9):
        w.write(np.full((48, 64, 3), slot * 20, np.uint8), slot=slot)
    with pytest.raises(ValueError, match="forward in time"):
        w.write(np.zeros((48, 64, 3), np.uint8), slot=3)
    w.close()
    info = probe_mp4(tmp_path / "v.mp4")
    assert info["frames"] == 6 and info["fps"] == 10
    assert info["duration_s"] == pytest.approx(1.0, abs=1e-6)
    # and the container's own duration, what a browser's <video> shows: the MP4 times samples by their
    # durations (each frame's up to the next one's slot), not by their pts (it said 0.6 s with the pts right)
    import av

    with av.open(str(tmp_path / "v.mp4")) as c:
        assert c.duration / 1e6 == pytest.approx(1.0, abs=1e-3)
        s = c.streams.video[0]
        assert [round(float(p.pts * s.time_base), 3) for p in c.demux(s) if p.pts is not None] == \
            [0.0, 0.1, 0.2, 0.5, 0.6, 0.9]
