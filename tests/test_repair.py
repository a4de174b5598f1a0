"""graphfuse repair: inject a fault, reproduce its signature, restore the data, and rerun; what it refuses, why."""
from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

from graphfuse import faults as F
from graphfuse import study, summary
from graphfuse.cli import main
from graphfuse.contracts import check_recording
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.recording import Topic
from graphfuse.repair import METADATA_KEY, repair_recording

from conftest import scenario_path

ROOT = Path(__file__).resolve().parents[1]
DUPLICATED_CONFIG = ROOT / "baselines" / "ekf" / "configs" / "sim_rover_duplicated.yaml"


@functools.lru_cache(maxsize=1)
def _sts():
    from graphfuse.sim import load_scenario, simulate
    return simulate(load_scenario(scenario_path("straight_turn_straight")))


def _first_seconds(rec, seconds: float):
    """The first `seconds` of a recording (latched topics whole): before straight_turn_straight's turn."""
    out = rec.copy()
    end = rec.start_ns + int(seconds * 1e9)
    for name, t in list(out.topics.items()):
        if len(t) > 1 and name not in ("/tf_static", "/map"):
            out.topics[name] = t.select(t.recv <= end)
    return out


IMU_FIELDS = ("angular_velocity", "linear_acceleration", "orientation")


def test_imu_sign_flip_is_undone_with_its_evidence():
    rec = _sts()
    bad = F.apply_faults(rec, ["imu-sign z"])
    orig, flipped = rec.topics["/imu/data"], bad.topics["/imu/data"]
    assert not np.allclose(flipped.data["angular_velocity"], orig.data["angular_velocity"])
    res = repair_recording(bad)
    fixed = res.recording.topics["/imu/data"]
    for k in IMU_FIELDS:
        np.testing.assert_allclose(fixed.data[k], orig.data[k], rtol=0, atol=1e-12, err_msg=k)
    np.testing.assert_array_equal(fixed.stamp, orig.stamp)
    assert [c.kind for c in res.corrections] == ["imu-sign"] and not res.refusals
    (entry,) = res.recording.metadata[METADATA_KEY]
    assert entry["kind"] == "imu-sign" and entry["topic"] == "/imu/data"
    assert entry["params"] == {"axis": "z", "parts": "angular_velocity,linear_acceleration"}
    ev = entry["evidence"]
    assert ev["yaw_rate"]["code"] == "yaw-rate-sign" and ev["yaw_rate"]["correlation"] < -0.9
    assert ev["gravity"]["code"] == "rep103-gravity" and ev["gravity"]["gravity_base"][2] < -9.0
    assert ev["after"]["time-offset"]["correlation"] > 0.9          # the yaw rates agree again
    assert bad.topics["/imu/data"].data["angular_velocity"][5, 2] == flipped.data["angular_velocity"][5, 2]  # pure
    assert not check_recording(res.recording).errors


def test_time_offset_is_undone_and_the_residual_is_near_zero():
    rec = _sts()
    bad = F.apply_faults(rec, ["time-offset imu=+0.100"])
    orig = rec.topics["/imu/data"]
    assert np.all(bad.topics["/imu/data"].stamp - orig.stamp == 100_000_000)
    res = repair_recording(bad)
    err_ms = np.abs(res.recording.topics["/imu/data"].stamp - orig.stamp) * 1e-6
    assert err_ms.max() < 5.0, err_ms.max()
    np.testing.assert_array_equal(res.recording.topics["/imu/data"].recv, orig.recv)      # receive times kept
    (c,) = res.corrections
    assert c.kind == "time-offset" and c.params["offset"] == pytest.approx(-0.1, abs=0.005)
    assert c.evidence["code"] == "time-offset" and c.evidence["level"] == "error"
    assert c.evidence["correlation"] > 0.9
    assert abs(c.evidence["after"]["residual_offset_s"]) < 0.002 and c.evidence["after"]["level"] == "ok"
    assert res.recording.metadata[METADATA_KEY][0]["params"]["offset"] == c.params["offset"]


def test_both_faults_at_once_and_a_second_repair_finds_nothing():
    rec = _sts()
    res = repair_recording(F.apply_faults(rec, ["imu-sign z", "time-offset imu=+0.100"]))
    assert [c.kind for c in res.corrections] == ["imu-sign", "time-offset"]
    again = repair_recording(res.recording)
    assert not again.corrections and not again.refusals and again.recording is res.recording
    assert len(again.recording.metadata[METADATA_KEY]) == 2


