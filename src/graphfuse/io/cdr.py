"""Vectorised CDR encoding for the fixed-layout messages the simulator writes by the ten thousand.

rosbags' serialize_cdr builds one Python object per message; for nav_msgs/Odometry, sensor_msgs/Imu and
geometry_msgs/Vector3Stamped with one frame_id per topic the byte layout is the same for every message, so
a numpy structured array encodes a whole topic at once. tests/test_bag.py checks these bytes against
rosbags' own serializer; anything else (other types, varying frame ids) goes through rosbags.
"""
from __future__ import annotations

import numpy as np

from graphfuse.recording import Topic

CDR_LE = b"\x00\x01\x00\x00"      # encapsulation header: CDR, little endian

# Per type: the string columns after the header's frame_id, then the float64 columns in wire order.
_LAYOUT = {
    "nav_msgs/msg/Odometry": (("child_frame_id",),
                              ("position", "orientation", "pose_covariance", "linear", "angular", "twist_covariance")),
    "sensor_msgs/msg/Imu": ((), ("orientation", "orientation_covariance", "angular_velocity",
                                 "angular_velocity_covariance", "linear_acceleration",
                                 "linear_acceleration_covariance")),
    "geometry_msgs/msg/Vector3Stamped": ((), ("vector",)),
}


def _align(pos: int, n: int) -> int:
    return (pos + n - 1) // n * n


def encode_topic(topic: Topic) -> list[bytes] | None:
    """CDR bytes of every message of `topic`, or None when it has no fixed layout (use rosbags instead)."""
    layout = _LAYOUT.get(topic.msgtype)
    if layout is None or len(topic) == 0:
        return None
    strings = [topic.frame_id] + [topic.data[c] for c in layout[0]]
    if any(np.unique(s).size != 1 for s in strings):
        return None
    names, formats, offsets = ["enc", "sec", "nsec"], ["V4", "<i4", "<u4"], [0, 4, 8]
    pos = 8                                          # offsets below are relative to the data, after 'enc'
    values = {}
    for k, s in enumerate(strings):
        text = str(s[0]).encode() + b"\x00"
        pos = _align(pos, 4)
        names += [f"len{k}", f"str{k}"]
        formats += ["<u4", f"S{len(text)}"]
        offsets += [4 + pos, 4 + pos + 4]
        values[f"len{k}"], values[f"str{k}"] = len(text), text
        pos += 4 + len(text)
    pos = _align(pos, 8)
    cols = [np.asarray(topic.data[c], np.float64).reshape(len(topic), -1) for c in layout[1]]
    doubles = np.concatenate(cols, axis=1)
    names.append("d")
    formats.append(("<f8", (doubles.shape[1],)))
    offsets.append(4 + pos)
    size = 4 + pos + 8 * doubles.shape[1]
    arr = np.zeros(len(topic), np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size}))
    arr["enc"] = np.void(CDR_LE)
    arr["sec"] = topic.stamp // 1_000_000_000
    arr["nsec"] = topic.stamp % 1_000_000_000
    for k, v in values.items():
        arr[k] = v
    arr["d"] = doubles
    raw = arr.tobytes()
    return [raw[i:i + size] for i in range(0, len(raw), size)]
