"""``haptic-cbf run`` (the daemon) and ``haptic-cbf demo`` (emulator + pilot + service)."""

from __future__ import annotations

import argparse
import asyncio
import faulthandler
import logging
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.controller import CommandMode
from companion.errors import ConfigError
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
    demo.add_argument(
        "--rerun", action="append", nargs="+", metavar="SINK",
        help="Rerun sink: spawn | connect [URL] | serve | save FILE.rrd | off (repeatable; default: save "
        "haptic-cbf-demo/flight.rrd)",
    )  # fmt: skip
    demo.add_argument(
        "--flight-log", type=Path, default=Path("haptic-cbf-demo/flight.csv"),
        help="the 20 Hz flight log (CSV) (default haptic-cbf-demo/flight.csv)",
    )  # fmt: skip
    demo.add_argument(
        "--vehicle", metavar="URL",
        help="fly an external autopilot (a PX4 or ArduCopter SITL) at this MAVSDK URL instead of the emulator, "
        "e.g. udpin://0.0.0.0:14540 (PX4 SITL) or udpin://127.0.0.1:14740 (the ArduCopter recipe)",
    )  # fmt: skip
    demo.add_argument(
        "--truth", metavar="SOURCE",
        help="with --vehicle: the simulator's ground truth, px4-sih[=URL] (HIL_STATE_QUATERNION on udp 19410) "
        "or ardupilot-sitl[=URL] (SIM_STATE on the SITL's other MAVLink port, udpin:127.0.0.1:14750)",
    )  # fmt: skip
    demo.add_argument(
        "--vision-bridge", action="store_true",
        help="with --truth px4-sih: also send that truth plus noise to PX4 as external-vision ODOMETRY "
        "(start PX4 with the parameters of haptic-cbf sitl-vision --print-params)",
    )  # fmt: skip
    demo.add_argument(
        "--autopilot", choices=["px4", "ardupilot"], default="px4",
        help="the built-in emulator's flavour (default px4)",
    )  # fmt: skip
    demo.add_argument(
        "--sensors", choices=["map", "sensors", "map+sensors"],
        help="barriers from the map, from the vehicle's lidar alone (the map's obstacles hidden from the "
        "service), or both (default: the config's, map)",
    )  # fmt: skip
    demo.add_argument("--lidar-noise", type=float, default=0.0, metavar="M", help="the emulator's lidar: range noise")
    demo.add_argument(
        "--lidar-dropout", type=float, default=0.0, metavar="P", help="the emulator's lidar: dropout probability"
    )
    demo.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds")
    demo.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    demo.set_defaults(func=_demo)
    ident = subparsers.add_parser(
        "identify", help="fly velocity steps in open space and identify the autopilot's velocity loop"
    )
    ident.add_argument("--vehicle", metavar="URL", help="the autopilot (MAVSDK URL); default: the built-in emulator")
    ident.add_argument("--config", type=Path, help="optional TOML config to start from")
    ident.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4", help="the emulator's flavour")
    ident.add_argument("--out", type=Path, help="write the recording here (CSV)")
    ident.add_argument("--csv", type=Path, help="fit this recording instead of flying")
    ident.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"])
    ident.set_defaults(func=_identify)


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
    if hasattr(signal, "SIGQUIT"):  # `kill -QUIT`: every thread's stack on stderr, and carry on
        faulthandler.register(signal.SIGQUIT, all_threads=True, chain=False)
    config = load_config(args.config)
    if args.engage:
        config = replace(config, control=replace(config.control, auto_engage=True))
    telemetry = _telemetry(config.telemetry, None)

    async def main() -> int:
        stop = asyncio.Event()
        _install_signals(stop)
        service = Service(config, telemetry=telemetry)
        asyncio.get_running_loop().add_signal_handler(signal.SIGUSR1, service.request_land)
        report = await service.run(stop=stop)
        logging.getLogger("haptic_cbf").info("stopped: %s", report.reason)
        return report.exit_code

    return asyncio.run(main())


