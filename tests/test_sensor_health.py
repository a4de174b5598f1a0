"""The sensor-health monitor on constructed streams: each test can fail, each decision names its evidence."""
import numpy as np
import pytest

from graphfuse.errors import GraphfuseError
from graphfuse.sensor_health import GRAVITY, HealthConfig, SensorHealth

W, I, S = "/wheel/odom", "/imu/data", "/scan"
T0 = 1_000_000_000_000


def drive(health, seconds, *, gyro_sign=1.0, accel_z=GRAVITY, v=1.0, rate=None, imu_gap=None, seed=0,
          wheel_gap=None, scan_sign=None):
    """A rover at speed v turning at rate(t), wheels 50 Hz and IMU 100 Hz, fed and advanced every 20 ms; with
    `scan_sign`, scan-match yaw rates at 10 Hz (times that sign)."""
    rng = np.random.default_rng(seed)
    rate = rate or (lambda t: 0.4 * np.sin(0.5 * t))
    for step in range(int(seconds * 50)):
        t = step / 50.0
        t_ns = T0 + int(t * 1e9)
        if scan_sign is not None and step % 5 == 4:       # the match over the last 0.1 s, stamped at its middle
            health.scan_rows(T0 + int((t - 0.05) * 1e9), scan_sign * rate(t - 0.05) + 0.01 * rng.standard_normal())
        if not (wheel_gap and wheel_gap[0] <= t < wheel_gap[1]):
            health.wheel_rows(t_ns, v, rate(t) + 0.01 * rng.standard_normal())
        for half in (0.0, 0.01):
            ti = t + half
            if imu_gap and imu_gap[0] <= ti < imu_gap[1]:
                continue
            w = rate(ti)
            gyro = [0.0, 0.0, gyro_sign * w + 0.005 * rng.standard_normal()]
            acc = [0.02 * rng.standard_normal(), v * w + 0.05 * rng.standard_normal(),
                   accel_z + 0.05 * rng.standard_normal()]
            health.imu_rows(T0 + int(ti * 1e9), gyro, acc)
        health.advance(t_ns)
    return health


def monitor(**kw):
    return SensorHealth(HealthConfig(enabled=True, **kw), W, I)


def actions(h):
    return [(e.action, e.sensor, e.test) for e in h.events]


def test_nominal_drive_raises_nothing():
    h = drive(monitor(), 60.0)
    assert h.events == []
    assert h.admitted(W) and h.admitted(I)


def test_upside_down_accelerometer_quarantines_the_imu_within_the_first_window():
    h = drive(monitor(), 10.0, accel_z=-GRAVITY, gyro_sign=-1.0)
    first = h.events[0]
    assert (first.action, first.sensor, first.test) == ("quarantine", I, "gravity")
    assert (first.t_ns - T0) * 1e-9 <= 0.5
    assert first.statistic < -0.9
    assert h.admitted(W) and not h.admitted(I)
    assert all(e.sensor == I for e in h.events)       # the wheels are never blamed


def test_gyro_sign_flip_alone_is_blamed_on_the_gyro_by_the_centripetal_acceleration():
    h = drive(monitor(), 20.0, gyro_sign=-1.0)
    q = [e for e in h.events if e.action == "quarantine"]
    assert q and q[0].sensor == I and q[0].test == "yaw-sign"
    assert "centripetal" in q[0].message and h.admitted(W)


def test_turning_on_the_spot_cannot_tell_which_yaw_rate_is_wrong():
    h = drive(monitor(), 20.0, gyro_sign=-1.0, v=0.0)
    assert [a for a in actions(h) if a[0] == "quarantine"] == []
    assert ("alarm", I, "yaw-sign") in actions(h)
    assert h.admitted(W) and h.admitted(I)


def scan_monitor():
    return SensorHealth(HealthConfig(enabled=True), W, I, scan=S)


def test_a_scan_decides_which_yaw_rate_is_wrong_on_the_spot():
    """Turning on the spot with the gyro reversed: no centripetal acceleration to tell, but the scan matcher's yaw
    increments side with the wheels, so the gyro is quarantined; with the wheels reversed, the wheels are."""
    h = drive(scan_monitor(), 20.0, gyro_sign=-1.0, v=0.0, scan_sign=1.0)
    q = [e for e in h.events if e.action == "quarantine"]
    assert q and (q[0].sensor, q[0].test) == (I, "yaw-sign") and "scan" in q[0].message, actions(h)
    assert h.admitted(W) and h.admitted(S)
    h = drive(scan_monitor(), 20.0, gyro_sign=-1.0, v=0.0, scan_sign=-1.0)    # gyro and scan agree: the wheels
    q = [e for e in h.events if e.action == "quarantine"]
    assert q and (q[0].sensor, q[0].test) == (W, "yaw-sign"), actions(h)
    assert h.admitted(I) and h.admitted(S)


