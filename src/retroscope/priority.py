"""Thread priorities: background work yields the CPU to motion, jobs and the live view on a 2-core Pi."""

from __future__ import annotations

import os
import threading


def lower_thread_priority(nice: int) -> None:
    """Raise the calling thread's nice value by `nice` (Linux: a thread is a task of its own); elsewhere
    nothing happens."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except (AttributeError, OSError):
        pass
