"""The PACS outbox against a real Orthanc: outages, restarts, refusals; nothing sent twice."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from orthanc_server import PASSWORD, USER, OrthancServer
from retroscope.storage import CaptureLibrary, Catalog
from retroscope.storage.catalog import SCHEMA_VERSION
from retroscope.storage.dicom import NotASlide
from retroscope.storage.dicomweb import DicomWebClient, PacsConfig
from retroscope.storage.outbox import Outbox, retry_delay_s
from slide_fixtures import make_slide


@pytest.fixture()
def orthanc(tmp_path):
    with OrthancServer(tmp_path / "orthanc") as server:
        yield server


def pacs_of(server, password=PASSWORD) -> PacsConfig:
    return PacsConfig(url=server.dicomweb, username=USER, password=password, station_name="bench 1")


def test_orthanc_down_mid_publish_resumes_without_duplicates(orthanc, library):
    rec, _ = make_slide(library, width=1500, height=1100, slide_id="OUT-1")
    pacs = pacs_of(orthanc)
    outbox = Outbox(library)
    outbox.enqueue(rec.id, pacs)
    waits, seen = [], []

    def sent(uid):  # the network goes down right after the first instance arrived
        if not seen:
            orthanc.stop()
        seen.append(uid)

    def wait(delay_s):
        waits.append(delay_s)
        pub = outbox.get(rec.id)
        assert pub.state == "queued" and "does not answer" in pub.last_error and pub.retry_utc
        if len(waits) == 3:  # down for three attempts, then back
            orthanc.start()

    pub = outbox.publish(rec.id, pacs, wait=wait, on_instance_sent=sent)
    assert waits == [retry_delay_s(1), retry_delay_s(2), retry_delay_s(3)] == [2.0, 4.0, 8.0]
    assert pub.state == "sent" and pub.instances_sent == pub.instances_total == 3
    assert pub.attempts == 4 and pub.last_error is None
    assert pub.stow_requests == 3 and pub.duplicates == 0  # each instance went exactly once
    assert orthanc.instance_count() == 3
    with DicomWebClient(pacs) as c:
        assert len(c.instances(pub.study_uid, pub.series_uid)) == 3
    again = outbox.publish(rec.id, pacs)  # publishing a sent slide again sends nothing
    assert again.stow_requests == 3 and orthanc.instance_count() == 3


def test_a_crash_mid_publish_resumes_after_restart_from_the_catalog(orthanc, library, tmp_path):
    rec, _ = make_slide(library, width=1500, height=1100, slide_id="OUT-2")
    pacs = pacs_of(orthanc)

    class Crash(BaseException):
        pass

    def crash(uid):
        raise Crash()  # the process dies after the PACS stored the first instance, before we wrote it down

    with pytest.raises(Crash):
        Outbox(library).publish(rec.id, pacs, on_instance_sent=crash)
    library.close()
    # a new process: the same library, the state from the catalog
    lib2 = CaptureLibrary(tmp_path / "lib")
    try:
        outbox = Outbox(lib2)
        left = outbox.get(rec.id)
        assert left.state in ("failed", "sending", "queued") and left.instances_sent <= 1
        pub = outbox.publish(rec.id, pacs)
        assert pub.state == "sent" and pub.duplicates == 0 and pub.stow_requests == 3
        assert orthanc.instance_count() == 3
    finally:
        lib2.close()


def test_wrong_credentials_fail_with_the_pacs_answer_and_no_retry(orthanc, library):
    rec, _ = make_slide(library, width=600, height=600, slide_id="OUT-3")
    waits = []
    pub = Outbox(library).publish(rec.id, pacs_of(orthanc, password="not-it"), wait=waits.append)
    assert pub.state == "failed" and waits == []
    assert "401 Unauthorized" in pub.last_error and "check username and password" in pub.last_error
    assert "not-it" not in pub.last_error
    assert orthanc.instance_count() == 0


def test_a_capture_that_is_not_a_slide_is_not_queued(library, tmp_path):
    snap = library.save_snapshot(np.full((64, 64, 3), 200, np.uint8), um_per_px=1.0)
    outbox = Outbox(library)
    with pytest.raises(NotASlide):
        outbox.enqueue(snap.id, PacsConfig(url="http://127.0.0.1:9/dicom-web"))
    assert outbox.get(snap.id) is None


def test_back_off_doubles_up_to_its_cap():
    assert [retry_delay_s(n) for n in (1, 2, 3, 4)] == [2.0, 4.0, 8.0, 16.0]
    assert retry_delay_s(30) == 120.0


def test_a_version_2_catalog_gains_the_outbox_tables(tmp_path):
    path = tmp_path / "c.sqlite"
    Catalog(path).close()
    db = sqlite3.connect(path)
    db.execute("DROP TABLE publication_instances")
    db.execute("DROP TABLE publications")
    db.execute("PRAGMA user_version=2")
    db.commit()
    db.close()
    cat = Catalog(path)
    assert cat.fetch("SELECT COUNT(*) AS n FROM publications")[0]["n"] == 0
    assert cat.fetch("PRAGMA user_version")[0][0] == SCHEMA_VERSION
    cat.close()
