"""Backend registry, config-driven construction and the base class's life cycle."""

from __future__ import annotations

import contextlib
import gc
import importlib.metadata
import itertools
import warnings
from typing import Any

import pytest

import drivers.registry as registry
from drivers import open_device
from drivers.base import Capabilities, HapticDevice, Sample, Vec3
from drivers.errors import BackendUnavailableError, DeviceConfigError, DeviceError
from drivers.sim import SimDevice


class _Pen(HapticDevice):
    """A minimal third-party backend, to prove the entry-point path end to end."""

    backend = "pen"

    def __init__(self, *, gain: float = 1.0, **base: Any) -> None:
        super().__init__(**base)
        self.gain = gain
        self.forces: list[Vec3] = []

    def _open_internal(self) -> Capabilities:
        return Capabilities("pen", 3, 1.0, 0.5, ((-1, -1, -1), (1, 1, 1)), 100.0)

    def _close_internal(self) -> None:
        pass

    def _read_internal(self, timeout: float) -> Sample | None:
        return Sample((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0, self._clock())

    def _write_force_internal(self, force: Vec3) -> None:
        self.forces.append(force)


def _fake_entry_points(monkeypatch: pytest.MonkeyPatch, **targets: str) -> None:
    eps = {name: importlib.metadata.EntryPoint(name, value, registry.ENTRY_POINT_GROUP)
           for name, value in targets.items()}
    monkeypatch.setattr(registry, "_entry_points", lambda: eps)


def test_builtins_are_listed_without_importing_them() -> None:
    assert {"sim", "can", "touch"} <= set(registry.available_backends())


def test_open_by_name_with_options_from_a_config_table() -> None:
    config = {"backend": "sim", "rate_hz": 500.0, "safety": {"max_force": 1.5},
              "springs": {"centring_stiffness": 10.0}}
    with open_device(config) as dev:
        assert isinstance(dev, SimDevice)
        assert dev.capabilities.rate_hz == 500.0
        assert dev.force_limit == 1.5
        assert dev.read().seq == 0


@pytest.mark.parametrize(("config", "match"), [
    ({}, "device.backend"),
    ({"backend": "nope"}, "unknown haptic backend 'nope'"),
    ({"backend": "sim", "colour": "red"}, "colour"),
    ({"backend": "sim", "safety": {"max_froce": 1.0}}, "safety.max_froce"),
    ({"backend": "sim", "safety": {"max_force": -1.0}}, "safety.max_force"),
    ({"backend": "sim", "reconnect": 3}, "reconnect"),
])
def test_bad_configs_name_the_key(config: dict[str, Any], match: str) -> None:
    with pytest.raises(DeviceConfigError, match=match):
        open_device(config)


def test_entry_point_backend(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_entry_points(monkeypatch, pen=f"{__name__}:_Pen")
    assert "pen" in registry.available_backends()
    with open_device({"backend": "pen", "gain": 2.0}) as dev:
        assert isinstance(dev, _Pen) and dev.gain == 2.0
        dev.read()


def test_entry_point_that_is_not_a_device(monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_entry_points(monkeypatch, bad="json:dumps")
    with pytest.raises(BackendUnavailableError, match="not a HapticDevice"):
        registry.get_backend("bad")


def test_missing_optional_dependency_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    spec = registry.BackendSpec("haptic_cbf_missing_mod:Device", "can",
                                ("haptic_cbf_missing_mod",))
    monkeypatch.setitem(registry.BUILTIN_BACKENDS, "needs-extra", spec)
    with pytest.raises(BackendUnavailableError, match=r"pip install 'haptic-cbf\[can\]'") as info:
        registry.get_backend("needs-extra")
    assert info.value.extra == "can"
    _fake_entry_points(monkeypatch, gone="haptic_cbf_missing_mod2:X")
    with pytest.raises(BackendUnavailableError, match="haptic_cbf_missing_mod2"):
        registry.get_backend("gone")


def test_backends_are_imported_lazily() -> None:
    import subprocess
    import sys

    code = ("import sys, drivers; drivers.open_device({'backend': 'sim'}).close(); "
            "print('drivers.can.device' in sys.modules, 'drivers.touch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.split() == ["False", "False"]


def test_unclosed_device_warns() -> None:
    dev = SimDevice().open()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        del dev
        gc.collect()
    assert any(issubclass(w.category, ResourceWarning) for w in caught)


def test_closed_device_does_not_warn() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with SimDevice() as dev:
            dev.read()
        del dev
        gc.collect()
    assert not any(issubclass(w.category, ResourceWarning) for w in caught)


def test_lockstep_backoff_schedule() -> None:
    """With the simulated clock, the reconnect schedule is exact: 0, then 50, 100, 200 ms."""
    dev = SimDevice(realtime=False, reconnect={"first_retry_delay": 0.05, "max_delay": 1.0, "factor": 2.0})
    with dev:
        dev.read()
        dev.inject_disconnect(failed_reconnects=3)
        attempts: list[float] = []
        for _ in range(40):
            before = dev.stats.reconnect_failures + dev.stats.reconnects
            with contextlib.suppress(DeviceError):
                dev.read(timeout=0.01)
            if dev.stats.reconnect_failures + dev.stats.reconnects > before:
                attempts.append(round(dev.sim_time, 6))
            if dev.connected:
                break
        assert dev.connected and dev.stats.reconnect_failures == 3
        gaps = [round(b - a, 6) for a, b in itertools.pairwise(attempts)]
        # the successful attempt's read also integrates one 1 ms period before returning
        assert gaps == [0.05, 0.1, round(0.2 + dev.period, 6)]
