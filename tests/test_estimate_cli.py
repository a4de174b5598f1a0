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
