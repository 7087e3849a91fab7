"""`retroscope publish CAPTURE` against a real Orthanc, as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from orthanc_server import PASSWORD, USER, OrthancServer
from retroscope.storage import CaptureLibrary
from retroscope.storage.dicomweb import PacsConfig, save_pacs_config
from slide_fixtures import make_slide

EXE = str(Path(sys.executable).with_name("retroscope"))


def _run(*args, timeout=300):
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=timeout)


def test_publish_verb_sends_a_slide_and_refuses_what_is_not_one(tmp_path):
    lib = CaptureLibrary(tmp_path / "data" / "library")
    try:
        rec, _ = make_slide(lib, width=700, height=600, slide_id="CLI-1")
        snap = lib.save_snapshot(np.full((32, 32, 3), 90, np.uint8), um_per_px=1.0)
    finally:
        lib.close()
    dirs = ["--data-dir", str(tmp_path / "data"), "--config-dir", str(tmp_path / "cfg")]
    r = _run("publish", rec.id[:10], *dirs)
    assert r.returncode != 0 and "no PACS is configured" in r.stderr + r.stdout and "pacs.toml" in r.stderr + r.stdout
    with OrthancServer(tmp_path / "orthanc") as orthanc:
        save_pacs_config(tmp_path / "cfg", PacsConfig(url=orthanc.dicomweb, username=USER, password=PASSWORD))
        r = _run("publish", rec.id[:10], *dirs, "--json")
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout.strip().splitlines()[-1])
        assert out["state"] == "sent" and out["published_id"] == rec.id and out["duplicates"] == 0
        assert orthanc.instance_count() == out["instances"] == 2
        assert PASSWORD not in r.stdout + r.stderr
        r = _run("publish", snap.id, *dirs)
        assert r.returncode != 0 and "is a snapshot" in r.stderr + r.stdout
        r = _run("publish", "zzzz", *dirs)
        assert r.returncode != 0 and "matches no capture" in r.stderr + r.stdout
