"""Stitching core on synthetic tiles cut from a known texture at known subpixel positions."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from retroscope.imaging.blend import render_mosaic, seam_contrast
from retroscope.imaging.flatfield import FlatFieldError, estimate_flat, gain_from_tiles
from retroscope.imaging.stitch import (PairShift, candidate_pairs, overlap_windows, position_errors, register_pair,
                                       solve_positions, stitch_positions)

H, W = 360, 640


def texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.random((h // 8 + 1, w // 8 + 1)).astype(np.float32)
    base = cv2.GaussianBlur(cv2.resize(base, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 3)
    fine = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.2)
    img = 70 + 110 * (base - base.min()) / np.ptp(base) + 250 * (fine - fine.mean())
    return img


def vignetting(h: int, w: int, corner: float = 0.25) -> np.ndarray:
    x = (np.arange(w) - (w - 1) / 2) / ((w - 1) / 2)
    y = (np.arange(h) - (h - 1) / 2) / ((h - 1) / 2)
    return (1 - corner * (x[None, :] ** 2 + y[:, None] ** 2) / 2).astype(np.float32)


def make_scan(rows=4, cols=4, overlap=0.3, stage_sd=15.0, seed=1, vignette=0.0, blank=None):
    """Tiles (RGB uint8), true positions and stage-predicted positions (with errors)."""
    rng = np.random.default_rng(seed)
    step = np.array([W * (1 - overlap), H * (1 - overlap)])
    big = texture(int(H + step[1] * (rows - 1) + 300), int(W + step[0] * (cols - 1) + 300), seed)
    if blank is not None:  # a flat region (empty glass) over some tiles
        for (r, c) in blank:
            y, x = int(150 + r * step[1]), int(150 + c * step[0])
            big[y - 40:y + H + 40, x - 40:x + W + 40] = 230.0
    vig = vignetting(H, W, vignette)
    tiles, truth, pred = [], [], []
    for r in range(rows):
        for c in range(cols):
            nominal = np.array([150 + c * step[0], 150 + r * step[1]])
            p = nominal + rng.normal(0, stage_sd, 2)
            m = np.float32([[1, 0, -p[0]], [0, 1, -p[1]]])
            t = cv2.warpAffine(big, m, (W, H), flags=cv2.INTER_LINEAR) * vig
            t = np.clip(t + rng.normal(0, 2.5, t.shape), 0, 255).astype(np.uint8)
            tiles.append(np.dstack([t, t, t]))
            truth.append(p)
            pred.append(nominal)
    return tiles, np.array(truth), np.array(pred)


def test_overlap_windows_prior_matches_content():
    img = texture(400, 900)
    a = img[0:H, 0:W]
    b = img[5:5 + H, 500:500 + W]  # tile j at (500, 5) from tile i
    sa, sb, prior = overlap_windows((500.0, 5.0), (H, W), 32)
    ca, cb = a[sa], b[sb]
    # with the exact offset, the content shift between the crops is the prior
    px, py = int(prior[0]), int(prior[1])
    ys, xs = np.mgrid[40:100, 40:80]
    assert np.allclose(ca[ys, xs], cb[ys + py, xs + px], atol=1e-4)


def test_pair_offset_subpixel():
    tiles, truth, pred = make_scan(1, 2, stage_sd=0.0)
    true_off = truth[1] - truth[0]
    ps = register_pair(tiles[0], tiles[1], tuple(pred[1] - pred[0] + [12.0, -9.0]))
    assert ps.accepted, ps.reason
    assert np.hypot(*(np.array(ps.offset) - true_off)) < 0.2
    assert ps.quality > 0.8


def test_global_solve_meets_accuracy_and_reports_everything():
    tiles, truth, pred = make_scan(4, 4, stage_sd=8.0)
    t0 = time.perf_counter()
    al = stitch_positions(tiles, pred, (H, W))
    assert time.perf_counter() - t0 < 10
    err = position_errors(al.positions, truth)
    assert err.mean() < 0.15 and err.max() < 0.5, err
    assert len(al.pairs) == 24 and al.unregistered == []
    assert al.summary()["pairs_used"] == 24


def _scan_with_a_wrong_pair(ddx: float, ddy: float, quality: float | None = None):
    """A registered 3×3 scan whose pair (4, 5) is then made (ddx, ddy) px wrong (its quality kept or set):
    (truth, predicted positions, pairs, the wrong pair's index)."""
    tiles, truth, pred = make_scan(3, 3, stage_sd=5.0)
    pairs = list(stitch_positions(tiles, pred, (H, W)).pairs)
    k = next(n for n, p in enumerate(pairs) if (p.i, p.j) == (4, 5))
    bad = pairs[k]
    pairs[k] = PairShift(bad.i, bad.j, bad.predicted, (bad.offset[0] + ddx, bad.offset[1] + ddy),
                         bad.quality if quality is None else quality, True, 0.0, True)
    return truth, pred, pairs, k


def test_outlier_pair_is_rejected_by_the_global_solve():
    truth, pred, pairs, k = _scan_with_a_wrong_pair(9.0, -7.0, quality=0.95)
    al2 = solve_positions(pred, pairs)
    assert k in al2.outliers
    err = position_errors(al2.positions, truth)
    assert err.max() < 0.5


def test_outlier_whose_misfit_is_shared_by_its_loops_is_rejected():
    # a pair 2.5 px off in a 3×3 grid leaves a residual of about half that on itself (its loops share the
    # rest), under the 1.5 px outlier threshold; left out, it misses by its whole error (a 20×20 scan: a 3.8 px
    # pair over glass pulled two tiles 1-2 px)
    truth, pred, pairs, k = _scan_with_a_wrong_pair(2.0, -1.5)
    assert solve_positions(pred, pairs, max_rejections=0).residual_max_px < 1.5  # hidden from a plain test
    al2 = solve_positions(pred, pairs)
    assert al2.outliers == [k]
    assert position_errors(al2.positions, truth).max() < 0.3


def test_tile_without_good_neighbour_is_anchored_to_the_stage():
    # the whole middle of the scan is empty glass: its pairs are rejected, its tiles stay at the stage position
    tiles, truth, pred = make_scan(3, 3, stage_sd=5.0, blank=[(1, 1)])
    al = stitch_positions(tiles, pred, (H, W))
    assert 4 in al.unregistered
    assert np.allclose(al.positions[4] - al.positions.mean(axis=0), pred[4] - pred.mean(axis=0), atol=3.0)
    reasons = [p.reason for p in al.pairs if 4 in (p.i, p.j)]
    assert reasons and all(r for r in reasons)
    others = [i for i in range(9) if i != 4]
    err = position_errors(al.positions[others], truth[others])
    assert err.max() < 0.5


def test_implausible_shift_is_rejected():
    tiles, truth, pred = make_scan(1, 2, stage_sd=0.0)
    ps = register_pair(tiles[0], tiles[1], tuple(pred[1] - pred[0] + [30.0, 0.0]), max_stage_error_px=10)
    assert not ps.accepted and "disagrees with the stage" in ps.reason


def test_candidate_pairs_sides_only():
    _, _, pred = make_scan(3, 3, stage_sd=0.0)
    pairs = candidate_pairs(pred, (H, W))
    assert len(pairs) == 12
    assert len(candidate_pairs(pred, (H, W), diagonals=True)) == 20


def test_flat_field_from_tiles_removes_seams():
    tiles, truth, pred = make_scan(4, 4, stage_sd=0.0, vignette=0.25, seed=3)
    flat = estimate_flat(tiles)
    vig = vignetting(H, W, 0.25)
    rel = flat[..., 0] / flat[..., 0].max()
    assert np.abs(rel - vig / vig.max()).max() < 0.04
    gain = gain_from_tiles(tiles)
    pairs = candidate_pairs(truth, (H, W))
    m0, p0 = render_mosaic(tiles, truth, (H, W))
    m1, p1 = render_mosaic(tiles, truth, (H, W), gain=gain)
    before = seam_contrast(m0, p0, (H, W), pairs)
    after = seam_contrast(m1, p1, (H, W), pairs)
    assert before > 0.03
    assert after < 0.2 * before, (before, after)


def test_flat_field_refined_on_the_overlaps_corrects_the_field_edges():
    """The overlaps see one specimen at two places of the field: an estimate that is wrong at the field's edges
    (where the mosaic's outer edge shows it unblended) is pulled to the shading there, with the stage's error."""
    from retroscope.imaging.flatfield import _pair_overlaps, _refine_on_overlaps

    tiles, truth, pred = make_scan(4, 4, stage_sd=15.0, vignette=0.25, seed=3)
    overlaps = _pair_overlaps(lambda i: tiles[i], pred, (H, W))
    assert len(overlaps) >= len(candidate_pairs(pred, (H, W))) - 2  # (nearly) every textured overlap aligned
    true_log = np.log(vignetting(H, W, 0.25))
    xn = (np.arange(W) + 0.5) / W * 2 - 1
    wrong = np.repeat(true_log[..., None] + (0.02 * xn ** 4)[None, :, None] + np.log(200.0), 3, axis=2)

    def edge_error(log_flat):
        e = (log_flat - true_log[..., None]).mean(axis=2)
        return max(abs(float(e[:, :32].mean() - e[:, 32:64].mean())), abs(float(e[:, -32:].mean() - e[:, -64:-32].mean())))

    before, after = edge_error(wrong), edge_error(_refine_on_overlaps(wrong, overlaps, 6))
    assert before > 0.004
    assert after < 0.3 * before, (before, after)


def test_flat_field_tilt_comes_from_the_overlaps_levels():
    """A tilt is one exposure difference to each pair, so the refinement keeps an estimate's tilt; the tiles of a
    scan share one exposure, so the pairs' levels give it back (an estimate tilted 1 % × 0.5 % over the field)."""
    from retroscope.imaging.flatfield import _pair_overlaps, _tilt_on_overlaps

    tiles, truth, pred = make_scan(4, 4, stage_sd=15.0, vignette=0.25, seed=3)
    overlaps = _pair_overlaps(lambda i: tiles[i], pred, (H, W))
    true_log = np.log(vignetting(H, W, 0.25))
    xn = (np.arange(W) + 0.5) / W * 2 - 1
    yn = (np.arange(H) + 0.5) / H * 2 - 1
    tilt = 0.01 * xn[None, :] + 0.005 * yn[:, None]
    wrong = np.repeat((true_log + tilt)[..., None] + np.log(200.0), 3, axis=2)

    def tilt_error(log_flat):
        e = (log_flat - true_log[..., None]).mean(axis=2)
        return float(e.max() - e.min())

    before, after = tilt_error(wrong), tilt_error(_tilt_on_overlaps(wrong, overlaps))
    assert before > 0.02
    assert after < 0.2 * before, (before, after)
    # the shading's shape beyond the tilt is left alone
    right = np.repeat(true_log[..., None] + np.log(200.0), 3, axis=2)
    assert tilt_error(_tilt_on_overlaps(right, overlaps)) < 0.2 * before


def test_flat_field_needs_enough_tiles():
    tiles, _, _ = make_scan(1, 2)
    with pytest.raises(FlatFieldError, match="at least"):
        estimate_flat(tiles)


def test_blend_reproduces_the_scene():
    tiles, truth, pred = make_scan(2, 2, stage_sd=3.0, seed=5)
    m, p = render_mosaic(tiles, truth, (H, W))
    # a point seen by tile 0: the mosaic equals the tile there (within noise)
    x, y = int(p[0, 0]) + 100, int(p[0, 1]) + 100
    fx, fy = x - p[0, 0], y - p[0, 1]
    assert abs(float(m[y, x, 0]) - float(cv2.getRectSubPix(tiles[0][..., 0].astype(np.float32), (1, 1),
                                                           (fx, fy))[0, 0])) < 12


def test_defocused_tile_and_thin_true_overlap_still_register():
    # what broke the first version on the bench (42 px on one corner tile): one tile badly defocused, a big
    # tissue/glass-like step in the overlaps, and a stage error that puts the true overlap at the edge of the
    # predicted strip. Windowed phase correlation of the raw strips locked onto the window/shading pattern.
    rng = np.random.default_rng(7)
    tiles, truth, pred = make_scan(2, 3, overlap=0.15, stage_sd=0.0, seed=11)
    blur = 2
    g = cv2.GaussianBlur(tiles[blur].astype(np.float32), (0, 0), 3.5)
    tiles[blur] = np.clip(g + rng.normal(0, 2.5, g.shape), 0, 255).astype(np.uint8)
    pred = pred + np.array([[0, 0], [22, -9], [-18, 14], [9, 30], [-25, -20], [15, 8]], float)
    al = stitch_positions(tiles, pred, (H, W))
    err = position_errors(al.positions, truth)
    assert al.unregistered == [], [(p.i, p.j, p.reason) for p in al.pairs]
    assert err.max() < 0.3, err


def test_registrar_while_scanning_measures_the_pairs_an_offline_stitch_would():
    from retroscope.imaging.stitch import DEFAULT_MARGIN_PX, PairRegistrar, register_pairs

    rows, cols = 3, 4
    tiles, truth, pred = make_scan(rows, cols, stage_sd=6.0, seed=4)
    # snake order, as a scan takes them; keys are the acquisition order
    order = [r * cols + (c if r % 2 == 0 else cols - 1 - c) for r in range(rows) for c in range(cols)]
    planned = {k: tuple(pred[i]) for k, i in enumerate(order)}
    reg = PairRegistrar((H, W), planned=planned, max_pending=2)
    held = []
    for k, i in enumerate(order):
        reg.add(k, tiles[i], tuple(pred[i]))
        held.append(reg.held_tiles)
    online = reg.finish()
    offline = register_pairs([tiles[i] for i in order], pred[order], (H, W), gain=None,
                             margin_px=DEFAULT_MARGIN_PX)  # what stitch_positions uses
    assert sorted((p.i, p.j) for p in online) == sorted((p.i, p.j) for p in offline)
    by_pair = {(p.i, p.j): p for p in offline}
    for p in online:
        q = by_pair[(p.i, p.j)]
        assert p.accepted == q.accepted and np.allclose(p.offset, q.offset, atol=1e-9)
    # memory: about one row of tiles is held, never the scan
    assert max(held) <= cols + 2 and reg.held_tiles <= cols + 1
    al = solve_positions(pred[order], online)
    assert position_errors(al.positions, truth[order]).max() < 0.5


def test_known_pairs_are_reused_and_only_the_missing_registered():
    tiles, truth, pred = make_scan(3, 3, stage_sd=5.0, seed=2)
    full = stitch_positions(tiles, pred, (H, W))
    known = [p for p in full.pairs if p.j != 8]
    again = stitch_positions(tiles, pred, (H, W), known=known)
    assert again.pairs_reused == len(known) and len(again.pairs) == len(full.pairs)
    assert np.allclose(again.positions, full.positions, atol=1e-6)


def test_groups_that_register_only_among_themselves_are_reported_detached():
    # a column of empty glass splits the scan: the right column registers within itself, not to the rest
    tiles, truth, pred = make_scan(3, 4, stage_sd=5.0, seed=3, blank=[(0, 2), (1, 2), (2, 2)])
    al = stitch_positions(tiles, pred, (H, W))
    right = [3, 7, 11]
    assert al.detached_groups == [right], al.groups
    assert not al.registered[right].any() and al.registered[[0, 1, 4, 5, 8, 9]].all()
    assert set(right) <= set(al.unregistered) and al.summary()["detached_groups"] == [right]


def test_seam_contrast_against_a_shading_free_reference_measures_the_shading_alone():
    shaded, truth, _ = make_scan(3, 3, stage_sd=0.0, vignette=0.25, seed=5)
    plain, _, _ = make_scan(3, 3, stage_sd=0.0, vignette=0.0, seed=5)  # the same specimen, no vignetting
    pairs = candidate_pairs(truth, (H, W))
    ref, p = render_mosaic(plain, truth, (H, W))
    shaded_mosaic, _ = render_mosaic(shaded, truth, (H, W))
    # the reference itself has no seam, exactly; the shaded mosaic's seams are darker by about what the
    # vignetting predicts at the overlap's middle against a quarter tile inside
    assert seam_contrast(ref, p, (H, W), pairs, reference=ref) < 1e-6
    measured = seam_contrast(shaded_mosaic, p, (H, W), pairs, reference=ref)
    assert 0.02 < measured < 0.12, measured
    assert seam_contrast(render_mosaic(shaded, truth, (H, W), gain=gain_from_tiles(shaded))[0], p, (H, W), pairs,
                         reference=ref) < 0.2 * measured


def test_glass_with_one_blurred_speck_registers_to_the_speck():
    # what pulled a tile 4.2 px on a 20×20 scan: an overlap of empty glass with a blurred speck of debris (band-
    # passed texture just above the glass threshold, NCC 0.7-0.8). The phase-correlation refinement, whitened,
    # followed the noise 1-4 px away from the masked NCC's peak, which sits on the speck.
    errors = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        step = W * 0.85
        scene = np.full((H + 200, int(W + step) + 200), 200.0, np.float32)
        speck = np.zeros_like(scene)
        speck[int(100 + rng.uniform(40, H - 40)), int(100 + step + rng.uniform(0, W - step))] = 1.0
        speck = cv2.GaussianBlur(speck, (0, 0), 6.0)
        scene -= 30.0 * speck / speck.max()
        truth = [np.array([100.0, 100.0]),
                 np.array([100 + step + rng.uniform(-0.5, 0.5), 100 + rng.uniform(-3, 3)])]
        tiles = []
        for p in truth:
            t = cv2.warpAffine(scene, np.float32([[1, 0, -p[0]], [0, 1, -p[1]]]), (W, H), flags=cv2.INTER_LINEAR)
            t = np.clip(t + rng.normal(0, 2.5, t.shape), 0, 255).astype(np.uint8)
            tiles.append(np.dstack([t, t, t]))
        true_off = truth[1] - truth[0]
        ps = register_pair(tiles[0], tiles[1], tuple(true_off + rng.normal(0, 15, 2)), margin_px=32)
        assert ps.accepted, (seed, ps.reason)
        errors.append(float(np.hypot(*(np.array(ps.offset) - true_off))))
    assert max(errors) < 1.0 and np.mean(errors) < 0.35, np.round(errors, 2)


def _grid_pairs(rows: int, cols: int, n_wrong: int, seed: int = 0):
    """A snake-ordered rows × cols scan's side pairs measured to 0.05 px, `n_wrong` of them 4-30 px wrong at a
    high NCC: (truth, predicted positions, pairs, the wrong pairs' indices)."""
    rng = np.random.default_rng(seed)
    step = np.array([1400.0, 1050.0])

    def idx(r, c):
        return r * cols + (c if r % 2 == 0 else cols - 1 - c)
    pred = np.zeros((rows * cols, 2))
    for r in range(rows):
        for c in range(cols):
            pred[idx(r, c)] = np.array([c, r]) * step
    truth = pred + rng.normal(0, 20, pred.shape)
    pairs = []
    for r in range(rows):
        for c in range(cols):
            for dr, dc in ((0, 1), (1, 0)):
                if r + dr < rows and c + dc < cols:
                    i, j = sorted((idx(r, c), idx(r + dr, c + dc)))
                    off = truth[j] - truth[i] + rng.normal(0, 0.05, 2)
                    pairs.append(PairShift(i, j, tuple(pred[j] - pred[i]), tuple(off), float(rng.uniform(0.7, 0.97)),
                                           True, 0.0, True))
    wrong = rng.choice(len(pairs), n_wrong, replace=False)
    for k in wrong:
        p = pairs[k]
        d = rng.uniform(4, 30, 2) * rng.choice([-1, 1], 2)
        pairs[k] = PairShift(p.i, p.j, p.predicted, (p.offset[0] + d[0], p.offset[1] + d[1]), 0.9, True, 0.0, True)
    return truth, pred, pairs, {int(k) for k in wrong}


def test_a_50_by_50_solve_rejects_its_false_matches_without_a_dense_inverse(monkeypatch):
    """2,500 tiles, 4,900 pairs, 25 false matches: all rejected, no right pair, tiles within 0.3 px; no dense
    inverse anywhere (the effective resistances by selected inversion, the leave-one-out solves by rank-one
    downdates of one factorisation)."""
    import scipy.linalg

    def no_dense(*a, **k):
        raise AssertionError("a dense inverse")
    monkeypatch.setattr(np.linalg, "inv", no_dense)
    monkeypatch.setattr(scipy.linalg, "inv", no_dense)
    truth, pred, pairs, wrong = _grid_pairs(50, 50, 25)
    al = solve_positions(pred, pairs)
    assert set(al.outliers) == wrong
    err = position_errors(al.positions, truth)
    assert err.max() < 0.3, err.max()
    assert al.registered.all() and al.stage_placed == []


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_flat_fields_percentile_is_numpys_bit_for_bit(dtype):
    import warnings

    from retroscope.imaging.flatfield import nanpercentile_axis0

    rng = np.random.default_rng(4)
    x = rng.normal(0, 1, (37, 20, 30)).astype(dtype)
    x[rng.random(x.shape) < 0.15] = np.nan
    x[:, 0, 0] = np.nan  # all NaN
    x[1:, 0, 1] = np.nan  # one value
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for p in (0.0, 37.5, 90.0, 100.0):
            want = np.nanpercentile(x, p, axis=0)
            got = nanpercentile_axis0(x, p)
            assert got.dtype == want.dtype and np.array_equal(got, want, equal_nan=True), p


def _two_rows_apart(cross: list[tuple[float, float]]):
    """Two rows of 8 tiles, the second 300 px from where the stage says (a serpentine's open-loop walk between
    vertical neighbours), each row registered within; the vertical pairs refused by the stage's gate alone,
    measured at `cross[c]` from the truth (0: right)."""
    truth = np.array([(c * 560.0, r * 300.0) for r in range(2) for c in range(8)])
    pred = truth + np.array([(0.0, 0.0)] * 8 + [(300.0, 0.0)] * 8)
    pairs = []
    for r in range(2):
        for c in range(7):
            i, j = r * 8 + c, r * 8 + c + 1
            d = tuple(truth[j] - truth[i])
            pairs.append(PairShift(i, j, tuple(pred[j] - pred[i]), d, 0.9, True, 0.0, True, significance=30.0,
                                   second_ratio=0.2))
    for c, e in enumerate(cross):
        i, j = c, 8 + c
        d = tuple(truth[j] - truth[i] + np.array(e))
        pairs.append(PairShift(i, j, tuple(pred[j] - pred[i]), d, 0.9, True, 0.0, False,
                               "shift disagrees with the stage by 300 px (> 250)", significance=25.0,
                               second_ratio=0.2))
    return truth, pred, pairs


def test_pairs_the_stage_alone_refused_bridge_two_groups_where_they_agree():
    """Three or more pairs between two groups that agree on the groups' offset are right, however far the stage
    was off: the groups are solved as one. Two, or pairs that disagree (false matches), are not taken."""
    truth, pred, pairs = _two_rows_apart([(0.0, 0.0)] * 8)
    al = solve_positions(pred, pairs)
    assert al.registered.all() and len(al.bridged) == 8
    assert position_errors(al.positions, truth).max() < 0.05
    _, _, pairs = _two_rows_apart([(0.0, 0.0)] * 2 + [(40.0 * c, -30.0 * c) for c in range(2, 8)])
    al = solve_positions(pred, pairs)
    assert not al.registered.all() and al.bridged == [] and len(al.groups) == 2
