"""The capture catalog and library: gallery queries, WAL, reconcile, and consistency after a writer is killed."""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest

from retroscope.storage import (
    Catalog,
    CaptureLibrary,
    CaptureRecord,
    ObjectiveInfo,
    SlideInfo,
    StagePosition,
    read_ome_tiff,
)
from retroscope.atomic import parse_temp_name, temp_name
from retroscope.storage.ometiff import NS_CAPTURE

T0 = datetime(2025, 3, 1, 9, 0, tzinfo=timezone.utc)


def rgb(h: int = 40, w: int = 50, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def record(i: int, **kw) -> CaptureRecord:
    base = dict(id=f"id{i:03d}", type="snapshot", created=T0 + timedelta(hours=i), name=f"capture {i:03d}",
                path=f"captures/c{i}.ome.tif", file_bytes=1000 + i, width=64, height=48)
    base.update(kw)
    return CaptureRecord(**base)


@pytest.fixture
def gallery(tmp_path: Path) -> Catalog:
    cat = Catalog(tmp_path / "catalog.sqlite")
    slides = ["A", "B", None]
    for i in range(30):
        t = ["snapshot", "stack", "scan"][i % 3]
        tags = (["tumour"] if i % 2 == 0 else []) + (["review"] if i % 5 == 0 else [])
        cat.add(record(i, type=t, tags=tags, slide=SlideInfo(slide_id=slides[i % 3], stain="H&E"),
                       file_bytes=(i * 7919) % 1000, objective="4x" if i < 15 else "40x",
                       name=f"field {29 - i:02d}"))
    yield cat
    cat.close()


# --- the catalog ------------------------------------------------------------------------------------------


def test_catalog_is_a_wal_sqlite_file(tmp_path: Path):
    cat = Catalog(tmp_path / "catalog.sqlite")
    cat.add(record(1))
    other = sqlite3.connect(tmp_path / "catalog.sqlite")
    assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert other.execute("SELECT id FROM captures").fetchall() == [("id001",)]  # committed, visible to others
    other.close()
    assert (tmp_path / "catalog.sqlite-wal").exists()
    cat.close()


def test_record_round_trips(tmp_path: Path):
    cat = Catalog(tmp_path / "c.sqlite")
    rec = record(7, tags=["a", "b"], slide=SlideInfo(slide_id="S1", stain="PAS", operator="ada", notes="n"),
                 x_um=1.5, y_um=-2.0, z_um=3.25, objective="40x", magnification=40.0, na=0.65, um_per_px=0.2,
                 job_id="job1", parent_id="scan9", params={"workflow": "snapshot", "k": [1, 2]}, planes=3)
    assert cat.add(rec) is True
    assert cat.get("id007") == rec
    assert cat.add(rec) is False  # idempotent: the same id again is ignored
    assert cat.count() == 1 and cat.tags() == {"a": 1, "b": 1}
    with pytest.raises(KeyError, match="no capture with id 'nope'"):
        cat.get("nope")
    cat.close()


def test_gallery_filters(gallery: Catalog):
    assert gallery.query().total == 30
    assert gallery.query(type="stack").total == 10
    assert gallery.query(type=["stack", "scan"]).total == 20
    assert gallery.query(tags=["tumour"]).total == 15
    both = gallery.query(tags=["tumour", "review"], page_size=100).items
    assert sorted(r.id for r in both) == ["id000", "id010", "id020"]
    assert gallery.query(slide_id="A").total == 10
    assert gallery.query(objective="40x", type="snapshot").total == 5
    day = gallery.query(since="2025-03-01T12:00:00Z", until=T0 + timedelta(hours=6), sort="created").items
    assert [r.id for r in day] == ["id003", "id004", "id005"]  # since inclusive, until exclusive
    assert gallery.query(since="2025-03-02").total == 30 - 15
    assert gallery.query(text="field 0").total == 10
    assert gallery.query(ids=["id001", "id002", "zzz"]).total == 2
    assert gallery.query(ids=[]).total == 0


def test_gallery_sort_and_pages(gallery: Catalog):
    newest = gallery.query(page_size=4)
    assert [r.id for r in newest.items] == ["id029", "id028", "id027", "id026"]
    assert newest.total == 30 and newest.pages == 8
    oldest = gallery.query(sort="created", page=8, page_size=4)
    assert [r.id for r in oldest.items] == ["id028", "id029"]
    by_name = gallery.query(sort="name", page_size=3).items
    assert [r.name for r in by_name] == ["field 00", "field 01", "field 02"]
    sizes = [r.file_bytes for r in gallery.query(sort="-size", page_size=30).items]
    assert sizes == sorted(sizes, reverse=True)
    seen = [r.id for p in range(1, 5) for r in gallery.query(sort="created", page=p, page_size=8).items]
    assert seen == [f"id{i:03d}" for i in range(30)]  # pages neither repeat nor skip


@pytest.mark.parametrize("kw, message", [
    ({"sort": "colour"}, r"sort: 'colour' is not one of created, name, type, size, slide, objective"),
    ({"page": 0}, r"page: must be an integer >= 1 \(got 0\)"),
    ({"page_size": 0}, r"page_size: must be an integer in \[1, 1000\] \(got 0\)"),
    ({"page_size": 10**9}, r"page_size: must be an integer in \[1, 1000\]"),
    ({"type": "photo"}, r"type: 'photo' is not one of snapshot, stack, scan, timelapse, video"),
    ({"since": "yesterday"}, r"since: 'yesterday' is not an ISO 8601 date"),
    ({"status": "lost"}, r"status: 'lost' is not one of ok, missing"),
])
def test_bad_queries_name_the_field(gallery: Catalog, kw, message):
    with pytest.raises(ValueError, match=message):
        gallery.query(**kw)


def test_bad_records_are_refused():
    with pytest.raises(ValueError, match="type"):
        record(1, type="photo")
    with pytest.raises(ValueError, match="a tag must not be empty"):
        record(1, tags=["ok", " "])


# --- the library ------------------------------------------------------------------------------------------


def test_library_snapshot_and_stack(tmp_path: Path):
    lib = CaptureLibrary(tmp_path / "lib")
    img = rgb()
    snap = lib.save_snapshot(img, um_per_px=2.0, position=StagePosition(x_um=10.0, y_um=20.0, z_um=1.0),
                             objective=ObjectiveInfo.from_name("4x", 0.1), slide=SlideInfo(slide_id="S1"),
                             tags=["x"], job_id="job-1", raw=rgb(seed=1))
    assert (snap.x_um, snap.y_um, snap.z_um, snap.objective, snap.na) == (10.0, 20.0, 1.0, "4x", 0.1)
    assert [f.role for f in snap.files] == ["raw", "main"] and all(f.bytes > 0 for f in snap.files)
    assert snap.file_bytes == sum(f.bytes for f in snap.files)
    assert np.array_equal(lib.read(snap.id)[0], img)
    assert np.array_equal(lib.read(snap.id, "raw")[0], rgb(seed=1))
    planes = np.stack([rgb(seed=i) for i in range(3)])
    pos = [StagePosition(x_um=1.0, y_um=2.0, z_um=z) for z in (5.0, 5.4, 5.8)]
    st = lib.save_stack(planes, pos, um_per_px=0.2, fused=rgb(seed=9), job_id="job-2")
    assert st.type == "stack" and st.planes == 1 and st.z_um == 5.4
    assert np.array_equal(lib.read(st.id, "planes"), planes)
    _, info = read_ome_tiff(lib.abspath(next(f.path for f in st.files if f.role == "planes")), pixels=False)
    assert [p.position_z for p in info.ome.images[0].pixels.planes] == pytest.approx([5.0, 5.4, 5.8])
    assert info.ome.images[0].pixels.physical_size_z == pytest.approx(0.4)
    only = lib.save_stack(planes, pos, um_per_px=0.2)
    assert only.planes == 3 and [f.role for f in only.files] == ["main"]
    assert lib.query(job_id="job-2").items[0].id == st.id
    assert Path(snap.path).parts[0] == "captures"  # stored relative: the library folder can move
    lib.close()


@pytest.mark.parametrize("call, message", [
    (lambda lib: lib.save_stack(np.zeros((0, 4, 4, 3), np.uint8), [], um_per_px=1.0), "planes: need at least 1"),
    (lambda lib: lib.save_stack(np.zeros((2, 4, 4, 3), np.uint8), [StagePosition(x_um=0, y_um=0, z_um=0)],
                                um_per_px=1.0), r"positions: need one stage position per plane \(2\), got 1"),
    (lambda lib: lib.save_stack(np.zeros((2, 4, 4, 3), np.uint8),
                                [StagePosition(x_um=0, y_um=0, z_um=1)] * 2, um_per_px=1.0), "different z"),
    (lambda lib: lib.save_stack(np.zeros((2, 4, 4, 3), np.uint8),
                                [StagePosition(x_um=0, y_um=0)] * 2, um_per_px=1.0), "needs z_um"),
    (lambda lib: lib.save_snapshot(np.zeros((4, 4, 3), np.uint8), um_per_px=0.0), "um_per_px"),
    (lambda lib: lib.save("photo", np.zeros((4, 4, 3), np.uint8), None), "type: 'photo' is not one of"),
])
def test_library_bad_input(tmp_path: Path, call, message):
    lib = CaptureLibrary(tmp_path / "lib")
    with pytest.raises(ValueError, match=message):
        call(lib)
    assert lib.catalog.count() == 0
    assert [p for p in (tmp_path / "lib" / "captures").rglob("*") if p.is_file()] == []
    lib.close()


def dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_reconcile_flags_missing_restores_and_cleans(tmp_path: Path):
    lib = CaptureLibrary(tmp_path / "lib")
    a = lib.save_snapshot(rgb(seed=1), um_per_px=1.0, tags=["a"])
    b = lib.save_snapshot(rgb(seed=2), um_per_px=1.0)
    folder = lib.abspath(a.path).parent
    moved = tmp_path / "moved.tif"
    lib.abspath(a.path).rename(moved)  # a file gone (a drive unplugged, deleted by hand)
    stale = folder / f".x.ome.tif.{dead_pid()}.0123abcd.tmp"
    stale.write_bytes(b"half")
    live = temp_name(folder / "y.ome.tif")  # our own pid: a writer still at work
    live.write_bytes(b"busy")
    foreign = folder / "someone-else.ome.tif"
    foreign.write_bytes(b"not a tiff")
    lib.close()

    lib = CaptureLibrary(tmp_path / "lib")
    rep = lib.last_reconcile
    assert rep.missing == [a.id] and lib.get(a.id).status == "missing" and lib.get(b.id).status == "ok"
    assert rep.temp_removed == [str(stale)] and not stale.exists() and live.exists()
    assert rep.unreadable == [str(foreign)] and foreign.exists()  # not ours: reported, left alone
    assert lib.query(status="missing").total == 1
    moved.rename(lib.abspath(a.path))
    rep = lib.reconcile()
    assert rep.restored == [a.id] and lib.get(a.id).status == "ok"
    lib.close()


def test_reconcile_adopts_a_file_whose_row_was_lost(tmp_path: Path):
    lib = CaptureLibrary(tmp_path / "lib")
    rec = lib.save_snapshot(rgb(), um_per_px=2.0, tags=["keep"], slide=SlideInfo(slide_id="S9"), raw=rgb(seed=3))
    lib.catalog.delete(rec.id)
    rep = lib.reconcile()
    assert rep.adopted == [rec.id]
    back = lib.get(rec.id)
    assert back.model_dump(exclude={"files"}) == rec.model_dump(exclude={"files"})
    assert {(f.role, f.path, f.bytes) for f in back.files} == {(f.role, f.path, f.bytes) for f in rec.files}
    assert lib.reconcile().clean
    lib.close()


# --- a writer killed mid-way ----------------------------------------------------------------------------

WRITER = r"""
import os, signal, sys
import numpy as np
from retroscope.storage import CaptureLibrary, StagePosition

root, stage, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
seen = 0

def hook(s):
    global seen
    if s == stage:
        seen += 1
        if seen == count:
            os.kill(os.getpid(), signal.SIGKILL)

lib = CaptureLibrary(root, reconcile=False, hook=hook)
rng = np.random.default_rng(int(sys.argv[4]))
i = 0
while True:
    img = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    if i % 3 == 0:
        lib.save_snapshot(img, um_per_px=2.0, raw=img[::-1].copy(), tags=[f"n{i}"])
    elif i % 3 == 1:
        lib.save_stack(np.stack([img, img[::-1], img[:, ::-1]]),
                       [StagePosition(x_um=1.0, y_um=2.0, z_um=z) for z in (0.0, 0.5, 1.0)], um_per_px=0.2,
                       fused=img, tags=[f"n{i}"])
    else:
        lib.save_snapshot(img, um_per_px=2.0, tags=[f"n{i}"])
    i += 1
    print(i, flush=True)
"""


def start_writer(root: Path, stage: str = "never", count: int = 0, seed: int = 0) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", WRITER, str(root), stage, str(count), str(seed)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def assert_consistent(root: Path):
    """Every row's files exist, carry that row's record and read back; every file has its row; no temp."""
    lib = CaptureLibrary(root)
    report = lib.last_reconcile
    rows = lib.query(page_size=1000).items
    cataloged = set()
    for r in rows:
        assert r.status == "ok", r
        for f in r.files:
            p = lib.abspath(f.path)
            data, info = read_ome_tiff(p)
            assert data.shape[1:] == (96, 128, 3)
            assert info.annotation(NS_CAPTURE)["record"].find(r.id) >= 0
            assert p.stat().st_size == f.bytes
            cataloged.add(p)
    on_disk = {p for p in (root / "captures").rglob("*") if p.is_file()}
    assert not [p for p in on_disk if parse_temp_name(p.name)], "temp files left"
    assert on_disk == cataloged
    assert CaptureLibrary(root).last_reconcile.clean  # a second look finds nothing more to do
    lib.close()
    return report, rows


@pytest.mark.parametrize("stage, count, expect", [
    ("temp-written", 1, "temp"),  # the first file (a raw frame) half-written
    ("temp-written", 2, "partial"),  # raw complete, main file half-written
    ("file-renamed", 1, "adopted"),  # all files complete, killed before the row
    ("row-partial", 1, "adopted"),  # killed inside the row's transaction
    ("file-renamed", 2, "adopted"),  # a stack (fused + planes) complete, its row not
])
def test_writer_killed_at_each_stage(tmp_path: Path, stage, count, expect):
    root = tmp_path / "lib"
    CaptureLibrary(root).close()
    proc = start_writer(root, stage, count)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, err
    report, rows = assert_consistent(root)
    if expect == "temp":
        assert len(report.temp_removed) == 1 and rows == []
    elif expect == "partial":
        assert len(report.temp_removed) == 1 and len(report.partial_removed) == 1 and rows == []
    else:
        assert len(report.adopted) == 1 and len(rows) == count
        assert rows[0].tags == [f"n{count - 1}"]


def test_writer_killed_at_random_moments(tmp_path: Path):
    root = tmp_path / "lib"
    CaptureLibrary(root).close()
    rng = np.random.default_rng(5)
    total = 0
    for round_ in range(3):
        proc = start_writer(root, seed=round_)
        for _ in range(int(rng.integers(2, 6))):  # let it store a few captures first
            assert proc.stdout.readline(), proc.stderr.read()
        time.sleep(float(rng.uniform(0.0, 0.05)))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
        _, rows = assert_consistent(root)
        assert len(rows) >= total + 2
        total = len(rows)


def test_a_version_1_catalog_gains_the_specimen_column(tmp_path):
    import sqlite3

    path = tmp_path / "c.sqlite"
    Catalog(path).close()
    db = sqlite3.connect(path)
    db.execute("ALTER TABLE captures DROP COLUMN specimen")
    db.execute("PRAGMA user_version=1")
    db.commit()
    db.close()
    cat = Catalog(path)
    rec = record(1, slide=SlideInfo(slide_id="S1", specimen="liver"))
    cat.add(rec)
    assert cat.get(rec.id).slide.specimen == "liver"
    assert [r.id for r in cat.query(specimen="liver").items] == [rec.id]
    cat.close()
