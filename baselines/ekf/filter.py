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

Speed (each small numpy call costs about a microsecond here, so the number of calls is the cost, not the
flops). The textbook update is kept as `update_textbook` (the reference); `update` computes the same
quantities (algebraically identical; equal to round-off, ~1e-15 relative) with fewer, smaller operations, and
tests/test_ekf_maths.py checks the two against each other and against filterpy. What `update` does
differently, and why it is the same thing:

- H only touches a few columns `c` of the state (the measured variables, plus the bias columns for a gyro
  with the bias extension). With Hc = H[:, c]:  H x = Hc x[c],  P H' = P[:, c] Hc',  H P H' = Hc (P H')[c, :].
  For a pure selection (Hc = I, the usual case) these are plain index reads, bit-for-bit what the matrix
  products give.
- S^-1 for k <= 3 by the closed form (adjugate / determinant) instead of a LAPACK call; LAPACK's dgesv (the LU
  solve S X = I that np.linalg.inv wraps) called directly else.
- Joseph form without n x n products by (I - K H):
      (I - K H) P (I - K H)' + K R K'  =  P - K L' - L K' + K S K'         with L = P H', S = H P H' + R
  (expand the product; it holds for any gain K, so the Joseph form's robustness to gain errors is kept).
  It is evaluated as  P+ = V + V',  V = P / 2 + K (S K' / 2 - L'),  which is exactly symmetric, i.e. it
  also does the textbook path's final  P = (P + P') / 2.
- Not done: a reduced state in two_d_mode. With only planar variables fused, the off-plane states stay exactly
  0 and P's planar/off-plane cross terms exactly 0, so the filter splits into two; but both halves' covariances
  are logged, so it would mean two sets of (cheap-flop, same-overhead) calls instead of one, i.e. slower here.
