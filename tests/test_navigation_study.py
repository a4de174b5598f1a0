"""The navigation study (issue 16 parts 3-4): a study's mission scenarios run closed loop per case x estimator x
seed plus one truth-driven run per seed; the summary has the navigation columns, the truth-driven run reaches every
goal with ratios 1, the findings' success-rate matrix is the summary rows' sums over the seeds, an estimator without
a streaming form is skipped with a note (and one that has it runs), a fault that is not causal is a plan note, and
the report's navigation section renders."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from test_report import chromium, image_check  # noqa: F401  (the fixture and the browser check)

from graphfuse.cli import main
from graphfuse.findings import build_findings

ROOT = Path(__file__).resolve().parents[1]
SEEDS = [1, 2]
STUDY = f"""name = "navtest"
scenarios = ["{ROOT / 'scenarios' / 'loop_mission.toml'}"]
seeds = {SEEDS}
estimators = ["ekf", "ekf+bias", "smoother-batch", "dead-reckoning", "dead-reckoning-streaming"]

[estimator.dead-reckoning]
entry = "_dead_reckoning:DEAD_RECKONING"
[estimator.dead-reckoning-streaming]
entry = "_dead_reckoning:STREAMING_DEAD_RECKONING"

[[fault]]
name = "nominal"
[[fault]]
name = "imu_dropout"
inject = ["dropout imu=8:14"]
[[fault]]
name = "wheel_slip"
description = "not causal: a plan note for the mission"
inject = ["wheel-slip 5:8"]
"""
RUNNING = ("ekf", "ekf+bias", "dead-reckoning-streaming")
CASES = ("nominal", "imu_dropout")


@pytest.fixture(scope="module")
def nav(tmp_path_factory):
    root = tmp_path_factory.mktemp("nav")
    f = root / "study_navtest.toml"
    f.write_text(STUDY)
    assert main(["run", str(f), "--results", str(root / "results"), "--workers", "2"]) == 0
    out = root / "results" / "navtest"
    return out, json.loads((out / "summary.json").read_text()), json.loads((out / "study.json").read_text())


def test_plan_one_job_per_mission_case_estimator_seed_and_a_truth_run_per_seed(nav):
    _, s, st = nav
    got = sorted((j["fault"], j["estimator"], j["seed"]) for j in st["jobs"])
    want = sorted([(c, e, seed) for c in CASES for e in RUNNING for seed in SEEDS]
                  + [("truth-driven", "truth", seed) for seed in SEEDS])
    assert got == want
    notes = " | ".join(s["notes"])
    for e in ("smoother-batch", "dead-reckoning"):
        assert f"estimator '{e}' skipped on the missions (loop_mission): it has no streaming form" in notes, notes
    assert "case 'wheel_slip' does not apply to the mission 'loop_mission': wheel-slip is not causal" in notes
    assert dict(s["mission_skipped"]).keys() == {"smoother-batch", "dead-reckoning"}
    assert s["missions"] == ["loop_mission"]


def test_every_job_ran_and_the_summary_has_the_navigation_columns(nav):
    out, s, _ = nav
    assert all(r["status"] == "ok" for r in s["rows"]), [r for r in s["rows"] if r["status"] != "ok"]
    for r in s["rows"]:
        for col in ("goals_reached", "goals_believed", "goals_total", "success_rate", "final_goal_error_m",
                    "collision", "nav_time_ratio", "nav_path_ratio"):
            assert col in r, col
        assert r["goals_total"] == 3 and r["success_rate"] == pytest.approx(r["goals_reached"] / 3)
        folder = out / r["dir"]
        assert (folder / "metrics.json").is_file() and (folder / "trajectory.tum").is_file()
        if r["estimator"] != "truth":
            # scored like an open-loop job against the run's truth, with the estimate's files
            assert r["ate_m"] is not None and r["nees_mean"] is not None
            assert (folder / "log.npz").is_file() and (folder / "series.npz").is_file()
    md = (out / "summary.md").read_text()
    assert "goals reached / believed / total" in md and "loop_mission: success rate, estimator × case" in md


def test_the_truth_driven_run_reaches_every_goal_with_ratios_one(nav):
    _, s, _ = nav
    truth = [r for r in s["rows"] if r["estimator"] == "truth"]
    assert len(truth) == len(SEEDS)
    for r in truth:
        assert r["fault"] == "truth-driven" and r["goals_reached"] == r["goals_total"] == 3
        assert r["nav_time_ratio"] == 1.0 and r["nav_path_ratio"] == 1.0 and not r["collision"]
        assert r["ate_m"] is None          # nothing estimated


def test_the_ratios_are_to_the_truth_driven_run_of_the_same_seed(nav):
    out, s, _ = nav
    ref = {r["seed"]: json.loads((out / r["dir"] / "metrics.json").read_text())["navigation"]
           for r in s["rows"] if r["estimator"] == "truth"}
    for r in (r for r in s["rows"] if r["estimator"] != "truth" and r["nav_completed"]):
        n = json.loads((out / r["dir"] / "metrics.json").read_text())["navigation"]
        assert n["reference_time_s"] == ref[r["seed"]]["time_s"]
        assert r["nav_time_ratio"] == pytest.approx(n["time_s"] / ref[r["seed"]]["time_s"], rel=1e-12)
        assert r["nav_path_ratio"] == pytest.approx(n["path_length_m"] / ref[r["seed"]]["path_length_m"], rel=1e-12)


def test_the_success_matrix_is_the_summary_rows_over_the_seeds(nav):
    _, s, _ = nav
    nav_m = s["findings"]["navigation"]["loop_mission"]
    assert set(nav_m["cells"]) == set(RUNNING) and set(nav_m["skipped"]) == {"smoother-batch", "dead-reckoning"}
    for e in RUNNING:
        for c in CASES:
            rows = [r for r in s["rows"] if r["estimator"] == e and r["fault"] == c]
            cell = nav_m["cells"][e][c]
            assert len(rows) == cell["runs"] == len(SEEDS)
            assert cell["goals_reached"] == sum(r["goals_reached"] for r in rows)
            assert cell["goals_total"] == sum(r["goals_total"] for r in rows) == 3 * len(SEEDS)
            assert cell["success_rate"] == pytest.approx(cell["goals_reached"] / cell["goals_total"])
            assert cell["believed_wrongly_runs"] == sum(r["goals_believed"] > r["goals_reached"] for r in rows)
    assert nav_m["truth"]["success_rate"] == 1.0
    st = next(x for x in s["findings"]["statements"] if x["kind"] == "navigation")
    assert st["numbers"]["ekf"]["nominal"] == nav_m["cells"]["ekf"]["nominal"]["success_rate"]
    assert "loop_mission over 2 seeds" in st["text"] and "the truth-driven run 100 %" in st["text"]
    # the open-loop matrices leave the missions to the navigation matrix
    assert "loop_mission" not in s["findings"]["matrices"]
    assert build_findings(s) == s["findings"]


def test_the_report_has_the_navigation_section_with_the_summary_numbers(nav, chromium, tmp_path):  # noqa: F811
    out, s, _ = nav
    page = out / "report.html"
    text = page.read_text()
    assert "id='navigation-loop_mission'" in text and "<a href='#navigation-loop_mission'>" in text
    cells = re.findall(r"data-success='([^']*)' data-reached='(\d+)' data-total='(\d+)' data-wrong='(\d+)' "
                       r"data-case='([^']*)' data-estimator='([^']*)'", text)
    assert len(cells) == len(RUNNING) * len(CASES)
    for rate, reached, total, _wrong, case, est in cells:
        rows = [r for r in s["rows"] if r["estimator"] == est and r["fault"] == case]
        assert int(reached) == sum(r["goals_reached"] for r in rows) and int(total) == 3 * len(SEEDS)
        assert float(rate) == pytest.approx(int(reached) / int(total))
    assert text.count("skipped</td>") == 2 * len(CASES)          # smoother-batch, dead-reckoning: no streaming form
    assert 'alt="loop_mission navigation paths"' in text
    assert "id='loop_mission-nominal'" not in text                # no open-loop case sections for a mission
    got = image_check(chromium, page, tmp_path)
    assert got["n"] == len(re.findall(r"<img ", text)) >= 1 and got["bad"] == [], got
    assert all(w > 100 for w in got["widths"])
