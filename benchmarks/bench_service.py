"""Benchmark of the service's servo loop while the demo flies, quiet and under load.

Set-ups, one run, printed side by side (the emulator is a separate process throughout, as
a flight controller is on a real vehicle; MAVSDK flies it):

- **quiet**: nothing else running;
- **loaded**: two CPU-bound processes at normal priority and Rerun telemetry on ``serve``,
  with the servo loop as configured (its own process, SCHED_FIFO where permitted);
- **loaded, thread**: the same load, the servo loop a thread of the service's process
  (``control.servo_process = false``, as before issue 12): what the process buys;
- **loaded, SCHED_OTHER**: the same load, real-time scheduling not asked
  (``control.realtime_priority = 0``): what the scheduling buys;
- **machine floor**: the same load, and in place of the service a bare 1 kHz loop (sleep to
  the next deadline, nothing else) in a SCHED_FIFO process: what this machine allows any
  Python loop, whatever it does on its tick.

Each flies ``--seconds`` (60) of the paper_hallway demo. Reports the achieved rate, period
p50/p99/max, servo stall faults, the filter step, and the latency from a haptic sample to
the setpoint that carries it leaving the process. Targets (issue 12): loaded, period p99
<= 1.2 ms and max <= 3 ms with no stall faults; sample-to-setpoint p99 <= 3 ms.

    python benchmarks/bench_service.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import multiprocessing
import os
import sys
import time
from dataclasses import replace
from typing import Any

from companion.service.config import ServiceConfig
from companion.service.demo import run_demo


def _spin(stop: Any, parent: int) -> None:
    """A CPU-bound process at normal priority (ends with the benchmark, however it ends)."""
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, 0)  # nice 0, whatever the benchmark's process has
    x = 0
    while not stop.is_set() and os.getppid() == parent:
        for _ in range(10_000):
            x += 1


def _steal() -> float:
    """CPU time the hypervisor gave to others so far (s, all CPUs; 0 where not reported)."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return float(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def _bare_loop(seconds: float, priority: int, out: Any) -> None:
    """A 1 kHz loop that only sleeps to its deadlines (SCHED_FIFO where permitted); its
    periods (s) go to ``out``."""
    import time

    import numpy as np

    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    n = int(seconds * 1000)
    periods = np.zeros(n)
    last = deadline = time.monotonic()
    for i in range(n):
        deadline += 1e-3
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        now = time.monotonic()
        periods[i], last = now - last, now
    out.put(periods[1:].tolist())


def _floor(seconds: float) -> dict[str, float]:
    import numpy as np

    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    hogs = [ctx.Process(target=_spin, args=(stop, os.getpid()), daemon=True) for _ in range(2)]
    for p in hogs:
        p.start()
    out = ctx.Queue()
    loop = ctx.Process(target=_bare_loop, args=(seconds, 50, out), daemon=True)
    loop.start()
    try:
        periods = np.array(out.get(timeout=seconds + 60.0))
    finally:
        stop.set()
        loop.join(5.0)
        for p in hogs:
            p.join(5.0)
    return {
        "rate_hz": float(1.0 / periods.mean()), "period_p50_ms": float(np.percentile(periods, 50) * 1e3),
        "period_p99_ms": float(np.percentile(periods, 99) * 1e3), "period_max_ms": float(periods.max() * 1e3),
        "periods_over_2ms": float(np.count_nonzero(periods > 2e-3)),
        "periods_over_3ms": float(np.count_nonzero(periods > 3e-3)),
    }  # fmt: skip


