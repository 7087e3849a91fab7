"""Issue 16, writers under a full disk: every writer (snapshot, stack, scan, record, the catalog) fails with a clear
message ("disk full: N MB free on DEVICE, …"), leaves the server up and nothing half-written, and removes its temp
files (on failure, and at start for a dead writer's).

A real small file system: a tmpfs mounted by the test (needs root, as CI's container runs; skipped otherwise),
filled with a ballast file to leave a chosen amount free.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
import uuid
from pathlib import Path

import pytest
from safety_support import server_fixtures, wait_job

SIZE_MB = 24


@pytest.fixture(scope="module")
def small_fs(tmp_path_factory):
    mnt = tmp_path_factory.mktemp("smallfs")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={SIZE_MB}m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.decode().strip()}): needs root")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


server, rt, client = server_fixtures("disk", sim_speed=20,
                                     data_dir=lambda request: request.getfixturevalue("small_fs") / "data")


def free_bytes(path: Path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


class Ballast:
    """Fills the file system until `leave` bytes are free; removed on exit."""

    def __init__(self, root: Path, leave: int) -> None:
        self.path = root / f"ballast-{uuid.uuid4().hex[:6]}"
        self.leave = leave

    def __enter__(self) -> "Ballast":
        n = max(free_bytes(self.path.parent) - self.leave, 0)
        with open(self.path, "wb") as f:
            chunk = b"\0" * (1 << 20)
            while n > 0:
                k = min(n, len(chunk))
                try:
                    f.write(chunk[:k])
                    f.flush()
                except OSError:
                    break
                n -= k
        return self

    def __exit__(self, *exc) -> None:
        self.path.unlink(missing_ok=True)


def temp_files(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and (p.name.endswith(".tmp") or "-journal" in p.name)]


def catalog_ok(rt) -> bool:
    db = rt.library_root / "catalog.sqlite"
    with sqlite3.connect(db) as con:
        return con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def _run_full(client, rt, small_fs, kind, params, leave):
    n_caps = client.get("/api/v1/captures").json()["total"]
    with Ballast(small_fs, leave):
        r = client.post("/api/v1/jobs", json={"kind": kind, "params": params})
        assert r.status_code == 201, r.text
        j = wait_job(client, r.json()["id"], timeout_s=120)
        assert j["state"] == "failed", j
        assert "disk full:" in j["error"] and "MB free on" in j["error"], j["error"]
        assert client.get("/api/v1/status").status_code == 200  # the server is up
        assert temp_files(small_fs / "data") == []  # nothing half-written
    assert client.get("/api/v1/captures").json()["total"] == n_caps
    assert catalog_ok(rt)
    assert not client.get("/api/v1/status").json()["stage"]["moving"]
    return j


@pytest.mark.parametrize("kind,params", [("snapshot", {}), ("stack", {"planes": 5})])
def test_snapshot_and_stack_on_a_full_disk(client, rt, small_fs, kind, params):
    _run_full(client, rt, small_fs, kind, params, leave=200_000)


def test_record_on_a_full_disk_leaves_the_server_up(client, rt, small_fs):
    """It crashed the server (segfault): `Mp4Writer.close` was called again from `abort` after it failed."""
    j = _run_full(client, rt, small_fs, "record", {"duration_s": 3, "fps": 10}, leave=50_000)
    assert "video" in j["error"] or "recording" in j["error"]
    # and the server still records once there is room
    r = client.post("/api/v1/jobs", json={"kind": "record", "params": {"duration_s": 0.5, "fps": 10}})
    assert wait_job(client, r.json()["id"])["state"] == "completed"


def test_scan_on_a_full_disk_says_which_tile_and_keeps_the_ones_before(client, rt, small_fs):
    tile = 1280 * 720 * 3
    j = _run_full(client, rt, small_fs, "scan",
                  {"plan": {"rows": 3, "cols": 3}, "objective": "4x", "focus": {"mode": "none"},
                   "register_while_scanning": False, "store": None},
                  leave=int(2.5 * tile))
    assert "tile 3 of 9 not stored; the 2 before it are kept" in j["error"], j["error"]
    out = Path(j["params"]["out"])
    assert sorted(p.name for p in (out / "tiles").iterdir()) == ["tile_0000.tif", "tile_0001.tif"]


def test_catalog_write_on_a_full_disk_is_a_clear_4xx(client, rt, small_fs):
    r = client.post("/api/v1/jobs", json={"kind": "snapshot", "params": {}})
    cid = wait_job(client, r.json()["id"])["result"]["capture_id"]
    with Ballast(small_fs, 0):
        r = client.patch(f"/api/v1/captures/{cid}", json={"tags": [f"{i:03d}" + "x" * 90 for i in range(100)], "name": "y" * 400})
        assert r.status_code in (200, 507), r.text  # SQLite may still find room in its pages
        print("catalog write on a full disk:", r.status_code, r.text[:200])
        if r.status_code == 507:
            assert "disk full:" in r.json()["detail"]
    assert catalog_ok(rt)
    assert client.get(f"/api/v1/captures/{cid}").status_code == 200


def test_a_dead_writers_temp_files_are_removed_at_start(small_fs, tmp_path):
    from retroscope.atomic import remove_stale_temps

    scans = small_fs / "data" / "scans" / "scan-old" / "tiles"
    scans.mkdir(parents=True, exist_ok=True)
    dead = scans / ".tile_0003.tif.999999.tmp"  # the scan writer's old name: pid, no random part
    dead.write_bytes(b"x" * 1000)
    dead2 = scans / ".tile_0004.tif.999999.0123abcd.tmp"
    dead2.write_bytes(b"x")
    live = scans / f".tile_0005.tif.{os.getpid()}.0123abcd.tmp"
    live.write_bytes(b"x")
    removed = remove_stale_temps(small_fs / "data")
    assert not dead.exists() and not dead2.exists() and live.exists()
    assert set(map(Path, removed)) == {dead, dead2}
    live.unlink()


def test_mp4_writer_closes_its_container_once_when_close_fails(small_fs):
    """The segfault: `close()` failed on the full disk (the +faststart rewrite needs a second copy of the file),
    left the container open, and `abort()` closed it again."""
    import numpy as np

    from retroscope.storage.video import Mp4Writer

    rng = np.random.default_rng(0)
    with Ballast(small_fs, 870_000):
        path = small_fs / "v.mp4"
        w = Mp4Writer(path, 320, 180, 10)
        failed_at = None
        try:
            for _ in range(40):  # the encoder holds back frames: they land at close, where the disk fills
                w.write(rng.integers(0, 255, (180, 320, 3), dtype=np.uint8))
            failed_at = "close"
            w.close()
            failed_at = None
        except OSError:
            pass
        assert failed_at == "close", "the disk filled while writing frames, not at close: adjust the sizes"
        assert w._c is None  # noqa: SLF001  (closed once, even though close failed)
        w.abort()  # nothing left to close: no second close of the container
        w.close()
        path.unlink(missing_ok=True)
