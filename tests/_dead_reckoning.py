"""A trivial estimator for the study-runner tests: wheel-odometry dead reckoning, so the pipeline is proven end to
end without depending on the real estimators. Used through a study file's `[estimator.NAME] entry`."""
from __future__ import annotations

import math
import time

import numpy as np

from graphfuse.estimate_log import (DiagnosticRecorder, EstimateLog, InnovationRecorder, StateRecorder)
from graphfuse.recording import TRUTH_PREFIX, Recording


class DeadReckoning:
    """Integrates the wheel twist (vx, wz); the yaw sigma grows with q_yaw per second, the position sigma with
    q_xy. Logs the IMU-minus-wheel yaw rate as an (unfused) innovation, and the stationary mean gyro z over the
    first `bias_window_s` as a constant gyro-bias estimate."""

    def __init__(self, name: str):
        self.name = name

    def load_config(self, path=None, **options):
        cfg = {"q_xy": 0.01, "q_yaw": 1e-3, "sleep_s": 0.0, "bias_window_s": 4.0}
        for k, v in options.items():
            if k not in cfg:
                raise ValueError(f"{self.name}: unknown option {k}")
            cfg[k] = float(v)
        return cfg

    def run(self, inputs: Recording, config) -> EstimateLog:
        if any(n.startswith(TRUTH_PREFIX) for n in inputs.topics):
            raise AssertionError("the estimator was handed ground truth")
        if config["sleep_s"]:
            time.sleep(config["sleep_s"])       # makes jobs long enough to interrupt in the Ctrl-C test
        odom = inputs["/wheel/odom"]
        imu = inputs["/imu/data"]
        t = odom.stamp
        vx, wz = odom["linear"][:, 0], odom["angular"][:, 2]
        g = imu["angular_velocity"][:, 2]
        still = (imu.stamp - imu.stamp[0]) < config["bias_window_s"] * 1e9
        bias = float(g[still].mean()) if still.any() else 0.0
        bias_sd = float(g[still].std() / math.sqrt(max(still.sum(), 1))) if still.any() else 1.0
        states, inn, diag = StateRecorder(), InnovationRecorder(), DiagnosticRecorder()
        x = y = yaw = 0.0
        P = np.diag([1e-6, 1e-6, 1e-6])
        bias_vec = np.array([0, 0, 0, 0, 0, bias], float)
        bias_cov = np.diag([1, 1, 1, 1, 1, bias_sd ** 2]).astype(float)
        for k in range(len(t)):
            if k:
                dt = (t[k] - t[k - 1]) * 1e-9
                x += vx[k - 1] * math.cos(yaw) * dt
                y += vx[k - 1] * math.sin(yaw) * dt
                yaw = math.atan2(math.sin(yaw + wz[k - 1] * dt), math.cos(yaw + wz[k - 1] * dt))
                P = P + np.diag([config["q_xy"] * dt * abs(vx[k - 1]) + 1e-9,
                                 config["q_xy"] * dt * abs(vx[k - 1]) + 1e-9, config["q_yaw"] * dt])
            cov = np.eye(6) * 1e-6
            cov[np.ix_([0, 1, 5], [0, 1, 5])] = P
            states.add(t[k], [x, y, 0, 0, 0, yaw], cov, twist=[vx[k], 0, 0, 0, 0, wz[k]], bias=bias_vec,
                       bias_cov=bias_cov)
        j = np.clip(np.searchsorted(t, imu.stamp), 0, len(t) - 1)
        for i in range(0, len(imu), 5):
            inn.add(imu.stamp[i], "/imu/data", ["vyaw"], [g[i] - bias - wz[j[i]]], [[1e-4]], True)
        diag.add(int(t[0]), 0, "dead-reckoning", "started")
        return EstimateLog(self.name, "odom", "base_link", states.build(), inn.build(), diag.build())


DEAD_RECKONING = DeadReckoning("dead-reckoning")
