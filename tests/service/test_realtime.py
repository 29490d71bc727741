"""Real-time scheduling for the servo thread: asked, granted or refused, and always said."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from companion.errors import ConfigError
from companion.service.config import ControlConfig
from companion.service.realtime import (
    lock_memory,
    promote_current_thread,
    renice_process_threads,
    set_gil_switch_interval,
)


def test_not_asked_is_said() -> None:
    assert promote_current_thread(0) == "SCHED_OTHER (control.realtime_priority = 0: not asked)"
    assert lock_memory(False) == "memory not locked (control.lock_memory = false)"


def test_a_thread_gets_fifo_where_permitted_and_says_so() -> None:
    got: list[str] = []
    policy: list[int] = []

    def run() -> None:
        got.append(promote_current_thread(10))
        policy.append(os.sched_getscheduler(0))

    t = threading.Thread(target=run)
    t.start()
    t.join()
    if got[0].startswith("SCHED_FIFO"):
        assert got[0] == "SCHED_FIFO priority 10"
        assert policy[0] == os.SCHED_FIFO
    else:  # no CAP_SYS_NICE and no RLIMIT_RTPRIO here: refused, said, and still running
        assert "refused" in got[0] and "LimitRTPRIO" in got[0]
        assert policy[0] == os.SCHED_OTHER
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only that thread, never the process


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_refused_without_the_rights() -> None:
    """An unprivileged user with RLIMIT_RTPRIO 0 is refused, and told what to grant."""
    code = (
        "import os, resource\n"
        "from companion.service.realtime import promote_current_thread\n"  # imported while readable
        "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
        "os.setgid(65534); os.setuid(65534)\n"
        "print(promote_current_thread(50))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("SCHED_OTHER: SCHED_FIFO 50 refused"), done.stdout
    assert "RLIMIT_RTPRIO 0" in done.stdout and "LimitRTPRIO=" in done.stdout


def test_gil_interval_is_set_and_said() -> None:
    before = sys.getswitchinterval()
    try:
        assert set_gil_switch_interval(0.0005) == "GIL switch interval 0.5 ms"
        assert sys.getswitchinterval() == pytest.approx(0.0005)
    finally:
        sys.setswitchinterval(before)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [("realtime_priority", 100, "realtime_priority"), ("realtime_priority", True, "realtime_priority"),
     ("lock_memory", "yes", "lock_memory"), ("gil_switch_interval_s", 0.01, "gil_switch_interval_s"),
     ("servo_process", "yes", "servo_process"), ("service_nice", -21, "service_nice"),
     ("service_nice", 2.5, "service_nice")],
)  # fmt: skip
def test_bad_values_are_named(field: str, value: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        ControlConfig(**{field: value})  # type: ignore[arg-type]


_RENICE = (
    "import os, threading, time\n"
    "from companion.service.realtime import renice_process_threads\n"
    "{drop}"
    "t = threading.Thread(target=time.sleep, args=(1.0,)); t.start()\n"  # a thread that exists already
    "said = renice_process_threads(-5)\n"
    "print(said)\n"
    "print(*(os.getpriority(os.PRIO_PROCESS, int(tid)) for tid in os.listdir('/proc/self/task')))\n"
)


def test_every_thread_of_the_process_is_reniced_where_permitted() -> None:
    assert renice_process_threads(0) == "service threads at nice 0 (control.service_nice = 0)"
    done = subprocess.run([sys.executable, "-c", _RENICE.format(drop="")], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    said, nices = done.stdout.splitlines()
    if said == "service threads at nice -5":
        assert set(nices.split()) == {"-5"} and len(nices.split()) >= 2  # the main thread and the other
    else:  # not permitted here: said, with what to grant
        assert "refused" in said and "CAP_SYS_NICE" in said


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged user")
def test_renice_refused_without_the_rights_is_said() -> None:
    drop = (  # from nice 0 (the test process may have been reniced by a service run before)
        "os.setpriority(os.PRIO_PROCESS, 0, 0)\n"
        "import resource; resource.setrlimit(resource.RLIMIT_NICE, (0, 0)); os.setgid(65534); os.setuid(65534)\n"
    )
    done = subprocess.run([sys.executable, "-c", _RENICE.format(drop=drop)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    said = done.stdout.splitlines()[0]
    assert said.startswith("service threads not reniced: nice -5 refused for "), said
    assert "Permission denied" in said or "not permitted" in said
    assert "Nice=" in said
