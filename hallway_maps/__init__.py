"""Shipped maps (TOML). Load one by name with ``companion.maps.load_map("paper_hallway")``.

The format is documented in :mod:`companion.maps`.
"""
