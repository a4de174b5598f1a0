"""Which measurements the smoother fuses: read from robot_localization's parameter file when one is given, so
the EKF and the smoother take the same evidence from the same YAML.

From the YAML (graphfuse.io.rl_params): `odom0` and its `odom0_config` (vx, vy, vz, vyaw -> the wheel between
factor's components; x, y, yaw -> the odometry pose increment between keyframes, i.e. fused differentially),
`imu0` and `imu0_config` (roll, pitch, yaw -> orientation factors, absolute or `_differential`; angular
velocity -> the gyro in preintegration; linear acceleration -> the accelerometer), `two_d_mode`,
`sensor_timeout`, the frames. What the smoother cannot honour (a second odometry, pose/twist sensors, only
some gyro axes, absolute odometry pose, ...) becomes a note naming the key and what is done instead.

Without a YAML the selection is the smoother's own default: wheel twist vx, vy, vyaw; gyro and accelerometer;
the IMU's orientation when the messages carry one (REP-145) as `[imu] orientation` says.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from graphfuse.io.rl_params import RlParams

TWIST = ("vx", "vy", "vz", "vroll", "vpitch", "vyaw")
POSE = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass
class WheelSelection:
    topic: str                          # "" = detect the one odometry topic
    twist: frozenset = frozenset({"vx", "vy", "vyaw"})
    pose: frozenset = frozenset()       # fused as the increment between keyframes
    key: str = "odom0"


@dataclass
class ImuSelection:
    topic: str
    orientation: frozenset = frozenset()  # subset of roll, pitch, yaw; "auto" resolved when the data is seen
    orientation_auto: bool = True
    differential: bool = False
    relative: bool = False
    gyro: bool = True
    accel: bool = True
    key: str = "imu0"


@dataclass
class SensorSelection:
    wheel: WheelSelection | None
    imu: ImuSelection | None
    two_d_mode: bool = False
    sensor_timeout: float | None = None   # None: the smoother's own per-sensor timeouts
    base_frame: str | None = None
    odom_frame: str | None = None
    source: str = "smoother defaults"
    notes: list[str] = field(default_factory=list)


def default_selection(cfg: dict) -> SensorSelection:
    mode = cfg["imu"]["orientation"]
    ori = {"none": frozenset(), "roll_pitch": frozenset({"roll", "pitch"}),
           "full": frozenset({"roll", "pitch", "yaw"}), "auto": frozenset({"roll", "pitch", "yaw"})}[mode]
    return SensorSelection(WheelSelection(cfg["topics"]["odom"]),
                           ImuSelection(cfg["topics"]["imu"], ori, orientation_auto=mode == "auto"),
                           two_d_mode=cfg["ground"]["two_d_mode"])


def selection_from_rl(p: RlParams) -> SensorSelection:
    """The smoother's reading of a robot_localization parameter file (see the module docstring)."""
    notes = [f"{p.path}: {w}" if not w.startswith(p.path) else w for w in p.warnings]
    odoms = [s for s in p.sensors if s.kind == "odom"]
    imus = [s for s in p.sensors if s.kind == "imu"]
    for s in p.sensors:
        if s.kind in ("pose", "twist") or s in odoms[1:] or s in imus[1:]:
            notes.append(f"{p.path}: {s.name} ({s.topic}): the smoother fuses one odometry (odom0) and one IMU "
                         f"(imu0); {s.name} is not fused")
    wheel = imu = None
    if odoms:
        s = odoms[0]
        fused = set(s.fused)
        twist = frozenset(fused & set(TWIST))
        pose = frozenset(fused & set(POSE))
        if twist & {"vroll", "vpitch"}:
            notes.append(f"{p.path}: {s.name}_config: vroll/vpitch from wheel odometry are not fused (the IMU and "
                         f"the ground constraint carry roll and pitch)")
            twist -= {"vroll", "vpitch"}
        if pose & {"z", "roll", "pitch"}:
            notes.append(f"{p.path}: {s.name}_config: z/roll/pitch from wheel odometry pose are not fused")
            pose -= {"z", "roll", "pitch"}
        if pose and not s.differential:
            notes.append(f"{p.path}: {s.name}_config: pose ({', '.join(sorted(pose))}) fused absolutely by "
                         f"robot_localization; the smoother fuses the odometry pose as increments between "
                         f"keyframes (as {s.name}_differential: true)")
        if pose and twist:
            notes.append(f"{p.path}: {s.name}_config: pose and twist from the same odometry: the smoother fuses "
                         f"both as the config says, which counts the same wheel evidence twice")
        wheel = WheelSelection(s.topic, twist, pose, s.name)
    if imus:
        s = imus[0]
        fused = set(s.fused)
        ori = frozenset(fused & {"roll", "pitch", "yaw"})
        gyro_axes = fused & {"vroll", "vpitch", "vyaw"}
        acc_axes = fused & {"ax", "ay", "az"}
        for axes, what in ((gyro_axes, "angular velocity"), (acc_axes, "linear acceleration")):
            if 0 < len(axes) < 3:
                notes.append(f"{p.path}: {s.name}_config: {what} fused on {', '.join(sorted(axes))} only; "
                             f"preintegration needs all three axes, so the smoother integrates all three")
        if acc_axes and not s.remove_gravitational_acceleration:
            notes.append(f"{p.path}: {s.name}_remove_gravitational_acceleration is false (robot_localization then "
                         f"expects gravity already removed); the smoother judges from the data whether the "
                         f"accelerometer includes gravity")
        if s.relative:
            notes.append(f"{p.path}: {s.name}_relative: orientation is fused relative to the first message "
                         f"(absolute factors on the first-message-relative orientation)")
        imu = ImuSelection(s.topic, ori, orientation_auto=False, differential=s.differential,
                           relative=s.relative,
                           gyro=bool(gyro_axes), accel=bool(acc_axes), key=s.name)
    return SensorSelection(wheel, imu, two_d_mode=p.two_d_mode, sensor_timeout=p.sensor_timeout,
                           base_frame=p.base_link_frame, odom_frame=p.odom_frame, source=p.path, notes=notes)
