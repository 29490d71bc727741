"""``haptic-cbf emulator``: run the MAVLink vehicle emulator in real time.

Examples::

    haptic-cbf emulator --map paper_hallway --listen udp://127.0.0.1:14540
    haptic-cbf emulator --map paper_hallway --connect udp://127.0.0.1:14540
    haptic-cbf emulator --autopilot ardupilot --warmup 5 --connect udp://127.0.0.1:14740
    haptic-cbf emulator --estimator gps-sih --map-yaw 30 --boot 2,1,90 --connect udp://127.0.0.1:14540
    haptic-cbf emulator --listen tcp://127.0.0.1:5760 --listen udp://127.0.0.1:14550

``--autopilot`` picks the flavour (PX4 v1.17 by default, or ArduCopter 4.7: ArduPilot
streams nothing until asked and needs ``--warmup`` seconds, 41 by default, before it can
arm). By default the vehicle flies the flavour's identified velocity loop and estimator
error; ``--ideal-loop`` and ``--estimator ideal`` give the ideal double integrator.
The autopilot boots at local (0, 0) at the map's start (or ``--boot``), knowing nothing
of the map.

MAVSDK connects to a ``--listen udp://`` emulator with ``udpout://HOST:PORT`` and
listens for a ``--connect udp://`` one with ``udpin://0.0.0.0:PORT``. SIGINT/SIGTERM stop
it cleanly (exit code 0); ``--record`` writes the ground truth as CSV on exit.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import Any

from sim.errors import EmulatorConfigError

__all__ = ["main", "register", "run_emulator"]


def _origin(text: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"want LAT,LON,ALT (deg, deg, m AMSL), got {text!r}") from None
    if not all(math.isfinite(x) for x in (lat, lon, alt)):
        raise argparse.ArgumentTypeError("origin must be finite numbers")
    return lat, lon, alt


def _boot(text: str) -> tuple[float, float, float | None]:
    parts = text.split(",")
    try:
        values = [float(x) for x in parts]
    except ValueError:
        values = []
    if len(values) not in (2, 3) or not all(math.isfinite(x) for x in values):
        raise argparse.ArgumentTypeError(f"want NORTH,EAST[,YAW_DEG] (m, m, deg in the map), got {text!r}")
    return values[0], values[1], (math.radians(values[2]) if len(values) == 3 else None)


def _param(text: str) -> tuple[str, float]:
    name, _sep, value = text.partition("=")
    try:
        return name.strip().upper(), float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"want NAME=VALUE, got {text!r}") from None


def register(subparsers: Any) -> None:
    """Add the ``emulator`` subcommand to ``haptic-cbf``."""
    p = subparsers.add_parser(
        "emulator",
        help="run the MAVLink quadrotor emulator (PX4 or ArduCopter flavoured)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--map", default=None, help="map name or .toml path (default: open space)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="URL",
        help="serve clients on udp://HOST:PORT, tcp://HOST:PORT or serial:///dev/X:BAUD (repeatable)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="URL",
        help="send to / connect to udp://HOST:PORT or tcp://HOST:PORT (repeatable)",
    )
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4", help="autopilot flavour (default px4)")
    p.add_argument(
        "--estimator",
        default=None,
        metavar="PROFILE",
        help="estimator error: ideal, vision, gps-sih, ardupilot-sitl (default: vision for px4, "
        "ardupilot-sitl for ardupilot)",
    )
    p.add_argument("--ideal-loop", action="store_true", help="the ideal first-order velocity loop (no dead time)")
    p.add_argument(
        "--warmup", type=float, default=None, metavar="S", help="seconds until the estimate is valid (ardupilot: 41)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the estimator and other random processes")
    p.add_argument("--map-yaw", type=float, default=0.0, metavar="DEG", help="the map's x axis from true north")
    p.add_argument(
        "--boot", type=_boot, default=None, metavar="N,E[,YAW]", help="boot pose in the map (default: its start)"
    )
    p.add_argument("--rate", type=float, default=200.0, help="physics rate, Hz (default 200)")
    p.add_argument("--sysid", type=int, default=1, help="MAVLink system id (default 1)")
    p.add_argument(
        "--origin",
        type=_origin,
        default=(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="geodetic position of the map origin (default: PX4 SITL home, Zurich)",
    )
    p.add_argument(
        "--param",
        type=_param,
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="parameter override in the flavour's names, e.g. COM_OBL_RC_ACT=5 or GUID_TIMEOUT=0.5 (repeatable)",
    )
    p.add_argument("--fixed-altitude", action="store_true", help="pin the flight height to the map altitude")
    p.add_argument("--airborne", action="store_true", help="start armed, hovering at the map altitude")
    p.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="enable MAVLink 2 signing with this key file (32 bytes, 64 hex digits or a passphrase)",
    )
    p.add_argument(
        "--lidar", action="store_true",
        help="carry a planar lidar that ray-casts the map and streams OBSTACLE_DISTANCE (PX4's format)",
    )  # fmt: skip
    p.add_argument("--lidar-rate", type=float, default=10.0, metavar="HZ", help="lidar scan rate (default 10 Hz)")
    p.add_argument("--lidar-beams", type=int, default=72, help="lidar sectors over 360 deg (default 72)")
    p.add_argument("--lidar-noise", type=float, default=0.0, metavar="M", help="range noise, 1 sigma (default 0 m)")
    p.add_argument(
        "--lidar-dropout", type=float, default=0.0, metavar="P", help="probability a sector reports nothing"
    )
    p.add_argument("--lidar-range", type=float, default=12.0, metavar="M", help="maximum range (default 12 m)")
    p.add_argument("--record", default=None, metavar="CSV", help="write the ground truth here on exit")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=run_emulator)


def run_emulator(args: argparse.Namespace) -> int:
    """Entry point of ``haptic-cbf emulator``; returns the exit code."""
    from companion.maps import load_map
    from sim.emulator import Emulator, EmulatorConfig, load_signing_key
    from sim.lidar import LidarConfig

    if not args.listen and not args.connect:
        raise EmulatorConfigError("give at least one --listen or --connect endpoint")
    boot = args.boot
    config = EmulatorConfig(
        map=load_map(args.map) if args.map else None,
        autopilot=args.autopilot,
        estimator=args.estimator,
        realistic_loop=not args.ideal_loop,
        warmup_s=args.warmup,
        seed=args.seed,
        map_yaw_deg=args.map_yaw,
        boot_position=(boot[0], boot[1]) if boot else None,
        boot_yaw=boot[2] if boot else None,
        rate_hz=args.rate,
        system_id=args.sysid,
        origin=args.origin,
        params=dict(args.param),
        fixed_altitude=args.fixed_altitude,
        airborne=args.airborne,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
        lidar=LidarConfig(
            beams=args.lidar_beams, rate_hz=args.lidar_rate, max_range_m=args.lidar_range, noise_m=args.lidar_noise,
            dropout=args.lidar_dropout,
        ) if args.lidar else None,
    )  # fmt: skip
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Emulator(config, listen=args.listen, connect=args.connect) as emu:
            where = ", ".join(
                f"{e}" for e in ([f"listen {u}" for u in args.listen] + [f"connect {u}" for u in args.connect])
            )
            name = config.map.name if config.map else "open space"
            print(
                f"haptic-cbf emulator: {config.autopilot} on {name}, {config.rate_hz:g} Hz physics, {where}",
                file=sys.stderr,
                flush=True,
            )
            emu.run(stop, duration=args.duration)
            if args.record:
                emu.vehicle.ground_truth.to_csv(args.record)
            s = emu.stats
            print(
                f"haptic-cbf emulator: stopped after {emu.time:.1f} s simulated "
                f"({s.rx_messages} messages in, {s.tx_messages} out, {s.rx_bad} bad)",
                file=sys.stderr,
                flush=True,
            )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim.cli emulator ...``: the subcommand without the rest of haptic-cbf."""
    from companion.errors import HapticCbfError

    parser = argparse.ArgumentParser(prog="python -m sim.cli")
    register(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except HapticCbfError as exc:
        print(f"haptic-cbf: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
