"""The ``haptic-cbf`` command line.

Subcommands live in the modules listed in :data:`SUBCOMMAND_MODULES`; each exposes
``register(subparsers)`` which adds its parser and sets ``func`` (returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from companion.errors import HapticCbfError

SUBCOMMAND_MODULES = (
    "companion.cli_maps",
    "companion.service.cli",
    "companion.telemetry.cli",
    "sim.cli",
    "sim.study_cli",
    "sim.sitl_cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="haptic-cbf",
        description="Haptic teleoperation of quadrotors with control-barrier-function feedback.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            # an optional subcommand whose package is not installed; any other missing
            # module is a real error and surfaces
            if exc.name is not None and (name == exc.name or name.startswith(exc.name + ".")):
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except HapticCbfError as exc:
        print(f"haptic-cbf: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
