"""Telemetry settings: the ``[telemetry]`` table of the service's TOML config.

Every key is optional; unknown or invalid keys raise :class:`~companion.errors.ConfigError`
naming the key (``telemetry.rate_hz: must be > 0 ...``)::

    [telemetry]
    rate_hz = 50.0                 # Rerun decimation rate, Hz (the servo loop runs at 1 kHz)
    queue_size = 2048              # records buffered between the servo thread and the writer
    spawn = false                  # start a local native viewer
    spawn_port = 9876              # its gRPC port
    connect = []                   # viewer URLs, e.g. "rerun+http://192.168.1.20:9876/proxy"
    serve = false                  # host gRPC + the web viewer on this computer
    serve_bind = "127.0.0.1"       # gRPC bind address ("0.0.0.0" for a browser elsewhere)
    serve_host = ""                # host name the browser uses to reach the gRPC server
    serve_grpc_port = 9877          # (9876 is the spawned viewer's)
    serve_web_port = 9090
    save = ""                      # .rrd path ("" = off); "{time}" becomes a UTC timestamp
    viewer_memory_limit = "1GiB"   # spawned viewer's memory limit (oldest data dropped)
    server_memory_limit = "512MiB" # gRPC server buffer for late viewers (serve, spawn)
    trail_points = 500             # vehicle trail length at rate_hz
    flight_log = ""                # CSV path ("" = off); "{time}" becomes a UTC timestamp
    flight_log_rate_hz = 20.0      # the paper's 20 Hz
    flush_timeout_s = 2.0          # longest close() waits for a viewer, s
    writer_nice = 10               # niceness added to the Rerun writer process (0-19)
    writer_cpus = []               # CPUs the writer process may use ([] = any); keep the servo's free
    application_id = "haptic_cbf"
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from companion.errors import ConfigError

__all__ = ["TelemetryConfig", "expand_path"]

_MEMORY = re.compile(r"^\s*\d+(\.\d+)?\s*(%|B|KB|MB|GB|TB|KiB|MiB|GiB|TiB)?\s*$")
_URL = re.compile(r"^rerun(\+https?)?://[^/\s]+/proxy$")


def expand_path(template: str) -> Path:
    """``template`` with ``{time}`` replaced by the UTC time ``YYYYmmdd-HHMMSS`` and ``~`` expanded."""
    return Path(template.replace("{time}", time.strftime("%Y%m%d-%H%M%S", time.gmtime()))).expanduser()


@dataclass(frozen=True)
class TelemetryConfig:
    """Validated telemetry settings (see the module docstring for each key's meaning and unit)."""

    rate_hz: float = 50.0
    queue_size: int = 2048
    spawn: bool = False
    spawn_port: int = 9876
    connect: tuple[str, ...] = ()
    serve: bool = False
    serve_bind: str = "127.0.0.1"
    serve_host: str = ""
    serve_grpc_port: int = 9877
    serve_web_port: int = 9090
    save: str = ""
    viewer_memory_limit: str = "1GiB"
    server_memory_limit: str = "512MiB"
    trail_points: int = 500
    flight_log: str = ""
    flight_log_rate_hz: float = 20.0
    flush_timeout_s: float = 2.0
    writer_nice: int = 10
    writer_cpus: tuple[int, ...] = ()
    application_id: str = "haptic_cbf"

    def __post_init__(self) -> None:
        _number("rate_hz", self.rate_hz, low=0.0, high=10_000.0)
        _number("flight_log_rate_hz", self.flight_log_rate_hz, low=0.0, high=10_000.0)
        _number("flush_timeout_s", self.flush_timeout_s, low=0.0, high=600.0, allow_low=True)
        _integer("queue_size", self.queue_size, 1, 10_000_000)
        _integer("trail_points", self.trail_points, 0, 1_000_000)
        _integer("writer_nice", self.writer_nice, 0, 19)
        if not isinstance(self.writer_cpus, tuple):
            raise ConfigError(f"telemetry.writer_cpus: must be a list of CPU numbers, got {self.writer_cpus!r}")
        for cpu in self.writer_cpus:
            _integer("writer_cpus", cpu, 0, 4095)
        for key in ("spawn_port", "serve_grpc_port", "serve_web_port"):
            _integer(key, getattr(self, key), 1, 65535)
        for key in ("spawn", "serve"):
            if not isinstance(getattr(self, key), bool):
                raise ConfigError(f"telemetry.{key}: must be true or false, got {getattr(self, key)!r}")
        for key in ("serve_bind", "serve_host", "save", "flight_log", "application_id"):
            if not isinstance(getattr(self, key), str):
                raise ConfigError(f"telemetry.{key}: must be a string, got {getattr(self, key)!r}")
        if not self.application_id:
            raise ConfigError("telemetry.application_id: must not be empty")
        for key in ("viewer_memory_limit", "server_memory_limit"):
            value = getattr(self, key)
            if not isinstance(value, str) or not _MEMORY.match(value):
                raise ConfigError(f"telemetry.{key}: must be a size like '1GiB', '512MB' or '25%', got {value!r}")
        if not isinstance(self.connect, tuple) or not all(isinstance(u, str) for u in self.connect):
            raise ConfigError(f"telemetry.connect: must be a list of URL strings, got {self.connect!r}")
        for url in self.connect:
            if not _URL.match(url):
                raise ConfigError(f"telemetry.connect: {url!r} is not a viewer URL (rerun+http://HOST:PORT/proxy)")
        if len(set(self.connect)) != len(self.connect):
            raise ConfigError("telemetry.connect: duplicate URL")
        if self.serve and self.serve_grpc_port == self.serve_web_port:
            raise ConfigError("telemetry.serve_web_port: must differ from serve_grpc_port")
        if self.serve and self.spawn and self.serve_grpc_port == self.spawn_port:
            raise ConfigError("telemetry.spawn_port: must differ from serve_grpc_port when both are on")

    # ------------------------------------------------------------------ building
    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> TelemetryConfig:
        """Build from a TOML table; raises ConfigError naming unknown or invalid keys."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"telemetry: must be a table, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"telemetry: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(known))})")
        values = dict(data)
        if "connect" in values:
            urls = values["connect"]
            if isinstance(urls, str):
                urls = [urls]
            if not isinstance(urls, Sequence) or isinstance(urls, bytes):
                raise ConfigError(f"telemetry.connect: must be a list of URL strings, got {urls!r}")
            values["connect"] = tuple(urls)
        if "writer_cpus" in values:
            cpus = values["writer_cpus"]
            if not isinstance(cpus, Sequence) or isinstance(cpus, str | bytes):
                raise ConfigError(f"telemetry.writer_cpus: must be a list of CPU numbers, got {cpus!r}")
            values["writer_cpus"] = tuple(cpus)
        for key in ("rate_hz", "flight_log_rate_hz", "flush_timeout_s"):
            if key in values and isinstance(values[key], int) and not isinstance(values[key], bool):
                values[key] = float(values[key])
        return cls(**values)

    def with_rerun_args(self, specs: Sequence[Sequence[str]] | None) -> TelemetryConfig:
        """Apply ``--rerun`` options: each spec is ``["spawn"]``, ``["connect", URL]``,
        ``["serve"]``, ``["save", FILE]`` or ``["off"]`` (every Rerun sink off)."""
        cfg = self
        for spec in specs or ():
            kind, *rest = list(spec) or [""]
            if kind == "off" and not rest:
                cfg = replace(cfg, spawn=False, serve=False, connect=(), save="")
            elif kind == "spawn" and not rest:
                cfg = replace(cfg, spawn=True)
            elif kind == "serve" and not rest:
                cfg = replace(cfg, serve=True)
            elif kind == "connect" and len(rest) <= 1:
                url = rest[0] if rest else "rerun+http://127.0.0.1:9876/proxy"
                cfg = replace(cfg, connect=(*cfg.connect, url))
            elif kind == "save" and len(rest) == 1:
                cfg = replace(cfg, save=rest[0])
            else:
                raise ConfigError(
                    f"--rerun: {' '.join(spec)!r} is not one of: spawn, connect [URL], serve, save FILE, off"
                )
        return cfg

    @property
    def rerun_enabled(self) -> bool:
        """True when at least one Rerun sink is configured."""
        return bool(self.spawn or self.serve or self.connect or self.save)


def _number(key: str, value: Any, *, low: float, high: float, allow_low: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"telemetry.{key}: must be a finite number, got {value!r}")
    if value < low or (value == low and not allow_low) or value > high:
        bound = f">= {low:g}" if allow_low else f"> {low:g}"
        raise ConfigError(f"telemetry.{key}: must be {bound} and <= {high:g}, got {value!r}")


def _integer(key: str, value: Any, low: int, high: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"telemetry.{key}: must be an integer, got {value!r}")
    if not low <= value <= high:
        raise ConfigError(f"telemetry.{key}: must be in [{low}, {high}], got {value!r}")
