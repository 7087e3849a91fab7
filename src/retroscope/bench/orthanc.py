"""A real Orthanc for benchmarks and tests: loopback port, its own storage folder and config, the DICOMweb and
WSI plugins, basic auth; stopped (and restartable on the same storage, for outages). Needs Debian's `orthanc`,
`orthanc-dicomweb` and `orthanc-wsi` (`make test` installs them; docs/telepathology.md)."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import httpx

PLUGINS = Path("/usr/share/orthanc/plugins")
USER, PASSWORD = "lab", "s3cret-lab"
START_TIMEOUT_S = 60.0  # a busy machine


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class OrthancMissing(RuntimeError):
    pass


def find_orthanc() -> str:
    exe = shutil.which("Orthanc") or ("/usr/sbin/Orthanc" if Path("/usr/sbin/Orthanc").exists() else None)
    if exe is None or not (PLUGINS / "libOrthancDicomWeb.so").exists():
        raise OrthancMissing("Orthanc with its DICOMweb plugin is not installed (apt-get install orthanc "
                             "orthanc-dicomweb orthanc-wsi; make test does it)")
    return exe


class OrthancServer:
    def __init__(self, folder: Path, *, port: int | None = None) -> None:
        self.exe = find_orthanc()
        self.folder = Path(folder)
        self.port = port or free_port()
        self.proc: subprocess.Popen | None = None
        (self.folder / "db").mkdir(parents=True, exist_ok=True)
        plugins = [str(PLUGINS / n) for n in ("libOrthancDicomWeb.so", "libOrthancWSI.so") if (PLUGINS / n).exists()]
        self.config = self.folder / "orthanc.json"
        self.config.write_text(json.dumps({
            "Name": "retroscope-test", "StorageDirectory": str(self.folder / "db"),
            "IndexDirectory": str(self.folder / "db"), "HttpPort": self.port, "DicomServerEnabled": False,
            "RemoteAccessAllowed": False, "AuthenticationEnabled": True, "RegisteredUsers": {USER: PASSWORD},
            "Plugins": plugins, "DicomWeb": {"Enable": True, "Root": "/dicom-web/"},
            "StableAge": 1}), encoding="utf-8")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def dicomweb(self) -> str:
        return f"{self.url}/dicom-web"

    def start(self) -> "OrthancServer":
        self.log = open(self.folder / "orthanc.log", "ab")
        self.proc = subprocess.Popen([self.exe, str(self.config)], stdout=self.log, stderr=subprocess.STDOUT,
                                     cwd=self.folder)
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"Orthanc exited with {self.proc.returncode}: "
                                   f"{(self.folder / 'orthanc.log').read_text(errors='replace')[-2000:]}")
            try:
                if httpx.get(f"{self.url}/system", auth=(USER, PASSWORD), timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"Orthanc did not answer on port {self.port} within {START_TIMEOUT_S} s")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.proc = None
        if getattr(self, "log", None):
            self.log.close()

    def rest(self, path: str):
        r = httpx.get(f"{self.url}{path}", auth=(USER, PASSWORD), timeout=30)
        r.raise_for_status()
        return r.json()

    def instance_count(self) -> int:
        return int(self.rest("/statistics")["CountInstances"])

    def __enter__(self) -> "OrthancServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