def test_nominal_bag_is_left_alone():
    rec = _sts()
    res = repair_recording(rec)
    assert not res.corrections and not res.refusals
    assert res.recording is rec and METADATA_KEY not in rec.metadata


def test_small_offset_below_the_warn_level_is_left_alone():
    res = repair_recording(F.apply_faults(_sts(), ["time-offset imu=+0.004"]))
    assert not res.corrections and not res.refusals


def test_offset_without_turning_is_refused_with_the_reason():
    bad = F.apply_faults(_first_seconds(_sts(), 8.0), ["time-offset imu=+0.100"])
    res = repair_recording(bad)
    assert not res.corrections
    (r,) = res.refusals
    assert r.kind == "time-offset" and r.topic == "/imu/data"
    assert "too little turning" in r.reason and "98.0 ms ahead" in r.reason
    assert r.evidence["code"] == "stamp-ahead" and r.evidence["signal_std"] < 0.02


def test_a_mount_error_is_refused_not_guessed():
    res = repair_recording(F.apply_faults(_sts(), ["imu-sign y"]))      # base forward reversed through the mount
    assert not res.corrections
    assert [r.kind for r in res.refusals] == ["mount"] and "static TF" in res.refusals[0].reason


def test_a_rolled_imu_is_refused(simulated):
    # y and z both negated (a 180 deg roll): the yaw rate is reversed, and so is the centripetal acceleration
    rec = simulated("loop")
    bad = F.apply_faults(rec, ["imu-sign z", "imu-sign x"])     # IMU x is base -y here (mount yaw 90 deg)
    res = repair_recording(bad)
    assert not res.corrections
    r = next(r for r in res.refusals if r.kind == "imu-sign")
    assert "lateral" in r.reason and r.evidence["lateral_correlation"] < -0.5


def _with_copies(rec, rows, change=False):
    out = rec.copy()
    t = out.topics["/imu/data"]
    idx = np.sort(np.r_[np.arange(len(t)), rows])
    dup = t.select(idx)
    if change:
        where = np.searchsorted(idx, rows) + np.arange(1, len(rows) + 1)
        dup.data["angular_velocity"][where[0], 0] += 0.5
    out.topics["/imu/data"] = Topic(dup.name, dup.msgtype, dup.stamp, dup.recv, dup.frame_id, dup.data)
    return out


def test_exact_duplicate_messages_are_removed_and_different_ones_refused():
    rec = _sts()
    res = repair_recording(_with_copies(rec, np.array([10, 200, 3000])))
    (c,) = res.corrections
    assert c.kind == "duplicates" and c.params == {"removed": 3} and c.evidence["count"] == 3
    fixed, orig = res.recording.topics["/imu/data"], rec.topics["/imu/data"]
    np.testing.assert_array_equal(fixed.stamp, orig.stamp)
    for k in IMU_FIELDS:
        np.testing.assert_array_equal(fixed.data[k], orig.data[k])
    res = repair_recording(_with_copies(rec, np.array([10, 200, 3000]), change=True))
    assert res.corrections[0].params == {"removed": 2}
    assert [r.kind for r in res.refusals] == ["duplicates"] and "different content" in res.refusals[0].reason


# --------------------------------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp("repair")
    rec = _sts()
    write_bag(rec, d / "nominal.mcap")
    write_bag(F.apply_faults(rec, ["imu-sign z", "time-offset imu=+0.100"]), d / "faulted.mcap")
    return d


