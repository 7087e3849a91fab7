"""The time-lapse job: one acquisition job (`snapshot`, `stack` or `scan`) repeated at an interval for a duration.

- Time point k is due at `start + k × interval_s`, for every k with `k × interval_s ≤ duration_s`. A time point
  runs the inner job's own `run` (no workflow is reimplemented here) with its progress mapped onto the
  time-lapse's range; each scan time point writes its own folder `<out>/t0003/`.
- **The hardware is held only during a time point.** Between points the job releases it
  (`ctx.release_hardware()`: the camera lock ends, the runner starts the queued jobs, the server lets manual
  moves and jogs through) and reports `holding: false` in its progress data (with `next_s`, the wall time of
  the next point). When a point is due it takes the hardware back (`ctx.acquire_hardware()`, which waits for a
  job that runs meanwhile to end: that point then starts late), reports `holding: true`, waits for the stage
  to stop, and (with `return_to_position`) drives back to where the time-lapse started, so a user who moved
  the stage between points does not shift the series.
- **Resumable**: the state is `<out>/timelapse.json` (written atomically after each point): the start time,
  the points done with their results, the points missed. Submitted again with the same `out` (and
  `resume: true`) the job keeps the original schedule: points already done are not repeated, points whose
  time passed while nothing ran are recorded as missed, the rest run when due.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, Field, model_validator

from retroscope.acquisition.jobs import Job, JobContext, JobParams, job_class, register_job

INNER_KINDS = ("snapshot", "stack", "scan")
MAX_POINTS = 100_000
LATE_S = 0.5  # a point whose due time passed by more than max(this, interval/2) before it could start is missed


class TimelapseParams(JobParams):
    action: Literal["snapshot", "stack", "scan"] = "snapshot"
    params: dict[str, Any] = Field(default_factory=dict, description="the inner job's parameters")
    interval_s: float = Field(..., gt=0, le=7 * 86400, description="time between time points")
    duration_s: float = Field(..., ge=0, le=365 * 86400, description="from the first point to the last")
    out: Path = Field(..., description="folder of the time-lapse state (and of the scan time points)")
    resume: bool = True
    return_to_position: bool = True
    position_um: tuple[float, float, float] | None = None  # where to return; default: where the job starts

    @model_validator(mode="after")
    def _check(self) -> "TimelapseParams":
        for name in ("interval_s", "duration_s"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be a finite number")
        if self.points > MAX_POINTS:
            raise ValueError(f"duration_s / interval_s gives {self.points} time points (at most {MAX_POINTS})")
        cls = job_class(self.action)
        try:
            cls.Params.model_validate(self._inner(0))
        except Exception as exc:  # the inner job's own message, under params.
            raise ValueError(f"params (for {self.action}): {exc}") from None
        return self

    @property
    def points(self) -> int:
        return int(math.floor(self.duration_s / self.interval_s + 1e-9)) + 1

    def _inner(self, k: int) -> dict:
        p = dict(self.params)
        if self.action == "scan":
            p["out"] = str(Path(self.out) / f"t{k:04d}")
            p["resume"] = True
        return p


class TimePoint(BaseModel):
    index: int
    due_s: float  # wall clock
    started_s: float
    finished_s: float
    result: dict


class TimelapseResult(BaseModel):
    out: Path
    points: int  # scheduled
    done: list[TimePoint]
    missed: list[int]
    resumed_from: int  # points already done when this run started
    capture_ids: list[str]


def _state_path(out: Path) -> Path:
    return Path(out) / "timelapse.json"


def _save_state(out: Path, state: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".timelapse-", suffix=".json", dir=out)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(state, f, indent=1)
    os.replace(tmp, _state_path(out))


class _PointContext:
    """The inner job's view of the time-lapse's context: its progress lands in the time point's sub-range."""

    def __init__(self, ctx: JobContext, k: int, n: int) -> None:
        self._ctx, self._k, self._n = ctx, k, n
        self.instrument = ctx.instrument
        self.job_id, self.kind, self.owner = ctx.job_id, ctx.kind, ctx.owner
        self._clock = getattr(ctx, "_clock", None)

    def progress(self, fraction: float, message: str = "", data=None) -> None:
        if isinstance(data, BaseModel):
            data = data.model_dump(mode="json")
        d = {"holding": True, "point": self._k, **({"inner": data} if data is not None else {})}
        f = float(fraction)
        if not 0.0 <= f <= 1.0:  # the inner job's bug, refused as the runner refuses it (never clamped)
            raise ValueError(f"progress fraction must be in [0, 1] (got {fraction!r})")
        self._ctx.progress((self._k + f) / self._n,
                           f"t{self._k + 1}/{self._n}: {message}", d)

    @property
    def cancelled(self) -> bool:
        return self._ctx.cancelled

    def check_cancelled(self) -> None:
        self._ctx.check_cancelled()

    def require_motion(self):  # a stack or autofocus point needs it (it failed with AttributeError)
        return self._ctx.require_motion()

    def sleep(self, dt_s: float) -> None:
        self._ctx.sleep(dt_s)

    def wait_stage(self, timeout_s: float = 60.0) -> None:
        self._ctx.wait_stage(timeout_s)

    def lock_camera(self) -> None:
        self._ctx.lock_camera()

    @property
    def holding(self) -> bool:
        return self._ctx.holding

    def release_hardware(self) -> None:  # a time point holds the hardware throughout
        pass

    def acquire_hardware(self) -> None:
        pass


