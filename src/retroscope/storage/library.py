"""The capture library: a folder of OME-TIFF files plus the catalog that lists them.

This is the API every workflow stores through: `save_snapshot` (one image), `save_stack` (z planes with
their stage positions, optionally with a fused image), and `save` for anything else (scan tiles, mosaics
with a pyramid). Each call writes the file(s) atomically, then inserts the catalog row in one transaction.

Layout of a library root::

    catalog.sqlite              the catalog (WAL: also catalog.sqlite-wal, -shm)
    captures/YYYY/MM/DD/        <type>_<HHMMSS>_<id8>.ome.tif (+ .raw.ome.tif, .planes.ome.tif);
                                a video: <id>.mp4 + .poster.ome.tif (its still, carrying the record)
    references/                 blank-field and dark references of the capture pipeline

Crash consistency. The order "file(s) complete → row" means a crash can leave (a) a temp file, (b) a
complete file without its row, never a row without its file. `reconcile()` (run on open) removes temp
files of dead writers, adopts complete files that have no row (each file carries its own catalog record
in the `retroscope:capture` annotation), and flags rows whose files have gone (deleted by hand, a drive
not mounted) as `missing` — and back to `ok` when they return.
"""

from __future__ import annotations

import json
import os
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from retroscope.atomic import fsync_dir, parse_temp_name, pid_alive, temp_name
from retroscope.storage.catalog import Catalog, CaptureFile, CaptureRecord, iso_utc
from retroscope.storage.metadata import (
    CAPTURE_TYPES,
    ImageMeta,
    ObjectiveInfo,
    PlaneInfo,
    SlideInfo,
    StagePosition,
    utc_now,
)
from retroscope.storage.ometiff import NS_CAPTURE, read_ome_tiff, write_ome_tiff

ENV_DATA_DIR = "RETROSCOPE_DATA_DIR"
CATALOG_NAME = "catalog.sqlite"
CAPTURES_DIR = "captures"
REFERENCES_DIR = "references"
OME_SUFFIX = ".ome.tif"
TEMP_GRACE_S = 3600.0  # a temp file of a live writer older than this is taken as abandoned too


def default_data_dir() -> Path:
    """`$RETROSCOPE_DATA_DIR`, else the user data dir (platformdirs)."""
    env = os.environ.get(ENV_DATA_DIR)
    if env:
        return Path(env).expanduser().absolute()
    from platformdirs import user_data_path

    return user_data_path("retroscope", appauthor=False)


def default_library_root() -> Path:
    return default_data_dir() / "library"


@dataclass
class ReconcileReport:
    missing: list[str] = field(default_factory=list)  # capture ids whose files are gone (now flagged)
    restored: list[str] = field(default_factory=list)  # flagged ids whose files are back
    adopted: list[str] = field(default_factory=list)  # complete files without a row, now cataloged
    unreadable: list[str] = field(default_factory=list)  # files in captures/ that are neither (left alone)
    temp_removed: list[str] = field(default_factory=list)  # leftovers of dead writers
    partial_removed: list[str] = field(default_factory=list)  # raw/planes files of captures never completed

    @property
    def clean(self) -> bool:
        return not (self.missing or self.adopted or self.unreadable or self.temp_removed or self.partial_removed)

    def summary(self) -> str:
        parts = [f"{len(v)} {k.replace('_', ' ')}" for k, v in self.__dict__.items() if v]
        return ", ".join(parts) if parts else "catalog and files agree"


def _new_id() -> str:
    return uuid.uuid4().hex


