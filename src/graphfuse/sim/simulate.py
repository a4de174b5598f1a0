"""Simulate a differential-drive rover on the physics grid (>= 1 kHz) and sample its sensors.

Truth: the route gives travelled distance s(t) and heading theta(t) in closed form; position is integrated
with Simpson's rule on the physics grid (half-step samples), so truth is exact to ~1e-12 m.

Sensors (header stamp = time of measurement; receive time = stamp + transport delay [+ |N(0, jitter)|]):
- wheel encoders: each wheel's rotation = ground travel x slip factor + noise (var = k^2 |travel|), quantised
  to ticks; /wheel/odom integrates the tick increments (midpoint heading) and propagates its covariance with
  the same noise model. Pose covariance carries only the travel noise (tick quantisation does not accumulate:
  counts are cumulative); twist covariance adds the quantisation of one interval (2 x q^2/12 per wheel).
  Variables the wheels cannot observe (z, roll, pitch and their rates) get variance 1e6.
- IMU: gyro = R_bi^T w_b + bias + noise; accelerometer = R_bi^T (a + alpha x p + w x (w x p) + g_up) + bias +
  noise, with a = (vdot, v w, 0) (tangential and centripetal) and p the lever arm. Biases: constant + random
  walk on the physics grid. Orientation not provided (orientation_covariance[0] = -1, REP-145).
- laser: ray cast against walls and poles from the laser's pose at the scan stamp (no motion distortion:
  time_increment = 0); out of range -> +inf, closer than range_min -> -inf (REP-117).
"""
from __future__ import annotations

import numpy as np

from graphfuse.recording import Recording, Topic
from graphfuse.sim.kidnap import apply_kidnaps
from graphfuse.sim.mapping import occupancy_grid_topic
from graphfuse.sim.route import build_segments, motion, route_duration
from graphfuse.sim.world import World
from graphfuse.transforms import quat_from_rpy, rpy_to_matrix

UNOBSERVED_VAR = 1e6
END_HOLD_S = 1.0      # the rover rests this long after the last segment so every sensor sees it stop

WHEEL_TOPIC, IMU_TOPIC, SCAN_TOPIC = "/wheel/odom", "/imu/data", "/scan"
TRUTH_ODOM, TRUTH_GYRO_BIAS, TRUTH_ACCEL_BIAS = "/ground_truth/odom", "/ground_truth/gyro_bias", "/ground_truth/accel_bias"


def _str(n: int, s: str) -> np.ndarray:
    return np.full(n, s, dtype=f"<U{max(len(s), 1)}")


def _delays(rng, n, cfg) -> np.ndarray:
    d = np.full(n, cfg["delay"])
    if cfg["delay_jitter"] > 0:
        d = d + np.abs(rng.normal(0.0, cfg["delay_jitter"], n))
    return np.round(d * 1e9).astype(np.int64)


class Truth:
    """The rover's true motion on the physics grid."""

    def __init__(self, sc: dict):
        self.rate = sc["physics"]["rate"]
        self.segments = build_segments(sc["route"])
        self.duration = route_duration(self.segments) + END_HOLD_S
        n = int(np.ceil(self.duration * self.rate)) + 1
        self.t = np.arange(n) / self.rate
        x0, y0, yaw0 = sc["rover"]["initial_pose"]
        th = np.arange(2 * n - 1) / (2 * self.rate)          # grid with half steps for Simpson
        s, theta, v, w, vd, wd = motion(self.segments, th)
        theta = theta + yaw0
        fx, fy = v * np.cos(theta), v * np.sin(theta)
        dt = 1.0 / self.rate
        simpson = lambda f: dt / 6.0 * (f[0:-1:2] + 4.0 * f[1::2] + f[2::2])  # noqa: E731
        self.x = x0 + np.concatenate([[0.0], np.cumsum(simpson(fx))])
        self.y = y0 + np.concatenate([[0.0], np.cumsum(simpson(fy))])
        self.s, self.yaw, self.v, self.w, self.vd, self.wd = (a[::2] for a in (s, theta, v, w, vd, wd))
        self.yaw0 = yaw0

    def indices(self, rate: float) -> np.ndarray:
        return np.arange(0, len(self.t), int(round(self.rate / rate)))


