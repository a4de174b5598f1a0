"""The run loop around the AMCL maths: nav2's AmclNode, offline (topics, TF, map, parameters; no maths here).

- Map: the configured OccupancyMap (map YAML or scenario option), else the newest message on `/<map_topic>`.
- Odometry: nav2 reads odom -> base_link from TF at the scan stamp; here it is interpolated from the
  Odometry topic `odom_topic` (an extension parameter) at each scan's header stamp (position linearly, yaw on
  the unwrapped angle). The laser pose in base_link comes from the static TF tree.
- Initial pose: the `initial_pose` option, else set_initial_pose + initial_pose from the YAML, else the first
  `/initialpose` message; with global_localization, particles uniform over free space. No pose at all is an
  error (nav2 waits for one and publishes nothing).
- Per scan, in stamp order (nav2's laserReceived): the filter updates when odometry moved more than
  update_min_d in x or y, or update_min_a in yaw, since the last update (the first scan always updates):
  motion model, laser model, and every resample_interval-th update a KLD resample with recovery particles.
- One EstimateLog state per scan: pose = T_map_odom (from the last update) o T_odom_base(scan stamp), as
  nav2's map -> odom transform makes it; pose_cov = the x, y, yaw covariance (with cross terms) of the
  heaviest particle cluster at the last update; z, roll, pitch get variance 1e6 (not estimated).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from baselines.amcl import filter as pf
from baselines.amcl.map import OccupancyMap
from baselines.amcl.params import AmclParams
from graphfuse import progress
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import (
    ERROR,
    OK,
    WARN,
    DiagnosticRecorder,
    EstimateLog,
    InnovationRecorder,
    StateRecorder,
)
from graphfuse.io.messages import ODOM, POSE_COV, SCAN
from graphfuse.limits import PHYSICAL
from graphfuse.reasons import BAD_QUATERNION, NONFINITE
from graphfuse.recording import Recording, Topic
from graphfuse.topics import resolve_topic
from graphfuse.transforms import TfTree, matrix_to_rpy, quat_to_rpy

UNOBSERVED_VAR = 1e6
NS = 1_000_000_000
BAG_TOPICS_HOOK = "baselines.amcl.outputs:bag_topics"


@dataclass
class AmclConfig:
    params: AmclParams
    static_tf: list = field(default_factory=list)     # [(parent, child, T_parent_child)] added to the bag's
    omap: OccupancyMap | None = None                  # a map given by option (overrides the bag's /map)
    initial_pose: tuple | None = None                 # (x, y, yaw) option (overrides the YAML and /initialpose)
    source: str = ""                                  # the parameter file
    discover: bool = False                            # no parameter file given: topics and frames from the bag


def discover_inputs(cfg: AmclConfig, inputs: Recording, name: str) -> tuple[AmclConfig, str]:
    """Without a parameter file: the odometry and laser topics the bag has (the one resolver; several candidates
    stop with their names) and the frames of the odometry's header. Returns the config and one line saying so."""
    p = cfg.params
    option = "--config (a nav2 amcl parameter file) or --set {}=..."
    odom = p.odom_topic if p.odom_topic in inputs.topics else resolve_topic(
        inputs, "odom", where=name, option=option.format("odom_topic"))
    scan = _topic_name(p.scan_topic)
    if scan not in inputs.topics:
        scan = resolve_topic(inputs, "scan", where=name, option=option.format("scan_topic"))
    changes = {"odom_topic": odom, "scan_topic": scan}
    t = inputs[odom]
    if len(t):
        changes["odom_frame_id"], changes["base_frame_id"] = str(t.frame_id[0]), str(t["child_frame_id"][0])
    params = dataclasses.replace(p, **changes)
    line = (f"no --config: the default parameters on the bag's topics: odometry {odom}, laser {scan}; frames "
            f"{params.odom_frame_id} -> {params.base_frame_id}")
    return dataclasses.replace(cfg, params=params, discover=False), line


def _topic_name(name: str) -> str:
    return name if name.startswith("/") else "/" + name


def _se2(x, y, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def _xyyaw(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 2], T[1, 2], math.atan2(T[1, 0], T[0, 0])])


