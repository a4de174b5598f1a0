"""Validation that means it: NaN and inf never pass a bound, times fit int64 nanoseconds, enums are strict and
a solver the estimator is not is refused, not silently overridden."""
from __future__ import annotations

import pytest
from conftest import scenario_path

from graphfuse import registry
from graphfuse.config import ConfigError
from graphfuse.errors import GraphfuseError
from graphfuse.sim import load_scenario


@pytest.mark.parametrize("override, key", [
    ({"rover": {"wheel_base": float("nan")}}, "rover.wheel_base"),
    ({"sensors": {"imu": {"gyro_noise_density": float("inf")}}}, "sensors.imu.gyro_noise_density"),
    ({"sensors": {"imu": {"gyro_bias": [0.0, float("nan"), 0.0]}}}, "sensors.imu.gyro_bias"),
])
def test_scenario_non_finite_numbers_are_errors_naming_the_key(override, key):
    with pytest.raises(ConfigError, match=f"{key}: expected finite|{key}: expected a finite number"):
        load_scenario(scenario_path("straight_turn_straight"), overrides=override)


def test_scenario_start_time_must_fit_int64_nanoseconds():
    with pytest.raises(ConfigError, match=r"start_time: expected a value <= 4000000000"):
        load_scenario(scenario_path("straight_turn_straight"), overrides={"start_time": 1e10})


def test_smoother_toml_nan_and_unknown_solver(tmp_path):
    est = registry.get("smoother")
    bad = tmp_path / "nan.toml"
    bad.write_text("[wheel]\ncovariance_scale = nan\n")
    with pytest.raises(ConfigError, match=r"nan.toml: wheel.covariance_scale: expected a finite number, found float nan"):
        est.load_config(str(bad))
    gauss = tmp_path / "gauss.toml"
    gauss.write_text('[solver]\nkind = "gauss"\n')
    with pytest.raises(ConfigError, match=r"solver.kind: expected one of 'isam2', 'fixed_lag', 'batch', found str 'gauss'"):
        est.load_config(str(gauss))
    other = tmp_path / "batch.toml"
    other.write_text('[solver]\nkind = "batch"\n')
    with pytest.raises(GraphfuseError, match=r"the estimator 'smoother' is the isam2 solver, found 'batch'"):
        est.load_config(str(other))
    assert registry.get("smoother-batch").load_config(str(other))["solver"]["kind"] == "batch"
