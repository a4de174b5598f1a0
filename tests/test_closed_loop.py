"""Closed-loop missions (issue 16): the truth-driven run reaches every goal, the bag is deterministic byte for
byte, a drifting dead reckoning believes it arrived where it did not, collisions end the run, mission specs are
validated, faults are causal, and the closed-loop bag replays open loop."""
from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest
from _dead_reckoning import DEAD_RECKONING, DeadReckoningStream
from conftest import scenario_path

from graphfuse.config import ConfigError
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.registry import run_estimator
from graphfuse.sim import load_scenario
from graphfuse.sim.closed_loop import BELIEF_TOPIC, drive_mission
from graphfuse.transforms import quat_to_rpy

MISSIONS = ("loop_mission", "corridor_mission")


def folder_digest(folder) -> str:
    h = hashlib.sha256()
    for f in sorted(folder.rglob("*")):        # the same folder name each time: the file names are inside
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def goals_line(res) -> str:
    return "; ".join(f"goal {g.index}: believed {g.reached_by_belief} at {g.t_s}, true error "
                     f"{g.true_error_m if g.true_error_m is None else round(g.true_error_m, 3)}" for g in res.goals)


@pytest.mark.parametrize("name", MISSIONS)
def test_truth_driven_run_reaches_every_goal(name):
    rec, res = drive_mission(load_scenario(scenario_path(name)))
    assert res.success_rate == 1.0 and res.goals_reached == res.goals_total == 3, res.summary()
    assert res.ended == "goals" and not res.collision, res.summary()
    assert all(g.true_error_m <= res.tolerance_m for g in res.goals), goals_line(res)
    assert res.final_goal_error_m <= res.tolerance_m, res.summary()
    # the bag's truth ends where the result says, at rest
    truth = rec["/ground_truth/odom"]
    goal = res.goals[-1].goal
    end = truth["position"][-1]
    assert math.hypot(end[0] - goal[0], end[1] - goal[1]) == pytest.approx(res.final_goal_error_m, abs=0.02)
    assert abs(truth["linear"][-1, 0]) < 1e-9
    assert rec.metadata["navigation"]["goals_reached"] == 3 and rec.metadata["mode"] == "closed-loop"
    print(res.summary())


def test_same_seed_same_bag_byte_for_byte(tmp_path):
    sc = load_scenario(scenario_path("loop_mission"))
    digests = []
    for k in range(2):
        rec, _ = drive_mission(sc, seed=5, estimator_stream_factory=DeadReckoningStream,
                               faults=["outliers imu=2:0.5:7"])
        digests.append(folder_digest(write_bag(rec, tmp_path / f"run{k}" / "bag")))
    assert digests[0] == digests[1]
    other, _ = drive_mission(sc, seed=6, estimator_stream_factory=DeadReckoningStream)
    assert folder_digest(write_bag(other, tmp_path / "seed6" / "bag")) != digests[0]


def test_drifting_dead_reckoning_believes_it_arrived_where_it_did_not():
    """The same mission on wheel-only dead reckoning (yaw from the wheels) reaches its goals; with the yaw from a
    gyro with a 0.03 rad/s bias the believed pose drifts: every goal believed reached, few truly."""
    sc = load_scenario(scenario_path("loop_mission"), {"sensors": {"imu": {"gyro_bias": [0.0, 0.0, 0.03]}}})
    _, ref = drive_mission(sc)
    _, good = drive_mission(sc, estimator_stream_factory=lambda: DeadReckoningStream("wheel"))
    good = good.with_reference(ref)
    assert good.goals_reached == 3, f"wheel dead reckoning: {good.summary()}; {goals_line(good)}"
    assert good.time_ratio == pytest.approx(1.0, abs=0.1) and good.path_ratio == pytest.approx(1.0, abs=0.1), \
        good.summary()
    _, bad = drive_mission(sc, estimator_stream_factory=lambda: DeadReckoningStream("imu"))
    bad = bad.with_reference(ref)
    errors = [g.true_error_m for g in bad.goals]
    assert bad.goals_believed == 3 and bad.goals_reached <= 1, f"gyro-biased: {bad.summary()}; {goals_line(bad)}"
    assert errors[-1] > 1.0 and bad.final_goal_error_m > 1.0, f"{bad.summary()}; {goals_line(bad)}"
    assert all(g.believed_error_m <= 0.1 for g in bad.goals)
    print(good.summary(), "|", bad.summary(), "|", goals_line(bad))


def test_an_imu_sign_fault_is_applied_causally_and_recorded():
    sc = load_scenario(scenario_path("loop_mission"))
    rec, res = drive_mission(sc, estimator_stream_factory=DeadReckoningStream,
                             faults=["imu-sign z", "dropout imu=1:2"])
    imu = rec["/imu/data"]
    t = (imu.recv - rec.start_ns) * 1e-9
    assert not np.any((t >= 1) & (t < 2))
    kinds = [f["kind"] for f in rec.metadata["faults"]]
    assert kinds == ["imu-sign", "dropout"] and rec.metadata["faults"][1]["effect"]["removed"] == 100
    # the gyro reads the turns with the wrong sign: the rover turns the wrong way and misses
    assert res.goals_reached < 3, res.summary()


