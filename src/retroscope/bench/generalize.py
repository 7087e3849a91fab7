"""`retroscope bench generalize`: the calibration chain and the workflows on unseen virtual microscopes, run from
outside through the REST API as a client would, a new `retroscope serve` per microscope.

Each microscope is drawn (`draw_microscope`) from the ranges in `RANGES`, every draw from `--seed`: µm/step per
axis, backlash, jitter and compliance up to 2× the reference, camera rotation anywhere in ±180°, either flip,
µm/px ±20% from the nominal description, parfocal and parcentric offsets, the specimen's seed and a tissue or
sparse section. The instrument knows only the nominal stand description (the same for all of them); the
client then, per microscope:

1. starts a server with the stage micrometer on and runs `calibrate.all` up to the pixel scale, stops it, and
   starts another on the tissue slide (the slide change), same profile folder: `calibrate.all` from the
   camera↔stage step on (offsets: 10x, what the re-localization may use);
2. closed-loop moves (µm, through the calibrated profiles), autofocus from 1.5 DOF off, a 4×4 scan at 4x with
   stitching, a re-localization on that scan, a hand move and another re-localization (scored: the change of
   the instrument's position against the true hand move).

Scoring reads the simulator's truth through `/sim/truth` and `/sim/frames` only (the config it reports holds
the drawn values; the frames, where each frame truly was). A chain that stops with a message and advice counts
as `refused_clearly`; a chain that completes with a calibration outside its target counts as `silently_wrong`.
`stitch_0.5px` scores the tiles the registration measured (mean error ≤ 0.5 px) and the tiles it could not
measure and placed by the stage by whether they lie within what the stitch said of them (`_stitch_errors_px`).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from retroscope.atomic import atomic_file

# Every range and seed of the drawn microscopes, in one place.
RANGES = {
    "um_per_step": (1.2, 5.0),              # per axis x, y
    "backlash_steps": (20.0, 250.0),        # per axis x, y
    "jitter_compliance_factor": (0.0, 2.0),  # × the reference's backlash jitter and compliance, per axis
    "rotation_deg": (-180.0, 180.0),
    "flip_probability": 0.5,                # each of flip_x, flip_y
    "um_per_px_frac": (-0.2, 0.2),          # from the nominal description's µm/px, all objectives together
    "parfocal_um": (-25.0, 25.0),           # per objective other than 4x
    "parcentric_um": (-40.0, 40.0),         # per objective other than 4x, per axis
    "specimen_seed": (1, 1_000_000),
    "tissue_fraction": {"tissue": 0.7, "sparse": 0.3},
}
TARGETS = ("pixel_scale_0.2pct", "rotation_0.2deg", "stage_scale_1pct", "backlash_10pct", "closed_loop_2.5um",
           "autofocus_dof4", "stitch_0.5px", "relocalize_2um")
CHAIN = {"stage_scale_n": 10, "z_n": 3, "backlash_reversals": 4, "offsets_objectives": ["10x"]}  # 10x: the relocalize
SIM_SPEED = 100.0


def draw_microscope(rng: np.random.Generator) -> dict:
    """Sim-config overrides of one unseen microscope (reproducible from the generator's seed)."""
    from retroscope.motion.nominal import nominal_objective_profiles, packaged_stand
    from retroscope.sim.config import load_sim_config

    ref = load_sim_config(None)
    stage: dict = {}
    for a in "xy":
        ac = getattr(ref.stage, a)
        f = rng.uniform(*RANGES["jitter_compliance_factor"])
        stage[a] = {"um_per_step": float(rng.uniform(*RANGES["um_per_step"])),
                    "backlash_steps": float(rng.uniform(*RANGES["backlash_steps"])),
                    "backlash_jitter_steps": float(ac.backlash_jitter_steps * f),
                    "compliance_steps": float(ac.compliance_steps * f)}
    nominal = nominal_objective_profiles(packaged_stand(), {"full": ref.camera.width})
    scale = 1.0 + rng.uniform(*RANGES["um_per_px_frac"])
    objectives = {}
    for name, o in ref.optics.objectives.items():
        entry = {"na": o.na, "um_per_px": nominal[name].um_per_px["full"] * scale if name in nominal
                 else o.um_per_px * scale, "parfocal_um": 0.0, "parcentric_um": [0.0, 0.0]}
        if name != "4x":
            entry["parfocal_um"] = float(rng.uniform(*RANGES["parfocal_um"]))
            entry["parcentric_um"] = [float(rng.uniform(*RANGES["parcentric_um"])) for _ in range(2)]
        objectives[name] = entry
    kind = "sparse" if rng.random() < 0.5 else "tissue"
    return {
        "seed": int(rng.integers(*RANGES["specimen_seed"])),
        "stage": stage,
        "optics": {"camera_rotation_deg": float(rng.uniform(*RANGES["rotation_deg"])),
                   "flip_x": bool(rng.random() < RANGES["flip_probability"]),
                   "flip_y": bool(rng.random() < RANGES["flip_probability"]),
                   "objectives": objectives},
        "specimen": {"kind": "tissue", "tissue_fraction": RANGES["tissue_fraction"][kind]},
        "_label": kind,
    }


def _toml(d: dict) -> str:
    """The overrides as a sim-config TOML file: [a.b] tables; each objective an inline table."""
    out: list[str] = []

    def emit(table: dict, path: list[str]) -> None:
        scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and not k.startswith("_")}
        if path == ["optics", "objectives"]:
            out.append("[optics.objectives]")
            for name, o in table.items():
                out.append(f'"{name}" = {{ ' + ", ".join(f"{k} = {json.dumps(v)}" for k, v in o.items()) + " }")
            return
        if scalars:
            if path:
                out.append(f"[{'.'.join(path)}]")
            out.extend(f"{k} = {json.dumps(v)}" for k, v in scalars.items())
        for k, v in table.items():
            if isinstance(v, dict):
                emit(v, path + [k])

    emit(d, [])
    return "\n".join(out) + "\n"


