"""Scan matching for the smoother: 2D point-to-line ICP with a Hessian covariance and degeneracy detection
(icp), loop-closure candidates and verification (loop): plain functions on points and planar poses that know
nothing of GTSAM, bags or the CLI. Around them: scan-match increments of a Recording as a twist topic
(topic; `ekf-scan` / `ekf+bias-scan` in baselines.ekf.scan_fed feed it to the EKF), and closure evaluation
against truth (evaluation). The smoother side is graphfuse.smoother.scan + estimator.py (`smoother-scan`)."""
from graphfuse.scanmatch.icp import (IcpParams, IcpResult, ScanPoints, between, compose, hessian_covariance, icp,
                                     inverse, match, monte_carlo_covariance, prepare, scan_points)
from graphfuse.scanmatch.loop import LoopParams, candidates, relative_prediction, verify

__all__ = ["IcpParams", "IcpResult", "ScanPoints", "between", "compose", "hessian_covariance", "icp", "inverse",
           "match", "monte_carlo_covariance", "prepare", "scan_points", "LoopParams", "candidates",
           "relative_prediction", "verify"]
