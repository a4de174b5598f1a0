"""The input-contract checker: diagnose a Recording before anything is fused.

`check_recording(rec, rl_params=None, timeout_s=None, ..., limits=None) -> CheckReport`. A report is a list of
findings, each with a level (ok / warn / error), the topic it is about ("" for the whole bag), a stable code, a
readable message and the measured values (JSON-serialisable), plus per-topic statistics.

- report.py: CheckReport, Finding, LEVELS.
- limits.py: CheckLimits, every threshold a rule applies (unit and reason per field); LIMITS, the defaults.
- signals.py: the maths on plain arrays, knowing nothing of bags, files or the CLI (stamp_stats, find_gaps,
  covariance_stats, estimate_time_offset, find_spikes, stationary_segments, mean_with_sigma, tf_owners, ...).
- rule.py: Rule, what a rule declares about itself; the `rule` decorator.
- rules_bag.py, rules_topics.py, rules_tf.py, rules_imu.py, rules_odometry.py, rules_config.py: the rules, by
  subject.
- checker.py: the context the rules read, RULES in the order they run, check_recording.

Ground-truth topics (/ground_truth/...) are evaluation-only: they are listed, never checked as inputs.
`graphfuse check --list` prints every rule with its codes and thresholds.
"""
from graphfuse.contracts.checker import RULES, check_recording
from graphfuse.contracts.limits import GRAVITY, LIMITS, CheckLimits
from graphfuse.contracts.report import LEVELS, CheckReport, Finding
from graphfuse.contracts.rule import Rule
from graphfuse.contracts.rules_config import KIND_TYPES, POSE_RATE_PAIRS
from graphfuse.contracts.rules_topics import LATCHED_TOPICS, WORLD_FRAMES
from graphfuse.contracts.signals import (
    OffsetEstimate,
    TfOwner,
    covariance_stats,
    despike,
    estimate_time_offset,
    find_gaps,
    find_spikes,
    mean_with_sigma,
    median5,
    mount_yaw_fit,
    pose_rates,
    speed_jumps,
    stamp_stats,
    stationary_segments,
    tf_owners,
    wheel_yaw_rate,
)

__all__ = [
    "GRAVITY", "KIND_TYPES", "LATCHED_TOPICS", "LEVELS", "LIMITS", "POSE_RATE_PAIRS", "RULES", "WORLD_FRAMES",
    "CheckLimits", "CheckReport", "Finding", "OffsetEstimate", "Rule", "TfOwner", "check_recording",
    "covariance_stats", "despike", "estimate_time_offset", "find_gaps", "find_spikes", "mean_with_sigma", "median5",
    "mount_yaw_fit", "pose_rates", "speed_jumps", "stamp_stats", "stationary_segments", "tf_owners",
    "wheel_yaw_rate",
]
