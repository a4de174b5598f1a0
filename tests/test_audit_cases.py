"""The failures the bad-input audit (audit/bad_input.py) found after the issue-12 work, each as a test: before, a
traceback, a hang or a lost file; now a one-line error or a diagnostic naming what and where."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse import reasons, registry
from graphfuse.cli import main
from graphfuse.config import ConfigError
from graphfuse.io.bag import write_bag
from graphfuse.sim import load_scenario


def _text(log):
    return "\n".join(log.diagnostics.message)


def test_a_non_psd_twist_covariance_in_every_message_is_set_aside_by_the_ekf(short):
    """Before: ValueError: math domain error (the square root of a negative NIS)."""
    rec = short.copy()
    cov = rec["/wheel/odom"]["twist_covariance"].copy()
    cov[:, 0, 1] = cov[:, 1, 0] = 10.0 * np.sqrt(cov[:, 0, 0] * cov[:, 1, 1])   # |correlation| 10: not PSD
    rec["/wheel/odom"].data["twist_covariance"] = cov
    log = registry.run_estimator("ekf", rec, registry.get("ekf").load_config(None))
    assert f"/wheel/odom: message 0 skipped: {reasons.NOT_PSD}" in _text(log)
    assert len(log.states) > 100 and np.all(np.isfinite(log.states.pose))


@pytest.mark.parametrize("value", [np.nan, np.inf])
def test_a_non_finite_twist_covariance_in_every_message_leaves_the_smoother_the_twist(short, value):
    """Before: every wheel message dropped, then IndexError in the first keyframe. Now the covariance is set
    aside and the twist fused with the default sigmas, as for a non-PSD one."""
    rec = short.copy()
    cov = rec["/wheel/odom"]["twist_covariance"].copy()
    cov[:, 1, 1] = value
    rec["/wheel/odom"].data["twist_covariance"] = cov
    log = registry.run_estimator("smoother", rec, registry.get("smoother").load_config(None))
    assert f"{reasons.NONFINITE} in the twist covariance (first: message 0)" in _text(log)
    assert len(log.states) > 100 and np.all(np.isfinite(log.states.pose))


@pytest.mark.parametrize("name", ["ekf", "smoother"])
def test_one_stamp_from_a_jumped_clock_is_dropped_not_waited_for(short, name):
    """Before: one odometry stamp 1e6 s in the future hung the smoother (a keyframe grid to that time) and made
    the EKF allocate 84 GiB. Now the message is dropped, named, and the checker says the same."""
    from graphfuse.contracts import check_recording
    rec = short.copy()
    t = rec["/wheel/odom"]
    stamp = t.stamp.copy()
    stamp[600] += 10**15
    t.stamp = stamp
    log = registry.run_estimator(name, rec, registry.get(name).load_config(None))
    assert reasons.CLOCK_JUMP in _text(log) and "message 600" in _text(log)
    assert reasons.STAMP_BACKWARDS not in _text(log)           # the ones after it are not "backwards"
    assert len(log.states) > 100 and np.all(np.isfinite(log.states.pose))
    found = [f for f in check_recording(rec).findings if f.code == "clock-jump"]
    assert found and "first: message 600" in found[0].message


@pytest.mark.parametrize("walls", [[[np.nan] * 4], [[1e30, 1e30, -1e30, -1e30]]])
def test_world_coordinates_must_be_finite_and_inside_the_world(walls):
    """Before: a NaN or 1e30 wall reached the map rasteriser: ValueError: negative dimensions."""
    with pytest.raises(ConfigError, match=r"world.walls\[0\]: expected \[x1, y1, x2, y2\], finite and within"):
        load_scenario(scenario_path("straight_turn_straight"), overrides={"world": {"walls": walls}})


def test_a_route_too_long_to_simulate_is_refused_naming_the_key():
    """Before: distance = 1e18 gave 'Maximum allowed size exceeded' from numpy."""
    sc = load_scenario(scenario_path("straight_turn_straight"))
    seg = [dict(s) for s in sc["route"]["segment"]]
    seg[0]["distance"] = 1e18
    with pytest.raises(ConfigError, match=r"distance: expected a value <= 100000"):
        load_scenario(scenario_path("straight_turn_straight"), overrides={"route": {"segment": seg}})
    with pytest.raises(ConfigError, match=r"route: about .* s of driving, more than 7200 s"):
        load_scenario(scenario_path("straight_turn_straight"), overrides={"route": {"repeat": 1000}})


def test_estimate_never_replaces_a_users_npz_or_loses_the_bag_to_it(short, tmp_path, capsys):
    """Before: -o out.mcap replaced the user's own out.npz; -o result.npz wrote the log over the bag."""
    bag = tmp_path / "in"
    write_bag(short, bag)
    mine = tmp_path / "out.npz"
    mine.write_bytes(b"my own array")
    assert main(["estimate", "ekf", str(bag), "-o", str(tmp_path / "out.mcap")]) == 2
    assert "out.npz: exists and is not an earlier output" in capsys.readouterr().err
    assert mine.read_bytes() == b"my own array"
    assert main(["estimate", "ekf", str(bag), "-o", str(tmp_path / "result.npz")]) == 2
    assert "its log goes beside it as .npz" in capsys.readouterr().err and not (tmp_path / "result.npz").exists()
    assert main(["estimate", "ekf", str(bag), "-o", str(tmp_path / "run")]) == 0      # an earlier log: replaced
    assert main(["estimate", "ekf", str(bag), "-o", str(tmp_path / "run")]) == 0


def test_check_reports_an_absurd_odometry_position(short):
    """Before: an odometry x of 1e30 in one message left `check` with the clean bag's findings."""
    from graphfuse.contracts import check_recording
    rec = short.copy()
    pos = rec["/wheel/odom"]["position"].copy()
    pos[600, 0] = 1e30
    rec["/wheel/odom"].data["position"] = pos
    found = [f.message for f in check_recording(rec).findings if f.code == "physical-limits"]
    assert any("position beyond the physical limit 1e+06 m (first: message 600" in m for m in found), found


@pytest.mark.parametrize("kind", ["ranges-nan", "angle-increment-zero"])
def test_a_laser_without_usable_beams_is_named_by_check_and_amcl(short, kind):
    """Before: all-NaN ranges or a zero angle_increment passed `check` as clean, and AMCL ended 3.7 m off in
    silence (a zero increment gave every beam the same bearing)."""
    from graphfuse.contracts import check_recording
    rec = short.copy()
    scan = rec["/scan"]
    if kind == "ranges-nan":
        scan.data["ranges"] = np.full_like(scan["ranges"], np.nan)
    else:
        scan.data["angle_increment"] = np.zeros_like(scan["angle_increment"])
    codes = {f.code: f for f in check_recording(rec).findings if f.level == "error"}
    assert "scan-no-beams" in codes or "scan-geometry" in codes, sorted(codes)
    log = registry.run_estimator("amcl", rec, registry.get("amcl").load_config(None))
    assert "scan has no usable beam" in _text(log)
