"""Recorded bags in a study ([[recording]] entries, `graphfuse run real`), their report section, and
`graphfuse evaluate` of one estimate against a user's own reference (TUM file or bag topic)."""
from __future__ import annotations

import html
import json
import math
import re
import time
from pathlib import Path

import numpy as np
import pytest

from graphfuse import study
from graphfuse.cli import main
from graphfuse.config import ConfigError
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.io.tum import write_odometry_tum

ROOT = Path(__file__).resolve().parents[1]
TEST2 = ROOT.parent / "shared" / "data" / "robot_localization" / "test2.bag"
SCENARIO = ROOT / "scenarios" / "straight_turn_straight.toml"


# --------------------------------------------------------------------------------------------- graphfuse run real
@pytest.fixture(scope="module")
def real(tmp_path_factory):
    if not TEST2.exists():
        pytest.skip(f"{TEST2} is absent (../shared/data lies beside the project on developer machines and CI)")
    root = tmp_path_factory.mktemp("real")
    t0 = time.perf_counter()
    assert main(["run", "real", "--results", str(root)]) == 0
    wall = time.perf_counter() - t0
    results = root / "real"
    return results, json.loads((results / "summary.json").read_text()), wall


def _end_table(page: str) -> dict[str, list[str]]:
    """estimator -> cells of the report's end-point table."""
    m = re.search(r"<table class='end-points'>(.*?)</table>", page, re.S)
    assert m, "the report has no end-point table"
    rows = {}
    for tr in re.findall(r"<tr>(.*?)</tr>", m.group(1), re.S)[1:]:
        cells = [html.unescape(c) for c in re.findall(r"<td>(.*?)</td>", tr, re.S)]
        rows[cells[0]] = cells
    return rows


def test_run_real_puts_each_estimator_end_point_in_the_report_as_in_summary_json(real):
    results, summ, wall = real
    spec = study.load_study(study.named_toml("real", "study")).recordings[0]
    ref = spec.reference
    rows = {r["estimator"]: r for r in summ["rows"]}
    assert set(rows) == {"ekf", "smoother"} and all(r["status"] == "ok" for r in rows.values())
    page = (results / "report.html").read_text()
    assert f"<h2 id='recording-{spec.name}'>" in page
    table = _end_table(page)
    for est, row in rows.items():
        cells = table[est]
        assert cells[4] == f"{row['end_error_m']:.4f}" and cells[5] == f"{row['end_error_xy_m']:.4f}"
        assert cells[6] == f"{ref.tolerance_m:.4f}" and cells[7] == ("yes" if row["end_within"] else "no")
        # the error is the distance of the job's last state from the peer's target
        pose = np.loadtxt(results / row["dir"] / "trajectory.tum")[-1, 1:4]
        assert math.isclose(row["end_error_m"], float(np.linalg.norm(pose - ref.target)), abs_tol=2e-6)   # TUM: 1 um
    # the peer's criterion: robot_localization's YAML on its own bag ends within its tolerance
    assert rows["ekf"]["end_within"] is True and rows["ekf"]["end_error_m"] < ref.tolerance_m
    assert rows["smoother"]["end_error_m"] < ref.tolerance_m
    assert rows["ekf"]["end_error_m"] < rows["smoother"]["end_error_m"]    # the same filter as the peer's
    # against the peer's whole trajectory (README of ../shared/data: two peer runs differ by up to 7 mm)
    assert rows["ekf"]["ate_m"] < 0.02
    assert rows["smoother"]["ate_smoothed_m"] is not None
    assert "end_error_smoothed_m" in rows["smoother"] and rows["ekf"]["end_error_smoothed_m"] is None
    print(f"run real: {wall:.1f} s; ekf {rows['ekf']['end_error_m']:.4f} m, smoother "
          f"{rows['smoother']['end_error_m']:.4f} m from the target")


def test_run_real_report_shows_nis_innovations_and_the_checker_on_the_recording(real):
    results, summ, _ = real
    page = (results / "report.html").read_text()
    section = page[page.index("<h2 id='recording-"):]
    for est in ("ekf", "smoother"):
        row = next(r for r in summ["rows"] if r["estimator"] == est)
        for sensor, s in row["nis"].items():        # NIS per sensor, without any truth
            assert f"<td>{est}</td><td>{sensor}</td><td>{s['n']}</td><td>{s['mean']:.2f}</td>" in section
        assert "yaw-rate-agreement" in row["check_codes"]
    assert "<td>yaw-rate-agreement</td>" in section
    assert "alt=\"jackal_test2 innovations\"" in section and "alt=\"jackal_test2 trajectories" in section
    # recordings are not drawn again as simulated cases
    assert "<h2 id='jackal_test2-recorded'>" not in page


