"""Parameter validation and the filter's defined behaviour on bad input or infeasibility."""

from __future__ import annotations

import numpy as np
import pytest

from companion.cbf import CBFFilter, FilterStatus
from companion.errors import ConfigError
from companion.params import CBFParams, CoreParams


def test_params_defaults_are_the_papers() -> None:
    p = CoreParams()
    assert p.teleop.dead_zone_m == 0.01 and p.teleop.gain_m_per_mps == 0.02
    assert p.teleop.yaw_rate == 0.038 and p.force.max_force_n == 3.3 and p.force.prf_d0_m == 0.5
    assert p.force.prf_gain == 3.3
    assert p.cbf.margin_m == 0.1  # not the paper's: a robustness margin, see CBFParams


@pytest.mark.parametrize(
    ("data", "words"),
    [
        ({"cbf": {"pp": 1.0}}, "params.cbf.pp: unknown key"),
        ({"colour": {}}, "params.colour: unknown key"),
        ({"cbf": {"p": -1.0}}, "params.cbf.p: must be > 0"),
        ({"force": {"k_f": float("nan")}}, "params.force.k_f: must be a finite number"),
        ({"teleop": {"horizon_s": 0}}, "params.teleop.horizon_s: must be > 0"),
        ({"teleop": "fast"}, "params.teleop: must be a table"),
        ({"vehicle_radius_m": "x"}, "vehicle_radius_m: must be a finite number"),
    ],
)
def test_bad_params_name_the_key(data, words) -> None:
    with pytest.raises(ConfigError) as info:
        CoreParams.from_mapping(data)
    assert words in str(info.value)


def test_params_from_mapping_and_updates() -> None:
    p = CoreParams.from_mapping({"cbf": {"p": 3.0}, "force": {"k_f": 0.5}, "vehicle_radius_m": 0.3})
    assert p.cbf.p == 3.0 and p.force.k_f == 0.5 and p.vehicle_radius_m == 0.3
    q = p.with_updates(cbf={"margin_m": 0.05})
    assert q.cbf.p == 3.0 and q.cbf.margin_m == 0.05


@pytest.mark.parametrize(
    ("position", "velocity", "u_ref"),
    [
        ([np.nan, 1.0], [0.0, 0.0], [0.0, 0.0]),
        ([1.0, 1.0], [np.inf, 0.0], [0.0, 0.0]),
        ([1.0, 1.0], [0.0, 0.0], [0.0, -np.inf]),
        ([1.0], [0.0, 0.0], [0.0, 0.0]),
        ("garbage", [0.0, 0.0], [0.0, 0.0]),
        ([[1.0, 2.0]], [0.0, 0.0], [0.0, 0.0]),
    ],
)
def test_bad_input_gives_a_braking_fallback_never_nan_or_exception(hallway, position, velocity, u_ref) -> None:
    f = CBFFilter(hallway)
    result = f.solve(position, velocity, u_ref)  # type: ignore[arg-type]
    assert result.status is FilterStatus.FALLBACK
    assert np.all(np.isfinite(result.u)) and np.all(np.isfinite(result.u_ref))
    assert result.detail


def test_fallback_brakes_against_the_velocity(hallway) -> None:
    f = CBFFilter(hallway, CBFParams(p=2.0))
    result = f.solve(np.array([np.nan, 1.0]), np.array([1.0, -0.5]), np.zeros(2))
    assert result.u == pytest.approx([-2.0, 1.0])


def test_infeasible_with_acceleration_limits_returns_least_violating_command(hallway) -> None:
    # 3 m/s at the west wall from 0.6 m with |u| <= 1 m/s^2: no admissible u satisfies the CBF row.
    f = CBFFilter(hallway, CBFParams(accel_limit=1.0, margin_m=0.0))
    result = f.solve(np.array([5.0, 0.6]), np.array([0.0, -3.0]), np.array([0.0, -5.0]))
    assert result.status is FilterStatus.RELAXED
    assert result.slack > 0.0
    assert result.u == pytest.approx([0.0, 1.0], abs=1e-6)  # full braking, east
    assert not result.status.safe


def test_result_reports_barriers_and_active_constraints(hallway) -> None:
    f = CBFFilter(hallway, CBFParams(margin_m=0.0))
    result = f.solve(np.array([5.0, 0.5]), np.array([0.0, -0.5]), np.array([0.0, -10.0]))
    assert result.status is FilterStatus.OPTIMAL
    assert [f.names[i] for i in result.active] == ["wall:boundary.east_min"]
    assert len(result.barriers) == len(f.barriers)  # small map: all evaluated
    assert result.min_barrier == pytest.approx(0.25)
    assert result.solve_time_s > 0.0