def simulate(sc: dict, seed: int | None = None) -> Recording:
    """Run a validated scenario (see load_scenario) and return its Recording (inputs and truth)."""
    seed = sc["seed"] if seed is None else int(seed)
    rng_wheel, rng_imu, rng_laser, rng_delay = (np.random.default_rng(s)
                                                for s in np.random.SeedSequence(seed).spawn(4))
    truth = Truth(sc)
    t0 = int(round(sc["start_time"] * 1e9))
    stamp = lambda idx: t0 + np.round(truth.t[idx] * 1e9).astype(np.int64)  # noqa: E731
    rec = Recording(metadata={"scenario_name": sc["name"], "scenario_file": sc.get("_file", ""), "seed": seed,
                              "scenario": {k: v for k, v in sc.items() if not k.startswith("_")},
                              "faults": [], "generator": "graphfuse.sim"})
    sensors = sc["sensors"]
    rec.topics[WHEEL_TOPIC] = _wheel_odometry(sc, truth, rng_wheel, rng_delay, stamp)
    rec.topics[IMU_TOPIC], bias_g, bias_a = _imu(sc, truth, rng_imu, rng_delay, stamp)
    if sensors["laser"]["enabled"]:
        rec.topics[SCAN_TOPIC] = _laser(sc, truth, rng_laser, rng_delay, stamp)
    rec.topics["/tf_static"] = _tf_static(sc, t0)
    rec.topics["/map"] = occupancy_grid_topic(sc)               # the known map, for AMCL and for plots
    if sensors["wheel"]["publish_tf"]:
        rec.topics["/tf"] = _odom_tf(rec.topics[WHEEL_TOPIC])
    rec.topics.update(_truth_topics(sc, truth, bias_g, bias_a, stamp))
    if sc.get("kidnap"):
        rec = apply_kidnaps(rec, sc, seed)       # truth and laser move; wheels and IMU do not see it
    if sc.get("faults"):
        from graphfuse.faults import apply_faults  # scenario-named faults, same parameters as the CLI
        rec = apply_faults(rec, sc["faults"], seed=seed)
    return rec


