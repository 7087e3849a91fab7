"""Preview pictures (PNG) from the tessellated solids, drawn with matplotlib's mplot3d (no display needed).

One Poly3DCollection per picture, so that matplotlib sorts every triangle by depth together; flat shading
from a fixed light.
"""

from __future__ import annotations

from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

import build123d as bd
import numpy as np

from retroscope.atomic import write_bytes_atomic

PRINTED = (0.95, 0.55, 0.15)
HARDWARE = (0.25, 0.3, 0.4)
MICROSCOPE = (0.78, 0.8, 0.84)


@dataclass
class Drawable:
    shape: bd.Shape
    color: tuple[float, float, float]
    alpha: float = 1.0


def _triangles(shape: bd.Shape, tolerance: float) -> np.ndarray:
    verts, tris = shape.tessellate(tolerance, 0.3)
    if not tris:
        return np.zeros((0, 3, 3))
    v = np.array([(p.X, p.Y, p.Z) for p in verts])
    return v[np.array(tris)]


def render(drawables: list[Drawable], path: Path, title: str, view: tuple[float, float] = (24, -58),
           tolerance: float = 0.2, size_px: tuple[int, int] = (1000, 800),
           bounds: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    light = np.array([0.4, -0.5, 0.8])
    light /= np.linalg.norm(light)
    polys, colors = [], []
    for d in drawables:
        if bounds is not None:
            bb = d.shape.bounding_box()
            lo, hi = np.array([bb.min.X, bb.min.Y, bb.min.Z]), np.array([bb.max.X, bb.max.Y, bb.max.Z])
            if np.any(hi < bounds[0]) or np.any(lo > bounds[1]):
                continue
        tri = _triangles(d.shape, tolerance)
        if not len(tri):
            continue
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        shade = 0.45 + 0.55 * np.abs(n @ light)
        rgb = np.clip(np.array(d.color)[None, :] * shade[:, None], 0, 1)
        rgba = np.concatenate([rgb, np.full((len(tri), 1), d.alpha)], axis=1)
        polys.append(tri)
        colors.append(rgba)
    fig = plt.figure(figsize=(size_px[0] / 100, size_px[1] / 100), dpi=100)
    ax = fig.add_subplot(projection="3d")
    if polys:
        allp = np.concatenate(polys)
        coll = Poly3DCollection(allp, facecolors=np.concatenate(colors), edgecolors="none", linewidths=0)
        ax.add_collection3d(coll)
        pts = allp.reshape(-1, 3)
        lo, hi = (bounds if bounds is not None else (pts.min(axis=0), pts.max(axis=0)))
        lo, hi = np.maximum(lo, pts.min(axis=0)), np.minimum(hi, pts.max(axis=0))
        span = np.maximum(hi - lo, 1e-3)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_zlim(lo[2], hi[2])
        ax.set_box_aspect(tuple(span))
    ax.view_init(elev=view[0], azim=view[1])
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title)
    fig.tight_layout()
    buf = BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_bytes_atomic(path, buf.getvalue())
