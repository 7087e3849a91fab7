"""Slides as DICOM whole-slide images: conversion with wsidicom, validation, read-back at two levels."""

from __future__ import annotations

import shutil

import numpy as np
import pydicom
import pytest

from retroscope.storage.dicom import (
    NotASlide, WSI_SOP_CLASS, dciodvfy, read_back_diff, slide_study_uid, to_dicom, validate_file,
)
from slide_fixtures import library, make_slide  # noqa: F401  (library: a fixture)

JPEG90_MAX_ABS = 60  # q90 with 4:2:2 chroma on H&E edges: a few pixels differ this much
JPEG90_MEAN_ABS = 4.0


def test_slide_converts_to_a_valid_wsi_series_that_reads_back(library, tmp_path):
    rec, img = make_slide(library, width=1500, height=1100)
    series = to_dicom(rec, library.abspath(rec.path), tmp_path / "dcm", station_name="Optiphot 66")
    assert series.levels == [(1500, 1100), (750, 550), (375, 275)]  # the OME-TIFF's levels, one to one
    assert series.frames == 3 * 3 + 2 * 2 + 1 * 1  # 512 px tiles
    for f in series.files:
        assert validate_file(f) == []
        errors = dciodvfy(f)
        assert errors in (None, []), errors
    ds = pydicom.dcmread(series.files[0], stop_before_pixels=True)
    assert ds.SOPClassUID == WSI_SOP_CLASS
    assert ds.ContainerIdentifier == "S-001"
    assert ds.StudyInstanceUID == slide_study_uid("S-001")
    assert ds.Manufacturer == "RetroScope" and ds.StationName == "Optiphot 66"
    assert str(ds.OperatorsName) == "A. Student"
    spacing = ds.SharedFunctionalGroupsSequence[0].PixelMeasuresSequence[0].PixelSpacing
    assert [float(v) for v in spacing] == pytest.approx([0.00055, 0.00055])
    obj = ds.OpticalPathSequence[0].ObjectiveLensPower
    assert float(obj) == 10
    assert float(ds.OpticalPathSequence[0].ObjectiveLensNumericalAperture) == pytest.approx(0.25)
    stain = ds.SpecimenDescriptionSequence[0]
    assert "H&E" in str(stain.SpecimenPreparationSequence[0].SpecimenPreparationStepContentItemSequence[-1]
                        .get("TextValue", "")) or "H&E" in str(stain)
    diffs = read_back_diff(series.folder, library.abspath(rec.path), [0, 1])
    for level, (mx, mean) in diffs.items():
        assert mx <= JPEG90_MAX_ABS and mean <= JPEG90_MEAN_ABS, (level, mx, mean)
    assert diffs[0][1] > 0  # lossy: the pixels went through JPEG, not copied


def test_conversion_is_deterministic_and_rescans_share_the_study(library, tmp_path):
    rec, _ = make_slide(library, width=600, height=600)
    a = to_dicom(rec, library.abspath(rec.path), tmp_path / "a")
    b = to_dicom(rec, library.abspath(rec.path), tmp_path / "b")
    assert a.sop_uids == b.sop_uids and a.series_uid == b.series_uid  # a resend is recognisable by UID
    rescan, _ = make_slide(library, width=600, height=600, seed=4)
    c = to_dicom(rescan, library.abspath(rescan.path), tmp_path / "c")
    assert c.study_uid == a.study_uid  # same slide id: same study
    assert c.series_uid != a.series_uid and not set(c.sop_uids) & set(a.sop_uids)
    other, _ = make_slide(library, width=600, height=600, slide_id="S-002")
    d = to_dicom(other, library.abspath(other.path), tmp_path / "d")
    assert d.study_uid != a.study_uid


def test_a_capture_that_is_not_a_slide_is_refused_with_what_it_is(library, tmp_path):
    snap = library.save_snapshot(np.full((64, 64, 3), 200, np.uint8), um_per_px=1.0)
    with pytest.raises(NotASlide, match="is a snapshot.*stitched slide"):
        to_dicom(snap, library.abspath(snap.path), tmp_path / "x")
    overview = library.save_snapshot(np.full((64, 64, 3), 200, np.uint8), um_per_px=1.0, capture_type="scan",
                                     workflow="scan")
    with pytest.raises(NotASlide, match="scan overview"):
        to_dicom(overview, library.abspath(overview.path), tmp_path / "y")
    assert not (tmp_path / "x").exists()


def test_validator_reports_a_broken_file(library, tmp_path):
    rec, _ = make_slide(library, width=600, height=600)
    series = to_dicom(rec, library.abspath(rec.path), tmp_path / "dcm")
    ds = pydicom.dcmread(series.files[0])
    del ds.ContainerIdentifier
    ds.DimensionOrganizationType = "TILED_SPARSE"
    bad = tmp_path / "bad.dcm"
    ds.save_as(bad)
    problems = validate_file(bad)
    assert any("ContainerIdentifier is missing" in p for p in problems)
    assert any("TILED_FULL" in p for p in problems)
    if shutil.which("dciodvfy"):
        assert dciodvfy(bad)  # dicom3tools agrees something is wrong