def _wheel_odometry(sc, truth: Truth, rng, rng_delay, stamp) -> Topic:
    cfg, rover = sc["sensors"]["wheel"], sc["rover"]
    b, r, ticks = rover["wheel_base"], rover["wheel_radius"], rover["ticks_per_rev"]
    k = cfg["distance_noise"]
    q = 2.0 * np.pi * r / ticks                                  # wheel travel per tick
    heading = truth.yaw - truth.yaw0
    ground = np.stack([truth.s - 0.5 * b * heading, truth.s + 0.5 * b * heading])   # (2, n) left, right
    step = np.diff(ground, axis=1)
    mid_t = 0.5 * (truth.t[1:] + truth.t[:-1])
    factor = np.ones_like(step)
    for slip in sc["slip"]:
        inside = (mid_t >= slip["start"]) & (mid_t < slip["end"])
        factor[0, inside], factor[1, inside] = slip["left"], slip["right"]
    noise = rng.standard_normal(step.shape) * k * np.sqrt(np.abs(step))
    rotation = np.concatenate([np.zeros((2, 1)), np.cumsum(step * factor + noise, axis=1)], axis=1) / r
    idx = truth.indices(cfg["rate"])
    counts = np.floor(rotation[:, idx] * ticks / (2.0 * np.pi)).astype(np.int64)
    dd = np.diff(counts, axis=1, prepend=0) * q                   # measured travel per interval (2, m)
    dl, dr = dd
    ds, dth = 0.5 * (dl + dr), (dr - dl) / b
    yaw = np.cumsum(dth)
    yaw_mid = yaw - 0.5 * dth
    x, y = np.cumsum(ds * np.cos(yaw_mid)), np.cumsum(ds * np.sin(yaw_mid))
    m = idx.size
    # Covariance propagation of the midpoint odometry with wheel travel variance k^2 |d| per interval.
    var_l, var_r = k ** 2 * np.abs(dl), k ** 2 * np.abs(dr)
    P = np.zeros((m, 6))                     # upper triangle xx xy xt yy yt tt; scalar maths is ~10x numpy 3x3
    pxx = pxy = pxt = pyy = pyt = ptt = 0.0
    ib = 1.0 / b
    for i, (c, s_, d, vl, vr) in enumerate(zip(np.cos(yaw_mid).tolist(), np.sin(yaw_mid).tolist(), ds.tolist(),
                                                var_l.tolist(), var_r.tolist())):
        if i == 0:
            continue
        # P <- F P F' + G diag(vl, vr) G', F = [[1,0,-d s],[0,1,d c],[0,0,1]], G columns (left, right)
        a, e = -d * s_, d * c
        nxx = pxx + 2 * a * pxt + a * a * ptt
        nxy = pxy + a * pyt + e * pxt + a * e * ptt
        nxt = pxt + a * ptt
        nyy = pyy + 2 * e * pyt + e * e * ptt
        nyt = pyt + e * ptt
        gxl, gxr = 0.5 * c + d * s_ * 0.5 * ib, 0.5 * c - d * s_ * 0.5 * ib
        gyl, gyr = 0.5 * s_ - d * c * 0.5 * ib, 0.5 * s_ + d * c * 0.5 * ib
        pxx = nxx + gxl * gxl * vl + gxr * gxr * vr
        pxy = nxy + gxl * gyl * vl + gxr * gyr * vr
        pxt = nxt + (-gxl * vl + gxr * vr) * ib
        pyy = nyy + gyl * gyl * vl + gyr * gyr * vr
        pyt = nyt + (-gyl * vl + gyr * vr) * ib
        ptt = ptt + (vl + vr) * ib * ib
        P[i] = (pxx, pxy, pxt, pyy, pyt, ptt)
    pose_cov = np.zeros((m, 6, 6))
    pose_cov[:, [2, 3, 4], [2, 3, 4]] = UNOBSERVED_VAR
    for (i_, j_), col in zip(((0, 0), (0, 1), (0, 5), (1, 1), (1, 5), (5, 5)), P.T):
        pose_cov[:, i_, j_] = pose_cov[:, j_, i_] = col
    dt = 1.0 / cfg["rate"]
    qvar = 2.0 * q ** 2 / 12.0                                  # one interval's count difference
    sl, sr = var_l + qvar, var_r + qvar
    twist_cov = np.zeros((m, 6, 6))
    twist_cov[:, [2, 3, 4], [2, 3, 4]] = UNOBSERVED_VAR
    twist_cov[:, 0, 0] = (sl + sr) / 4.0 / dt ** 2
    twist_cov[:, 1, 1] = twist_cov[:, 0, 0]      # no lateral slip model: vy = 0 as well as vx is known
    twist_cov[:, 5, 5] = (sl + sr) / b ** 2 / dt ** 2
    twist_cov[:, 0, 5] = twist_cov[:, 5, 0] = (sr - sl) / (2.0 * b) / dt ** 2
    v, w = ds / dt, dth / dt
    v[0] = w[0] = 0.0
    st = stamp(idx)
    zeros = np.zeros(m)
    return Topic(WHEEL_TOPIC, "nav_msgs/msg/Odometry", st, st + _delays(rng_delay, m, cfg), _str(m, "odom"), {
        "child_frame_id": _str(m, "base_link"),
        "position": np.stack([x, y, zeros], axis=1),
        "orientation": quat_from_rpy(zeros, zeros, yaw),
        "pose_covariance": pose_cov,
        "linear": np.stack([v, zeros, zeros], axis=1),
        "angular": np.stack([zeros, zeros, w], axis=1),
        "twist_covariance": twist_cov,
    })