- Not done either: slices instead of `take` for a contiguous selection (measured: the products on strided views
  cost more than the copy); a Cholesky solve for K and y' S^-1 y (not tried: by the call count one call of
  twenty fewer, for a different round-off and a fallback for a non-positive-definite S); a compiled kernel:
  numba makes the maths about 3x faster, but it is a heavy dependency and a process pays about 0.8 s to import
  it and load the cached kernels (9 s to compile them the first time); benchmarks/bench_ekf.py --numba
  measures it (benchmarks/ekf_numba_option.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import lapack

from graphfuse.transforms import wrap_angle

N_BASE = 15
N_BIAS = 3
ANGLE_STATES = (3, 4, 5)
TWO_PI = 2.0 * math.pi
PI = math.pi


wrap = wrap_angle          # [-pi, pi), scalar or array


@dataclass(slots=True)
class Update:
    """What one measurement update did (for the innovation log)."""
    y: np.ndarray           # innovation z - H x (angles wrapped)
    S: np.ndarray           # innovation covariance H P H' + R
    K: np.ndarray | None    # Kalman gain P H' S^-1 (None when rejected before computing it)
    nis: float              # y' S^-1 y
    accepted: bool


class MeasurementModel(NamedTuple):
    """The structure of one H, worked out once per sensor stream: the state columns it touches and H on
    those columns (None when that is the identity, i.e. H just selects the variables `cols`)."""
    cols: np.ndarray
    Hc: np.ndarray | None

    @classmethod
    def of(cls, H: np.ndarray) -> "MeasurementModel":
        H = np.asarray(H, float)
        cols = np.flatnonzero(np.any(H != 0.0, axis=0))
        Hc = H[:, cols]
        if Hc.shape[0] == Hc.shape[1] and np.array_equal(Hc, np.eye(Hc.shape[0])):
            Hc = None
        else:
            Hc = np.ascontiguousarray(Hc)
        return cls(cols, Hc)


_EYE = [np.eye(k) for k in range(16)]


def small_inv(S: np.ndarray) -> np.ndarray:
    """S^-1 for a small square S: closed form (adjugate / determinant) for k <= 3, LAPACK's LU solve S X = I above
    (dgesv: what np.linalg.inv computes, without its per-call wrapper, a third of an update's time). Raises
    np.linalg.LinAlgError when S is exactly singular, as np.linalg.inv does."""
    k = S.shape[0]
    if k == 1:
        s = float(S[0, 0])
        if s == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        return np.array(((1.0 / s,),))
    if k == 2:
        a, b, c, d = S.ravel().tolist()
        det = a * d - b * c
        if det == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        r = 1.0 / det
        return np.array(((d * r, -b * r), (-c * r, a * r)))
    if k == 3:
        a, b, c, d, e, f, g, h, i = S.ravel().tolist()
        A, B, C = e * i - f * h, f * g - d * i, d * h - e * g          # cofactors of the first row
        det = a * A + b * B + c * C
        if det == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        r = 1.0 / det
        return np.array(((A * r, (c * h - b * i) * r, (b * f - c * e) * r),
                         (B * r, (a * i - c * g) * r, (c * d - a * f) * r),
                         (C * r, (b * g - a * h) * r, (a * e - b * d) * r)))
    if k >= len(_EYE):
        return np.linalg.inv(S)
    _, _, S_inv, info = lapack.dgesv(S, _EYE[k])
    if info > 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return S_inv


# Where the non-identity entries of F sit, in the order transfer() lists their values.
_F_ENTRIES = ([(i, 3) for i in range(3)] + [(i, 4) for i in range(3)] + [(i, 5) for i in range(3)]   # d p / d rpy
              + [(i, j) for i in range(3) for j in range(6, 9)]                                    # d p / d v
              + [(i, j) for i in range(3) for j in range(12, 15)]                                  # d p / d a
              + [(3, 3), (3, 4), (4, 3), (5, 3), (5, 4)]                                           # d rpy / d rp
              + [(i, j) for i in range(3, 6) for j in range(9, 12)]                                # d rpy / d w
              + [(6, 12), (7, 13), (8, 14)])                                                       # d v / d a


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
        self._F_flat = np.array([i * n + j for i, j in _F_ENTRIES])

    # ------------------------------------------------------------------------------------------------
    def transfer(self, dt: float, x: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """f(x) and its Jacobian F = df/dx for a step of dt seconds."""
        x = self.x if x is None else x
        x0, x1, x2, r, p, yw, vx, vy, vz, wx, wy, wz, ax, ay, az = x[:N_BASE].tolist()
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(yw), math.sin(yw)
        tp, secp = sp / cp, 1.0 / cp
        # Rotation body -> world, R = Rz(yaw) Ry(pitch) Rx(roll).
        R00, R01, R02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
        R10, R11, R12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
        R20, R21, R22 = -sp, cp * sr, cp * cr
        h = 0.5 * dt * dt
        ux, uy, uz = vx * dt + ax * h, vy * dt + ay * h, vz * dt + az * h     # body-frame displacement
        Ru = (R00 * ux + R01 * uy + R02 * uz, R10 * ux + R11 * uy + R12 * uz, R20 * ux + R21 * uy + R22 * uz)
        # Euler-angle rates from body rates: rpy_dot = E w.
        srtp, crtp, srsec, crsec = sr * tp, cr * tp, sr * secp, cr * secp        # entries of E
        q, qq = sr * wy + cr * wz, cr * wy - sr * wz
        rdot = wx + srtp * wy + crtp * wz
        pdot = qq
        ydot = q * secp

        xf = x.copy()
        xf[:9] = (x0 + Ru[0], x1 + Ru[1], x2 + Ru[2],                                  # p + R u
                  wrap(r + rdot * dt), wrap(p + pdot * dt), wrap(yw + ydot * dt),    # rpy + E w dt
                  vx + ax * dt, vy + ay * dt, vz + az * dt)                          # v + a dt

        # dR/droll u = R (e_x x u);  dR/dyaw u = e_z x (R u);  dR/dpitch u = Rz Ry (e_y x (Rx u)).
        dr = (R01 * -uz + R02 * uy, R11 * -uz + R12 * uy, R21 * -uz + R22 * uy)
        dy = (-Ru[1], Ru[0], 0.0)
        wx_, wz_ = ux, sr * uy + cr * uz                                    # (Rx u)_x, (Rx u)_z
        ex, ez = wz_, -wx_                                                  # e_y x (Rx u) = (w_z, 0, -w_x)
        ryx, ryz = cp * ex + sp * ez, -sp * ex + cp * ez                    # Ry (...)
        dp = (cy * ryx, sy * ryx, ryz)                                      # Rz (...)
        Rdt = (R00 * dt, R01 * dt, R02 * dt, R10 * dt, R11 * dt, R12 * dt, R20 * dt, R21 * dt, R22 * dt)
        hdt = 0.5 * dt

        # F = I except for the entries listed in _F_ENTRIES (one put instead of a dozen slice assignments):
        #   F[0:3, 3] = dr, F[0:3, 4] = dp, F[0:3, 5] = dy, F[0:3, 6:9] = R dt, F[0:3, 12:15] = R dt^2 / 2,
        #   d(rpy rates)/d(roll, pitch) dt, F[3:6, 9:12] = E dt, F[6:9, 12:15] = I dt.
        F = self._I.copy()
        F.put(self._F_flat, (
            *dr, *dp, *dy,
            *Rdt,
            Rdt[0] * hdt, Rdt[1] * hdt, Rdt[2] * hdt, Rdt[3] * hdt, Rdt[4] * hdt, Rdt[5] * hdt,
            Rdt[6] * hdt, Rdt[7] * hdt, Rdt[8] * hdt,
            1.0 + (crtp * wy - srtp * wz) * dt,                 # F[3, 3]
            q * secp * secp * dt,                               # F[3, 4]
            -q * dt,                                            # F[4, 3]
            qq * secp * dt,                                     # F[5, 3]
            q * secp * tp * dt,                                 # F[5, 4]
            dt, srtp * dt, crtp * dt,                           # F[3, 9:12]  = E dt
            0.0, cr * dt, -sr * dt,                             # F[4, 9:12]
            0.0, srsec * dt, crsec * dt,                        # F[5, 9:12]
            dt, dt, dt))                                        # F[6, 12], F[7, 13], F[8, 14]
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
        P = F.dot(self.P).dot(F.T)
        P += self.Q * dt if not self.dynamic_process_noise else self.process_noise(dt)
        self.P = P

    # ------------------------------------------------------------------------------------------------
    # The textbook measurement update (the reference that `update` is tested against).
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

    def update_textbook(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, angle_rows: np.ndarray | None = None,
                        threshold: float = math.inf) -> Update:
        """`update` written out as in the textbook: y = z - H x, S = H P H' + R, gate on y' S^-1 y,
        K = P H' S^-1, Joseph-form correction."""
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

    # ------------------------------------------------------------------------------------------------
    def update(self, z: np.ndarray, H: np.ndarray, R: np.ndarray, angle_rows: np.ndarray | None = None,
               threshold: float = math.inf, model: MeasurementModel | None = None) -> Update:
        """One measurement: y = z - H x, S = H P H' + R, Mahalanobis gate (reject when y' S^-1 y >=
        threshold^2, as robot_localization does), K = P H' S^-1, then the Joseph-form correction
        x = x + K y,  P = (I - K H) P (I - K H)' + K R K'.

        The same result as `update_textbook`, evaluated on the columns H touches (see the module docstring);
        `model` is MeasurementModel.of(H), which callers fusing many measurements through one H pass in."""
        c, Hc = model if model is not None else MeasurementModel.of(H)
        x, P = self.x, self.P
        # (ndarray.dot rather than @: the same product, with less per-call overhead on these small arrays)
        L = P.take(c, 1)                                   # L = P H'   (n x k)
        if Hc is None:                                     # H = I[c]: the products are index reads
            y = z - x.take(c)                              # y = z - H x
            S = L.take(c, 0)                               # S = H P H' + R
            S += R
        else:
            y = z - Hc.dot(x.take(c))
            L = L.dot(Hc.T)
            S = Hc.dot(L.take(c, 0)) + R
        if angle_rows is not None:
            y[angle_rows] = wrap(y[angle_rows])
        try:
            S_inv = small_inv(S)
        except np.linalg.LinAlgError:
            return Update(y, S, None, math.nan, False)
        nis = float(y.dot(S_inv).dot(y))                   # y' S^-1 y
        if not nis >= 0.0 or nis >= threshold * threshold:     # NaN or outside the gate: state untouched
            return Update(y, S, None, nis, False)
        K = L.dot(S_inv)                                   # K = P H' S^-1
        x = K.dot(y)                                       # x = x + K y
        x += self.x
        a, b, g = x[3:6].tolist()
        x[3:6] = ((a + PI) % TWO_PI - PI, (b + PI) % TWO_PI - PI, (g + PI) % TWO_PI - PI)   # wrap(rpy)
        # Joseph form: P+ = P - K L' - L K' + K S K' = V + V',  V = P/2 + K (S K'/2 - L').
        M = S.dot(K.T)
        M *= 0.5
        M -= L.T
        V = K.dot(M)
        V += P * 0.5
        self.x, self.P = x, V + V.T
        return Update(y, S, K, nis, True)

    def initialize(self, z: np.ndarray, rows: np.ndarray, R: np.ndarray) -> None:
        """robot_localization's first measurement: the measured variables take the measured values and
        their covariance block; everything else keeps initial_state / initial_estimate_covariance."""
        self.x[rows] = z
        self.x[3:6] = wrap(self.x[3:6])
        self.P[np.ix_(rows, rows)] = R
