"""Helpers and fixtures for the driver tests (imported by conftest.py).

One harness per backend for the contract suite, the fake
libHD built from C source, and a Linux vcan interface when the machine allows one."""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import shutil
import subprocess
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from drivers.base import HapticDevice, Vec3
from drivers.can import CanDevice, JoystickEmulator
from drivers.sim import PaperSprings, SimDevice
from drivers.touch import TouchDevice

FAKE_LIBHD_SRC = Path(__file__).parent / "fake_libhd" / "fake_libhd.c"
HD_COMM_ERROR = 0x0302

#: Upper bound on any wait loop in these tests (s): loops stop by themselves long before.
DEADLINE = 10.0


def bounded(max_iterations: int = 20000, deadline: float = DEADLINE) -> Iterator[int]:
    """Iterate until ``max_iterations`` or ``deadline`` s elapsed, whichever comes first."""
    end = time.monotonic() + deadline
    for i in range(max_iterations):
        if time.monotonic() > end:
            return
        yield i


def wait_for(predicate: Callable[[], bool], deadline: float = DEADLINE) -> bool:
    """Poll ``predicate`` every millisecond until it holds (True) or ``deadline`` s pass."""
    end = time.monotonic() + deadline
    while True:
        if predicate():
            return True
        if time.monotonic() > end:
            return False
        time.sleep(0.001)


