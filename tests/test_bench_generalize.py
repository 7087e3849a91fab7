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
        folder.mkdir(parents=True, exist_ok=True)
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
