"""Parametric, printable adapters from a microscope's measurement sheet (issue 9).

`retroscope cad build SHEET.toml --out DIR` turns a measurement sheet (see `sheet` and docs/cad.md) into
STL, 3MF and STEP parts, preview pictures and a report with derived dimensions, a bill of materials and
checks measured on the written solids. Stands alone: it needs the `cad` extra (build123d, bd_warehouse,
trimesh) and nothing else of retroscope but `retroscope.atomic`.
"""

from importlib import resources
from pathlib import Path


def example_sheets() -> dict[str, Path]:
    """The shipped example sheets by name (file stem)."""
    folder = resources.files("retroscope.cad") / "examples"
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}
