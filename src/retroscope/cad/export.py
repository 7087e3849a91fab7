"""Writing the parts: STEP (for CAD), STL and 3MF (for slicers), each file atomically."""

from __future__ import annotations

import os
from io import BytesIO
from pathlib import Path

import build123d as bd

from retroscope.atomic import fsync_dir, temp_name, write_bytes_atomic

STL_TOLERANCE_MM = 0.01  # chordal deviation of the meshes: well under the clearances (0.1 mm and up)
ANGULAR_TOLERANCE_RAD = 0.2


def _write_via_temp(path: Path, write) -> None:
    tmp = temp_name(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)


def write_step(shape: bd.Shape, path: Path, label: str) -> None:
    shape = shape.moved(bd.Location())  # a copy: the label is the product name in the STEP file
    shape.label = label
    buf = BytesIO()
    if not bd.export_step(shape, buf):
        raise RuntimeError(f"STEP export failed for {path.name}")
    write_bytes_atomic(path, buf.getvalue())


def write_stl(shape: bd.Shape, path: Path) -> None:
    def w(tmp: Path) -> None:
        if not bd.export_stl(shape, str(tmp), tolerance=STL_TOLERANCE_MM, angular_tolerance=ANGULAR_TOLERANCE_RAD):
            raise RuntimeError(f"STL export failed for {path.name}")

    _write_via_temp(path, w)


def write_3mf(shape: bd.Shape, path: Path, name: str) -> None:
    mesher = bd.Mesher(unit=bd.Unit.MM)
    mesher.add_shape(shape, linear_deflection=STL_TOLERANCE_MM, angular_deflection=ANGULAR_TOLERANCE_RAD,
                     part_number=name)
    buf = BytesIO()
    mesher.write_stream(buf, "3mf")
    write_bytes_atomic(path, buf.getvalue())


def write_part(shape: bd.Shape, out_dir: Path, key: str, title: str) -> dict[str, Path]:
    """`key`.step, `key`.stl and `key`.3mf in `out_dir`; returns the paths by format."""
    paths = {"step": out_dir / f"{key}.step", "stl": out_dir / f"{key}.stl", "3mf": out_dir / f"{key}.3mf"}
    write_step(shape, paths["step"], title)
    write_stl(shape, paths["stl"])
    write_3mf(shape, paths["3mf"], key)
    return paths


def read_step(path: Path) -> bd.Shape:
    return bd.import_step(str(path))