def _fly(seconds: float, *, loaded: bool, realtime_priority: int, process: bool) -> tuple[Any, list[str]]:
    from companion.service.cli import _telemetry

    config = ServiceConfig()
    control = replace(config.control, auto_engage=True, realtime_priority=realtime_priority, servo_process=process)
    config = replace(config, control=control)
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    hogs = [ctx.Process(target=_spin, args=(stop, os.getpid()), daemon=True) for _ in range(2 if loaded else 0)]
    for p in hogs:
        p.start()
    telemetry = _telemetry({}, [["serve"]]) if loaded else None
    try:
        result = asyncio.run(
            run_demo(config, timeout_s=seconds, until_done=False, emulator_process=True, telemetry=telemetry)
        )
    finally:
        stop.set()
        for p in hogs:
            p.join(5.0)
    scheduling = [text for _, _, text in result.report.events if text.startswith("servo loop:")]
    return result, scheduling


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="flight time per set-up (s)")
    parser.add_argument("--setups", default="quiet,loaded,thread,other,floor",
                        help="comma-separated subset of: quiet, loaded, thread, other, floor")  # fmt: skip
    args = parser.parse_args()
    setups = {
        "quiet": ("quiet", False, 50, True),
        "loaded": ("loaded", True, 50, True),
        "thread": ("loaded, thread", True, 50, False),
        "other": ("loaded, SCHED_OTHER", True, 0, True),
    }
    rows: list[tuple[str, Any, list[str]]] = []
    floor: dict[str, float] | None = None
    steal: dict[str, float] = {}
    cpus = os.cpu_count() or 1
    for key in args.setups.split(","):
        before, start = _steal(), time.monotonic()
        if key.strip() == "floor":
            floor = _floor(args.seconds)
            steal["machine floor (bare)"] = 100.0 * (_steal() - before) / (cpus * (time.monotonic() - start))
            continue
        label, loaded, prio, process = setups[key.strip()]
        result, scheduling = _fly(args.seconds, loaded=loaded, realtime_priority=prio, process=process)
        rows.append((label, result, scheduling))
        steal[label] = 100.0 * (_steal() - before) / (cpus * (time.monotonic() - start))
    print(f"service benchmark: paper_hallway demo, {args.seconds:g} s per set-up, CBF feedback, 1 kHz servo target")
    print(f"{'set-up':22s} {'rate Hz':>8s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'>2 ms':>6s} {'>3 ms':>6s}"
          f" {'stalls':>6s} {'filter p50/p99 us':>18s} {'lat p50/p99 ms':>15s} {'steal %':>8s}")  # fmt: skip
    for label, result, _ in rows:
        s = result.report.servo
        stalls = sum(n for kind, n in result.report.faults.items() if "stall" in kind)
        print(
            f"{label:22s} {s.get('rate_hz', 0):8.1f} {s.get('period_p50_ms', 0):7.3f} {s.get('period_p99_ms', 0):7.3f}"
            f" {s.get('period_max_ms', 0):7.2f} {s.get('periods_over_2ms', 0):6.0f} {s.get('periods_over_3ms', 0):6.0f}"
            f" {stalls:6d}"
            f" {s.get('filter_p50_us', 0):8.0f}/{s.get('filter_p99_us', 0):<9.0f}"
            f" {result.report.latency_p50_ms:6.2f}/{result.report.latency_p99_ms:<8.2f} {steal[label]:8.2f}"
        )
    if floor is not None:
        f = floor
        print(
            f"{'machine floor (bare)':22s} {f['rate_hz']:8.1f} {f['period_p50_ms']:7.3f} {f['period_p99_ms']:7.3f}"
            f" {f['period_max_ms']:7.2f} {f['periods_over_2ms']:6.0f} {f['periods_over_3ms']:6.0f}"
            f" {'':6s} {'':18s} {'':15s} {steal['machine floor (bare)']:8.2f}"
        )
    for label, _, scheduling in rows:
        print(f"  {label}: {'; '.join(scheduling) or 'servo scheduling not reported'}")
    print("steal %: CPU time the hypervisor gave to other guests during the set-up (noisy neighbours)")
    print("targets, loaded: period p99 <= 1.2 ms, max <= 3 ms, no stall faults; sample-to-setpoint p99 <= 3 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
