"""Simulate a differential-drive rover on the physics grid (>= 1 kHz) and sample its sensors.

Truth: the route gives travelled distance s(t) and heading theta(t) in closed form; position is integrated
with Simpson's rule on the physics grid (half-step samples), so truth is exact to ~1e-12 m. On flat ground
(the default) truth is planar: z = roll = pitch = 0. With `[[world.ground.ramp]]` the route still gives the
horizontal path and the heading; z = h(x, y) and the attitude follows the surface normal (terrain.py), the
body angular velocity is the analytic vee(R^T dR/dt), its derivative a central difference on the grid, and
/ground_truth/odom carries the full 3D pose with the twist in base_link (forward speed along the surface).

Sensors (header stamp = time of measurement; receive time = stamp + transport delay [+ |N(0, jitter)|]):
- wheel encoders: each wheel's rotation = ground travel x slip factor + noise (var = k^2 |travel|), quantised
  to ticks; /wheel/odom integrates the tick increments (midpoint heading) and propagates its covariance with
  the same noise model. Pose covariance carries only the travel noise (tick quantisation does not accumulate:
  counts are cumulative); twist covariance adds the quantisation of one interval (2 x q^2/12 per wheel).
  Variables the wheels cannot observe (z, roll, pitch and their rates) get variance 1e6. On ramps a wheel's
  travel is along the surface (contact speed v_b -/+ omega_b,z b/2, 3D distance) and the driver stays planar
  as a real one does (z = 0, vx = wheel speed, wz from the wheel difference). `[rover.skid_steer]` scales
  the wheels' travel difference by yaw_rate_scale (the tracks scrub sideways), adds white yaw-rate noise
  while a wheel turns, and writes the configured reported_yaw_rate_sigma^2 as the yaw-rate variance; the
  pose integrates the reported (wrong) twist. A rover at rest reports exactly zero twist.
- IMU: gyro = R_bi^T w_b + bias + noise; accelerometer = R_bi^T (a + alpha x p + w x (w x p) - R^T g_world)
  + bias + noise, g_world = (0, 0, -g), with a the body-frame acceleration of the base_link origin (flat:
  (vdot, v w, 0), tangential and centripetal; on ramps R^T a_world) and p the lever arm. Biases: constant +
  random walk on the physics grid. Orientation not provided (orientation_covariance[0] = -1, REP-145) unless
  `[sensors.imu.orientation]` is enabled: then the orientation of imu_link in an ENU world yawed from the
  map by yaw_offset_deg + yaw_drift_rate t (+ a random walk), with white noise on roll, pitch, yaw and
  orientation_covariance = diag(roll_pitch_noise^2, roll_pitch_noise^2, yaw_noise^2).
- laser: ray cast against walls and poles from the laser's pose at the scan stamp (no motion distortion:
  time_increment = 0); out of range -> +inf, closer than range_min -> -inf (REP-117). On ramps the scan plane
  tilts with the rover: each beam is cast along its horizontal part against the (vertical) walls and poles
  and its range stretched by 1 / |d_xy|; the ground itself is not seen.

Random streams: one numpy Generator per source from SeedSequence(seed).spawn (STREAMS); a feature's stream is
drawn from only when the feature is on, so a scenario without it gives the same arrays as before it existed.
"""
from __future__ import annotations

import copy

import numpy as np

from graphfuse.recording import Recording, Topic
from graphfuse.sim.kidnap import apply_kidnaps
from graphfuse.sim.mapping import occupancy_grid_topic
from graphfuse.sim.route import build_segments, motion, route_duration
from graphfuse.sim.terrain import Terrain, attitude
from graphfuse.sim.world import World
from graphfuse.transforms import matrix_to_rpy, quat_from_rpy, rpy_to_matrix, wrap_angle

