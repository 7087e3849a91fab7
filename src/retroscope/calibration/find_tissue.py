"""Before the chain's first measured move: a field of textured tissue under the objective, found nearby if the
user left the stage over glass or a sparse corner of the section.

Every step after the pixel scale registers images of the specimen (camera↔stage, stage scale, backlash) or
focuses on it at a higher objective (z scale, z backlash, offsets), so the field must be textured all over and
at its centre, where the higher objectives look. On a sparse section the field the stage starts on is often
glass: the chain then stopped at camera_stage with advice (5 of 6 sparse microscopes of `bench generalize`).
A person would look around for tissue; so does this. Texture is the luma's high-pass spread in 4 × 4 blocks
of the field, against the sensor's noise measured from two frames at the same place (glass: ~1× the noise,
tissue: 15-30×). Visited in rings around the start, about a field apart (nominal scale: the camera↔stage
matrix is not known yet), the first field textured enough is kept; else the best one seen, if any will do;
else the search goes on to MAX_RINGS (on a sparse section the tissue can lie further: 8 of 16 blocks at best
within 2 fields, bench generalize seed 1, microscope 15).
"""

from __future__ import annotations

import numpy as np

from retroscope.calibration.common import CalibrationError, Session, takeup_steps
from retroscope.imaging.focus import texture_highpass
from retroscope.motion.controller import SoftLimitError

BLOCKS = 4  # the field in 4 × 4 blocks
TEXTURE_SNR = 4.0  # a block is textured when its high-pass SD is this many times the noise's
GOOD_BLOCKS = 12  # of 16 textured (and the central 2 × 2 all): a field the chain can work on
ENOUGH_BLOCKS = 8  # the best field seen, when none is good, must have at least this many (and its centre)
RINGS = 2  # fields searched first: (2·RINGS + 1)² around the start
MAX_RINGS = 4  # and on to these where none of those will do (a sparse section: 8 of 16 blocks at best within 2)
SPACING = 0.8  # of the field's shorter side between visited fields (the nominal scale may be 20 % off)


