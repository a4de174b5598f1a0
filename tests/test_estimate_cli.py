"""`graphfuse estimate` end to end on a simulated bag."""
from pathlib import Path

import numpy as np

from graphfuse.cli import main
from graphfuse.estimate_log import EstimateLog
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.sim import load_scenario, simulate

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "straight_turn_straight.toml"


def test_estimate_writes_bag_and_log(tmp_path, capsys):
    rec = simulate(load_scenario(SCENARIO), seed=2)
    del rec.topics["/scan"]                                   # not used by the EKF; keeps the test fast
    bag = tmp_path / "in.mcap"
    write_bag(rec, bag)
    out = tmp_path / "out" / "ekf.mcap"
    assert main(["estimate", "ekf", str(bag), "-o", str(out)]) == 0
    res = read_bag(out)
    odom, tf = res["/odometry/filtered"], res["/tf"]
    log = EstimateLog.load(out.with_suffix(".npz"))
    assert len(odom) == len(log.states) > 1000
    assert set(tf["child_frame_id"]) == {"base_link"} and set(tf.frame_id) == {"odom"}
    np.testing.assert_allclose(odom["position"], log.states.pose[:, :3])
    np.testing.assert_allclose(odom["pose_covariance"], log.states.pose_cov)
    assert log.innovations.K is not None and len(log.innovations) > 4000
    assert "/tf_static" in res


def test_estimate_warns_about_competing_tf_and_bad_static_tf(tmp_path, capsys):
    sc = load_scenario(SCENARIO, overrides={"sensors": {"wheel": {"publish_tf": True}}})
    rec = simulate(sc, seed=2)
    del rec.topics["/scan"]
    bag = tmp_path / "in.mcap"
    write_bag(rec, bag)
    assert main(["estimate", "ekf", str(bag), "-o", str(tmp_path / "o.mcap")]) == 0
    assert "already publishes /tf odom -> base_link" in capsys.readouterr().err
    assert main(["estimate", "ekf", str(bag), "--static-tf", "1 2 3", "-o", str(tmp_path / "p.mcap")]) == 2
    err = capsys.readouterr().err
    assert "expected 'X Y Z YAW PITCH ROLL PARENT CHILD'" in err and "Traceback" not in err


def test_output_never_destroys_the_input_or_a_foreign_folder(tmp_path, capsys):
    """`-o` equal to the input, an existing folder that is not an estimate bag, a symlink: refused with one line,
    nothing touched; a previous estimate bag is replaced; --force replaces a foreign folder."""
    rec = simulate(load_scenario(SCENARIO), seed=2)
    del rec.topics["/scan"]
    bag = tmp_path / "in.mcap"
    write_bag(rec, bag)
    before = sorted(p.name for p in bag.iterdir())
    assert main(["estimate", "ekf", str(bag), "-o", str(bag)]) == 2
    assert "is an input" in capsys.readouterr().err
    assert sorted(p.name for p in bag.iterdir()) == before
    mine = tmp_path / "photos"
    mine.mkdir()
    (mine / "holiday.jpg").write_bytes(b"\xff\xd8")
    assert main(["estimate", "ekf", str(bag), "-o", str(mine)]) == 2
    assert "not an earlier output" in capsys.readouterr().err
    assert (mine / "holiday.jpg").exists()
    link = tmp_path / "link.mcap"
    link.symlink_to(mine)
    assert main(["estimate", "ekf", str(bag), "-o", str(link)]) == 2
    assert "symbolic link" in capsys.readouterr().err
    out = tmp_path / "out.mcap"
    assert main(["estimate", "ekf", str(bag), "-o", str(out)]) == 0
    assert main(["estimate", "ekf", str(bag), "-o", str(out)]) == 0        # a previous estimate bag: replaced
    assert main(["estimate", "ekf", str(bag), "-o", str(mine), "--force"]) == 0


def test_bag_and_log_are_written_as_one_set(tmp_path, monkeypatch):
    """Ctrl-C while the outputs are written: the old bag and the old log stay together (before: a new bag
    beside the previous run's log)."""
    from graphfuse.estimate_log import EstimateLog as Log
    rec = simulate(load_scenario(SCENARIO), seed=2)
    del rec.topics["/scan"]
    bag = tmp_path / "in.mcap"
    write_bag(rec, bag)
    out = tmp_path / "out"                                  # a rosbag2 folder (out/out_0.mcap)
    assert main(["estimate", "ekf", str(bag), "-o", str(out)]) == 0
    old_log = (tmp_path / "out.npz").read_bytes()
    old_meta = (out / "metadata.yaml").read_bytes()

    def interrupted(self, path):
        raise KeyboardInterrupt
    monkeypatch.setattr(Log, "save", interrupted)         # the bag is staged, then Ctrl-C before the log
    assert main(["estimate", "ekf+bias", str(bag), "-o", str(out)]) == 130
    assert (tmp_path / "out.npz").read_bytes() == old_log and (out / "metadata.yaml").read_bytes() == old_meta
    assert not list(tmp_path.glob(".*.tmp"))


def test_no_usable_estimate_exits_3_and_writes_nothing(tmp_path, capsys):
    """A config whose sensors are all missing from the bag: nothing to estimate from. Exit 3 with one line naming
    the first error; no output (before: an empty output bag and exit 0)."""
    rec = simulate(load_scenario(SCENARIO), seed=2)
    del rec.topics["/scan"]
    bag = tmp_path / "in.mcap"
    write_bag(rec, bag)
    cfg = Path(__file__).resolve().parents[1] / "baselines" / "ekf" / "configs" / "sim_rover.yaml"
    (tmp_path / "none.yaml").write_text(cfg.read_text().replace("/wheel/odom", "/nope").replace("/imu/data", "/nope2"))
    out = tmp_path / "out.mcap"
    assert main(["estimate", "ekf", str(bag), "--config", str(tmp_path / "none.yaml"), "-o", str(out)]) == 3
    err = capsys.readouterr().err
    assert "produced no state" in err and "/nope is not in the input" in err
    assert not out.exists() and not (tmp_path / "out.npz").exists()


def test_simulate_and_fault_outputs_never_destroy(tmp_path, capsys):
    """`fault IN -o IN` and `simulate -o` onto a foreign folder are refused with one line; a bag is replaced."""
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "todo.txt").write_text("keep me")
    assert main(["simulate", str(SCENARIO), "-o", str(mine)]) == 2
    assert "not an earlier output" in capsys.readouterr().err and (mine / "todo.txt").exists()
    bag = tmp_path / "a.mcap"
    assert main(["simulate", str(SCENARIO), "-o", str(bag)]) == 0
    assert main(["simulate", str(SCENARIO), "-o", str(bag)]) == 0             # a bag: replaced
    before = sorted(p.name for p in bag.iterdir())
    assert main(["fault", str(bag), "-o", str(bag), "--time-offset", "imu=+0.1"]) == 2
    assert "is an input" in capsys.readouterr().err
    assert sorted(p.name for p in bag.iterdir()) == before
