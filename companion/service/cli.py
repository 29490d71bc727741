"""``haptic-cbf run`` (the daemon) and ``haptic-cbf demo`` (emulator + pilot + service)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.controller import CommandMode
from companion.feedback import Condition


def register(subparsers: Any) -> None:
    run = subparsers.add_parser("run", help="run the service (systemd daemon)")
    run.add_argument(
        "--config", type=Path, help="TOML config (else $HAPTIC_CBF_CONFIG, else /etc/haptic-cbf/config.toml)"
    )
    run.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    run.add_argument("--engage", action="store_true", help="take off and start offboard at once (auto_engage)")
    run.set_defaults(func=_run)
    demo = subparsers.add_parser("demo", help="fly the paper hallway: emulator + simulated pilot + service")
    demo.add_argument("--config", type=Path, help="optional TOML config to start from")
    demo.add_argument("--map", help="map name or path (default: the config's, paper_hallway)")
    demo.add_argument("--condition", choices=[c.value for c in Condition], help="force law (default CBF)")
    demo.add_argument("--mode", choices=[m.value for m in CommandMode], help="what is sent (default feedback)")
    demo.add_argument("--rerun", action="append", default=[], metavar="SINK",
                      help="telemetry sink: save FILE.rrd | spawn | serve | connect URL | off (repeatable)")
    demo.add_argument("--flight-log", type=Path, help="write the 20 Hz flight log (CSV) here")
    demo.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds")
    demo.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    demo.set_defaults(func=_demo)


def _logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper()), stream=sys.stderr,
        format="%(levelname)s %(name)s: %(message)s",
    )  # fmt: skip


def _install_signals(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)


def _run(args: argparse.Namespace) -> int:
    from companion.service.app import Service
    from companion.service.config import load_config

    _logging(args.log_level)
    config = load_config(args.config)
    if args.engage:
        config = replace(config, control=replace(config.control, auto_engage=True))
    telemetry = _telemetry(config.telemetry, config, [])

    async def main() -> int:
        stop = asyncio.Event()
        _install_signals(stop)
        service = Service(config, telemetry=telemetry)
        asyncio.get_running_loop().add_signal_handler(signal.SIGUSR1, service.request_land)
        report = await service.run(stop=stop)
        logging.getLogger("haptic_cbf").info("stopped: %s", report.reason)
        return report.exit_code

    return asyncio.run(main())


def _telemetry(table: dict[str, Any], config: Any, rerun: list[str], flight_log: Path | None = None) -> Any:
    """The telemetry hub when companion.telemetry is available and asked for."""
    try:
        from companion.telemetry import TelemetryConfig, TelemetryHub
    except ImportError:
        return None
    data = dict(table)
    if rerun:
        data["rerun"] = rerun
    if flight_log is not None:
        data["flight_log"] = str(flight_log)
    if not data:
        return None
    return TelemetryHub(TelemetryConfig.from_mapping(data))


def _demo(args: argparse.Namespace) -> int:
    from companion.service.config import ServiceConfig, load_config
    from companion.service.demo import run_demo

    _logging(args.log_level)
    config = load_config(args.config) if args.config else ServiceConfig()
    control = config.control
    if args.condition:
        control = replace(control, condition=Condition(args.condition))
    if args.mode:
        control = replace(control, mode=CommandMode(args.mode))
    config = replace(config, control=replace(control, auto_engage=True), map=args.map or config.map)
    telemetry = _telemetry(config.telemetry, config, args.rerun, args.flight_log)
    control = config.control
    print(f"haptic-cbf demo: {config.map}, condition {control.condition.value}, mode {control.mode.value}")
    print("starting the emulator, the simulated Touch and pilot, and the service on 127.0.0.1 ...", flush=True)
    result = asyncio.run(run_demo(config, timeout_s=args.timeout, telemetry=telemetry))
    print(result.summary())
    ok = len(result.targets_reached) == result.targets_total and not result.crashed
    return 0 if ok and result.report.exit_code == 0 else 1
