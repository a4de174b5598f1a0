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


class DeadReckoningStream:
    """A StreamingEstimator (graphfuse.streaming) for the closed-loop tests: the wheels' forward speed with the
    yaw integrated from the IMU's gyro z (`yaw_source="imu"`, so a gyro bias makes it drift) or from the wheels'
    yaw rate; pose in odom from (0, 0, 0). Pushes of anything but the wheel and IMU topics are ignored; ground
    truth is an error."""

    name = "dead-reckoning-stream"

    def __init__(self, yaw_source: str = "imu"):
        self.yaw_source = yaw_source

    def start(self, static: Recording) -> None:
        if any(n.startswith(TRUTH_PREFIX) for n in static.topics):
            raise AssertionError("the estimator was handed ground truth")
        self.x = self.y = self.yaw = 0.0
        self.v = self.w_wheel = self.g = 0.0
        self.t_wheel = self.t_imu = None
        self.states = StateRecorder()
        self.pushed: list[str] = []

    def push(self, name: str, rows) -> None:
        if name.startswith(TRUTH_PREFIX):
            raise AssertionError(f"the estimator was pushed ground truth ({name})")
        self.pushed.append(name)
        for i in range(len(rows)):
            t = int(rows.stamp[i])
            if name == "/imu/data":
                if self.t_imu is not None and self.yaw_source == "imu":
                    self.yaw += self.g * (t - self.t_imu) * 1e-9
                self.t_imu, self.g = t, float(rows["angular_velocity"][i, 2])
            elif name == "/wheel/odom":
                if self.t_wheel is not None:
                    dt = (t - self.t_wheel) * 1e-9
                    if self.yaw_source == "wheel":
                        self.yaw += self.w_wheel * dt
                    self.x += self.v * math.cos(self.yaw) * dt
                    self.y += self.v * math.sin(self.yaw) * dt
                self.t_wheel = t
                self.v, self.w_wheel = float(rows["linear"][i, 0]), float(rows["angular"][i, 2])
                self.states.add(t, self._pose(), np.eye(6) * 1e-3)

    def _pose(self):
        return [self.x, self.y, 0.0, 0.0, 0.0, math.atan2(math.sin(self.yaw), math.cos(self.yaw))]

    def belief(self, t_ns: int):
        from graphfuse.streaming import Belief
        if self.t_wheel is None:
            return None
        return Belief(int(t_ns), "odom", np.array(self._pose()), np.eye(6) * 1e-3)

    def finish(self) -> EstimateLog:
        diag = DiagnosticRecorder()
        diag.add(int(self.states.rows[0][0]) if self.states.rows else 0, 0, "dead-reckoning-stream", "started")
        return EstimateLog(self.name, "odom", "base_link", self.states.build(), InnovationRecorder().build(),
                           diag.build())


def dead_reckoning_stream() -> DeadReckoningStream:
    """The zero-argument factory `graphfuse simulate --estimator tests._dead_reckoning:dead_reckoning_stream`."""
    return DeadReckoningStream()


class StreamingDeadReckoning(DeadReckoning):
    """The dead reckoning with a streaming form (`stream(static, config)`, as registry.stream_estimator takes it):
    a stand-in for an estimator whose streaming form lands after the study that names it was written."""

    def stream(self, static: Recording, config) -> DeadReckoningStream:
        s = DeadReckoningStream()
        s.name = self.name
        s.start(static)
        return s


STREAMING_DEAD_RECKONING = StreamingDeadReckoning("dead-reckoning-streaming")
