"""Specimens of the virtual microscope: what lies on the slide, as transmittance in specimen µm.

A specimen is made lazily in square tiles at the resolution each objective needs (one level per pixel scale)
and cached, so a 40x frame never comes from more than about twice its own pixel count. Tiles are RGB uint8
transmittance (255 = clear glass). Kinds: a procedural H&E section, a stage micrometer, a grid target, and
any picture at a given µm/px. Outside the specimen there is glass with dust.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from retroscope.sim import procedural as pn
from retroscope.sim.config import SpecimenConfig

TILE = 512  # px per tile side at every level

# Optical densities per unit stain (Ruifrok & Johnston), RGB.
OD_HEMATOXYLIN = np.array([0.650, 0.704, 0.286], np.float32)
OD_EOSIN = np.array([0.072, 0.990, 0.105], np.float32)
OD_GREY = np.array([1.0, 1.0, 1.0], np.float32)
GLASS_OD = 0.02
# Nuclei: semi-axis a = 2.4 + 2.2 u² µm, b = a (0.55 + 0.4 u), darkness (120 + 120 u) / 255, u uniform:
# E[π a b · darkness] = π · E[a²] · 0.75 · 0.706 with E[a²] = 2.4² + 2·2.4·2.2/3 + 2.2²/5.
NUCLEUS_MEAN_COVER_UM2 = math.pi * (2.4 ** 2 + 2 * 2.4 * 2.2 / 3 + 2.2 ** 2 / 5) * 0.75 * (180.0 / 255.0)
NUCLEI_MEAN_FIELD_UPP = 8.0  # µm/px from which nuclei are drawn as their expected coverage
RIDGE_MEAN = 0.19  # mean of (1 - |2v - 1|)^6 for value noise v (measured over a large area)


def _od_to_transmittance(od: np.ndarray) -> np.ndarray:
    """(rows, cols, 3) optical density -> uint8 transmittance."""
    return np.clip(np.exp(-od) * 255.0 + 0.5, 0, 255).astype(np.uint8)


class Specimen:
    """Base: tiles of RGB transmittance for one depth layer, in specimen coordinates."""

    def __init__(self, cfg: SpecimenConfig, seed: int) -> None:
        self.cfg = cfg
        self.seed = seed
        self.half_extent_um = (cfg.extent_mm[0] * 500.0, cfg.extent_mm[1] * 500.0)

    @property
    def n_layers(self) -> int:
        return 1

    def layer_depths_um(self) -> list[float]:
        return [0.0]

    def make_tile(self, um_per_px: float, layer: int, tx: int, ty: int) -> np.ndarray:
        """Tile (tx, ty) at this level covers x in [tx, tx+1) * TILE * um_per_px (same for y)."""
        x0, y0 = tx * TILE * um_per_px, ty * TILE * um_per_px
        od = np.zeros((TILE, TILE, 3), np.float32)
        od += GLASS_OD
        self._add_dust(od, x0, y0, um_per_px)
        self.add_content(od, x0, y0, um_per_px, layer)
        return _od_to_transmittance(od)

    def add_content(self, od, x0, y0, um_per_px, layer) -> None:
        raise NotImplementedError

    def inside(self, x_um: np.ndarray, y_um: np.ndarray) -> np.ndarray:
        hx, hy = self.half_extent_um
        return (np.abs(x_um) <= hx) & (np.abs(y_um) <= hy)

    def _add_dust(self, od, x0, y0, upp) -> None:
        """Sparse grey specks on the glass, everywhere (dust does not care about the section)."""
        cell = 150.0
        cover = np.zeros((TILE, TILE), np.float32)
        for cx, cy, u in _cells(x0, y0, upp, cell, margin_um=12.0, seed=self.seed + 101, n_hash=5):
            keep = u[0] < 0.12
            if not keep.any():
                continue
            px = (cx + u[1] * cell)[keep]
            py = (cy + u[2] * cell)[keep]
            r = (1.0 + 9.0 * u[3] ** 3)[keep]
            dark = (60 + 160 * u[4])[keep]
            cover += _draw_ellipses(px, py, r, r * 0.8, np.zeros_like(r), dark, x0, y0, upp)
        od += _cover_od(cover, 1.2 * OD_GREY)


def _cells(x0, y0, upp, cell_um, margin_um, seed, n_hash):
    """Jittered-grid cells overlapping a tile (+ margin): yields (cell x, cell y, hashes[n_hash]) arrays."""
    span = TILE * upp
    i0, i1 = math.floor((x0 - margin_um) / cell_um), math.floor((x0 + span + margin_um) / cell_um)
    j0, j1 = math.floor((y0 - margin_um) / cell_um), math.floor((y0 + span + margin_um) / cell_um)
    ii, jj = np.meshgrid(np.arange(i0, i1 + 1), np.arange(j0, j1 + 1))
    ii, jj = ii.ravel(), jj.ravel()
    u = np.stack([pn.hash01(ii, jj, seed + 13 * k) for k in range(n_hash)])
    yield ii * cell_um, jj * cell_um, u


_SHIFT = 4  # cv2 drawing with 1/16 px precision


def _draw_ellipses(x_um, y_um, a_um, b_um, angle_deg, value, x0, y0, upp) -> np.ndarray:
    """Coverage (0-1, times value/255) of filled ellipses on a tile, area-true at every level.

    Ellipses of a pixel or more are drawn anti-aliased; smaller ones are splatted with their area onto the
    nearest pixels (bilinear), so a coarse level sees the same mean as a fine one."""
    f = 1 << _SHIFT
    canvas = np.zeros((TILE, TILE), np.uint8)
    px, py = (x_um - x0) / upp - 0.5, (y_um - y0) / upp - 0.5
    big = np.minimum(a_um, b_um) / upp >= 1.0
    cx, cy = np.round(px * f).astype(np.int64), np.round(py * f).astype(np.int64)
    ax, bx = np.round(a_um / upp * f).astype(np.int64), np.round(b_um / upp * f).astype(np.int64)
    for i in np.flatnonzero(big):
        cv2.ellipse(canvas, (int(cx[i]), int(cy[i])), (int(ax[i]), int(bx[i])), float(angle_deg[i]),
                    0, 360, int(value[i]), -1, cv2.LINE_AA, _SHIFT)
    cover = canvas.astype(np.float32) * (1.0 / 255.0)
    small = ~big
    if small.any():
        area = (math.pi * a_um[small] * b_um[small] / (upp * upp)) * (value[small] / 255.0)
        sx, sy = px[small], py[small]
        ix, iy = np.floor(sx).astype(np.int64), np.floor(sy).astype(np.int64)
        fx, fy = sx - ix, sy - iy
        for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy),
                            (1, 1, fx * fy)):
            jx, jy = ix + dx, iy + dy
            ok = (jx >= 0) & (jx < TILE) & (jy >= 0) & (jy < TILE)
            np.add.at(cover, (jy[ok], jx[ok]), (area * wgt)[ok].astype(np.float32))
    return np.minimum(cover, 1.0)


def _cover_od(cover: np.ndarray, od_full: np.ndarray) -> np.ndarray:
    """Optical density of a pixel that a share `cover` of an absorber with density `od_full` covers.

    Transmittance mixes linearly with the covered area, so levels agree in brightness."""
    return -np.log1p(-np.clip(cover, 0.0, 1.0)[..., None] * (1.0 - np.exp(-od_full)))


class TissueSpecimen(Specimen):
    """A procedural H&E section: pink stroma with fibres, purple nuclei, white lumina, glass around it."""

    def __init__(self, cfg: SpecimenConfig, seed: int) -> None:
        super().__init__(cfg, seed)
        self._depths = list(cfg.layers_um)
        # Thresholds that give the configured tissue share, found once on a coarse sample of the extent.
        hx, hy = self.half_extent_um
        gx, gy = np.meshgrid(np.linspace(-hx, hx, 160), np.linspace(-hy, hy, 160))
        blob = self._blob_points(gx, gy)
        lumen = self._lumen_points(gx, gy)
        self.lumen_level = float(np.quantile(lumen, 0.86))  # lumina: ~14% of the tissue's outline
        open_share = float(np.mean(lumen <= self.lumen_level))
        share = min(cfg.tissue_fraction / max(open_share, 1e-6), 1.0)
        self.blob_level = float(np.quantile(blob, 1.0 - share)) if share < 1.0 else -1.0

    @property
    def n_layers(self) -> int:
        return len(self._depths)

    def layer_depths_um(self) -> list[float]:
        return list(self._depths)

    # Low-frequency fields, evaluable both on tiles and at points (nucleus centres).
    def _blob_points(self, x, y):
        return pn.fbm_points(x, y, 3000.0, 4, self.seed + 1)

    def _lumen_points(self, x, y):
        return pn.fbm_points(x, y, 420.0, 3, self.seed + 2)

    def tissue_points(self, x, y) -> np.ndarray:
        """1 where tissue is (inside the extent, in the section's outline, not in a lumen), else 0."""
        t = (self._blob_points(x, y) > self.blob_level) & (self._lumen_points(x, y) <= self.lumen_level)
        return t & self.inside(x, y)

    def _tissue_grid(self, x0, y0, upp):
        shape = (TILE, TILE)
        blob = pn.fbm_grid(x0, y0, upp, shape, 3000.0, 4, self.seed + 1)
        lumen = pn.fbm_grid(x0, y0, upp, shape, 420.0, 3, self.seed + 2)
        edge = 0.004  # soft edges, a few µm wide
        mask = pn.smoothstep(self.blob_level - edge, self.blob_level + edge, blob)
        mask *= 1.0 - pn.smoothstep(self.lumen_level - edge, self.lumen_level + edge, lumen)
        xs = x0 + (np.arange(TILE) + 0.5) * upp
        ys = y0 + (np.arange(TILE) + 0.5) * upp
        hx, hy = self.half_extent_um
        mask *= (np.abs(xs)[None, :] <= hx) & (np.abs(ys)[:, None] <= hy)
        # Distance to a lumen edge, in field units: the epithelium lining it is denser in nuclei.
        return mask.astype(np.float32)

    def add_content(self, od, x0, y0, upp, layer) -> None:
        n = self.n_layers
        lseed = self.seed + 1000 * (layer + 1)
        shape = (TILE, TILE)
        tissue = self._tissue_grid(x0, y0, upp)
        # Stroma: eosin, patchy, with fibres (ridges of value noise). Split between the layers.
        patch = pn.fbm_grid(x0, y0, upp, shape, 80.0, 4, lseed + 3)
        ridge = np.zeros(shape, np.float32)
        kept = pn.octave_cells(36.0, 2, upp)
        for cell, w in kept:
            v = pn.value_noise_grid(x0, y0, upp, shape, cell, lseed + 4 + int(cell))
            ridge += w * (1.0 - np.abs(2.0 * v - 1.0)) ** 6
        ridge += RIDGE_MEAN * (1.5 - sum(w for _, w in kept))  # unresolved fibres: their mean density
        eosin = tissue * (0.30 + 0.45 * patch + 0.55 * ridge) / n
        od += eosin[..., None] * OD_EOSIN
        od += (tissue * (0.06 / n))[..., None] * OD_HEMATOXYLIN
        # Nuclei: one candidate per 10 µm cell, kept where the tissue is and the local density allows.
        cell = 10.0
        if upp >= NUCLEI_MEAN_FIELD_UPP:
            # Too coarse to see single nuclei (a pixel spans many cells): their expected coverage. This keeps
            # levels used for strong defocus cheap and agrees with the fine levels in mean.
            density = 0.15 + 0.75 * pn.fbm_grid(x0, y0, upp, shape, 300.0, 2, lseed + 6) ** 2
            keep = np.minimum(density * (1.4 / math.sqrt(n)), 1.0)
            nuclei = (keep * NUCLEUS_MEAN_COVER_UM2 / cell ** 2 * tissue).astype(np.float32)
            od += _cover_od(nuclei, 1.5 * OD_HEMATOXYLIN)
            return
        nuclei = np.zeros(shape, np.float32)
        for cx, cy, u in _cells(x0, y0, upp, cell, margin_um=8.0, seed=lseed + 5, n_hash=7):
            px, py = cx + u[1] * cell, cy + u[2] * cell
            density = 0.15 + 0.75 * pn.fbm_points(px, py, 300.0, 2, lseed + 6) ** 2
            keep = (u[0] < density * (1.4 / math.sqrt(n))) & self.tissue_points(px, py)
            if not keep.any():
                continue
            a = (2.4 + 2.2 * u[3] ** 2)[keep]
            b = a * (0.55 + 0.4 * u[4][keep])
            dark = (120 + 120 * u[6])[keep]
            nuclei += _draw_ellipses(px[keep], py[keep], a, b, 180.0 * u[5][keep], dark, x0, y0, upp)
        if 1.2 >= 2 * upp:  # chromatin texture, only where the level resolves it (mean factor 1)
            chrom = pn.fbm_grid(x0, y0, upp, shape, 1.6, 2, lseed + 8)
            nuclei *= 0.55 + 0.9 * chrom
        od += _cover_od(nuclei, 1.5 * OD_HEMATOXYLIN)


class MicrometerSpecimen(Specimen):
    """A stage micrometer: crossed rulers through the origin, 10 µm divisions, numbered every 100 µm.

    The numbers (0.1 mm units) make each 100 µm mark unique, so registration cannot slip by a period.
    """

    line_um = 2.0
    minor_um, mid_um, major_um = 30.0, 50.0, 80.0  # tick lengths: every 10, 50, 100 µm

    def add_content(self, od, x0, y0, upp, layer) -> None:
        cover = np.zeros((TILE, TILE), np.float32)
        xs = x0 + np.arange(TILE + 1) * upp  # pixel edges
        ys = y0 + np.arange(TILE + 1) * upp
        hx, hy = self.half_extent_um
        for horizontal in (True, False):
            along, across = (xs, ys) if horizontal else (ys, xs)
            half_len = hx if horizontal else hy
            k0 = max(math.floor((along[0] - self.line_um) / 10.0), -math.floor(half_len / 10.0))
            k1 = min(math.ceil((along[-1] + self.line_um) / 10.0), math.floor(half_len / 10.0))
            for k in range(k0, k1 + 1):
                length = self.major_um if k % 10 == 0 else self.mid_um if k % 5 == 0 else self.minor_um
                pa = _coverage(along, k * 10.0 - self.line_um / 2, k * 10.0 + self.line_um / 2)
                pc = _coverage(across, -length, 0.0)
                if not pa.any() or not pc.any():
                    continue
                cover += (pc[:, None] * pa[None, :]) if horizontal else (pa[:, None] * pc[None, :])
            # The ruler's base line.
            pa = _coverage(along, -half_len, half_len)
            pc = _coverage(across, 0.0, self.line_um)
            cover += (pc[:, None] * pa[None, :]) if horizontal else (pa[:, None] * pc[None, :])
        self._numbers(cover, x0, y0, upp)
        od += _cover_od(cover, 2.0 * OD_GREY)

    def _numbers(self, cover, x0, y0, upp) -> None:
        """Numbers under the x ruler's and beside the y ruler's 100 µm marks, drawn at this level's scale."""
        height_um = 24.0
        scale = height_um / upp / 22.0  # Hershey simplex is about 22 px tall at scale 1
        if height_um / upp < 6:  # too small to be legible: a dot keeps the mark aperiodic
            scale = None
        hx, hy = self.half_extent_um
        span = TILE * upp
        canvas = np.zeros((TILE, TILE), np.uint8)
        for horizontal in (True, False):
            lo, hi = (x0, x0 + span) if horizontal else (y0, y0 + span)
            half_len = hx if horizontal else hy
            for k in range(math.floor((lo - 200) / 100), math.ceil((hi + 200) / 100) + 1):
                pos = k * 100.0
                if abs(pos) > half_len or (k == 0 and not horizontal):  # one "0", on the x ruler
                    continue
                text = str(abs(k))
                if horizontal:
                    tx, ty = pos - 8.0 * len(text), self.line_um + 10.0 + height_um
                else:
                    tx, ty = self.line_um + 10.0, pos + height_um / 2
                org = (int(round((tx - x0) / upp)), int(round((ty - y0) / upp)))
                if scale is None:
                    cv2.circle(canvas, org, 1, 60, -1)  # about the ink share of the glyphs
                else:
                    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, 255,
                                max(1, int(round(3.0 / upp))), cv2.LINE_AA)
        cover += canvas.astype(np.float32) / 255.0


