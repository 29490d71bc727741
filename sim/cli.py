"""``haptic-cbf emulator``: run the MAVLink vehicle emulator in real time.

Examples::

    haptic-cbf emulator --map paper_hallway --listen udp://127.0.0.1:14540
    haptic-cbf emulator --map paper_hallway --connect udp://127.0.0.1:14540
    haptic-cbf emulator --listen tcp://127.0.0.1:5760 --listen udp://127.0.0.1:14550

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
        help="run the PX4-flavoured MAVLink quadrotor emulator",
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
        help="PX4 parameter override, e.g. COM_OBL_RC_ACT=4 (repeatable)",
    )
    p.add_argument("--fixed-altitude", action="store_true", help="pin the flight height to the map altitude")
    p.add_argument("--airborne", action="store_true", help="start armed, hovering at the map altitude")
    p.add_argument(
        "--signing-key",
        default=None,
        metavar="FILE",
        help="enable MAVLink 2 signing with this key file (32 bytes, 64 hex digits or a passphrase)",
    )
    p.add_argument("--record", default=None, metavar="CSV", help="write the ground truth here on exit")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.set_defaults(func=run_emulator)


def run_emulator(args: argparse.Namespace) -> int:
    """Entry point of ``haptic-cbf emulator``; returns the exit code."""
    from companion.maps import load_map
    from sim.emulator import Emulator, EmulatorConfig, load_signing_key

    if not args.listen and not args.connect:
        raise EmulatorConfigError("give at least one --listen or --connect endpoint")
    config = EmulatorConfig(
        map=load_map(args.map) if args.map else None,
        rate_hz=args.rate,
        system_id=args.sysid,
        origin=args.origin,
        params=dict(args.param),
        fixed_altitude=args.fixed_altitude,
        airborne=args.airborne,
        signing_key=load_signing_key(args.signing_key) if args.signing_key else None,
    )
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
            print(f"haptic-cbf emulator: {name}, {config.rate_hz:g} Hz physics, {where}", file=sys.stderr, flush=True)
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
