"""Thread priorities, the GIL and BLAS threads: background work yields the CPU to motion, jobs and the live view on
a 2-core Pi.

A thread's nice value only helps where it shares no GIL with the work it should yield to: a niced Python thread
that holds the GIL while the machine is busy stalls every thread of its process until the scheduler runs it
again. So the live view's producer keeps the server's priority, and the server hands the GIL over often
(`quick_gil_handover`). Its threads are its parallelism: BLAS gets one thread (`one_blas_thread`).
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import threading

# How long a thread may keep the GIL while another waits for it (CPython's default is 5 ms). The live view's
# producer gives the GIL up for each OpenCV pass of a frame (a dozen of them) and waited up to the interval to
# get it back each time while a job's thread ran Python code: at 1 ms it took 23 frames/s during a scan at load
# ~20 where it took 17 at 5 ms.
GIL_SWITCH_INTERVAL_S = 0.001


def quick_gil_handover() -> None:
    """Let a thread waiting for the GIL get it after GIL_SWITCH_INTERVAL_S (process-wide; the server calls it)."""
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)


@functools.cache
def _blas_controller():
    """threadpoolctl's controller, made once (numpy and its BLAS are loaded by then): threadpool_limits() scans
    the loaded libraries on every call (5.6 ms of Python holding the GIL per registered pair on a busy machine,
    against 0.02 ms for the controller's limit()). None without threadpoolctl."""
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover
        return None
    return ThreadpoolController()


def single_threaded_blas():
    """A context with BLAS on one thread, given back after: work on our own threads (registration pairs, the
    flat field's small least squares, the simulator's specimen noise) where BLAS threads on top only contend
    (2.4× slower on a busy 2-core machine). Without threadpoolctl, nothing."""
    ctl = _blas_controller()
    return contextlib.nullcontext() if ctl is None else ctl.limit(limits=1, user_api="blas")


def one_blas_thread() -> None:
    """BLAS (OpenBLAS under numpy) on one thread, process-wide, from now on (the server calls it). Its worker
    threads spin while they wait: beside other busy processes a simulator's 512² specimen tile (small matrix
    products) took 0.8 s with two of them and 0.2 s with one, the same bytes. Without threadpoolctl, nothing."""
    single_threaded_blas()  # not entered as a context: the limit stays


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value by `nice` (Linux: a thread is a task of its own); elsewhere
    nothing happens."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except (AttributeError, OSError):
        pass