# --------------------------------------------------------------------------- fake libHD
class FakeHD:
    """ctypes view of the fake libHD's ``fakehd_*`` control and query functions."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lib = ctypes.CDLL(str(path))
        lib = self.lib
        for name, restype, argtypes in [
            ("fakehd_reset", None, []),
            ("fakehd_set_buttons", None, [ctypes.c_int]),
            ("fakehd_set_motor_temperature", None, [ctypes.c_double]),
            ("fakehd_set_max_force", None, [ctypes.c_double]),
            ("fakehd_set_stall", None, [ctypes.c_int]),
            ("fakehd_set_init_failures", None, [ctypes.c_int]),
            ("fakehd_inject_error", None, [ctypes.c_uint, ctypes.c_int]),
            ("fakehd_last_force", None, [ctypes.POINTER(ctypes.c_double)]),
            ("fakehd_forces_set", ctypes.c_long, []),
            ("fakehd_forces_clamped", ctypes.c_long, []),
            ("fakehd_forces_outside_frame", ctypes.c_long, []),
            ("fakehd_max_force_norm_seen", ctypes.c_double, []),
            ("fakehd_frames", ctypes.c_long, []),
            ("fakehd_init_calls", ctypes.c_int, []),
            ("fakehd_disable_calls", ctypes.c_int, []),
            ("fakehd_initialised", ctypes.c_int, []),
            ("fakehd_running", ctypes.c_int, []),
            ("fakehd_callback_calls", ctypes.c_long, []),
            ("fakehd_pending_errors", ctypes.c_int, []),
            ("fakehd_enabled", ctypes.c_int, [ctypes.c_uint]),
            ("fakehd_enable_calls", ctypes.c_int, [ctypes.c_uint]),
            ("fakehd_init_name", None, [ctypes.c_char_p, ctypes.c_int]),
        ]:
            fn = getattr(lib, name)
            fn.restype = restype
            fn.argtypes = argtypes

    def last_force(self) -> Vec3:
        buf = (ctypes.c_double * 3)()
        self.lib.fakehd_last_force(buf)
        return (buf[0], buf[1], buf[2])

    def init_name(self) -> str:
        buf = ctypes.create_string_buffer(128)
        self.lib.fakehd_init_name(buf, 128)
        return buf.value.decode()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.lib, f"fakehd_{name}")


@pytest.fixture(scope="session")
def fake_libhd_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the fake libHD from C source with the machine's cc (skip without a compiler)."""
    cc = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")
    if cc is None:
        pytest.skip("no C compiler to build the fake libHD")
    out = tmp_path_factory.mktemp("fake_libhd") / "libHD.so"
    cmd = [cc, "-shared", "-fPIC", "-O2", "-pthread", "-Wall", "-o", str(out),
           str(FAKE_LIBHD_SRC), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, f"building the fake libHD failed:\n{proc.stderr}"
    return out


@pytest.fixture()
def fake_hd(fake_libhd_path: Path) -> Iterator[FakeHD]:
    """The fake libHD, reset before and after the test."""
    hd = FakeHD(fake_libhd_path)
    hd.reset()
    yield hd
    hd.reset()


# ----------------------------------------------------------------------------- vcan
_vcan_counter = itertools.count()


@pytest.fixture()
def vcan_channel() -> Iterator[str]:
    """A fresh Linux vcan interface (deleted afterwards); skips when it cannot be created."""
    if shutil.which("ip") is None:
        pytest.skip("no `ip` tool to create a vcan interface")
    name = f"vcanhc{next(_vcan_counter)}"
    add = subprocess.run(["ip", "link", "add", "dev", name, "type", "vcan"],
                         capture_output=True, text=True, timeout=10, check=False)
    if add.returncode != 0:
        pytest.skip(f"cannot create a vcan interface here: {add.stderr.strip()}")
    try:
        up = subprocess.run(["ip", "link", "set", "up", name],
                            capture_output=True, text=True, timeout=10, check=False)
        if up.returncode != 0:
            pytest.skip(f"cannot bring {name} up: {up.stderr.strip()}")
        yield name
    finally:
        subprocess.run(["ip", "link", "del", "dev", name], capture_output=True, timeout=10,
                       check=False)


# ------------------------------------------------------------------- backend harness
@dataclass
class Harness:
    """A device under test plus a probe into the device side of its link."""

    device: HapticDevice
    device_force: Callable[[], Vec3]
    inject_fault: Callable[[], None]
    cleanup: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.device.close()
        for fn in reversed(self.cleanup):
            fn()


HarnessFactory = Callable[..., Harness]

BACKENDS = ["sim", "sim-realtime", "can-virtual", "can-vcan", "touch-fake"]

#: Options that make the real-time backends robust on a loaded machine.
_CAN_HOST_OPTIONS: dict[str, Any] = {"heartbeat_timeout": 1.0, "connect_timeout": 2.0}


def _sim(realtime: bool, options: dict[str, Any]) -> Harness:
    dev = SimDevice(realtime=realtime, springs=PaperSprings(), **options)

    def fault() -> None:
        dev.inject_disconnect(failed_reconnects=2)

    return Harness(dev, lambda: dev.rendered_force, fault)


def _can(interface: str, channel: str, options: dict[str, Any]) -> Harness:
    emu = JoystickEmulator(interface=interface, channel=channel, rate_hz=500.0,
                           springs=PaperSprings()).start()
    dev = CanDevice(interface=interface, channel=channel, **{**_CAN_HOST_OPTIONS, **options})
    return Harness(dev, lambda: emu.applied_force, emu.bus_off, [emu.stop])


def _touch(fake: FakeHD, options: dict[str, Any]) -> Harness:
    dev = TouchDevice(library=str(fake.path), device_name="Default Device", **options)

    def fault() -> None:
        fake.set_init_failures(2)
        fake.inject_error(HD_COMM_ERROR, 7)

    return Harness(dev, fake.last_force, fault)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """The backend name of a contract-suite parameter."""
    return str(request.param)


@pytest.fixture()
def make_harness(backend: str, request: pytest.FixtureRequest) -> Iterator[HarnessFactory]:
    """A factory ``make_harness(**device_options) -> Harness`` for the parametrised backend;
    every harness it made is closed after the test."""
    made: list[Harness] = []
    if backend == "can-vcan":
        channel = request.getfixturevalue("vcan_channel")
    elif backend == "can-virtual":
        channel = f"haptic-test-{uuid.uuid4().hex[:8]}"
    fake = request.getfixturevalue("fake_hd") if backend == "touch-fake" else None

    def factory(**options: Any) -> Harness:
        if backend in ("sim", "sim-realtime"):
            h = _sim(backend == "sim-realtime", options)
        elif backend == "can-virtual":
            h = _can("virtual", channel, options)
        elif backend == "can-vcan":
            h = _can("socketcan", channel, options)
        else:
            assert fake is not None
            h = _touch(fake, options)
        made.append(h)
        return h

    yield factory
    for h in made:
        h.close()
