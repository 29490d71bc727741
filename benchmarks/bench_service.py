"""Benchmark of the service's servo loop while the demo flies, quiet and under load.

Set-ups, one run, printed side by side (the emulator is a separate process throughout, as
a flight controller is on a real vehicle; MAVSDK flies it):

- **quiet**: nothing else running;
- **loaded**: two CPU-bound processes at normal priority and Rerun telemetry on ``serve``,
  with the servo thread as configured (SCHED_FIFO where permitted);
- **loaded, SCHED_OTHER**: the same load, real-time scheduling not asked
  (``control.realtime_priority = 0``): what the scheduling buys.

Each flies ``--seconds`` (60) of the paper_hallway demo. Reports the achieved rate, period
p50/p99/max, servo stall faults, the filter step, and the latency from a haptic sample to
the setpoint that carries it leaving the process. Targets (issue 12): loaded, period p99
<= 1.2 ms and max <= 3 ms with no stall faults; sample-to-setpoint p99 <= 3 ms.

    python benchmarks/bench_service.py [--seconds 60]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import sys
from dataclasses import replace
from typing import Any

from companion.service.config import ServiceConfig
from companion.service.demo import run_demo


def _spin(stop: Any, parent: int) -> None:
    """A CPU-bound process at normal priority (ends with the benchmark, however it ends)."""
    x = 0
    while not stop.is_set() and os.getppid() == parent:
        for _ in range(10_000):
            x += 1


def _fly(seconds: float, *, loaded: bool, realtime_priority: int) -> tuple[Any, list[str]]:
    from companion.service.cli import _telemetry

    config = ServiceConfig()
    config = replace(config, control=replace(config.control, auto_engage=True, realtime_priority=realtime_priority))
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
    args = parser.parse_args()
    setups = (("quiet", False, 50), ("loaded", True, 50), ("loaded, SCHED_OTHER", True, 0))
    rows = []
    for label, loaded, prio in setups:
        result, scheduling = _fly(args.seconds, loaded=loaded, realtime_priority=prio)
        rows.append((label, result, scheduling))
    print(f"service benchmark: paper_hallway demo, {args.seconds:g} s per set-up, CBF feedback, 1 kHz servo target")
    print(f"{'set-up':22s} {'rate Hz':>8s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'stalls':>6s} "
          f"{'filter p50/p99 us':>18s} {'lat p50/p99 ms':>15s}")  # fmt: skip
    for label, result, _ in rows:
        s = result.report.servo
        stalls = sum(n for kind, n in result.report.faults.items() if "stall" in kind)
        print(
            f"{label:22s} {s.get('rate_hz', 0):8.1f} {s.get('period_p50_ms', 0):7.3f} {s.get('period_p99_ms', 0):7.3f}"
            f" {s.get('period_max_ms', 0):7.2f} {stalls:6d}"
            f" {s.get('filter_p50_us', 0):8.0f}/{s.get('filter_p99_us', 0):<9.0f}"
            f" {result.report.latency_p50_ms:6.2f}/{result.report.latency_p99_ms:<8.2f}"
        )
    for label, _, scheduling in rows:
        print(f"  {label}: {'; '.join(scheduling) or 'servo scheduling not reported'}")
    print("targets, loaded: period p99 <= 1.2 ms, max <= 3 ms, no stall faults; sample-to-setpoint p99 <= 3 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
