"""Telemetry cost: per-tick publish cost and a 1 kHz servo loop's period with telemetry
off, ``save`` (.rrd + flight log) and ``serve`` (gRPC + web viewer + flight log), side by
side in one run. Target: telemetry adds <= 5 % to the period p99.

    .venv/bin/python benchmarks/bench_telemetry.py [--seconds 5] [--rounds 3] [--modes off,save,serve]

The loop is the service's tick: ``TeleopController.step`` on the paper hallway with a
scripted stylus, a simulated vehicle, then ``if hub.wants(t): hub.publish(
TelemetryRecord.from_control(...))``. Pacing: sleep until 0.3 ms before the deadline,
then spin (the sleep releases the GIL; the spin keeps the period exact). The period is the
time between successive tick starts.
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import sys
import tempfile
import time
import timeit
from pathlib import Path

import numpy as np

from companion.controller import CommandMode, Engagement, TeleopController, VehicleSample
from companion.maps import load_map
from companion.telemetry import TelemetryConfig, TelemetryHub, TelemetryRecord

PERIOD_S = 1e-3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stylus(t: float) -> np.ndarray:
    phase = t % 12.0
    if phase < 0.3:
        return np.zeros(3)
    if phase < 5.0:
        return np.array([0.0, 0.0, -0.04])
    if phase < 7.0:
        return np.array([0.03, 0.0, -0.03])
    if phase < 10.0:
        return np.array([0.04, 0.0, 0.0])
    return np.array([-0.03, 0.0, 0.03])


def _cpu_s(pid: int | None) -> float:
    """User + system CPU time (s) of process ``pid`` (Linux /proc)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_loop(hub: TelemetryHub | None, seconds: float) -> dict[str, float]:
    """A paced 1 kHz loop for ``seconds``; period and publish statistics."""
    m = load_map("paper_hallway")
    ctrl = TeleopController(m, mode=CommandMode.BOTH)
    if hub is not None:
        hub.log_map(m, ctrl.filter.names)
        hub.wait_ready(30.0)
    engagement = Engagement()
    pos = np.array([m.start.north, m.start.east])
    vel = np.zeros(2)
    z = -m.altitude_m
    n = int(seconds / PERIOD_S)
    starts = np.empty(n)
    publish = np.zeros(n)
    cpu0 = _cpu_s(hub.writer_pid) if hub is not None and hub.writer_pid else 0.0
    t0 = time.perf_counter()
    prev = t0
    for k in range(n):
        deadline = t0 + k * PERIOD_S
        slack = deadline - time.perf_counter() - 3e-4
        if slack > 0:
            time.sleep(slack)
        while time.perf_counter() < deadline:
            pass
        start = time.perf_counter()
        starts[k] = start
        t = k * PERIOD_S
        out = ctrl.step(_stylus(t), False, False, VehicleSample(pos, vel, 0.0))
        engaged = engagement.update(None, out.in_dead_zone)
        setpoint = out.velocity_setpoint if engaged else np.zeros(2)
        if hub is not None:
            p0 = time.perf_counter()
            if hub.wants(t):
                hub.publish(
                    TelemetryRecord.from_control(
                        t, np.array([pos[0], pos[1], z]), np.array([vel[0], vel[1], 0.0]), 0.0, out,
                        v_sent=setpoint, servo_period_s=start - prev, engaged=engaged,
                    )
                )  # fmt: skip
            publish[k] = time.perf_counter() - p0
        prev = start
        vel = vel + (setpoint - vel) / 0.5 * PERIOD_S
        pos = pos + vel * PERIOD_S
    writer_cpu = _cpu_s(hub.writer_pid) - cpu0 if hub is not None and hub.writer_pid else 0.0
    periods = np.diff(starts)
    due = publish[publish > 0]
    stats = {
        "ticks": float(n),
        "p50_ms": float(np.percentile(periods, 50) * 1e3),
        "p99_ms": float(np.percentile(periods, 99) * 1e3),
        "p999_ms": float(np.percentile(periods, 99.9) * 1e3),
        "max_ms": float(periods.max() * 1e3),
        "late": float(np.sum(periods > 1.5 * PERIOD_S)),
        "pub_p50_us": float(np.percentile(due, 50) * 1e6) if due.size else math.nan,
        "pub_p99_us": float(np.percentile(due, 99) * 1e6) if due.size else math.nan,
        "writer_cpu_pct": 100.0 * writer_cpu / seconds,
    }
    if hub is not None:
        hub.close()
        s = hub.stats()
        stats.update(dropped=float(s.dropped), rerun_rows=float(s.rerun_rows), log_rows=float(s.log_rows))
    return stats