class _Server:
    """`retroscope serve` in its own process group on a free port, as a user starts it."""

    def __init__(self, folder: Path, sim_config: Path) -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        self.log = open(folder / f"serve-{port}.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "retroscope.cli", "serve", "--port", str(port), "--sim-speed", str(SIM_SPEED),
             "--stream-fps", "1", "--sim-config", str(sim_config), "--config-dir", str(folder / "cfg"),
             "--data-dir", str(folder / "data")], stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)

    def __enter__(self):
        try:
            return self._connect()
        except BaseException:
            self._stop()  # a server that never served a client: not left running
            raise

    def _connect(self):
        import httpx

        t_end = time.monotonic() + 300
        while True:
            try:
                if httpx.get(self.url + "/api/v1/status", timeout=5).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if self.proc.poll() is not None or time.monotonic() > t_end:
                raise RuntimeError(f"retroscope serve did not start (see {self.log.name})")
            time.sleep(0.5)
        from retroscope.client import Microscope

        self.scope = Microscope(self.url, timeout_s=120.0)
        self.scope.take_lease("bench generalize")
        return self.scope

    def __exit__(self, *exc) -> None:
        try:
            # the lease is kept in the config dir across restarts: the next server on this folder (the slide
            # change) would refuse this bench's next client
            self.scope.release_lease()
        except Exception:  # noqa: BLE001 - a server already gone: nothing to release
            pass
        try:
            self.scope.close()
        finally:
            self._stop()

    def _stop(self) -> None:
        try:
            os.killpg(self.proc.pid, signal.SIGINT)
            self.proc.wait(60)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self.log.close()


def _rotation_error_deg(measured: list[list[float]], truth: dict) -> float:
    """Angle (°) between the measured and the true camera↔stage orientation; 180 when the flips differ."""
    th = math.radians(truth["camera_rotation_deg"])
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    flips = np.diag([-1.0 if truth["flip_x"] else 1.0, -1.0 if truth["flip_y"] else 1.0])
    a_true = rot @ flips
    a = np.array(measured, float)
    a = a / math.sqrt(abs(np.linalg.det(a)))
    m = np.linalg.inv(a_true) @ a  # a rotation by the error when the flips agree
    if np.linalg.det(m) < 0:
        return 180.0
    return abs(math.degrees(math.atan2(m[1, 0], m[0, 0])))