class GridSpecimen(Specimen):
    """A square grid target: 2 µm lines every 50 µm, both ways, over the extent."""

    pitch_um, line_um = 50.0, 2.0

    def add_content(self, od, x0, y0, upp, layer) -> None:
        xs = x0 + np.arange(TILE + 1) * upp
        ys = y0 + np.arange(TILE + 1) * upp
        hx, hy = self.half_extent_um
        px = _periodic_coverage(xs, self.pitch_um, self.line_um) * _coverage(xs, -hx, hx)
        py = _periodic_coverage(ys, self.pitch_um, self.line_um) * _coverage(ys, -hy, hy)
        inside = _coverage(ys, -hy, hy)[:, None] * _coverage(xs, -hx, hx)[None, :]
        cover = np.maximum(px[None, :] * inside, py[:, None] * inside)
        od += _cover_od(cover, 1.6 * OD_GREY)


class ImageSpecimen(Specimen):
    """Any picture laid on the slide, centred on the origin, at `image_um_per_px`."""

    def __init__(self, cfg: SpecimenConfig, seed: int) -> None:
        super().__init__(cfg, seed)
        img = cv2.imread(str(Path(cfg.image_path).expanduser()), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"specimen.image_path: cannot read an image from {cfg.image_path}")
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        self._od = -np.log(np.maximum(rgb.astype(np.float32), 1.0) / 255.0)
        self._upp = cfg.image_um_per_px
        h, w = rgb.shape[:2]
        self._origin = (-w * self._upp / 2, -h * self._upp / 2)
        self.half_extent_um = (w * self._upp / 2, h * self._upp / 2)
        self._pyramid = [self._od]  # halvings, for levels coarser than the picture
        while min(self._pyramid[-1].shape[:2]) > 32:
            self._pyramid.append(cv2.pyrDown(self._pyramid[-1]))

    def add_content(self, od, x0, y0, upp, layer) -> None:
        level = min(int(math.floor(math.log2(max(upp / self._upp, 1.0)))), len(self._pyramid) - 1)
        src, src_upp = self._pyramid[level], self._upp * 2 ** level
        s = upp / src_upp
        ox, oy = (x0 - self._origin[0]) / src_upp, (y0 - self._origin[1]) / src_upp
        m = np.array([[s, 0, ox + 0.5 * s - 0.5], [0, s, oy + 0.5 * s - 0.5]], np.float64)
        od += cv2.warpAffine(src, m, (TILE, TILE), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))


