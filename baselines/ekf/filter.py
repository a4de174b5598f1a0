"""The filter maths: robot_localization's 15-D EKF (its FilterBase/Ekf), free of bags, YAML and TF.

State x (n = 15, or 18 with the optional gyro-bias extension):
    x y z, roll pitch yaw (world frame), vx vy vz, vroll vpitch vyaw (body frame), ax ay az (body frame)
    [, bgx bgy bgz: gyro bias in the IMU frame (extension; random walk)]

Motion model (robot_localization's omnidirectional model), with R = Rz(yaw) Ry(pitch) Rx(roll):
    p+   = p + R (v dt + a dt^2 / 2)
    rpy+ = rpy + E(roll, pitch) w dt            (E maps body rates to Euler-angle rates)
    v+   = v + a dt,   w+ = w,   a+ = a,   b+ = b
Every measurement model is linear, z = H x + noise: H selects the fused state variables (and, for a gyro
with the bias extension, adds the bias seen through the IMU->base rotation).

Names as in the textbook: x, P, F (Jacobian of f), Q, H, R, y, S, K.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

N_BASE = 15
N_BIAS = 3
ANGLE_STATES = (3, 4, 5)
TWO_PI = 2.0 * math.pi


def wrap(a):
    """Wrap to [-pi, pi) (scalar or array)."""
    return (a + math.pi) % TWO_PI - math.pi


@dataclass
class Update:
    """What one measurement update did (for the innovation log)."""
    y: np.ndarray           # innovation z - H x (angles wrapped)
    S: np.ndarray           # innovation covariance H P H' + R
    K: np.ndarray | None    # Kalman gain P H' S^-1 (None when rejected before computing it)
    nis: float              # y' S^-1 y
    accepted: bool


class Ekf:
    """robot_localization's EKF core. `x`, `P` are public; `predict(dt)` and `update(z, H, R, ...)` are the
    two steps; `transfer(dt)` returns f(x) and F without changing the filter (used by the cross-checks)."""

    def __init__(self, Q: np.ndarray, P0: np.ndarray, x0: np.ndarray, gyro_bias: bool = False,
                 gyro_bias_P0: float = 0.05 ** 2, gyro_bias_Q: float = 1e-8,
                 dynamic_process_noise: bool = False):
        self.n = N_BASE + (N_BIAS if gyro_bias else 0)
        n = self.n
        self.x = np.zeros(n)
        self.x[:N_BASE] = x0
        self.P = np.zeros((n, n))
        self.P[:N_BASE, :N_BASE] = P0
        self.Q = np.zeros((n, n))
        self.Q[:N_BASE, :N_BASE] = Q
        if gyro_bias:
            self.P[N_BASE:, N_BASE:] = np.eye(N_BIAS) * gyro_bias_P0
            self.Q[N_BASE:, N_BASE:] = np.eye(N_BIAS) * gyro_bias_Q
        self.dynamic_process_noise = dynamic_process_noise
        self._I = np.eye(n)

    # ------------------------------------------------------------------------------------------------
    def transfer(self, dt: float, x: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """f(x) and its Jacobian F = df/dx for a step of dt seconds."""
        x = self.x if x is None else x
        r, p, yw = float(x[3]), float(x[4]), float(x[5])
        vx, vy, vz, wx, wy, wz, ax, ay, az = (float(v) for v in x[6:15])
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(yw), math.sin(yw)
        tp, secp = sp / cp, 1.0 / cp
        # Rotation body -> world, R = Rz(yaw) Ry(pitch) Rx(roll).
        R00, R01, R02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
        R10, R11, R12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
        R20, R21, R22 = -sp, cp * sr, cp * cr
        h = 0.5 * dt * dt
        ux, uy, uz = vx * dt + ax * h, vy * dt + ay * h, vz * dt + az * h     # body-frame displacement
        Ru = (R00 * ux + R01 * uy + R02 * uz, R10 * ux + R11 * uy + R12 * uz, R20 * ux + R21 * uy + R22 * uz)
        # Euler-angle rates from body rates.
        rdot = wx + sr * tp * wy + cr * tp * wz
        pdot = cr * wy - sr * wz
        ydot = (sr * wy + cr * wz) * secp

        xf = x.copy()
        xf[0] += Ru[0]
        xf[1] += Ru[1]
        xf[2] += Ru[2]
        xf[3] = wrap(r + rdot * dt)
        xf[4] = wrap(p + pdot * dt)
        xf[5] = wrap(yw + ydot * dt)
        xf[6] += ax * dt
        xf[7] += ay * dt
        xf[8] += az * dt

        # dR/droll u = R (e_x x u);  dR/dyaw u = e_z x (R u);  dR/dpitch u = Rz Ry (e_y x (Rx u)).
        dr = (R01 * -uz + R02 * uy, R11 * -uz + R12 * uy, R21 * -uz + R22 * uy)
        dy = (-Ru[1], Ru[0], 0.0)
        wx_, wz_ = ux, sr * uy + cr * uz                                    # (Rx u)_x, (Rx u)_z
        ex, ez = wz_, -wx_                                                  # e_y x (Rx u) = (w_z, 0, -w_x)
        ryx, ryz = cp * ex + sp * ez, -sp * ex + cp * ez                    # Ry (...)
        dp = (cy * ryx, sy * ryx, ryz)                                      # Rz (...)

        F = self._I.copy()
        F[0:3, 3] = dr
        F[0:3, 4] = dp
        F[0:3, 5] = dy
        F[0:3, 6:9] = Rdt = np.array(((R00, R01, R02), (R10, R11, R12), (R20, R21, R22))) * dt
        F[0:3, 12:15] = Rdt * (0.5 * dt)
        # d(rpy rates)/d(roll, pitch) dt
        F[3, 3] += (cr * tp * wy - sr * tp * wz) * dt
        F[3, 4] = (sr * wy + cr * wz) * secp * secp * dt
        F[4, 3] = (-sr * wy - cr * wz) * dt
        F[5, 3] = (cr * wy - sr * wz) * secp * dt
        F[5, 4] = (sr * wy + cr * wz) * secp * tp * dt
        F[3, 9:12] = (dt, sr * tp * dt, cr * tp * dt)
        F[4, 9:12] = (0.0, cr * dt, -sr * dt)
        F[5, 9:12] = (0.0, sr * secp * dt, cr * secp * dt)
        F[6, 12] = F[7, 13] = F[8, 14] = dt
        return xf, F

    def process_noise(self, dt: float) -> np.ndarray:
        """Q dt (robot_localization scales Q by the step); with dynamic_process_noise_covariance, the pose
        block is scaled by |twist|^2 as robot_localization does (so a still robot gains no pose noise)."""
        if not self.dynamic_process_noise:
            return self.Q * dt
        Qd = self.Q.copy()
        s = float(np.dot(self.x[6:12], self.x[6:12]))
        Qd[0:6, 0:6] *= s
        return Qd * dt

    def predict(self, dt: float) -> None:
        """x = f(x);  P = F P F' + Q dt."""
        if dt <= 0.0:
            return
        self.x, F = self.transfer(dt)
        self.P = F @ self.P @ F.T + self.process_noise(dt)

    # ------------------------------------------------------------------------------------------------
    def innovation(self, z: np.ndarray, H: np.ndarray, angle_rows: np.ndarray | None) -> np.ndarray:
        """y = z - H x, with the angle rows wrapped to [-pi, pi)."""
        y = z - H @ self.x
        if angle_rows is not None:
            y[angle_rows] = wrap(y[angle_rows])
        return y

    def innovation_covariance(self, H: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """S = H P H' + R (also returns P H' for the gain)."""
        PHt = self.P @ H.T
        return H @ PHt + R, PHt

    @staticmethod
    def gain(PHt: np.ndarray, S_inv: np.ndarray) -> np.ndarray:
        """K = P H' S^-1."""
        return PHt @ S_inv

    def correct(self, y: np.ndarray, K: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """x = x + K y;  P = (I - K H) P (I - K H)' + K R K'  (Joseph form: stays symmetric PSD)."""
        self.x = self.x + K @ y
        self.x[3:6] = wrap(self.x[3:6])
        I_KH = self._I - K @ H
        P = I_KH @ self.P @ I_KH.T + K @ R @ K.T
        self.P = 0.5 * (P + P.T)     # remove the round-off asymmetry that would otherwise accumulate

    def update(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, angle_rows: np.ndarray | None = None,
               threshold: float = math.inf) -> Update:
        """One measurement: y, S, Mahalanobis gate (reject when y' S^-1 y >= threshold^2, as robot_localization
        does), K, then the Joseph-form correction."""
        y = self.innovation(z, H, angle_rows)
        S, PHt = self.innovation_covariance(H, R)
        try:
            S_inv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            return Update(y, S, None, math.nan, False)
        nis = float(y @ S_inv @ y)
        if not nis >= 0.0 or nis >= threshold * threshold:     # NaN or outside the gate: state untouched
            return Update(y, S, None, nis, False)
        K = self.gain(PHt, S_inv)
        self.correct(y, K, H, R)
        return Update(y, S, K, nis, True)

    def initialize(self, z: np.ndarray, rows: np.ndarray, R: np.ndarray) -> None:
        """robot_localization's first measurement: the measured variables take the measured values and
        their covariance block; everything else keeps initial_state / initial_estimate_covariance."""
        self.x[rows] = z
        self.x[3:6] = wrap(self.x[3:6])
        self.P[np.ix_(rows, rows)] = R