def test_run_real_report_images_render(real, tmp_path):
    from test_report import CHROMIUM, image_check
    if not CHROMIUM.exists():
        pytest.skip("no Chromium here; tests/test_report.py installs it")
    out = image_check(CHROMIUM, real[0] / "report.html", tmp_path)
    assert out["n"] >= 2 and not out["bad"] and min(out["widths"]) > 100, out


def test_run_real_is_up_to_date_on_a_rerun(real):
    results, _, _ = real
    plan = study.plan_study(study.load_study(study.named_toml("real", "study")), results.parent)
    assert plan.jobs and all(study.is_done(j) for j in plan.jobs)


# --------------------------------------------------------------------------------------------- study files
def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "study_rec.toml"
    p.write_text(text)
    return p


def test_a_study_with_an_absent_bag_runs_and_notes_the_skip(tmp_path, capsys):
    p = write(tmp_path, f'name = "rec"\nscenarios = ["{SCENARIO}"]\nestimators = ["ekf"]\n'
                        '[[recording]]\nname = "gone"\nbag = "elsewhere/absent.bag"\nestimators = ["ekf"]\n'
                        '[recording.estimator.ekf]\nconfig = "elsewhere/absent.yaml"\n'
                        '[recording.reference]\ntarget = [1, 2, 3]\ntolerance = 0.1\n')
    assert main(["run", str(p), "--results", str(tmp_path / "res"), "--no-report"]) == 0
    note = f"recording 'gone' skipped: its bag elsewhere/absent.bag ({tmp_path / 'elsewhere' / 'absent.bag'}) " \
           f"does not exist"
    assert note in capsys.readouterr().err
    summ = json.loads((tmp_path / "res" / "rec" / "summary.json").read_text())
    assert note in summ["notes"] and summ["recordings"] == []
    assert [r["status"] for r in summ["rows"]] == ["ok"]
    assert note in (tmp_path / "res" / "rec" / "summary.md").read_text()
    # only recordings, all absent: one line, no traceback
    p = write(tmp_path, '[[recording]]\nname = "gone"\nbag = "absent.bag"\nestimators = ["ekf"]\n')
    assert main(["run", str(p), "--results", str(tmp_path / "res2")]) == 2
    err = capsys.readouterr().err
    assert "nothing to run (recording 'gone' skipped: its bag absent.bag" in err and "Traceback" not in err


@pytest.mark.parametrize("text, needle", [
    ('[[recording]]\nname = "a"\nbag = "b.bag"\n', "recording[0].estimators: required key is missing"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = []\n', "recording[0].estimators: expected a non-empty"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\ncolour = 1\n', "unknown key 'colour'"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\n[recording.reference]\ntarget = [1, 2]\n',
     "recording[0].reference: expected target and tolerance together, found only target"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\n[recording.reference]\ntarget = [1]\n'
     'tolerance = 1.0\n', "reference.target: expected [x, y] or [x, y, z], found 1 numbers"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\n[recording.reference]\n'
     'truth_topic = "/a"\ntum = "x.tum"\n', "expected one reference trajectory (truth_topic or tum), found both"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\n[recording.reference]\nframe = "odom"\n',
     "expected truth_topic, tum or target + tolerance, found none of them"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\n[recording.estimator.ekf]\n'
     'config = "none.yaml"\n', "recording[0].estimator.ekf.config: expected an existing file, found 'none.yaml'"),
    ('[[recording]]\nname = "a"\nbag = "b.bag"\nestimators = ["ekf"]\n[recording.estimator.smoother]\n',
     "recording[0].estimator.smoother: expected one of the recording's estimators (ekf), found 'smoother'"),
])
def test_recording_entry_errors_name_file_key_expected_found(tmp_path, text, needle):
    (tmp_path / "b.bag").write_bytes(b"")        # present, so its config files are required
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        study.load_study(p)
    assert str(p) in str(e.value) and needle in str(e.value), str(e.value)


# --------------------------------------------------------------------------------------------- truth topic, evaluate
@pytest.fixture(scope="module")
def vicon(tmp_path_factory):
    """A simulated drive recorded like a lab bag: the truth on /vicon/odom (not under /ground_truth/), run as a
    study recording with that topic as its reference."""
    from graphfuse.sim import load_scenario, simulate
    d = tmp_path_factory.mktemp("vicon")
    rec = simulate(load_scenario(SCENARIO))
    end = rec.start_ns + 20 * 10**9
    keep = {}
    for name, t in rec.topics.items():
        if name.startswith("/ground_truth/") and name != "/ground_truth/odom":
            continue
        t = t.select(t.stamp <= end) if len(t) > 1 and name not in ("/tf_static", "/map") else t
        if name == "/ground_truth/odom":
            t.name, name = "/vicon/odom", "/vicon/odom"
        keep[name] = t
    rec.topics = keep
    rec.metadata = {}
    bag = write_bag(rec, d / "lab.mcap", single_file=True)
    p = d / "study_lab.toml"
    p.write_text('name = "lab"\n[[recording]]\nname = "lab"\nbag = "lab.mcap"\nestimators = ["ekf"]\n'
                 '[recording.reference]\ntruth_topic = "/vicon/odom"\n')
    plan = study.plan_study(study.load_study(p), d / "res")
    study.write_plan(plan)
    res = study.run_plan(plan, workers=1)
    assert not res.failed, res.failed
    return bag, plan.jobs[0], d


