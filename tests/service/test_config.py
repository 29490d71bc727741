"""Service config: validation names the key; precedence CLI > env > /etc > defaults."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.controller import CommandMode
from companion.errors import ConfigError
from companion.feedback import Condition
from companion.service.config import ENV_VAR, ServiceConfig, load_config

ROOT = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_example_config_in_systemd_loads() -> None:
    cfg = load_config(ROOT / "systemd" / "config.example.toml")
    assert cfg.control.condition is Condition.CBF and cfg.control.mode is CommandMode.FEEDBACK
    assert cfg.device["backend"] == "touch"
    assert cfg.params.cbf.margin_m == ServiceConfig().params.cbf.margin_m == 0.1  # the example agrees


def test_precedence(tmp_path: Path) -> None:
    a = write(tmp_path, 'map = "pillar_room"', "a.toml")
    b = write(tmp_path, '[control]\nmode = "both"', "b.toml")
    assert load_config(a, environ={ENV_VAR: str(b)}).map == "pillar_room"  # flag beats env
    from_env = load_config(None, environ={ENV_VAR: str(b)})
    assert from_env.control.mode is CommandMode.BOTH and from_env.source == str(b)
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml", environ={})
    with pytest.raises(ConfigError, match=ENV_VAR):
        load_config(None, environ={ENV_VAR: str(tmp_path / "missing.toml")})


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("colour = 1", "colour: unknown key"),
        ("[control]\nrate = 5", "control.rate: unknown key"),
        ('[control]\ncondition = "XYZ"', "control.condition: must be N, PRF or CBF"),
        ('[control]\nmode = "fly"', "control.mode: must be feedback, filter or both"),
        ("[control]\nservo_rate_hz = 10", "control.servo_rate_hz: must be >= 100"),
        ("[control]\nauto_engage = 1", "control.auto_engage: must be true or false"),
        ('[vehicle]\nurl = "http://x"', "vehicle.url: unsupported connection URL"),
        ("[safety]\nstall_s = 1.0", "safety.stall_s: must be <= 0.25"),
        ("[safety]\nlink_timeout_s = -1", "safety.link_timeout_s: must be > 0"),
        ("[params.cbf]\np = 0", "params.cbf.p: must be > 0"),
        ("[params.cbf]\nq = 0", "params.cbf.q: unknown key"),
        ("[device]\nport = 3", "device: must be a table with backend"),
        ("map = 3", "map: must be a map name or path"),
        ('[placement]\nmode = "gps"', "placement.mode: must be start-pose, local or geodetic"),
        ('[placement]\nmode = "geodetic"', "placement: mode geodetic needs latitude_deg and longitude_deg"),
        ("[placement]\nlatitude_deg = 95.0", "placement.latitude_deg: must be in (-90, 90)"),
        ("[estimator]\nk_sigma = -1", "estimator.k_sigma: must be > 0"),
        ("[estimator]\nsigma = 1", "estimator.sigma: unknown key"),
        ("[vehicle]\noffboard_loss_timeout_s = 3.0", "vehicle.offboard_loss_timeout_s: must be in [0.1, 1.0]"),
        ("[vehicle]\nset_failsafe_params = 1", "vehicle.set_failsafe_params: must be true or false"),
        ("[safety]\nhang_exit_s = 0.5", "safety.hang_exit_s: must be 0 (off) or >= 1 s"),
        ("control = = 1", "not valid TOML"),
    ],
)
def test_bad_config_names_file_and_key(tmp_path: Path, text: str, words: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_config(path, environ={})
    assert words in str(info.value)
    assert str(path) in str(info.value)


def test_defaults_without_any_file() -> None:
    cfg = ServiceConfig()
    assert cfg.control.servo_rate_hz == 1000.0 and cfg.control.setpoint_rate_hz == 50.0
    assert cfg.vehicle.url == "udpin://0.0.0.0:14540"  # where PX4 SITL sends its offboard link
    assert cfg.placement.mode.value == "start-pose" and cfg.safety.hold_timeout_s == 2.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[sensors]\nmode = "lidar"', "sensors.mode: must be one of map | sensors | map+sensors"),
        ('[sensors]\nunknown = "maybe"', "sensors.unknown: must be blocked | free"),
        ("[sensors]\nstale_s = 0", "sensors.stale_s: must be > 0"),
        ("[sensors]\nkeep_s = nan", "sensors.keep_s: must be a finite number"),
        ("[sensors]\nmax_discs = 0", "sensors.max_discs: must be an integer in 1..100000"),
        ("[sensors]\nrange = 3", "sensors.range: unknown key"),
    ],
)
def test_sensors_table_is_validated(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("|", r"\|").replace("+", r"\+")):
        load_config(write(tmp_path, text), environ={})


def test_sensors_modes() -> None:
    from companion.service.config import SensorsConfig

    assert not SensorsConfig().uses_sensors and SensorsConfig().uses_map  # the default: the map alone
    assert SensorsConfig(mode="sensors").uses_sensors and not SensorsConfig(mode="sensors").uses_map
    both = SensorsConfig(mode="map+sensors")
    assert both.uses_sensors and both.uses_map
    cfg = load_config(ROOT / "systemd" / "config.example.toml")
    assert cfg.sensors.mode == "map" and cfg.sensors.unknown == "blocked"
