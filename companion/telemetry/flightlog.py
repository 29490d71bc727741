"""The per-flight log of the paper's quantities: CSV with a header, 20 Hz by default.

Independent of Rerun: :class:`FlightLogWriter` only needs :class:`TelemetryRecord` s. One
row per decimation period (the first record at or after each multiple of the period).
Columns (NED frame; SI units in the names)::

    t_s                  flight time since the first record, s
    t_monotonic_s        the record's monotonic time, s
    north_m east_m down_m                 position
    v_north_mps v_east_mps v_down_mps     velocity
    yaw_rad
    cmd_north_mps cmd_east_mps            the operator's velocity command
    sent_north_mps sent_east_mps          the velocity setpoint sent to the vehicle
    u_ref_north_mps2 u_ref_east_mps2      reference acceleration
    u_safe_north_mps2 u_safe_east_mps2    CBF-safe acceleration (the safe command)
    force_north_n force_east_n            haptic force, world frame
    force_dev_x_n force_dev_y_n force_dev_z_n   haptic force, device frame
    min_barrier          smallest evaluated barrier value (inf when none was near)
    contact              0/1
    engaged              0/1
    condition            N, PRF or CBF
    mode                 feedback, filter or both
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.errors import ConfigError
from companion.telemetry.record import TelemetryRecord

__all__ = ["COLUMNS", "FlightLog", "FlightLogWriter", "read_flight_log"]

COLUMNS: tuple[str, ...] = (
    "t_s",
    "t_monotonic_s",
    "north_m",
    "east_m",
    "down_m",
    "v_north_mps",
    "v_east_mps",
    "v_down_mps",
    "yaw_rad",
    "cmd_north_mps",
    "cmd_east_mps",
    "sent_north_mps",
    "sent_east_mps",
    "u_ref_north_mps2",
    "u_ref_east_mps2",
    "u_safe_north_mps2",
    "u_safe_east_mps2",
    "force_north_n",
    "force_east_n",
    "force_dev_x_n",
    "force_dev_y_n",
    "force_dev_z_n",
    "min_barrier",
    "contact",
    "engaged",
    "condition",
    "mode",
)
_TEXT_COLUMNS = ("condition", "mode")
_SLOT_EPS_S = 1e-7  #: s; a record this close before a slot counts as on it


class FlightLogWriter:
    """Writes decimated records to ``path`` (CSV, header first). Not thread-safe: one writer
    thread (the hub's) calls :meth:`write`; :meth:`close` flushes and closes the file."""

    def __init__(self, path: str | Path, rate_hz: float = 20.0, flush_every_s: float = 1.0) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"telemetry.flight_log_rate_hz: must be > 0, got {rate_hz!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.period_s = 1.0 / rate_hz
        self._file: io.TextIOWrapper | None = open(self.path, "w", newline="", encoding="utf-8")  # noqa: SIM115
        self._csv = csv.writer(self._file)
        self._csv.writerow(COLUMNS)
        self._t0: float | None = None
        self._next_t = -math.inf
        self._flush_every_s = flush_every_s
        self._last_flush = -math.inf
        self.rows = 0

    def due(self, t: float) -> bool:
        """True if a record at ``t`` (s) would be written."""
        return t >= self._next_t - _SLOT_EPS_S

    def write(self, r: TelemetryRecord, *, force: bool = False) -> bool:
        """Write ``r`` if its decimation slot is due (always with ``force``, the hub having
        decimated already); True if a row was written."""
        if self._file is None or (r.t < self._next_t - _SLOT_EPS_S and not force):
            return False
        if self._t0 is None:
            self._t0 = r.t
            self._next_t = r.t
        k = math.floor((r.t - self._next_t + _SLOT_EPS_S) / self.period_s) + 1
        self._next_t += max(k, 1) * self.period_s
        p, v, c, s = r.position, r.velocity, r.v_command, r.v_sent
        ur, us, f, fd = r.u_ref, r.u_safe, r.force_world, r.force_device
        self._csv.writerow(
            (
                f"{r.t - self._t0:.6f}", f"{r.t:.6f}",
                f"{p[0]:.6g}", f"{p[1]:.6g}", f"{p[2]:.6g}",
                f"{v[0]:.6g}", f"{v[1]:.6g}", f"{v[2]:.6g}",
                f"{r.yaw:.6g}",
                f"{c[0]:.6g}", f"{c[1]:.6g}", f"{s[0]:.6g}", f"{s[1]:.6g}",
                f"{ur[0]:.6g}", f"{ur[1]:.6g}", f"{us[0]:.6g}", f"{us[1]:.6g}",
                f"{f[0]:.6g}", f"{f[1]:.6g}", f"{fd[0]:.6g}", f"{fd[1]:.6g}", f"{fd[2]:.6g}",
                f"{r.min_barrier:.6g}",
                int(r.contact), int(r.engaged), r.condition, r.mode,
            )
        )  # fmt: skip
        self.rows += 1
        if r.t - self._last_flush >= self._flush_every_s:
            self._file.flush()
            self._last_flush = r.t
        return True

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        if self._file is not None:
            self._file.close()
            self._file = None


@dataclass(frozen=True)
class FlightLog:
    """A flight log read back: numeric ``columns`` (float arrays) and text ``labels``."""

    path: Path
    columns: dict[str, np.ndarray]
    labels: dict[str, list[str]]

    def __len__(self) -> int:
        return len(self.columns["t_s"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def position(self) -> np.ndarray:
        """(n, 3) m, NED."""
        return np.column_stack([self.columns[k] for k in ("north_m", "east_m", "down_m")])


def read_flight_log(path: str | Path) -> FlightLog:
    """Read a flight log CSV written by :class:`FlightLogWriter`.

    Raises :class:`~companion.errors.ConfigError` if the file is missing or its header is
    not the flight-log header.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such flight log")
    with open(p, newline="", encoding="utf-8") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None or tuple(header) != COLUMNS:
            raise ConfigError(f"{p}: not a haptic-cbf flight log (header {header!r})")
        rows = list(reader)
    numeric = [i for i, name in enumerate(COLUMNS) if name not in _TEXT_COLUMNS]
    try:
        table = np.array([[float(row[i]) for i in numeric] for row in rows], dtype=float).reshape(-1, len(numeric))
    except (ValueError, IndexError) as exc:
        raise ConfigError(f"{p}: malformed row: {exc}") from None
    columns = {COLUMNS[i]: table[:, k] for k, i in enumerate(numeric)}
    labels = {name: [row[COLUMNS.index(name)] for row in rows] for name in _TEXT_COLUMNS}
    return FlightLog(p, columns, labels)