def test_a_reversed_scan_is_quarantined_and_an_honest_one_raises_nothing():
    h = drive(scan_monitor(), 30.0, scan_sign=-1.0)
    q = [e for e in h.events if e.action == "quarantine"]
    assert [(e.sensor, e.test) for e in q] == [(S, "scan-sign")], actions(h)
    assert "upside down" in q[0].message and h.admitted(W) and h.admitted(I)
    assert drive(scan_monitor(), 60.0, scan_sign=1.0).events == []


def test_dropout_is_quarantined_when_stale_and_readmitted_after_passing_again():
    cfg = HealthConfig(enabled=True)
    h = drive(SensorHealth(cfg, W, I), 30.0, imu_gap=(12.0, 22.0))
    q = [e for e in h.events if e.sensor == I]
    assert [(e.action, e.test) for e in q] == [("quarantine", "stale"), ("readmit", "all")]
    t_q, t_r = ((e.t_ns - T0) * 1e-9 for e in q)
    assert 12.0 + cfg.stale_s <= t_q <= 12.0 + cfg.stale_s + cfg.step_s + 0.02
    assert 22.0 + cfg.readmit_s <= t_r <= 22.0 + cfg.readmit_s + 2 * cfg.step_s + 0.02
    s = h.summary()["sensors"][I]["quarantined"]
    assert len(s) == 1 and s[0] == [q[0].t_ns, q[1].t_ns]


def test_rows_fed_ahead_give_the_same_decisions_as_rows_fed_in_step():
    """The same drive with a dropout, every row fed before the first advance: the stale quarantine and the
    re-admission come at the same times (each test reads only rows stamped up to its evaluation time)."""
    in_step = drive(monitor(), 30.0, imu_gap=(12.0, 22.0))

    class Recorder:          # collects the drive's rows, advances nothing
        def __init__(self):
            self.calls = []

        def wheel_rows(self, *a):
            self.calls.append(("wheel_rows", a))

        def imu_rows(self, *a):
            self.calls.append(("imu_rows", a))

        def advance(self, t_ns):
            self.calls.append(("advance", (t_ns,)))

    rec = drive(Recorder(), 30.0, imu_gap=(12.0, 22.0))
    ahead = monitor()
    for name, a in rec.calls:
        if name != "advance":
            getattr(ahead, name)(*a)
    for name, a in rec.calls:
        if name == "advance":
            ahead.advance(*a)
    assert [(e.t_ns, e.sensor, e.action, e.test) for e in ahead.events] == \
        [(e.t_ns, e.sensor, e.action, e.test) for e in in_step.events]
    assert ("quarantine", I, "stale") in actions(ahead)


def test_windowed_nis_isolates_a_third_sensor_but_not_one_of_the_yaw_rate_pair():
    cfg = HealthConfig(enabled=True, window_s=1.0)
    h = SensorHealth(cfg, W, I, others=["/gps"])
    for k in range(200):
        t = T0 + k * 20_000_000
        h.wheel_rows(t, 1.0, 0.0)
        h.imu_rows(t, [0, 0, 0], [0, 0, GRAVITY])
        h.seen("/gps", t)
        h.innovation(W, t, 1.0, 1)
        h.innovation(I, t, 1.0, 1)
        h.innovation("/gps", t, 30.0 if k >= 100 else 2.0, 2)     # consistent, then far off
        h.advance(t)
    q = [e for e in h.events if e.action == "quarantine"]
    assert [(e.sensor, e.test) for e in q] == [("/gps", "nis")]
    assert (q[0].t_ns - T0) * 1e-9 == pytest.approx(2.0, abs=0.6)
    assert q[0].statistic > q[0].bound

    h2 = SensorHealth(cfg, W, I)
    for k in range(200):
        t = T0 + k * 20_000_000
        h2.wheel_rows(t, 1.0, 0.0)
        h2.imu_rows(t, [0, 0, 0], [0, 0, GRAVITY])
        h2.innovation(W, t, 30.0 if k >= 100 else 1.0, 1)
        h2.advance(t)
    assert [(e.action, e.sensor, e.test) for e in h2.events] == [("alarm", W, "nis")]
    assert "same yaw rate" in h2.events[0].message


def test_same_inputs_give_the_same_decisions():
    a = drive(monitor(), 30.0, imu_gap=(10.0, 15.0), accel_z=GRAVITY)
    b = drive(monitor(), 30.0, imu_gap=(10.0, 15.0), accel_z=GRAVITY)
    assert a.events and a.summary() == b.summary()
    c = drive(monitor(), 30.0, imu_gap=(10.0, 15.0), accel_z=GRAVITY, seed=1)     # other noise, same decisions
    assert [(e.t_ns, e.action, e.sensor, e.test) for e in c.events] == [(e.t_ns, e.action, e.sensor, e.test)
                                                                         for e in a.events]


@pytest.mark.parametrize("key,value", [("window_s", 0), ("alpha", 1.0), ("min_dof", 2.5), ("enabled", "yes"),
                                       ("sign_correlation", 0.3), ("stale_s", float("nan")), ("nope", 1)])
def test_bad_options_name_the_key(key, value):
    with pytest.raises(GraphfuseError, match=f"guard.{key}"):
        HealthConfig.from_options({key: value}, "ekf+bias-guarded")
