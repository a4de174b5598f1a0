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

Streaming (graphfuse.streaming; the batch `run` is that loop with every topic pushed whole, same log bitwise):
scans queue until the odometry brackets their stamp and is final there (up to its last message but one: the
spike test looks one message ahead; at finish every scan left), then are taken in stamp order. The odometry is
prepared again over everything received at each belief (sort, checks, unwrap: the earlier messages' values do
not change as messages are added, as long as odometry stamps increase in receive order; a message stamped
before one already received would be sorted in by a batch run but comes too late for a streaming one).
belief(t) is in the map frame: T_map_odom (odom -> map, held from the last filter update, as nav2's map -> odom
transform) composed with the newest odometry pose received, with the last update's covariance.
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
from graphfuse.streaming import STATIC_TOPICS, Belief, check_push, push_recording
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
    def __init__(self, config: AmclConfig, name: str = "amcl", notes=()):
        self.notes = list(notes)           # the log's meta["notes"], e.g. which topics discovery took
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

    def _tree_of(self, inputs: Recording) -> TfTree:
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

    def start(self, static: Recording) -> None:
        """Before the first message: the map (configured, else the static /map), the TF tree, the seeded random
        generator. The particles are drawn at the first scan the filter takes (as the batch run draws them before
        its loop: the same random sequence)."""
        p = self.p
        self._rng = np.random.default_rng(p.random_seed)
        self._omap = self._map(static)
        self._free_idx = self._omap.free_cells()
        self._tree = self._tree_of(static)
        firsts = [int(t.recv.min()) for n, t in static.topics.items() if n in STATIC_TOPICS and len(t)]
        self._first_recv = min(firsts) if firsts else None
        self._scan_name = _topic_name(p.scan_topic)
        self._chunks: dict[str, list[Topic]] = {}
        self._last_recv: dict[str, int] = {}
        self._pending: list[tuple[int, int, int, int]] = []     # (stamp, chunk, seq, row) of scans not yet taken
        self._n_scan_chunks, self._seq, self._n_scan_rows, self._scan_offsets = 0, 0, 0, []
        self._final = False
        self._processed_ns = None
        self._asked = None
        self._X = None
        self._init_line = None
        self._laser_frames: dict[str, tuple] = {}
        self._fields_by_range: dict[tuple, object] = {}
        self._states = StateRecorder()
        self._series = {k: [] for k in ("updated", "resampled", "n_particles", "ess", "p_random", "n_random",
                                        "log_w_slow", "log_w_fast", "n_beams")}
        self._map_to_odom, self._clouds = [], {"t": [], "n": [], "poses": []}
        self._pose_cov = np.full((6, 6), 0.0)
        self._T_map_odom = None
        self._u_prev = None
        self._resample_count = 0
        self._log_w_slow = self._log_w_fast = None
        self._last_snapshot = None
        self._skipped = 0
        self._n_bad, self._good = 0, None
        self._odom = None
        self._started = True

    def push(self, name: str, rows: Topic) -> None:
        """The next message(s) of a topic: scans queue until the odometry brackets their stamp; the odometry and
        /initialpose are kept; other topics only move the start time. The push contract: graphfuse.streaming."""
        check_push(self.name, name, rows, self._last_recv.get(name), self._processed_ns)
        if len(rows):
            r0 = int(rows.recv.min())
            self._first_recv = r0 if self._first_recv is None else min(self._first_recv, r0)
            self._last_recv[name] = int(rows.recv.max())
        if name == self._scan_name:
            self._chunks.setdefault(name, [])
            if rows.msgtype != SCAN:
                self._scan_type = rows.msgtype
            k = self._n_scan_chunks
            self._n_scan_chunks += 1
            self._scan_offsets.append(self._n_scan_rows)
            self._n_scan_rows += len(rows)
            self._chunks[name].append(rows)
            for i in np.argsort(rows.stamp, kind="stable").tolist():      # a chunk in stamp order
                self._pending.append((int(rows.stamp[i]), k, self._seq, i))
                self._seq += 1
        elif name in (self.p.odom_topic, "/initialpose"):
            self._chunks.setdefault(name, []).append(rows)

    def _topic(self, name: str) -> Topic | None:
        chunks = self._chunks.get(name)
        if not chunks:
            return None
        if len(chunks) > 1:
            c0 = chunks[0]
            chunks[:] = [Topic(c0.name, c0.msgtype, np.concatenate([c.stamp for c in chunks]),
                               np.concatenate([c.recv for c in chunks]), np.concatenate([c.frame_id for c in chunks]),
                               {k: np.concatenate([c.data[k] for c in chunks]) for k in c0.data})]
        return chunks[0]

    def _received(self) -> Recording:
        return Recording({n: t for n in self._chunks if (t := self._topic(n)) is not None})

    def _take(self, final: bool) -> None:
        """Run the filter on every queued scan whose odometry is final: stamps up to the odometry's last but one
        (its last can still turn out to be a spike), all of them at finish. The odometry is prepared again over
        everything received (its checks look at neighbours; the values of earlier messages do not change)."""
        name = self.p.odom_topic
        odom = self._topic(name)
        if odom is None or len(odom) < 2:
            if final:
                self._odometry(self._received(), self._tree)        # the batch run's error, naming the topic
            return
        if self._scan_name in self._chunks and getattr(self, "_scan_type", SCAN) != SCAN:
            raise GraphfuseError(f"{self.name}: scan_topic: the bag has no {self._scan_name} (sensor_msgs/LaserScan)")
        keep, self.diag = self.diag, DiagnosticRecorder()
        try:
            ot, opos, oyaw = self._odometry(self._received(), self._tree)
        finally:
            self._odom_diag, self.diag = self.diag, keep
        self._odom = (ot, opos, oyaw)
        bound = ot[-1] if final else ot[-2]
        self._pending.sort()
        rest = []
        scans_by_chunk = None
        for n_done, (ts, k, seq, i) in enumerate(self._pending):
            if n_done % 50 == 0:
                progress.tick(n_done, len(self._pending))       # a terminal's bar (a no-op without one)
            if ts > bound:
                rest.append((ts, k, seq, i))
                continue
            if ts < ot[0]:
                self._skipped += 1
                continue
            if self._X is None and not self._initialise():
                rest.append((ts, k, seq, i))
                continue
            if scans_by_chunk is None:
                scans_by_chunk = self._scan_chunks()
            sc, row = scans_by_chunk(k, i)
            self._scan(sc, row, ts, ot, opos, oyaw)
        if final:
            self._skipped += len(rest)
            rest = []
        self._pending = rest

    def _scan_chunks(self):
        scans = self._topic(self._scan_name)
        return lambda k, i: (scans, self._scan_offsets[k] + i)

    def _initialise(self) -> bool:
        """Draw the particles (the initial pose as the batch run takes it); False while /initialpose is needed and
        has not come."""
        rec = self._received()
        try:
            X, why = self._initial(rec, self._omap, self._free_idx, self._rng)
        except GraphfuseError:
            if self._final:
                raise
            return False
        self._X = X
        self._logw = np.full(X.shape[0], -math.log(X.shape[0]))
        omap = self._omap
        self._init_line = f"{why}; {X.shape[0]} particles; map {omap.shape[1]} x {omap.shape[0]} at " \
                          f"{omap.resolution} m from {omap.source}"
        return True

    def _scan(self, scans: Topic, i: int, ts: int, ot, opos, oyaw) -> None:
        """One scan, nav2's laserReceived: the motion and laser updates when the odometry moved enough, a resample
        every resample_interval-th update; then the logged state T_map_odom o T_odom_base(scan stamp)."""
        p, omap, free_idx, rng = self.p, self._omap, self._free_idx, self._rng
        scan_name, fields_by_range = self._scan_name, self._fields_by_range
        f = str(scans.frame_id[i])
        if f not in self._laser_frames:
            T = self._tree.lookup(p.base_frame_id, f)
            self._laser_frames[f] = (T[0, 3], T[1, 3], float(matrix_to_rpy(T[:3, :3])[2]))
        laser_frames = self._laser_frames
        X, logw, pose_cov, T_map_odom, u_prev = self._X, self._logw, self._pose_cov, self._T_map_odom, self._u_prev
        resample_count, log_w_slow, log_w_fast = self._resample_count, self._log_w_slow, self._log_w_fast
        last_snapshot, n_bad, good = self._last_snapshot, self._n_bad, self._good
        states, series, map_to_odom, clouds = self._states, self._series, self._map_to_odom, self._clouds
        for _ in (0,):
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
        self._X, self._logw, self._pose_cov, self._T_map_odom, self._u_prev = X, logw, pose_cov, T_map_odom, u_prev
        self._resample_count, self._log_w_slow, self._log_w_fast = resample_count, log_w_slow, log_w_fast
        self._last_snapshot, self._n_bad, self._good = last_snapshot, n_bad, good

    def belief(self, t_ns: int) -> Belief | None:
        """The pose in the map frame at t, as nav2 gives it: T_map_odom from the last filter update composed
        with the newest odometry pose received (odom -> base_link at its stamp, which Belief.t_ns is), with the
        last update's covariance (x, y, yaw of the heaviest cluster; z, roll, pitch 1e6). None before the first
        scan was taken. Scans are taken once the odometry brackets their stamp (see `_take`)."""
        t_ns = int(t_ns)
        if self._asked is not None and t_ns < self._asked:
            raise GraphfuseError(f"{self.name}: belief({t_ns}) is before the belief already given at {self._asked}")
        self._asked = t_ns
        self._final = False
        self._processed_ns = t_ns
        self._take(final=False)
        if self._T_map_odom is None or not self._states.rows:
            return None
        ot, opos, oyaw = self._odom
        est = _xyyaw(self._T_map_odom @ _se2(opos[-1, 0], opos[-1, 1], oyaw[-1]))
        return Belief(int(ot[-1]), self.p.global_frame_id, np.array([est[0], est[1], 0.0, 0.0, 0.0, est[2]]),
                      self._pose_cov.copy())

    def finish(self) -> EstimateLog:
        """Every scan left, then the EstimateLog: the batch run's for the same messages."""
        p = self.p
        self._final = True
        if self._scan_name not in self._chunks:
            raise GraphfuseError(f"{self.name}: scan_topic: the bag has no {self._scan_name} (sensor_msgs/LaserScan)")
        self._take(final=True)
        if self._X is None:
            self._initialise()          # raises the batch run's "no initial pose" when there is none
        t_start = self._first_recv if self._first_recv is not None else 0
        loop_rows = self.diag.rows
        self.diag = DiagnosticRecorder()
        for w in p.warnings:
            self.diag.add(t_start, WARN, "config", w)
        self.diag.rows.extend(self._odom_diag.rows)
        self.diag.add(t_start, OK, "init", self._init_line)
        self.diag.rows.extend(loop_rows)
        skipped, scan_name, omap = self._skipped, self._scan_name, self._omap
        series, map_to_odom, clouds, states = self._series, self._map_to_odom, self._clouds, self._states
        if skipped:
            self.diag.add(t_start, WARN, scan_name, f"{skipped} scans outside the odometry's time span "
                                                           f"skipped")
        meta = {"map": {"source": omap.source, "resolution": omap.resolution, "width": int(omap.shape[1]),
                        "height": int(omap.shape[0]), "origin": list(omap.origin)},
                "params": {k: v for k, v in vars(p).items() if k != "warnings"},
                "series": {k: [None if isinstance(v, float) and not math.isfinite(v) else v for v in vals]
                           for k, vals in series.items()},
                "map_to_odom": map_to_odom, "particle_cloud": clouds,
                "frames": {"global": p.global_frame_id, "odom": p.odom_frame_id, "base": p.base_frame_id},
                "bag_topics": BAG_TOPICS_HOOK}
        if self.notes:
            meta["notes"] = list(self.notes)
        return EstimateLog(self.name, p.global_frame_id, p.base_frame_id, states.build(),
                           InnovationRecorder().build(), self.diag.build(), None, meta)

    def run(self, inputs: Recording) -> EstimateLog:
        """The batch run: the streaming loop over a whole recording (graphfuse.streaming.push_recording)."""
        return push_recording(self, inputs)
