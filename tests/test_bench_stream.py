"""The stream benchmark's client (raw socket, part headers only) against a real uvicorn server, and its figures."""

from __future__ import annotations

import socket
import threading
import time


from retroscope.bench.stream import TARGETS, _Client, _LoadSampler, _p95, loaded_target_met, targets_met
from retroscope.server import build_runtime, create_app


def test_client_reads_parts_with_capture_timestamps(tmp_path):
    import uvicorn

    rt = build_runtime(sim=True, sim_speed=50, config_dir=tmp_path / "cfg", data_dir=tmp_path / "data")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    srv = uvicorn.Server(uvicorn.Config(create_app(rt), host="127.0.0.1", port=port, log_level="warning",
                                        timeout_graceful_shutdown=1))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    try:
        t_end = time.monotonic() + 30
        while not srv.started:
            assert time.monotonic() < t_end
            time.sleep(0.05)
        c = _Client("127.0.0.1", port)
        c.start()
        t_end = time.monotonic() + 30
        while len(c.parts) < 5 and c.error is None and time.monotonic() < t_end:
            time.sleep(0.05)
        c.close()
        assert c.error is None and len(c.parts) >= 5
        lat = [(got - cap) * 1000 for got, cap, _ in c.parts]
        assert all(0 <= v < 5000 for v in lat), lat
        assert all(n > 10_000 for _, _, n in c.parts)  # whole 1280×720 JPEGs
    finally:
        srv.should_exit = True
        th.join(15)
        rt.close()


def test_p95_and_targets():
    assert _p95(list(range(101))) == 95
    ok = {"clients": 3, "fps_min": 25.0, "latency_ms_p95": 150.0, "scan_slowdown": 1.05}
    assert all(targets_met(ok, 1280, 720).values())
    assert not targets_met(ok, 640, 360)["fps_min"]
    assert not targets_met({**ok, "scan_slowdown": 1.2})["scan_slowdown"]
    assert set(TARGETS) == {"fps_min", "latency_ms_p95", "scan_slowdown"}


def test_issue_17_target_needs_one_client_the_load_and_the_fps():
    ok = {"clients": 1, "load_1min": 4.0, "fps_median": 15.0}
    assert loaded_target_met(ok)
    assert not loaded_target_met({**ok, "clients": 3})
    assert not loaded_target_met({**ok, "load_1min": 3.9})  # an idle machine proves nothing
    assert not loaded_target_met({**ok, "fps_median": 14.9})


def test_load_is_sampled_only_while_sampling():
    with _LoadSampler(period_s=0.05) as load:
        time.sleep(0.2)
        assert load.samples == []
        with load.sampling():
            time.sleep(0.3)
        n = len(load.samples)
        time.sleep(0.2)
    assert n >= 3 and len(load.samples) == n and all(v >= 0 for v in load.samples)
