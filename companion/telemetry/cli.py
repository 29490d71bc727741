"""``haptic-cbf replay FILE``: send a saved flight (flight-log CSV or .rrd) to a viewer.

Also :func:`add_rerun_argument`, the ``--rerun`` option the service's CLI shares::

    --rerun spawn | --rerun connect [URL] | --rerun serve | --rerun save FILE.rrd | --rerun off

(repeatable: several sinks at once).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.errors import ConfigError
from companion.telemetry.config import TelemetryConfig
from companion.telemetry.flightlog import FlightLog, read_flight_log
from companion.telemetry.record import TelemetryRecord

__all__ = ["add_rerun_argument", "register", "replay"]

_REPLAY_BATCH = 500


def add_rerun_argument(parser: argparse.ArgumentParser) -> None:
    """Add the repeatable ``--rerun KIND [ARG]`` option (parsed by ``TelemetryConfig.with_rerun_args``)."""
    parser.add_argument(
        "--rerun",
        action="append",
        nargs="+",
        metavar="SINK",
        help="Rerun sink: spawn | connect [URL] | serve | save FILE.rrd | off (repeatable)",
    )


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "replay",
        help="send a saved flight (flight-log CSV or .rrd) to a Rerun viewer",
        description="Send a saved flight to a viewer. Default sink: spawn a local viewer.",
    )
    parser.add_argument("file", type=Path, help="flight log (.csv) or Rerun recording (.rrd)")
    add_rerun_argument(parser)
    parser.add_argument("--map", help="map (shipped name or file) to draw under a CSV flight log")
    parser.add_argument(
        "--linger",
        type=float,
        default=None,
        help="with --rerun serve: keep serving this many seconds (default: until Ctrl-C)",
    )
    parser.set_defaults(func=_replay_cmd)


def _replay_cmd(args: argparse.Namespace) -> int:
    config = TelemetryConfig().with_rerun_args(args.rerun or [["spawn"]])
    if not config.rerun_enabled:
        raise ConfigError("replay: --rerun off leaves no sink to replay to")
    return replay(args.file, config, map_name=args.map, linger_s=args.linger)


def replay(path: Path, config: TelemetryConfig, *, map_name: str | None = None, linger_s: float | None = None) -> int:
    """Send ``path`` (.csv flight log or .rrd) to the Rerun sinks of ``config``; exit code."""
    from companion.telemetry.hub import RerunWriter

    if not path.is_file():
        raise ConfigError(f"replay: {path}: no such file")
    m = None
    names: list[str] = []
    if map_name:
        from companion.cbf import CBFFilter
        from companion.maps import load_map

        m = load_map(map_name)
        names = CBFFilter(m).names
    writer = RerunWriter(config)
    for err in writer.sink_errors:
        print(f"haptic-cbf replay: warning: {err}")
    if m is not None:
        writer.log_map(m, names)
    if path.suffix == ".rrd":
        from rerun.chunk import RrdReader

        reader = RrdReader(path)
        if not reader.recordings():
            raise ConfigError(f"replay: {path}: no recording in this .rrd")
        writer.rec.send_chunks(reader.stream())
        writer.rec.send_blueprint(writer.blueprint(m), make_active=True, make_default=True)
        count = "recording"
    else:
        log = read_flight_log(path)
        records = records_from_log(log)
        for i in range(0, len(records), _REPLAY_BATCH):
            writer.write_records(records[i : i + _REPLAY_BATCH])
        count = f"{len(records)} rows"
    if writer.web_url:
        print(f"serving {path} ({count}) at {writer.web_url}  (gRPC {writer.grpc_url})")
        try:
            deadline = None if linger_s is None else time.monotonic() + linger_s
            while deadline is None or time.monotonic() < deadline:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
    writer.close(config.flush_timeout_s + 5.0)
    if writer.save_path is not None:
        print(f"wrote {writer.save_path}")
    print(f"replayed {path} ({count})")
    return 0


def records_from_log(log: FlightLog) -> list[TelemetryRecord]:
    """Telemetry records from a flight log. Quantities the log does not hold (per-barrier
    values, active set, QP status and time, servo period, link/device state) take neutral
    values; the minimum barrier is carried as barrier id -1."""
    c = log.columns
    out: list[TelemetryRecord] = []
    for i in range(len(log)):
        out.append(
            TelemetryRecord(
                t=float(c["t_s"][i]),
                position=np.array((c["north_m"][i], c["east_m"][i], c["down_m"][i])),
                velocity=np.array((c["v_north_mps"][i], c["v_east_mps"][i], c["v_down_mps"][i])),
                yaw=float(c["yaw_rad"][i]),
                v_command=np.array((c["cmd_north_mps"][i], c["cmd_east_mps"][i])),
                v_sent=np.array((c["sent_north_mps"][i], c["sent_east_mps"][i])),
                u_ref=np.array((c["u_ref_north_mps2"][i], c["u_ref_east_mps2"][i])),
                u_safe=np.array((c["u_safe_north_mps2"][i], c["u_safe_east_mps2"][i])),
                force_world=np.array((c["force_north_n"][i], c["force_east_n"][i])),
                force_device=np.array((c["force_dev_x_n"][i], c["force_dev_y_n"][i], c["force_dev_z_n"][i])),
                barrier_ids=np.array([-1], dtype=np.int64),
                barriers=np.array([c["min_barrier"][i]]),
                qp_status="",
                engaged=bool(c["engaged"][i]),
                contact=bool(c["contact"][i]),
                condition=log.labels["condition"][i],
                mode=log.labels["mode"][i],
            )
        )
    return out
