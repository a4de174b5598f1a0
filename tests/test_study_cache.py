"""No repeated work in a study: a worker reads each bag once and checks it once per distinct faults and parameters
(study.cache), every job still gets its own copy, and neither the cache nor the order of jobs changes a result."""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from graphfuse import registry, study
from graphfuse.study import cache
from graphfuse.study.job import make_bag

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "study_tiny.toml"
VOLATILE = ("runtime_s", "job_wall_s")


def _plan(root: Path):
    plan = study.plan_study(study.load_study(TINY), root)
    for b in plan.bags:
        make_bag(b)
    return plan


def _numbers(out_dir: str) -> dict:
    m = json.loads((Path(out_dir) / "metrics.json").read_text())
    return {k: v for k, v in m.items() if k not in VOLATILE}


def _files(out_dir: str) -> dict:
    return {p.name: p.read_bytes() for p in sorted(Path(out_dir).iterdir()) if p.name != "metrics.json"}


@pytest.fixture(scope="module")
def tiny_plan(tmp_path_factory):
    return _plan(tmp_path_factory.mktemp("cache"))


def test_a_worker_reads_and_checks_each_bag_once_and_the_numbers_do_not_change(tiny_plan, tmp_path):
    jobs = tiny_plan.jobs
    assert len({j.bag_path for j in jobs}) == 1 and len(jobs) == 4
    # cold: every job on an empty cache (as when each job read its own bag), in the plan's order
    cold = []
    for j in jobs:
        cache.clear()
        j = dataclasses.replace(j, out_dir=str(tmp_path / "cold" / j.fault))
        assert study.run_job(j)["status"] == "ok"
        cold.append(j)
    # warm: one process, the jobs in the reverse order, the bag read once
    cache.clear()
    warm = []
    for j in reversed(jobs):
        j = dataclasses.replace(j, out_dir=str(tmp_path / "warm" / j.fault))
        assert study.run_job(j)["status"] == "ok"
        warm.append(j)
    assert cache.stats["reads"] == 1 and cache.stats["hits"] == len(jobs) - 1
    # input check once; faulted checks once per distinct faults (nominal and the config variant share one,
    # and it is the input check: no faults, no robot_localization parameters)
    distinct = {json.dumps(list(j.inject), sort_keys=True) for j in jobs}
    assert cache.stats["checks"] == len(distinct) == 3
    assert cache.stats["check_hits"] == 2 * len(jobs) - len(distinct)
    for c, w in zip(cold, reversed(warm)):
        assert _numbers(c.out_dir) == _numbers(w.out_dir), c.fault
        assert _files(c.out_dir) == _files(w.out_dir), c.fault       # trajectories, thinned log and series
    # and what the faults did still shows: the sign flip's faulted check names a finding the nominal one has not
    nominal, flip = (json.loads((Path(c.out_dir) / "metrics.json").read_text())["check"] for c in cold[:2])
    assert nominal["input"] == flip["input"] and nominal["faulted"] != flip["faulted"]


def test_each_job_gets_its_own_copy_of_the_cached_recording(tiny_plan):
    cache.clear()
    bag = cache.cached_bag(tiny_plan.bags[0].bag_path)
    a, b = bag.copy(), bag.copy()
    assert a is not bag.recording and a.topics.keys() == bag.recording.topics.keys()
    imu = a["/imu/data"]
    assert not np.shares_memory(imu.stamp, bag.recording["/imu/data"].stamp)
    before = b["/imu/data"]["angular_velocity"].copy()
    imu["angular_velocity"][:] = 99.0           # a job that writes into its recording
    a.metadata["faults"] = ["scribbled"]
    assert np.array_equal(b["/imu/data"]["angular_velocity"], before)
    assert np.array_equal(bag.copy()["/imu/data"]["angular_velocity"], before)
    assert "faults" not in bag.copy().metadata or bag.copy().metadata["faults"] != ["scribbled"]


def test_a_rewritten_bag_is_read_again_and_only_a_small_number_of_bags_is_kept(tiny_plan, tmp_path):
    cache.clear()
    src = Path(tiny_plan.bags[0].bag_path)
    copies = []
    for k in range(cache.BAG_CACHE_SIZE + 1):
        dst = tmp_path / f"b{k}.mcap"
        shutil.copytree(src, dst)
        copies.append(dst)
        cache.cached_bag(dst)
    assert cache.stats["reads"] == cache.BAG_CACHE_SIZE + 1 and len(cache._bags) == cache.BAG_CACHE_SIZE
    cache.cached_bag(copies[-1])
    assert cache.stats["hits"] == 1
    # the same path, new content (renamed into place, as make_bag and write_bag do): read again
    staged = tmp_path / "staged.mcap"
    shutil.copytree(src, staged)
    shutil.rmtree(copies[-1])
    os.rename(staged, copies[-1])
    cache.cached_bag(copies[-1])
    assert cache.stats["reads"] == cache.BAG_CACHE_SIZE + 2


def test_a_broken_bag_fails_its_job_clearly_and_is_not_cached(tiny_plan, tmp_path):
    cache.clear()
    broken = tmp_path / "broken.mcap"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 5}\n")
    (broken / "broken_0.mcap").write_bytes(b"\x89MCAP0\r\n not a bag")
    j = dataclasses.replace(tiny_plan.jobs[0], bag_path=str(broken), out_dir=str(tmp_path / "job"))
    r = study.run_job(j)
    assert r["status"] == "failed" and str(broken) in r["error"] and "cannot open bag" in r["error"]
    assert not cache._bags and cache.stats["reads"] == 0
    m = json.loads((tmp_path / "job" / "metrics.json").read_text())
    assert m["status"] == "failed" and not (tmp_path / "job" / "log.npz").exists()
    assert not list(tmp_path.rglob(".*.tmp"))


def test_jobs_run_with_one_blas_thread_and_the_caller_keeps_its_own(tiny_plan, tmp_path, monkeypatch):
    before = cache.blas_threads()
    assert before, "numpy's OpenBLAS is not mapped into this process"
    env = os.environ.get("OPENBLAS_NUM_THREADS")
    with cache.single_threaded_blas():
        assert cache.blas_threads() == [1] * len(before) and os.environ["OPENBLAS_NUM_THREADS"] == "1"
        with cache.single_threaded_blas():          # a second job at once (a Dask worker's other thread)
            assert cache.blas_threads() == [1] * len(before)
        assert cache.blas_threads() == [1] * len(before)      # the first one still runs
    assert cache.blas_threads() == before and os.environ.get("OPENBLAS_NUM_THREADS") == env
    seen = []
    real = registry.run_estimator

    def spy(*a, **k):
        seen.append(cache.blas_threads())
        return real(*a, **k)
    monkeypatch.setattr(registry, "run_estimator", spy)
    j = dataclasses.replace(tiny_plan.jobs[0], out_dir=str(tmp_path / "job"))
    assert study.run_job(j)["status"] == "ok"
    assert seen == [[1] * len(before)] and cache.blas_threads() == before
