"""Studies: scenarios x faults x estimators x seeds, run as pure jobs.

A study file (TOML, validated like every graphfuse config: errors name the file, the key, what was expected and
what was found):

    name = "default"                       # results go to <results>/<name>/
    description = "..."
    scenarios = ["straight_turn_straight", "loop.toml"]   # scenario files, relative to this file (.toml optional)
    seeds = []                             # empty: each scenario's own seed
    estimators = ["*"]                     # "*": every registered estimator (one that fails to import is skipped
                                           # with a note); or names
    [estimator.ekf]                        # optional base configuration of one estimator
    config = "../baselines/ekf/configs/sim_rover.yaml"   # relative to this file; absent: the estimator's default
    options = { record_gain = false }      # keyword options for load_config; "{scenario}" in a string option is
                                           # the job's scenario file (e.g. amcl's map drawn from its world)
    entry = "pkg.module:OBJECT"            # optional: an estimator object not (yet) registered as an entry point

    [evaluation]                           # optional graphfuse.metrics.EvaluationOptions
    max_gap_s = 0.5

    [[fault]]                              # one "fault" case: data faults and/or estimator config variants
    name = "imu_dropout"                   # the results folder name
    inject = ["dropout imu=12:22"]         # graphfuse.faults specs (strings or tables), applied in order
    [fault.estimator.ekf]                  # a config variant for this case (overrides the base config/options)
    options = { imu_variance_scale = 10.0 }

    [[recording]]                          # a recorded bag (ROS 1 or ROS 2); `scenarios` may then be empty
    name = "jackal_test2"                  # results/<study>/<name>/recorded/<estimator>/
    bag = "../../shared/data/robot_localization/test2.bag"   # relative to this file; absent: skipped with a note
    estimators = ["ekf", "smoother"]
    [recording.estimator.ekf]              # config / options / entry, as [estimator.X]
    config = "../../shared/data/robot_localization/test_ekf_localization_node_bag2.yaml"
    [recording.reference]                  # optional: one trajectory (truth_topic = "/topic" of the bag, split off
    target = [1.0206, 3.4292, 0.7419]      # before the estimator runs, or tum = "file.tum") and/or an end-point
    tolerance = 0.1383                     # target with its tolerance (m); frame, what: what the reference is

A scenario with a [mission] table is driven closed loop (graphfuse.study.navigation): per seed one truth-driven
job (<mission>/truth-driven/truth/, steered on the true pose: the upper bound) and per case x estimator one job on
the estimator's streaming form, with the case's faults applied causally; an estimator without a streaming form is
skipped with a note, a case with a fault that is not causal does not apply (a note).

A case that only changes estimator configs (no `inject`) does not apply to an estimator it gives no variant for:
that cell is reported as "n/a", never silently run as a copy of the nominal case.

Jobs. Every (scenario, seed, fault, estimator) is a `Job`: a plain picklable record of its inputs. Its key is a
hash of the scenario file's content, the seed, the fault specs, the estimator (name, entry, config file content,
options), the evaluation options and the code version (a hash of the source files of graphfuse and of the
estimator's top-level package). `run_job` is pure: it reads the scenario's cached bag, checks it, injects the
faults, runs the estimator (truth split off first), evaluates, and renames the complete job folder into place
(`atomic_path`), so an interrupted job leaves nothing. A rerun skips a job whose folder holds the same key.
Jobs run on a local process pool, or with `scheduler` on a Dask distributed cluster (`Client(address)`; the
workers must see the same file system and have graphfuse installed).

The package, by role: `spec` (the study file: dataclasses, load_study, scenario and study names), `plan` (code
version, job keys, Job / BagJob / Plan, plan_study, is_done, write_plan), `job` (run_job, make_bag), `recorded` and `navigation` (the
recorded-bag and closed-loop jobs), `executors`
(LocalExecutor, DaskExecutor, the workers' signal handling) and `runner` (study_lock, run_plan). Every name is
re-exported here: `graphfuse.study.X` is what callers use.
"""
from __future__ import annotations

from graphfuse.study.executors import DaskExecutor, LocalExecutor
from graphfuse.study.job import JOB_FILES, NS, event_windows, make_bag, run_job
from graphfuse.study.plan import _CODE_CACHE as _CODE_CACHE
from graphfuse.study.plan import (
    RECORDED,
    TRUTH,
    TRUTH_DRIVEN,
    BagJob,
    Job,
    Plan,
    code_version,
    is_done,
    job_key,
    load_estimator,
    plan_study,
    read_metrics,
    resolve_estimators,
    write_plan,
)
from graphfuse.study.runner import RunResult, remove_stale_temporaries, run_plan, study_lock
from graphfuse.study.spec import (
    DEFAULT_STUDY,
    ESTIMATOR_SCHEMA,
    EVALUATION_SCHEMA,
    FAULT_SCHEMA,
    PACKAGE_DIR,
    RECORDING_SCHEMA,
    REFERENCE_SCHEMA,
    REPO_ROOT,
    STUDY_SCHEMA,
    VARIANT_SCHEMA,
    EstimatorSpec,
    FaultCase,
    RecordingSpec,
    ReferenceSpec,
    Study,
    find_default_study,
    load_study,
    named_toml,
    toml_names,
)

__all__ = [
    "BagJob", "DEFAULT_STUDY", "DaskExecutor", "ESTIMATOR_SCHEMA", "EVALUATION_SCHEMA", "EstimatorSpec", "FAULT_SCHEMA",
    "FaultCase", "JOB_FILES", "Job", "LocalExecutor", "NS", "PACKAGE_DIR", "Plan", "REPO_ROOT", "RunResult",
    "STUDY_SCHEMA", "Study", "RECORDED", "TRUTH", "TRUTH_DRIVEN", "RECORDING_SCHEMA", "REFERENCE_SCHEMA", "RecordingSpec", "ReferenceSpec", "VARIANT_SCHEMA", "code_version", "event_windows", "find_default_study", "is_done",
    "job_key", "load_estimator", "load_study", "make_bag", "named_toml", "plan_study", "read_metrics",
    "remove_stale_temporaries", "resolve_estimators", "run_job", "run_plan", "study_lock", "toml_names", "write_plan",
]
