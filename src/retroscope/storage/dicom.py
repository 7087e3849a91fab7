"""A stitched slide (the pyramidal OME-TIFF of a stitch) as a DICOM whole-slide image series (Supplement 145).

The conversion is wsidicom's: our OME-TIFF levels are wrapped as wsidicom `ImageData` (each tile read from the
file and JPEG-encoded at `JPEG_QUALITY`), given to a wsidicom `Source`, and written with `WsiDicom.save`
(TILED_FULL, basic offset table, one instance per level). Nothing is resampled: each DICOM level is the
OME-TIFF level of the same index, so a frame compares with our pixels one to one.

Identity (what makes a publish idempotent and a lab's PACS tidy): every UID is derived from names, never drawn
at random —

- study = the slide id (`slide_study_uid`): rescans of a slide, from any instrument, land in one study;
- series, pyramid, frame of reference = the capture id: one capture is one series, and converting it again
  gives the same UIDs, so a PACS that already has an instance recognises it by its SOP Instance UID;
- SOP Instance UID = capture id + level size.

A capture without a slide id gets a study of its own (keyed by the capture id).
"""

from __future__ import annotations

import copy
import datetime as _dt
import shutil
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import tifffile

from retroscope.storage.catalog import CaptureRecord

JPEG_QUALITY = 90  # the round-trip tolerance is stated at this quality
SLIDE_WORKFLOW = "stitch"  # a slide is a scan capture made by the stitch job (the mosaic), not its overview
UID_ENTROPY_ROOT = "retroscope-wsi"
MANUFACTURER = "RetroScope"


class NotASlide(ValueError):
    """The capture is not a stitched slide (the REST API answers 422)."""


@dataclass
class DicomSeries:
    """The DICOM files of one converted capture."""

    folder: Path
    files: list[Path]
    study_uid: str
    series_uid: str
    sop_uids: list[str]  # one per file, in the order of `files`
    frames: int  # tiles over all levels
    levels: list[tuple[int, int]] = field(default_factory=list)  # (width, height), full resolution first

    @property
    def bytes(self) -> int:
        return sum(p.stat().st_size for p in self.files)


def _uid(*parts: str):
    from pydicom.uid import generate_uid

    return generate_uid(entropy_srcs=[UID_ENTROPY_ROOT, *parts])


def slide_study_uid(slide_id: str) -> str:
    """The study of a slide: the same on every instrument (rescans land in it as new series)."""
    return str(_uid("study", slide_id))


def study_key(rec: CaptureRecord) -> str:
    return rec.slide.slide_id or f"capture:{rec.id}"


def check_slide(rec: CaptureRecord) -> None:
    """`NotASlide` naming what the capture is and what can be published."""
    workflow = (rec.params or {}).get("workflow")
    if rec.type != "scan" or workflow != SLIDE_WORKFLOW:
        what = f"a {rec.type}" + (f" ({workflow})" if workflow and workflow != rec.type else "")
        if rec.type == "scan":
            what = "a scan overview (a preview of the tiles, not a stitched slide)"
        raise NotASlide(f"capture {rec.id} is {what}; only a stitched slide (a scan capture made by the stitch "
                        "job) can be published as a DICOM whole-slide image")
    if not rec.um_per_px:
        raise NotASlide(f"capture {rec.id} has no pixel size (um_per_px); a whole-slide image needs it")


def _uid_generator(rec: CaptureRecord):
    from wsidicom.metadata import UidGenerator

    cid = rec.id
    skey = study_key(rec)

    class _Deterministic(UidGenerator):
        def study_uid(self, study):
            return _uid("study", skey)

        def series_uid(self, series):
            return _uid("series", cid)

        def frame_of_reference_uid(self, metadata):
            return _uid("frame-of-reference", cid)

        def dimension_organization_uid(self, metadata):
            return _uid("dimension-organization", cid)

        def sample_uid(self, sample):
            return _uid("sample", skey, str(sample.identifier))  # the same as _metadata's

        def pyramid_uid(self, pyramid):
            return _uid("pyramid", cid)

        def sop_uid(self, dataset):
            kind = "\\".join(str(v) for v in (getattr(dataset, "ImageType", None) or []))
            return _uid("sop", cid, kind, str(dataset.get("TotalPixelMatrixColumns", "")),
                        str(dataset.get("TotalPixelMatrixRows", "")))

        def annotation_group_uid(self):
            return _uid("annotation-group", cid)

    return _Deterministic()


