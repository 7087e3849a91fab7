"""`retroscope bench generalize --work DIR`: an interrupted run goes on where it stopped (a seed's 20 microscopes
take 2.5–3.5 h here), and a microscope is never credited with a result from another draw."""

from __future__ import annotations

import json

import numpy as np

from retroscope.bench import generalize


def test_an_interrupted_run_keeps_the_microscopes_it_finished(tmp_path, monkeypatch):
    ran: list[str] = []

    def run(overrides, folder, say):  # the bookkeeping only: one microscope's real run is 6–11 min
        ran.append(folder.name)
        assert not (folder / "cfg").exists()  # every microscope's servers start from the nominal profiles
        (folder / "cfg").mkdir(parents=True)
        (folder / "cfg" / "stage.toml").write_text("# what a chain calibrated\n")
        if folder.name == "microscope-01" and len(ran) == 2:
            raise KeyboardInterrupt  # the operator stops the first run in its second microscope
        return {"label": overrides.get("_label"), "chain": "completed", "targets": {}, "figures": {}}

    monkeypatch.setattr(generalize, "run_microscope", run)
    try:
        generalize.bench_generalize(n=3, seed=5, work=tmp_path)
    except KeyboardInterrupt:
        pass
    assert ran == ["microscope-00", "microscope-01"]
    assert not (tmp_path / "microscope-01" / generalize.FINISHED).exists()  # nothing half-written
    res = generalize.bench_generalize(n=3, seed=5, work=tmp_path)
    assert ran[2:] == ["microscope-01", "microscope-02"] and res["reused"] == [0]
    assert res["chain_completed"] == 3 and len(res["runs"]) == 3
    # another seed draws other microscopes into the same folders: none of the kept results is taken for them
    res = generalize.bench_generalize(n=3, seed=6, work=tmp_path)
    assert res["reused"] == [] and ran[4:] == ["microscope-00", "microscope-01", "microscope-02"]
    kept = json.loads((tmp_path / "microscope-00" / generalize.FINISHED).read_text())
    draw = generalize.draw_microscope(np.random.default_rng(6))
    assert kept["overrides"] == json.loads(json.dumps(draw, default=str))


def test_the_stitch_is_scored_against_where_each_tile_truly_was(tmp_path):
    """`stitch_0.5px`: the stitched positions against the frames' truth the server keeps (/sim/frames), the same
    figure a truth camera in the process gives. On a camera turned −107° and flipped, every tile registers."""
    from retroscope.acquisition.scan import FocusPlan, ScanParams, ScanPlan, load_scan, run_scan, stitch_scan_folder
    from retroscope.bench.stitch import _profiles
    from retroscope.bench.truth import TruthCamera
    from retroscope.imaging.stitch import position_errors
    from retroscope.instrument import build_sim_instrument
    from retroscope.motion import Motion
    from retroscope.sim.clock import VirtualClock
    from retroscope.sim.config import load_sim_config

    cfg = load_sim_config(overrides={"optics": {"camera_rotation_deg": -107.0, "flip_x": True}})
    clock = VirtualClock()
    inst = build_sim_instrument(cfg, clock, "4x")
    inst.camera.set_mode("half")
    vm = inst.sim
    x0, y0 = 243.0, 1745.0
    vm.stage.place_um(x0 - 300, y0 - 300, vm.truth_focus_z_um(x0, y0, "4x"))
    profile, obj = _profiles(cfg, vm)
    cam = TruthCamera(inst.camera, vm)
    motion = Motion(inst.stage, profile, camera=cam, objective=obj)
    a = vm.truth_matrix("4x", "half")
    out = tmp_path / "scan"
    run_scan(motion, cam, ScanParams(plan=ScanPlan(rows=3, cols=3, center_um=(x0, y0), overlap_pct=15), out=out,
                                     objective="4x", matrix=a.tolist(), focus=FocusPlan(mode="none")), clock=clock)
    res = stitch_scan_folder(out, progress=lambda f, m: None)
    assert res["unregistered"] == []
    frames = [{"timestamp_s": t, "stage_um": {"x": x, "y": y, "z": z}} for t, x, y, z in vm.frames_truth]
    score = generalize._stitch_errors_px(out, frames, cfg.optics.model_dump(mode="json"))
    _, recs = load_scan(out)
    solved = {t["index"]: t["solved_px"] for t in json.loads((out / "stitch.json").read_text())["per_tile"]}
    truth_px = -(np.array(cam.of_tiles(recs)[0]) @ a.T)
    e = position_errors(np.array([solved[r.index] for r in recs]), truth_px)
    assert score["tiles_with_content"] == 9 and score["unregistered_with_content"] == 0
    assert abs(score["mean_px"] - e.mean()) < 1e-9
    assert score["max_px"] < 0.5
    assert score["stage_placed"] == [] and score["stage_placed_beyond"] == 0

    # a tile the stitch could not measure (its overlaps glass): placed by the stage, 30 px off here, and listed
    # with the stage's uncertainty; honest while the error is within 3 × that, not beyond
    stitched = json.loads((out / "stitch.json").read_text())
    t4 = next(t for t in stitched["per_tile"] if t["index"] == 4)
    t4["registered"] = False
    t4["solved_px"] = [t4["solved_px"][0] + 30.0, t4["solved_px"][1]]
    for sigma, beyond in ((15.0, 0), (5.0, 1)):
        stitched["summary"]["stage_placed"] = [{"tile": stitched["per_tile"].index(t4), "uncertainty_px": sigma,
                                                "why": "no accepted pair"}]
        (out / "stitch.json").write_text(json.dumps(stitched))
        placed = generalize._stitch_errors_px(out, frames, cfg.optics.model_dump(mode="json"))
        assert placed["unregistered_with_content"] == 1 and placed["stage_placed_beyond"] == beyond
        assert placed["stage_placed"][0]["tile"] == 4 and abs(placed["stage_placed"][0]["error_px"] - 30.0) < 1.0
        others = [i for i, r in enumerate(recs) if r.index != 4]
        assert abs(placed["mean_px"] - position_errors(np.array([solved[recs[i].index] for i in others]),
                                                       truth_px[others]).mean()) < 1e-9
        assert placed["all_content_mean_px"] > placed["mean_px"] + 2.0  # (the old figure: 30 px over 9 tiles)
