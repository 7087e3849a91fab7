"""DICOMweb against a real Orthanc: STOW-RS a converted slide, QIDO-RS finds it, WADO-RS frames equal ours."""

from __future__ import annotations

import cv2
import numpy as np
import pydicom
import pytest
from pydicom.encaps import generate_frames

from orthanc_server import PASSWORD, USER, OrthancServer
from retroscope.storage.dicom import to_dicom
from retroscope.storage.dicomweb import DicomWebClient, PacsConfig, PacsRefused, PacsUnreachable, tag_value
from slide_fixtures import library, make_slide  # noqa: F401  (library: a fixture)


@pytest.fixture(scope="module")
def orthanc(tmp_path_factory):
    with OrthancServer(tmp_path_factory.mktemp("orthanc")) as server:
        yield server


def test_stow_then_qido_finds_it_and_wado_frames_are_our_pixels(orthanc, library, tmp_path):
    rec, img = make_slide(library, width=1100, height=700, slide_id="DW-1")
    series = to_dicom(rec, library.abspath(rec.path), tmp_path / "dcm")
    cfg = PacsConfig(url=orthanc.dicomweb, username=USER, password=PASSWORD)
    with DicomWebClient(cfg) as pacs:
        for f in series.files:
            pacs.store(f.read_bytes())
        assert pacs.instances(series.study_uid, series.series_uid) == set(series.sop_uids)
        rows = pacs.series(Modality="SM")
        found = [r for r in rows if tag_value(r, "0020000E") == series.series_uid]
        assert len(found) == 1 and tag_value(found[0], "0020000D") == series.study_uid
        full = series.files[0]
        ds = pydicom.dcmread(full)
        ours = list(generate_frames(ds.PixelData, number_of_frames=int(ds.NumberOfFrames)))
        theirs = pacs.frames(series.study_uid, series.series_uid, series.sop_uids[0],
                             list(range(1, len(ours) + 1)))
        assert theirs == ours  # the PACS hands back the very frames we sent
        # and those frames are our slide: frame (col 1, row 0) decoded vs the OME-TIFF's pixels there
        cols = -(-ds.TotalPixelMatrixColumns // ds.Columns)
        tile = cv2.cvtColor(cv2.imdecode(np.frombuffer(theirs[1], np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        assert cols == 3 and tile.shape == (512, 512, 3)
        d = np.abs(tile.astype(int) - img[0:512, 512:1024].astype(int))
        assert d.mean() < 4.0 and d.max() <= 60


def test_wrong_credentials_fail_naming_the_pacs_answer(orthanc, library, tmp_path):
    rec, _ = make_slide(library, width=600, height=600, slide_id="DW-2")
    series = to_dicom(rec, library.abspath(rec.path), tmp_path / "dcm")
    with DicomWebClient(PacsConfig(url=orthanc.dicomweb, username=USER, password="wrong")) as pacs:
        with pytest.raises(PacsRefused, match=r"401 Unauthorized.*check username and password") as e:
            pacs.store(series.files[0].read_bytes())
    assert e.value.status == 401 and not e.value.retryable
    assert "wrong" not in str(e.value)  # never the password in a message


def test_no_pacs_listening_is_unreachable(tmp_path):
    from orthanc_server import free_port

    with DicomWebClient(PacsConfig(url=f"http://127.0.0.1:{free_port()}/dicom-web"), timeout_s=5) as pacs:
        with pytest.raises(PacsUnreachable, match="does not answer"):
            pacs.series()