UNOBSERVED_VAR = 1e6
# Noise streams in SeedSequence.spawn order; append new ones at the end (the first four are the original ones).
STREAMS = ("wheel", "imu", "laser", "delay", "imu_orientation", "skid_steer")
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
        self.terrain = Terrain(sc["world"]["ground"]["ramp"])
        if self.terrain:
            self._on_ground()

    def _on_ground(self):
        """3D truth on the ramps: the route keeps the horizontal path and heading; z = h(x, y) and the
        attitude follows the surface (terrain.attitude). Adds z, R (map <- base_link), body angular velocity
        omega_b and acceleration alpha_b, body acceleration acc_b (of the base_link origin, gravity not
        included), the forward speed along the surface v_b and, for the wheels, the surface distance s_b =
        int v_b dt and the body-yaw integral yaw_b = int omega_b,z dt."""
        h, grad, hess = self.terrain.evaluate(self.x, self.y)
        self.z = h
        self.R, self.omega_b, acc_w, self.v_b = attitude(self.yaw, self.w, self.v, self.vd, grad, hess)
        self.acc_b = np.einsum("nji,nj->ni", self.R, acc_w)           # R^T a_world
        dt = 1.0 / self.rate
        # d(omega_b)/dt: central differences on the physics grid (O(dt^2); the body frame derivative of the
        # body rate equals the body-frame angular acceleration because omega x omega = 0).
        self.alpha_b = np.gradient(self.omega_b, dt, axis=0)
        trapz = lambda f: np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * dt)])  # noqa: E731
        self.s_b, self.yaw_b = trapz(self.v_b), trapz(self.omega_b[:, 2])
        self.rpy = matrix_to_rpy(self.R)

    def indices(self, rate: float) -> np.ndarray:
        return np.arange(0, len(self.t), int(round(self.rate / rate)))


def simulate(sc: dict, seed: int | None = None) -> Recording:
    """Run a validated scenario (see load_scenario) and return its Recording (inputs and truth)."""
    from graphfuse.sim.scenario import has_mission
    if has_mission(sc):
        from graphfuse.errors import GraphfuseError
        raise GraphfuseError(f"scenario {sc['name']}: has a [mission], not a route: drive it closed loop "
                             f"(graphfuse.sim.closed_loop.drive_mission, or `graphfuse simulate` on it)")
    seed = sc["seed"] if seed is None else int(seed)
    # One noise stream per source. spawn(n) gives the same first children for any n, so a new stream is a
    # new child at the end; it is turned into a Generator (and drawn from) only when its feature is on.
    streams = dict(zip(STREAMS, np.random.SeedSequence(seed).spawn(len(STREAMS))))
    rng_wheel, rng_imu, rng_laser, rng_delay = (np.random.default_rng(streams[k])
                                                for k in ("wheel", "imu", "laser", "delay"))
    truth = Truth(sc)
    t0 = int(round(sc["start_time"] * 1e9))
    stamp = lambda idx: t0 + np.round(truth.t[idx] * 1e9).astype(np.int64)  # noqa: E731
    rec = Recording(metadata={"scenario_name": sc["name"], "scenario_file": sc.get("_file", ""), "seed": seed,
                              "scenario": _scenario_record(sc),
                              "faults": [], "generator": "graphfuse.sim"})
    sensors = sc["sensors"]
    rec.topics[WHEEL_TOPIC] = _wheel_odometry(sc, truth, rng_wheel, rng_delay, stamp, streams["skid_steer"])
    rec.topics[IMU_TOPIC], bias_g, bias_a = _imu(sc, truth, rng_imu, rng_delay, stamp, streams["imu_orientation"])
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


def _scenario_record(sc: dict) -> dict:
    """The scenario as stored in the bag metadata. Optional tables still at their defaults (features off)
    are left out, so a scenario written before they existed gives the same bag, byte for byte."""
    from graphfuse.sim.scenario import IMU_ORIENTATION, SKID_STEER, mission_defaults

    out = copy.deepcopy({k: v for k, v in sc.items() if not k.startswith("_")})
    defaults = {("world", "ground"): {"ramp": []}, ("mission",): mission_defaults(),
                ("rover", "skid_steer"): {k: f.default for k, f in SKID_STEER.items()},
                ("sensors", "imu", "orientation"): {k: f.default for k, f in IMU_ORIENTATION.items()}}
    for path, default in defaults.items():
        table = out
        for key in path[:-1]:
            table = table.get(key, {})
        if table.get(path[-1]) == default:
            del table[path[-1]]
    return out