STAGE_PLACED_SIGMAS = 3.0  # a tile the stitch placed by the stage is honest while its error is within this × what it said


def _stitch_errors_px(folder: Path, frames: list[dict], optics: dict) -> dict:
    """The stitch's tile positions against where the frames truly were (/sim/frames), over the tiles with
    content (a blank field of a sparse section has nothing to misplace).

    A tile the registration measured is scored by its error (`mean_px`, `max_px`: the target is the mean, after
    the mean offset of those tiles). A tile it could not measure (its overlaps blank glass: an isolated fragment
    of a sparse section, more than a field from any other tissue) the stitch places by the stage and lists with
    the stage's uncertainty (`stage_placed`); no image can say where it lies, so it is scored by whether its
    error is within STAGE_PLACED_SIGMAS × that uncertainty (`stage_placed_beyond`: not honest). The mean over all
    the tiles with content, measured or not, is reported too (`all_content_mean_px`, `all_content_max_px`)."""
    from retroscope.acquisition.scan import load_scan

    meta, recs = load_scan(folder)
    stitched = json.loads((folder / "stitch.json").read_text(encoding="utf-8"))
    per_tile = {t["index"]: t for t in stitched["per_tile"]}
    order = [t["index"] for t in stitched["per_tile"]]
    stated = {order[p["tile"]]: p["uncertainty_px"] for p in stitched["summary"].get("stage_placed", [])}
    times = np.array([f["timestamp_s"] for f in frames])
    solved, true_um, registered, index = [], [], [], []
    for r in recs:
        k = int(np.argmin(np.abs(times - r.time_s)))
        if abs(times[k] - r.time_s) > 1e-6:
            raise ValueError(f"tile {r.index}: its frame is not among the simulator's remembered frames")
        if r.empty:
            continue
        f = frames[k]["stage_um"]
        true_um.append((f["x"], f["y"]))
        solved.append(per_tile[r.index]["solved_px"])
        registered.append(bool(per_tile[r.index]["registered"]))
        index.append(r.index)
    th = math.radians(optics["camera_rotation_deg"])
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    flips = np.diag([-1.0 if optics["flip_x"] else 1.0, -1.0 if optics["flip_y"] else 1.0])
    binning = 1 if meta["camera"]["mode"] == "full" else 2
    a_true = rot @ flips / (optics["objectives"][meta["objective"]]["um_per_px"] * binning)
    reg = np.array(registered, bool)
    out: dict = {"tiles_with_content": len(solved), "unregistered_with_content": int((~reg).sum())}
    if reg.sum() < 2:
        return out
    d = np.array(solved, float) + np.array(true_um, float) @ a_true.T  # solved − true (true origin: −A·s)
    every = np.hypot(*(d - d.mean(axis=0)).T)  # after the mean offset of all of them
    e = np.hypot(*(d - d[reg].mean(axis=0)).T)  # after the measured tiles' mean offset
    placed = [{"tile": i, "error_px": round(float(err), 2), "uncertainty_px": stated.get(i)}
              for i, err, ok in zip(index, e, reg) if not ok]
    beyond = sum(p["uncertainty_px"] is None or p["error_px"] > STAGE_PLACED_SIGMAS * p["uncertainty_px"]
                 for p in placed)
    out.update(mean_px=float(e[reg].mean()), max_px=float(e[reg].max()), stage_placed=placed,
               stage_placed_beyond=int(beyond), all_content_mean_px=float(every.mean()),
               all_content_max_px=float(every.max()))
    return out


