"""GTSAM smoother for a ground rover: wheel odometry + IMU preintegration with a bias state.

Registry entries: `smoother` (iSAM2), `smoother-fixed-lag` (IncrementalFixedLagSmoother), `smoother-batch`
(Levenberg-Marquardt over the whole graph, the offline reference). The estimator name picks the solver.
"""
from graphfuse.smoother.estimator import SmootherEstimator, run_smoother

SMOOTHER = SmootherEstimator("smoother", "isam2")
FIXED_LAG = SmootherEstimator("smoother-fixed-lag", "fixed_lag")
BATCH = SmootherEstimator("smoother-batch", "batch")

__all__ = ["SMOOTHER", "FIXED_LAG", "BATCH", "run_smoother"]
