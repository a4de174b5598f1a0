"""Message <-> column conversion for the message types graphfuse uses (see graphfuse.recording for columns).

Each supported type has a `Columns` accumulator (message -> rows) and a `build` function (columns -> ROS 2
Humble message objects for writing). Reading goes through rosbags' deserialised objects, so ROS 1 and ROS 2
bags share this code.
"""
from __future__ import annotations

import numpy as np

from graphfuse.recording import Topic

ODOM = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"
SCAN = "sensor_msgs/msg/LaserScan"
TF = "tf2_msgs/msg/TFMessage"
POSE_COV = "geometry_msgs/msg/PoseWithCovarianceStamped"
TWIST_COV = "geometry_msgs/msg/TwistWithCovarianceStamped"
VECTOR3 = "geometry_msgs/msg/Vector3Stamped"
DIAG = "diagnostic_msgs/msg/DiagnosticArray"
GRID = "nav_msgs/msg/OccupancyGrid"
POSE_ARRAY = "geometry_msgs/msg/PoseArray"

SUPPORTED = (ODOM, IMU, SCAN, TF, POSE_COV, TWIST_COV, VECTOR3, DIAG, GRID, POSE_ARRAY)


def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _xyz(v):
    return (v.x, v.y, v.z)


def _xyzw(q):
    return (q.x, q.y, q.z, q.w)


class _Rows:
    """Accumulates per-row python values, converted to arrays once at the end."""

    columns: tuple[str, ...] = ()

    def __init__(self):
        self.stamp: list[int] = []
        self.recv: list[int] = []
        self.frame_id: list[str] = []
        self.cols: dict[str, list] = {c: [] for c in self.columns}

    def _head(self, header, recv_ns):
        self.stamp.append(stamp_ns(header.stamp))
        self.recv.append(int(recv_ns))
        self.frame_id.append(header.frame_id)

    def topic(self, name: str, msgtype: str) -> Topic:
        data = {k: self._array(k, v) for k, v in self.cols.items()}
        return Topic(name, msgtype, np.array(self.stamp, np.int64), np.array(self.recv, np.int64),
                     np.array(self.frame_id, dtype=str), data)

    def _array(self, key, values):
        if key in ("child_frame_id", "name", "message"):
            return np.array(values, dtype=str)
        if key in ("msg_index", "level", "n_ranges", "n_intensities"):
            return np.array(values, dtype=np.int64)
        a = np.array(values, dtype=np.float64)
        if key.endswith("covariance"):
            n = 6 if key in ("pose_covariance", "twist_covariance") else 3
            a = a.reshape(-1, n, n)
        return a


class OdometryRows(_Rows):
    columns = ("child_frame_id", "position", "orientation", "pose_covariance", "linear", "angular",
               "twist_covariance")

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        c = self.cols
        c["child_frame_id"].append(m.child_frame_id)
        c["position"].append(_xyz(m.pose.pose.position))
        c["orientation"].append(_xyzw(m.pose.pose.orientation))
        c["pose_covariance"].append(m.pose.covariance)
        c["linear"].append(_xyz(m.twist.twist.linear))
        c["angular"].append(_xyz(m.twist.twist.angular))
        c["twist_covariance"].append(m.twist.covariance)


class ImuRows(_Rows):
    columns = ("orientation", "orientation_covariance", "angular_velocity", "angular_velocity_covariance",
               "linear_acceleration", "linear_acceleration_covariance")

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        c = self.cols
        c["orientation"].append(_xyzw(m.orientation))
        c["orientation_covariance"].append(m.orientation_covariance)
        c["angular_velocity"].append(_xyz(m.angular_velocity))
        c["angular_velocity_covariance"].append(m.angular_velocity_covariance)
        c["linear_acceleration"].append(_xyz(m.linear_acceleration))
        c["linear_acceleration_covariance"].append(m.linear_acceleration_covariance)


