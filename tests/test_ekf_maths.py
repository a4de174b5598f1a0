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


# ---- the fast paths against the textbook forms they replace ----
def _random_case(rng, n, k, bias_cols=False):
    A = rng.normal(size=(n, n)) * 0.3
    P = A @ A.T + np.eye(n) * 0.01
    P[0, 1] += 1e-15                            # a predict leaves P asymmetric at round-off level
    rows = np.sort(rng.choice(min(n, 15), size=k, replace=False))
    H = np.zeros((k, n))
    H[np.arange(k), rows] = 1.0
    if bias_cols:                               # a gyro with the bias state: w_meas = w + R_base_imu b
        H[:, 15:18] = rng.normal(size=(k, 3)) * 0.5
    B = rng.normal(size=(k, k)) * 0.1
    R = B @ B.T + np.eye(k) * 0.01
    x = rng.normal(size=n)
    z = H @ x + rng.normal(size=k) * 0.5
    angle = np.array([i for i, r in enumerate(rows) if 3 <= r <= 5])
    return P, x, z, H, R, (angle if angle.size else None)


@pytest.mark.parametrize("bias", [False, True])
def test_update_matches_textbook_update(bias):
    from baselines.ekf.filter import MeasurementModel
    rng = np.random.default_rng(5)
    n = 18 if bias else 15
    for trial in range(200):
        k = int(rng.integers(1, 7))
        P, x, z, H, R, angle = _random_case(rng, n, k, bias)
        thr = float(rng.choice([np.inf, 2.0, 4.0]))
        fast, ref = (Ekf(np.zeros((15, 15)), np.eye(15), np.zeros(15), gyro_bias=bias) for _ in range(2))
        for f in (fast, ref):
            f.x, f.P = x.copy(), P.copy()
        model = MeasurementModel.of(H) if trial % 2 else None          # given, or worked out from H
        u = fast.update(z, H, R, angle, thr, model)
        v = ref.update_textbook(z, H, R, angle, thr)
        assert u.accepted == v.accepted
        np.testing.assert_allclose(u.y, v.y, rtol=0, atol=1e-12)
        np.testing.assert_allclose(u.S, v.S, rtol=0, atol=1e-12)
        assert u.nis == pytest.approx(v.nis, rel=1e-10)
        if v.accepted:
            np.testing.assert_allclose(u.K, v.K, rtol=0, atol=1e-10)
        else:
            assert u.K is None
        np.testing.assert_allclose(fast.x, ref.x, rtol=0, atol=1e-10)
        np.testing.assert_allclose(fast.P, ref.P, rtol=0, atol=1e-10)
        if v.accepted:
            assert np.array_equal(fast.P, fast.P.T)                      # exactly symmetric, as the textbook's


def test_measurement_model_structure():
    from baselines.ekf.filter import MeasurementModel
    H = np.zeros((2, 15))
    H[0, 6], H[1, 11] = 1.0, 1.0
    m = MeasurementModel.of(H)
    assert m.cols.tolist() == [6, 11] and m.Hc is None
    H = np.zeros((1, 18))
    H[0, 11], H[0, 17] = 1.0, 0.9
    m = MeasurementModel.of(H)
    assert m.cols.tolist() == [11, 17] and m.Hc.tolist() == [[1.0, 0.9]]


def test_small_inverse_and_singular_S():
    from baselines.ekf.filter import small_inv
    rng = np.random.default_rng(9)
    for k in range(1, 7):
        S = rng.normal(size=(k, k)) + np.eye(k) * 3
        np.testing.assert_allclose(small_inv(S), np.linalg.inv(S), rtol=1e-12, atol=1e-12)
        with pytest.raises(np.linalg.LinAlgError):
            small_inv(np.zeros((k, k)))
    ekf = Ekf(np.zeros((15, 15)), np.zeros((15, 15)), np.zeros(15))
    H = np.zeros((2, 15))
    H[0, 0], H[1, 1] = 1.0, 1.0
    u = ekf.update(np.ones(2), H, np.zeros((2, 2)))          # S = 0: rejected, as the textbook path does
    assert not u.accepted and np.isnan(u.nis) and u.K is None


