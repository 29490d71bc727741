"""The study's core parameters: the paper's rendering (no passivity controller) by
default, the service's on request, with --params and the flag in that precedence."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from companion.errors import ConfigError
from companion.params import CoreParams
from sim.study import StudyConfig, study_params
from sim.study_cli import _params


def _args(
    tmp_path: Path, toml: str | None = None, passivity: str | None = None, rectangle_barrier: str | None = None
) -> argparse.Namespace:
    path = None
    if toml is not None:
        path = tmp_path / "params.toml"
        path.write_text(toml)
    return argparse.Namespace(params=path, passivity=passivity, cbf_p=None, k_f=None, prf_d0=None, prf_k=None,
                              prf_decel=None, rectangle_barrier=rectangle_barrier)  # fmt: skip


def test_the_study_renders_without_the_passivity_controller_and_the_service_with_it() -> None:
    assert CoreParams().force.passivity is True  # the service's default
    params = study_params()
    assert params.force.passivity is False
    # nothing else differs from the service's defaults
    assert params.with_updates(force={"passivity": True}) == CoreParams()
    assert StudyConfig().params == params


def test_cli_precedence_default_then_toml_then_flag(tmp_path: Path) -> None:
    assert _params(_args(tmp_path)).force.passivity is False
    assert _params(_args(tmp_path, passivity="on")).force.passivity is True
    # a TOML that does not mention passivity keeps the study's default (off) ...
    from_toml = _params(_args(tmp_path, "[force]\nk_f = 2.0\n"))
    assert from_toml.force.passivity is False and from_toml.force.k_f == 2.0
    # ... one that sets it is obeyed, and the flag overrides both
    assert _params(_args(tmp_path, "[force]\npassivity = true\n")).force.passivity is True
    assert _params(_args(tmp_path, "[force]\npassivity = true\n", passivity="off")).force.passivity is False


def test_cli_rejects_an_unknown_params_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"force\.passivty"):
        _params(_args(tmp_path, "[force]\npassivty = true\n"))


def test_the_rectangle_barrier_is_the_papers_unless_the_toml_or_the_flag_says_otherwise(tmp_path: Path) -> None:
    assert _params(_args(tmp_path)).cbf.rectangle_barrier == "super_ellipse"
    assert _params(_args(tmp_path, rectangle_barrier="distance")).cbf.rectangle_barrier == "distance"
    toml = '[cbf]\nrectangle_barrier = "distance"\n'
    assert _params(_args(tmp_path, toml)).cbf.rectangle_barrier == "distance"
    # the flag wins over the TOML
    assert _params(_args(tmp_path, toml, rectangle_barrier="super_ellipse")).cbf.rectangle_barrier == "super_ellipse"
    with pytest.raises(ConfigError, match="rectangle_barrier"):
        _params(_args(tmp_path, '[cbf]\nrectangle_barrier = "ellipse"\n'))
