"""`graphfuse check --list` and CheckLimits: the rules declare their codes and thresholds, the listing shows them,
and the thresholds the rules apply really come from the CheckLimits they are given."""
from __future__ import annotations

from dataclasses import fields, replace

import pytest

from graphfuse import faults as F
from graphfuse.cli import main
from graphfuse.commands.check import format_rules
from graphfuse.contracts import LIMITS, RULES, CheckLimits, check_recording


def _listing(capsys, *extra) -> str:
    assert main(["check", "--list", *extra]) == 0
    return capsys.readouterr().out


def test_list_names_every_rule_code_and_limit(capsys):
    out = _listing(capsys)
    for r in RULES:
        assert r.name in out
        for code in r.codes:
            assert code in out, f"{code} ({r.name}) missing from check --list"
    for f in fields(CheckLimits):
        value = getattr(LIMITS, f.name)
        assert f"{f.name} = {value:g} {f.metadata['unit']}" in out
    assert "PHYSICAL.max_angular_rate = 35 rad/s" in out
    # In the order the checker runs them.
    positions = [out.index(f". {r.name}  [") for r in RULES]
    assert positions == sorted(positions)


def test_listing_reads_the_limits_instance(capsys):
    assert "stamp_lag_ms = 123 ms" in format_rules(RULES, replace(LIMITS, stamp_lag_ms=123.0))
    assert "gap_timeout_s = 0.2 s" in _listing(capsys, "--timeout", "0.2")


def test_every_rule_declares_real_limits_and_every_limit_is_used():
    names = {f.name for f in fields(CheckLimits)}
    used = set()
    for r in RULES:
        assert r.codes and r.measures, r.name
        assert set(r.limits) <= names, (r.name, set(r.limits) - names)
        used |= set(r.limits)
    assert used == names, f"limits no rule reads: {sorted(names - used)}"
    assert len({r.name for r in RULES}) == len(RULES)
    for f in fields(CheckLimits):
        assert f.metadata.get("unit") and f.metadata.get("why"), f.name


@pytest.mark.parametrize("faults", [[], ["imu-sign z"], ["time-offset imu=+0.100"], ["competing-tf"],
                                    ["covariance imu=-1:angular_velocity"], ["wheel-slip 10:12:1.5:0.2"]])
def test_every_code_found_is_declared(simulated, faults):
    declared = {c for r in RULES for c in r.codes}
    rec = F.apply_faults(simulated("straight_turn_straight"), faults)
    found = {f.code for f in check_recording(rec).findings}
    assert found <= declared, found - declared


def test_a_changed_limit_changes_the_verdict(simulated):
    # A 20 ms IMU stamp offset: a warning at the default limits (10 ms warn, 30 ms error), an error when the
    # error limit is below it, ok when both are above it.
    rec = F.apply_faults(simulated("straight_turn_straight"), ["time-offset imu=+0.020"])

    def level(limits: CheckLimits) -> str:
        (f,) = check_recording(rec, limits=limits).find("time-offset")
        return f.level

    assert level(LIMITS) == "warn"
    assert level(replace(LIMITS, time_offset_error_s=0.015)) == "error"
    assert level(replace(LIMITS, time_offset_warn_s=0.05, time_offset_error_s=0.1)) == "ok"


def test_the_options_override_the_limits(simulated):
    rec = simulated("straight_turn_straight")
    assert not check_recording(rec).find("units")
    slow = check_recording(rec, limits=replace(LIMITS, max_wheel_speed=0.1)).find("units")
    assert slow and "limit 0.1" in slow[0].message
    # max_wheel_speed= (the CLI's --max-speed) wins over the limits passed.
    assert not check_recording(rec, limits=replace(LIMITS, max_wheel_speed=0.1), max_wheel_speed=50).find("units")


def test_check_without_a_bag_says_so(capsys):
    assert main(["check"]) == 2
    assert "no bag to check" in capsys.readouterr().err
