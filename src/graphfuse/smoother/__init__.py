"""GTSAM smoother for a ground rover: wheel odometry + IMU preintegration with a bias state.

Registry entries: `smoother` (iSAM2), `smoother-fixed-lag` (IncrementalFixedLagSmoother), `smoother-batch`
(Levenberg-Marquardt over the whole graph, the offline reference). The estimator name picks the solver.
`smoother-scan`: iSAM2 with scan-match factors and loop closures (graphfuse.scanmatch). `smoother-guarded`: iSAM2
with the sensor-health monitor (graphfuse.sensor_health; `[guard]`). `smoother+td`: iSAM2 with the online IMU-to-
odometry time-offset state (smoother/time_offset.py; `[time_offset]`).

Streaming (graphfuse.streaming, smoother/streaming.py): `smoother` and `smoother-fixed-lag` have `stream(static,
config)`, and their batch run is that loop with every topic pushed whole. `smoother-batch` has none (it solves
once over the whole recording); `smoother-scan` has none yet (its scans and loop closures are set up over the
whole recording).
"""
from graphfuse.smoother.estimator import RoverSmoother, SmootherEstimator, run_smoother

SMOOTHER = SmootherEstimator("smoother", "isam2")
FIXED_LAG = SmootherEstimator("smoother-fixed-lag", "fixed_lag")
BATCH = SmootherEstimator("smoother-batch", "batch")
SCAN = SmootherEstimator("smoother-scan", "isam2", {"scan.enabled": True, "loop_closure.enabled": True})
GUARDED = SmootherEstimator("smoother-guarded", "isam2", {"guard.enabled": True})
TIME_OFFSET = SmootherEstimator("smoother+td", "isam2", {"time_offset.enabled": True})

__all__ = ["SMOOTHER", "FIXED_LAG", "BATCH", "SCAN", "GUARDED", "TIME_OFFSET", "RoverSmoother", "run_smoother"]
