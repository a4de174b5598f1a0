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
    del rec.topics["/map"]                 # the map comes from a map server's file, as on most robots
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


@pytest.mark.parametrize("name", ["smoother", "smoother-scan"])
def test_the_smoothers_find_the_bags_topics_and_a_slow_laser_off_the_keyframe_grid(user_bag, tmp_path, capsys, name):
    """Before: smoother-scan on a 5 Hz laser 31 ms off the 10 Hz keyframe grid used 0 scan factors (beyond the
    20 ms max_offset) and said nothing. Now each keyframe takes the nearest scan within half a keyframe interval,
    and matches chain from the last keyframe that has a scan."""
    out = tmp_path / "est"
    assert main(["estimate", name, str(user_bag), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "using odom topic /odom" in err and "using imu topic /imu" in err
    log = EstimateLog.load(out.parent / (out.name + ".npz"))
    assert len(log.states) > 300 and np.all(np.isfinite(log.states.pose))
    if name == "smoother-scan":
        assert "using scan topic /scan" in err
        assert log.meta["scan"]["factors"] > 100, log.meta["scan"]
        assert "gave no scan factor" not in err


def test_amcl_takes_its_map_from_the_command_line_and_the_bags_topics_and_frames(user_bag, tmp_path, capsys):
    """Before: amcl said 'give one with the option map=<map.yaml>' but the CLI had no way to pass it."""
    from baselines.amcl import OccupancyMap
    assert main(["estimate", "amcl", str(user_bag), "-o", str(tmp_path / "none")]) == 2
    assert "--set map=<map.yaml>" in capsys.readouterr().err
    omap = OccupancyMap.from_scenario(load_scenario(scenario_path("straight_turn_straight")))
    map_yaml = omap.save_yaml(tmp_path / "map.yaml")
    out = tmp_path / "est"
    assert main(["estimate", "amcl", str(user_bag), "--set", f"map={map_yaml}", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "odometry /odom, laser /scan; frames odom -> base_footprint" in err
    log = EstimateLog.load(out.parent / (out.name + ".npz"))
    assert len(log.states) > 100 and np.all(np.isfinite(log.states.pose)) and log.base_frame == "base_footprint"


def test_outputs_are_named_like_ros2_and_a_single_mcap_is_read_back(user_bag, tmp_path, capsys):
    """Before: `-o out.mcap` made a folder holding out.mcap.mcap. Now `-o NAME` writes NAME/NAME_0.mcap (as
    `ros2 bag record -o` does) and `-o FILE.mcap` one MCAP file, which info, check and compare read."""
    assert main(["estimate", "ekf", str(user_bag), "-o", str(tmp_path / "run1")]) == 0
    assert sorted(p.name for p in (tmp_path / "run1").iterdir()) == ["metadata.yaml", "run1_0.mcap"]
    assert main(["estimate", "ekf", str(user_bag), "-o", str(tmp_path / "run2.mcap")]) == 0
    single = tmp_path / "run2.mcap"
    assert single.is_file() and (tmp_path / "run2.npz").is_file()
    assert main(["estimate", "ekf", str(user_bag), "-o", str(single)]) == 0       # an earlier output: replaced
    capsys.readouterr()
    assert main(["info", str(single)]) == 0
    assert "/odometry/filtered" in capsys.readouterr().out
    main(["check", str(single)])                  # its verdict is about an estimate bag; it must read it
    assert "1733 messages, 50.0 Hz" in capsys.readouterr().out
    assert main(["compare", str(tmp_path / "run1.npz"), str(tmp_path / "run2.npz"), "-o", str(tmp_path / "c.png")]) == 0
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("name", ["ekf", "smoother", "amcl"])
def test_the_estimators_feed_the_progress_bar_of_a_terminal(name):
    """`estimate` shows a bar while the estimator runs (in a terminal; the loops only call progress.tick)."""
    import io

    from graphfuse import progress, registry

    class Terminal(io.StringIO):
        def isatty(self):
            return True
    rec = simulate(load_scenario(scenario_path("straight_turn_straight")))
    screen = Terminal()
    bar = progress.Progress(name, 1, stream=screen, min_interval=0.0)
    with progress.reporting(bar):
        registry.run_estimator(name, rec, registry.get(name).load_config(None))
    shown = screen.getvalue()
    assert "%" in shown and f"\r{name} [" in shown
    assert progress._current is None                   # the bar is the command's only while it runs