class CaptureLibrary:
    """A library root: `CaptureLibrary(path)` opens (creating if needed) and reconciles it."""

    def __init__(self, root: Path | str | None = None, *, reconcile: bool = True,
                 hook: Callable[[str], None] | None = None) -> None:
        self.root = Path(root).expanduser().absolute() if root is not None else default_library_root()
        try:
            (self.root / CAPTURES_DIR).mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OSError(e.errno, f"capture library {str(self.root)!r}: cannot create it ({e.strerror})") from e
        self.catalog = Catalog(self.root / CATALOG_NAME)
        self.hook = hook  # tests: called at "temp-written", "file-renamed", "row-partial"
        self.last_reconcile: ReconcileReport | None = None
        if reconcile:
            self.last_reconcile = self.reconcile()

    def close(self) -> None:
        self.catalog.close()

    def __enter__(self) -> "CaptureLibrary":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- paths ----------------------------------------------------------------------------------------

    @property
    def references_dir(self) -> Path:
        return self.root / REFERENCES_DIR

    def rel(self, path: Path) -> str:
        path = Path(path).absolute()
        try:
            return path.relative_to(self.root).as_posix()
        except ValueError:
            return str(path)

    def abspath(self, stored: str) -> Path:
        p = Path(stored)
        return p if p.is_absolute() else self.root / p

    def _new_paths(self, capture_type: str, created: datetime, cid: str) -> Path:
        local = created.astimezone()
        folder = self.root / CAPTURES_DIR / f"{local:%Y}" / f"{local:%m}" / f"{local:%d}"
        folder.mkdir(parents=True, exist_ok=True)
        return folder / f"{capture_type}_{local:%H%M%S}_{cid[:8]}"

    # -- saving ---------------------------------------------------------------------------------------

    def save(self, capture_type: str, data: np.ndarray, meta: ImageMeta, *, tags: Sequence[str] = (),
             job_id: str | None = None, parent_id: str | None = None, raw: np.ndarray | None = None,
             extra: dict[str, tuple[np.ndarray, ImageMeta]] | None = None,
             pyramid: bool | None = None) -> CaptureRecord:
        """Store one capture: `data` as the main file (RGB `(rows, cols, 3)` or `(planes, rows, cols, 3)`),
        `raw` (same shape, uncorrected) as its raw file when given, `extra` as more files by role
        (`"planes"`, `"fused"`). Returns the catalog record. On any error nothing is cataloged and no
        file of this capture is left behind."""
        if capture_type not in CAPTURE_TYPES:
            raise ValueError(f"type: {capture_type!r} is not one of {', '.join(CAPTURE_TYPES)}")
        data = np.asarray(data)
        shape = data.shape if data.ndim == 4 else (1, *data.shape)
        cid = _new_id()
        created = meta.acquired
        base = self._new_paths(capture_type, created, cid)
        main = base.with_name(base.name + OME_SUFFIX)
        pos = meta.planes[0].position if meta.planes and meta.planes[0].position is not None else None
        if shape[0] > 1 and meta.planes:  # a stack's position: the middle plane
            mid = meta.planes[len(meta.planes) // 2].position
            pos = mid if mid is not None else pos
        rec = CaptureRecord(
            id=cid, type=capture_type, created=created, name=meta.name, path=self.rel(main), width=shape[2],
            height=shape[1], planes=shape[0],
            objective=meta.objective.name if meta.objective else None,
            magnification=meta.objective.magnification if meta.objective else None,
            na=meta.objective.na if meta.objective else None, um_per_px=meta.um_per_px,
            x_um=pos.x_um if pos else None, y_um=pos.y_um if pos else None, z_um=pos.z_um if pos else None,
            slide=meta.slide, tags=list(tags), job_id=job_id, parent_id=parent_id,
            params={"workflow": meta.workflow, **({"params": meta.workflow_params} if meta.workflow_params else {})})
        # the main file goes last: when it exists, so do all the others (reconcile relies on that)
        jobs: list[tuple[str, Path, np.ndarray, ImageMeta]] = []
        if raw is not None:
            raw_meta = meta.model_copy(update={"name": f"{meta.name} (raw)"})
            jobs.append(("raw", base.with_name(base.name + ".raw" + OME_SUFFIX), raw, raw_meta))
        for role, (arr, m) in (extra or {}).items():
            if role not in ("planes", "fused"):
                raise ValueError(f"extra: role {role!r} is not one of planes, fused")
            jobs.append((role, base.with_name(base.name + f".{role}" + OME_SUFFIX), arr, m))
        jobs.append(("main", main, data, meta))
        rec.files = [CaptureFile(role=role, path=self.rel(p), bytes=0) for role, p, _, _ in jobs]
        written: list[Path] = []
        try:
            for role, path, arr, m in jobs:
                record = rec.model_copy(update={"files": rec.files})
                ann = {**m.annotations, NS_CAPTURE: {"record": record.model_dump_json(), "role": role,
                                                     "writer_pid": str(os.getpid())}}
                write_ome_tiff(path, arr, m.model_copy(update={"annotations": ann}), pyramid=pyramid,
                               hook=self.hook)
                written.append(path)
            sizes = {role: path.stat().st_size for role, path, _, _ in jobs}
            rec.files = [f.model_copy(update={"bytes": sizes[f.role]}) for f in rec.files]
            rec.file_bytes = sum(sizes.values())
            if self.hook is not None:
                self.hook("file-renamed")
            self.catalog.add(rec, hook=self.hook)
        except BaseException:
            for p in written:  # no orphan half-captures (a file of several) on a clean failure
                try:
                    p.unlink()
                except OSError:
                    pass
            raise
        return rec

    def save_snapshot(self, image: np.ndarray, *, um_per_px: float, position: StagePosition | None = None,
                      objective: ObjectiveInfo | None = None, slide: SlideInfo | None = None,
                      name: str | None = None, tags: Sequence[str] = (), job_id: str | None = None,
                      parent_id: str | None = None, workflow: str = "snapshot",
                      params: dict[str, Any] | None = None, acquired: datetime | None = None,
                      exposure_ms: float | None = None, camera: dict[str, Any] | None = None,
                      raw: np.ndarray | None = None, capture_type: str = "snapshot",
                      pyramid: bool | None = None) -> CaptureRecord:
        """One RGB image with its stage position (µm) and pixel size (µm/px from the calibrated profile)."""
        acquired = acquired or utc_now()
        meta = ImageMeta(name=name or f"{capture_type} {acquired.astimezone():%Y-%m-%d %H:%M:%S}",
                         um_per_px=um_per_px, objective=objective, acquired=acquired, workflow=workflow,
                         workflow_params=params or {}, slide=slide or SlideInfo(),
                         planes=[PlaneInfo(position=position, delta_t_s=0.0, exposure_ms=exposure_ms)],
                         camera=camera or {})
        return self.save(capture_type, image, meta, tags=tags, job_id=job_id, parent_id=parent_id, raw=raw,
                         pyramid=pyramid)

    def save_stack(self, planes: np.ndarray | Sequence[np.ndarray], positions: Sequence[StagePosition], *,
                   um_per_px: float, objective: ObjectiveInfo | None = None, slide: SlideInfo | None = None,
                   name: str | None = None, tags: Sequence[str] = (), job_id: str | None = None,
                   workflow: str = "stack", params: dict[str, Any] | None = None,
                   acquired: datetime | None = None, delta_t_s: Sequence[float] | None = None,
                   exposure_ms: float | None = None, camera: dict[str, Any] | None = None,
                   fused: np.ndarray | None = None, fused_position: StagePosition | None = None
                   ) -> CaptureRecord:
        """A z stack: `planes` `(n, rows, cols, 3)` with one stage position per plane (z in µm).

        Without `fused` the planes are the capture's main file. With it, the fused image is the main file
        (what the gallery shows) and the planes are kept beside it (role `planes`), each plane with its z.
        """
        stack = np.stack(list(planes)) if not isinstance(planes, np.ndarray) else planes
        if stack.ndim != 4 or stack.shape[0] < 1:
            raise ValueError(f"planes: need at least 1 plane of (rows, cols, 3) (got shape {stack.shape})")
        n = stack.shape[0]
        if len(positions) != n:
            raise ValueError(f"positions: need one stage position per plane ({n}), got {len(positions)}")
        if delta_t_s is not None and len(delta_t_s) != n:
            raise ValueError(f"delta_t_s: need one time per plane ({n}), got {len(delta_t_s)}")
        zs = [p.z_um for p in positions]
        if any(z is None for z in zs):
            raise ValueError("positions: every plane of a stack needs z_um")
        steps = np.diff(np.asarray(zs, float))
        z_step = float(np.median(np.abs(steps))) if n > 1 else None
        if z_step is not None and z_step <= 0:
            raise ValueError("positions: the planes of a stack must be at different z")
        acquired = acquired or utc_now()
        plane_info = [PlaneInfo(position=p, delta_t_s=None if delta_t_s is None else float(delta_t_s[i]),
                                exposure_ms=exposure_ms) for i, p in enumerate(positions)]
        meta = ImageMeta(name=name or f"stack {acquired.astimezone():%Y-%m-%d %H:%M:%S}", um_per_px=um_per_px,
                         z_step_um=z_step, objective=objective, acquired=acquired, workflow=workflow,
                         workflow_params={**(params or {}), "z_um": zs}, slide=slide or SlideInfo(),
                         planes=plane_info, camera=camera or {})
        if fused is None:
            return self.save("stack", stack, meta, tags=tags, job_id=job_id)
        mid = positions[n // 2]
        fpos = fused_position or StagePosition(x_um=mid.x_um, y_um=mid.y_um, z_um=mid.z_um)
        fused_meta = meta.model_copy(update={"z_step_um": None, "planes": [
            PlaneInfo(position=fpos, delta_t_s=0.0, exposure_ms=exposure_ms)]})
        planes_meta = meta.model_copy(update={"name": f"{meta.name} (planes)"})
        return self.save("stack", fused, fused_meta, tags=tags, job_id=job_id,
                         extra={"planes": (stack, planes_meta)})

    def video_temp_path(self) -> Path:
        """Where a video being recorded is written: a temp name inside the library (so `reconcile` removes it
        if its writer dies); `save_video` renames it into place."""
        folder = self.root / CAPTURES_DIR
        return temp_name(folder / "recording.mp4")

    def save_video(self, video: Path, poster: np.ndarray, meta: ImageMeta, *, frames: int, fps: float,
                   tags: Sequence[str] = (), job_id: str | None = None,
                   duration_s: float | None = None) -> CaptureRecord:
        """Store a recorded MP4 (`video`, a file inside the library from `video_temp_path`, moved into place)
        with `poster` (RGB, one frame) as its still: type "video", the main file is the MP4, the poster an
        OME-TIFF (role "poster", carrying the record like every capture file). Nothing is cataloged on error."""
        video = Path(video)
        cid = _new_id()
        base = self._new_paths("video", meta.acquired, cid)
        main = base.with_name(base.name + ".mp4")
        poster_path = base.with_name(base.name + ".poster" + OME_SUFFIX)
        pos = meta.planes[0].position if meta.planes and meta.planes[0].position is not None else None
        h, w = poster.shape[:2]
        rec = CaptureRecord(
            id=cid, type="video", created=meta.acquired, name=meta.name, path=self.rel(main), width=w, height=h,
            planes=1, objective=meta.objective.name if meta.objective else None,
            magnification=meta.objective.magnification if meta.objective else None,
            na=meta.objective.na if meta.objective else None, um_per_px=meta.um_per_px,
            x_um=pos.x_um if pos else None, y_um=pos.y_um if pos else None, z_um=pos.z_um if pos else None,
            slide=meta.slide, tags=list(tags), job_id=job_id,
            params={"workflow": meta.workflow, "frames": int(frames), "fps": float(fps),
                    "duration_s": duration_s if duration_s is not None else frames / fps, **({"params": meta.workflow_params} if meta.workflow_params else {})},
            files=[CaptureFile(role="poster", path=self.rel(poster_path), bytes=0),
                   CaptureFile(role="main", path=self.rel(main), bytes=0)])
        ann = {**meta.annotations, NS_CAPTURE: {"record": rec.model_dump_json(), "role": "poster",
                                                "writer_pid": str(os.getpid())}}
        try:
            write_ome_tiff(poster_path, poster, meta.model_copy(update={"annotations": ann}), hook=self.hook)
            os.replace(video, main)  # the main file last (reconcile relies on that)
            fsync_dir(main.parent)
            sizes = {"poster": poster_path.stat().st_size, "main": main.stat().st_size}
            rec.files = [f.model_copy(update={"bytes": sizes[f.role]}) for f in rec.files]
            rec.file_bytes = sum(sizes.values())
            self.catalog.add(rec, hook=self.hook)
        except BaseException:
            for p in (poster_path, main):
                p.unlink(missing_ok=True)
            raise
        return rec

    def add_existing(self, capture_type: str, path: Path, *, name: str, um_per_px: float,
                     position: StagePosition | None = None, objective: ObjectiveInfo | None = None,
                     slide: SlideInfo | None = None, tags: Sequence[str] = (), job_id: str | None = None,
                     parent_id: str | None = None, params: dict[str, Any] | None = None) -> CaptureRecord:
        """Catalog an OME-TIFF that was written elsewhere, complete and in place (a stitched mosaic in its scan
        folder): its size is read from the file, its path kept (absolute when outside the library)."""
        import tifffile

        if capture_type not in CAPTURE_TYPES:
            raise ValueError(f"type: {capture_type!r} is not one of {', '.join(CAPTURE_TYPES)}")
        path = Path(path).absolute()
        with tifffile.TiffFile(path) as tif:
            lv = tif.series[0].levels[0]
            dims = dict(zip(lv.axes, lv.shape))
        rec = CaptureRecord(
            id=_new_id(), type=capture_type, created=utc_now(), name=name, path=self.rel(path),
            file_bytes=path.stat().st_size, width=int(dims["X"]), height=int(dims["Y"]), planes=int(dims.get("Z", 1)),
            objective=objective.name if objective else None,
            magnification=objective.magnification if objective else None, na=objective.na if objective else None,
            um_per_px=um_per_px, x_um=position.x_um if position else None, y_um=position.y_um if position else None,
            z_um=position.z_um if position else None, slide=slide or SlideInfo(), tags=list(tags), job_id=job_id,
            parent_id=parent_id, params=dict(params or {}),
            files=[CaptureFile(role="main", path=self.rel(path), bytes=path.stat().st_size)])
        self.catalog.add(rec, hook=self.hook)
        return rec

    # -- reading --------------------------------------------------------------------------------------

    def get(self, capture_id: str) -> CaptureRecord:
        return self.catalog.get(capture_id)

    def query(self, **filters) -> Any:
        return self.catalog.query(**filters)

    def read(self, capture_id: str, role: str = "main") -> np.ndarray:
        rec = self.get(capture_id)
        f = next((f for f in rec.files if f.role == role), None)
        if f is None:
            raise KeyError(f"capture {capture_id} has no {role!r} file (has: {[f.role for f in rec.files]})")
        data, _ = read_ome_tiff(self.abspath(f.path))
        return data

    # -- reconcile ------------------------------------------------------------------------------------

    def reconcile(self) -> ReconcileReport:
        """Make the catalog and the files agree after a crash or a hand edit (see the module doc)."""
        report = ReconcileReport()
        captures = self.root / CAPTURES_DIR
        known: dict[str, str] = {}
        by_capture: dict[str, list[str]] = {}
        for cid, _role, p in self.catalog.all_files():
            known[str(self.abspath(p))] = cid
            by_capture.setdefault(cid, []).append(p)
        # 1) temp files of dead writers
        now = time.time()
        for dirpath, _dirs, names in os.walk(captures):
            for n in names:
                parsed = parse_temp_name(n)
                if parsed is None:
                    continue
                p = Path(dirpath) / n
                try:
                    age = now - p.stat().st_mtime
                except FileNotFoundError:
                    continue
                if not pid_alive(parsed[1]) or age > TEMP_GRACE_S:
                    try:
                        p.unlink()
                        report.temp_removed.append(str(p))
                    except FileNotFoundError:
                        pass
        # 2) complete files without a row: adopt them from the record they carry
        for dirpath, _dirs, names in os.walk(captures):
            for n in sorted(names):
                if not n.endswith(OME_SUFFIX) or n.startswith("."):
                    continue
                p = Path(dirpath) / n
                if str(p) in known:
                    continue
                found = self._record_in_file(p)
                if found is None:
                    report.unreadable.append(str(p))
                    continue
                rec, role, writer_pid = found
                main = next((f for f in rec.files if f.role == "main"), None)
                # a video's record is carried by its poster (the MP4 has no OME-XML)
                carrier = role == "main" or (role == "poster" and rec.type == "video")
                if carrier and all(self.abspath(f.path).exists() for f in rec.files):
                    if self.catalog.add(rec):
                        report.adopted.append(rec.id)
                    for f in rec.files:
                        known[str(self.abspath(f.path))] = rec.id
                    by_capture[rec.id] = [f.path for f in rec.files]
                elif role != "main" and main is not None and self.abspath(main.path).exists():
                    continue  # its main file is handled on its own (adopted, or cataloged already)
                else:  # a raw/planes file whose capture never completed (the main file is written last)
                    try:
                        age = now - p.stat().st_mtime
                    except FileNotFoundError:
                        continue
                    if writer_pid is None or not pid_alive(writer_pid) or age > TEMP_GRACE_S:
                        p.unlink(missing_ok=True)
                        report.partial_removed.append(str(p))
        # 3) rows whose files are gone, or back
        for cid, paths in by_capture.items():
            present = all(self.abspath(p).exists() for p in paths)
            try:
                status = self.catalog.get(cid).status
            except KeyError:
                continue
            if not present and status == "ok":
                self.catalog.set_status(cid, "missing")
                report.missing.append(cid)
            elif present and status == "missing":
                self.catalog.set_status(cid, "ok")
                report.restored.append(cid)
        return report

    def _record_in_file(self, path: Path) -> tuple[CaptureRecord, str, int | None] | None:
        """(catalog record, role of this file, writer pid) from the file's own metadata; None if not ours."""
        try:
            _, info = read_ome_tiff(path, pixels=False)
            ann = info.annotation(NS_CAPTURE)
            rec = CaptureRecord.model_validate_json(ann["record"])
            role = ann.get("role", "main")
            pid = int(ann["writer_pid"]) if "writer_pid" in ann else None
        except Exception:
            return None
        sizes = {}
        for f in rec.files:
            try:
                sizes[f.role] = self.abspath(f.path).stat().st_size
            except OSError:
                sizes[f.role] = 0
        files = [f.model_copy(update={"bytes": sizes[f.role]}) for f in rec.files]
        return rec.model_copy(update={"files": files, "file_bytes": sum(sizes.values())}), role, pid

    # -- export ---------------------------------------------------------------------------------------

    def export_qupath(self, folder: Path, ids: Iterable[str] | None = None, *, copy: bool = False,
                      include_raw: bool = False, progress: Callable[[int, int], None] | None = None) -> Path:
        """Write a QuPath project for the given captures (all when None); see `retroscope.storage.qupath`."""
        from retroscope.storage.qupath import export_qupath_project

        if ids is None:
            ids = self.catalog.ids()
        records = [self.get(i) for i in ids]
        return export_qupath_project(self, records, Path(folder), copy=copy, include_raw=include_raw,
                                     progress=progress)


def record_summary(rec: CaptureRecord) -> dict[str, Any]:
    """The record as flat strings (QuPath metadata, CLI tables)."""
    out = {"capture_id": rec.id, "type": rec.type, "created": iso_utc(rec.created), "objective": rec.objective,
           "um_per_px": rec.um_per_px, "x_um": rec.x_um, "y_um": rec.y_um, "z_um": rec.z_um,
           "planes": rec.planes, "tags": ", ".join(rec.tags) or None, "job_id": rec.job_id,
           **rec.slide.as_strings()}
    return {k: (v if isinstance(v, str) else json.dumps(v)) for k, v in out.items() if v is not None}