def _level_image_data(path: Path, level: int, um_per_px_0: float, width_0: int, encoder, lock: threading.Lock,
                      tif: "tifffile.TiffFile"):
    """wsidicom image data for one level of our tiled OME-TIFF (tiles decoded from the file, JPEG-encoded)."""
    from pydicom.uid import JPEGBaseline8Bit
    from wsidicom import ImageData
    from wsidicom.geometry import Point, Size, SizeMm

    page = tif.series[0].levels[level].keyframe
    width, height, tile = int(page.imagewidth), int(page.imagelength), int(page.tilewidth)
    cols = -(-width // tile)
    scale = width_0 / width
    spacing_mm = um_per_px_0 * scale / 1000.0

    class _Level(ImageData):
        @property
        def transfer_syntax(self):
            return JPEGBaseline8Bit

        @property
        def image_size(self):
            return Size(width, height)

        @property
        def tile_size(self):
            return Size(tile, tile)

        @property
        def pixel_spacing(self):
            return SizeMm(spacing_mm, spacing_mm)

        @property
        def imaged_size(self):
            return SizeMm(width * spacing_mm, height * spacing_mm)

        @property
        def samples_per_pixel(self):
            return 3

        @property
        def photometric_interpretation(self):
            return "YBR_FULL_422"

        @property
        def bits(self):
            return 8

        @property
        def image_coordinate_system(self):
            return None

        @property
        def thread_safe(self):
            return True  # file reads are serialised by the lock; decoding and encoding run in parallel

        @property
        def lossy_compression(self):
            return []  # JPEG at JPEG_QUALITY; the ratio differs per tile

        @property
        def transcoder(self):
            return None

        def get_decoded_tile(self, tile_point: Point, z: float, path: str, cache: bool = True) -> np.ndarray:
            i = tile_point.y * cols + tile_point.x
            with lock:
                fh = tif.filehandle
                fh.seek(page.dataoffsets[i])
                data = fh.read(page.databytecounts[i])
            seg, _, _ = page.decode(data, i, jpegtables=page.jpegtables)
            return np.ascontiguousarray(np.asarray(seg).reshape(tile, tile, -1)[:, :, :3])

        def get_encoded_tile(self, tile_point: Point, z: float, path: str) -> bytes:
            return self.encoder.encode(self.get_decoded_tile(tile_point, z, path))

    return _Level(encoder)


def _metadata(rec: CaptureRecord, *, station_name: str | None, software_version: str, spacing_mm: float):
    from wsidicom.conceptcode import IlluminationCode, IlluminationColorCode
    from wsidicom.geometry import SizeMm
    from wsidicom.metadata import (
        Equipment, Image, Label, Objectives, OpticalPath, Patient, Pyramid, Series, Slide, SlideSample, Staining,
        Study, WsiMetadata,
    )

    s = rec.slide
    container = s.slide_id or rec.name
    created = rec.created.astimezone(_dt.timezone.utc).replace(tzinfo=None)
    objective = Objectives(objective_power=rec.magnification, objective_numerical_aperture=rec.na)
    optical_path = OpticalPath(
        identifier="0", description=f"brightfield, objective {rec.objective or 'unknown'}",
        illumination_types=[IlluminationCode("Brightfield illumination")],
        illumination=IlluminationColorCode("Full Spectrum"), objective=objective)
    gen = _uid_generator(rec)
    sample = SlideSample(identifier=s.specimen or container, short_description=s.specimen,
                         uid=_uid("sample", study_key(rec), s.specimen or container))
    return WsiMetadata(
        study=Study(uid=gen.study_uid(None), identifier=container[:16], date=created.date(), time=created.time(),
                    description=f"slide {container}"[:64]),
        series=Series(uid=gen.series_uid(None), number=1, description=rec.name[:64]),
        patient=Patient(),
        equipment=Equipment(manufacturer=MANUFACTURER, model_name=station_name or "RetroScope microscope",
                            device_serial_number=None, software_versions=[software_version]),
        slide=Slide(identifier=container, stainings=[Staining(substances=s.stain)] if s.stain else None,
                    samples=[sample]),
        pyramid=Pyramid(image=Image(acquisition_datetime=created, pixel_spacing=SizeMm(spacing_mm, spacing_mm)),
                        optical_paths=[optical_path], description=rec.name[:64], uid=gen.pyramid_uid(None)),
        label=Label(text=container),
        frame_of_reference_uid=gen.frame_of_reference_uid(None),
        dimension_organization_uids=[gen.dimension_organization_uid(None)],
    )


def to_dicom(rec: CaptureRecord, ome_path: Path, out_dir: Path, *, station_name: str | None = None,
             quality: int = JPEG_QUALITY, workers: int = 2,
             check_cancelled: Callable[[], None] = lambda: None) -> DicomSeries:
    """Convert the stitched slide `rec` (its pyramidal OME-TIFF at `ome_path`) into `out_dir` (replaced).

    `station_name`: the stand as the operator named it (DICOM StationName and the equipment's model name).
    """
    from pydicom import dcmread
    from wsidicom import WsiDicom
    from wsidicom.codec import Encoder, JpegSettings
    from wsidicom.instance import WsiInstance
    from wsidicom.metadata import ImageType
    from wsidicom.metadata.schema.dicom import WsiMetadataDicomSchema
    from wsidicom.source import Source

    from retroscope.storage.ometiff import software_version

    check_slide(rec)
    ome_path, out_dir = Path(ome_path), Path(out_dir)
    if not 1 <= quality <= 100:
        raise ValueError(f"quality: must be in [1, 100] (got {quality})")
    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    encoder = Encoder.create_for_settings(JpegSettings(quality=quality))
    lock = threading.Lock()
    with tifffile.TiffFile(ome_path) as tif:
        kf = tif.series[0].levels[0].keyframe
        if not kf.is_tiled or kf.samplesperpixel != 3:
            raise NotASlide(f"capture {rec.id}: {ome_path.name} is not a tiled RGB pyramid")
        width0 = int(kf.imagewidth)
        version = software_version()
        meta = _metadata(rec, station_name=station_name, software_version=version,
                         spacing_mm=rec.um_per_px / 1000.0)
        base = WsiMetadataDicomSchema().dump(meta, ImageType.VOLUME, True)
        if rec.slide.operator:
            base.OperatorsName = rec.slide.operator[:64]
        if station_name:
            base.StationName = station_name[:16]
        base.ContainerIdentifier = meta.slide.identifier
        levels = [_level_image_data(ome_path, k, rec.um_per_px, width0, encoder, lock, tif)
                  for k in range(len(tif.series[0].levels))]
        instances = []
        for k, d in enumerate(levels):
            level_base = copy.deepcopy(base)
            level_base.SOPInstanceUID = _uid("source-sop", rec.id, str(k))  # save() gives the final one
            instances.append(WsiInstance.create_instance(d, level_base, ImageType.VOLUME, 0))

        class _OmeTiffSource(Source):
            base_dataset = property(lambda self: instances[0].dataset)
            level_instances = property(lambda self: instances)
            label_instances = property(lambda self: [])
            overview_instances = property(lambda self: [])
            thumbnail_instances = property(lambda self: [])
            annotation_instances = property(lambda self: [])

            def close(self) -> None:
                pass

        check_cancelled()
        with WsiDicom(_OmeTiffSource()) as wsi:
            files = wsi.save(out_dir, uid_generator=_uid_generator(rec), workers=workers, include_labels=False,
                             include_overviews=False, include_thumbnails=False)
    paths = sorted((Path(str(p)) for p in files), key=lambda p: -p.stat().st_size)
    sops, frames, sizes = [], 0, []
    study_uid = series_uid = ""
    for p in paths:
        ds = dcmread(p, stop_before_pixels=True)
        sops.append(str(ds.SOPInstanceUID))
        frames += int(ds.NumberOfFrames)
        sizes.append((int(ds.TotalPixelMatrixColumns), int(ds.TotalPixelMatrixRows)))
        study_uid, series_uid = str(ds.StudyInstanceUID), str(ds.SeriesInstanceUID)
    order = sorted(range(len(paths)), key=lambda i: -sizes[i][0])
    return DicomSeries(folder=out_dir, files=[paths[i] for i in order], study_uid=study_uid, series_uid=series_uid,
                       sop_uids=[sops[i] for i in order], frames=frames, levels=[sizes[i] for i in order])


# --- checks ------------------------------------------------------------------------------------------------

WSI_SOP_CLASS = "1.2.840.10008.5.1.4.1.1.77.1.6"  # VL Whole Slide Microscopy Image Storage


def validate_file(path: Path) -> list[str]:
    """pydicom's checks of one written instance: it parses strictly (every value valid for its VR), it is a VL
    Whole Slide Microscopy Image, TILED_FULL, with the attributes a viewer needs. Returns the problems (empty
    when valid)."""
    import pydicom
    from pydicom import config as pconfig

    problems: list[str] = []
    old = pconfig.settings.reading_validation_mode
    pconfig.settings.reading_validation_mode = pconfig.RAISE
    try:
        ds = pydicom.dcmread(path)
        for elem in ds.iterall():  # decode every value under RAISE: a bad VR value raises here
            _ = elem.value
    except Exception as e:
        return [f"{path.name}: {type(e).__name__}: {e}"]
    finally:
        pconfig.settings.reading_validation_mode = old
    if ds.SOPClassUID != WSI_SOP_CLASS:
        problems.append(f"SOPClassUID is {ds.SOPClassUID}, not VL Whole Slide Microscopy Image Storage")
    for kw in ("StudyInstanceUID", "SeriesInstanceUID", "SOPInstanceUID", "ContainerIdentifier",
               "TotalPixelMatrixColumns", "TotalPixelMatrixRows", "NumberOfFrames", "Rows", "Columns",
               "SharedFunctionalGroupsSequence", "OpticalPathSequence", "SpecimenDescriptionSequence",
               "Manufacturer", "SoftwareVersions", "ImageType", "FrameOfReferenceUID"):
        if kw not in ds or ds.get(kw) in (None, ""):
            problems.append(f"{kw} is missing")
    if ds.get("DimensionOrganizationType") != "TILED_FULL":
        problems.append(f"DimensionOrganizationType is {ds.get('DimensionOrganizationType')!r}, not TILED_FULL")
    try:
        spacing = ds.SharedFunctionalGroupsSequence[0].PixelMeasuresSequence[0].PixelSpacing
        if not all(float(v) > 0 for v in spacing):
            problems.append(f"PixelSpacing {spacing} is not positive")
    except (AttributeError, IndexError):
        problems.append("PixelSpacing (shared functional groups) is missing")
    try:
        frame = next(pydicom.pixels.iter_pixels(ds))
        if frame.shape != (ds.Rows, ds.Columns, 3):
            problems.append(f"frame 1 decodes to {frame.shape}, not ({ds.Rows}, {ds.Columns}, 3)")
    except Exception as e:
        problems.append(f"frame 1 does not decode: {type(e).__name__}: {e}")
    return [f"{path.name}: {p}" for p in problems]


def dciodvfy(path: Path) -> list[str] | None:
    """Errors from dicom3tools' IOD validator (`dciodvfy`), None when it is not installed."""
    import subprocess

    exe = shutil.which("dciodvfy")
    if exe is None:
        return None
    out = subprocess.run([exe, "-new", str(path)], capture_output=True, text=True, timeout=300)
    return [line.strip() for line in (out.stdout + out.stderr).splitlines() if line.startswith("Error")]


def read_back_diff(series_folder: Path, ome_path: Path, levels: list[int]) -> dict[int, tuple[float, float]]:
    """Per level: (max, mean) absolute difference between the DICOM series read with wsidicom and our OME-TIFF
    level, over the whole level."""
    from wsidicom import WsiDicom

    out: dict[int, tuple[float, float]] = {}
    with WsiDicom.open(series_folder) as wsi, tifffile.TiffFile(ome_path) as tif:
        for k in levels:
            ours = tif.series[0].levels[k].asarray()
            h, w = ours.shape[:2]
            theirs = np.asarray(wsi.read_region((0, 0), k, (w, h)).convert("RGB"))
            d = np.abs(theirs.astype(np.int16) - ours[:, :, :3].astype(np.int16))
            out[k] = (float(d.max()), float(d.mean()))
    return out
