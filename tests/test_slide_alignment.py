"""Issue 18: a coarse match is tested for significance (repetitive or near-empty overlaps give no measurement,
never a wrong one), and a tile on one weak pair is placed by the stage and listed."""

from __future__ import annotations

import cv2
import numpy as np

from retroscope.imaging.stitch import PairShift, register_pair, solve_positions

H, W = 360, 640


def tiles_of(big: np.ndarray, offset: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    a = big[0:H, 0:W]
    b = big[offset[1]:offset[1] + H, offset[0]:offset[0] + W]
    rgb = lambda t: np.dstack([np.clip(t, 0, 255).astype(np.uint8)] * 3)  # noqa: E731
    return rgb(a), rgb(b)


def noise(shape, sd=2.0, seed=0):
    return np.random.default_rng(seed).normal(0, sd, shape)


def test_repetitive_overlap_gives_no_measurement():
    # a regular lattice of dots (period 40 px): every period matches as well as the true shift
    yy, xx = np.mgrid[0:H + 40, 0:2 * W]
    lattice = 200.0 - 90.0 * (((xx % 40) - 20) ** 2 + ((yy % 40) - 20) ** 2 < 36)
    big = cv2.GaussianBlur(lattice.astype(np.float32), (0, 0), 1.5) + noise(lattice.shape)
    a, b = tiles_of(big, (540, 0))
    ps = register_pair(a, b, (540.0 + 37.0, 0.0), margin_px=32)  # the stage 37 px off: near another period
    assert not ps.accepted and "ambiguous" in ps.reason, ps
    assert ps.second_ratio is not None and ps.second_ratio > 0.8


def test_near_empty_overlap_with_alike_specks_is_never_measured_wrong():
    # glass with three identical blurred specks in the overlap: one speck matched to another is a false match
    # at a fraction of the true one's NCC, or (stage far off) the only one in reach
    big = np.full((H + 40, 2 * W), 225.0, np.float32)
    for x, y in ((560, 150), (600, 150), (620, 230)):
        cv2.circle(big, (x, y), 5, 120.0, -1)
    big = cv2.GaussianBlur(big, (0, 0), 2.0) + noise(big.shape, seed=1)
    a, b = tiles_of(big, (540, 0))
    for stage_error in (-30.0, 0.0, 20.0, 40.0):
        ps = register_pair(a, b, (540.0 + stage_error, 0.0), margin_px=32)
        if ps.accepted:
            assert abs(ps.offset[0] - 540.0) < 1.0 and abs(ps.offset[1]) < 1.0, (stage_error, ps)


def test_faint_debris_on_glass_is_a_clear_match_and_glass_alone_none(monkeypatch):
    """A sparse section's glass with six faint specks of debris (band-passed SD under MIN_HP_SD), each tile with
    its own noise: the match stands out and is right, and is kept to join groups (FAINT_REFUSAL); glass with
    noise alone is no measurement."""
    import retroscope.imaging.stitch as stitch

    def overlap(depth: float, seed: int) -> PairShift:
        big = np.full((H + 40, 2 * W), 215.0, np.float32)
        rng = np.random.default_rng(seed)
        for _ in range(6):
            cv2.circle(big, (int(rng.uniform(548, 632)), int(rng.uniform(20, 340))), 3, 215.0 - depth, -1)
        big = cv2.GaussianBlur(big, (0, 0), 1.5)
        own = lambda k: np.random.default_rng(seed + k).normal(0, 2.0, (H, W))  # noqa: E731
        rgb = lambda t: np.dstack([np.clip(t, 0, 255).astype(np.uint8)] * 3)  # noqa: E731
        a, b = rgb(big[0:H, 0:W] + own(100)), rgb(big[0:H, 540:540 + W] + own(200))
        return register_pair(a, b, (540.0 + 15.0, 4.0), margin_px=32)

    for seed in (1, 2):
        ps = overlap(20.0, seed)
        assert ps.reason.startswith(stitch.FAINT_REFUSAL), ps
        assert abs(ps.offset[0] - 540.0) < 0.5 and abs(ps.offset[1]) < 0.5, ps
        with monkeypatch.context() as m:  # the texture gate alone: below it, no measurement
            m.setattr(stitch, "CLEAR_SIGNIFICANCE", np.inf)
            assert "no texture" in overlap(20.0, seed).reason
        blank = overlap(0.0, seed)
        assert not blank.accepted and "no texture" in blank.reason, blank


def test_faint_pairs_join_groups_where_they_agree_and_nowhere_else():
    """2 × 2 tiles: textured pairs 0-1 and 2-3 (two groups, the stage 12 px off between them), faint pairs
    0-2 and 1-3 (bench generalize seed 0, microscope 5: a column of a sparse section tied to the rest by debris
    alone, placed by the stage 14 px off). Agreeing, they join the groups; a faint pair within a group (1 px off)
    is not taken; one weak faint pair alone does not hang a group."""
    from retroscope.imaging.stitch import FAINT_REFUSAL

    truth = np.array([[0.0, 0.0], [540.0, 0.0], [0.0, 300.0], [540.0, 300.0]])
    pred = truth + [[0, 0], [0, 0], [12.0, -5.0], [12.0, -5.0]]

    def pair(i, j, err=(0.0, 0.0), faint=False, q=0.95):
        m = tuple(truth[j] - truth[i] + err)
        return PairShift(i, j, tuple(pred[j] - pred[i]), m, q, True, 0.0, not faint,
                         f"{FAINT_REFUSAL} (test)" if faint else "", 40.0, 0.3)

    strong = [pair(0, 1), pair(2, 3)]
    al = solve_positions(pred, strong + [pair(0, 2, faint=True, q=0.5), pair(1, 3, (0.1, 0.0), faint=True, q=0.55),
                                         pair(0, 1, (1.0, 0.0), faint=True)])
    assert al.registered.all() and al.stage_placed == []
    e = (al.positions - al.positions[0]) - (truth - truth[0])
    assert np.abs(e).max() < 0.2, e
    assert sorted((al.pairs[k].i, al.pairs[k].j) for k in al.bridged) == [(0, 2), (1, 3)]
    # one weak faint pair (NCC 0.5) is all that ties the groups: the stage places the second
    lone = solve_positions(pred, strong + [pair(0, 2, faint=True, q=0.5)])
    assert not lone.registered[2:].any() and {d["tile"] for d in lone.stage_placed} == {2, 3}
    # one that is not weak joins them
    assert solve_positions(pred, strong + [pair(0, 2, faint=True, q=0.8)]).registered.all()


def test_textured_overlap_is_significant_and_right():
    rng = np.random.default_rng(3)
    base = cv2.GaussianBlur(rng.random((H + 40, 2 * W)).astype(np.float32), (0, 0), 3.0)
    big = 60 + 140 * (base - base.min()) / np.ptp(base) + noise(base.shape, seed=4)
    a, b = tiles_of(big, (540, 6))
    ps = register_pair(a, b, (540.0 + 20.0, 6.0 - 15.0), margin_px=32)
    assert ps.accepted, ps.reason
    assert abs(ps.offset[0] - 540) < 0.3 and abs(ps.offset[1] - 6) < 0.3
    assert ps.second_ratio < 0.6 and ps.significance > 10


def test_tile_on_one_weak_pair_is_placed_by_the_stage_and_listed():
    # three tiles in a row: 0–1 a strong pair, 1–2 the only pair of tile 2 and a weak one (NCC 0.45)
    pred = np.array([[0.0, 0.0], [540.0, 0.0], [1080.0, 0.0]])
    strong = PairShift(0, 1, (540.0, 0.0), (541.0, 0.5), 0.97, True, 0.0, True, "", 30.0, 0.2)
    weak = PairShift(1, 2, (540.0, 0.0), (560.0, 9.0), 0.45, True, 0.0, True, "", 9.0, 0.5)
    al = solve_positions(pred, [strong, weak])
    placed = {d["tile"]: d for d in al.stage_placed}
    assert set(placed) == {2} and placed[2]["why"] == "one weak pair" and placed[2]["uncertainty_px"] > 0
    # tile 2 stays where the stage put it relative to tile 1's stage position, not 20 px off along the weak pair
    assert abs((al.positions[2] - al.positions[0])[0] - 1080.0) < 2.0
    assert not al.registered[2] and al.summary()["stage_placed"] == al.stage_placed
    # the same pair, strong, places the tile
    good = PairShift(1, 2, (540.0, 0.0), (541.0, 0.5), 0.95, True, 0.0, True, "", 30.0, 0.2)
    assert solve_positions(pred, [strong, good]).stage_placed == []


def _walked_scan(seed: int, rows: int = 20, cols: int = 20, pitch: float = 1000.0, step_sd: float = 20.0):
    """An open-loop serpentine scan: planned grid positions and the true ones, the calibration 0.4 % off in
    scale plus the stage's walk (every move adds its own error, nothing takes it back)."""
    rng = np.random.default_rng(seed)
    pred = np.array([[(c if r % 2 == 0 else cols - 1 - c) * pitch, r * pitch] for r in range(rows)
                     for c in range(cols)])
    truth = pred * 1.004 + np.cumsum(rng.normal(0, step_sd, pred.shape), axis=0)
    return pred, truth


def test_tiles_off_the_main_group_are_placed_by_the_stage_walk_with_honest_uncertainty():
    """Glass between registered tiles and a detached group: placed by the affine stage model plus the stage's
    walk along the scan as the registered tiles measured it, never left at the raw prediction hundreds of px
    off; each tile's stated uncertainty covers its error."""
    from retroscope.imaging.stitch import place_by_stage_model

    glass = np.r_[150:160, 331:337]
    detached = np.arange(250, 280)
    within, raw_err, placed_err = [], [], []
    for seed in range(20):
        pred, truth = _walked_scan(seed)
        main = np.setdiff1d(np.arange(len(pred)), np.r_[glass, detached])
        pos = pred.copy()
        pos[main] = truth[main] + (55.0, -30.0)  # the solve's frame: the truth up to one shift
        pos[detached] = truth[detached] + (400.0, -250.0)  # registered among itself, placed by its stage mean
        new, sigma = place_by_stage_model(pos, pred, [list(main), list(detached)], 30.0)
        assert np.allclose(new[main], pos[main]) and (sigma[main] == 0).all()  # the main group stays
        d = new[detached] - pos[detached]
        assert np.allclose(d, d[0])  # the detached group moved as one: its registered shape kept
        err = np.hypot(*(new - truth - (55.0, -30.0)).T)
        off = np.r_[glass, detached]
        within.extend(err[off] <= 2.5 * sigma[off])
        raw_err.append(np.hypot(*(pred[glass] - truth[glass] - (55.0, -30.0)).T).mean())
        placed_err.append(err[glass].mean())
    assert np.mean(within) >= 0.85, np.mean(within)
    assert np.median(placed_err) < 0.3 * np.median(raw_err), (np.median(placed_err), np.median(raw_err))


def test_a_small_main_group_leaves_the_stage_prior_and_its_sigma():
    from retroscope.imaging.stitch import place_by_stage_model

    pred, truth = _walked_scan(0, rows=3, cols=3)
    pos = pred.copy()
    new, sigma = place_by_stage_model(pos, pred, [[0, 1, 2]], 30.0)
    assert np.allclose(new, pos) and (sigma[3:] == 30.0).all()


def test_sparse_resistances_and_their_update_match_the_dense_inverse():
    from retroscope.imaging.stitch import _normal_equations, _resistances, _resistances_without

    rng = np.random.default_rng(7)
    rows, cols = 6, 7
    n = rows * cols
    edges = []
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c
            if c + 1 < cols:
                edges.append((k, k + 1, 540.0, 0.0, float(rng.uniform(20, 100))))
            if r + 1 < rows:
                edges.append((k, k + cols, 0.0, 300.0, float(rng.uniform(20, 100))))
    w_prior = 1 / 900.0

    def dense(es):
        inv = np.linalg.inv(_normal_equations(n, es, np.zeros((n, 2)), w_prior)[0].toarray())
        return np.array([inv[i, i] + inv[j, j] - 2 * inv[i, j] for i, j, *_ in es])

    got = _resistances(n, edges, w_prior)
    assert np.allclose(got, dense(edges), rtol=1e-9, atol=1e-12)
    drop = 17
    after = _resistances_without(n, edges, got, drop, w_prior)
    assert np.allclose(after, dense(edges[:drop] + edges[drop + 1:]), rtol=1e-8, atol=1e-12)


def test_false_match_is_dropped_not_the_right_pairs_the_stage_doubts():
    """An edge tile with three pairs: the two right ones far from the stage's guess (the tile sat 50 px off
    its planned place), the third a false match that agrees with the stage. The false match shows its whole
    error left out, the right ones a share of it: the false match goes, the tile lands right (it was placed
    27-46 px off when the stage's doubt decided first, in a synthetic 50 × 50 solve)."""

    rows, cols, step = 5, 5, np.array([540.0, 300.0])
    grid = np.array([[c * step[0], r * step[1]] for r in range(rows) for c in range(cols)])
    rng = np.random.default_rng(3)
    truth = grid + rng.normal(0, 4, grid.shape)
    t = 2 * cols  # row 2, column 0: pairs up, down and right
    truth[t] += (40.0, 30.0)
    pairs, false = [], None
    for r in range(rows):
        for c in range(cols):
            k = r * cols + c
            for j, ok in ((k + 1, c + 1 < cols), (k + cols, r + 1 < rows)):
                if not ok:
                    continue
                off = truth[j] - truth[k] + rng.normal(0, 0.05, 2)
                if (k, j) == (t, t + 1):  # registered at the stage's guess, 50 px from the truth
                    off, false = grid[j] - grid[k] + (3.0, 2.0), len(pairs)
                pairs.append(PairShift(i=k, j=j, predicted=tuple(grid[j] - grid[k]), offset=tuple(off), quality=0.9,
                                       agree=True, disagreement_px=0.0, accepted=True, significance=20.0,
                                       second_ratio=0.3))
    al = solve_positions(grid, pairs)
    err = np.asarray(al.positions) - truth
    err -= err.mean(axis=0)
    assert al.outliers == [false]
    assert np.hypot(err[:, 0], err[:, 1]).max() < 0.5