class ScanRows(_Rows):
    scalars = ("angle_min", "angle_max", "angle_increment", "time_increment", "scan_time", "range_min",
               "range_max")
    columns = scalars + ("n_ranges", "n_intensities")

    def __init__(self):
        super().__init__()
        self.ranges: list[np.ndarray] = []
        self.intensities: list[np.ndarray] = []

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        for k in self.scalars:
            self.cols[k].append(getattr(m, k))
        r = np.asarray(m.ranges, np.float32)
        i = np.asarray(m.intensities, np.float32)
        self.cols["n_ranges"].append(r.size)
        self.cols["n_intensities"].append(i.size)
        self.ranges.append(r)
        self.intensities.append(i)

    @staticmethod
    def _pad(rows: list[np.ndarray]) -> np.ndarray:
        width = max((r.size for r in rows), default=0)
        out = np.full((len(rows), width), np.nan, np.float32)
        for k, r in enumerate(rows):
            out[k, : r.size] = r
        return out

    def topic(self, name, msgtype):
        t = super().topic(name, msgtype)
        t.data["ranges"] = self._pad(self.ranges)
        t.data["intensities"] = self._pad(self.intensities)
        return t


class TfRows(_Rows):
    columns = ("msg_index", "child_frame_id", "translation", "rotation")

    def add(self, m, recv_ns, index):
        for tr in m.transforms:
            self._head(tr.header, recv_ns)
            self.cols["msg_index"].append(index)
            self.cols["child_frame_id"].append(tr.child_frame_id)
            self.cols["translation"].append(_xyz(tr.transform.translation))
            self.cols["rotation"].append(_xyzw(tr.transform.rotation))


class PoseCovRows(_Rows):
    columns = ("position", "orientation", "pose_covariance")

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        self.cols["position"].append(_xyz(m.pose.pose.position))
        self.cols["orientation"].append(_xyzw(m.pose.pose.orientation))
        self.cols["pose_covariance"].append(m.pose.covariance)


class TwistCovRows(_Rows):
    columns = ("linear", "angular", "twist_covariance")

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        self.cols["linear"].append(_xyz(m.twist.twist.linear))
        self.cols["angular"].append(_xyz(m.twist.twist.angular))
        self.cols["twist_covariance"].append(m.twist.covariance)


class Vector3Rows(_Rows):
    columns = ("vector",)

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        self.cols["vector"].append(_xyz(m.vector))


class DiagnosticRows(_Rows):
    columns = ("msg_index", "level", "name", "message")

    def add(self, m, recv_ns, index):
        for st in m.status:
            self._head(m.header, recv_ns)
            self.cols["msg_index"].append(index)
            self.cols["level"].append(int.from_bytes(st.level, "little") if isinstance(st.level, bytes)
                                      else int(st.level))
            self.cols["name"].append(st.name)
            self.cols["message"].append(st.message)


class OccupancyGridRows(_Rows):
    """nav_msgs/OccupancyGrid: map_load_time (N,) int64 ns, resolution (N,), width, height (N,) int,
    origin_position (N,3), origin_orientation (N,4), data (N, max H*W) int8 row-major (row 0 = origin row),
    padded with -1 (unknown) when grids differ in size."""
    columns = ("map_load_time", "resolution", "width", "height", "origin_position", "origin_orientation")

    def __init__(self):
        super().__init__()
        self.grids: list[np.ndarray] = []

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        info = m.info
        c = self.cols
        c["map_load_time"].append(stamp_ns(info.map_load_time))
        c["resolution"].append(info.resolution)
        c["width"].append(int(info.width))
        c["height"].append(int(info.height))
        c["origin_position"].append(_xyz(info.origin.position))
        c["origin_orientation"].append(_xyzw(info.origin.orientation))
        self.grids.append(np.asarray(m.data, np.int8).reshape(-1))

    def topic(self, name, msgtype):
        t = super().topic(name, msgtype)
        for k in ("map_load_time", "width", "height"):     # exact ints (ns do not fit a float64)
            t.data[k] = np.array(self.cols[k], np.int64).reshape(-1)
        width = max((g.size for g in self.grids), default=0)
        data = np.full((len(self.grids), width), -1, np.int8)
        for k, g in enumerate(self.grids):
            data[k, : g.size] = g
        t.data["data"] = data
        return t