def run_microscope(overrides: dict, folder: Path, say: Callable[[str], None]) -> dict:
    """The chain and the workflows on one drawn microscope; per-target pass/fail and the figures."""
    from retroscope.client import JobFailed, MicroscopeError

    folder.mkdir(parents=True, exist_ok=True)
    tissue = folder / "tissue.toml"
    tissue.write_text(_toml(overrides), encoding="utf-8")
    micro = folder / "micrometer.toml"
    micro.write_text(_toml({**overrides, "specimen": {"kind": "micrometer"}}), encoding="utf-8")
    out: dict = {"label": overrides.get("_label"), "chain": None, "targets": {}, "figures": {}}
    try:
        say("pixel scale on the micrometer")
        with _Server(folder, micro) as scope:
            first = scope.run("calibrate.all", {"until_step": "pixel_scale", "slide_change": False, **CHAIN})
        say("chain on tissue")
        with _Server(folder, tissue) as scope:
            truth = scope._json("GET", "/sim/truth")["config"]
            rest = scope.run("calibrate.all", {"from_step": "camera_stage", **CHAIN})
            out["chain"] = "completed"
            s = {**rest["summary"], "um_per_px": first["summary"].get("um_per_px", {})}
            out["figures"]["summary"] = s
            cam = next(r for st in rest["steps"] for r in st["results"] if r["kind"] == "calibrate.camera_stage")
            t = out["targets"]
            upp = truth["optics"]["objectives"]["4x"]["um_per_px"]
            t["pixel_scale_0.2pct"] = abs(s["um_per_px"]["4x"] / upp - 1) <= 0.002
            rot_err = _rotation_error_deg(cam["matrix"], truth["optics"])
            out["figures"]["rotation_error_deg"] = rot_err
            t["rotation_0.2deg"] = rot_err <= 0.2
            errs = {a: s["um_per_step"][a] / truth["stage"][a]["um_per_step"] - 1 for a in "xy"}
            out["figures"]["stage_scale_error"] = errs
            t["stage_scale_1pct"] = all(abs(e) <= 0.01 for e in errs.values())
            berrs = {a: s["backlash_steps"][a] / truth["stage"][a]["backlash_steps"] - 1 for a in "xy"}
            out["figures"]["backlash_error"] = berrs
            t["backlash_10pct"] = all(abs(e) <= 0.1 for e in berrs.values())
            out["silently_wrong"] = not all(t[k] for k in ("pixel_scale_0.2pct", "rotation_0.2deg",
                                                           "stage_scale_1pct", "backlash_10pct"))
            say("closed-loop moves")
            cl = []
            try:
                for dx, dy in ((400.0, -250.0), (-700.0, 300.0), (150.0, 500.0)):
                    before = scope._json("GET", "/sim/truth")["stage_um"]
                    scope.move(x_um=dx, y_um=dy, compensation="slack_state", closed_loop=True)
                    after = scope._json("GET", "/sim/truth")["stage_um"]
                    cl.append(math.hypot(after["x"] - before["x"] - dx, after["y"] - before["y"] - dy))
                out["figures"]["closed_loop_error_um"] = cl
                t["closed_loop_2.5um"] = max(cl) <= 2.5
            except MicroscopeError as exc:  # refused (e.g. a blank field it cannot register): a miss, said
                out["figures"]["closed_loop_error"] = str(exc)
                t["closed_loop_2.5um"] = False
            say("autofocus")
            dof = 0.55 / truth["optics"]["objectives"]["4x"]["na"] ** 2
            scope.move(z_um=1.5 * dof)
            try:
                scope.run("autofocus", {})
                tr = scope._json("GET", "/sim/truth")
                af = abs(tr["stage_um"]["z"] - tr["focus_z_um"])
                out["figures"]["autofocus_error_dof"] = af / dof
                t["autofocus_dof4"] = af <= dof / 4
            except JobFailed as exc:
                out["figures"]["autofocus_error"] = str(exc)
                t["autofocus_dof4"] = False
            say("4×4 scan, stitch, relocalize")
            try:
                centre = scope.position()  # the grid is laid around it: the tissue the chain found
                scan = scope.run("scan", {"plan": {"kind": "grid", "rows": 4, "cols": 4, "overlap_pct": 15}})
                out["figures"]["scan"] = {k: scan.get(k) for k in ("tiles", "out") if k in scan}
                try:
                    st = scope.run("stitch", {"folder": scan.get("out")}) if scan.get("out") else None
                    if st:
                        frames = scope._json("GET", "/sim/frames")["frames"]
                        (folder / SIM_FRAMES).write_text(json.dumps(frames), encoding="utf-8")  # to score again
                        err = _stitch_errors_px(Path(scan["out"]), frames, truth["optics"])
                        out["figures"]["stitch"] = {"tiles": st["tiles"], "unregistered": len(st["unregistered"]),
                                                    **err}
                        t["stitch_0.5px"] = (err.get("mean_px", math.inf) <= 0.5
                                             and err.get("stage_placed_beyond") == 0)
                except JobFailed as exc:
                    out["figures"]["stitch"] = str(exc)
                    t["stitch_0.5px"] = False
                # back on the tissue at the scan's centre, as a person looks at tissue to re-localize (the last
                # tile of a sparse section is often glass: "the view has nothing to match", seed 1 microscopes
                # 0 and 4), and located on the scan once there first: the open-loop estimate after the scan's
                # moves is not what is scored, the re-localization after the hand move is
                scope.move(x_um=centre["x_um"], y_um=centre["y_um"], relative=False)
                scope.run("relocalize", {})
                before_i, before_t = scope.position(), scope._json("GET", "/sim/truth")["stage_um"]
                scope._json("POST", "/sim/hand_move", json={"dx_um": 180.0, "dy_um": -120.0})
                scope.run("relocalize", {})
                after_i, after_t = scope.position(), scope._json("GET", "/sim/truth")["stage_um"]
                rl = math.hypot((after_i["x_um"] - before_i["x_um"]) - (after_t["x"] - before_t["x"]),
                                (after_i["y_um"] - before_i["y_um"]) - (after_t["y"] - before_t["y"]))
                out["figures"]["relocalize_error_um"] = rl
                t["relocalize_2um"] = rl <= 2.0
            except MicroscopeError as exc:  # a job that failed, or a move refused
                out["figures"]["scan_relocalize_error"] = str(exc)
                t["relocalize_2um"] = False
                t.setdefault("stitch_0.5px", False)
    except JobFailed as exc:
        msg = str(exc)
        out["chain"] = "refused" if "What to do:" in msg else "failed"
        out["error"] = msg
    return out


