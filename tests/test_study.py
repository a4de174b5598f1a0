"""The study runner: study files, job keys, the local pool and Dask, reruns, Ctrl-C, the summary, and the committed
baseline of the default study (a subset rerun must give the same numbers, and the fault effects must show)."""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from graphfuse import registry, study, summary
from graphfuse.config import ConfigError
from graphfuse.io.tum import read_tum

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "study_tiny.toml"
DEFAULT = ROOT / "scenarios" / "study_default.toml"
BASELINE = ROOT / "results" / "default" / "summary.json"


def write_study(tmp_path: Path, text: str, name: str = "study_x.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = f'scenarios = ["{ROOT / "scenarios" / "straight_turn_straight.toml"}"]\n'


# --------------------------------------------------------------------------------------------- study files
@pytest.mark.parametrize("text, needle", [
    (BASE + "colour = 1\n", "unknown key 'colour'"),
    (BASE + "workers = 0\n", "workers: expected a value >= 1, found int 0"),
    (BASE + 'workers = "two"\n', "workers: expected an integer, found str 'two'"),
    ('scenarios = ["nope"]\n', "scenarios[0]: expected an existing file, found 'nope'"),
    (BASE + '[[fault]]\nname = "a"\ninject = ["dropout imu=5:2"]\n', "fault[0].inject[0]"),
    (BASE + '[[fault]]\nname = "a"\ninject = ["teleport imu"]\n', "unknown fault kind 'teleport'"),
    (BASE + '[[fault]]\nname = "a"\n[[fault]]\nname = "a"\n', "fault[1].name: expected a unique case name"),
    (BASE + '[[fault]]\nname = "../up"\n', "fault[0].name: expected a folder name"),
    (BASE + '[estimator.ekf]\nconfig = 3\n', "estimator.ekf.config: expected a string, found int 3"),
    (BASE + '[estimator.ekf]\nsize = 3\n', "estimator.ekf: unknown key 'size'"),
    (BASE + '[[fault]]\nname = "a"\n[fault.estimator.ekf]\nconfig = "missing.yaml"\n',
     "fault[0].estimator.ekf.config: expected an existing file, found 'missing.yaml'"),
    (BASE + '[evaluation]\nconfidence = 2.0\n', "evaluation.confidence: expected a value <= 0.9999, found float 2.0"),
])
def test_study_file_errors_name_file_key_expected_found(tmp_path, text, needle):
    p = write_study(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        study.load_study(p)
    assert str(p) in str(e.value) and needle in str(e.value), str(e.value)


def test_default_study_runs_every_estimator_and_skips_one_that_fails_to_import(monkeypatch):
    real_available, real_get = registry.available, registry.get

    def get(name):
        if name == "broken":
            raise ImportError("No module named 'not_there'")
        return real_get(name)

    monkeypatch.setattr(registry, "available", lambda: real_available() + ["broken"])
    monkeypatch.setattr(registry, "get", get)
    st = study.load_study(DEFAULT)
    plan = study.plan_study(st, "/nonexistent-results")
    # the default study names every registered estimator but smoother+td (its own study: its cost)
    assert set(plan.estimators) == set(real_available()) - {"broken", "smoother+td"}
    everything = study.plan_study(dataclasses.replace(st, estimators=["*"]), "/nonexistent-results")
    assert everything.estimators == real_available()
    assert any("estimator 'broken' skipped" in n and "not_there" in n for n in everything.notes)
    assert {j.scenario for j in plan.jobs} == {"straight_turn_straight", "loop", "corridor"}
    assert [f.name for f in st.faults] == ["nominal", "imu_sign_flip", "imu_offset_100ms", "imu_dropout_10s",
                                          "imu_r_x10", "duplicated_wheel"]
    # duplicated_wheel is a config variant: run only by the estimators that have one, the others are "n/a"
    dup = {j.estimator for j in plan.jobs if j.fault == "duplicated_wheel"}
    assert dup == {"ekf", "ekf+bias", "smoother", "smoother-fixed-lag", "smoother-batch"} & set(plan.estimators)
    assert all(("duplicated_wheel", e) in plan.not_applicable for e in set(plan.estimators) - dup)
    for j in plan.jobs:        # "{scenario}" in an option is replaced by the job's own scenario file
        assert all("{scenario}" not in str(v) for _, v in j.options)
    cfg = {j.config_path for j in plan.jobs if j.fault == "duplicated_wheel"}
    assert cfg == {str(ROOT / "baselines" / "ekf" / "configs" / "sim_rover_duplicated.yaml")}


def test_job_key_changes_with_each_input(tmp_path):
    scen = tmp_path / "s.toml"
    scen.write_text((ROOT / "scenarios" / "straight_turn_straight.toml").read_text())
    p = write_study(tmp_path, TINY.read_text().replace("../../scenarios/straight_turn_straight", str(scen)))
    keys = {j.fault: j.key for j in study.plan_study(study.load_study(p), tmp_path / "r").jobs}
    assert len(set(keys.values())) == len(keys)           # every case its own key
    again = {j.fault: j.key for j in study.plan_study(study.load_study(p), tmp_path / "r").jobs}
    assert again == keys                                   # deterministic
    scen.write_text(scen.read_text() + "\n# a comment changes the content\n")
    changed = {j.fault: j.key for j in study.plan_study(study.load_study(p), tmp_path / "r").jobs}
    assert all(changed[f] != keys[f] for f in keys)
    p.write_text(p.read_text().replace("q_yaw = 0.01", "q_yaw = 0.02"))
    opt = {j.fault: j.key for j in study.plan_study(study.load_study(p), tmp_path / "r").jobs}
    assert opt["slow_variant"] != changed["slow_variant"] and opt["nominal"] == changed["nominal"]


# --------------------------------------------------------------------------------------------- the tiny study
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    plan = study.plan_study(study.load_study(TINY), root)
    study.write_plan(plan)
    res = study.run_plan(plan, workers=2)
    summary.write_summary(plan.results_dir)
    return plan, res


def test_tiny_study_writes_the_layout_and_sane_results(tiny):
    plan, res = tiny
    assert len(plan.jobs) == 4 and not res.failed, res.failed     # the estimator never saw truth, or it fails
    for j in plan.jobs:
        d = Path(j.out_dir)
        assert d == plan.results_dir / "straight_turn_straight" / j.fault / "dead-reckoning"
        for f in study.JOB_FILES:
            assert (d / f).is_file(), f
        m = json.loads((d / "metrics.json").read_text())
        assert m["status"] == "ok" and m["job"]["key"] == j.key
        assert len(read_tum(d / "trajectory.tum")) > 1000 and m["metrics"]["online"]["association"]["n_used"] > 1000
    assert not list(plan.results_dir.rglob(".*.tmp"))
    rows = {r["fault"]: r for r in json.loads((plan.results_dir / "summary.json").read_text())["rows"]}
    assert set(rows) == {"nominal", "imu_sign_flip", "imu_dropout_10s", "slow_variant"}
    # the dropout window reached the metrics, from the fault spec recorded in the metadata
    drop = json.loads((plan.results_dir / "straight_turn_straight" / "imu_dropout_10s" / "dead-reckoning" /
                       "metrics.json").read_text())
    assert drop["fault_windows_s"] == [[12.0, 22.0]]
    assert rows["imu_dropout_10s"]["sigma_yaw_t1_rad"] > rows["imu_dropout_10s"]["sigma_yaw_t0_rad"]
    # dead reckoning ignores the IMU: the pose is identical under a sign flip, the IMU innovation is not
    assert rows["imu_sign_flip"]["ate_m"] == rows["nominal"]["ate_m"]
    assert rows["imu_sign_flip"]["nis_mean_per_dof_max"] > 10 * rows["nominal"]["nis_mean_per_dof_max"]
    # a larger q_yaw: same trajectory, wider yaw sigma, lower NEES
    assert rows["slow_variant"]["heading_final_sigma_rad"] > 2 * rows["nominal"]["heading_final_sigma_rad"]
    assert rows["slow_variant"]["nees_mean"] < rows["nominal"]["nees_mean"]
    md = (plan.results_dir / "summary.md").read_text()
    assert md.count("| straight_turn_straight |") == 4 and "dead-reckoning" in md


def test_rerun_skips_unchanged_jobs(tiny):
    plan, _ = tiny
    before = {j.key: (Path(j.out_dir) / "metrics.json").stat().st_mtime_ns for j in plan.jobs}
    res = study.run_plan(plan, workers=2)
    assert res.skipped == len(plan.jobs) and res.ran == []
    assert {j.key: (Path(j.out_dir) / "metrics.json").stat().st_mtime_ns for j in plan.jobs} == before


@pytest.mark.parametrize("processes", [False, True], ids=["in-process", "worker-processes"])
def test_dask_cluster_gives_the_same_numbers_as_the_local_pool(tiny, tmp_path, processes):
    """`graphfuse run --scheduler`: the tiny study, plus a case that injects what another one does (the same job
    inputs, its own folder: two tasks, not one), on a LocalCluster; every number and file equals the local run's."""
    distributed = pytest.importorskip("distributed")
    plan, _ = tiny
    text = TINY.read_text().replace("../../scenarios/straight_turn_straight",
                                    str(ROOT / "scenarios" / "straight_turn_straight.toml"))
    text += '\n[[fault]]\nname = "imu_sign_flip_again"\ninject = ["imu-sign z"]\n'
    other = study.plan_study(study.load_study(write_study(tmp_path, text, "study_tiny.toml")), tmp_path / "r")
    study.write_plan(other)
    again = {j.fault: j for j in other.jobs}
    assert again["imu_sign_flip_again"].key == again["imu_sign_flip"].key
    with distributed.LocalCluster(n_workers=2 if processes else 1, threads_per_worker=1 if processes else 2,
                                  processes=processes, dashboard_address=None) as c:
        res = study.run_plan(other, scheduler=c.scheduler_address)
    assert len(res.ran) == len(plan.jobs) + 1 and not res.failed, res.failed
    summary.write_summary(other.results_dir)
    local = {r["fault"]: summary.comparable(r) for r in summary.build_summary(plan.results_dir)["rows"]}
    dask = {r["fault"]: summary.comparable(r) for r in summary.build_summary(other.results_dir)["rows"]}
    assert set(dask) == set(local) | {"imu_sign_flip_again"}
    for fault, row in dask.items():
        want = local[fault.replace("_again", "")]
        assert {k: v for k, v in row.items() if k not in ("fault", "dir")} == \
            {k: v for k, v in want.items() if k not in ("fault", "dir")}, fault
    here = {j.fault: Path(j.out_dir) for j in plan.jobs}
    for j in other.jobs:
        ref = here[j.fault.replace("_again", "")]
        mine, theirs = (json.loads((d / "metrics.json").read_text()) for d in (Path(j.out_dir), ref))
        for k in ("metrics", "check", "diagnostics", "faults_applied", "fault_windows_s", "start_ns", "end_ns"):
            assert mine.get(k) == theirs.get(k), (j.fault, k)
        for f in study.JOB_FILES[1:]:        # the trajectory, the thinned log and series: byte for byte
            assert (Path(j.out_dir) / f).read_bytes() == (ref / f).read_bytes(), (j.fault, f)


def _slow_tiny_study_running(tmp_path):
    """`graphfuse run` of the tiny study with 3 s jobs, in a subprocess, once its first job has finished:
    (process, study file, results root, its output folder, the environment it runs in)."""
    text = TINY.read_text().replace("../../scenarios/straight_turn_straight",
                                    str(ROOT / "scenarios" / "straight_turn_straight.toml"))
    text = text.replace('entry = "_dead_reckoning:DEAD_RECKONING"',
                        'entry = "_dead_reckoning:DEAD_RECKONING"\noptions = { sleep_s = 3.0 }')
    p = write_study(tmp_path, text, "study_tiny.toml")
    results = tmp_path / "results"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])}
    # as from a terminal, where Ctrl-C reaches the command: a test run started in the background of a shell
    # without job control inherits SIGINT ignored, and Python keeps an ignored SIGINT ignored
    proc = subprocess.Popen([sys.executable, "-m", "graphfuse", "run", str(p), "--results", str(results),
                             "--no-report"], env=env, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    out = results / "tiny"
    deadline = time.monotonic() + 300          # a safety net against a hang, not a speed bound
    while not list(out.rglob("metrics.json")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the study finished before it could be interrupted: " + proc.stderr.read()
    return proc, p, results, out, env


def test_ctrl_c_keeps_finished_jobs_and_leaves_no_partial_folder(tmp_path):
    proc, p, results, out, _env = _slow_tiny_study_running(tmp_path)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not list(out.rglob(".*.tmp")), "a temporary folder was left"
    finished = [d.parent for d in out.rglob("metrics.json")]
    assert 1 <= len(finished) < 4
    for d in finished:
        assert all((d / f).is_file() for f in study.JOB_FILES)
    for d in out.glob("straight_turn_straight/*/dead-reckoning"):
        assert d in finished                   # no job folder without its results
    study._CODE_CACHE.clear()      # hash the sources as the interrupted run just did (others may edit them)
    plan = study.plan_study(study.load_study(p), results)
    res = study.run_plan(plan, workers=2)
    assert res.skipped == len(finished) and len(res.ran) == 4 - len(finished) and not res.failed


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"     # a zombie has exited
    except OSError:
        return False


def _children(pid: int) -> list[int]:
    """Every live descendant of `pid` (from /proc)."""
    kids, frontier = [], [pid]
    procs = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                procs[int(d)] = (int(fields[1]), fields[0])        # parent pid, state
            except OSError:
                continue
    while frontier:
        p = frontier.pop()
        for c, (ppid, state) in procs.items():
            if ppid == p and state != "Z":
                kids.append(c)
                frontier.append(c)
    return kids


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_sigterm_and_sighup_stop_every_worker_and_leave_nothing_partial(tmp_path, sig, code):
    """Before: SIGTERM or SIGHUP left the worker processes running for ever. Now the run unwinds as for Ctrl-C:
    exit 128 + signal, one line, no worker left, no temporary folder, finished jobs kept."""
    proc, p, results, out, env = _slow_tiny_study_running(tmp_path)
    workers = _children(proc.pid)
    assert workers, "no worker processes seen"
    # a second run of the same study while this one runs: refused, not interleaved
    second = subprocess.run([sys.executable, "-m", "graphfuse", "run", str(p), "--results", str(results),
                             "--no-report"], env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 2 and "another graphfuse run of this study is running" in second.stderr
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == code, err
    assert f"stopped by {signal.Signals(sig).name}" in err and "Traceback" not in err
    deadline = time.monotonic() + 30      # multiprocessing's resource tracker exits once its pipe closes
    while any(_running(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [w for w in workers if _running(w)]
    assert not alive, f"workers left running: {alive}"
    assert not list(out.rglob(".*.tmp")), "a temporary folder was left"


def test_kill_9_leaves_no_worker_running_and_the_next_run_finishes_the_study(tmp_path):
    """kill -9 gives the run no chance to stop its workers: the kernel stops them (they would otherwise go on
    writing into the results folder), and the next run removes the killed run's temporary folders, keeps its
    finished jobs and does the rest."""
    proc, p, results, out, env = _slow_tiny_study_running(tmp_path)
    workers = _children(proc.pid)
    assert workers, "no worker processes seen"
    proc.kill()
    proc.wait(timeout=300)
    proc.stderr.close()
    deadline = time.monotonic() + 30
    while any(_running(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [w for w in workers if _running(w)]
    assert not alive, f"workers left running after kill -9: {alive}"
    finished = [d.parent for d in out.rglob("metrics.json")]
    again = subprocess.run([sys.executable, "-m", "graphfuse", "run", str(p), "--results", str(results),
                            "--no-report"], env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert not list(out.rglob(".*.tmp")), "a temporary folder was left"
    assert len(list(out.rglob("metrics.json"))) == 4 and len(finished) >= 1
    on_disk = sum(f.stat().st_size for f in out.rglob("*") if f.is_file()) / 1e6
    said = re.search(r": ([0-9.]+) MB in all: bags ([0-9.]+) MB", again.stderr)     # the run says its size
    assert said and float(said.group(1)) == pytest.approx(on_disk, abs=0.051), again.stderr


# --------------------------------------------------------------------------------------------- the baseline
SUBSET_ESTIMATORS = ("ekf", "ekf+bias", "smoother", "amcl")
IMU_FUSING = ("ekf", "ekf+bias", "smoother")      # the IMU faults' effects are asserted on these


@pytest.fixture(scope="module")
def baseline_rerun(tmp_path_factory):
    """straight_turn_straight x every case x SUBSET_ESTIMATORS of the default study, rerun now."""
    assert BASELINE.is_file(), f"{BASELINE} is missing: run `graphfuse run` and commit results/default/summary.*"
    base = json.loads(BASELINE.read_text())
    names = [e for e in SUBSET_ESTIMATORS if e in base["estimators"] and e in registry.available()]
    plan = study.plan_study(study.load_study(DEFAULT), tmp_path_factory.mktemp("baseline"))
    plan = dataclasses.replace(plan, jobs=[j for j in plan.jobs if j.scenario == "straight_turn_straight"
                                           and j.estimator in names])
    study.write_plan(plan)
    res = study.run_plan(plan, workers=2)
    assert not res.failed, res.failed
    now = {(r["fault"], r["estimator"]): r for r in summary.build_summary(plan.results_dir)["rows"]}
    then = {(r["fault"], r["estimator"]): r for r in base["rows"] if r["scenario"] == "straight_turn_straight"}
    return now, then, names


def _close(a, b, path=""):
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9), f"{path}: {a} != {b}"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def test_rerun_matches_the_committed_baseline(baseline_rerun):
    now, then, _ = baseline_rerun
    assert now, "no job of the subset"
    for key, row in now.items():
        assert key in then, f"{key} is not in the committed baseline"
        _close(summary.comparable({k: v for k, v in row.items() if k != "stale"}),
               summary.comparable({k: v for k, v in then[key].items() if k != "stale"}), str(key))


def test_fault_effects_show_in_the_summary(baseline_rerun):
    now, _, names = baseline_rerun
    for e in (n for n in names if n in IMU_FUSING):
        nom, flip, off = now[("nominal", e)], now[("imu_sign_flip", e)], now[("imu_offset_100ms", e)]
        if flip.get("resets"):
            # an estimator with failure detection (the smoother) must catch the sign flip, say so (resets), and
            # keep its heading by no longer fusing the IMU it cannot explain
            assert nom.get("resets") == 0 and flip["resets"] >= 1, e
            assert abs(flip["heading_final_rad"]) < math.radians(20), e
        else:
            # sign flip, no gating: NIS far outside its band, heading error up
            if all(s["accepted"] == 1.0 for s in flip["nis"].values()):
                assert flip["nis_mean_per_dof_max"] > 10 * nom["nis_mean_per_dof_max"], e
            assert abs(flip["heading_final_rad"]) > max(3 * abs(nom["heading_final_rad"]), math.radians(20)), e
        # +100 ms IMU offset: the turn lag grows by about the offset, the wheel yaw innovations turn coloured
        assert off["lag_s"] > nom["lag_s"] + 0.05, e
        wheel = [k for k in nom["innovation_rho1_yaw"] if "wheel" in k or "odom" in k]
        assert wheel and all(off["innovation_rho1_yaw"][k] > nom["innovation_rho1_yaw"][k] + 0.15 for k in wheel), e
        # 10 s IMU dropout: sigma grows across it, the recovery is reported
        drop = now[("imu_dropout_10s", e)]
        assert drop["sigma_yaw_t1_rad"] > 1.5 * drop["sigma_yaw_t0_rad"], e
        assert "recovery_nees_s" in drop and drop["recovered"] is not None, e
        # IMU R x10: error and NEES both reported; in the filters the IMU weighs less, so the yaw rate follows the
        # turn later (measured: the smoother's keyframe yaw rate does not lag, so no direction is asserted there)
        rx = now[("imu_r_x10", e)]
        assert rx["ate_m"] is not None and rx["nees_mean"] is not None
        if e.startswith("ekf"):
            assert rx["lag_s"] > nom["lag_s"] + 0.005, e
    if "smoother" in names and "ekf" in names:
        # the smoother estimates the gyro bias; the plain EKF has none and its heading drifts
        sm, ekf = now[("nominal", "smoother")], now[("nominal", "ekf")]
        assert abs(sm["gyro_bias_error_z"]) < 3 * sm["gyro_bias_sigma_z"]
        assert abs(sm["heading_final_rad"]) < 0.25 * abs(ekf["heading_final_rad"])


def test_kidnapped_study_amcl_relocalises_and_dead_reckoning_cannot(tmp_path):
    """The kidnapped study: recovery is measured from the kidnap instant (truth metadata). The particle filter
    re-localises against the map within 20 s; the EKF and the smoother have no global sensor and never do."""
    st = study.load_study(ROOT / "scenarios" / "study_kidnapped.toml")
    plan = study.plan_study(st, tmp_path)
    plan = dataclasses.replace(plan, jobs=[j for j in plan.jobs if j.estimator in ("amcl", "ekf+bias", "smoother")])
    study.write_plan(plan)
    res = study.run_plan(plan, workers=2)
    assert not res.failed, res.failed
    rows = {r["estimator"]: r for r in summary.build_summary(plan.results_dir)["rows"]}
    assert set(rows) == {"amcl", "ekf+bias", "smoother"}
    assert rows["amcl"]["recovered"] and rows["amcl"]["recovery_position_s"] < 20.0
    for name in ("ekf+bias", "smoother"):
        assert not rows[name]["recovered"] and rows[name]["recovery_position_s"] is None, rows[name]
    m = json.loads((plan.results_dir / rows["amcl"]["dir"] / "metrics.json").read_text())
    assert m["fault_windows_s"] == [[40.0, 40.0]]          # the kidnap instant, from the scenario


def test_a_renamed_metrics_field_fails_where_the_summary_declares_its_columns(monkeypatch):
    """Before: renaming a metrics field silently blanked its summary column (the row read None). Now every column
    is a typed path into the job record, checked on import: the rename fails there, naming path and field."""
    from graphfuse import metrics
    renamed = dataclasses.make_dataclass(
        "Ate", [("rmse_m" if f.name == "rmse" else f.name, f.type, dataclasses.field(default=None))
                for f in dataclasses.fields(metrics.Ate)])
    renamed.__module__ = metrics.Ate.__module__     # its annotations resolve as the real one's do
    # TrajectoryMetrics' annotation "Ate" resolves in the module that defines TrajectoryMetrics
    where = sys.modules[metrics.TrajectoryMetrics.__module__]
    assert where.Ate is metrics.Ate
    monkeypatch.setattr(where, "Ate", renamed)
    with pytest.raises(TypeError, match=r"'metrics.online.ate.rmse': Ate has no field 'rmse'"):
        summary.declared_paths()
    monkeypatch.undo()
    numbers, _ = summary.declared_paths()
    assert numbers["ate_m"] == ("metrics", "online", "ate", "rmse")