def _wheel_odometry(sc, truth: Truth, rng, rng_delay, stamp, skid_stream=None) -> Topic:
    cfg, rover = sc["sensors"]["wheel"], sc["rover"]
    b, r, ticks = rover["wheel_base"], rover["wheel_radius"], rover["ticks_per_rev"]
    k = cfg["distance_noise"]
    q = 2.0 * np.pi * r / ticks                                  # wheel travel per tick
    skid = rover["skid_steer"]
    if truth.terrain:
        # On the ramps a wheel rolls along the surface: contact speed v_b -/+ omega_b,z b / 2 (3D distance).
        travel, heading = truth.s_b, truth.yaw_b
    else:
        travel, heading = truth.s, truth.yaw - truth.yaw0
    if skid["enabled"]:
        # Skid steer: the tracks scrub sideways while turning, so their travel difference is not b x the turn.
        heading = heading * skid["yaw_rate_scale"]
    ground = np.stack([travel - 0.5 * b * heading, travel + 0.5 * b * heading])   # (2, n) left, right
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
    dt = 1.0 / cfg["rate"]
    if skid["enabled"] and skid["yaw_rate_noise"] > 0:
        # Scrubbing noise on the yaw rate, only while a wheel turns (a rover at rest reports zero twist);
        # the driver integrates it into its heading like the rest of the (wrong) twist.
        turning = (dl != 0) | (dr != 0)
        noise = np.random.default_rng(skid_stream).standard_normal(dth.size) * skid["yaw_rate_noise"]
        dth = dth + np.where(turning, noise, 0.0) * dt
    yaw = np.cumsum(dth)
    yaw_mid = yaw - 0.5 * dth
    x, y = np.cumsum(ds * np.cos(yaw_mid)), np.cumsum(ds * np.sin(yaw_mid))
    m = idx.size
    # Covariance propagation of the midpoint odometry with wheel travel variance k^2 |d| per interval.
    var_l, var_r = k ** 2 * np.abs(dl), k ** 2 * np.abs(dr)
    P = np.zeros((m, 6))                     # upper triangle xx xy xt yy yt tt
    state = (0.0,) * 6
    ib = 1.0 / b
    for i, (c, s_, d, vl, vr) in enumerate(zip(np.cos(yaw_mid).tolist(), np.sin(yaw_mid).tolist(), ds.tolist(),
                                                var_l.tolist(), var_r.tolist())):
        if i == 0:
            continue
        state = wheel_covariance_step(state, c, s_, d, vl, vr, ib)
        P[i] = state
    pose_cov, twist_cov = wheel_covariances(P, var_l, var_r, q, b, dt, skid)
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


def wheel_covariance_step(P: tuple, c: float, s_: float, d: float, vl: float, vr: float, ib: float) -> tuple:
    """One step of the midpoint odometry's covariance, P <- F P F' + G diag(vl, vr) G' with
    F = [[1,0,-d s],[0,1,d c],[0,0,1]] and G's columns the left and right wheel travel; P is the upper triangle
    (xx xy xt yy yt tt) as scalars (scalar maths is ~10x numpy 3x3); ib = 1 / wheel base."""
    pxx, pxy, pxt, pyy, pyt, ptt = P
    a, e = -d * s_, d * c
    nxx = pxx + 2 * a * pxt + a * a * ptt
    nxy = pxy + a * pyt + e * pxt + a * e * ptt
    nxt = pxt + a * ptt
    nyy = pyy + 2 * e * pyt + e * e * ptt
    nyt = pyt + e * ptt
    gxl, gxr = 0.5 * c + d * s_ * 0.5 * ib, 0.5 * c - d * s_ * 0.5 * ib
    gyl, gyr = 0.5 * s_ - d * c * 0.5 * ib, 0.5 * s_ + d * c * 0.5 * ib
    return (nxx + gxl * gxl * vl + gxr * gxr * vr, nxy + gxl * gyl * vl + gxr * gyr * vr,
            nxt + (-gxl * vl + gxr * vr) * ib, nyy + gyl * gyl * vl + gyr * gyr * vr,
            nyt + (-gyl * vl + gyr * vr) * ib, ptt + (vl + vr) * ib * ib)


def wheel_covariances(P: np.ndarray, var_l, var_r, q: float, b: float, dt: float, skid: dict):
    """The wheel odometry's pose covariance (from the propagated (xx, xy, xt, yy, yt, tt) rows P) and twist
    covariance (from the wheel-travel variances and the encoder quantisation q); shared with the stepper."""
    m = len(P)
    pose_cov = np.zeros((m, 6, 6))
    pose_cov[:, [2, 3, 4], [2, 3, 4]] = UNOBSERVED_VAR
    for (i_, j_), col in zip(((0, 0), (0, 1), (0, 5), (1, 1), (1, 5), (5, 5)), P.T):
        pose_cov[:, i_, j_] = pose_cov[:, j_, i_] = col
    qvar = 2.0 * q ** 2 / 12.0                                  # one interval's count difference
    sl, sr = var_l + qvar, var_r + qvar
    twist_cov = np.zeros((m, 6, 6))
    twist_cov[:, [2, 3, 4], [2, 3, 4]] = UNOBSERVED_VAR
    twist_cov[:, 0, 0] = (sl + sr) / 4.0 / dt ** 2
    twist_cov[:, 1, 1] = twist_cov[:, 0, 0]      # no lateral slip model: vy = 0 as well as vx is known
    twist_cov[:, 5, 5] = (sl + sr) / b ** 2 / dt ** 2
    twist_cov[:, 0, 5] = twist_cov[:, 5, 0] = (sr - sl) / (2.0 * b) / dt ** 2
    if skid["enabled"]:
        # What the driver believes (configured), not what its yaw rate is worth: the estimator must find out.
        twist_cov[:, 5, 5] = skid["reported_yaw_rate_sigma"] ** 2
        twist_cov[:, 0, 5] = twist_cov[:, 5, 0] = 0.0
    return pose_cov, twist_cov


