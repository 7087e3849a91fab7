"""Before the chain's first measured move: a field of textured tissue under the objective, found nearby if the
user left the stage over glass or a sparse corner of the section.

Every step after the pixel scale registers images of the specimen (camera↔stage, stage scale, backlash) or
focuses on it at a higher objective (z scale, z backlash, offsets), so the field must be textured all over and
at its centre, where the higher objectives look. On a sparse section the field the stage starts on is often
glass: the chain then stopped at camera_stage with advice (5 of 6 sparse microscopes of `bench generalize`).
A person would look around for tissue; so does this. Texture is the luma's high-pass spread in 4 × 4 blocks
of the field, against the sensor's noise measured from two frames at the same place (glass: ~1× the noise,
tissue: 15-30×). Visited in rings around the start, about a field apart (nominal scale: the camera↔stage
matrix is not known yet), the first field textured enough is kept; else the best one seen, if any will do.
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
RINGS = 2  # fields searched: (2·RINGS + 1)² around the start
SPACING = 0.8  # of the field's shorter side between visited fields (the nominal scale may be 20 % off)


def textured_blocks(img: np.ndarray, noise_sd: float) -> np.ndarray:
    """(BLOCKS, BLOCKS) bool: which blocks of the field carry texture above the noise."""
    hp = texture_highpass(img)
    h, w = hp.shape
    sd = np.array([[hp[i * h // BLOCKS:(i + 1) * h // BLOCKS, j * w // BLOCKS:(j + 1) * w // BLOCKS].std()
                    for j in range(BLOCKS)] for i in range(BLOCKS)])
    return sd >= TEXTURE_SNR * max(noise_sd, 0.1)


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
    noise = float(np.std(texture_highpass(a) - texture_highpass(b))) / np.sqrt(2.0)  # independent per frame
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

    cells = _rings(RINGS)[1:]
    for k, (i, j) in enumerate(cells):
        ctx.progress(ctx._rec.progress, f"looking for textured tissue: field {k + 1} of {len(cells)}")  # noqa: SLF001
        if not go(np.array([i * step[0], j * step[1]])):
            continue
        s = _score(textured_blocks(ses.snap(), noise))
        if s[0] and s[1] >= GOOD_BLOCKS:
            return {"moved": True, "textured_blocks": s[1], "offset_steps": here.astype(int).tolist()}
        seen.append((s, here.copy()))
    (c, n), where = max(seen, key=lambda e: (e[0][0], e[0][1]))
    if c and n >= ENOUGH_BLOCKS and go(where):
        s = _score(textured_blocks(ses.snap(), noise))
        if s[0] and s[1] >= ENOUGH_BLOCKS:
            return {"moved": True, "textured_blocks": s[1], "offset_steps": here.astype(int).tolist()}
    go(np.zeros(2))
    raise CalibrationError(f"no textured tissue within {RINGS} fields of where the stage was (best: {n} of "
                           f"{BLOCKS * BLOCKS} blocks of the field textured, centre {'textured' if c else 'blank'}); "
                           "the field must show tissue all over for the stage to be measured against it")
