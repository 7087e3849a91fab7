"""OME-TIFF writing: RGB 8-bit (interleaved samples), z stacks, optional tiled pyramid, written atomically.

The OME-XML is built with ome-types and validated against the OME schema by Bio-Formats in the tests
(`../shared/tools/bioformats-info`). It carries:

- `PhysicalSizeX/Y` (and `Z` for stacks) in µm, given by the caller from the calibrated objective profile;
- per plane: stage position `PositionX/Y/Z` in µm, `DeltaT` in s, `ExposureTime` in ms;
- the objective (`NominalMagnification`, `LensNA`) in an `Instrument`, referenced by `ObjectiveSettings`;
- `AcquisitionDate`, `Creator` = RetroScope and its version;
- map annotations: `retroscope:workflow` (the job kind and its parameters as JSON), `retroscope:slide`
  (slide id, stain, operator, notes), `retroscope:camera` (settings and corrections), `retroscope:software`,
  plus any caller namespaces (the catalog stores its record under `retroscope:capture`).

A pyramid keeps the full resolution in the main IFDs and halvings as SubIFDs (the layout Bio-Formats and
QuPath read as resolution levels); it is tiled so that big mosaics can be read a piece at a time.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import tifffile
from ome_types import OME, from_xml
from ome_types import model as om

from retroscope.atomic import atomic_file
from retroscope.storage.metadata import ImageMeta

NS_WORKFLOW = "retroscope:workflow"
NS_SLIDE = "retroscope:slide"
NS_CAMERA = "retroscope:camera"
NS_SOFTWARE = "retroscope:software"
NS_CAPTURE = "retroscope:capture"

PYRAMID_AUTO_PX = 8192  # pyramid=None: a pyramid once the image is larger than this on a side
DEFAULT_TILE = 512
MAX_PLANES = 100_000


def software_version() -> str:
    try:
        from importlib.metadata import version

        return version("retroscope")
    except Exception:
        return "unknown"


def _check_data(data: np.ndarray) -> np.ndarray:
    data = np.asarray(data)
    if data.dtype != np.uint8:
        raise ValueError(f"image: must be RGB uint8 (got dtype {data.dtype})")
    if data.ndim == 3:
        data = data[np.newaxis]
    if data.ndim != 4 or data.shape[-1] != 3:
        raise ValueError(f"image: must be (rows, cols, 3) or (planes, rows, cols, 3) RGB (got shape {data.shape})")
    z, h, w, _ = data.shape
    if z < 1 or z > MAX_PLANES:
        raise ValueError(f"planes: must be between 1 and {MAX_PLANES} (got {z})")
    if h < 1 or w < 1:
        raise ValueError(f"image: rows and cols must be at least 1 (got shape {data.shape})")
    return data


def _map(ns: str, values: dict[str, Any], ann_id: str) -> om.MapAnnotation:
    ms = []
    for k, v in values.items():
        if v is None:
            continue
        text = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
        ms.append(om.Map.M(k=str(k), value=text))
    return om.MapAnnotation(id=ann_id, namespace=ns, value=om.Map(ms=ms))


def build_ome(meta: ImageMeta, shape: tuple[int, int, int, int]) -> OME:
    """The OME model for pixels of shape (planes, rows, cols, 3)."""
    z, h, w, _ = shape
    if meta.planes and len(meta.planes) != z:
        raise ValueError(f"planes: metadata for {len(meta.planes)} planes but the image has {z}")
    version = software_version()
    um = om.UnitsLength.MICROMETER
    planes = []
    for i in range(z):
        p = meta.planes[i] if meta.planes else None
        kw: dict[str, Any] = {"the_z": i, "the_c": 0, "the_t": 0}
        if p is not None:
            if p.position is not None:
                kw.update(position_x=p.position.x_um, position_x_unit=um,
                          position_y=p.position.y_um, position_y_unit=um)
                if p.position.z_um is not None:
                    kw.update(position_z=p.position.z_um, position_z_unit=um)
            if p.delta_t_s is not None:
                kw.update(delta_t=p.delta_t_s, delta_t_unit=om.UnitsTime.SECOND)
            if p.exposure_ms is not None:
                kw.update(exposure_time=p.exposure_ms, exposure_time_unit=om.UnitsTime.MILLISECOND)
        planes.append(om.Plane(**kw))
    pixels_kw: dict[str, Any] = {}
    if z > 1 and meta.z_step_um is not None:
        pixels_kw.update(physical_size_z=meta.z_step_um, physical_size_z_unit=um)
    pixels = om.Pixels(
        id="Pixels:0", dimension_order=om.Pixels_DimensionOrder.XYCZT, type=om.PixelType.UINT8,
        significant_bits=8, interleaved=True, big_endian=False,
        size_x=w, size_y=h, size_z=z, size_c=3, size_t=1,
        physical_size_x=meta.um_per_px, physical_size_x_unit=um,
        physical_size_y=meta.um_per_px_y or meta.um_per_px, physical_size_y_unit=um,
        channels=[om.Channel(id="Channel:0:0", name="RGB", samples_per_pixel=3)],
        tiff_data_blocks=[om.TiffData(ifd=0, first_z=0, first_c=0, first_t=0, plane_count=z)],
        planes=planes, **pixels_kw)

    annotations: list[om.MapAnnotation] = []
    n = 0

    def add(ns: str, values: dict[str, Any]) -> None:
        nonlocal n
        if values:
            annotations.append(_map(ns, values, f"Annotation:{n}"))
            n += 1

    add(NS_WORKFLOW, {"workflow": meta.workflow, "params": meta.workflow_params})
    add(NS_SLIDE, meta.slide.as_strings())
    add(NS_CAMERA, meta.camera)
    add(NS_SOFTWARE, {"name": "RetroScope", "version": version})
    for ns, values in meta.annotations.items():
        add(ns, values)

    image_kw: dict[str, Any] = {}
    instruments = []
    if meta.objective is not None:
        o = meta.objective
        instruments.append(om.Instrument(id="Instrument:0", objectives=[om.Objective(
            id="Objective:0:0", model=o.name, nominal_magnification=o.magnification, lens_na=o.na)]))
        image_kw.update(instrument_ref=om.InstrumentRef(id="Instrument:0"),
                        objective_settings=om.ObjectiveSettings(id="Objective:0:0"))
    experimenters = []
    if meta.slide.operator:
        experimenters.append(om.Experimenter(id="Experimenter:0", user_name=meta.slide.operator))
        image_kw["experimenter_ref"] = om.ExperimenterRef(id="Experimenter:0")
    if meta.slide.notes:
        image_kw["description"] = meta.slide.notes
    image = om.Image(id="Image:0", name=meta.name, acquisition_date=meta.acquired, pixels=pixels,
                     annotation_refs=[om.AnnotationRef(id=a.id) for a in annotations], **image_kw)
    return OME(creator=f"RetroScope {version}", images=[image], instruments=instruments,
               experimenters=experimenters,
               structured_annotations=om.StructuredAnnotations(map_annotations=annotations))


def _levels(h: int, w: int, tile: int) -> int:
    """Number of halvings until the image fits in one tile."""
    n = 0
    while max(h, w) > tile:
        h, w = (h + 1) // 2, (w + 1) // 2
        n += 1
    return n


def _downsample(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return cv2.resize(image, ((w + 1) // 2, (h + 1) // 2), interpolation=cv2.INTER_AREA)


def write_ome_tiff(path: Path, data: np.ndarray, meta: ImageMeta, *, pyramid: bool | None = False,
                   tile: int = DEFAULT_TILE, compression: str | None = "zlib",
                   hook: Callable[[str], None] | None = None) -> Path:
    """Write `data` — RGB uint8 `(rows, cols, 3)` or a stack `(planes, rows, cols, 3)` — as an OME-TIFF.

    `pyramid=True` writes a tiled image with SubIFD resolution levels (halvings down to one tile);
    `None` does so only for images larger than `PYRAMID_AUTO_PX`. The file appears whole or not at all.
    """
    path = Path(path)
    stack = _check_data(data)
    if tile < 16 or tile % 16:
        raise ValueError(f"tile: must be a multiple of 16, at least 16 (got {tile})")
    z, h, w, _ = stack.shape
    if pyramid is None:
        pyramid = max(h, w) > PYRAMID_AUTO_PX
    xml = build_ome(meta, stack.shape).to_xml().encode("utf-8")
    nbytes = stack.nbytes
    bigtiff = nbytes > 2**31
    common: dict[str, Any] = dict(photometric="rgb", planarconfig="contig", compression=compression,
                                  metadata=None)
    with atomic_file(path, hook=hook) as f:
        with tifffile.TiffWriter(f, bigtiff=bigtiff, ome=False) as tif:
            if not pyramid:
                for i in range(z):
                    tif.write(stack[i], description=xml if i == 0 else None, **common)
            else:
                n = _levels(h, w, tile)
                for i in range(z):
                    level = stack[i]
                    tif.write(level, description=xml if i == 0 else None, subifds=n, tile=(tile, tile),
                              **common)
                    for _ in range(n):
                        level = _downsample(level)
                        tif.write(level, subfiletype=1, tile=(tile, tile), **common)
    return path


@dataclass
class OmeTiffInfo:
    ome: OME
    shape: tuple[int, ...]  # (planes, rows, cols, 3)
    levels: int  # resolution levels including the full one

    def annotation(self, namespace: str) -> dict[str, str]:
        sa = self.ome.structured_annotations
        for a in (sa.map_annotations if sa is not None else []):
            if a.namespace == namespace:
                return {m.k: m.value for m in a.value.ms}
        return {}


def read_plane(path: Path, index: int) -> np.ndarray:
    """One plane `(rows, cols, 3)` of a stack file we wrote, read alone (a stack's other planes stay on disk)."""
    with tifffile.TiffFile(path) as tif:
        pages = tif.series[0].pages
        if not 0 <= index < len(pages):
            raise IndexError(f"plane: {index} is not one of the stack's planes 0-{len(pages) - 1}")
        return pages[index].asarray()


def read_ome_tiff(path: Path, *, pixels: bool = True) -> tuple[np.ndarray | None, OmeTiffInfo]:
    """The pixels `(planes, rows, cols, 3)` (or None) and the parsed OME metadata of a file we wrote."""
    with tifffile.TiffFile(path) as tif:
        xml = tif.pages[0].description
        series = tif.series[0]
        levels = len(series.levels)
        shape = series.shape
        data = series.asarray() if pixels else None
    ome = from_xml(xml)
    p = ome.images[0].pixels
    full = (p.size_z, p.size_y, p.size_x, 3)
    if data is not None:
        data = data.reshape(full)
    return data, OmeTiffInfo(ome=ome, shape=full if shape else full, levels=levels)