def _coverage(edges: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Share of each pixel (between consecutive edges) covered by the interval [lo, hi]."""
    a = np.clip(edges[:-1], lo, hi)
    b = np.clip(edges[1:], lo, hi)
    return ((b - a) / (edges[1:] - edges[:-1])).astype(np.float32)


def _periodic_coverage(edges: np.ndarray, pitch: float, width: float) -> np.ndarray:
    k0, k1 = math.floor(edges[0] / pitch) - 1, math.ceil(edges[-1] / pitch) + 1
    out = np.zeros(edges.size - 1, np.float32)
    for k in range(k0, k1 + 1):
        out += _coverage(edges, k * pitch - width / 2, k * pitch + width / 2)
    return np.clip(out, 0, 1)


def make_specimen(cfg: SpecimenConfig, seed: int) -> Specimen:
    kinds = {"tissue": TissueSpecimen, "micrometer": MicrometerSpecimen, "grid": GridSpecimen,
             "image": ImageSpecimen}
    return kinds[cfg.kind](cfg, seed)


def _code_id() -> str:
    """The specimen code's own fingerprint: a tile kept on disk by other code is not this code's tile."""
    return hashlib.sha1(Path(__file__).read_bytes() + Path(pn.__file__).read_bytes()).hexdigest()


_CODE_ID = _code_id()


class TileCache:
    """Lazily made tiles, least recently used dropped past `max_bytes`. Thread-safe.

    With `disk_dir` (a benchmark's work folder) every tile made is also kept there, named by the specimen's
    configuration, seed, level and tile, and read back instead of made again (by this or a later process):
    the same bytes, a tenth of the time (making a 512² tissue tile takes 0.6–1.3 s)."""

    def __init__(self, specimen: Specimen, max_bytes: int = 1 << 30, disk_dir: Path | None = None) -> None:
        self.specimen = specimen
        self.max_tiles = max(16, max_bytes // (TILE * TILE * 3))
        self._tiles: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()
        self.made = 0
        self.read_from_disk = 0
        self.disk_dir = disk_dir

    def _disk_path(self, um_per_px: float, layer: int, tx: int, ty: int) -> Path | None:
        if self.disk_dir is None or isinstance(self.specimen, ImageSpecimen):  # a picture may change on disk
            return None
        ident = repr((_CODE_ID, type(self.specimen).__name__, self.specimen.cfg, self.specimen.seed, TILE))
        name = hashlib.sha1(ident.encode()).hexdigest()[:16]
        return Path(self.disk_dir) / name / f"{um_per_px!r}_{layer}_{tx}_{ty}.npy"

    def _make(self, um_per_px: float, layer: int, tx: int, ty: int) -> np.ndarray:
        path = self._disk_path(um_per_px, layer, tx, ty)
        if path is not None and path.exists():
            try:
                t = np.load(path)
                if t.shape == (TILE, TILE, 3) and t.dtype == np.uint8:
                    self.read_from_disk += 1
                    return t
            except (OSError, ValueError):  # a torn or foreign file: made again and rewritten
                pass
        t = self.specimen.make_tile(um_per_px, layer, tx, ty)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp")
            with open(tmp, "wb") as fh:
                np.save(fh, t)
            os.replace(tmp, path)  # atomic: processes sharing the folder never read half a tile
        return t

    def tile(self, um_per_px: float, layer: int, tx: int, ty: int) -> np.ndarray:
        key = (um_per_px, layer, tx, ty)
        with self._lock:
            t = self._tiles.get(key)
            if t is not None:
                self._tiles.move_to_end(key)
                return t
        t = self._make(um_per_px, layer, tx, ty)
        with self._lock:
            self._tiles[key] = t
            self.made += 1
            while len(self._tiles) > self.max_tiles:
                self._tiles.popitem(last=False)
        return t

    def region(self, um_per_px: float, layer: int, col0: int, row0: int, cols: int, rows: int,
               out: np.ndarray | None = None) -> np.ndarray:
        """Level pixels [row0, row0+rows) x [col0, col0+cols) of one layer, assembled from tiles (into `out`)."""
        if out is None or out.shape != (rows, cols, 3):
            out = np.empty((rows, cols, 3), np.uint8)
        for ty in range(row0 // TILE, (row0 + rows - 1) // TILE + 1):
            for tx in range(col0 // TILE, (col0 + cols - 1) // TILE + 1):
                t = self.tile(um_per_px, layer, tx, ty)
                r0, c0 = max(row0, ty * TILE), max(col0, tx * TILE)
                r1, c1 = min(row0 + rows, (ty + 1) * TILE), min(col0 + cols, (tx + 1) * TILE)
                out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = t[r0 - ty * TILE:r1 - ty * TILE,
                                                                  c0 - tx * TILE:c1 - tx * TILE]
        return out
