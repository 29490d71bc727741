"""TelemetryConfig: the [telemetry] TOML table and the --rerun options, validated."""

from __future__ import annotations

import tomllib

import pytest

from companion.errors import ConfigError
from companion.telemetry import TelemetryConfig


def test_defaults_are_valid_and_rerun_off() -> None:
    cfg = TelemetryConfig()
    assert cfg.rate_hz == 50.0
    assert cfg.flight_log_rate_hz == 20.0
    assert not cfg.rerun_enabled


def test_toml_table_round_trip() -> None:
    text = """
    [telemetry]
    rate_hz = 25
    queue_size = 100
    connect = ["rerun+http://192.168.1.20:9876/proxy"]
    serve = true
    serve_grpc_port = 9877
    serve_web_port = 9091
    save = "flights/{time}.rrd"
    viewer_memory_limit = "2GB"
    server_memory_limit = "25%"
    flight_log = "flights/{time}.csv"
    """
    cfg = TelemetryConfig.from_mapping(tomllib.loads(text)["telemetry"])
    assert cfg.rate_hz == 25.0 and isinstance(cfg.rate_hz, float)
    assert cfg.connect == ("rerun+http://192.168.1.20:9876/proxy",)
    assert cfg.serve and cfg.rerun_enabled
    assert cfg.server_memory_limit == "25%"
    assert TelemetryConfig.from_mapping({"writer_cpus": [1, 2]}).writer_cpus == (1, 2)


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"rate_hz": 0}, "telemetry.rate_hz"),
        ({"rate_hz": "fast"}, "telemetry.rate_hz"),
        ({"rate_hz": float("nan")}, "telemetry.rate_hz"),
        ({"queue_size": 0}, "telemetry.queue_size"),
        ({"queue_size": 2.5}, "telemetry.queue_size"),
        ({"spawn": "yes"}, "telemetry.spawn"),
        ({"spawn_port": 70000}, "telemetry.spawn_port"),
        ({"connect": ["http://host:9876"]}, "telemetry.connect"),
        ({"connect": 5}, "telemetry.connect"),
        ({"connect": ["rerun+http://a:1/proxy", "rerun+http://a:1/proxy"]}, "telemetry.connect"),
        ({"viewer_memory_limit": "lots"}, "telemetry.viewer_memory_limit"),
        ({"server_memory_limit": 512}, "telemetry.server_memory_limit"),
        ({"serve": True, "serve_grpc_port": 9000, "serve_web_port": 9000}, "telemetry.serve_web_port"),
        ({"serve": True, "spawn": True, "serve_grpc_port": 9000, "spawn_port": 9000}, "telemetry.spawn_port"),
        ({"flight_log_rate_hz": -1.0}, "telemetry.flight_log_rate_hz"),
        ({"flush_timeout_s": -1.0}, "telemetry.flush_timeout_s"),
        ({"save": 3}, "telemetry.save"),
        ({"application_id": ""}, "telemetry.application_id"),
        ({"writer_nice": 25}, "telemetry.writer_nice"),
        ({"writer_cpus": "0"}, "telemetry.writer_cpus"),
        ({"writer_cpus": [-1]}, "telemetry.writer_cpus"),
    ],
)
def test_invalid_values_name_the_key(table: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        TelemetryConfig.from_mapping(table)


def test_unknown_keys_are_named() -> None:
    with pytest.raises(ConfigError, match=r"unknown key.*rate_hzz.*sinks"):
        TelemetryConfig.from_mapping({"rate_hzz": 10, "sinks": []})
    with pytest.raises(ConfigError, match="must be a table"):
        TelemetryConfig.from_mapping([1, 2])  # type: ignore[arg-type]


def test_rerun_args_combine_several_sinks() -> None:
    cfg = TelemetryConfig().with_rerun_args(
        [["spawn"], ["connect", "rerun+http://10.0.0.2:9876/proxy"], ["serve"], ["save", "a.rrd"]]
    )
    assert cfg.spawn and cfg.serve and cfg.save == "a.rrd"
    assert cfg.connect == ("rerun+http://10.0.0.2:9876/proxy",)
    assert TelemetryConfig().with_rerun_args([["connect"]]).connect == ("rerun+http://127.0.0.1:9876/proxy",)
    off = cfg.with_rerun_args([["off"]])
    assert not off.rerun_enabled


@pytest.mark.parametrize("spec", [["save"], ["spawn", "x"], ["bogus"], ["connect", "not-a-url"]])
def test_bad_rerun_args(spec: list[str]) -> None:
    with pytest.raises(ConfigError):
        TelemetryConfig().with_rerun_args([spec])
