"""Which profiles a benchmark's instrument works with (`--profiles`).

- `calibrated` (the default): the calibration chain (`calibrate.all`) runs first on the benchmark's virtual
  microscope, from the nominal profiles, as a user runs it (the stage micrometer for the pixel scale, then the
  tissue slide); the benchmark then uses only what the chain measured. Nothing of the simulator's truth or
  config enters the profiles.
- `truth`: profiles equal to the simulator's mechanics and optics (`bench.truth`), the set-up before the chain
  existed: the workflow alone, with perfect calibration, for comparison.

`by_profiles(modes, run)` runs a benchmark once per mode and reports them side by side: the first mode's
result at the top level (so the JSON keeps its fields), `profiles` naming it, and `by_profiles` with every
mode's result.
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import threading
from pathlib import Path
from typing import Callable

PROFILE_MODES = ("calibrated", "truth")
DEFAULT_PROFILES = "calibrated,truth"
CHAIN = {"stage_scale_n": 10, "z_n": 3, "backlash_reversals": 4}  # the chain's settings for every benchmark
_cache: dict[str, tuple] = {}
_cache_lock = threading.Lock()


def parse_profiles(text: str) -> list[str]:
    """`calibrated`, `truth` or both, comma separated (the first is reported at the top level)."""
    modes = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in modes if m not in PROFILE_MODES]
    if not modes or bad or len(set(modes)) != len(modes):
        raise ValueError(f"--profiles: {text!r} must be calibrated, truth or both comma separated "
                         f"(e.g. {DEFAULT_PROFILES})")
    return modes


def run_chain(cfg, config_dir: Path, objective: str = "4x", progress: Callable[[float, str], None] | None = None,
              params: dict | None = None) -> dict:
    """`calibrate.all` on a fresh virtual microscope built from `cfg`: the micrometer slide first, the slide's own
    specimen after the slide change. Returns the job's result; `RuntimeError` naming the step where it stopped."""
    import retroscope.calibration  # noqa: F401  (registers the jobs)
    from retroscope.acquisition import JobRunner, JobState
    from retroscope.calibration.chain import SLIDE_CHANGE
    from retroscope.instrument import build_sim_instrument
    from retroscope.sim.clock import VirtualClock

    slide = cfg.specimen.model_dump(mode="python")
    inst = build_sim_instrument(cfg.with_overrides({"specimen": {"kind": "micrometer"}}), clock=VirtualClock(),
                                objective=objective)
    vm = inst.sim
    # the user puts the slide on centred and in focus (the set-up places it; the chain never reads where)
    vm.stage.place_um(0.0, 0.0, vm.truth_focus_z_um(0.0, 0.0, objective))
    wanted = threading.Event()

    def on_event(ev):
        if ev.event == "progress":
            if progress is not None:
                progress(ev.progress, ev.message)
            if (ev.data or {}).get("waiting_for") == SLIDE_CHANGE:
                wanted.set()

    try:
        with JobRunner(inst) as runner:
            runner.subscribe(on_event)
            job = runner.submit("calibrate.all", {"config_dir": str(config_dir), "objective": objective,
                                                  **CHAIN, **(params or {})})
            while not runner.info(job).state.finished:
                if wanted.wait(0.05):
                    wanted.clear()
                    vm.load_slide(slide)  # same focus surface: the view stays in focus
                    runner.finish(job)
            info = runner.wait(job)
    finally:
        inst.close()
    if info.state != JobState.completed:
        raise RuntimeError(f"the calibration chain {info.state.value}: {info.error}")
    return info.result


def calibrated_profiles(cfg, reference: str = "4x", progress=None):
    """(stage profile, {objective: profile}, chain result) measured by the chain on this configuration; the
    chain runs once per configuration in a process."""
    from retroscope.motion.profiles import ProfileStore

    key = hashlib.sha256(json.dumps(cfg.model_dump(mode="json"), sort_keys=True).encode()).hexdigest() + reference
    with _cache_lock:
        hit = _cache.get(key)
    if hit is not None:
        return hit
    with tempfile.TemporaryDirectory(prefix="retroscope-bench-chain-") as tmp:
        result = run_chain(cfg, Path(tmp), reference, progress)
        store = ProfileStore(tmp)
        stage = store.load_stage()
        objs = {}
        for name in cfg.optics.objectives:
            o = store.load_objective(name)
            if not o.offsets_reference:
                o.offsets_reference = reference
            objs[name] = o
    out = (stage, objs, result)
    with _cache_lock:
        _cache[key] = out
    return out


def bench_profiles(mode: str, cfg, vm, reference: str = "4x", progress=None):
    """(stage profile, {objective: profile}) for a benchmark in profile mode `mode`."""
    if mode == "truth":
        from retroscope.bench.truth import truth_profiles

        if vm is None:
            from retroscope.sim.microscope import VirtualMicroscope

            vm = VirtualMicroscope(cfg)
        return truth_profiles(cfg, vm, reference)
    if mode == "calibrated":
        stage, objs, _ = calibrated_profiles(cfg, reference, progress)
        return stage.model_copy(deep=True), {k: v.model_copy(deep=True) for k, v in objs.items()}
    raise ValueError(f"profiles: {mode!r} is not one of {PROFILE_MODES}")


def by_profiles(modes: list[str], run: Callable[[str], dict]) -> dict:
    """Run once per profile mode; the first mode's result at the top level, all of them under `by_profiles`."""
    results = {m: run(m) for m in modes}
    first = results[modes[0]]
    return {**first, "profiles": modes[0], "by_profiles": results}
