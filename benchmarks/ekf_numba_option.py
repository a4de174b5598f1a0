"""The compiled-kernel option for the EKF, measured by `bench_ekf.py --numba` (not used by the package).

numba is not a graphfuse dependency: this module exists so that the option can be measured on the same
predict/update sequence as ours and filterpy's, in the same run, before anyone decides to adopt it. It needs
`pip install numba` (into a scratch environment: `pip install --target DIR numba llvmlite`, then
PYTHONPATH=DIR). The maths is baselines/ekf/filter.py's, written for numba: `transfer` is Ekf.transfer
line for line, `predict` is x = f(x), P = F P F' + Q dt in place, `update` is Ekf.update (y, S, the gate,
K = P H' S^-1, the Joseph form as V + V') writing y, S, K into the caller's arrays, with S^-1 by the closed
form for k <= 3 and an LU with partial pivoting (LAPACK's dgetf2) above. Results are equal to round-off.

`patched()` swaps these kernels into Ekf.predict / Ekf.update for a full run (dynamic process noise falls
back to the numpy predict), so the bench can show what the kernel does to the whole run, not only the core.
"""
from __future__ import annotations

import contextlib
import math

import numpy as np
from numba import njit

from baselines.ekf.filter import Ekf, MeasurementModel, Update

PI = math.pi
TWO_PI = 2.0 * math.pi


@njit(cache=True)
def _wrap(a):
    return (a + PI) % TWO_PI - PI


@njit(cache=True)
def transfer(x, dt):
    """f(x) and F = df/dx (Ekf.transfer)."""
    r, p, yw = x[3], x[4], x[5]
    vx, vy, vz, wx, wy, wz, ax, ay, az = x[6], x[7], x[8], x[9], x[10], x[11], x[12], x[13], x[14]
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(yw), math.sin(yw)
    tp, secp = sp / cp, 1.0 / cp
    R00, R01, R02 = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    R10, R11, R12 = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    R20, R21, R22 = -sp, cp * sr, cp * cr
    h = 0.5 * dt * dt
    ux, uy, uz = vx * dt + ax * h, vy * dt + ay * h, vz * dt + az * h
    Ru0 = R00 * ux + R01 * uy + R02 * uz
    Ru1 = R10 * ux + R11 * uy + R12 * uz
    Ru2 = R20 * ux + R21 * uy + R22 * uz
    srtp, crtp, srsec, crsec = sr * tp, cr * tp, sr * secp, cr * secp
    q, qq = sr * wy + cr * wz, cr * wy - sr * wz
    xf = x.copy()
    xf[0], xf[1], xf[2] = x[0] + Ru0, x[1] + Ru1, x[2] + Ru2
    xf[3] = _wrap(r + (wx + srtp * wy + crtp * wz) * dt)
    xf[4] = _wrap(p + qq * dt)
    xf[5] = _wrap(yw + q * secp * dt)
    xf[6], xf[7], xf[8] = vx + ax * dt, vy + ay * dt, vz + az * dt
    F = np.eye(x.shape[0])
    F[0, 3], F[1, 3], F[2, 3] = R01 * -uz + R02 * uy, R11 * -uz + R12 * uy, R21 * -uz + R22 * uy
    ex, ez = sr * uy + cr * uz, -ux
    ryx, ryz = cp * ex + sp * ez, -sp * ex + cp * ez
    F[0, 4], F[1, 4], F[2, 4] = cy * ryx, sy * ryx, ryz
    F[0, 5], F[1, 5] = -Ru1, Ru0
    Rm = ((R00, R01, R02), (R10, R11, R12), (R20, R21, R22))
    hdt = 0.5 * dt
    for i in range(3):
        for j in range(3):
            Rdt = Rm[i][j] * dt
            F[i, 6 + j] = Rdt
            F[i, 12 + j] = Rdt * hdt
    F[3, 3] = 1.0 + (crtp * wy - srtp * wz) * dt
    F[3, 4] = q * secp * secp * dt
    F[4, 3] = -q * dt
    F[5, 3] = qq * secp * dt
    F[5, 4] = q * secp * tp * dt
    F[3, 9], F[3, 10], F[3, 11] = dt, srtp * dt, crtp * dt
    F[4, 10], F[4, 11] = cr * dt, -sr * dt
    F[5, 10], F[5, 11] = srsec * dt, crsec * dt
    F[6, 12], F[7, 13], F[8, 14] = dt, dt, dt
    return xf, F


@njit(cache=True)
def predict(x, P, Q, dt, FP):
    """x = f(x);  P = F P F' + Q dt, in place (FP: an n x n work array)."""
    xf, F = transfer(x, dt)
    x[:] = xf
    np.dot(F, P, FP)
    np.dot(FP, F.T, P)
    P += Q * dt


