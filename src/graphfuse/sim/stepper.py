"""The causal simulator: the truth advanced one control interval at a time from commanded speeds, and the sensor
messages of that interval generated from the same sensor models as the open-loop simulator (simulate.py).

`Stepper(sc, seed)` holds the rover's state and one noise generator per source (the same SeedSequence children as
simulate.STREAMS, so one seed gives one run). `initial()` gives the messages of t = 0 (every sensor samples the
first physics instant); `advance(v_cmd, w_cmd, steps)` drives `steps` physics steps on the commanded forward speed
and yaw rate and returns that interval's messages (an `Interval`): every sensor sample whose physics index lies in
the interval, and nothing from later. Same seed and the same commands: the same messages, bit for bit.

Models, as simulate.py's docstring states them, planar ground only (a mission on ramps is refused):
- the drive: the commanded (v, w) is followed under the mission's acceleration limits (max_accel,
  max_angular_accel): v(t), w(t) are piecewise linear, s(t), theta(t) piecewise quadratic, exact at every half
  physics step; position integrated with Simpson's rule on the half steps, as simulate.Truth does;
- collisions: the footprint (a circle of mission.footprint_radius) against every wall, polygon edge and pole at
  every physics step; the interval ends at the first step that touches, and so does the run;
- wheels: rotation = ground travel x the `[[slip]]` factor of the step (by its mid time) + noise (var k^2 |d|),
  quantised to ticks, the driver's midpoint odometry and its covariance propagation; `[rover.skid_steer]` scales
  the travel difference and adds its yaw-rate noise while a wheel turns. Slip and skid corrupt what the encoders
  report, not the motion (as open loop: the truth follows the command);
- IMU: gyro = R_bi^T w + bias + noise, accelerometer = R_bi^T (a + alpha x p + w x (w x p) + g) + bias + noise,
  biases constant + random walk on the physics grid; the optional AHRS orientation;
- laser: ray cast from the laser's pose at the scan stamp, range noise, REP-117 infinities;
- receive time = stamp + delay [+ |N(0, jitter)|] per message;
- truth topics at their rates, as open loop.
Draw order per interval: wheel travel noise (2, steps), skid yaw noise, IMU bias walks (gyro then accel, (steps,
3)), IMU noise, AHRS noise and drift, laser range noise, then the delays (wheel, IMU, laser).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from graphfuse.recording import Recording, Topic
from graphfuse.sim.mapping import occupancy_grid_topic
from graphfuse.sim.simulate import (IMU_TOPIC, SCAN_TOPIC, STREAMS, TRUTH_ACCEL_BIAS, TRUTH_GYRO_BIAS, TRUTH_ODOM,
                                    WHEEL_TOPIC, _delays, _str, _tf_static, imu_topic,
                                    wheel_covariance_step, wheel_covariances)
from graphfuse.sim.world import World
from graphfuse.transforms import quat_from_rpy, rpy_to_matrix, wrap_angle


@dataclass
class Collision:
    t_s: float                       # s since the start
    position: list[float]            # the rover's true x, y
    obstacle_point: list[float]      # the nearest point of the obstacle it touched
    clearance_m: float               # footprint-edge distance at that step (<= 0: touching)


@dataclass
class Interval:
    topics: dict[str, Topic]         # this interval's messages (inputs and truth), every sensor topic present
    end_index: int                   # physics index of the interval's last instant
    collision: Collision | None = None
    travelled_m: float = 0.0         # true path length of the interval
    info: dict = field(default_factory=dict)


def _ramp(x0: float, target: float, a: float, tau: np.ndarray):
    """A rate x(tau) that moves from x0 to target at slope +-a, then stays: x, its integral from 0, its slope."""
    gap = target - x0
    sgn = math.copysign(1.0, gap) if gap else 0.0
    th = abs(gap) / a
    tm = np.minimum(tau, th)
    x = np.where(tau >= th, target, x0 + sgn * a * tm)      # exactly the target once there (a stop is 0.0)
    integral = x0 * tm + 0.5 * sgn * a * tm ** 2 + (x0 + sgn * a * th) * (tau - tm)
    slope = np.where(tau < th, sgn * a, 0.0)
    return x, integral, slope


class Stepper:
    def __init__(self, sc: dict, seed: int):
        self.sc = sc
        self.seed = int(seed)
        self.rate = sc["physics"]["rate"]
        self.dt = 1.0 / self.rate
        self.t0 = int(round(sc["start_time"] * 1e9))
        streams = dict(zip(STREAMS, np.random.SeedSequence(self.seed).spawn(len(STREAMS))))
        self.rng = {k: np.random.default_rng(streams[k]) for k in STREAMS}
        w = sc["world"]
        self.world = World(w["walls"], w["polygons"], w["landmarks"], w["landmark_radius"])
        m = sc["mission"]
        self.a_lin, self.a_ang, self.radius = m["max_accel"], m["max_angular_accel"], m["footprint_radius"]
        x0, y0, yaw0 = sc["rover"]["initial_pose"]
        # True state at the current physics index k
        self.k, self.x, self.y, self.yaw, self.v, self.w = 0, float(x0), float(y0), float(yaw0), 0.0, 0.0
        self.yaw0 = float(yaw0)
        self.s = 0.0                                   # forward travel
        imu = sc["sensors"]["imu"]
        self.bias_g, self.bias_a = np.asarray(imu["gyro_bias"], float), np.asarray(imu["accel_bias"], float)
        self.R_bi = rpy_to_matrix(*np.radians(imu["mount_rpy_deg"]))
        # Wheel encoders and driver
        rover = sc["rover"]
        self.b, self.r, self.ticks = rover["wheel_base"], rover["wheel_radius"], rover["ticks_per_rev"]
        self.q = 2.0 * np.pi * self.r / self.ticks
        self.rotation = np.zeros(2)
        self.counts = np.zeros(2, np.int64)
        self.drv = [0.0, 0.0, 0.0]                     # driver x, y, yaw
        self.P = (0.0,) * 6                            # xx xy xt yy yt tt
        self.drift = 0.0                               # AHRS yaw random walk
        self.drift_t = 0.0
        self._beams()
        self.stride = {n: int(round(self.rate / sc["sensors"][n]["rate"])) for n in ("wheel", "imu", "laser")}
        self.stride["truth"] = int(round(self.rate / sc["sensors"]["truth"]["rate"]))
        self.stride["bias"] = int(round(self.rate / sc["sensors"]["truth"]["bias_rate"]))

    # ------------------------------------------------------------------------------------------------
    def static_topics(self) -> dict[str, Topic]:
        return {"/tf_static": _tf_static(self.sc, self.t0), "/map": occupancy_grid_topic(self.sc)}

    def pose(self) -> tuple[float, float, float]:
        return self.x, self.y, self.yaw

    @property
    def t_s(self) -> float:
        return self.k / self.rate

    def t_ns(self, index) -> np.ndarray:
        return self.t0 + np.round(np.asarray(index) / self.rate * 1e9).astype(np.int64)

    def clearance(self, x: float, y: float):
        d, near = self.world.nearest(np.array([[x, y]]))
        return float(d[0]) - self.radius, near[0]

    def initial(self) -> Interval:
        """The messages of t = 0 (the rover at rest at its initial pose)."""
        one = np.zeros(1)
        truth = dict(idx=np.array([0]), x=one + self.x, y=one + self.y, yaw=one + self.yaw, v=one.copy(),
                     w=one.copy(), vd=one.copy(), wd=one.copy(), s=one.copy(), th=one.copy())
        return self._sensors(truth, travel_steps=np.zeros((2, 0)), mid_t=np.zeros(0), bias_steps=0)

    def advance(self, v_cmd: float, w_cmd: float, steps: int) -> Interval:
        """Drive `steps` physics steps on the command (under the drive's acceleration limits); stop at a collision."""
        n = int(steps)
        tau = np.arange(2 * n + 1) * (0.5 * self.dt)               # half steps from the current instant
        v, sv, vd = _ramp(self.v, float(v_cmd), self.a_lin, tau)
        w, thv, wd = _ramp(self.w, float(w_cmd), self.a_ang, tau)
        theta = self.yaw + thv
        fx, fy = v * np.cos(theta), v * np.sin(theta)
        simpson = (self.dt / 6.0) * (fx[0:-1:2] + 4.0 * fx[1::2] + fx[2::2]), \
                  (self.dt / 6.0) * (fy[0:-1:2] + 4.0 * fy[1::2] + fy[2::2])
        x = self.x + np.cumsum(simpson[0])
        y = self.y + np.cumsum(simpson[1])
        full = slice(2, None, 2)                                   # the physics instants k+1 .. k+n
        d, near = self.world.nearest(np.stack([x, y], axis=1))
        touching = np.flatnonzero(d <= self.radius)
        collision = None
        if touching.size:
            j = int(touching[0])
            collision = Collision((self.k + j + 1) / self.rate, [float(x[j]), float(y[j])],
                                  [float(near[j, 0]), float(near[j, 1])], float(d[j] - self.radius))
            n = j + 1
        sl = slice(0, n)
        idx = self.k + 1 + np.arange(n)
        s_abs = self.s + sv[full][sl]
        th_rel = (self.yaw - self.yaw0) + thv[full][sl]
        truth = dict(idx=idx, x=x[sl], y=y[sl], yaw=theta[full][sl], v=v[full][sl], w=w[full][sl],
                     vd=vd[full][sl], wd=wd[full][sl], s=s_abs, th=th_rel)
        # Wheel ground travel per physics step (left, right), from the previous instant
        b = self.b
        skid = self.sc["rover"]["skid_steer"]
        scale = skid["yaw_rate_scale"] if skid["enabled"] else 1.0
        s_all = np.concatenate([[self.s], s_abs])
        h_all = np.concatenate([[self.yaw - self.yaw0], th_rel]) * scale
        ground = np.stack([s_all - 0.5 * b * h_all, s_all + 0.5 * b * h_all])
        mid_t = (self.k + np.arange(n) + 0.5) / self.rate
        travelled = float(s_abs[-1] - self.s) if n else 0.0
        out = self._sensors(truth, travel_steps=np.diff(ground, axis=1), mid_t=mid_t, bias_steps=n)
        # The new current state
        self.k += n
        self.x, self.y, self.yaw = float(x[n - 1]), float(y[n - 1]), float(wrap_angle(float(theta[2 * n])))
        self.v, self.w, self.s = float(v[2 * n]), float(w[2 * n]), float(s_abs[-1])
        out.collision, out.travelled_m = collision, travelled
        return out

    # ------------------------------------------------------------------------------------------------
    def _sensors(self, truth: dict, travel_steps: np.ndarray, mid_t: np.ndarray, bias_steps: int) -> Interval:
        sc, idx = self.sc, truth["idx"]
        # Encoders: rotation accumulated on every physics step
        cfg = sc["sensors"]["wheel"]
        k = cfg["distance_noise"]
        factor = np.ones_like(travel_steps)
        for slip in sc["slip"]:
            inside = (mid_t >= slip["start"]) & (mid_t < slip["end"])
            factor[0, inside], factor[1, inside] = slip["left"], slip["right"]
        noise = self.rng["wheel"].standard_normal(travel_steps.shape) * k * np.sqrt(np.abs(travel_steps))
        rot = self.rotation[:, None] + np.cumsum(travel_steps * factor + noise, axis=1) / self.r
        if rot.shape[1]:
            self.rotation = rot[:, -1].copy()
        rot_at = rot if len(idx) == rot.shape[1] else np.zeros((2, len(idx)))   # initial(): no steps, rotation 0
        topics = {}
        topics[WHEEL_TOPIC] = self._wheel(idx, rot_at)
        topics[IMU_TOPIC], bias_g, bias_a = self._imu(truth, bias_steps)
        if sc["sensors"]["laser"]["enabled"]:
            topics[SCAN_TOPIC] = self._laser(truth)
        # Receive times (one delay stream: wheel, IMU, laser)
        for name, key in ((WHEEL_TOPIC, "wheel"), (IMU_TOPIC, "imu"), (SCAN_TOPIC, "laser")):
            if name in topics:
                t = topics[name]
                t.recv = t.stamp + _delays(self.rng["delay"], len(t), sc["sensors"][key])
        topics.update(self._truth(truth, bias_g, bias_a))
        return Interval(topics, int(idx[-1]) if len(idx) else self.k)

    def _wheel(self, idx: np.ndarray, rot: np.ndarray) -> Topic:
        sc = self.sc
        cfg, skid = sc["sensors"]["wheel"], sc["rover"]["skid_steer"]
        k, b, q = cfg["distance_noise"], self.b, self.q
        pick = np.flatnonzero(idx % self.stride["wheel"] == 0)
        m = pick.size
        rows = {"x": [], "y": [], "yaw": [], "v": [], "w": [], "P": [], "vl": [], "vr": []}
        dt = 1.0 / cfg["rate"]
        ib = 1.0 / b
        for j in pick.tolist():
            counts = np.floor(rot[:, j] * self.ticks / (2.0 * np.pi)).astype(np.int64)
            dl, dr = ((counts - self.counts) * q).tolist()
            first = idx[j] == 0
            self.counts = counts
            ds, dth = 0.5 * (dl + dr), (dr - dl) / b
            if skid["enabled"] and skid["yaw_rate_noise"] > 0:
                noise = float(self.rng["skid_steer"].standard_normal()) * skid["yaw_rate_noise"]
                dth += (noise if (dl != 0 or dr != 0) else 0.0) * dt
            x, y, yaw = self.drv
            yaw = yaw + dth
            yaw_mid = yaw - 0.5 * dth
            c, s_ = math.cos(yaw_mid), math.sin(yaw_mid)
            x, y = x + ds * c, y + ds * s_
            self.drv = [x, y, yaw]
            vl, vr = k ** 2 * abs(dl), k ** 2 * abs(dr)
            if not first:
                self.P = wheel_covariance_step(self.P, c, s_, ds, vl, vr, ib)
            for key, val in (("x", x), ("y", y), ("yaw", yaw), ("v", 0.0 if first else ds / dt),
                             ("w", 0.0 if first else dth / dt), ("P", self.P if not first else (0.0,) * 6),
                             ("vl", vl), ("vr", vr)):
                rows[key].append(val)
        P = np.array(rows["P"], float).reshape(m, 6)
        pose_cov, twist_cov = wheel_covariances(P, np.array(rows["vl"]), np.array(rows["vr"]), q, b, dt, skid)
        st = self.t_ns(idx[pick])
        zeros = np.zeros(m)
        xs, ys, yaws = (np.array(rows[key], float) for key in ("x", "y", "yaw"))
        return Topic(WHEEL_TOPIC, "nav_msgs/msg/Odometry", st, st.copy(), _str(m, "odom"), {
            "child_frame_id": _str(m, "base_link"),
            "position": np.stack([xs, ys, zeros], axis=1),
            "orientation": quat_from_rpy(zeros, zeros, yaws),
            "pose_covariance": pose_cov,
            "linear": np.stack([np.array(rows["v"], float), zeros, zeros], axis=1),
            "angular": np.stack([zeros, zeros, np.array(rows["w"], float)], axis=1),
            "twist_covariance": twist_cov,
        })

    def _imu(self, truth: dict, bias_steps: int):
        cfg, g = self.sc["sensors"]["imu"], self.sc["physics"]["gravity"]
        rng = self.rng["imu"]
        idx = truth["idx"]
        n = len(idx)
        sq = math.sqrt(self.dt)
        if bias_steps:
            bias_g = self.bias_g + np.cumsum(rng.standard_normal((n, 3)) * cfg["gyro_bias_random_walk"] * sq, axis=0)
            bias_a = self.bias_a + np.cumsum(rng.standard_normal((n, 3)) * cfg["accel_bias_random_walk"] * sq,
                                             axis=0)
            self.bias_g, self.bias_a = bias_g[-1].copy(), bias_a[-1].copy()
        else:
            bias_g, bias_a = np.tile(self.bias_g, (n, 1)), np.tile(self.bias_a, (n, 1))
        pick = np.flatnonzero(idx % self.stride["imu"] == 0)
        m = pick.size
        p = np.asarray(cfg["mount_xyz"])
        pp = np.broadcast_to(p, (m, 3))
        v, w, vd, wd = (truth[key][pick] for key in ("v", "w", "vd", "wd"))
        zeros = np.zeros(m)
        omega = np.stack([zeros, zeros, w], axis=1)
        alpha = np.stack([zeros, zeros, wd], axis=1)
        acc = np.stack([vd, v * w, zeros], axis=1)
        acc_p = acc + np.cross(alpha, pp) + np.cross(omega, np.cross(omega, pp))
        specific = acc_p + np.array([0.0, 0.0, g])
        sg = cfg["gyro_noise_density"] * np.sqrt(cfg["rate"])
        sa = cfg["accel_noise_density"] * np.sqrt(cfg["rate"])
        gyro = omega @ self.R_bi + bias_g[pick] + rng.standard_normal((m, 3)) * sg
        accel = specific @ self.R_bi + bias_a[pick] + rng.standard_normal((m, 3)) * sa
        ocfg = cfg["orientation"]
        if ocfg["enabled"]:
            orng = self.rng["imu_orientation"]
            t = idx[pick] / self.rate
            yaw = truth["yaw"][pick]
            R = np.moveaxis(rpy_to_matrix(zeros, zeros, yaw), [0, 1], [-2, -1]) @ self.R_bi
            from graphfuse.transforms import matrix_to_rpy
            rpy = matrix_to_rpy(R).reshape(m, 3)
            sigma = np.array([ocfg["roll_pitch_noise"], ocfg["roll_pitch_noise"], ocfg["yaw_noise"]])
            noise = orng.standard_normal((m, 3)) * sigma
            drift = np.radians(ocfg["yaw_offset_deg"]) + ocfg["yaw_drift_rate"] * t
            if ocfg["yaw_drift_random_walk"] > 0:
                steps = orng.standard_normal(m) * ocfg["yaw_drift_random_walk"] * np.sqrt(
                    np.diff(t, prepend=self.drift_t))
                walk = self.drift + np.cumsum(steps)
                if m:
                    self.drift, self.drift_t = float(walk[-1]), float(t[-1])
                drift = drift + walk
            rpy = wrap_angle(rpy + noise + np.stack([zeros, zeros, drift], axis=1))
            orientation = quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2]).reshape(m, 4)
            ori_cov = np.zeros((m, 3, 3))
            ori_cov[:, [0, 1, 2], [0, 1, 2]] = sigma ** 2
        else:
            orientation = np.tile([0.0, 0.0, 0.0, 1.0], (m, 1))
            ori_cov = np.zeros((m, 3, 3))
            ori_cov[:, 0, 0] = -1.0
        st = self.t_ns(idx[pick])
        return imu_topic(st, st.copy(), gyro, accel, orientation, ori_cov, sg, sa), bias_g, bias_a

    def _beams(self):
        cfg = self.sc["sensors"]["laser"]
        beams = cfg["beams"]
        if cfg["fov_deg"] >= 360.0:
            inc, amin = 2.0 * np.pi / beams, -np.pi
        else:
            inc = np.radians(cfg["fov_deg"]) / (beams - 1)
            amin = -np.radians(cfg["fov_deg"]) / 2.0
        self.beam = (amin, amin + inc * (beams - 1), inc, amin + inc * np.arange(beams))

    def _laser(self, truth: dict) -> Topic:
        cfg = self.sc["sensors"]["laser"]
        amin, amax, inc, beam_angles = self.beam
        idx = truth["idx"]
        pick = np.flatnonzero(idx % self.stride["laser"] == 0)
        m = pick.size
        mx, my, _ = cfg["mount_xyz"]
        myaw = np.radians(cfg["mount_rpy_deg"][2])
        yaw = truth["yaw"][pick]
        c, s = np.cos(yaw), np.sin(yaw)
        origins = np.stack([truth["x"][pick] + c * mx - s * my, truth["y"][pick] + s * mx + c * my], axis=1)
        angles = (yaw + myaw)[:, None] + beam_angles[None, :]
        r = self.world.raycast_many(origins, angles) if m else np.zeros((0, len(beam_angles)))
        r = r + self.rng["laser"].standard_normal(r.shape) * cfg["range_noise"]
        r = np.where(r > cfg["range_max"], np.inf, r)
        ranges = np.where(r < cfg["range_min"], -np.inf, r).astype(np.float32)
        st = self.t_ns(idx[pick])
        full = lambda val: np.full(m, float(np.float32(val)))  # noqa: E731
        return Topic(SCAN_TOPIC, "sensor_msgs/msg/LaserScan", st, st.copy(), _str(m, "laser"), {
            "angle_min": full(amin), "angle_max": full(amax), "angle_increment": full(inc),
            "time_increment": full(0.0), "scan_time": full(1.0 / cfg["rate"]), "range_min": full(cfg["range_min"]),
            "range_max": full(cfg["range_max"]), "n_ranges": np.full(m, cfg["beams"], np.int64),
            "n_intensities": np.zeros(m, np.int64), "ranges": ranges, "intensities": np.zeros((m, 0), np.float32),
        })

    def _truth(self, truth: dict, bias_g: np.ndarray, bias_a: np.ndarray) -> dict[str, Topic]:
        idx = truth["idx"]
        pick = np.flatnonzero(idx % self.stride["truth"] == 0)
        m = pick.size
        zeros = np.zeros(m)
        st = self.t_ns(idx[pick])
        out = {TRUTH_ODOM: Topic(TRUTH_ODOM, "nav_msgs/msg/Odometry", st, st.copy(), _str(m, "map"), {
            "child_frame_id": _str(m, "base_link"),
            "position": np.stack([truth["x"][pick], truth["y"][pick], zeros], axis=1),
            "orientation": quat_from_rpy(zeros, zeros, truth["yaw"][pick]).reshape(m, 4),
            "pose_covariance": np.zeros((m, 6, 6)),
            "linear": np.stack([truth["v"][pick], zeros, zeros], axis=1),
            "angular": np.stack([zeros, zeros, truth["w"][pick]], axis=1),
            "twist_covariance": np.zeros((m, 6, 6)),
        })}
        bpick = np.flatnonzero(idx % self.stride["bias"] == 0)
        bst = self.t_ns(idx[bpick])
        for name, bias in ((TRUTH_GYRO_BIAS, bias_g), (TRUTH_ACCEL_BIAS, bias_a)):
            out[name] = Topic(name, "geometry_msgs/msg/Vector3Stamped", bst, bst.copy(), _str(bpick.size, "imu_link"),
                              {"vector": bias[bpick].copy()})
        return out


def recording_of(parts: dict[str, list[Topic]], static: dict[str, Topic], metadata: dict) -> Recording:
    topics = dict(static)
    for name, slices in parts.items():
        topics[name] = Topic.concat(slices)
    return Recording(topics, metadata)