def publish_microbench(tmp: Path) -> None:
    """Per-call cost of wants/publish (not due, due) and of building a record."""
    m = load_map("paper_hallway")
    ctrl = TeleopController(m)
    out = ctrl.step(
        np.array([0.0, 0.0, -0.04]), False, False, VehicleSample(np.array([1.0, 9.3]), np.array([0.0, 1.0]), 0.0)
    )
    pos, vel = np.array([1.0, 9.3, -1.5]), np.array([0.0, 1.0, 0.0])
    record = TelemetryRecord.from_control(0.0, pos, vel, 0.0, out)
    number = 20000
    build = timeit.timeit(lambda: TelemetryRecord.from_control(0.0, pos, vel, 0.0, out), number=number) / number
    hub = TelemetryHub(TelemetryConfig(rate_hz=50.0), flight_log=tmp / "micro.csv", autostart=False)
    hub.publish(record)  # sets the schedule: the next slot is 1/50 s later
    not_due = timeit.timeit(lambda: hub.publish(record), number=number) / number
    wants = timeit.timeit(lambda: hub.wants(0.0), number=number) / number
    hub.close()
    # records 1 s apart: every one is due for the flight log; the writer is not started, so
    # this is the servo-thread side only (deque append and counters)
    fast = TelemetryHub(TelemetryConfig(queue_size=10_000_000), flight_log=tmp / "m2.csv", autostart=False)
    times = iter(np.arange(1, number + 2) * 1.0)
    recs = [TelemetryRecord.from_control(next(times), pos, vel, 0.0, out) for _ in range(number)]
    it = iter(recs)
    due = timeit.timeit(lambda: fast.publish(next(it)), number=number) / number
    fast.close()
    print("per-call cost on the servo thread (this machine):")
    print(f"  hub.wants(t)                         {wants * 1e6:7.2f} us")
    print(f"  hub.publish(record), not due         {not_due * 1e6:7.2f} us  (decimated, 95 % of ticks at 50 Hz)")
    print(f"  hub.publish(record), due (queued)    {due * 1e6:7.2f} us")
    print(f"  TelemetryRecord.from_control(...)    {build * 1e6:7.2f} us  (skip it with hub.wants(t))")
    print()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0, help="loop duration per mode and round (s)")
    parser.add_argument("--modes", default="off,save,serve", help="comma-separated: off, save, serve")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds of all modes (median reported)")
    parser.add_argument(
        "--pin", action="store_true", help="pin this process to CPU 0 and the Rerun writer process to the others"
    )
    parser.add_argument(
        "--switch-interval", type=float, default=None, help="sys.setswitchinterval (s) for this process (default 0.005)"
    )
    args = parser.parse_args()
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    writer_cpus: tuple[int, ...] = ()
    if args.pin:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) < 2:
            parser.error("--pin needs at least 2 CPUs")
        os.sched_setaffinity(0, {cpus[0]})  # threads started later (telemetry's) inherit it
        writer_cpus = tuple(cpus[1:])
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp_dir:
        tmp = Path(tmp_dir)
        publish_microbench(tmp)
        runs: dict[str, list[dict[str, float]]] = {}
        for mode in [m for _ in range(args.rounds) for m in args.modes.split(",")]:
            if mode == "off":
                hub = None
            elif mode == "save":
                cfg = TelemetryConfig(save=str(tmp / "bench.rrd"), writer_cpus=writer_cpus)
                hub = TelemetryHub(cfg, flight_log=tmp / "save.csv")
            elif mode == "serve":
                cfg = TelemetryConfig(
                    serve=True, serve_grpc_port=_free_port(), serve_web_port=_free_port(), writer_cpus=writer_cpus
                )
                hub = TelemetryHub(cfg, flight_log=tmp / "serve.csv")
            else:
                parser.error(f"unknown mode {mode!r}")
            runs.setdefault(mode, []).append(run_loop(hub, args.seconds))
        results = {mode: {key: float(np.median([r[key] for r in rs])) for key in rs[0]} for mode, rs in runs.items()}
        pinned = f"loop on CPU 0, writer on {list(writer_cpus)}" if args.pin else "no"
        print(
            f"load average (1 min) before: {load_before:.2f}, after: {os.getloadavg()[0]:.2f}; pinned: {pinned}; ",
            end="",
        )
        print(f"GIL switch interval {sys.getswitchinterval() * 1e3:g} ms")
        print(f"1 kHz loop, {args.seconds:g} s per mode x {args.rounds} interleaved rounds (medians);")
        print("period = time between tick starts:")
        head = f"{'mode':6s} {'ticks':>6s} {'p50 ms':>7s} {'p99 ms':>7s} {'p99.9 ms':>8s} {'max ms':>7s} {'>1.5ms':>6s}"
        head += f" {'pub p50 us':>10s} {'pub p99 us':>10s} {'dropped':>7s} {'rr rows':>7s} {'log rows':>8s}"
        print(head + f" {'writer cpu':>10s}")
        base = results.get("off", {}).get("p99_ms")
        for mode, r in results.items():
            line = (
                f"{mode:6s} {r['ticks']:6.0f} {r['p50_ms']:7.3f} {r['p99_ms']:7.3f} {r['p999_ms']:8.3f} "
                f"{r['max_ms']:7.3f} {r['late']:6.0f} {r['pub_p50_us']:10.1f} {r['pub_p99_us']:10.1f} "
                f"{r.get('dropped', 0):7.0f} {r.get('rerun_rows', 0):7.0f} {r.get('log_rows', 0):8.0f} "
                f"{r['writer_cpu_pct']:9.1f}%"
            )
            if base and mode != "off":
                line += f"   p99 {100.0 * (r['p99_ms'] / base - 1.0):+.1f} % vs off"
            print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
