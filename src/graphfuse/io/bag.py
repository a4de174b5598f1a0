"""Bag I/O: any ROS 1 `.bag` or rosbag2 (sqlite3 or MCAP) into a Recording; a Recording out as rosbag2 MCAP.

Reading keeps every message in bag order per topic; what it cannot use (unsupported types, undecodable
messages) is listed in `Recording.unused`, never dropped silently. Writing stages the bag in a temporary
folder and renames it into place, with graphfuse's metadata (scenario, seed, faults) in the rosbag2
metadata's `custom_data` under the key "graphfuse" (JSON).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from graphfuse.atomic import atomic_path
from graphfuse.errors import GraphfuseError
from graphfuse.io.cdr import encode_topic
from graphfuse.io.messages import ROWS, MessageBuilder
from graphfuse.recording import Recording

METADATA_KEY = "graphfuse"


def _typestore():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_HUMBLE)


def resolve_bag_path(path: str | Path) -> Path:
    """The path rosbags opens: a ROS 1 .bag file or a rosbag2 folder (a .mcap/.db3 inside one is accepted)."""
    p = Path(path)
    if not p.exists():
        raise GraphfuseError(f"{p}: no such bag (file or rosbag2 folder)")
    if p.is_dir():
        if not (p / "metadata.yaml").exists():
            raise GraphfuseError(f"{p}: a folder without metadata.yaml is not a rosbag2 bag")
        return p
    if p.suffix in (".mcap", ".db3"):
        if (p.parent / "metadata.yaml").exists():
            return p.parent
        if p.suffix == ".mcap":
            return p                    # a single MCAP file (Foxglove's, or `estimate -o x.mcap`)
        raise GraphfuseError(f"{p}: a bare .db3 file without its rosbag2 metadata.yaml is not supported; "
                             f"give the rosbag2 folder")
    return p


def _read_custom_metadata(bagdir: Path) -> dict:
    meta = bagdir / "metadata.yaml"
    if not bagdir.is_dir() or not meta.exists():
        return {}
    from ruamel.yaml import YAML
    try:
        doc = YAML(typ="safe").load(meta.read_text())
        custom = (doc or {}).get("rosbag2_bagfile_information", {}).get("custom_data") or {}
        return json.loads(custom[METADATA_KEY]) if METADATA_KEY in custom else {}
    except Exception as e:  # a bad custom_data entry must not hide the messages
        raise GraphfuseError(f"{meta}: custom_data '{METADATA_KEY}' is not valid JSON metadata ({e})") from None


def read_bag(path: str | Path, progress=None) -> Recording:
    """Read a bag into a Recording. `progress(done, total)` is called now and then when given."""
    from rosbags.highlevel import AnyReader

    bag = resolve_bag_path(path)
    try:
        reader = AnyReader([bag])
        reader.open()
    except Exception as e:
        raise GraphfuseError(f"{path}: cannot open bag (corrupt, truncated or not a bag): {type(e).__name__}: {e}") from None
    recording = Recording(metadata=_read_custom_metadata(bag))
    recording.metadata.setdefault("source", str(path))
    try:
        with _closing(reader):
            rows: dict[str, object] = {}
            counts: dict[str, int] = {}
            failed: dict[str, tuple[int, str]] = {}
            types = {}
            for c in reader.connections:
                types[c.topic] = c.msgtype
                if c.msgtype in ROWS and c.topic not in rows:
                    rows[c.topic] = ROWS[c.msgtype]()
            total = sum(c.msgcount for c in reader.connections) or 1
            done = 0
            for conn, t_ns, raw in reader.messages():
                done += 1
                if progress and done % 5000 == 0:
                    progress(done, total)
                topic = conn.topic
                acc = rows.get(topic)
                if acc is None or conn.msgtype != types[topic]:
                    counts[f"{topic} ({conn.msgtype})"] = counts.get(f"{topic} ({conn.msgtype})", 0) + 1
                    continue
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                    acc.add(msg, t_ns, counts.get(topic, 0))
                except Exception as e:
                    n, first = failed.get(topic, (0, f"{type(e).__name__}: {e}"))
                    failed[topic] = (n + 1, first)
                counts[topic] = counts.get(topic, 0) + 1
    except GraphfuseError:
        raise
    except Exception as e:
        raise GraphfuseError(f"{path}: bag is corrupt or truncated: {type(e).__name__}: {e}") from None
    for topic, acc in rows.items():
        recording.topics[topic] = acc.topic(topic, types[topic])
    for key, n in sorted(counts.items()):
        if key not in rows:
            recording.unused.append(f"{key}: {n} messages of an unsupported type")
    for topic, (n, first) in sorted(failed.items()):
        recording.unused.append(f"{topic}: {n} messages could not be decoded (first: {first})")
    return recording


class _closing:
    def __init__(self, reader):
        self.reader = reader

    def __enter__(self):
        return self.reader

    def __exit__(self, *exc):
        self.reader.close()


def write_bag(recording: Recording, path: str | Path, progress=None, single_file: bool = False,
              compress: bool = False) -> Path:
    """Write every topic of `recording` as ROS 2 does, replaced atomically: a rosbag2 folder `path` holding
    `<name>_0.mcap` and metadata.yaml (`ros2 bag record -o x` writes x/x_0.mcap; a trailing .mcap is not repeated
    inside), or with `single_file` the one MCAP file `path` (Foxglove opens it directly; graphfuse's own
    metadata, kept in metadata.yaml, is not in it). `compress` writes zstd-compressed MCAP chunks
    (`ros2 bag record --storage-preset-profile zstd_fast` does the same; every MCAP reader decodes them)."""
    target = Path(path)
    if single_file:
        with atomic_path(target) as staged:
            folder = _write_bag_folder(recording, staged.with_name(staged.name + ".bag"), progress, compress)
            os.replace(next(folder.glob("*.mcap")), staged)
        return target
    with atomic_path(target) as staged:
        _write_bag_folder(recording, staged, progress, compress)
    return target


def _write_bag_folder(recording: Recording, staged: Path, progress=None, compress: bool = False) -> Path:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    ts = _typestore()
    builder = MessageBuilder(ts)
    names = [n for n in recording.topics if len(recording.topics[n]) or recording.topics[n].msgtype]
    for n in names:
        if recording.topics[n].msgtype not in ROWS:
            raise GraphfuseError(f"cannot write topic {n}: unsupported type {recording.topics[n].msgtype}")
    writer = Writer(staged, version=9, storage_plugin=StoragePlugin.MCAP)
    if compress:
        writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    if recording.metadata:
        writer.set_custom_data(METADATA_KEY, json.dumps(recording.metadata, sort_keys=True, default=str))
    writer.open()
    conns = {}
    for n in names:
        topic = recording.topics[n]
        qos = _latched_qos() if n in ("/tf_static", "/map") else ()   # both latched in ROS 2
        conns[n] = writer.add_connection(n, topic.msgtype, typestore=ts, offered_qos_profiles=qos)
    # Encode each topic (vectorised where the layout is fixed), then write in receive-time order
    # (stable: topic order, then row order) so the bag is in log order.
    recv, order_k, payload = [], [], []
    for k, n in enumerate(names):
        topic = recording.topics[n]
        fast = encode_topic(topic)
        if fast is not None:
            recv.append(topic.recv)
            payload.append(fast)
        else:
            pairs = list(builder.messages(topic))
            recv.append(np.array([p[0] for p in pairs], np.int64))
            payload.append([ts.serialize_cdr(p[1], topic.msgtype) for p in pairs])
        order_k.append(np.full(len(payload[-1]), k))
    recv_all = np.concatenate(recv) if recv else np.zeros(0, np.int64)
    k_all = np.concatenate(order_k) if order_k else np.zeros(0, np.int64)
    j_all = np.concatenate([np.arange(len(p)) for p in payload]) if payload else np.zeros(0, np.int64)
    total = max(len(recv_all), 1)
    for done, i in enumerate(np.lexsort((j_all, k_all, recv_all)), 1):
        k = int(k_all[i])
        writer.write(conns[names[k]], int(recv_all[i]), payload[k][j_all[i]])
        if progress and done % 5000 == 0:
            progress(done, total)
    writer.close()
    _ros2_file_name(staged)
    return staged


def _ros2_file_name(folder: Path) -> None:
    """rosbags names the file <folder>.mcap; ROS 2 names it <name>_0.mcap (the name without a .mcap suffix)."""
    written = folder / f"{folder.name}.mcap"
    name = folder.name[:-len(".mcap")] if folder.name.endswith(".mcap") else folder.name
    wanted = folder / f"{name}_0.mcap"
    if not written.is_file() or written == wanted:
        return
    os.replace(written, wanted)
    meta = folder / "metadata.yaml"
    text = meta.read_text()
    meta.write_text(text.replace(f"- {written.name}\n", f"- {wanted.name}\n")
                    .replace(f"path: {written.name}\n", f"path: {wanted.name}\n"))


def _latched_qos():
    """/tf_static is transient-local (latched) in ROS 2; late joiners such as `ros2 bag play` need it."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
    never = QosTime(sec=0, nsec=0)
    return [Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
                durability=QosDurability.TRANSIENT_LOCAL, deadline=never, lifespan=never,
                liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=never,
                avoid_ros_namespace_conventions=False)]