FINISHED = "finished.json"  # a microscope's result, beside the drawn overrides it was run with
SIM_FRAMES = "sim-frames.json"  # where the simulator says the frames truly were (scoring only)


def _finished(folder: Path, overrides: dict) -> dict | None:
    """The result a run with this `--work` left for this microscope, if it was drawn the same."""
    try:
        kept = json.loads((folder / FINISHED).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    same = kept.get("overrides") == json.loads(json.dumps(overrides, default=str))
    return kept.get("result") if same else None


def bench_generalize(n: int = 20, seed: int = 0, work: Path | None = None,
                     progress: Callable[[float, str], None] | None = None) -> dict:
    say = progress or (lambda f, m: None)
    rng = np.random.default_rng(seed)
    draws = [draw_microscope(rng) for _ in range(n)]  # all drawn first: the set depends on the seed alone
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="retroscope-bench-generalize-"))
    runs, reused = [], []
    for i, d in enumerate(draws):
        folder = work / f"microscope-{i:02d}"
        kept = _finished(folder, d)
        if kept is not None:  # an interrupted run goes on: the microscopes it finished are not run again
            runs.append(kept)
            reused.append(i)
            continue
        # a run cut off on this microscope left its calibration in cfg/: its servers would start from that,
        # not from the nominal profiles
        shutil.rmtree(folder, ignore_errors=True)
        runs.append(run_microscope(d, folder, lambda m, i=i: say(i / n, f"microscope {i + 1}/{n}: {m}")))
        with atomic_file(folder / FINISHED) as f:
            f.write(json.dumps({"overrides": d, "result": runs[-1]}, default=str).encode())
        (work / "runs.json").write_text(json.dumps(runs, indent=1, default=str), encoding="utf-8")
    completed = [r for r in runs if r["chain"] == "completed"]
    targets = {}
    for k in TARGETS:
        vals = [r["targets"].get(k) for r in completed]
        targets[k] = None if any(v is None for v in vals) and vals else sum(bool(v) for v in vals)
    say(1.0, "done")
    return {"microscopes": n, "chain_completed": len(completed), "targets": targets,
            "refused_clearly": sum(r["chain"] == "refused" for r in runs),
            "silently_wrong": sum(bool(r.get("silently_wrong")) for r in runs),
            "seed": seed, "work": str(work), "reused": reused, "runs": runs}