@register_job
class TimelapseJob(Job):
    kind = "timelapse"
    Params = TimelapseParams
    Result = TimelapseResult

    def run(self, ctx: JobContext, params: TimelapseParams) -> TimelapseResult:
        out = Path(params.out)
        n = params.points
        state: dict | None = None
        if params.resume and _state_path(out).exists():
            state = json.loads(_state_path(out).read_text(encoding="utf-8"))
            if (state.get("interval_s"), state.get("points"), state.get("action")) != \
                    (params.interval_s, n, params.action):
                raise ValueError(f"out: {out} holds a different time-lapse ({state.get('action')}, "
                                 f"{state.get('points')} points every {state.get('interval_s')} s); "
                                 "give another folder or resume: false")
        inst = ctx.instrument
        motion = getattr(inst, "motion", None)
        pos = params.position_um
        if pos is None and state is not None and state.get("position_um"):
            pos = tuple(state["position_um"])
        if pos is None and params.return_to_position and motion is not None:
            pos = tuple(float(v) for v in motion.position_um())
        if state is None:
            state = {"action": params.action, "interval_s": params.interval_s, "points": n,
                     "start_s": time.time(), "position_um": pos, "done": [], "missed": []}
            _save_state(out, state)
        done = {int(p["index"]) for p in state["done"]}
        resumed_from = len(done)
        cls = job_class(params.action)
        late = max(LATE_S, params.interval_s / 2)
        for k in range(n):
            if k in done or k in state["missed"]:
                continue
            due = state["start_s"] + k * params.interval_s
            wait = due - time.time()
            if wait < -late:
                state["missed"].append(k)
                _save_state(out, state)
                continue
            if wait > 0:
                ctx.release_hardware()
                ctx.progress(k / n, f"t{k + 1}/{n} in {wait:.0f} s", {"holding": False, "point": k, "next_s": due})
                while True:  # on the wall clock: a time-lapse is about the specimen's time
                    left = due - time.time()
                    if left <= 0:
                        break
                    ctx._cancel.wait(min(left, 0.25))  # noqa: SLF001
                    ctx.check_cancelled()
            ctx.acquire_hardware()
            ctx.progress(k / n, f"t{k + 1}/{n}", {"holding": True, "point": k})
            ctx.wait_stage(120.0)  # a manual move between points ends first
            if params.return_to_position and pos is not None and motion is not None:
                motion.move_to_um(*pos, wait=False)
                ctx.wait_stage(120.0)
            t0 = time.time()
            inner = cls.Params.model_validate(params._inner(k))
            res = cls().run(_PointContext(ctx, k, n), inner)
            res = res if isinstance(res, BaseModel) else cls.Result.model_validate(res)
            state["done"].append({"index": k, "due_s": due, "started_s": t0, "finished_s": time.time(),
                                  "result": res.model_dump(mode="json")})
            _save_state(out, state)
        ctx.release_hardware()
        ctx.progress(1.0, f"{len(state['done'])} of {n} time points", {"holding": False})
        points = [TimePoint(**p) for p in sorted(state["done"], key=lambda p: p["index"])]
        ids = [p.result["capture_id"] for p in points if p.result.get("capture_id")]
        return TimelapseResult(out=out, points=n, done=points, missed=sorted(state["missed"]),
                               resumed_from=resumed_from, capture_ids=ids)