def _imu(sc, truth: Truth, rng, rng_delay, stamp, orientation_stream=None):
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
    pp = np.broadcast_to(p, (m, 3))
    if truth.terrain:
        omega, alpha, acc = truth.omega_b[idx], truth.alpha_b[idx], truth.acc_b[idx]
        up = truth.R[idx][:, 2, :]                            # R^T (0, 0, 1): the world's up in base_link
        acc_p = acc + np.cross(alpha, pp) + np.cross(omega, np.cross(omega, pp))
        specific = acc_p + g * up                             # f = R^T (a_world - g_world), g_world = (0, 0, -g)
    else:
        v, w, vd, wd = truth.v[idx], truth.w[idx], truth.vd[idx], truth.wd[idx]
        zeros = np.zeros(m)
        omega = np.stack([zeros, zeros, w], axis=1)
        alpha = np.stack([zeros, zeros, wd], axis=1)
        acc = np.stack([vd, v * w, zeros], axis=1)
        acc_p = acc + np.cross(alpha, pp) + np.cross(omega, np.cross(omega, pp))
        specific = acc_p + np.array([0.0, 0.0, g])               # accelerometers read a - g, g = (0, 0, -g)
    sg = cfg["gyro_noise_density"] * np.sqrt(cfg["rate"])
    sa = cfg["accel_noise_density"] * np.sqrt(cfg["rate"])
    gyro = omega @ R_bi + bias_g[idx] + rng.standard_normal((m, 3)) * sg      # (R_bi^T w)^T = w^T R_bi
    accel = specific @ R_bi + bias_a[idx] + rng.standard_normal((m, 3)) * sa
    if cfg["orientation"]["enabled"]:
        orientation, ori_cov = _imu_orientation(cfg, truth, idx, R_bi, np.random.default_rng(orientation_stream))
    else:
        orientation = np.tile([0.0, 0.0, 0.0, 1.0], (m, 1))
        ori_cov = np.zeros((m, 3, 3))
        ori_cov[:, 0, 0] = -1.0
    st = stamp(idx)
    return imu_topic(st, st + _delays(rng_delay, m, cfg), gyro, accel, orientation, ori_cov, sg, sa), bias_g, bias_a


def imu_topic(stamp, recv, gyro, accel, orientation, ori_cov, sigma_gyro: float, sigma_accel: float) -> Topic:
    """sensor_msgs/Imu rows in imu_link (the open-loop simulation and the closed-loop stepper share it)."""
    m = len(stamp)
    return Topic(IMU_TOPIC, "sensor_msgs/msg/Imu", stamp, recv, _str(m, "imu_link"), {
        "orientation": orientation,
        "orientation_covariance": ori_cov,
        "angular_velocity": gyro,
        "angular_velocity_covariance": np.tile(np.eye(3) * sigma_gyro ** 2, (m, 1, 1)),
        "linear_acceleration": accel,
        "linear_acceleration_covariance": np.tile(np.eye(3) * sigma_accel ** 2, (m, 1, 1)),
    })


def _base_rotation(truth: Truth, idx) -> np.ndarray:
    """map <- base_link rotations at the grid indices idx (3D on ramps, yaw only on flat ground)."""
    if truth.terrain:
        return truth.R[idx]
    z = np.zeros(idx.size)
    return np.moveaxis(rpy_to_matrix(z, z, truth.yaw[idx]), [0, 1], [-2, -1])