def _imu(sc, truth: Truth, rng, rng_delay, stamp):
    cfg, g = sc["sensors"]["imu"], sc["physics"]["gravity"]
    R_bi = rpy_to_matrix(*np.radians(cfg["mount_rpy_deg"]))
    p = np.asarray(cfg["mount_xyz"])
    n = len(truth.t)
    dt_phys = 1.0 / truth.rate
    bias_g = np.asarray(cfg["gyro_bias"]) + np.cumsum(
        rng.standard_normal((n, 3)) * cfg["gyro_bias_random_walk"] * np.sqrt(dt_phys), axis=0)
    bias_a = np.asarray(cfg["accel_bias"]) + np.cumsum(
        rng.standard_normal((n, 3)) * cfg["accel_bias_random_walk"] * np.sqrt(dt_phys), axis=0)
    bias_g[0], bias_a[0] = cfg["gyro_bias"], cfg["accel_bias"]
    idx = truth.indices(cfg["rate"])
    m = idx.size
    v, w, vd, wd = truth.v[idx], truth.w[idx], truth.vd[idx], truth.wd[idx]
    zeros = np.zeros(m)
    omega = np.stack([zeros, zeros, w], axis=1)
    alpha = np.stack([zeros, zeros, wd], axis=1)
    acc = np.stack([vd, v * w, zeros], axis=1)
    pp = np.broadcast_to(p, (m, 3))
    acc_p = acc + np.cross(alpha, pp) + np.cross(omega, np.cross(omega, pp))
    specific = acc_p + np.array([0.0, 0.0, g])               # accelerometers read a - g, g = (0, 0, -g)
    sg = cfg["gyro_noise_density"] * np.sqrt(cfg["rate"])
    sa = cfg["accel_noise_density"] * np.sqrt(cfg["rate"])
    gyro = omega @ R_bi + bias_g[idx] + rng.standard_normal((m, 3)) * sg      # (R_bi^T w)^T = w^T R_bi
    accel = specific @ R_bi + bias_a[idx] + rng.standard_normal((m, 3)) * sa
    ori_cov = np.zeros((m, 3, 3))
    ori_cov[:, 0, 0] = -1.0
    st = stamp(idx)
    topic = Topic(IMU_TOPIC, "sensor_msgs/msg/Imu", st, st + _delays(rng_delay, m, cfg), _str(m, "imu_link"), {
        "orientation": np.tile([0.0, 0.0, 0.0, 1.0], (m, 1)),
        "orientation_covariance": ori_cov,
        "angular_velocity": gyro,
        "angular_velocity_covariance": np.tile(np.eye(3) * sg ** 2, (m, 1, 1)),
        "linear_acceleration": accel,
        "linear_acceleration_covariance": np.tile(np.eye(3) * sa ** 2, (m, 1, 1)),
    })
    return topic, bias_g, bias_a