@njit(cache=True)
def inverse(S, out):
    """out = S^-1; False when S is exactly singular (as np.linalg.inv raises)."""
    k = S.shape[0]
    if k == 1:
        if S[0, 0] == 0.0:
            return False
        out[0, 0] = 1.0 / S[0, 0]
        return True
    if k == 2:
        a, b, c, d = S[0, 0], S[0, 1], S[1, 0], S[1, 1]
        det = a * d - b * c
        if det == 0.0:
            return False
        r = 1.0 / det
        out[0, 0], out[0, 1], out[1, 0], out[1, 1] = d * r, -b * r, -c * r, a * r
        return True
    if k == 3:
        a, b, c, d, e, f, g, h, i = S[0, 0], S[0, 1], S[0, 2], S[1, 0], S[1, 1], S[1, 2], S[2, 0], S[2, 1], S[2, 2]
        A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
        det = a * A + b * B + c * C
        if det == 0.0:
            return False
        r = 1.0 / det
        out[0, 0], out[0, 1], out[0, 2] = A * r, (c * h - b * i) * r, (b * f - c * e) * r
        out[1, 0], out[1, 1], out[1, 2] = B * r, (a * i - c * g) * r, (c * d - a * f) * r
        out[2, 0], out[2, 1], out[2, 2] = C * r, (b * g - a * h) * r, (a * e - b * d) * r
        return True
    LU = S.copy()
    piv = np.arange(k)
    for j in range(k):                          # LU with partial pivoting (dgetf2)
        p = j
        for i in range(j + 1, k):
            if abs(LU[i, j]) > abs(LU[p, j]):
                p = i
        if LU[p, j] == 0.0:
            return False
        if p != j:
            for c in range(k):
                LU[j, c], LU[p, c] = LU[p, c], LU[j, c]
            piv[j], piv[p] = piv[p], piv[j]
        for i in range(j + 1, k):
            LU[i, j] /= LU[j, j]
            for c in range(j + 1, k):
                LU[i, c] -= LU[i, j] * LU[j, c]
    b = np.empty(k)
    for col in range(k):                        # solve L U x = P e_col
        for i in range(k):
            s = 1.0 if piv[i] == col else 0.0
            for c in range(i):
                s -= LU[i, c] * b[c]
            b[i] = s
        for i in range(k - 1, -1, -1):
            s = b[i]
            for c in range(i + 1, k):
                s -= LU[i, c] * b[c]
            b[i] = s / LU[i, i]
        out[:, col] = b
    return True


@njit(cache=True)
def update(x, P, z, cols, Hc, R, angle_rows, threshold, y, S, K):
    """Ekf.update on the columns `cols` H touches (Hc = H[:, cols]), in place: y, S, K are written into the
    given arrays. Returns (nis, status): 1 fused, 0 gated (state untouched), -1 S singular."""
    n, m, k = x.shape[0], cols.shape[0], Hc.shape[0]     # state, columns H touches, rows
    L = np.empty((n, k))                        # L = P H'
    for i in range(n):
        for a in range(k):
            s = 0.0
            for b in range(m):
                s += P[i, cols[b]] * Hc[a, b]
            L[i, a] = s
    for a in range(k):
        s = z[a]                                # y = z - H x
        for b in range(m):
            s -= Hc[a, b] * x[cols[b]]
        y[a] = s
        for c in range(k):                      # S = H P H' + R
            t = R[a, c]
            for b in range(m):
                t += Hc[a, b] * L[cols[b], c]
            S[a, c] = t
    for a in angle_rows:
        y[a] = _wrap(y[a])
    S_inv = np.empty((k, k))
    if not inverse(S, S_inv):
        return np.nan, -1
    nis = np.dot(y, np.dot(S_inv, y))
    if not nis >= 0.0 or nis >= threshold * threshold:
        return nis, 0
    np.dot(L, S_inv, K)                         # K = P H' S^-1
    x += np.dot(K, y)                           # x = x + K y
    for i in range(3, 6):
        x[i] = _wrap(x[i])
    V = np.dot(K, np.dot(S, K.T) * 0.5 - L.T) + P * 0.5     # Joseph form: P+ = V + V'
    for i in range(n):
        for j in range(n):
            P[i, j] = V[i, j] + V[j, i]
    return nis, 1


_NO_ANGLES = np.zeros(0, np.int64)
_EYE = [np.eye(k) for k in range(16)]


def _predict(self, dt):
    if dt <= 0.0:
        return
    if self.dynamic_process_noise:
        return _numpy_predict(self, dt)
    if not self.x.flags.writeable or not self.x.flags.c_contiguous:
        self.x = np.ascontiguousarray(self.x).copy()
    if not self.P.flags.c_contiguous:
        self.P = np.ascontiguousarray(self.P)
    fp = getattr(self, "_FP", None)
    if fp is None:
        fp = self._FP = np.empty((self.n, self.n))
    predict(self.x, self.P, self.Q, dt, fp)


def _update(self, z, H, R, angle_rows=None, threshold=math.inf, model=None):
    c, Hc = model if model is not None else MeasurementModel.of(H)
    k = H.shape[0]
    y, S, K = np.empty(k), np.empty((k, k)), np.empty((self.n, k))
    nis, status = update(self.x, self.P, np.asarray(z, float), c, _EYE[c.shape[0]] if Hc is None else Hc,
                         np.ascontiguousarray(R, float), _NO_ANGLES if angle_rows is None else angle_rows,
                         float(threshold), y, S, K)
    if status == 1:
        return Update(y, S, K, nis, True)
    return Update(y, S, None, nis, False)


_numpy_predict = Ekf.predict


@contextlib.contextmanager
def patched():
    """Ekf.predict / Ekf.update backed by the kernels for the duration (the bench's full run)."""
    orig = Ekf.predict, Ekf.update
    Ekf.predict, Ekf.update = _predict, _update
    try:
        yield
    finally:
        Ekf.predict, Ekf.update = orig
