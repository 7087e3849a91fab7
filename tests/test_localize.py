"""`locate` on a view that lies partly off the overview: scored over the overlap only, found at the right place,
and "not found" where the view is not on the overview (never a wrong location)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from retroscope.imaging.localize import locate

SLIDE = (1800, 3000)  # (h, w) px: the specimen, larger than the overview scanned of it
OV = (400, 600, 1300, 900)  # the overview: (x0, y0, w, h) of the slide
VIEW = (640, 360)  # (w, h) px


def _texture(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    coarse = cv2.resize(rng.random((h // 32 + 1, w // 32 + 1)).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    return np.clip(120 + 900 * (base - base.mean()) + 60 * (coarse - coarse.mean()), 0, 255).astype(np.float32)


def _rgb(g: np.ndarray) -> np.ndarray:
    u = np.clip(g, 0, 255).astype(np.uint8)
    return np.dstack([u, u, u])


def _view(slide: np.ndarray, centre: tuple[float, float], m: np.ndarray) -> np.ndarray:
    """What the camera sees with its centre at `centre` (slide px); `m`: slide px per view px."""
    w, h = VIEW
    c_in = np.array([(w - 1) / 2, (h - 1) / 2])
    aff = np.hstack([m, (np.array(centre) - m @ c_in)[:, None]]).astype(np.float32)
    return _rgb(cv2.warpAffine(slide, aff, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_REFLECT))


class _Overview:
    """A scanned region of the slide as locate sees it: its luma (blank, 255, where no tile reached), a coarse
    copy and where it has tiles; `blank` (x0, y0, w, h in overview px) is a tile the scan did not take."""

    def __init__(self, slide: np.ndarray, k: int = 2, blank: tuple[int, int, int, int] | None = None) -> None:
        x0, y0, w, h = OV
        self.img = slide[y0:y0 + h, x0:x0 + w].copy()
        self.cov = np.ones(self.img.shape, np.float32)
        if blank is not None:
            bx, by, bw, bh = blank
            self.img[by:by + bh, bx:bx + bw] = 255.0
            self.cov[by:by + bh, bx:bx + bw] = 0.0
        self.k = k
        self.coarse = cv2.resize(self.img, (w // k, h // k), interpolation=cv2.INTER_AREA)
        self.coarse_cov = (cv2.resize(self.cov, (w // k, h // k), interpolation=cv2.INTER_AREA) > 0.999).astype(
            np.float32)

    def _crop(self, src: np.ndarray, fill: float, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        out = np.full((h, w), fill, np.float32)
        xs, ys, xe, ye = max(0, x0), max(0, y0), min(src.shape[1], x0 + w), min(src.shape[0], y0 + h)
        if xe > xs and ye > ys:
            out[ys - y0:ye - y0, xs - x0:xe - x0] = src[ys:ye, xs:xe]
        return out

    def window(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        return self._crop(self.img, 255.0, x0, y0, w, h)

    def covered(self, x0: int, y0: int, w: int, h: int) -> np.ndarray:
        return self._crop(self.cov, 0.0, x0, y0, w, h)

    def locate(self, view: np.ndarray, m: np.ndarray, **kw):
        return locate(view, m, self.coarse, self.k, self.window, coarse_covered=self.coarse_cov,
                      covered=self.covered, **kw)


def _rot(scale: float, deg: float) -> np.ndarray:
    r = math.radians(deg)
    return scale * np.array([[math.cos(r), -math.sin(r)], [math.sin(r), math.cos(r)]])


@pytest.fixture(scope="module")
def slide() -> np.ndarray:
    return _texture(*SLIDE, seed=3)


@pytest.mark.parametrize("m", [np.eye(2), _rot(1.0, 2.5)], ids=["aligned", "rotated"])
@pytest.mark.parametrize("where", ["left", "bottom right corner"])
def test_a_view_half_off_the_overview_is_found_at_its_place(slide, m, where):
    ov = _Overview(slide)
    x0, y0, w, h = OV
    # the view's centre on the overview's left edge (half of it off), or 40% of it on the overview at a corner
    a = 0.63  # at the corner: this fraction of the view's width and of its height on the overview
    centre = (x0 + 0.37, y0 + 431.6) if where == "left" else (x0 + w + (0.5 - a) * VIEW[0] + 0.3,
                                                                y0 + h + (0.5 - a) * VIEW[1] - 0.6)
    loc = ov.locate(_view(slide, centre, m), m)
    assert loc.found, loc
    assert math.hypot(loc.x_px - (centre[0] - x0), loc.y_px - (centre[1] - y0)) < 0.5, loc
    assert 0.3 < loc.overlap < 0.55 and loc.score > 0.8, loc


def test_a_view_partly_over_a_tile_the_scan_did_not_take_is_found(slide):
    x0, y0, w, h = OV
    ov = _Overview(slide, blank=(700, 0, 600, 450))  # the top-right tile missing: blank, not covered
    centre = (x0 + 700.0 + 40.2, y0 + 300.7)  # the view's right half over the missing tile
    loc = ov.locate(_view(slide, centre, np.eye(2)), np.eye(2))
    assert loc.found, loc
    assert math.hypot(loc.x_px - (centre[0] - x0), loc.y_px - (centre[1] - y0)) < 0.5, loc


def test_a_view_not_on_the_overview_is_not_found(slide):
    ov = _Overview(slide)
    x0, y0, w, h = OV
    elsewhere = _texture(*SLIDE, seed=11)  # another specimen
    for view in (_view(elsewhere, (x0 + 650.0, y0 + 450.0), np.eye(2)),  # where the overview is, another slide
                 _view(slide, (x0 + w + 0.5 * VIEW[0] + 300, y0 + 450.0), np.eye(2)),  # beside the overview
                 _view(slide, (x0 + (0.2 - 0.5) * VIEW[0], y0 + 450.0), np.eye(2))):  # 20% on it
        loc = ov.locate(view, np.eye(2))
        assert not loc.found and loc.reason, loc
        assert loc.score < 0.35, loc


def test_near_searches_around_a_known_place_only(slide):
    ov = _Overview(slide)
    x0, y0, w, h = OV
    centre = (x0 + 912.4, y0 + 377.8)
    view = _view(slide, centre, np.eye(2))
    at = ov.locate(view, np.eye(2), near=(centre[0] - x0 + 31.0, centre[1] - y0 - 22.0, 60.0))
    assert at.found and math.hypot(at.x_px - (centre[0] - x0), at.y_px - (centre[1] - y0)) < 0.5, at
    away = ov.locate(view, np.eye(2), near=(centre[0] - x0 - 300.0, centre[1] - y0, 60.0))  # the prior wrong
    assert not away.found and away.score < 0.35, away