def test_a_fault_that_is_not_causal_is_refused():
    sc = load_scenario(scenario_path("loop_mission"))
    with pytest.raises(ConfigError, match="wheel-slip: not applicable in closed loop"):
        drive_mission(sc, faults=["wheel-slip 3:5"])


def mission_file(tmp_path, goals, extra="", world=None):
    world = world or ('walls = [[-3.0, -2.0, 9.0, -2.0], [9.0, -2.0, 9.0, 6.0], [9.0, 6.0, -3.0, 6.0], '
                      '[-3.0, 6.0, -3.0, -2.0]]\npolygons = [[[2.0, 1.5], [4.0, 1.5], [4.0, 2.5], [2.0, 2.5]]]')
    p = tmp_path / "m.toml"
    p.write_text(f'name = "m"\n{extra}\n[world]\n{world}\n[mission]\ngoals = {goals}\ntime_limit_s = 30.0\n')
    return p


@pytest.mark.parametrize("goals, message", [
    ("[[3.0, 2.0]]", "mission.goals[0]: expected a free place for the rover, found [3.0, 2.0] inside an obstacle"),
    ("[[5.0, 0.0], [9.0, 1.0]]", "mission.goals[1]: expected a place the rover's footprint"),
    ("[[12.0, 0.0]]", "mission.goals[0]: expected a goal inside the world's bounds"),
    ("[[1.0, nan]]", "mission.goals[0]: expected [x, y], finite"),
    ("[]", "mission.goals: expected at least one [x, y] goal"),
])
def test_a_goal_inside_a_wall_or_outside_the_world_is_a_config_error(tmp_path, goals, message):
    with pytest.raises(ConfigError) as e:
        load_scenario(mission_file(tmp_path, goals, extra="" if goals != "[]" else "[route]\n"))
    assert "m.toml" in str(e.value) and message in str(e.value), str(e.value)


def test_mission_and_route_together_and_a_bad_control_rate_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="found both"):
        load_scenario(mission_file(tmp_path, "[[5.0, 0.0]]", extra='[[route.segment]]\nkind = "hold"\nduration = 1.0'))
    p = mission_file(tmp_path, "[[5.0, 0.0]]")
    p.write_text(p.read_text() + "control_rate_hz = 30.0\n")
    with pytest.raises(ConfigError, match="mission.control_rate_hz: expected a rate that divides"):
        load_scenario(p)


def test_a_collision_ends_the_run_and_is_recorded(tmp_path):
    """Straight at the central block (x 2..4, y 1.5..2.5) from (0, 2): the footprint (0.3 m) touches it at x = 1.7."""
    sc = load_scenario(mission_file(tmp_path, "[[7.0, 2.0]]", extra="[rover]\ninitial_pose = [0.0, 2.0, 0.0]"))
    rec, res = drive_mission(sc)
    assert res.collision and res.ended == "collision" and res.goals_reached == 0, res.summary()
    assert res.collision_position[0] == pytest.approx(1.7, abs=0.01), res.summary()
    assert res.collision_obstacle_point[0] == pytest.approx(2.0, abs=1e-9), res.summary()
    end = rec["/ground_truth/odom"]
    assert end["position"][-1, 0] <= res.collision_position[0] + 1e-9
    assert (rec.end_ns - rec.start_ns) * 1e-9 < res.collision_t_s + 0.1     # nothing after the collision
    assert rec.metadata["navigation"]["collision"] is True
    print(res.summary())


def test_the_closed_loop_bag_replays_open_loop(tmp_path):
    sc = load_scenario(scenario_path("corridor_mission"))
    rec, res = drive_mission(sc, estimator_stream_factory=DeadReckoningStream)
    back = read_bag(write_bag(rec, tmp_path / "bag"))
    assert not back.unused
    truth, replayed = rec["/ground_truth/odom"], back["/ground_truth/odom"]
    assert np.array_equal(truth.stamp, replayed.stamp)
    assert np.allclose(truth["position"], replayed["position"], atol=0, rtol=0)
    assert back.metadata["navigation"] == rec.metadata["navigation"]
    inputs, evaluation = back.split_truth()
    assert "/odometry/filtered" not in inputs.topics and BELIEF_TOPIC not in inputs.topics
    assert "/odometry/filtered" in evaluation.topics
    # the batch estimator on the replayed bag: its wheel dead reckoning follows the wheel odometry
    log = run_estimator(DEAD_RECKONING, back, DEAD_RECKONING.load_config())
    assert len(log.states) == len(back["/wheel/odom"])
    # the closed-loop estimator's log came back as /odometry/filtered: one state per wheel message
    out = back["/odometry/filtered"]
    assert len(out) == len(back["/wheel/odom"])
    last = quat_to_rpy(out["orientation"][-1])
    assert np.isfinite(last).all()
    print(res.summary())


