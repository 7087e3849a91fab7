"""retroscope.priority: per-thread nice values, and the GIL handed over quickly in the server."""

from __future__ import annotations

import os
import sys
import threading

import pytest

from retroscope.priority import GIL_SWITCH_INTERVAL_S, lower_thread_priority, one_blas_thread, quick_gil_handover


def test_quick_gil_handover_shortens_the_switch_interval():
    before = sys.getswitchinterval()
    try:
        quick_gil_handover()
        assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_INTERVAL_S)
        assert GIL_SWITCH_INTERVAL_S < 0.005  # shorter than CPython's default
    finally:
        sys.setswitchinterval(before)


def test_one_blas_thread_limits_blas_to_one_thread():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import numpy  # noqa: F401  (its BLAS is loaded)

    blas = [i for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]
    if not blas:
        pytest.skip("no BLAS library loaded")
    try:
        one_blas_thread()
        assert {i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"} == {1}
    finally:
        threadpoolctl.threadpool_limits(max(i["num_threads"] for i in blas), user_api="blas")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice values are Linux's")
def test_lower_thread_priority_nices_only_the_calling_thread():
    def nice() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    mine = nice()
    seen: list[int] = []

    def worker() -> None:
        lower_thread_priority(3)
        seen.append(nice())

    t = threading.Thread(target=worker)
    t.start()
    t.join(10)
    assert seen == [min(19, mine + 3)]
    assert nice() == mine


def test_the_registration_runs_blas_on_one_thread_and_gives_it_back():
    threadpoolctl = pytest.importorskip("threadpoolctl")
    from retroscope.priority import single_threaded_blas

    def blas_threads() -> set[int]:
        return {i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"}

    before = blas_threads()
    if not before:
        pytest.skip("no BLAS library loaded")
    for _ in range(2):  # the controller is made once and reused
        with single_threaded_blas():
            assert blas_threads() == {1}
        assert blas_threads() == before
