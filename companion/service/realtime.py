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
- a nice value (``control.service_nice``) for every other thread of the service's process
  (the event loop, MAVSDK's threads, the workers that send the setpoints): with the servo
  loop in its own process, a setpoint otherwise waits behind normal-priority work on its way
  out (loaded, sample-to-setpoint p99 5.7 ms at nice 0, 3.6 ms at -10). A negative value
  needs CAP_SYS_NICE or RLIMIT_NICE (systemd: ``Nice=`` does it for the whole unit);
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

__all__ = [
    "lock_memory",
    "promote_current_thread",
    "renice_process_threads",
    "set_gil_switch_interval",
    "set_threads_nice",
]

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


def renice_process_threads(nice: int) -> str:
    """Set ``nice`` for every thread of this process (Linux nice is per thread; threads
    started later inherit their creator's); say what it got."""
    if nice == 0:
        return "service threads at nice 0 (control.service_nice = 0)"
    refused, tids, error = set_threads_nice(nice)
    if refused:
        return (
            f"service threads not reniced: nice {nice} refused for {refused} of {len(tids)} ({error}); "
            "grant CAP_SYS_NICE or set Nice= in the unit"
        )
    return f"service threads at nice {nice}"


def set_threads_nice(nice: int) -> tuple[int, list[int], str]:
    """Set ``nice`` for every thread of this process; returns how many refused, the thread
    ids, and the last refusal's reason (a higher nice than now is always permitted: the way
    back after :func:`renice_process_threads`)."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    refused = 0
    error = ""
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        except OSError as exc:
            refused += 1
            error = exc.strerror or str(exc)
    return refused, tids, error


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
