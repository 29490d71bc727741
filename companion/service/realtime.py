"""Real-time scheduling for the servo thread (Linux): best effort, and always reported.

The 1 kHz servo loop is judged by its worst millisecond. On a loaded 2-core companion
computer a normal-priority thread waits behind every runnable process; SCHED_FIFO puts it
first. What it takes, and what the service does without it:

- ``SCHED_FIFO`` at ``control.realtime_priority`` (1-99; 0: do not ask) for the servo
  thread only (Linux schedules threads, so the event loop and MAVSDK stay SCHED_OTHER).
  Permitted with CAP_SYS_NICE or an RLIMIT_RTPRIO at least that high (systemd:
  ``LimitRTPRIO=``); refused otherwise, and the loop runs as SCHED_OTHER.
- ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (``control.lock_memory``): no page fault on the
  tick. Needs RLIMIT_MEMLOCK (systemd: ``LimitMEMLOCK=``) or CAP_IPC_LOCK.
- the interpreter's GIL switch interval (``control.gil_switch_interval_s``): a thread that
  wants the GIL waits up to this long for the holder to let go (CPython's 5 ms default is
  five servo periods).

Each returns a sentence for the start-up log; none raises.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["lock_memory", "promote_current_thread", "set_gil_switch_interval"]

_MCL_CURRENT = 1
_MCL_FUTURE = 2


def promote_current_thread(priority: int) -> str:
    """Ask SCHED_FIFO at ``priority`` for the calling thread; say what it got."""
    if priority <= 0:
        return "SCHED_OTHER (control.realtime_priority = 0: not asked)"
    if not hasattr(os, "sched_setscheduler"):
        return "SCHED_OTHER (this platform has no sched_setscheduler)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        limit = _rtprio_limit()
        return (
            f"SCHED_OTHER: SCHED_FIFO {priority} refused ({exc.strerror or exc}; RLIMIT_RTPRIO {limit}); "
            "grant LimitRTPRIO= or CAP_SYS_NICE for a real-time servo loop"
        )
    return f"SCHED_FIFO priority {priority}"


def lock_memory(enabled: bool) -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE) if ``enabled``; say what it got."""
    if not enabled:
        return "memory not locked (control.lock_memory = false)"
    name = ctypes.util.find_library("c")
    if sys.platform != "linux" or name is None:
        return "memory not locked (no mlockall on this platform)"
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"memory not locked: mlockall failed ({os.strerror(err)}); grant LimitMEMLOCK=infinity or CAP_IPC_LOCK"
    return "memory locked (mlockall current and future)"


def set_gil_switch_interval(seconds: float) -> str:
    """Set CPython's GIL switch interval (s); say what it is."""
    if seconds > 0.0:
        sys.setswitchinterval(seconds)
    return f"GIL switch interval {sys.getswitchinterval() * 1e3:g} ms"


def _rtprio_limit() -> str:
    try:
        import resource

        soft, _hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    except (ImportError, AttributeError, OSError):
        return "unknown"
    return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)
