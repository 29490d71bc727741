"""``haptic-cbf sitl-vision``: external-vision odometry for a PX4 SIH (see :mod:`sim.sitl`).

    PX4_PARAM_EKF2_EV_CTRL=15 PX4_PARAM_EKF2_GPS_CTRL=0 PX4_PARAM_EKF2_HGT_REF=3 \\
    PX4_PARAM_EKF2_MAG_TYPE=5 PX4_PARAM_EKF2_EVP_NOISE=0.01 PX4_PARAM_EKF2_EVV_NOISE=0.01 \\
    PX4_PARAM_EKF2_EVA_NOISE=0.05 ./run.sh --bg        # ../shared/sitl/px4-sih
    haptic-cbf sitl-vision                             # SIH truth (udp 19410) -> PX4 (udp 18570)

``haptic-cbf sitl-vision --print-params`` prints the PX4_PARAM_ exports.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from typing import Any

__all__ = ["register"]


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sitl-vision", help="PX4 SIH: send the simulator's truth + noise back as external-vision ODOMETRY",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("--truth", default="udpin:127.0.0.1:19410", help="SIH truth (pymavlink URL)")
    p.add_argument("--to", default="udpout:127.0.0.1:18570", help="PX4 MAVLink port to send ODOMETRY to")
    p.add_argument("--sigma", type=float, default=0.02, help="position noise, 1 sigma (m)")
    p.add_argument("--sigma-velocity", type=float, default=0.02, help="velocity noise, 1 sigma (m/s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--print-params", action="store_true", help="print the PX4 parameters as PX4_PARAM_ exports")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from sim.sitl import VISION_PARAMS, VisionBridge

    if args.print_params:
        print(" ".join(f"PX4_PARAM_{k}={v}" for k, v in VISION_PARAMS.items()))
        return 0
    bridge = VisionBridge(args.truth, args.to, sigma_m=args.sigma, sigma_mps=args.sigma_velocity, seed=args.seed)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    bridge.start()
    start = time.monotonic()
    while not stop.wait(1.0):
        if bridge.error:
            print(bridge.error, file=sys.stderr)
            return 1
        if args.duration is not None and time.monotonic() - start >= args.duration:
            break
    bridge.stop()
    print(f"haptic-cbf sitl-vision: {bridge.sent} ODOMETRY sent", file=sys.stderr)
    return 0