def textured_blocks(img: np.ndarray, noise_sd: float) -> np.ndarray:
    """(BLOCKS, BLOCKS) bool: which blocks of the field carry texture above the noise."""
    hp = texture_highpass(img)
    h, w = hp.shape
    sd = np.array([[hp[i * h // BLOCKS:(i + 1) * h // BLOCKS, j * w // BLOCKS:(j + 1) * w // BLOCKS].std()
                    for j in range(BLOCKS)] for i in range(BLOCKS)])
    return sd >= TEXTURE_SNR * max(noise_sd, 0.1)


def _noise_sd(a: np.ndarray, b: np.ndarray) -> float:
    """The sensor noise in the texture high-pass, from two frames of the same place (independent per frame)."""
    return float(np.std(texture_highpass(a) - texture_highpass(b))) / np.sqrt(2.0)


def _score(blocks: np.ndarray) -> tuple[bool, int]:
    c = BLOCKS // 2
    return bool(blocks[c - 1:c + 1, c - 1:c + 1].all()), int(blocks.sum())


def _rings(n: int) -> list[tuple[int, int]]:
    cells = [(i, j) for i in range(-n, n + 1) for j in range(-n, n + 1)]
    return sorted(cells, key=lambda c: (max(abs(c[0]), abs(c[1])), abs(c[0]) + abs(c[1])))


def centre_on_tissue(ses: Session) -> dict:
    """Leave the stage on a textured field (moving up to RINGS fields away); what was done, for the report.
    CalibrationError with advice when no field nearby is textured enough."""
    ctx, m = ses.ctx, ses.motion
    a, b = ses.snap(), ses.snap()
    noise = _noise_sd(a, b)
    centre, count = _score(textured_blocks(b, noise))
    if centre and count >= GOOD_BLOCKS:
        return {"moved": False, "textured_blocks": count}
    upp = ses.objective.um_per_px.get(ses.mode)
    if upp is None:
        return {"moved": False, "textured_blocks": count}  # no scale yet: camera_stage says what it needs
    w, h = ses.camera.resolution
    axes = [ses.stage_profile.axis(a) for a in "xy"]
    step = [SPACING * min(w, h) * upp / ax.um_per_step for ax in axes]
    take = [takeup_steps(ax) for ax in axes]
    here = np.zeros(2)
    seen: list[tuple[tuple[bool, int], np.ndarray]] = [((centre, count), here.copy())]

    def go(target: np.ndarray) -> bool:
        """To `target` (steps from the start), approached from below in x and y (one backlash side); False
        where the soft limits refuse it (nothing moved, or only the approach, which the next move undoes)."""
        d = np.round(target - here).astype(int)
        try:
            m.move_raw_steps(dx=int(d[0]) - take[0], dy=int(d[1]) - take[1])
            here[:] = here + d - take
            m.move_raw_steps(dx=take[0], dy=take[1])
            here[:] = here + take
        except SoftLimitError:
            return False
        return True

    def settle_for_best() -> dict | None:
        """The best field seen, where it will do (its centre and ENOUGH_BLOCKS textured, again when back)."""
        (c, n), where = max(seen, key=lambda e: (e[0][0], e[0][1]))
        if c and n >= ENOUGH_BLOCKS and go(where):
            s = _score(textured_blocks(ses.snap(), noise))
            if s[0] and s[1] >= ENOUGH_BLOCKS:
                return {"moved": True, "textured_blocks": s[1], "offset_steps": here.astype(int).tolist()}
        return None

    cells = _rings(MAX_RINGS)[1:]
    for k, (i, j) in enumerate(cells):
        if max(abs(i), abs(j)) == RINGS + 1 and max(abs(i), abs(j)) > max(map(abs, cells[k - 1])):
            found = settle_for_best()  # the near rings hold a field that will do: not further afield
            if found is not None:
                return found
        ctx.progress(ctx._rec.progress, f"looking for textured tissue: field {k + 1} of {len(cells)}")  # noqa: SLF001
        if not go(np.array([i * step[0], j * step[1]])):
            continue
        s = _score(textured_blocks(ses.snap(), noise))
        if s[0] and s[1] >= GOOD_BLOCKS:
            return {"moved": True, "textured_blocks": s[1], "offset_steps": here.astype(int).tolist()}
        seen.append((s, here.copy()))
    found = settle_for_best()
    if found is not None:
        return found
    (c, n), _ = max(seen, key=lambda e: (e[0][0], e[0][1]))
    go(np.zeros(2))
    raise CalibrationError(f"no textured tissue within {MAX_RINGS} fields of where the stage was (best: {n} of "
                           f"{BLOCKS * BLOCKS} blocks of the field textured, centre {'textured' if c else 'blank'}); "
                           "the field must show tissue all over for the stage to be measured against it")


SPOT_CELL_PX = 64  # the field in cells this size (px) to find a textured spot for a higher objective
SPOT_TEXTURED = 0.5  # of the cells of the spot (the higher objective's field and its parcentric reach) textured
PARCENTRIC_REACH_UM = 40.0  # how far a higher objective's centre may lie from the main one's, uncalibrated


def centre_for_objective(ses: Session, objective: str, z_um: float | None = None) -> dict:
    """Bring the most textured spot of the main objective's view, the size of `objective`'s field (as far as
    its parcentric offset may reach; the nearest of the most textured), to the centre of the view, where
    `objective` looks (the z where it was, `z_um`, approached from below); at the main objective,
    through its camera↔stage matrix. A field textured at 4x can leave a 20x on glass (a hole in the section, a
    sparse fragment): the z backlash's "no focus peak" (bench generalize seed 1, microscope 16). What was done,
    for the report; CalibrationError with advice when no spot of the view is textured enough."""
    nose = ses.ctx.instrument.nosepiece
    if nose.active != ses.objective_name:
        nose.set_active(ses.objective_name)
    A = ses.require_matrix("centring a textured spot")
    hi = ses.store.load_objective(objective)
    a, b = ses.snap(), ses.snap()
    noise = _noise_sd(a, b)
    hp = texture_highpass(b)  # a quarter of the size
    c = SPOT_CELL_PX // 4
    rows, cols = hp.shape[0] // c, hp.shape[1] // c
    cells = hp[:rows * c, :cols * c].reshape(rows, c, cols, c).std(axis=(1, 3)) >= TEXTURE_SNR * max(noise, 0.1)
    h, w = b.shape[:2]
    upp = float(1.0 / np.sqrt(abs(np.linalg.det(A))))
    reach = 2 * PARCENTRIC_REACH_UM / upp
    scale = ses.objective.magnification / hi.magnification
    kw = min(cols, max(1, int(np.ceil((w * scale + reach) / SPOT_CELL_PX))))
    kh = min(rows, max(1, int(np.ceil((h * scale + reach) / SPOT_CELL_PX))))
    ii = np.pad(cells.astype(float).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    share = (ii[kh:, kw:] - ii[:-kh, kw:] - ii[kh:, :-kw] + ii[:-kh, :-kw]) / (kw * kh)
    cy, cx = (np.mgrid[0:share.shape[0], 0:share.shape[1]] + np.array([kh, kw])[:, None, None] / 2) * SPOT_CELL_PX
    dist = np.hypot(cx - w / 2, cy - h / 2)
    best = np.unravel_index(int(np.argmax(share - 1e-6 * dist)), share.shape)  # the most textured; then nearest
    if share[best] < SPOT_TEXTURED:
        raise CalibrationError(f"no spot of the {ses.objective_name} view is textured all over for {objective} (best: "
                               f"{share.max():.0%} of it textured)")
    spot = np.array([cx[best], cy[best]])
    d_um = np.linalg.solve(A, np.array([w / 2, h / 2]) - spot)  # the content moves from the spot to the centre
    steps = [int(round(d_um[i] / ses.stage_profile.axis(ax).um_per_step)) for i, ax in enumerate("xy")]
    take = [takeup_steps(ses.stage_profile.axis(ax)) for ax in "xy"]
    dz, take_z = 0, 0
    if z_um is not None:  # where the failed sweep began: it ended far from focus
        take_z = takeup_steps(ses.stage_profile.z)
        dz = int(round((z_um - ses.motion.position_um()[2]) / ses.stage_profile.z.um_per_step))
    ses.motion.move_raw_steps(dx=steps[0] - take[0], dy=steps[1] - take[1], dz=dz - take_z)
    ses.motion.move_raw_steps(dx=take[0], dy=take[1], dz=take_z)
    return {"moved_px": (spot - np.array([w / 2, h / 2])).round(1).tolist(), "steps": steps,
            "textured_share": round(float(share[best]), 2)}