def _imu_orientation(cfg, truth: Truth, idx, R_bi, rng):
    """An AHRS's orientation of imu_link in its ENU world: truth (R_map_base R_base_imu) seen from a world
    yawed by offset + drift(t), with white noise on the roll-pitch-yaw angles (robot_localization reads
    orientation_covariance as roll, pitch, yaw variances). rpy(Rz(a) R) = rpy(R) + (0, 0, a), so the
    world's yaw adds to the yaw angle exactly."""
    ocfg = cfg["orientation"]
    m = idx.size
    t = truth.t[idx]
    rpy = matrix_to_rpy(_base_rotation(truth, idx) @ R_bi)
    drift = np.radians(ocfg["yaw_offset_deg"]) + ocfg["yaw_drift_rate"] * t
    sigma = np.array([ocfg["roll_pitch_noise"], ocfg["roll_pitch_noise"], ocfg["yaw_noise"]])
    noise = rng.standard_normal((m, 3)) * sigma
    if ocfg["yaw_drift_random_walk"] > 0:
        steps = rng.standard_normal(m) * ocfg["yaw_drift_random_walk"] * np.sqrt(np.diff(t, prepend=t[0]))
        drift = drift + np.cumsum(steps)                     # a Wiener process sampled at the IMU rate, 0 at t = 0
    rpy = wrap_angle(rpy + noise + np.stack([np.zeros(m), np.zeros(m), drift], axis=1))
    cov = np.zeros((m, 3, 3))
    cov[:, [0, 1, 2], [0, 1, 2]] = sigma ** 2
    return quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2]), cov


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
    if truth.terrain:
        # A tilted scan plane against vertical walls and poles: each beam's world direction d = R_map_laser
        # (cos a, sin a, 0) is cast along its horizontal part, range = horizontal distance / |d_xy|. The
        # ground itself returns nothing (a beam pointing down a slope is not cut short by it).
        R_wb = truth.R[idx]
        origins = (np.stack([truth.x[idx], truth.y[idx]], axis=1) + R_wb[:, :2, :] @ np.asarray(cfg["mount_xyz"]))
        ca, sa = np.cos(myaw + beam_angles), np.sin(myaw + beam_angles)
        dx = R_wb[:, 0, 0, None] * ca + R_wb[:, 0, 1, None] * sa
        dy = R_wb[:, 1, 0, None] * ca + R_wb[:, 1, 1, None] * sa
        angles, stretch = np.arctan2(dy, dx), 1.0 / np.hypot(dx, dy)
    else:
        origins = np.stack([truth.x[idx] + c * mx - s * my, truth.y[idx] + s * mx + c * my], axis=1)
        angles, stretch = (yaw + myaw)[:, None] + beam_angles[None, :], None
    ranges = np.empty((m, beams), np.float32)
    chunk = max(1, 200_000 // beams)             # scans per vectorised ray cast
    for j in range(0, m, chunk):
        sl = slice(j, min(j + chunk, m))
        r = world.raycast_many(origins[sl], angles[sl])
        if stretch is not None:
            r = r * stretch[sl]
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
    if truth.terrain:        # full 3D pose; twist in base_link: forward along the surface, body rates
        z, rpy = truth.z[idx], truth.rpy[idx]
        orientation = quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        linear, angular = np.stack([truth.v_b[idx], zeros, zeros], axis=1), truth.omega_b[idx].copy()
    else:
        z, orientation = zeros, quat_from_rpy(zeros, zeros, truth.yaw[idx])
        linear = np.stack([truth.v[idx], zeros, zeros], axis=1)
        angular = np.stack([zeros, zeros, truth.w[idx]], axis=1)
    out = {TRUTH_ODOM: Topic(TRUTH_ODOM, "nav_msgs/msg/Odometry", st, st.copy(), _str(m, "map"), {
        "child_frame_id": _str(m, "base_link"),
        "position": np.stack([truth.x[idx], truth.y[idx], z], axis=1),
        "orientation": orientation,
        "pose_covariance": np.zeros((m, 6, 6)),
        "linear": linear,
        "angular": angular,
        "twist_covariance": np.zeros((m, 6, 6)),
    })}
    bidx = truth.indices(sc["sensors"]["truth"]["bias_rate"])
    bst = stamp(bidx)
    for name, bias in ((TRUTH_GYRO_BIAS, bias_g), (TRUTH_ACCEL_BIAS, bias_a)):
        out[name] = Topic(name, "geometry_msgs/msg/Vector3Stamped", bst, bst.copy(), _str(bidx.size, "imu_link"),
                          {"vector": bias[bidx].copy()})
    return out