class PoseArrayRows(_Rows):
    """geometry_msgs/PoseArray: n_poses (N,) int, position (N,P,3), orientation (N,P,4), NaN-padded to the
    largest message."""
    columns = ("n_poses",)

    def __init__(self):
        super().__init__()
        self.poses: list[np.ndarray] = []

    def add(self, m, recv_ns, index):
        self._head(m.header, recv_ns)
        self.cols["n_poses"].append(len(m.poses))
        self.poses.append(np.array([_xyz(p.position) + _xyzw(p.orientation) for p in m.poses], float).reshape(-1, 7))

    def topic(self, name, msgtype):
        t = super().topic(name, msgtype)
        t.data["n_poses"] = np.array(self.cols["n_poses"], np.int64).reshape(-1)
        width = max((p.shape[0] for p in self.poses), default=0)
        arr = np.full((len(self.poses), width, 7), np.nan)
        for k, p in enumerate(self.poses):
            arr[k, : p.shape[0]] = p
        t.data["position"], t.data["orientation"] = arr[:, :, :3], arr[:, :, 3:]
        return t


ROWS = {ODOM: OdometryRows, IMU: ImuRows, SCAN: ScanRows, TF: TfRows, POSE_COV: PoseCovRows,
        TWIST_COV: TwistCovRows, VECTOR3: Vector3Rows, DIAG: DiagnosticRows, GRID: OccupancyGridRows,
        POSE_ARRAY: PoseArrayRows}
# Types with several rows per message (grouped back by msg_index when written).
GROUPED = (TF, DIAG)


