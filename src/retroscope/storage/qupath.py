"""Export captures as a QuPath project folder.

A QuPath project is a folder with `project.qpproj`, a JSON file listing image entries. Each entry names a
*server builder*: for a file read through Bio-Formats that is `{"builderType": "uri", "providerClassName":
"qupath.lib.images.servers.bioformats.BioFormatsServerBuilder", "uri": "file:/…", "args": ["--series", "0"]}`;
QuPath reads the pixel size and the rest from the file itself when the builder carries no `metadata`. An
entry also has `entryID` (QuPath keeps per-image data under `data/<entryID>/`), `imageName`, `description`,
and `metadata` (string key/values shown in QuPath's project pane and usable in scripts). The top level holds
`version`, `createTimestamp`/`modifyTimestamp` (ms since the epoch), the project file's `uri`, `lastID` and
`images`. We write that ourselves (QuPath is not needed), with the catalog record as entry metadata.

Images are referenced where they are in the library by default (`copy=False`): the project opens on this
machine. `copy=True` copies them into `<folder>/images/` and references those, so the folder can travel.
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from retroscope.atomic import atomic_file
from retroscope.storage.catalog import CaptureRecord

if TYPE_CHECKING:
    from retroscope.storage.library import CaptureLibrary

QUPATH_VERSION = "0.5.1"  # the project format version we write (QuPath 0.2–0.6 read it)
BIOFORMATS_BUILDER = "qupath.lib.images.servers.bioformats.BioFormatsServerBuilder"
PROJECT_FILE = "project.qpproj"


class ExportError(ValueError):
    pass


def _copy_atomic(src: Path, dst: Path) -> None:
    with open(src, "rb") as fin, atomic_file(dst) as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)


def export_qupath_project(library: "CaptureLibrary", records: list[CaptureRecord], folder: Path, *,
                          copy: bool = False, include_raw: bool = False,
                          progress: Callable[[int, int], None] | None = None) -> Path:
    """Write `folder/project.qpproj` for `records`; returns the project file. `folder` must be new or empty
    (QuPath owns its project folder). Missing files are refused before anything is written."""
    from retroscope.storage.library import record_summary

    folder = Path(folder).expanduser().absolute()
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise ExportError(f"qupath folder: {str(folder)!r} must be a new or empty folder")
    if not records:
        raise ExportError("selection: no captures to export")
    items: list[tuple[CaptureRecord, str, Path]] = []
    for rec in records:
        for f in rec.files:
            if f.role == "raw" and not include_raw:
                continue
            src = library.abspath(f.path)
            if not src.exists():
                raise ExportError(f"capture {rec.id} ({rec.name}): file {str(src)!r} is missing; "
                                  "run `retroscope captures list` to reconcile, or leave it out")
            items.append((rec, f.role, src))
    folder.mkdir(parents=True, exist_ok=True)
    if copy:
        (folder / "images").mkdir()
    now_ms = int(time.time() * 1000)
    images = []
    total = len(items) + 1
    for i, (rec, role, src) in enumerate(items, start=1):
        target = src
        if copy:
            target = folder / "images" / src.name
            _copy_atomic(src, target)
        meta = record_summary(rec)
        meta["role"] = role
        suffix = "" if role == "main" else f" ({role})"
        images.append({
            "serverBuilder": {"builderType": "uri", "providerClassName": BIOFORMATS_BUILDER,
                              "uri": target.as_uri(), "args": ["--series", "0"]},
            "entryID": i,
            "randomizedName": str(uuid.uuid4()),
            "imageName": rec.name + suffix,
            "description": rec.slide.notes or "",
            "metadata": meta,
        })
        if progress is not None:
            progress(i, total)
    project_file = folder / PROJECT_FILE
    project = {"version": QUPATH_VERSION, "createTimestamp": now_ms, "modifyTimestamp": now_ms,
               "uri": project_file.as_uri(), "lastID": len(images), "images": images}
    with atomic_file(project_file) as f:
        f.write(json.dumps(project, indent=2, ensure_ascii=False).encode("utf-8"))
    if progress is not None:
        progress(total, total)
    return project_file