def test_cli_drives_a_mission_truth_driven_and_on_a_streaming_estimator(tmp_path, capsys):
    from graphfuse.cli import main
    assert main(["simulate", "loop_mission", "-o", str(tmp_path / "truth")]) == 0
    assert "3/3 goals truly reached" in capsys.readouterr().err
    assert main(["simulate", "loop_mission", "-o", str(tmp_path / "dr"), "--estimator",
                 "_dead_reckoning:dead_reckoning_stream"]) == 0
    assert "/odometry/filtered" in read_bag(tmp_path / "dr").topics
    assert main(["simulate", "straight_turn_straight", "-o", str(tmp_path / "x"), "--estimator", "ekf"]) != 0
    assert "only a [mission] scenario" in capsys.readouterr().err


def test_quiet_sensors_measure_the_closed_loop_truth():
    """Noise and biases off: the wheel odometry ends where the truth does (the initial pose is the origin), the gyro
    integrates to the true heading, and the accelerometer at rest reads gravity."""
    quiet = {"sensors": {"wheel": {"distance_noise": 0.0},
                         "imu": {"gyro_noise_density": 0.0, "accel_noise_density": 0.0, "gyro_bias": [0.0, 0.0, 0.0],
                                 "gyro_bias_random_walk": 0.0, "accel_bias": [0.0, 0.0, 0.0]}}}
    rec, _ = drive_mission(load_scenario(scenario_path("loop_mission"), quiet))
    wheel, truth, imu = rec["/wheel/odom"], rec["/ground_truth/odom"], rec["/imu/data"]
    assert np.allclose(wheel["position"][-1, :2], truth["position"][-1, :2], atol=2e-3)
    yaw = float(np.sum(imu["angular_velocity"][:-1, 2] * np.diff(imu.t)))
    true_yaw = float(quat_to_rpy(truth["orientation"][-1])[2])
    assert math.remainder(yaw - true_yaw, 2 * math.pi) == pytest.approx(0.0, abs=0.01)
    assert np.allclose(imu["linear_acceleration"][0], [0.0, 0.0, 9.81])


def registry_factory(name: str):
    from graphfuse.registry import get
    from graphfuse.sim.closed_loop import RegistryStream
    config = get(name).load_config(None)
    return lambda: RegistryStream(name, config)


def test_the_plain_ekf_misses_goals_that_ekf_bias_reaches():
    """The loop mission's gyro has a bias (the scenario's): the EKF without a bias state turns by it, believes it
    reached each goal and is truly there at only some; ekf+bias estimates the bias and reaches them all."""
    sc = load_scenario(scenario_path("loop_mission"))
    _, plain = drive_mission(sc, estimator_stream_factory=registry_factory("ekf"), estimator_name="ekf")
    _, bias = drive_mission(sc, estimator_stream_factory=registry_factory("ekf+bias"), estimator_name="ekf+bias")
    assert plain.goals_believed == 3 and plain.goals_reached < 3, plain.summary() + " | " + goals_line(plain)
    assert bias.goals_reached == 3 and not bias.collision, bias.summary() + " | " + goals_line(bias)
    assert plain.final_goal_error_m > 3 * bias.final_goal_error_m, (plain.summary(), bias.summary())


def test_the_smoother_reaches_the_goals_the_plain_ekf_misses():
    """The smoother estimates the gyro bias (IMU preintegration with a bias state): driven on its streaming belief
    (the newest keyframe propagated by the IMU since) it reaches the loop mission's goals that the plain EKF,
    turning by the bias, believes it reached but misses."""
    sc = load_scenario(scenario_path("loop_mission"))
    _, plain = drive_mission(sc, estimator_stream_factory=registry_factory("ekf"), estimator_name="ekf")
    _, sm = drive_mission(sc, estimator_stream_factory=registry_factory("smoother"), estimator_name="smoother")
    assert plain.goals_reached < 3, plain.summary() + " | " + goals_line(plain)
    assert sm.goals_reached == 3 and not sm.collision, sm.summary() + " | " + goals_line(sm)
    assert plain.final_goal_error_m > 3 * sm.final_goal_error_m, (plain.summary(), sm.summary())


def test_a_closed_loop_ekf_run_is_the_same_bag_each_time_and_replays_to_its_own_estimate(tmp_path):
    sc = load_scenario(scenario_path("loop_mission"))
    bags = []
    for k in range(2):
        rec, _ = drive_mission(sc, estimator_stream_factory=registry_factory("ekf+bias"), estimator_name="ekf+bias")
        bags.append(write_bag(rec, tmp_path / f"run{k}" / "bag"))
    assert folder_digest(bags[0]) == folder_digest(bags[1])
    # open loop on the recorded messages, the same estimator gives the estimate the run steered on
    replay = read_bag(bags[0])
    from graphfuse.registry import get
    log = run_estimator("ekf+bias", replay, get("ekf+bias").load_config(None))
    est = replay["/odometry/filtered"]
    n = min(len(log.states), len(est))
    assert n > 500
    np.testing.assert_allclose(log.states.pose[:n, :3], est["position"][:n], atol=1e-9)