def _telemetry(table: dict[str, Any], rerun: list[list[str]] | None, flight_log: Path | None = None) -> Any:
    """The service's telemetry (Rerun sinks and the flight log), or None when nothing is asked for."""
    from companion.service.telemetry_bridge import ServiceTelemetry
    from companion.telemetry import TelemetryConfig, TelemetryHub

    cfg = TelemetryConfig.from_mapping(table).with_rerun_args(rerun)
    if not cfg.rerun_enabled and not cfg.flight_log and flight_log is None:
        return None
    if flight_log is not None:
        flight_log.parent.mkdir(parents=True, exist_ok=True)
    if cfg.save:
        Path(cfg.save).expanduser().parent.mkdir(parents=True, exist_ok=True)
    return ServiceTelemetry(TelemetryHub(cfg, flight_log=flight_log))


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
    if args.sensors:
        config = replace(config, sensors=replace(config.sensors, mode=args.sensors))
    rerun = args.rerun if args.rerun is not None else [["save", "haptic-cbf-demo/flight.rrd"]]
    telemetry = _telemetry(config.telemetry, rerun, args.flight_log)
    control = config.control
    print(f"haptic-cbf demo: {config.map}, condition {control.condition.value}, mode {control.mode.value}, "
          f"barriers from {config.sensors.mode}")  # fmt: skip
    truth = None
    vision = None
    emulator_config = None
    lidar = None
    if config.sensors.uses_sensors and not args.vehicle:
        from sim.lidar import LidarConfig

        lidar = LidarConfig(noise_m=args.lidar_noise, dropout=args.lidar_dropout)
    if args.vehicle:
        from sim.sitl import parse_truth

        truth = parse_truth(args.truth) if args.truth else None
        if args.vision_bridge:
            from sim.sitl import VisionBridge

            if truth is None or truth.kind != "px4-sih":
                raise ConfigError("--vision-bridge needs --truth px4-sih (the bridge sends the SIH truth)")
            vision = VisionBridge()
        print(f"flying the autopilot at {args.vehicle} with a simulated Touch and pilot ...", flush=True)
    else:
        from sim import EmulatorConfig

        emulator_config = EmulatorConfig(fixed_altitude=True, autopilot=args.autopilot)
        print(f"starting the {args.autopilot} emulator, the simulated Touch and pilot, and the service on 127.0.0.1",
              flush=True)  # fmt: skip
    result = asyncio.run(
        run_demo(
            config, timeout_s=args.timeout, telemetry=telemetry, vehicle_url=args.vehicle, truth=truth,
            vision=vision, emulator_config=emulator_config, lidar=lidar,
        )
    )  # fmt: skip
    print(result.summary())
    if telemetry is not None:
        stats = telemetry.stats
        hub = telemetry.hub
        where = [str(p) for p in (hub.flight_log_path,) if p is not None]
        if hub.config.save:
            where.append(str(hub.config.save))
        wrote = ", ".join(where) or "-"
        print(f"telemetry           {stats.published} records, {stats.dropped} dropped; wrote {wrote}")
    ok = len(result.targets_reached) == result.targets_total and not result.crashed and not result.touched
    return 0 if ok and result.report.exit_code == 0 else 1


def _identify(args: argparse.Namespace) -> int:
    """``haptic-cbf identify``: see :mod:`companion.service.identify`."""
    from companion.service.config import ServiceConfig, load_config
    from companion.service.identify import IdentifyResult, fit_recording, read_recording, run_identify, write_recording

    _logging(args.log_level)
    if args.csv:
        rows = read_recording(args.csv)
        north, east = fit_recording(rows)
        print(IdentifyResult(north, east, rows).summary())
        return 0
    config = load_config(args.config) if args.config else ServiceConfig()
    emulator = None
    url = args.vehicle
    if url is None:
        from companion.maps import load_map
        from companion.service.demo import free_udp_port
        from sim import Emulator, EmulatorConfig

        port = free_udp_port()
        url = f"udpin://127.0.0.1:{port}"
        emulator = Emulator(EmulatorConfig(map=load_map("open_field"), autopilot=args.autopilot,
                                           warmup_s=2.0 if args.autopilot == "ardupilot" else None),
                            connect=[f"udp://127.0.0.1:{port}"])  # fmt: skip
        emulator.start()
        config = replace(config, vehicle=replace(config.vehicle, estimator_settle_s=1.0))
        print(f"identifying the built-in {args.autopilot} emulator's velocity loop (about 1 min) ...", flush=True)
    else:
        print(f"identifying the velocity loop of the autopilot at {url}: it flies up to 8 m from here", flush=True)
    try:
        result = asyncio.run(run_identify(config, url=url))
    finally:
        if emulator is not None:
            emulator.close()
    if args.out:
        write_recording(args.out, result.recording)
    print(result.summary())
    return 0
