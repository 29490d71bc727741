"""Fixtures of the driver tests; they live in :mod:`driver_harness` (a unique module name, so
that no other ``conftest`` module of the test tree can shadow the helpers)."""

from driver_harness import (  # noqa: F401 - pytest collects fixtures from this namespace
    backend,
    fake_hd,
    fake_libhd_path,
    make_harness,
    vcan_channel,
)