def test_a_truth_topic_reference_never_reaches_the_estimator():
    from graphfuse import registry
    from graphfuse.recording import Recording, Topic
    z = np.zeros(3, np.int64)
    rec = Recording({"/vicon/odom": Topic("/vicon/odom", "nav_msgs/msg/Odometry", z, z, np.array(["map"] * 3)),
                     "/imu/data": Topic("/imu/data", "sensor_msgs/msg/Imu", z, z, np.array(["imu"] * 3))})
    rec.mark_truth("/vicon/odom")
    seen = {}

    class Spy:
        name = "spy"

        def run(self, inputs, config):
            seen.update(topics=set(inputs.topics), metadata=dict(inputs.metadata))

    registry.run_estimator(Spy(), rec, None)
    assert seen["topics"] == {"/imu/data"} and "truth_topics" not in seen["metadata"]
    inputs, truth = rec.split_truth()
    assert set(truth.topics) == {"/vicon/odom"} and "/vicon/odom" in rec.topics     # the caller's copy is intact


def test_truth_topic_job_is_scored_and_evaluate_gives_the_same_ate_from_a_tum(vicon, tmp_path, capsys):
    bag, job, _ = vicon
    rec = json.loads((Path(job.out_dir) / "metrics.json").read_text())
    assert rec["status"] == "ok" and rec["job"]["reference"]["truth_topic"] == "/vicon/odom"
    ate = rec["metrics"]["online"]["ate"]["rmse"]
    assert 0 < ate < 1.0 and rec["metrics"]["online"]["nees"]["mean"] > 0
    assert rec["check"]["faulted"]["summary"]            # the checker ran on the recording
    # the same log against a TUM written from the reference topic, and against the bag topic itself
    write_odometry_tum(tmp_path / "vicon.tum", read_bag(bag)["/vicon/odom"])
    log = Path(job.out_dir) / "log.npz"
    assert main(["evaluate", str(log), "--reference", str(tmp_path / "vicon.tum"), "--json",
                 str(tmp_path / "m.json")]) == 0
    out = capsys.readouterr().out
    m = json.loads((tmp_path / "m.json").read_text())
    # the study keeps a plotting log (PLOT_ROWS states, float32): close to the job's full-rate numbers, and said
    assert "a study's plotting log" in out
    assert math.isclose(m["online"]["ate"]["rmse"], ate, rel_tol=1e-2)
    assert math.isclose(m["online"]["nees"]["mean"], rec["metrics"]["online"]["nees"]["mean"], rel_tol=5e-2)
    assert m["nis"].keys() == rec["metrics"]["nis"].keys()
    assert re.search(rf"ATE rmse m\s+{ate:.4f}", out) and "/imu/data" in out
    assert main(["evaluate", str(log), "--reference", str(bag), "--topic", "/vicon/odom"]) == 0
    assert re.search(rf"ATE rmse m\s+{ate:.4f}", capsys.readouterr().out)


def test_evaluate_bad_inputs_give_one_line(vicon, tmp_path, capsys):
    bag, job, _ = vicon
    log = str(Path(job.out_dir) / "log.npz")
    (tmp_path / "garbage.tum").write_text("# header\n0.0 1 2 3 0 0 0 1\n1.0 1 2 three 0 0 0 1\n")
    (tmp_path / "early.tum").write_text("0.0 0 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n")
    (tmp_path / "text.npz").write_text("not an archive")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    tum = str(tmp_path / "early.tum")
    cases = [
        (["nope.npz", "--reference", tum], "nope.npz: no such estimate log"),
        ([str(tmp_path / "text.npz"), "--reference", tum], "text.npz: not an EstimateLog .npz"),
        ([str(tmp_path / "other.npz"), "--reference", tum], "other.npz: not an EstimateLog .npz"),
        ([log, "--reference", str(tmp_path / "missing.tum")], "missing.tum: no such reference file"),
        ([log, "--reference", str(tmp_path / "garbage.tum")], "garbage.tum:3: fields must be numbers"),
        ([log, "--reference", str(bag), "--topic", "/mocap"], "lab.mcap: no topic '/mocap' (topics with poses: "),
        ([log, "--reference", str(bag), "--topic", "/imu/data"], "topic '/imu/data' (sensor_msgs/msg/Imu) carries no pose"),
        ([log, "--reference", str(bag)], "a bag reference needs --topic"),
        ([log, "--reference", tum], "no time overlap: the estimate spans"),
    ]
    for argv, needle in cases:
        assert main(["evaluate", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("graphfuse evaluate: error: ") and needle in err, err
