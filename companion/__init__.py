"""haptic-cbf: haptic teleoperation of quadrotors through control barrier functions.

The pure control core (no clocks, I/O or logging):

- :mod:`companion.maps` -- the TOML map format and ``load_map``;
- :mod:`companion.barriers` -- barrier functions (value, gradient, Hessian) and CBF rows;
- :mod:`companion.cbf` -- ``CBFFilter(map, params).solve(position, velocity, u_ref)``;
- :mod:`companion.feedback` -- the CBF, PRF and no-feedback force laws;
- :mod:`companion.teleop` -- stylus-to-velocity rate control and frame rotations;
- :mod:`companion.params` -- the one validated parameter set;
- :mod:`companion.qp` -- Problem / Solution and solver adapters;
- :mod:`companion.errors` -- the exception tree.
"""

from companion.cbf import CBFFilter, FilterResult, FilterStatus
from companion.errors import ConfigError, HapticCbfError, MapError
from companion.maps import Map, load_map
from companion.params import CBFParams, CoreParams, ForceParams, TeleopParams

__all__ = [
    "CBFFilter",
    "CBFParams",
    "ConfigError",
    "CoreParams",
    "FilterResult",
    "FilterStatus",
    "ForceParams",
    "HapticCbfError",
    "Map",
    "MapError",
    "TeleopParams",
    "load_map",
]

__version__ = "0.1.0"
