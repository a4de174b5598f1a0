"""Scenario validation: every error names the file, the key, what was expected and what was found."""
from __future__ import annotations

import pytest
from conftest import SCENARIOS, scenario_path

from graphfuse.config import ConfigError
from graphfuse.sim import load_scenario
from graphfuse.sim.route import build_segments, route_duration


def write(tmp_path, text):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    return p


BASE = 'name = "t"\n[[route.segment]]\nkind = "straight"\ndistance = 1.0\n'


@pytest.mark.parametrize("text, key, expected, found", [
    (BASE + "[rover]\nwheel_bse = 0.5\n", "rover: unknown key 'wheel_bse'", "known keys", "wheel_base"),
    (BASE + "[rover]\nwheel_base = \"wide\"\n", "rover.wheel_base", "expected a number", "found str 'wide'"),
    (BASE + "[rover]\nwheel_base = -1.0\n", "rover.wheel_base", "expected a value >= 0.05", "found float -1.0"),
    (BASE + "[sensors.imu]\ngyro_bias = [0.0, 0.01]\n", "sensors.imu.gyro_bias", "expected a list of 3 numbers", "found list"),
    (BASE + "[sensors.imu]\nrate = 333.0\n", "sensors.imu.rate", "divides physics.rate", "found 333"),
    ('name = "t"\n[[route.segment]]\nkind = "jump"\n', "route.segment[0].kind", "one of 'hold'", "found str 'jump'"),
    ('name = "t"\n[[route.segment]]\nkind = "turn"\n', "route.segment[0].angle_deg", "non-zero", "found 0"),
    ("seed = 1.5\n" + BASE, "seed", "expected an integer", "found float 1.5"),
    ('[[route.segment]]\nkind = "hold"\nduration = 1.0\n', "name", "required key is missing", ""),
])
def test_validation_errors_name_file_key_expected_found(tmp_path, text, key, expected, found):
    with pytest.raises(ConfigError) as e:
        load_scenario(write(tmp_path, text))
    msg = str(e.value)
    assert "bad.toml" in msg and key in msg and expected in msg and found in msg, msg


def test_not_toml_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        load_scenario(write(tmp_path, "name = \n"))


def test_shipped_scenarios_are_valid_and_as_specified():
    names = sorted(p.stem for p in SCENARIOS.glob("*.toml") if not p.stem.startswith("study"))
    assert {"straight_turn_straight", "loop", "long_run"} <= set(names)
    sts = load_scenario(scenario_path("straight_turn_straight"))
    assert sts["route"]["initial_hold"] == 5.0
    assert [s["kind"] for s in sts["route"]["segment"]] == ["straight", "turn", "straight"]
    assert sts["sensors"]["imu"]["gyro_bias"] == [0.0, 0.0, 0.01]
    loop = load_scenario(scenario_path("loop"))
    assert loop["route"]["repeat"] == 3
    total = sum(s["angle_deg"] for s in loop["route"]["segment"])
    assert total == 360.0                                    # a closed lap
    long_run = load_scenario(scenario_path("long_run"))
    assert route_duration(build_segments(long_run["route"])) >= 300.0
