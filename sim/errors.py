"""Errors of the emulator: all derive from :class:`companion.errors.EmulatorError`."""

from __future__ import annotations

from companion.errors import EmulatorError

__all__ = ["EmulatorConfigError", "EmulatorError", "EndpointError"]


class EmulatorConfigError(EmulatorError, ValueError):
    """A vehicle/emulator parameter, endpoint or key file is invalid; the message says which."""


class EndpointError(EmulatorError):
    """A MAVLink endpoint (UDP/TCP/serial) could not be opened."""