class AmclNode:
    def __init__(self, config: AmclConfig, name: str = "amcl"):
        self.cfg = config
        self.p = config.params
        self.name = name
        self.diag = DiagnosticRecorder()

    # ---------------------------------------------------------------- inputs
    def _map(self, inputs: Recording) -> OccupancyMap:
        if self.cfg.omap is not None:
            return self.cfg.omap
        topic = _topic_name(self.p.map_topic)
        if topic not in inputs or len(inputs[topic]) == 0:
            raise GraphfuseError(f"{self.name}: no map: the bag has no {topic} (nav_msgs/OccupancyGrid) and no map "
                                 f"was configured; give one with --set map=<map.yaml> (or scenario=<file.toml>)")
        return OccupancyMap.from_topic(inputs[topic])

    def _tree(self, inputs: Recording) -> TfTree:
        tree = inputs.static_tf()
        for parent, child, T in self.cfg.static_tf:
            tree.add(parent, child, T)
        return tree

    def _odometry(self, inputs: Recording, tree: TfTree):
        """(t_ns sorted, poses (M,3) of base_frame_id in odom, yaw unwrapped) from the Odometry topic."""
        name = self.p.odom_topic
        if name not in inputs:
            raise GraphfuseError(f"{self.name}: odom_topic: the bag has no {name} (nav_msgs/Odometry); "
                                 f"available: {', '.join(sorted(inputs.topics))}")
        odom: Topic = inputs[name]
        if odom.msgtype != ODOM or len(odom) < 2:
            raise GraphfuseError(f"{self.name}: odom_topic {name}: expected nav_msgs/msg/Odometry with >= 2 messages, "
                                 f"found {odom.msgtype} with {len(odom)}")
        order = np.argsort(odom.stamp, kind="stable")
        t = odom.stamp[order]
        keep = np.concatenate([[True], np.diff(t) > 0])        # equal stamps: keep the first
        if (~keep).any():
            self.diag.add(int(t[0]), WARN, name, f"{int((~keep).sum())} odometry messages with repeated stamps ignored")
        order, t = order[keep], t[keep]
        q = odom["orientation"][order]
        good = (np.isfinite(odom["position"][order, :2]).all(axis=1) & np.isfinite(q).all(axis=1)
                & (np.abs(np.linalg.norm(np.where(np.isfinite(q), q, 0.0), axis=1) - 1.0) < 1e-2))
        if not good.all():
            i = int(np.flatnonzero(~good)[0])
            self.diag.add(int(t[i]), WARN, name, f"{int((~good).sum())} odometry messages dropped: {NONFINITE} in the "
                          f"position or an {BAD_QUATERNION} (first: message {int(order[i])})")
            order, t = order[good], t[good]
        pos = odom["position"][order, :2].copy()
        yaw = np.unwrap(quat_to_rpy(odom["orientation"][order])[:, 2])
        pos = self._without_jumps(t, pos, name)
        child = str(odom["child_frame_id"][0])
        frame = str(odom.frame_id[0])
        if frame != self.p.odom_frame_id:
            self.diag.add(int(t[0]), WARN, name, f"odometry frame '{frame}' differs from odom_frame_id "
                                                  f"'{self.p.odom_frame_id}'; used as the odom frame")
        base = self.p.base_frame_id
        if child != base:
            # odom -> child from the topic, child -> base from the static tree.
            T = tree.lookup(child, base)
            off = np.array([T[0, 3], T[1, 3], matrix_to_rpy(T[:3, :3])[2]])
            c, s = np.cos(yaw), np.sin(yaw)
            pos = pos + np.stack([c * off[0] - s * off[1], s * off[0] + c * off[1]], axis=1)
            yaw = yaw + off[2]
        return t, pos, yaw

    def _without_jumps(self, t: np.ndarray, pos: np.ndarray, name: str) -> np.ndarray:
        """Odometry faster than max_odom_speed between consecutive messages: a spike (the next message is back)
        becomes the previous position; a lasting jump (a driver reset) is taken as no motion and the rest is
        shifted. Both are said, naming the message and the jump."""
        vmax = self.p.max_odom_speed
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1) / np.maximum(np.diff(t) * 1e-9, 1e-9)
        if not np.any(step > vmax):
            return pos                      # the usual case: nothing to look at message by message
        out = pos.copy()
        shift = np.zeros(2)
        spikes, resets = [], []
        for i in range(1, len(t)):
            dt = max((t[i] - t[i - 1]) * 1e-9, 1e-9)
            p = pos[i] + shift
            if np.linalg.norm(p - out[i - 1]) / dt <= vmax:
                out[i] = p
                continue
            back = i + 1 < len(t) and np.linalg.norm(pos[i + 1] + shift - out[i - 1]) / \
                max((t[i + 1] - t[i - 1]) * 1e-9, 1e-9) <= vmax
            if back:
                spikes.append(i)
                out[i] = out[i - 1]
            else:
                resets.append((i, float(np.linalg.norm(p - out[i - 1]))))
                shift += out[i - 1] - p
                out[i] = out[i - 1]
        if spikes:
            self.diag.add(int(t[spikes[0]]), WARN, name, f"{len(spikes)} odometry spikes faster than max_odom_speed "
                          f"{vmax:g} m/s held at the previous position (first at t index {spikes[0]}, "
                          f"position {np.round(pos[spikes[0]], 3).tolist()})")
        for i, d in resets:
            self.diag.add(int(t[i]), WARN, name, f"odometry jumps {d:.3g} m at one message and stays there (a reset "
                          f"of the odometry?): taken as no motion")
        return out

    def _initial(self, inputs: Recording, omap, free_idx, rng):
        p = self.p
        cov = np.diag([p.initial_cov_xx, p.initial_cov_yy, p.initial_cov_aa])
        if p.global_localization:
            return pf.uniform_free_poses(p.max_particles, omap, free_idx, rng), "global localization: particles " \
                f"uniform over {free_idx.size} free cells"
        if self.cfg.initial_pose is not None:
            mean, why = np.asarray(self.cfg.initial_pose, float), "the initial_pose option"
        elif p.set_initial_pose:
            ip = p.initial_pose
            mean, why = np.array([ip["x"], ip["y"], ip["yaw"]]), "set_initial_pose / initial_pose"
        elif _topic_name("initialpose") in inputs and len(inputs["/initialpose"]) \
                and inputs["/initialpose"].msgtype == POSE_COV:
            t = inputs["/initialpose"]
            mean = np.array([t["position"][0, 0], t["position"][0, 1], quat_to_rpy(t["orientation"][0])[2]])
            C = t["pose_covariance"][0]
            cov = C[np.ix_([0, 1, 5], [0, 1, 5])]
            why = "the first /initialpose message"
        else:
            raise GraphfuseError(f"{self.name}: no initial pose: set set_initial_pose: true and initial_pose in "
                                 f"{self.cfg.source or 'the parameter file'}, give the option initial_pose=[x, y, yaw], "
                                 f"publish /initialpose, or set global_localization: true")
        return pf.gaussian_poses(p.max_particles, mean, cov, rng), (
            f"initial pose ({mean[0]:.3f}, {mean[1]:.3f}, {mean[2]:.3f}) from {why}")

    # ---------------------------------------------------------------- replay
    @staticmethod
    def _state_ok(est: np.ndarray, pose_cov: np.ndarray, logw: np.ndarray) -> bool:
        """The belief after a step is usable: finite pose, covariance and weights, inside max_position."""
        return bool(np.isfinite(est).all() and np.isfinite(pose_cov).all() and np.isfinite(logw).any()
                    and not np.isnan(logw).any() and np.hypot(est[0], est[1]) <= PHYSICAL.max_position)

    def run(self, inputs: Recording) -> EstimateLog:
        p = self.p
        rng = np.random.default_rng(p.random_seed)
        for w in p.warnings:
            self.diag.add(inputs.start_ns, WARN, "config", w)
        omap = self._map(inputs)
        free_idx = omap.free_cells()
        tree = self._tree(inputs)
        scan_name = _topic_name(p.scan_topic)
        if scan_name not in inputs or inputs[scan_name].msgtype != SCAN:
            raise GraphfuseError(f"{self.name}: scan_topic: the bag has no {scan_name} (sensor_msgs/LaserScan)")
        scans: Topic = inputs[scan_name]
        ot, opos, oyaw = self._odometry(inputs, tree)
        laser_frames = {}
        for f in np.unique(scans.frame_id):
            T = tree.lookup(p.base_frame_id, str(f))
            laser_frames[str(f)] = (T[0, 3], T[1, 3], float(matrix_to_rpy(T[:3, :3])[2]))
        X, why = self._initial(inputs, omap, free_idx, rng)
        logw = np.full(X.shape[0], -math.log(X.shape[0]))
        self.diag.add(inputs.start_ns, OK, "init", f"{why}; {X.shape[0]} particles; map {omap.shape[1]} x "
                      f"{omap.shape[0]} at {omap.resolution} m from {omap.source}")
        fields_by_range: dict[tuple, object] = {}

        states = StateRecorder()
        series = {k: [] for k in ("updated", "resampled", "n_particles", "ess", "p_random", "n_random",
                                  "log_w_slow", "log_w_fast", "n_beams")}
        map_to_odom, clouds = [], {"t": [], "n": [], "poses": []}
        pose_cov = np.full((6, 6), 0.0)
        T_map_odom = None
        u_prev = None
        resample_count = 0
        log_w_slow = log_w_fast = None
        last_snapshot = None
        skipped = 0
        n_bad, good = 0, None
        order = np.argsort(scans.stamp, kind="stable")
        for n_done, i in enumerate(order.tolist()):
            if n_done % 50 == 0:
                progress.tick(n_done, len(order))
            ts = int(scans.stamp[i])
            if ts < ot[0] or ts > ot[-1]:
                skipped += 1
                continue
            u_now = np.array([np.interp(ts, ot, opos[:, 0]), np.interp(ts, ot, opos[:, 1]), np.interp(ts, ot, oyaw)])
            first = u_prev is None
            if first:
                update = True
            else:
                d = u_now - u_prev
                # nav2 tests each odom-frame component against its threshold.
                update = abs(d[0]) > p.update_min_d or abs(d[1]) > p.update_min_d or abs(d[2]) > p.update_min_a
            row = dict(updated=False, resampled=False, p_random=0.0, n_random=0, n_beams=0)
            if update:
                if not first:
                    X = pf.sample_motion_model_odometry(X, u_prev, u_now, (p.alpha1, p.alpha2, p.alpha3, p.alpha4), rng)
                u_prev = u_now
                rmax = float(scans["range_max"][i])
                rmin = float(scans["range_min"][i])
                if p.laser_max_range > 0:
                    rmax = min(rmax, p.laser_max_range)
                if p.laser_min_range > 0:
                    rmin = max(rmin, p.laser_min_range)
                nb = int(scans["n_ranges"][i])
                inc = float(scans["angle_increment"][i])
                if not math.isfinite(inc) or inc == 0.0:      # no bearing for any beam: the scan says nothing
                    nb = 0
                r, bearing = pf.select_beams(scans["ranges"][i, :nb], float(scans["angle_min"][i]), inc,
                                             p.max_beams, rmin, rmax)
                row["n_beams"] = int(r.size)
                if r.size == 0:
                    self.diag.add(ts, WARN, scan_name, "scan has no usable beam (all out of range or invalid): "
                                                       "motion update only")
                else:
                    key = (rmax,)
                    if key not in fields_by_range:
                        fields_by_range[key] = pf.likelihood_table(omap, p.laser_model_type, p.z_hit, p.z_rand,
                                                                   p.sigma_hit, p.laser_likelihood_max_dist, rmax)
                    field_ = fields_by_range[key]
                    ends = pf.beam_endpoints_base(r, bearing, laser_frames[str(scans.frame_id[i])])
                    loglik = pf.laser_log_likelihood(field_.to_grid(X), ends, field_, p.laser_model_type)
                    logw, log_wavg = pf.measurement_update(logw, loglik)
                    log_w_slow = pf.smooth_log(log_w_slow, log_wavg, p.recovery_alpha_slow)
                    log_w_fast = pf.smooth_log(log_w_fast, log_wavg, p.recovery_alpha_fast)
                    row["updated"] = True
                ess = pf.effective_sample_size(logw)
                w = pf.normalise(logw)
                mask = pf.best_cluster(X, w, p.kld_bin_xy, p.kld_bin_yaw)
                mean, C = pf.weighted_mean_cov(X[mask], w[mask])
                pose_cov = np.zeros((6, 6))
                pose_cov[np.ix_([0, 1, 5], [0, 1, 5])] = C
                pose_cov[[2, 3, 4], [2, 3, 4]] = UNOBSERVED_VAR
                T_map_odom = _se2(*mean) @ np.linalg.inv(_se2(*u_now))
                if last_snapshot is None or (ts - last_snapshot) >= p.cloud_snapshot_period * NS:
                    k = pf.low_variance_resample(w, min(p.cloud_snapshot_size, X.shape[0]), rng) \
                        if X.shape[0] > p.cloud_snapshot_size else np.arange(X.shape[0])
                    clouds["t"].append(ts)
                    clouds["n"].append(int(X.shape[0]))
                    clouds["poses"].append(np.round(X[k], 4).tolist())
                    last_snapshot = ts
                resample_count += 1
                if row["updated"] and resample_count % p.resample_interval == 0 and \
                        (not p.selective_resampling or ess < 0.5 * X.shape[0]):
                    p_random = pf.random_particle_probability(log_w_fast, log_w_slow) \
                        if (p.recovery_alpha_slow > 0 and p.recovery_alpha_fast > 0) else 0.0
                    res = pf.resample(X, logw, p, p_random, omap, free_idx, rng)
                    X = res.X
                    logw = np.full(X.shape[0], -math.log(X.shape[0]))
                    row.update(resampled=True, p_random=p_random, n_random=res.n_random)
                    if p_random > 0:
                        if p.recovery_reset_averages:
                            # nav2: reset the averages after injecting, so recovery does not spiral into randomness.
                            log_w_slow = log_w_fast = None
                        self.diag.add(ts, WARN, "recovery", f"{res.n_random} random particles injected "
                                                            f"(p_random = {p_random:.3f})")
                row["ess"] = ess
            else:
                row["ess"] = pf.effective_sample_size(logw)
            T_map_base = T_map_odom @ _se2(*u_now)
            est = _xyyaw(T_map_base)
            if not self._state_ok(est, pose_cov, logw):
                # A non-finite or absurd belief is never written: go back to the last good particle set.
                n_bad += 1
                if n_bad <= 3 or n_bad in (10, 100, 1000):
                    self.diag.add(ts, ERROR, "filter", f"state not finite or beyond max_position "
                                  f"{PHYSICAL.max_position:g} m at {ts * 1e-9:.3f} s: restored the last good "
                                  f"particle set ({n_bad} so far)")
                if good is None:
                    continue
                X, logw, T_map_odom, pose_cov = (a.copy() for a in good)
                continue
            good = (X.copy(), logw.copy(), T_map_odom.copy(), pose_cov.copy())
            states.add(ts, [est[0], est[1], 0.0, 0.0, 0.0, est[2]], pose_cov)
            map_to_odom.append(np.round(_xyyaw(T_map_odom), 9).tolist())
            row["n_particles"] = int(X.shape[0])
            row["log_w_slow"] = float("nan") if log_w_slow is None else log_w_slow
            row["log_w_fast"] = float("nan") if log_w_fast is None else log_w_fast
            for k in series:
                series[k].append(row[k])
        if skipped:
            self.diag.add(inputs.start_ns, WARN, scan_name, f"{skipped} scans outside the odometry's time span "
                                                           f"skipped")
        meta = {"map": {"source": omap.source, "resolution": omap.resolution, "width": int(omap.shape[1]),
                        "height": int(omap.shape[0]), "origin": list(omap.origin)},
                "params": {k: v for k, v in vars(p).items() if k != "warnings"},
                "series": {k: [None if isinstance(v, float) and not math.isfinite(v) else v for v in vals]
                           for k, vals in series.items()},
                "map_to_odom": map_to_odom, "particle_cloud": clouds,
                "frames": {"global": p.global_frame_id, "odom": p.odom_frame_id, "base": p.base_frame_id},
                "bag_topics": BAG_TOPICS_HOOK}
        return EstimateLog(self.name, p.global_frame_id, p.base_frame_id, states.build(),
                           InnovationRecorder().build(), self.diag.build(), None, meta)