def _laser(sc, truth: Truth, rng, rng_delay, stamp) -> Topic:
    cfg, w = sc["sensors"]["laser"], sc["world"]
    world = World(w["walls"], w["polygons"], w["landmarks"], w["landmark_radius"])
    beams = cfg["beams"]
    fov = np.radians(cfg["fov_deg"])
    if cfg["fov_deg"] >= 360.0:
        inc = 2.0 * np.pi / beams
        amin = -np.pi
    else:
        inc = fov / (beams - 1)
        amin = -fov / 2.0
    amax = amin + inc * (beams - 1)
    beam_angles = amin + inc * np.arange(beams)
    mx, my, _ = cfg["mount_xyz"]
    myaw = np.radians(cfg["mount_rpy_deg"][2])
    idx = truth.indices(cfg["rate"])
    m = idx.size
    yaw = truth.yaw[idx]
    c, s = np.cos(yaw), np.sin(yaw)
    origins = np.stack([truth.x[idx] + c * mx - s * my, truth.y[idx] + s * mx + c * my], axis=1)
    ranges = np.empty((m, beams), np.float32)
    chunk = max(1, 200_000 // beams)             # scans per vectorised ray cast
    for j in range(0, m, chunk):
        sl = slice(j, min(j + chunk, m))
        r = world.raycast_many(origins[sl], (yaw[sl] + myaw)[:, None] + beam_angles[None, :])
        r = r + rng.standard_normal(r.shape) * cfg["range_noise"]
        r = np.where(r > cfg["range_max"], np.inf, r)
        ranges[sl] = np.where(r < cfg["range_min"], -np.inf, r)
    st = stamp(idx)
    full = lambda val: np.full(m, float(np.float32(val)))  # noqa: E731  (float32 on the wire)
    return Topic(SCAN_TOPIC, "sensor_msgs/msg/LaserScan", st, st + _delays(rng_delay, m, cfg), _str(m, "laser"), {
        "angle_min": full(amin), "angle_max": full(amax), "angle_increment": full(inc), "time_increment": full(0.0),
        "scan_time": full(1.0 / cfg["rate"]), "range_min": full(cfg["range_min"]), "range_max": full(cfg["range_max"]),
        "n_ranges": np.full(m, beams, np.int64), "n_intensities": np.zeros(m, np.int64),
        "ranges": ranges, "intensities": np.zeros((m, 0), np.float32),
    })


def _tf_static(sc, t0: int) -> Topic:
    rows = []
    for child, cfg in (("imu_link", sc["sensors"]["imu"]), ("laser", sc["sensors"]["laser"])):
        rows.append((child, cfg["mount_xyz"], quat_from_rpy(*np.radians(cfg["mount_rpy_deg"]))))
    n = len(rows)
    st = np.full(n, t0, np.int64)
    return Topic("/tf_static", "tf2_msgs/msg/TFMessage", st, st.copy(), _str(n, "base_link"), {
        "msg_index": np.zeros(n, np.int64),
        "child_frame_id": np.array([r[0] for r in rows], dtype=str),
        "translation": np.array([r[1] for r in rows], float),
        "rotation": np.array([r[2] for r in rows], float),
    })


def _odom_tf(wheel: Topic) -> Topic:
    """odom -> base_link from the wheel driver (the fault case of a second TF owner)."""
    m = len(wheel)
    return Topic("/tf", "tf2_msgs/msg/TFMessage", wheel.stamp.copy(), wheel.recv.copy(), _str(m, "odom"), {
        "msg_index": np.arange(m, dtype=np.int64), "child_frame_id": _str(m, "base_link"),
        "translation": wheel["position"].copy(), "rotation": wheel["orientation"].copy()})


def _truth_topics(sc, truth: Truth, bias_g, bias_a, stamp) -> dict[str, Topic]:
    idx = truth.indices(sc["sensors"]["truth"]["rate"])
    m = idx.size
    zeros = np.zeros(m)
    st = stamp(idx)
    out = {TRUTH_ODOM: Topic(TRUTH_ODOM, "nav_msgs/msg/Odometry", st, st.copy(), _str(m, "map"), {
        "child_frame_id": _str(m, "base_link"),
        "position": np.stack([truth.x[idx], truth.y[idx], zeros], axis=1),
        "orientation": quat_from_rpy(zeros, zeros, truth.yaw[idx]),
        "pose_covariance": np.zeros((m, 6, 6)),
        "linear": np.stack([truth.v[idx], zeros, zeros], axis=1),
        "angular": np.stack([zeros, zeros, truth.w[idx]], axis=1),
        "twist_covariance": np.zeros((m, 6, 6)),
    })}
    bidx = truth.indices(sc["sensors"]["truth"]["bias_rate"])
    bst = stamp(bidx)
    for name, bias in ((TRUTH_GYRO_BIAS, bias_g), (TRUTH_ACCEL_BIAS, bias_a)):
        out[name] = Topic(name, "geometry_msgs/msg/Vector3Stamped", bst, bst.copy(), _str(bidx.size, "imu_link"),
                          {"vector": bias[bidx].copy()})
    return out
