"""The filter maths on its own: the textbook case and an independent cross-check against filterpy."""
import numpy as np
import pytest

from baselines.ekf.filter import Ekf


def test_textbook_scalar_update():
    # P- = 0.09, R = 0.04, innovation 0.2 (prior 1.0, z = 1.2) -> K = 0.6923, x+ = 1.1385, P+ = 0.0277
    ekf = Ekf(np.zeros((15, 15)), np.eye(15), np.zeros(15))
    ekf.x[0], ekf.P[0, 0] = 1.0, 0.09
    H = np.zeros((1, 15))
    H[0, 0] = 1.0
    u = ekf.update(np.array([1.2]), H, np.array([[0.04]]))
    assert u.accepted
    assert u.y[0] == pytest.approx(0.2)
    assert u.S[0, 0] == pytest.approx(0.13)
    assert u.K[0, 0] == pytest.approx(0.6923, abs=5e-5)
    assert ekf.x[0] == pytest.approx(1.1385, abs=5e-5)
    assert ekf.P[0, 0] == pytest.approx(0.0277, abs=5e-5)
    assert u.nis == pytest.approx(0.2 ** 2 / 0.13)


def test_gate_rejects_and_leaves_state_untouched():
    ekf = Ekf(np.zeros((15, 15)), np.eye(15) * 0.01, np.zeros(15))
    H = np.zeros((1, 15))
    H[0, 6] = 1.0
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    u = ekf.update(np.array([1.0]), H, np.array([[0.01]]), threshold=3.0)   # 1/sqrt(0.02) = 7.1 sigma
    assert not u.accepted and u.nis == pytest.approx(50.0)
    assert np.array_equal(ekf.x, x0) and np.array_equal(ekf.P, P0)
    assert ekf.update(np.array([0.3]), H, np.array([[0.01]]), threshold=3.0).accepted  # 2.1 sigma


# ---- an independent model of robot_localization's motion model (complex-step differentiable) ----
def _f(x, dt):
    r, p, y = x[3], x[4], x[5]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    E = np.array([[1, sr * sp / cp, cr * sp / cp], [0, cr, -sr], [0, sr / cp, cr / cp]])
    v, w, a = x[6:9], x[9:12], x[12:15]
    out = x.copy()
    out[0:3] = x[0:3] + Rz @ Ry @ Rx @ (v * dt + 0.5 * a * dt * dt)
    out[3:6] = x[3:6] + E @ w * dt
    out[6:9] = v + a * dt
    return out


def _jacobian(x, dt, h=1e-30):
    n = x.size
    J = np.zeros((n, n))
    for j in range(n):
        xc = x.astype(complex)
        xc[j] += 1j * h
        J[:, j] = _f(xc, dt).imag / h
    return J


def test_motion_model_and_jacobian_match_independent_model():
    rng = np.random.default_rng(7)
    ekf = Ekf(np.eye(15), np.eye(15), np.zeros(15))
    for _ in range(20):
        x = rng.normal(size=15) * 0.5
        dt = float(rng.uniform(0.005, 0.1))
        xf, F = ekf.transfer(dt, x)
        np.testing.assert_allclose(xf, _f(x, dt), rtol=0, atol=1e-12)
        np.testing.assert_allclose(F, _jacobian(x, dt), rtol=0, atol=1e-12)


def test_matches_filterpy_to_1e9():
    filterpy = pytest.importorskip("filterpy.kalman", reason="filterpy is a test-only dependency")
    rng = np.random.default_rng(11)
    n = 15
    Q = np.diag(rng.uniform(0.001, 0.05, n))
    P0 = np.diag(rng.uniform(0.01, 0.2, n))
    x0 = rng.normal(size=n) * 0.2
    ours = Ekf(Q, P0, x0)

    class FP(filterpy.ExtendedKalmanFilter):
        def predict_x(self, u=0):
            self.x = _f(self.x, self.dt)

    ref = FP(dim_x=n, dim_z=1)
    ref.x, ref.P = x0.copy(), P0.copy()
    for step in range(60):
        dt = float(rng.uniform(0.01, 0.03))
        ours.predict(dt)
        ref.dt = dt
        ref.F = _jacobian(ref.x, dt)
        ref.Q = Q * dt
        ref.predict()
        rows = np.sort(rng.choice(n, size=int(rng.integers(1, 6)), replace=False))
        H = np.zeros((rows.size, n))
        H[np.arange(rows.size), rows] = 1.0
        A = rng.normal(size=(rows.size, rows.size)) * 0.05
        R = A @ A.T + np.eye(rows.size) * 0.01
        z = H @ ref.x + rng.normal(size=rows.size) * 0.1
        u = ours.update(z, H, R)
        assert u.accepted
        ref.update(z, HJacobian=lambda x, H=H: H, Hx=lambda x, H=H: H @ x, R=R)
        np.testing.assert_allclose(ours.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ours.P, ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(u.K, ref.K, rtol=0, atol=1e-9)
    assert abs(ours.x[5]) < np.pi       # no wrapping happened, so the comparison was like for like
