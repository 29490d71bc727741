"""Device logs: record what a driver read and wrote, read it back for replay.

Format: JSON Lines, UTF-8. Line 1 is a header::

    {"format": "haptic-cbf-device-log", "version": 1, "backend": "sim",
     "frame": "openhaptics", "units": {...}, "capabilities": {...} | null}

then one record per line, in the order they happened::

    {"kind": "state", "t": s, "seq": n, "p": [m]*3, "v": [m/s]*3, "b": bitmask, "f": [N]*3}
    {"kind": "command", "t": s, "cmd": [N]*3, "out": [N]*3}

Floats are written with ``repr`` precision, so a log reads back to bit-identical states.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

from drivers.base import Capabilities, DeviceState, Vec3
from drivers.errors import DeviceConfigError

__all__ = ["FORMAT", "CommandRecord", "DeviceLog", "DeviceLogWriter", "read_device_log"]

FORMAT = "haptic-cbf-device-log"
VERSION = 1
_UNITS = {"position": "m", "velocity": "m/s", "force": "N", "time": "s (monotonic)"}


@dataclass(frozen=True, slots=True)
class CommandRecord:
    """A force command: time s, commanded N, written (after safety) N."""

    t: float
    command: Vec3
    output: Vec3


@dataclass(slots=True)
class DeviceLog:
    """A device log read back: header fields, states and commands in recorded order."""

    backend: str
    capabilities: Capabilities | None
    states: list[DeviceState] = field(default_factory=list)
    commands: list[CommandRecord] = field(default_factory=list)


def _vec(value: Any, where: str) -> Vec3:
    if not (isinstance(value, list) and len(value) == 3):
        raise DeviceConfigError(f"{where}: expected 3 numbers, got {value!r}")
    return (float(value[0]), float(value[1]), float(value[2]))


class DeviceLogWriter:
    """Append states and commands to a JSON Lines device log at ``path``.

    Pass it as ``recorder=`` to any backend; call :meth:`close` (or use ``with``) when done.
    """

    def __init__(
        self, path: str | Path, *, backend: str = "unknown",
        capabilities: Capabilities | None = None,
    ) -> None:
        self.path = Path(path)
        self._fh: IO[str] | None = self.path.open("w", encoding="utf-8")
        header = {
            "format": FORMAT, "version": VERSION, "backend": backend, "frame": "openhaptics",
            "units": _UNITS,
            "capabilities": asdict(capabilities) if capabilities is not None else None,
        }
        self._line(header)

    def _line(self, obj: dict[str, Any]) -> None:
        if self._fh is None:
            raise DeviceConfigError(f"{self.path}: device log is closed")
        self._fh.write(json.dumps(obj, allow_nan=False) + "\n")

    def write_state(self, state: DeviceState) -> None:
        """Record one state."""
        self._line({
            "kind": "state", "t": state.timestamp, "seq": state.seq,
            "p": list(state.position), "v": list(state.velocity), "b": state.buttons,
            "f": list(state.force),
        })

    def write_command(self, t: float, command: Vec3, output: Vec3) -> None:
        """Record one force command (commanded and written, N)."""
        self._line({"kind": "command", "t": t, "cmd": list(command), "out": list(output)})

    def close(self) -> None:
        """Flush and close the file; idempotent."""
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def _caps(obj: Any, where: str) -> Capabilities | None:
    if obj is None:
        return None
    try:
        ws = obj["workspace"]
        return Capabilities(
            model=str(obj["model"]), axes=int(obj["axes"]), max_force=float(obj["max_force"]),
            max_continuous_force=float(obj["max_continuous_force"]),
            workspace=(_vec(ws[0], where), _vec(ws[1], where)), rate_hz=float(obj["rate_hz"]),
            device_watchdog=bool(obj.get("device_watchdog", False)),
        )
    except (KeyError, TypeError, IndexError, ValueError) as exc:
        raise DeviceConfigError(f"{where}: bad capabilities {obj!r}: {exc}") from exc


def _records(path: Path) -> Iterator[tuple[int, dict[str, Any]]]:
    with path.open(encoding="utf-8") as fh:
        for lineno, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise DeviceConfigError(f"{path}:{lineno}: not JSON: {exc}") from exc
            if not isinstance(obj, dict):
                raise DeviceConfigError(f"{path}:{lineno}: expected an object")
            yield lineno, obj


def read_device_log(path: str | Path) -> DeviceLog:
    """Read a device log written by :class:`DeviceLogWriter`; errors name file and line."""
    p = Path(path)
    it = _records(p)
    try:
        _, header = next(it)
    except StopIteration:
        raise DeviceConfigError(f"{p}: empty device log") from None
    if header.get("format") != FORMAT or header.get("version") != VERSION:
        raise DeviceConfigError(f"{p}:1: not a {FORMAT} v{VERSION} file")
    log = DeviceLog(str(header.get("backend", "unknown")), _caps(header.get("capabilities"), f"{p}:1"))
    for lineno, rec in it:
        where = f"{p}:{lineno}"
        try:
            kind = rec["kind"]
            if kind == "state":
                log.states.append(DeviceState(
                    _vec(rec["p"], where), _vec(rec["v"], where), int(rec["b"]),
                    float(rec["t"]), int(rec["seq"]), _vec(rec["f"], where),
                ))
            elif kind == "command":
                log.commands.append(CommandRecord(
                    float(rec["t"]), _vec(rec["cmd"], where), _vec(rec["out"], where)
                ))
            else:
                raise DeviceConfigError(f"{where}: unknown record kind {kind!r}")
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, DeviceConfigError):
                raise
            raise DeviceConfigError(f"{where}: bad record: {exc}") from exc
    return log