def test_schedule_is_robot_localization_queue_order():
    """The up-front processing order equals the cycle loop with a stamp-ordered queue that it replaced."""
    import heapq
    from types import SimpleNamespace
    from baselines.ekf.node import RosFilter
    rng = np.random.default_rng(2)
    t0, period = 1_000_000_000, 20_000_000
    parts = []
    for _ in range(3):
        m = 200
        stamp = t0 + np.sort(rng.integers(0, 3_000_000_000, m))
        recv = stamp + rng.integers(-5_000_000, 60_000_000, m)        # delays, some receive times before stamps
        parts.append(SimpleNamespace(stamp=stamp, recv=recv, ok=rng.random(m) > 0.1))
    f = RosFilter.__new__(RosFilter)
    f.parts = parts
    events, last = f._schedule(t0, period)
    ev = sorted((int(p.recv[i]), int(p.stamp[i]), k, int(i)) for k, p in enumerate(parts) for i in np.flatnonzero(p.ok))
    end = max(e[0] for e in ev)
    out, heap, nxt, tc, cycles = [], [], 0, t0, 0
    while True:
        tc += period
        cycles += 1
        while nxt < len(ev) and ev[nxt][0] <= tc:
            heapq.heappush(heap, (ev[nxt][1], nxt, ev[nxt][2], ev[nxt][3]))
            nxt += 1
        while heap and heap[0][0] <= tc:
            s, _, k, i = heapq.heappop(heap)
            out.append((cycles, s, k, i))
        if tc > end and not heap:
            break
    assert events.tolist() == [list(o) for o in out] and last == cycles


def test_state_buffer_keeps_rows_when_it_grows():
    from baselines.ekf.node import StateBuffer
    buf = StateBuffer(3)
    rows = []
    for step in range(40):              # small reserves, as a streaming filter asks for a few cycles at a time
        buf.reserve(step % 3)
        for _ in range(step % 3):
            i = buf.n
            buf.t[i], buf.x[i], buf.P[i] = i, np.full(3, float(i)), np.eye(3) * i
            buf.n += 1
            rows.append(i)
    assert buf.n == len(rows) and len(buf.t) >= buf.n
    assert buf.t[:buf.n].tolist() == rows
    assert np.array_equal(buf.x[:buf.n, 0], np.array(rows, float))
    assert np.array_equal(buf.P[:buf.n, 2, 2], np.array(rows, float))


def _textbook_update(self, z, H, R, angle_rows=None, threshold=np.inf, model=None):
    return self.update_textbook(z, H, R, angle_rows, threshold)


def _assert_logs_close(fast, ref):
    assert np.array_equal(fast.states.t, ref.states.t)
    for f in ("pose", "pose_cov", "twist", "twist_cov", "bias", "bias_cov"):
        np.testing.assert_allclose(getattr(fast.states, f), getattr(ref.states, f), rtol=0, atol=1e-9, err_msg=f)
    a, b = fast.innovations, ref.innovations
    assert np.array_equal(a.t, b.t) and np.array_equal(a.sensor, b.sensor)
    assert np.array_equal(a.accepted, b.accepted)
    for f in ("y", "S", "nis", "K"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-9, atol=1e-12, err_msg=f)
    assert list(fast.diagnostics.message) == list(ref.diagnostics.message)


@pytest.mark.parametrize("name", ["ekf", "ekf+bias", "ekf+bias-guarded"])
def test_full_run_fast_update_equals_textbook_update(short, name, monkeypatch):
    """The whole run (the node's loop, the log) through `update` and through `update_textbook` agree."""
    from graphfuse import registry
    est = registry.get(name)
    fast = registry.run_estimator(name, short, est.load_config(None))
    monkeypatch.setattr(Ekf, "update", _textbook_update)
    ref = registry.run_estimator(name, short, est.load_config(None))
    assert len(fast.states) > 100 and len(fast.innovations) > 1000
    _assert_logs_close(fast, ref)


def test_full_run_fast_update_equals_textbook_update_on_test2(test2_bag, monkeypatch):
    """The same on robot_localization's own bag and YAML: 3D, pose parts with angle rows, no two_d_mode."""
    from baselines.ekf import EKF
    from graphfuse.io.bag import read_bag
    from graphfuse.registry import run_estimator
    rec = read_bag(test2_bag)
    yaml = test2_bag.parent / "test_ekf_localization_node_bag2.yaml"
    fast = run_estimator("ekf", rec, EKF.load_config(str(yaml)))
    monkeypatch.setattr(Ekf, "update", _textbook_update)
    ref = run_estimator("ekf", rec, EKF.load_config(str(yaml)))
    _assert_logs_close(fast, ref)
