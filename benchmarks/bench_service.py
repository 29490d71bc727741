"""Benchmark of the service while the demo flies (issue: the companion service).

Reports the servo loop's achieved rate and period p50/p99/max, the filter step inside it,
and the latency from a haptic sample to the setpoint that carries it leaving the process,
for two set-ups side by side: the emulator in a separate process (as a flight controller
is on a real vehicle) and in the same process (the demo's default, sharing the GIL).
Targets: 1 kHz with p99 period <= 1.5 ms; sample-to-setpoint p99 <= 25 ms.

    python benchmarks/bench_service.py
"""

from __future__ import annotations

import asyncio
import sys

from companion.service.config import ServiceConfig
from companion.service.demo import run_demo


def main() -> int:
    rows = []
    for label, separate in (("emulator in its own process", True), ("emulator in the same process", False)):
        result = asyncio.run(run_demo(ServiceConfig(), timeout_s=240.0, emulator_process=separate))
        s = result.report.servo
        rows.append((label, result, s))
    print("service benchmark: paper_hallway demo flight, CBF feedback, 1 kHz servo target")
    header = f"{'set-up':32s} {'rate Hz':>8s} {'p50 ms':>7s} {'p99 ms':>7s} {'max ms':>7s} {'filter p50/p99 us':>18s} "
    print(header + f"{'lat p50/p99 ms':>15s} {'targets':>8s}")
    for label, result, s in rows:
        print(
            f"{label:32s} {s.get('rate_hz', 0):8.1f} {s.get('period_p50_ms', 0):7.3f} {s.get('period_p99_ms', 0):7.3f}"
            f" {s.get('period_max_ms', 0):7.1f} {s.get('filter_p50_us', 0):8.0f}/{s.get('filter_p99_us', 0):<9.0f}"
            f" {result.report.latency_p50_ms:6.1f}/{result.report.latency_p99_ms:<8.1f}"
            f" {len(result.targets_reached)}/{result.targets_total}"
        )
    print("targets: rate 1000 Hz, period p99 <= 1.5 ms, sample-to-setpoint p99 <= 25 ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
