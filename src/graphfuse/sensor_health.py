"""Sensor-health monitor shared by the estimators: notice a faulty sensor online, quarantine it, re-admit it.

Fault detection and isolation (FDI) from two kinds of evidence, evaluated every `step_s` on windows of data
stamped at or before the evaluation time (causal: the same in a batch run and a streaming one):

- **Consistency with the belief** (per sensor, from the estimator's innovations): the windowed NIS test,
  sum of y' S^-1 y over the last `window_s` against the chi-square quantile chi2(1 - alpha, sum of dof). A failure
  says the sensor and the rest of the belief disagree; it does not say which is wrong when the belief follows
  that sensor (a gyro that dominates the yaw rate makes the *wheels* fail). So it isolates a sensor only when no
  other monitored sensor fails at the same time; otherwise it is an alarm that names both.
- **Redundancy between raw sensors** (estimator-independent, in the base frame):
  - *gravity*: an IMU's mean specific force over `gravity_window_s` must point up the base z axis (a level or
    ramped rover reads +g cos(tilt)); a z axis that reads -g is a sign flip or an upside-down mount.
  - *yaw-rate sign*: wheel yaw rate against gyro z over `sign_window_s` while both turn (RMS >= `sign_min_rate`);
    a correlation through the origin below `sign_correlation` is a sign disagreement (a wheel yaw rate the gyro
    does not see at all, as a skidding robot's, is not). The culprit is the yaw source the IMU's centripetal
    acceleration does not confirm (a_y = v w on a rover turning at speed v): its correlations with v w_gyro and
    v w_wheel, beyond +-0.5. A scan matcher's yaw increments (`scan_rows`), when given, are a third witness
    and decide first: the yaw rate the scan contradicts (beyond +-0.5) is the culprit, on the spot too, where
    there is no centripetal acceleration. Without a clear culprit it is an alarm only.
  - *scan-sign*: scan-match yaw increments against both others while those two agree: a correlation below
    `sign_correlation` with each quarantines the laser (mounted upside down, or a wrong frame).
  - *stale*: no message for `stale_s`.

A sensor that fails a test that isolates it is quarantined (the estimator stops fusing it, keeps computing its
innovations when it has them); it is re-admitted once every test it is subject to has passed for `readmit_s`
and it is not stale. Each quarantine, re-admission and alarm is a HealthEvent (time, sensor, test, statistic,
bound, message), which the estimators turn into diagnostics and keep in the log's meta["health"].

Pure maths on arrays: no files, no bags, no estimator. `HealthConfig.from_options` validates a dict of options.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np
from scipy.stats import chi2

from graphfuse.errors import GraphfuseError

GRAVITY = 9.80665
QUARANTINE, READMIT, ALARM = "quarantine", "readmit", "alarm"


@dataclass(frozen=True)
class HealthConfig:
    enabled: bool = False
    step_s: float = 0.1              # s: the tests run at this period (a smoother keyframe step)
    window_s: float = 2.0            # s: windowed NIS
    alpha: float = 1e-7              # false-alarm probability of one windowed NIS test
    min_dof: int = 10                # innovation dof a window needs before its NIS is tested
    stale_s: float = 0.5             # s: silent this long -> quarantined
    gravity_window_s: float = 1.0    # s
    gravity_min_cos: float = 0.5     # the mean specific force's direction must be within 60 deg of base +z
    sign_window_s: float = 3.0       # s
    sign_min_rate: float = 0.1       # rad/s RMS wheel yaw rate for the sign test to run
    sign_correlation: float = -0.5   # below: the yaw rates disagree in sign
    centripetal_min: float = 0.05    # m/s^2 RMS v w the centripetal tie-break needs (a turn on the spot has none)
    readmit_s: float = 2.0           # s: a quarantined sensor passes every test this long to come back

    HELP = {
        "enabled": "monitor the sensors and quarantine a faulty one (true/false)",
        "step_s": "s between two evaluations of the tests (> 0)",
        "window_s": "s of innovations summed by the windowed NIS test (> 0)",
        "alpha": "false-alarm probability of one windowed NIS test (0 < alpha < 1)",
        "min_dof": "innovation degrees of freedom a window needs before it is tested (>= 1)",
        "stale_s": "s without a message before a sensor is quarantined as stale (> 0)",
        "gravity_window_s": "s of accelerometer data averaged by the gravity test (> 0)",
        "gravity_min_cos": "cosine between the mean specific force and base +z below which the IMU fails (-1..1)",
        "sign_window_s": "s of yaw rates compared by the yaw-rate sign test (> 0)",
        "sign_min_rate": "rad/s RMS wheel yaw rate the sign test needs (> 0)",
        "sign_correlation": "wheel-gyro yaw-rate correlation below which they disagree in sign (-1..0)",
        "centripetal_min": "m/s^2 RMS centripetal acceleration v w the tie-break between the yaw rates needs (> 0)",
        "readmit_s": "s a quarantined sensor must pass every test before it is fused again (> 0)",
    }

    @classmethod
    def from_options(cls, options: dict, where: str) -> "HealthConfig":
        """A config from {option: value} (values may be strings from --set), each checked, naming `where`."""
        known = {f.name: f for f in fields(cls)}
        out = {}
        for key, value in options.items():
            if key not in known:
                raise GraphfuseError(f"{where}: unknown option 'guard.{key}' (known: "
                                     f"{', '.join('guard.' + k for k in sorted(known))})")
            if key == "enabled":
                if isinstance(value, str) and value.lower() in ("true", "false"):
                    value = value.lower() == "true"
                if not isinstance(value, bool):
                    raise GraphfuseError(f"{where}: option guard.enabled: expected true or false, found {value!r}")
                out[key] = value
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                v = math.nan
            lo, hi = {"alpha": (0.0, 1.0), "gravity_min_cos": (-1.0, 1.0), "sign_correlation": (-1.0, 0.0)}.get(
                key, (0.0, math.inf))
            bad = isinstance(value, bool) or not math.isfinite(v) or not lo <= v <= hi or \
                (key in ("alpha",) and v in (0.0, 1.0)) or (hi == math.inf and v <= 0)
            if key == "min_dof":
                bad = bad or v != int(v) or v < 1
                v = int(v)
            if bad:
                raise GraphfuseError(f"{where}: option guard.{key}: expected {cls.HELP[key]}, found {value!r}")
            out[key] = v
        return cls(**out)


@dataclass(frozen=True)
class HealthEvent:
    t_ns: int
    sensor: str
    action: str          # quarantine | readmit | alarm
    test: str            # nis | gravity | yaw-sign | stale
    statistic: float
    bound: float
    message: str

    def as_dict(self) -> dict:
        return {"t_ns": self.t_ns, "sensor": self.sensor, "action": self.action, "test": self.test,
                "statistic": self.statistic, "bound": self.bound, "message": self.message}


@dataclass
class _Sensor:
    name: str
    role: str                                     # wheel | imu | other
    last_ns: int | None = None                    # newest message stamped at or before the last evaluation
    ahead: list = field(default_factory=list)      # stamps fed beyond it (arrays and single ints), not yet reached
    ahead_sorted: bool = False                     # ahead is one sorted array
    quarantined_at: int | None = None             # quarantine start, None when admitted
    passing_since: int | None = None              # all tests passed continuously since (while quarantined)
    nis: deque = field(default_factory=deque)     # (t_ns, nis, dof)
    intervals: list = field(default_factory=list)  # closed quarantines [start, end)
    alarmed: set = field(default_factory=set)     # tests currently in alarm (said once per episode)


def _window(t: np.ndarray, t0: int, t1: int) -> slice:
    return slice(int(np.searchsorted(t, t0, "right")), int(np.searchsorted(t, t1, "right")))


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    """sum(a b) / sqrt(sum(a^2) sum(b^2)): the correlation through the origin. A sign flip gives -1; a sensor
    reading ~0 while the other turns gives ~0 (a mean-removed correlation would be noise there)."""
    na, nb = float(np.sqrt(np.sum(a * a))), float(np.sqrt(np.sum(b * b)))
    if na < 1e-12 or nb < 1e-12:
        return math.nan
    return float(np.sum(a * b) / (na * nb))


class _Series:
    """Time series of rows (stamps in ns, sorted on read), keeping only the newest `keep_ns` of them."""

    def __init__(self, width: int, keep_ns: int):
        self.t, self.x, self.width, self.keep_ns = [], [], width, keep_ns
        self.rows_t, self.rows_x = [], []       # single rows (a filter's messages one by one), batched on read
        self._cache = None

    def add(self, t_ns: np.ndarray, x: np.ndarray) -> None:
        if len(t_ns):
            self.t.append(np.asarray(t_ns, np.int64))
            self.x.append(np.asarray(x, float).reshape(len(t_ns), self.width))
            self._cache = None

    def add_row(self, t_ns: int, x) -> None:
        self.rows_t.append(int(t_ns))
        self.rows_x.append(x)
        self._cache = None

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            if self.rows_t:
                self.t.append(np.array(self.rows_t, np.int64))
                self.x.append(np.array(self.rows_x, float).reshape(len(self.rows_t), self.width))
                self.rows_t, self.rows_x = [], []
            if not self.t:
                self._cache = (np.zeros(0, np.int64), np.zeros((0, self.width)))
            else:
                t, x = np.concatenate(self.t), np.concatenate(self.x)
                o = np.argsort(t, kind="stable")
                o = o[t[o] > t[o[-1]] - self.keep_ns]
                self.t, self.x = [t[o]], [x[o]]
                self._cache = (t[o], x[o])
        return self._cache


class SensorHealth:
    """The monitor of one run. Feed it raw base-frame rows (`wheel_rows`, `imu_rows`) as they arrive and each
    innovation as it is computed (`innovation`); call `advance(t)` before deciding whether to fuse a
    measurement stamped t (`admitted`). Every test takes only rows stamped at or before the evaluation time, so
    rows may be fed ahead of `advance` (the EKF feeds each message as it fuses it, the smoother each keyframe
    interval before advancing to its end, a batch caller everything at once) and the decisions stay the same."""

    def __init__(self, cfg: HealthConfig, wheel: str | None = None, imu: str | None = None, others=(),
                 origin_ns: int | None = None, scan: str | None = None):
        """`origin_ns`: the tests run at origin + n step_s (e.g. a smoother's keyframe times); default the first
        message's stamp. `scan`: a laser whose scan-match yaw increments (`scan_rows`) are a third yaw rate."""
        self.cfg = cfg
        self.origin_ns = origin_ns
        self.sensors: dict[str, _Sensor] = {}
        for name, role in ((wheel, "wheel"), (imu, "imu"), (scan, "scan"), *((o, "other") for o in others)):
            if name is not None and name not in self.sensors:
                self.sensors[name] = _Sensor(name, role)
        self.wheel, self.imu, self.scan = wheel, imu, scan
        keep = int((max(cfg.sign_window_s, cfg.gravity_window_s) + 1.0) * 1e9)
        self._wheel = _Series(2, keep)    # v forward, yaw rate
        self._imu = _Series(6, keep)      # gyro xyz, specific force xyz
        self._scan = _Series(1, keep)     # scan-match yaw rate
        self._step = int(round(cfg.step_s * 1e9))
        self._next: int | None = None     # the next evaluation time
        self._nis_bound: dict[int, float] = {}
        self.events: list[HealthEvent] = []
        self.t_first: int | None = None
        self.t_last: int | None = None

    # ---------------------------------------------------------------- inputs
    def _seen(self, name: str | None, t_ns: np.ndarray) -> None:
        if name in self.sensors and len(t_ns):
            s = self.sensors[name]
            s.ahead.append(np.asarray(t_ns, np.int64))
            s.ahead_sorted = False
            t_min = int(np.min(t_ns))
            self.t_first = t_min if self.t_first is None else min(self.t_first, t_min)

    def wheel_rows(self, t_ns: np.ndarray, v_forward: np.ndarray, yaw_rate: np.ndarray) -> None:
        """Wheel odometry in the base frame: forward speed and yaw rate, m/s and rad/s."""
        t_ns = np.atleast_1d(t_ns)
        self._seen(self.wheel, t_ns)
        self._wheel.add(t_ns, np.column_stack([np.atleast_1d(v_forward), np.atleast_1d(yaw_rate)]))

    def imu_rows(self, t_ns: np.ndarray, gyro: np.ndarray, specific_force: np.ndarray) -> None:
        """IMU rows rotated into the base frame: angular rate (rad/s) and specific force (m/s^2, +g up at rest)."""
        t_ns = np.atleast_1d(t_ns)
        self._seen(self.imu, t_ns)
        self._imu.add(t_ns, np.column_stack([np.atleast_2d(gyro), np.atleast_2d(specific_force)]))

    def scan_rows(self, t_ns, yaw_rate) -> None:
        """Scan-match yaw increments over their interval / its length (rad/s), stamped at the interval's middle."""
        t_ns = np.atleast_1d(np.asarray(t_ns, np.int64))
        self._seen(self.scan, t_ns)
        self._scan.add(t_ns, np.atleast_1d(np.asarray(yaw_rate, float)))

    def wheel_row(self, t_ns: int, v_forward: float, yaw_rate: float) -> None:
        """One wheel odometry message (wheel_rows for one row, without the array overhead)."""
        self._seen_one(self.wheel, t_ns)
        self._wheel.add_row(t_ns, (v_forward, yaw_rate))

    def imu_row(self, t_ns: int, gyro_and_force) -> None:
        """One IMU message: its six values, gyro then specific force, in the base frame."""
        self._seen_one(self.imu, t_ns)
        self._imu.add_row(t_ns, gyro_and_force)

    def _seen_one(self, name: str | None, t_ns: int) -> None:
        s = self.sensors.get(name)
        if s is not None:
            t_ns = int(t_ns)
            s.ahead.append(t_ns)
            s.ahead_sorted = False
            if self.t_first is None or t_ns < self.t_first:
                self.t_first = t_ns

    def seen(self, sensor: str, t_ns: int) -> None:
        """A message of a sensor without raw tests (for the stale test)."""
        if sensor in self.sensors:
            self._seen(sensor, np.atleast_1d(t_ns))

    def innovation(self, sensor: str, t_ns: int, nis: float, dof: int) -> None:
        s = self.sensors.get(sensor)
        if s is not None and math.isfinite(nis) and nis >= 0 and dof > 0:
            s.nis.append((int(t_ns), float(nis), int(dof)))

    def admitted(self, sensor: str) -> bool:
        s = self.sensors.get(sensor)
        return s is None or s.quarantined_at is None

    # ---------------------------------------------------------------- tests
    def _nis_test(self, s: _Sensor, t: int) -> tuple[float, float] | None:
        lo = t - int(self.cfg.window_s * 1e9)
        while s.nis and s.nis[0][0] <= lo:
            s.nis.popleft()
        rows = [r for r in s.nis if r[0] <= t]
        dof = sum(r[2] for r in rows)
        if dof < self.cfg.min_dof:
            return None
        if dof not in self._nis_bound:
            self._nis_bound[dof] = float(chi2.ppf(1.0 - self.cfg.alpha, dof))
        return sum(r[1] for r in rows), self._nis_bound[dof]

    def _gravity_test(self, t: int) -> tuple[float, float] | None:
        ti, xi = self._imu.arrays()
        w = _window(ti, t - int(self.cfg.gravity_window_s * 1e9), t)
        if w.stop - w.start < 5:
            return None
        f = xi[w, 3:6].mean(axis=0)
        norm = float(np.linalg.norm(f))
        if not 0.5 * GRAVITY <= norm <= 1.5 * GRAVITY:     # not m/s^2 of a resting accelerometer: no verdict
            return None
        return f[2] / norm, self.cfg.gravity_min_cos

    def _scan_witness(self, lo: int, t: int, t_i: np.ndarray, gz: np.ndarray, w_wheel: np.ndarray):
        """(scan vs gyro, scan vs wheels) correlations through the origin at the scan rows in (lo, t], the others
        interpolated there (t_i: seconds after lo); None without a scan turning at sign_min_rate RMS."""
        if self.scan not in self.sensors:
            return None
        ts, xs = self._scan.arrays()
        ws = _window(ts, lo, t)
        t_s = (ts[ws] - lo) * 1e-9
        keep = (t_s >= t_i[0]) & (t_s <= t_i[-1])
        if keep.sum() < 5:
            return None
        w_scan = xs[ws][keep, 0]
        if float(np.sqrt(np.mean(w_scan ** 2))) < self.cfg.sign_min_rate:
            return None
        t_s = t_s[keep]
        c_g, c_w = _cosine(w_scan, np.interp(t_s, t_i, gz)), _cosine(w_scan, np.interp(t_s, t_i, w_wheel))
        return (c_g, c_w) if math.isfinite(c_g) and math.isfinite(c_w) else None

    def _sign_test(self, t: int) -> tuple[float, float, str | None, str, tuple | None] | None:
        """(correlation, bound, culprit or None, the witness that named it, the scan's correlations with gyro and
        wheels or None) of wheel yaw rate vs gyro z, both on the gyro's stamps."""
        tw, xw = self._wheel.arrays()
        ti, xi = self._imu.arrays()
        lo = t - int(self.cfg.sign_window_s * 1e9)
        ww, wi = _window(tw, lo, t), _window(ti, lo, t)
        if ww.stop - ww.start < 5 or wi.stop - wi.start < 10:
            return None
        t_w = (tw[ww] - lo) * 1e-9
        t_i = (ti[wi] - lo) * 1e-9
        inside = (t_i >= t_w[0]) & (t_i <= t_w[-1])
        if inside.sum() < 10:
            return None
        t_i = t_i[inside]
        v = np.interp(t_i, t_w, xw[ww, 0])
        w_wheel = np.interp(t_i, t_w, xw[ww, 1])
        gz, ay = xi[wi][inside, 2], xi[wi][inside, 4]
        if min(float(np.sqrt(np.mean(w_wheel ** 2))), float(np.sqrt(np.mean(gz ** 2)))) < self.cfg.sign_min_rate:
            return None
        c = _cosine(w_wheel, gz)
        scan = self._scan_witness(lo, t, t_i, gz, w_wheel)
        if not math.isfinite(c) or c >= self.cfg.sign_correlation:
            return (c, self.cfg.sign_correlation, None, "", scan) if math.isfinite(c) else None
        # A third yaw rate (the scan matcher's) sides with one of the two: the other is wrong, even on the spot
        if scan is not None:
            c_g, c_w = scan
            if c_w > 0.5 and c_g < -0.5:
                return c, self.cfg.sign_correlation, self.imu, f"the scan's yaw increments (correlation {c_w:+.2f})", scan
            if c_g > 0.5 and c_w < -0.5:
                return c, self.cfg.sign_correlation, self.wheel, f"the scan's yaw increments (correlation {c_g:+.2f})", scan
        # Which yaw rate does the centripetal acceleration (a_y = v w) confirm?
        c_gyro, c_wheel = _cosine(ay, v * gz), _cosine(ay, v * w_wheel)
        culprit = None
        turning_at_speed = float(np.sqrt(np.mean((v * w_wheel) ** 2))) >= self.cfg.centripetal_min
        if turning_at_speed and math.isfinite(c_gyro) and math.isfinite(c_wheel):
            if c_gyro < -0.5 and c_wheel > 0.5:
                culprit = self.imu
            elif c_wheel < -0.5 and c_gyro > 0.5:
                culprit = self.wheel
        return c, self.cfg.sign_correlation, culprit or "", "the centripetal acceleration", scan

    # ---------------------------------------------------------------- evaluation
    def advance(self, t_ns: int) -> None:
        """Run the tests at every evaluation time up to t_ns (each on data stamped at or before it)."""
        if self.t_first is None:
            return
        if self._next is None:
            self._next = (self.origin_ns if self.origin_ns is not None else self.t_first) + self._step
        while self._next <= t_ns:
            self._evaluate(self._next)
            self._next += self._step
        self.t_last = t_ns if self.t_last is None else max(self.t_last, t_ns)

    @staticmethod
    def _reach(s: _Sensor, t: int) -> None:
        """last_ns: the newest stamp at or before t, whatever was fed beyond it (the stale test stays causal)."""
        if not s.ahead:
            return
        if len(s.ahead) > 1 or not isinstance(s.ahead[0], np.ndarray) or not s.ahead_sorted:
            # new stamps since the last evaluation: one sorted array, so each evaluation is a binary search
            s.ahead = [np.sort(np.concatenate([np.atleast_1d(np.asarray(a, np.int64)) for a in s.ahead]))]
            s.ahead_sorted = True
        fed = s.ahead[0]
        n = int(np.searchsorted(fed, t, side="right"))
        if n:
            newest = int(fed[n - 1])
            s.last_ns = newest if s.last_ns is None else max(s.last_ns, newest)
        s.ahead = [fed[n:]] if n < fed.size else []

    def _event(self, t: int, s: _Sensor, action: str, test: str, stat: float, bound: float, msg: str) -> None:
        self.events.append(HealthEvent(int(t), s.name, action, test, float(stat), float(bound), msg))

    def _evaluate(self, t: int) -> None:
        cfg = self.cfg
        fails: dict[str, list[tuple]] = {n: [] for n in self.sensors}       # name -> [(test, stat, bound, msg)]
        alarms: list[tuple] = []
        for s in self.sensors.values():
            self._reach(s, t)
            if s.last_ns is not None and t - s.last_ns > cfg.stale_s * 1e9:
                fails[s.name].append(("stale", (t - s.last_ns) * 1e-9, cfg.stale_s,
                                      f"no message for {(t - s.last_ns) * 1e-9:.2f} s (> {cfg.stale_s:g} s)"))
        if self.imu in self.sensors:
            g = self._gravity_test(t)
            if g is not None and g[0] < g[1]:
                fails[self.imu].append(("gravity", g[0], g[1], f"mean specific force points {math.degrees(math.acos(max(-1.0, min(1.0, g[0])))):.0f} "
                                        f"deg from base +z (cos {g[0]:+.2f} < {g[1]:g}): the IMU's z axis is "
                                        f"flipped or the mount is wrong"))
        if self.imu in self.sensors and self.wheel in self.sensors:
            sg = self._sign_test(t)
            if sg is not None and sg[2] is None and sg[4] is not None and max(sg[4]) < sg[1]:
                c_g, c_w = sg[4]
                fails[self.scan].append(("scan-sign", max(sg[4]), sg[1], f"scan-match yaw increments disagree in "
                                         f"sign with both the gyro ({c_g:+.2f}) and the wheels ({c_w:+.2f}), which "
                                         f"agree ({sg[0]:+.2f}): the laser is mounted upside down or its frame is "
                                         f"wrong"))
            if sg is not None and sg[2] is not None:
                c, bound, culprit, witness, _ = sg
                msg = (f"wheel and gyro yaw rates disagree in sign (correlation {c:+.2f} < {bound:g})")
                out = [n for n in (self.wheel, self.imu) if not self.admitted(n)]
                if not culprit and len(out) == 1:
                    # one of the pair is quarantined already (e.g. by gravity): the disagreement keeps it there
                    fails[out[0]].append(("yaw-sign", c, bound, msg))
                elif culprit:
                    other = self.wheel if culprit == self.imu else self.imu
                    fails[culprit].append(("yaw-sign", c, bound, msg + f"; {witness} side with {other}"))
                else:
                    alarms.append((self.imu, "yaw-sign", c, bound, msg + "; the centripetal acceleration cannot "
                                   "tell which is wrong (and no scan sides with either): neither is quarantined"))
        nis_fail = {}
        for s in self.sensors.values():
            r = self._nis_test(s, t)
            if r is not None and r[0] > r[1]:
                nis_fail[s.name] = r
        pair = {self.wheel, self.imu}
        for name, (stat, bound) in nis_fail.items():
            others = [o for o in nis_fail if o != name]
            msg = f"windowed NIS {stat:.1f} > {bound:.1f} (chi-square, {cfg.window_s:g} s, alpha {cfg.alpha:g})"
            isolated = not others and not any(fails[o] for o in fails if o != name and self.admitted(o))
            last = all(not self.admitted(o) or fails[o] for o in self.sensors if o != name)
            # wheels and gyro both measure the yaw rate and the belief follows the more precise one: an NIS
            # failure of either cannot say which is wrong (the raw tests decide between them)
            paired = name in pair and (pair - {name}) <= set(self.sensors)
            if isolated and not last and not paired:
                fails[name].append(("nis", stat, bound, msg))
            else:
                why = (f"{', '.join(others)} fails too: not isolated" if others else
                       "no other sensor is admitted: the last one is not quarantined" if last else
                       f"it and {(pair - {name}).pop()} measure the same yaw rate: the NIS cannot tell which is "
                       f"wrong" if paired else "another sensor fails a test: not isolated")
                alarms.append((name, "nis", stat, bound, f"{msg}; {why}"))
        for name, test, stat, bound, msg in alarms:
            s = self.sensors[name]
            if test not in s.alarmed and s.quarantined_at is None:
                s.alarmed.add(test)
                self._event(t, s, ALARM, test, stat, bound, msg)
        for s in self.sensors.values():
            active = {a[1] for a in alarms if a[0] == s.name}
            s.alarmed &= active
            f = fails[s.name]
            if s.quarantined_at is None:
                if f:
                    test, stat, bound, msg = f[0]
                    s.quarantined_at, s.passing_since = t, None
                    self._event(t, s, QUARANTINE, test, stat, bound, f"{s.name} quarantined: {msg}")
            elif f:
                s.passing_since = None
            else:
                if s.passing_since is None:
                    s.passing_since = t
                elif t - s.passing_since >= cfg.readmit_s * 1e9:
                    s.intervals.append((s.quarantined_at, t))
                    self._event(t, s, READMIT, "all", (t - s.passing_since) * 1e-9, cfg.readmit_s,
                                f"{s.name} re-admitted: every test passed for {(t - s.passing_since) * 1e-9:.2f} s "
                                f"after {(t - s.quarantined_at) * 1e-9:.2f} s in quarantine")
                    s.quarantined_at = s.passing_since = None

    # ---------------------------------------------------------------- results
    def summary(self, t_end: int | None = None) -> dict:
        """Plain data for the log's meta["health"]: the config, each sensor's quarantine intervals (an open one
        closed at t_end) and every event."""
        t_end = t_end if t_end is not None else self.t_last
        out = {}
        for s in self.sensors.values():
            iv = list(s.intervals)
            if s.quarantined_at is not None and t_end is not None:
                iv.append((s.quarantined_at, max(t_end, s.quarantined_at)))
            out[s.name] = {"role": s.role, "quarantined": [[int(a), int(b)] for a, b in iv]}
        return {"config": {f.name: getattr(self.cfg, f.name) for f in fields(self.cfg)},
                "t_start_ns": self.t_first, "t_end_ns": t_end, "sensors": out,
                "events": [e.as_dict() for e in self.events]}
