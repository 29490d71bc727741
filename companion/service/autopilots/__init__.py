"""What differs between autopilots, one module each (as qpsolvers keeps one module per solver).

:class:`~companion.service.autopilots.base.AutopilotQuirks` is what the service asks;
:func:`quirks_for` picks the module by the autopilot MAVSDK detected (``"px4"``,
``"ardupilot"``). Every fact in these modules names the source it was read from, or the
SITL run it was measured on.
"""

from __future__ import annotations

from companion.errors import LinkError
from companion.service.autopilots.base import AutopilotQuirks, FailsafeParam, Stream

__all__ = ["AutopilotQuirks", "FailsafeParam", "Stream", "quirks_for"]


def quirks_for(autopilot: str) -> AutopilotQuirks:
    """The quirks of ``autopilot`` ("px4" or "ardupilot"); anything else is refused."""
    if autopilot == "px4":
        from companion.service.autopilots.px4 import PX4

        return PX4
    if autopilot == "ardupilot":
        from companion.service.autopilots.ardupilot import ARDUPILOT

        return ARDUPILOT
    raise LinkError(f"unsupported autopilot {autopilot!r}: haptic-cbf flies PX4 and ArduPilot (ArduCopter)")
