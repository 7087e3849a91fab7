"""`retroscope bench workflow`'s own parts: the CPU hog stops whatever happens, the NCC scores what it should.

The whole session (chromium through the UI) is the benchmark itself, run by `retroscope bench workflow`."""

from __future__ import annotations

import os

import numpy as np
import pytest

from retroscope.bench.harness import CpuHog
from retroscope.bench.workflow import _ncc


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie is gone for the load
        return f.read().split()[2] != "Z"


def test_cpu_hog_runs_busy_loops_and_stops_them_even_on_an_error():
    pids = []
    with pytest.raises(RuntimeError), CpuHog(2) as hog:
        pids = [p.pid for p in hog.procs]
        assert len(pids) == 2 and all(_alive(p) for p in pids)
        raise RuntimeError("a step blew up")
    assert pids and not any(_alive(p) for p in pids)


def test_ncc_is_one_for_the_same_field_and_low_for_another():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(120, 160))
    assert _ncc(a, 2.0 * a + 5.0) == pytest.approx(1.0)
    assert abs(_ncc(a, rng.normal(size=a.shape))) < 0.1
    assert _ncc(a, np.roll(a, 7, axis=1)) < 0.2  # a field shifted by 7 px is another field for white noise
    assert _ncc(a, np.zeros_like(a)) == 0.0
