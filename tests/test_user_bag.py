"""A user's own bag, first try: no config, topics and frames named as the user's robot names them (issue 14).

The bag is a simulated one renamed as a TurtleBot-like driver would publish it: /odom (odom -> base_footprint),
/imu (imu_link), a 5 Hz /scan 31 ms off the 10 Hz keyframe grid, and a static tree rooted at base_footprint."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse.cli import main
from graphfuse.estimate_log import EstimateLog
from graphfuse.io.bag import write_bag
from graphfuse.recording import Recording
from graphfuse.sim import load_scenario, simulate

RENAME = {"/wheel/odom": "/odom", "/imu/data": "/imu", "/scan": "/scan"}


def renamed(rec: Recording) -> Recording:
    out = Recording({}, dict(rec.metadata), list(rec.unused))
    for name, t in rec.topics.items():
        t = t.copy()
        if name == "/scan":                 # 5 Hz, 31 ms late against a 10 Hz keyframe grid
            keep = np.arange(len(t)) % 2 == 0
            t = t.select(keep)
            t.stamp = t.stamp + 31_000_000
            t.recv = t.recv + 31_000_000
        if name == "/wheel/odom":
            t.data["child_frame_id"] = np.array(["base_footprint"] * len(t))
        if name == "/tf_static":
            t.frame_id = np.array(["base_footprint" if f == "base_link" else f for f in t.frame_id.tolist()])
        t.name = RENAME.get(name, name)
        out.topics[t.name] = t
    return out


@pytest.fixture(scope="module")
def user_bag(tmp_path_factory):
    rec = renamed(simulate(load_scenario(scenario_path("straight_turn_straight"))))
    path = tmp_path_factory.mktemp("user") / "my_robot"
    write_bag(rec.split_truth()[0], path)
    return path


@pytest.mark.parametrize("name", ["ekf", "ekf+bias"])
def test_the_ekf_finds_the_bags_topics_and_frames_without_a_config(user_bag, tmp_path, capsys, name):
    """Before: without a config the EKF fell back to the simulator's topic names, fused nothing, and exited 0."""
    out = tmp_path / "est"
    assert main(["estimate", name, str(user_bag), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "odom0 /odom, imu0 /imu; frames odom -> base_footprint" in err
    log = EstimateLog.load(out.parent / (out.name + ".npz"))
    assert len(log.states) > 1000 and np.all(np.isfinite(log.states.pose))
    assert log.base_frame == "base_footprint"
    assert {"/odom", "/imu"} <= set(log.innovations.sensor.tolist())


def test_exit_codes_say_what_a_script_can_act_on(user_bag, tmp_path, capsys):
    """0 ok; 2 bad input or usage; 3 ran but no usable estimate (no state, or a sensor
    the config names is absent). Before: every run that did not crash exited 0, an empty estimate included."""
    from graphfuse.io.bag import read_bag
    assert main(["estimate", "ekf", str(user_bag), "-o", str(tmp_path / "a")]) == 0
    capsys.readouterr()
    assert main(["estimate", "ekf", str(user_bag), "-o", str(tmp_path / "c"), "--set", "no_such_option=1"]) == 2
    assert "unknown option 'no_such_option'" in capsys.readouterr().err
    # no usable sensor: only the laser and the static tree
    rec = read_bag(user_bag)
    bare = Recording({k: v for k, v in rec.topics.items() if k in ("/scan", "/tf_static")}, {}, [])
    write_bag(bare, tmp_path / "laser_only")
    assert main(["estimate", "ekf", str(tmp_path / "laser_only"), "-o", str(tmp_path / "d")]) == 3
    err = capsys.readouterr().err
    assert "produced no state" in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()
    # a config naming a sensor the bag lacks: the estimate is written without it, and the exit says so
    cfg = tmp_path / "rl.yaml"
    text = (scenario_path("straight_turn_straight").parents[1] / "baselines" / "ekf" / "configs" /
            "sim_rover.yaml").read_text()
    text = text.replace("imu0: /imu/data", "imu0: /imu").replace("base_link_frame: base_link",
                                                                 "base_link_frame: base_footprint")
    cfg.write_text(text)                                    # odom0 stays /wheel/odom: absent from this bag
    assert main(["estimate", "ekf", str(user_bag), "--config", str(cfg), "-o", str(tmp_path / "e")]) == 3
    err = capsys.readouterr().err
    assert "the config names odom0 (/wheel/odom), not in" in err and (tmp_path / "e").exists()


def test_warnings_are_shown_grouped_by_source_not_only_counted(user_bag, tmp_path, capsys):
    """Before: 'smoother: ... 1 warnings' hid what the warning said. Now the first messages of each kind print;
    with --strict a run that warned exits 1."""
    rec = renamed(simulate(load_scenario(scenario_path("straight_turn_straight"))))
    imu = rec["/imu"]
    gap = (imu.t > imu.t[0] + 30) & (imu.t < imu.t[0] + 33)          # a 3 s IMU dropout
    rec.topics["/imu"] = imu.select(~gap)
    write_bag(rec.split_truth()[0], tmp_path / "gap")
    assert main(["estimate", "smoother", str(tmp_path / "gap"), "-o", str(tmp_path / "s")]) == 0
    err = capsys.readouterr().err
    assert "smoother: WARN /imu:" in err and "imu data missing from t=" in err
    assert main(["estimate", "smoother", str(tmp_path / "gap"), "-o", str(tmp_path / "s"), "--strict"]) == 1
