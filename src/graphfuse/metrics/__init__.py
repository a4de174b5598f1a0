"""Evaluation maths: error AND consistency of an EstimateLog against ground truth.

Pure functions on arrays; no files, CLI or plots (evo's core, split by role). Results are dataclasses whose
`to_dict()` gives plain JSON-ready data (floats, lists, None for NaN) so two runs can be saved and compared.

Conventions
- Errors are estimate minus truth, e = x_hat - x, with angle components wrapped to [-pi, pi).
- Covariances are the EstimateLog's WORLD-frame pose_cov over (x y z roll pitch yaw) (robot_localization's
  convention). A smoother's marginals are body-frame (gtsam `Logmap(est^-1 * truth)`); the smoother converts them
  to this world frame *before logging* (position block rotated by R, yaw unchanged for a planar rover), so every
  estimator's NEES here is computed in the frame its covariance claims.
- Planar consistency is judged on (x, y, yaw): e3 = [ex, ey, e_yaw], P3 = pose_cov[[0,1,5]][:, [0,1,5]].
- Time: int64 ns at rest; float seconds inside the maths; reported times are seconds.

Modules, by role (everything is re-exported here: `from graphfuse.metrics import evaluate` etc.)
- records: the _Record base (to_dict), to_json, NS       - options: EvaluationOptions
- truth: Truth, truth_from_recording                      - association: associate (time association), pose_error
- trajectory: SE(2) alignment, ATE, RPE, heading, smoothness  - consistency: chi-square bands, NEES, coverage
- innovations: NIS, innovation bias and whiteness        - dynamics: turn lag, dropout recovery, bias error, age
- endpoint: the end-point error against a target (a peer's regression criterion; no truth needed)
- navigation: NavigationResult of a closed-loop mission (goals reached by belief and truly, collisions, ratios
  to the truth-driven run)
- evaluation: TrajectoryMetrics / evaluate_states, Metrics / evaluate (the records' annotations resolve there)
"""
from __future__ import annotations

from graphfuse.metrics.records import NS, to_json, _Record as _Record, _series as _series
from graphfuse.metrics.options import EvaluationOptions
from graphfuse.metrics.truth import Truth, truth_from_recording, _sorted_unique as _sorted_unique
from graphfuse.metrics.association import (associate, Association, pose_error, _bracket as _bracket, _lerp as _lerp,
                                           _lerp_pose as _lerp_pose)
from graphfuse.metrics.trajectory import (align_se2, Ate, ate, distance_pairs, Heading, heading, Rpe, rpe,
                                          SE2Alignment, Smoothness, smoothness, _se3 as _se3)
from graphfuse.metrics.consistency import (chi2_band, Consistency, consistency, Coverage, coverage, nees_over_runs,
                                           nees_values, RunsConsistency, SIGMA_MASS)
from graphfuse.metrics.innovations import (autocorrelation, innovation_components, innovation_stats, InnovationStats,
                                           nis_stats, NisStats)
from graphfuse.metrics.dynamics import (bias_error, BiasError, dropout_recovery, DropoutRecovery, Recovery,
                                        recovery_time, transform_age, TransformAge, turn_lag, turn_lag_signals,
                                        TurnLag, yaw_rate, _age_summary as _age_summary,
                                        _rate_from_yaw as _rate_from_yaw)
from graphfuse.metrics.endpoint import end_point, EndPoint, EndTarget
from graphfuse.metrics.navigation import GoalOutcome, NavigationResult, navigation_result
from graphfuse.metrics.evaluation import evaluate, evaluate_states, Metrics, TrajectoryMetrics, XY_YAW

__all__ = [
    "NS", "to_json", "EvaluationOptions", "Truth", "truth_from_recording", "associate", "Association", "pose_error",
    "align_se2", "Ate", "ate", "distance_pairs", "Heading", "heading", "Rpe", "rpe", "SE2Alignment", "Smoothness",
    "smoothness", "chi2_band",
    "Consistency", "consistency", "Coverage", "coverage", "nees_over_runs", "nees_values", "RunsConsistency",
    "SIGMA_MASS", "autocorrelation", "innovation_components", "innovation_stats", "InnovationStats", "nis_stats",
    "NisStats", "bias_error", "BiasError", "dropout_recovery", "DropoutRecovery", "Recovery", "recovery_time",
    "transform_age", "TransformAge", "turn_lag", "turn_lag_signals", "TurnLag", "yaw_rate", "evaluate",
    "evaluate_states", "Metrics", "TrajectoryMetrics", "XY_YAW", "end_point", "EndPoint", "EndTarget",
    "GoalOutcome", "NavigationResult", "navigation_result",
]
