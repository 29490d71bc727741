"""Backend registry: one table of built-in backends plus the ``haptic_cbf.drivers`` entry points.

Backends are imported lazily, on first use. A third-party package registers a backend with::

    [project.entry-points."haptic_cbf.drivers"]
    mydevice = "mypkg.haptics:MyDevice"      # a HapticDevice subclass

Select one by name from the service config::

    [device]
    backend = "can"
    interface = "socketcan"
    channel = "can0"
    safety = { max_force = 2.0 }

    device = open_device(config["device"])   # opened; use as a context manager

A backend whose optional dependency is missing raises :class:`BackendUnavailableError` naming
the extra (``pip install 'haptic-cbf[<extra>]'``).
"""

from __future__ import annotations

import importlib
import importlib.metadata
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from drivers.base import HapticDevice
from drivers.errors import BackendUnavailableError, DeviceConfigError

__all__ = [
    "BUILTIN_BACKENDS",
    "ENTRY_POINT_GROUP",
    "BackendSpec",
    "available_backends",
    "create_device",
    "get_backend",
    "open_device",
]

ENTRY_POINT_GROUP = "haptic_cbf.drivers"


@dataclass(frozen=True, slots=True)
class BackendSpec:
    """Where a backend lives (``module:Class``), and the extra that installs its dependencies
    (``requires`` are the top-level modules it imports)."""

    target: str
    extra: str | None = None
    requires: tuple[str, ...] = ()
    description: str = ""


#: The built-in backends.
BUILTIN_BACKENDS: dict[str, BackendSpec] = {
    "sim": BackendSpec("drivers.sim:SimDevice", None, (), "simulated Touch (no hardware)"),
    "can": BackendSpec(
        "drivers.can.device:CanDevice", "can", ("can", "cantools"),
        "haptic joystick on CAN via python-can",
    ),
    "touch": BackendSpec(
        "drivers.touch:TouchDevice", None, (), "3D Systems Touch via OpenHaptics libHD",
    ),
}

_PIP_NAMES = {"can": "python-can", "cantools": "cantools"}


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available_backends() -> dict[str, str]:
    """Backend name -> description (built-ins, then entry points), without importing any."""
    names = {name: spec.description for name, spec in BUILTIN_BACKENDS.items()}
    for name, ep in _entry_points().items():
        names.setdefault(name, f"entry point {ep.value}")
    return names


def _load_target(name: str, target: str, spec: BackendSpec | None) -> type[HapticDevice]:
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if spec is not None and missing in spec.requires:
            pip_name = _PIP_NAMES.get(missing, missing)
            hint = (
                f"pip install 'haptic-cbf[{spec.extra}]'" if spec.extra else f"pip install {pip_name}"
            )
            raise BackendUnavailableError(
                f"backend {name!r} needs {pip_name}, which is not installed; {hint}",
                extra=spec.extra,
            ) from exc
        raise BackendUnavailableError(f"backend {name!r}: cannot import {module_name}: {exc}") from exc
    try:
        cls = getattr(module, attr) if attr else None
    except AttributeError as exc:
        raise BackendUnavailableError(f"backend {name!r}: {target} does not exist") from exc
    if not (isinstance(cls, type) and issubclass(cls, HapticDevice)):
        raise BackendUnavailableError(f"backend {name!r}: {target} is not a HapticDevice class")
    return cls


def get_backend(name: str) -> type[HapticDevice]:
    """The device class registered as ``name`` (imports it now)."""
    spec = BUILTIN_BACKENDS.get(name)
    if spec is not None:
        return _load_target(name, spec.target, spec)
    ep = _entry_points().get(name)
    if ep is None:
        raise DeviceConfigError(
            f"backend: unknown haptic backend {name!r} (known: {sorted(available_backends())})"
        )
    try:
        cls = ep.load()
    except ModuleNotFoundError as exc:
        raise BackendUnavailableError(
            f"backend {name!r} (entry point {ep.value}) needs {exc.name}, which is not installed"
        ) from exc
    if not (isinstance(cls, type) and issubclass(cls, HapticDevice)):
        raise BackendUnavailableError(f"backend {name!r}: {ep.value} is not a HapticDevice class")
    return cls


def create_device(name: str, **options: Any) -> HapticDevice:
    """Construct (do not open) backend ``name`` with its options; bad options raise
    :class:`DeviceConfigError` naming them."""
    cls = get_backend(name)
    try:
        return cls(**options)
    except TypeError as exc:
        raise DeviceConfigError(f"device ({name}): invalid options: {exc}") from exc


def open_device(config: Mapping[str, Any]) -> HapticDevice:
    """Construct and open the device described by a config table: ``backend`` names it, every
    other key is an option of that backend (``safety`` and ``reconnect`` are sub-tables)."""
    if "backend" not in config:
        raise DeviceConfigError("device.backend: missing (e.g. 'sim', 'can', 'touch')")
    options = {k: v for k, v in config.items() if k != "backend"}
    name = config["backend"]
    if not isinstance(name, str):
        raise DeviceConfigError(f"device.backend: expected a name, got {name!r}")
    return create_device(name, **options).open()
