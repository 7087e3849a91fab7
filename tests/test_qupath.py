"""QuPath project export: project.qpproj structure, image URIs, names and metadata, copy mode, bad input."""

from __future__ import annotations

import json
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest

from retroscope.storage import CaptureLibrary, ExportError, ObjectiveInfo, SlideInfo, StagePosition
from retroscope.storage.qupath import BIOFORMATS_BUILDER


def rgb(seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (40, 60, 3), dtype=np.uint8)


def uri_path(uri: str) -> Path:
    u = urlparse(uri)
    assert u.scheme == "file"
    return Path(unquote(u.path))


@pytest.fixture
def lib(tmp_path: Path):
    lib = CaptureLibrary(tmp_path / "my library")  # a space: URIs must be encoded
    lib.save_snapshot(rgb(1), um_per_px=2.0, name="liver 1", position=StagePosition(x_um=100.0, y_um=-50.0, z_um=2.0),
                      objective=ObjectiveInfo.from_name("4x", 0.1), tags=["liver", "hne"], raw=rgb(2),
                      slide=SlideInfo(slide_id="S-1", stain="H&E", operator="ada", notes="left lobe"))
    lib.save_stack(np.stack([rgb(i) for i in range(3)]), [StagePosition(x_um=1, y_um=2, z_um=z) for z in (0, 1, 2)],
                   um_per_px=0.2, name="nucleus stack", fused=rgb(7), tags=["liver"])
    lib.save_snapshot(rgb(3), um_per_px=2.0, name="kidney", tags=["kidney"])
    yield lib
    lib.close()


def test_export_a_selection(lib: CaptureLibrary, tmp_path: Path):
    ids = [r.id for r in lib.query(tags=["liver"], sort="created").items]
    project_file = lib.export_qupath(tmp_path / "qp", ids)
    assert project_file == tmp_path / "qp" / "project.qpproj"
    project = json.loads(project_file.read_text("utf-8"))
    assert {"version", "createTimestamp", "modifyTimestamp", "uri", "lastID", "images"} <= set(project)
    assert uri_path(project["uri"]) == project_file
    images = project["images"]
    assert [i["imageName"] for i in images] == ["liver 1", "nucleus stack (planes)", "nucleus stack"]
    assert [i["entryID"] for i in images] == [1, 2, 3] and project["lastID"] == 3
    assert len({i["randomizedName"] for i in images}) == 3
    for entry in images:
        sb = entry["serverBuilder"]
        assert sb["builderType"] == "uri" and sb["providerClassName"] == BIOFORMATS_BUILDER
        assert sb["args"] == ["--series", "0"]
        assert "%20" in sb["uri"] and uri_path(sb["uri"]).is_file()
        assert all(isinstance(v, str) for v in entry["metadata"].values())  # QuPath keeps string → string
    first = images[0]
    assert first["description"] == "left lobe"
    md = first["metadata"]
    assert md["slide_id"] == "S-1" and md["stain"] == "H&E" and md["operator"] == "ada"
    assert md["objective"] == "4x" and md["um_per_px"] == "2.0" and md["x_um"] == "100.0"
    assert md["tags"] == "liver, hne" and md["type"] == "snapshot" and md["capture_id"] == ids[0]
    assert images[1]["metadata"]["role"] == "planes" and images[2]["metadata"]["role"] == "main"
    assert not any("(raw)" in i["imageName"] for i in images)  # raw frames only when asked


def test_export_copy_and_raw(lib: CaptureLibrary, tmp_path: Path):
    rec = lib.query(text="liver 1").items[0]
    project_file = lib.export_qupath(tmp_path / "travel", [rec.id], copy=True, include_raw=True)
    images = json.loads(project_file.read_text())["images"]
    assert [i["imageName"] for i in images] == ["liver 1 (raw)", "liver 1"]
    for i in images:
        p = uri_path(i["serverBuilder"]["uri"])
        assert p.parent == tmp_path / "travel" / "images" and p.is_file()
    assert (tmp_path / "travel" / "images" / Path(rec.path).name).read_bytes() == lib.abspath(rec.path).read_bytes()


def test_export_all_with_progress(lib: CaptureLibrary, tmp_path: Path):
    seen = []
    lib.export_qupath(tmp_path / "all", progress=lambda i, n: seen.append((i, n)))
    assert seen[-1][0] == seen[-1][1] and [s[0] for s in seen] == sorted(s[0] for s in seen)


def test_export_refuses_bad_targets(lib: CaptureLibrary, tmp_path: Path):
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "something").write_text("x")
    with pytest.raises(ExportError, match="must be a new or empty folder"):
        lib.export_qupath(busy)
    with pytest.raises(ExportError, match="no captures to export"):
        lib.export_qupath(tmp_path / "none", [])
    rec = lib.query(text="kidney").items[0]
    lib.abspath(rec.path).unlink()
    with pytest.raises(ExportError, match=f"capture {rec.id} \\(kidney\\): file .* is missing"):
        lib.export_qupath(tmp_path / "gone", [rec.id])
    assert not (tmp_path / "gone").exists() and not (tmp_path / "none").exists()