def test_cli_repairs_prints_each_correction_and_records_it(bags, capsys):
    out = bags / "fixed.mcap"
    assert main(["repair", str(bags / "faulted.mcap"), "-o", str(out)]) == 0
    text = capsys.readouterr().out
    lines = [ln for ln in text.splitlines() if ln.startswith("corrected")]
    assert len(lines) == 2 and "imu-sign" in lines[0] and "correlation -0.99" in lines[0]
    assert "time-offset" in lines[1] and "-96.6 ms" in lines[1] and "residual" in lines[1]
    fixed = read_bag(out)
    assert [r["kind"] for r in fixed.metadata[METADATA_KEY]] == ["imu-sign", "time-offset"]
    assert check_recording(fixed).find("repairs")
    assert main(["repair", str(out), "-o", str(bags / "again.mcap"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["summary"] == {"corrected": 0, "refused": 0}


def test_cli_nominal_exit_0_and_dry_run_writes_nothing(bags, capsys):
    assert main(["repair", str(bags / "nominal.mcap"), "-o", str(bags / "nom_fixed.mcap")]) == 0
    assert "nothing to repair" in capsys.readouterr().out
    assert METADATA_KEY not in read_bag(bags / "nom_fixed.mcap").metadata
    assert main(["repair", str(bags / "faulted.mcap"), "-o", str(bags / "dry.mcap"), "--dry-run"]) == 0
    assert not (bags / "dry.mcap").exists()


def test_cli_config_duplication_is_refused_with_the_keys_to_change(bags, capsys):
    rc = main(["repair", str(bags / "nominal.mcap"), "-o", str(bags / "cfg.mcap"), "--config", str(DUPLICATED_CONFIG)])
    out = capsys.readouterr().out
    assert rc == 1
    refused = [ln for ln in out.splitlines() if ln.startswith("REFUSED")]
    assert refused and all("config-duplicated" in ln for ln in refused)
    assert any("odom0_config" in ln and "to false" in ln for ln in refused)


def test_cli_error_paths_are_one_line_exit_2(bags, capsys):
    faulted = bags / "faulted.mcap"
    before = sorted(p.name for p in faulted.iterdir())
    assert main(["repair", str(bags / "missing.mcap"), "-o", str(bags / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert "missing.mcap" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert main(["repair", str(faulted), "-o", str(faulted)]) == 2
    err = capsys.readouterr().err
    assert "is an input" in err and sorted(p.name for p in faulted.iterdir()) == before
    junk = bags / "junk.bag"
    junk.write_bytes(b"not a bag at all")
    assert main(["repair", str(junk), "-o", str(bags / "y.mcap")]) == 2
    err = capsys.readouterr().err
    assert "cannot open bag" in err and "Traceback" not in err
    assert not (bags / "x.mcap").exists() and not (bags / "y.mcap").exists()


# --------------------------------------------------------------------------------------------- studies
STUDY = """name = "repair_tiny"
scenarios = ["{scenario}"]
estimators = ["dead-reckoning"]
[estimator.dead-reckoning]
entry = "_dead_reckoning:DEAD_RECKONING"
[[fault]]
name = "imu_offset"
inject = ["time-offset imu=+0.100"]
[[fault]]
name = "imu_offset_repaired"
inject = ["time-offset imu=+0.100"]
repair = true
"""


def test_a_study_case_with_repair_runs_and_reports_its_corrections(tmp_path):
    p = tmp_path / "study_repair.toml"
    p.write_text(STUDY.replace("{scenario}", str(scenario_path("straight_turn_straight"))))
    st = study.load_study(p)
    assert [f.repair for f in st.faults] == [False, True]
    plan = study.plan_study(st, tmp_path / "results")
    keys = {j.fault: j.key for j in plan.jobs}
    assert keys["imu_offset"] != keys["imu_offset_repaired"]
    study.write_plan(plan)
    res = study.run_plan(plan, workers=1)
    assert not res.failed, res.failed
    rows = {r["fault"]: r for r in summary.build_summary(plan.results_dir)["rows"]}
    assert "repairs" not in rows["imu_offset"]                     # an unrepaired case keeps its columns
    (label,) = rows["imu_offset_repaired"]["repairs"]
    assert label.startswith("time-offset /imu/data -")
    m = json.loads((Path(next(j.out_dir for j in plan.jobs if j.repair)) / "metrics.json").read_text())
    assert m["job"]["repair"] is True and m["repairs"][0]["params"]["offset"] == pytest.approx(-0.1, abs=0.005)
    assert "time-offset" in rows["imu_offset_repaired"]["check_codes"]      # check.faulted: the fault's signature
    assert not m["repair_refusals"] and m["repairs"][0]["evidence"]["after"]["level"] == "ok"
    sj = json.loads((plan.results_dir / "study.json").read_text())
    assert [f.get("repair") for f in sj["faults"]] == [None, True]
