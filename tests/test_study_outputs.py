"""What a study keeps of a job, and that the smoother's final answer leaves the tool: the smoothed trajectory as a TUM
file evo reproduces the summary's "ATE smoothed" from, and as /odometry/smoothed in `estimate`'s output bag."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from graphfuse import study, summary
from graphfuse.cli import main
from graphfuse.estimate_log import EstimateLog
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.io.tum import read_tum
from graphfuse.sim import load_scenario, simulate
from graphfuse.study.job import PLOT_ROWS, truth_tum_path

ROOT = Path(__file__).resolve().parents[1]
EVO_APE = Path(sys.executable).parent / "evo_ape"


@pytest.fixture(scope="module")
def smoother_study(tmp_path_factory):
    root = tmp_path_factory.mktemp("outputs")
    toml = root / "study_smoothed.toml"
    toml.write_text(f'name = "smoothed"\nscenarios = ["{ROOT / "scenarios" / "straight_turn_straight"}"]\n'
                    'estimators = ["smoother", "ekf"]\nworkers = 2\n[[fault]]\nname = "nominal"\n')
    plan = study.plan_study(study.load_study(toml), root / "results")
    study.write_plan(plan)
    res = study.run_plan(plan, workers=2)
    assert not res.failed, res.failed
    s = summary.write_summary(plan.results_dir)
    return plan, {r["estimator"]: r for r in s["rows"]}


def evo_ape_rmse(reference: Path, estimate: Path) -> float:
    """evo's own command line (the cross-check a user would run), translation APE without alignment."""
    r = subprocess.run([str(EVO_APE), "tum", str(reference), str(estimate), "--no_warnings"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    m = re.search(r"^\s*rmse\s+([0-9.eE+-]+)\s*$", r.stdout, re.M)
    assert m, r.stdout
    return float(m.group(1))


def test_evo_ape_on_the_job_tum_files_reproduces_the_summary_ate_columns(smoother_study):
    plan, rows = smoother_study
    bag = plan.bags[0].bag_path
    truth = truth_tum_path(bag)
    job = plan.results_dir / rows["smoother"]["dir"]
    assert (job / "trajectory_smoothed.tum").is_file()
    assert not (plan.results_dir / rows["ekf"]["dir"] / "trajectory_smoothed.tum").exists()   # no smoothed answer
    # evo associates each estimate stamp with the nearest truth stamp; graphfuse interpolates the estimate at
    # every truth stamp (100 Hz): the same error sampled differently, so they agree to about a percent.
    smoothed = evo_ape_rmse(truth, job / "trajectory_smoothed.tum")
    online = evo_ape_rmse(truth, job / "trajectory.tum")
    assert rows["smoother"]["ate_smoothed_m"] < rows["smoother"]["ate_m"]
    assert smoothed == pytest.approx(rows["smoother"]["ate_smoothed_m"], rel=0.01)
    assert online == pytest.approx(rows["smoother"]["ate_m"], rel=0.01)
    ekf = plan.results_dir / rows["ekf"]["dir"]
    assert evo_ape_rmse(truth, ekf / "trajectory.tum") == pytest.approx(rows["ekf"]["ate_m"], rel=0.01)


def test_the_job_keeps_full_rate_tum_and_thinned_float32_plot_data(smoother_study):
    plan, rows = smoother_study
    job = plan.results_dir / rows["ekf"]["dir"]
    rec = json.loads((job / "metrics.json").read_text())
    log = EstimateLog.load(job / "log.npz")
    full_states, kept = log.meta["thinned"]["states"]
    assert len(read_tum(job / "trajectory.tum")) == full_states > PLOT_ROWS == kept == len(log.states)
    assert log.states.pose.dtype == np.float32 and log.states.t.dtype == np.int64
    assert log.innovations.K is None
    assert rec["metrics"]["online"]["association"]["n_used"] > PLOT_ROWS     # the numbers come from every state
    with np.load(job / "series.npz") as z:
        assert all(len(z[k]) <= PLOT_ROWS for k in z.files if z[k].ndim)
        assert z["online.err"].dtype == np.float32
    # every rejected innovation is kept (up to the cap) even where most rows are thinned away
    sm = EstimateLog.load(plan.results_dir / rows["smoother"]["dir"] / "log.npz")
    assert sm.smoothed is not None and len(sm.smoothed) <= PLOT_ROWS


def test_the_study_bag_is_compressed_and_reads_back_the_same(smoother_study, tmp_path):
    plan, _ = smoother_study
    bag = Path(plan.bags[0].bag_path)
    cached = read_bag(bag)
    fresh = simulate(load_scenario(plan.bags[0].scenario_path), seed=plan.bags[0].seed)
    for name, topic in fresh.topics.items():
        assert np.array_equal(cached[name].stamp, topic.stamp) and np.array_equal(cached[name].recv, topic.recv)
    write_bag(fresh, tmp_path / "plain")
    size = lambda p: sum(f.stat().st_size for f in Path(p).rglob("*") if f.is_file())   # noqa: E731
    assert size(bag) < 0.5 * size(tmp_path / "plain")
    truth = read_tum(truth_tum_path(bag))
    np.testing.assert_allclose(truth.position, fresh["/ground_truth/odom"]["position"], atol=1e-6)


def test_estimate_bag_carries_the_smoothed_trajectory_received_at_the_end(tmp_path):
    rec = simulate(load_scenario(ROOT / "scenarios" / "straight_turn_straight.toml"), seed=2)
    del rec.topics["/scan"]
    bag = tmp_path / "in.mcap"
    write_bag(rec, bag)
    out = tmp_path / "smoother.mcap"
    assert main(["estimate", "smoother", str(bag), "-o", str(out)]) == 0
    res = read_bag(out)
    log = EstimateLog.load(out.with_suffix(".npz"))
    sm = res["/odometry/smoothed"]
    assert len(sm) == len(log.smoothed) > 100
    np.testing.assert_allclose(sm["position"], log.smoothed.pose[:, :3])
    np.testing.assert_array_equal(sm.stamp, log.smoothed.t)
    assert set(sm.recv.tolist()) == {int(max(log.states.t[-1], log.smoothed.t[-1]))}   # known only at the end
    assert not np.allclose(sm["position"], res["/odometry/filtered"]["position"][:len(sm)])