# ------------------------------------------------------------------------------------------------------
# Building ROS 2 Humble messages from columns (for writing)
# ------------------------------------------------------------------------------------------------------
class MessageBuilder:
    """Builds rosbags message objects from Topic rows with one typestore."""

    def __init__(self, typestore):
        T = typestore.types
        self.Time = T["builtin_interfaces/msg/Time"]
        self.Header = T["std_msgs/msg/Header"]
        self.V3 = T["geometry_msgs/msg/Vector3"]
        self.Pt = T["geometry_msgs/msg/Point"]
        self.Q = T["geometry_msgs/msg/Quaternion"]
        self.Pose = T["geometry_msgs/msg/Pose"]
        self.Twist = T["geometry_msgs/msg/Twist"]
        self.PoseCov = T["geometry_msgs/msg/PoseWithCovariance"]
        self.TwistCov = T["geometry_msgs/msg/TwistWithCovariance"]
        self.T = T

    def header(self, stamp: int, frame: str):
        return self.Header(stamp=self.Time(sec=int(stamp // 1_000_000_000), nanosec=int(stamp % 1_000_000_000)),
                           frame_id=str(frame))

    def _v3(self, a):
        return self.V3(x=float(a[0]), y=float(a[1]), z=float(a[2]))

    def _pose(self, p, q):
        return self.Pose(position=self.Pt(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                         orientation=self.Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def messages(self, topic: Topic):
        """Yield (recv_ns, message) for every message of the topic, in row order."""
        d, mt = topic.data, topic.msgtype
        if mt in GROUPED:
            yield from self._grouped(topic)
            return
        make = {ODOM: self._odom, IMU: self._imu, SCAN: self._scan, POSE_COV: self._posecov,
                TWIST_COV: self._twistcov, VECTOR3: self._vector3, GRID: self._grid,
                POSE_ARRAY: self._pose_array}[mt]
        for i in range(len(topic)):
            yield int(topic.recv[i]), make(topic, d, i)

    def _odom(self, t, d, i):
        return self.T[ODOM](
            header=self.header(t.stamp[i], t.frame_id[i]), child_frame_id=str(d["child_frame_id"][i]),
            pose=self.PoseCov(pose=self._pose(d["position"][i], d["orientation"][i]),
                              covariance=np.ascontiguousarray(d["pose_covariance"][i], np.float64).reshape(36)),
            twist=self.TwistCov(twist=self.Twist(linear=self._v3(d["linear"][i]), angular=self._v3(d["angular"][i])),
                                covariance=np.ascontiguousarray(d["twist_covariance"][i], np.float64).reshape(36)))

    def _imu(self, t, d, i):
        q = d["orientation"][i]
        return self.T[IMU](
            header=self.header(t.stamp[i], t.frame_id[i]),
            orientation=self.Q(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
            orientation_covariance=np.ascontiguousarray(d["orientation_covariance"][i], np.float64).reshape(9),
            angular_velocity=self._v3(d["angular_velocity"][i]),
            angular_velocity_covariance=np.ascontiguousarray(d["angular_velocity_covariance"][i], np.float64).reshape(9),
            linear_acceleration=self._v3(d["linear_acceleration"][i]),
            linear_acceleration_covariance=np.ascontiguousarray(d["linear_acceleration_covariance"][i],
                                                                np.float64).reshape(9))

    def _scan(self, t, d, i):
        nr, ni = int(d["n_ranges"][i]), int(d["n_intensities"][i])
        return self.T[SCAN](
            header=self.header(t.stamp[i], t.frame_id[i]),
            **{k: float(d[k][i]) for k in ScanRows.scalars},
            ranges=np.ascontiguousarray(d["ranges"][i, :nr], np.float32),
            intensities=np.ascontiguousarray(d["intensities"][i, :ni], np.float32))

    def _posecov(self, t, d, i):
        return self.T[POSE_COV](header=self.header(t.stamp[i], t.frame_id[i]), pose=self.PoseCov(
            pose=self._pose(d["position"][i], d["orientation"][i]),
            covariance=np.ascontiguousarray(d["pose_covariance"][i], np.float64).reshape(36)))

    def _twistcov(self, t, d, i):
        return self.T[TWIST_COV](header=self.header(t.stamp[i], t.frame_id[i]), twist=self.TwistCov(
            twist=self.Twist(linear=self._v3(d["linear"][i]), angular=self._v3(d["angular"][i])),
            covariance=np.ascontiguousarray(d["twist_covariance"][i], np.float64).reshape(36)))

    def _vector3(self, t, d, i):
        return self.T[VECTOR3](header=self.header(t.stamp[i], t.frame_id[i]), vector=self._v3(d["vector"][i]))

    def _grid(self, t, d, i):
        n = int(d["width"][i]) * int(d["height"][i])
        info = self.T["nav_msgs/msg/MapMetaData"](
            map_load_time=self.header(int(d["map_load_time"][i]), "").stamp, resolution=float(d["resolution"][i]),
            width=int(d["width"][i]), height=int(d["height"][i]),
            origin=self._pose(d["origin_position"][i], d["origin_orientation"][i]))
        return self.T[GRID](header=self.header(t.stamp[i], t.frame_id[i]), info=info,
                            data=np.ascontiguousarray(d["data"][i, :n], np.int8))

    def _pose_array(self, t, d, i):
        n = int(d["n_poses"][i])
        return self.T[POSE_ARRAY](header=self.header(t.stamp[i], t.frame_id[i]), poses=[
            self._pose(d["position"][i, k], d["orientation"][i, k]) for k in range(n)])

    def _grouped(self, topic: Topic):
        d = topic.data
        idx = d["msg_index"]
        if len(idx) == 0:
            return
        # Rows of one message are contiguous and share msg_index; split where it changes.
        cuts = np.flatnonzero(np.diff(idx) != 0) + 1
        for rows in np.split(np.arange(len(idx)), cuts):
            i0 = rows[0]
            if topic.msgtype == TF:
                TS = self.T["geometry_msgs/msg/TransformStamped"]
                Tr = self.T["geometry_msgs/msg/Transform"]
                msg = self.T[TF](transforms=[TS(
                    header=self.header(topic.stamp[k], topic.frame_id[k]),
                    child_frame_id=str(d["child_frame_id"][k]),
                    transform=Tr(translation=self._v3(d["translation"][k]),
                                 rotation=self.Q(**dict(zip("xyzw", map(float, d["rotation"][k]))))))
                    for k in rows])
            else:
                St = self.T["diagnostic_msgs/msg/DiagnosticStatus"]
                msg = self.T[DIAG](header=self.header(topic.stamp[i0], topic.frame_id[i0]), status=[St(
                    level=int(d["level"][k]), name=str(d["name"][k]),
                    message=str(d["message"][k]), hardware_id="", values=[]) for k in rows])
            yield int(topic.recv[i0]), msg
