"""Bags for tests, written with rosbags: a writer with message builders (ROS 1 file or ROS 2
sqlite3 folder, mcap by rewriting), a closed-form motion to pose them, packet bags from synthetic
M3ED sweeps, and PointCloud2 bags in the layouts of real drivers (ouster_ros, velodyne, livox).
"""

from __future__ import annotations

import sqlite3
import struct
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from m3ed_eval.datasets.poses import invert_rigid, matrix_to_quaternion
from m3ed_eval.datasets.rosbag.io import type_definitions

PACKET_TOPIC = "/os_node/lidar_packets"
METADATA_TOPIC = "/os_node/metadata"


# ----------------------------------------------------------------------------- bag writing


def ros2_writer(path: Path) -> Writer2:
    """rosbags' ROS 2 sqlite3 writer at bag format 8, which every rosbags pyproject allows can
    write: 0.11 takes the format as a required keyword, 0.9 writes 8 and takes none."""
    try:
        return Writer2(path, version=8)
    except TypeError:
        return Writer2(path)


class Bag:
    """A rosbags writer (ROS 1 file or ROS 2 sqlite3 folder) with message builders."""

    def __init__(self, path: Path, version: str):
        self.path = path
        self.ros1 = version == "ros1"
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        for name in ("ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg"):
            self.store.register(get_types_from_msg("uint8[] buf", name))
        self.writer = Writer1(path) if self.ros1 else ros2_writer(path)
        self.conns = {}
        self.T = self.store.types

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, t_ns: int, msg, store=None) -> None:
        store = store or self.store
        ser = store.serialize_ros1 if self.ros1 else store.serialize_cdr
        self.write_raw(topic, msgtype, t_ns, bytes(ser(msg, msgtype)), store)

    def write_raw(self, topic: str, msgtype: str, t_ns: int, raw: bytes, store=None) -> None:
        """A serialised message; the topic's definition is `msgtype`'s in `store` (default ours)."""
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=store or self.store)
        self.writer.write(self.conns[topic], int(t_ns), raw)

    def redefined_store(self, msgtype: str, msgdef: str):
        """A store of ROS' standard types in which `msgtype` is defined by the .msg text `msgdef`."""
        store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        type_definitions(store).pop(msgtype, None)  # the name is ours to redefine
        store.types.pop(msgtype, None)
        store.register(get_types_from_msg(msgdef, msgtype))
        return store

    def time(self, t_us: float):
        sec, nanosec = divmod(int(round(t_us * 1000)), 10**9)
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def header(self, t_us: float, frame: str):
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=self.time(t_us), frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=self.time(t_us), frame_id=frame)

    def pose(self, M: np.ndarray, q_scale: float = 1.0):
        """M as a Pose; q_scale scales its quaternion (a writer's bug: 0 or 2 makes it off unit norm)."""
        q = matrix_to_quaternion(M[:3, :3]) * q_scale
        return self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            orientation=self.T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )

    def transform(self, M: np.ndarray, q_scale: float = 1.0):
        q = matrix_to_quaternion(M[:3, :3]) * q_scale
        return self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            rotation=self.T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )

    def odometry(self, topic, t_us, M, frame="world", child="os_sensor", q_scale=1.0):
        zero = self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = self.T["nav_msgs/msg/Odometry"](
            header=self.header(t_us, frame),
            child_frame_id=child,
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(M, q_scale), covariance=np.zeros(36)),
            twist=self.T["geometry_msgs/msg/TwistWithCovariance"](
                twist=self.T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
            ),
        )
        self.write(topic, "nav_msgs/msg/Odometry", t_us * 1000, msg)

    def pose_stamped(self, topic, t_us, M, frame="world"):
        msg = self.T["geometry_msgs/msg/PoseStamped"](header=self.header(t_us, frame), pose=self.pose(M))
        self.write(topic, "geometry_msgs/msg/PoseStamped", t_us * 1000, msg)

    def pose_cov_stamped(self, topic, t_us, M, frame="world"):
        msg = self.T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=self.header(t_us, frame),
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(M), covariance=np.zeros(36)),
        )
        self.write(topic, "geometry_msgs/msg/PoseWithCovarianceStamped", t_us * 1000, msg)

    def tf(self, topic, t_us, links, q_scale=1.0):
        """links: (parent, child, 4x4) stamped at t_us."""
        tfs = [
            self.T["geometry_msgs/msg/TransformStamped"](
                header=self.header(t_us, p), child_frame_id=c, transform=self.transform(M, q_scale)
            )
            for p, c, M in links
        ]
        self.write(topic, "tf2_msgs/msg/TFMessage", t_us * 1000, self.T["tf2_msgs/msg/TFMessage"](transforms=tfs))

    def string(self, topic, t_ns, text):
        self.write(topic, "std_msgs/msg/String", t_ns, self.T["std_msgs/msg/String"](data=text))

    def packet(self, topic, msgtype, t_ns, buf):
        self.write(topic, msgtype, t_ns, self.T[msgtype](buf=np.asarray(buf, dtype=np.uint8)))

    def cloud(
        self, topic, t_us, frame, points: np.ndarray, datatypes: dict, bigendian=False, bag_t_us=None, damage=None
    ):
        """points: a structured array (height, width) whose dtype carries offsets and itemsize;
        stamped t_us, received at bag_t_us (default t_us). damage: {"offsets": {field: offset}}
        moves fields, {"data_bytes": n} keeps the data's first n bytes (a message that contradicts
        its own layout)."""
        damage = damage or {}
        PointField = self.T["sensor_msgs/msg/PointField"]
        height, width = points.shape
        offsets = {n: points.dtype.fields[n][1] for n in points.dtype.names} | damage.get("offsets", {})
        fields = [PointField(name=n, offset=offsets[n], datatype=datatypes[n], count=1) for n in points.dtype.names]
        data = np.frombuffer(points.tobytes(), np.uint8)[: damage.get("data_bytes")]
        msg = self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t_us, frame), height=height, width=width, fields=fields, is_bigendian=bigendian,
            point_step=points.dtype.itemsize, row_step=points.dtype.itemsize * width, data=data, is_dense=False,
        )  # fmt: skip
        self.write(topic, "sensor_msgs/msg/PointCloud2", (t_us if bag_t_us is None else bag_t_us) * 1000, msg)


def declarations(store, msgtype: str) -> list[tuple[str, str]]:
    """(field name, .msg type text) of each field of `msgtype` in `store`, in order."""

    def text(desc) -> str:
        kind, arg = desc[0].name, desc[1]
        if kind == "BASE":
            return arg[0]
        if kind == "NAME":
            return arg.replace("/msg/", "/")
        return text(arg[0]) + ("[]" if kind == "SEQUENCE" else f"[{arg[1]}]")

    return [(name, text(desc)) for name, desc in type_definitions(store)[msgtype][1]]


def rewrite_with_fields(src: Path, dst: Path, topic: str, fields: list[tuple[str, str]]) -> Path:
    """Copy the bag `src` (a ROS 1 file or ROS 2 folder written by Bag) to `dst`, with `topic`
    declared by `fields` [(name, .msg type)] under its own type name: a field kept with its type
    keeps its values, a new or retyped one (a base type) holds "x" (string) or 0."""
    from rosbags.highlevel import AnyReader

    version = "ros1" if src.is_file() else "ros2"
    with AnyReader([src]) as reader, Bag(dst, version) as bag:
        msgtype = next(c.msgtype for c in reader.connections if c.topic == topic)
        original = dict(declarations(reader.typestore, msgtype))
        store = bag.redefined_store(msgtype, "\n".join(f"{t} {n}" for n, t in fields))
        for conn, t_ns, raw in reader.messages():
            if conn.topic != topic:
                bag.write_raw(conn.topic, conn.msgtype, t_ns, raw)
                continue
            msg = reader.deserialize(raw, msgtype)
            values = {n: getattr(msg, n) if original.get(n) == t else ("x" if t == "string" else 0) for n, t in fields}
            bag.write(topic, msgtype, t_ns, store.types[msgtype](**values), store=store)
    return dst


def strip_definitions(bag_dir: Path, *msgtypes: str) -> None:
    """Make a ROS 2 bag look like one recorded without the definitions of `msgtypes`."""
    db = next(bag_dir.glob("*.db3"))
    with sqlite3.connect(db) as con:
        for msgtype in msgtypes:
            con.execute("DELETE FROM message_definitions WHERE topic_type = ?", (msgtype,))


def _mcap_record(op: int, body: bytes) -> bytes:
    return struct.pack("<BQ", op, len(body)) + body


def _mcap_str(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def sqlite_bag_to_mcap(src: Path, dst: Path) -> Path:
    """Rewrite a ROS 2 sqlite3 bag as an mcap bag (rosbags 0.9 writes only sqlite3): one
    unchunked data section without summary, which MCAP readers scan record by record."""
    db = next(src.glob("*.db3"))
    with sqlite3.connect(db) as con:
        defs = dict(con.execute("SELECT topic_type, encoded_message_definition FROM message_definitions"))
        topics = con.execute("SELECT id, name, type FROM topics ORDER BY id").fetchall()
        messages = con.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id").fetchall()
    magic = b"\x89MCAP0\r\n"
    out = [magic, _mcap_record(0x01, _mcap_str("ros2") + _mcap_str("test"))]
    schema_ids: dict[str, int] = {}
    for topic_id, name, msgtype in topics:
        if msgtype not in schema_ids:
            schema_ids[msgtype] = len(schema_ids) + 1
            body = (
                struct.pack("<H", schema_ids[msgtype])
                + _mcap_str(msgtype)
                + _mcap_str("ros2msg")
                + _mcap_str(defs[msgtype])
            )
            out.append(_mcap_record(0x03, body))
        body = (
            struct.pack("<HH", topic_id, schema_ids[msgtype])
            + _mcap_str(name)
            + _mcap_str("cdr")
            + struct.pack("<I", 0)
        )
        out.append(_mcap_record(0x04, body))
    for seq, (topic_id, t_ns, data) in enumerate(messages):
        out.append(_mcap_record(0x05, struct.pack("<HIQQ", topic_id, seq, t_ns, t_ns) + bytes(data)))
    out.append(_mcap_record(0x0F, struct.pack("<I", 0)))
    out.append(_mcap_record(0x02, struct.pack("<QQI", 0, 0, 0)))
    out.append(magic)
    dst.mkdir()
    (dst / f"{dst.name}.mcap").write_bytes(b"".join(out))
    meta = (src / "metadata.yaml").read_text()
    meta = meta.replace("storage_identifier: sqlite3", "storage_identifier: mcap").replace(db.name, f"{dst.name}.mcap")
    (dst / "metadata.yaml").write_text(meta)
    return dst


def bag_path(tmp_path: Path, version: str, name: str = "bag") -> Path:
    return tmp_path / (f"{name}.bag" if version == "ros1" else name)


# ----------------------------------------------------------------------------- closed-form motion

# Float64 microseconds resolve 0.25 us at today's ROS epoch (1.7e15 us); the closed-form checks
# run at 1000 s so that time quantisation stays far below their 1e-8 m tolerance.
T0_US = 1_000_000_000.0
EPOCH_US = 1_700_000_000_000_000.0
VELOCITY = np.array([4.0, -1.5, 0.3])  # m/s
YAW_RATE = 0.8  # rad/s
TILT = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(0.2), -np.sin(0.2)], [0.0, np.sin(0.2), np.cos(0.2)]])


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def motion(t_us, t0_us=T0_US) -> np.ndarray:
    """T_world_body at t: constant velocity and constant yaw rate about a fixed axis, so that
    lerp + SLERP between any two samples reproduces it exactly."""
    t = np.atleast_1d(np.asarray(t_us, dtype=np.float64))
    out = np.zeros((t.size, 4, 4))
    out[:, 3, 3] = 1.0
    dt = (t - t0_us) * 1e-6
    for i, d in enumerate(dt):
        out[i, :3, :3] = rot_z(0.3 + YAW_RATE * d) @ TILT
        out[i, :3, 3] = np.array([10.0, 5.0, 1.0]) + VELOCITY * d
    return out


EXTRINSIC = np.eye(4)
EXTRINSIC[:3, :3] = rot_z(np.pi / 2) @ TILT.T
EXTRINSIC[:3, 3] = [0.2, -0.1, 0.9]


def pose_times(t_first_us, t_last_us, rate_hz=50.0):
    n = int(np.ceil((t_last_us - t_first_us) * 1e-6 * rate_hz)) + 1
    return t_first_us + np.arange(n) * (1e6 / rate_hz)


# ----------------------------------------------------------------------------- packet bags


def column_time_ns(packet: np.ndarray, profile: str) -> int:
    start = 0 if profile == "LEGACY" else 32  # RNG19 packets open with a 32-byte header
    return int(packet[start : start + 8].view("<u8")[0])


def write_packet_bag(path, version, seq, profile, msgtype, pose_kind, drop=(), ros_minus_sensor_us=0, replace=None):
    """The synthetic sweeps' packets (M3ED's trailing byte kept, as in M3ED's bags), the
    metadata string and the ground truth poses as Odometry or a TF link world -> os_sensor.
    Packets are received at their first column's time plus `ros_minus_sensor_us`, the offset
    of the ROS clock (bag times, pose stamps) from the sensor's clock. `drop` holds the
    (sweep, packet) pairs left out, `replace` maps (sweep, packet) to the bytes sent instead."""
    replace = replace or {}
    shift_ns = int(ros_minus_sensor_us) * 1000
    with Bag(path, version) as bag:
        first_ns = column_time_ns(seq["packets"][0, 0], profile)
        bag.string(METADATA_TOPIC, first_ns + shift_ns - 1000, seq["metadata"])
        for t_us, M in zip(seq["pose_ts"] + ros_minus_sensor_us, seq["pose_T"]):
            if pose_kind == "odometry":
                bag.odometry("/odom", t_us, M)
            else:
                bag.tf("/tf", t_us, [("world", "os_sensor", M)])
        for s, sweep in enumerate(seq["packets"]):
            t_ns = column_time_ns(sweep[0], profile) + shift_ns
            bag.packet("/os_node/imu_packets", msgtype, t_ns, np.arange(48, dtype=np.uint8))  # same type, not LiDAR
            for p, packet in enumerate(sweep):
                if (s, p) not in drop:
                    buf = replace.get((s, p), packet)
                    bag.packet(PACKET_TOPIC, msgtype, column_time_ns(packet, profile) + shift_ns, buf)
    return path


# ----------------------------------------------------------------------------- PointCloud2

FLOAT32, FLOAT64, UINT32, UINT16, UINT8 = 7, 8, 6, 4, 2
# Layouts of real drivers: field order, types, padding.
LAYOUTS = {
    "t": (  # ouster_ros: x y z (pad) intensity t reflectivity ring ambient range, 48 bytes
        {
            "names": ["x", "y", "z", "intensity", "t", "ring"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
            "offsets": [0, 4, 8, 16, 20, 26],
            "itemsize": 48,
        },
        {"x": FLOAT32, "y": FLOAT32, "z": FLOAT32, "intensity": FLOAT32, "t": UINT32, "ring": UINT16},
    ),
    "time": (  # velodyne: x y z intensity ring time, 22 bytes packed
        {
            "names": ["x", "y", "z", "intensity", "ring", "time"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
            "offsets": [0, 4, 8, 12, 16, 18],
            "itemsize": 22,
        },
        {"x": FLOAT32, "y": FLOAT32, "z": FLOAT32, "intensity": FLOAT32, "ring": UINT16, "time": FLOAT32},
    ),
    "timestamp": (  # time first, float64 coordinates
        {
            "names": ["timestamp", "x", "y", "z", "intensity"],
            "formats": ["<f8", "<f8", "<f8", "<f8", "u1"],
            "offsets": [0, 8, 16, 24, 32],
            "itemsize": 40,
        },
        {"timestamp": FLOAT64, "x": FLOAT64, "y": FLOAT64, "z": FLOAT64, "intensity": UINT8},
    ),
    "timestamp_ns": (  # livox_ros_driver2: float64 absolute nanoseconds
        {
            "names": ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
            "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "<f8"],
            "offsets": [0, 4, 8, 12, 16, 17, 18],
            "itemsize": 26,
        },
        {
            "x": FLOAT32,
            "y": FLOAT32,
            "z": FLOAT32,
            "intensity": FLOAT32,
            "tag": UINT8,
            "line": UINT8,
            "timestamp": FLOAT64,
        },
    ),
    "header": (
        {"names": ["z", "y", "x"], "formats": ["<f4", "<f4", "<f4"], "offsets": [8, 4, 0], "itemsize": 16},
        {"x": FLOAT32, "y": FLOAT32, "z": FLOAT32},
    ),
}


def make_cloud(convention, header_us, height, width, rng, per_pixel=False, t0_us=T0_US):
    """A structured cloud seen from `motion` (the sensor), its valid mask, and each valid point's
    world position and time (row-major), computed from the stored (rounded) values."""
    dtype = np.dtype(LAYOUTS[convention][0])
    cloud = np.zeros((height, width), dtype)
    col = np.broadcast_to(np.arange(width), (height, width))
    offset_us = col * (100_000.0 / width)
    if per_pixel:
        offset_us = offset_us + np.arange(height)[:, None] * 900.0
    if convention == "t":
        cloud["t"] = np.rint(offset_us * 1000).astype(np.uint32)
        t_us = header_us + cloud["t"].astype(np.float64) * 1e-3
    elif convention == "time":
        cloud["time"] = (offset_us * 1e-6).astype(np.float32)
        t_us = header_us + cloud["time"].astype(np.float64) * 1e6
    elif convention == "timestamp":
        cloud["timestamp"] = (header_us + offset_us) * 1e-6
        t_us = cloud["timestamp"] * 1e6
    elif convention == "timestamp_ns":
        cloud["timestamp"] = np.rint((header_us + offset_us) * 1e3)
        t_us = cloud["timestamp"] * 1e-3
    else:
        t_us = np.full((height, width), header_us)
    world = rng.uniform([-30, -30, -2], [30, 30, 8], size=(height, width, 3))
    T = motion(t_us.reshape(-1), t0_us).reshape(height, width, 4, 4)
    Tinv = invert_rigid(T)
    sensor = np.einsum("hwij,hwj->hwi", Tinv[..., :3, :3], world) + Tinv[..., :3, 3]
    for k, n in enumerate("xyz"):
        cloud[n] = sensor[..., k]
    stored = np.stack([cloud[n].astype(np.float64) for n in "xyz"], axis=-1)
    truth = np.einsum("hwij,hwj->hwi", T[..., :3, :3], stored) + T[..., :3, 3]
    valid = np.ones((height, width), bool)
    valid.flat[rng.choice(valid.size, size=valid.size // 10, replace=False)] = False
    bad = ~valid
    for n in "xyz":
        cloud[n][bad] = np.nan
    zero = np.argwhere(valid)[:3]  # Ouster writes no-return pixels as (0, 0, 0)
    for r, c in zero:
        for n in "xyz":
            cloud[n][r, c] = 0.0
        valid[r, c] = False
    return cloud, valid, truth[valid], t_us[valid]


def write_cloud_bag(path, version, convention, shape, n_clouds=3, pose="pose_stamped", per_pixel=False, t0_us=T0_US):
    rng = np.random.default_rng(7)
    headers = t0_us + 100_000.0 * np.arange(n_clouds)
    truths = []
    with Bag(path, version) as bag:
        for t_us in pose_times(headers[0] - 50_000, headers[-1] + 200_000):
            M = motion(t_us, t0_us)[0]
            if pose == "pose_stamped":
                bag.pose_stamped("/pose", t_us, M)
            elif pose == "odometry_base":
                bag.odometry("/odom", t_us, M @ invert_rigid(EXTRINSIC), child="base_link")
            elif pose == "pose_cov_base":
                bag.pose_cov_stamped("/amcl_pose", t_us, M @ invert_rigid(EXTRINSIC))
            elif pose == "tf_chain":
                bag.tf("/tf", t_us, [("odom", "base_link", M @ invert_rigid(EXTRINSIC))])
        if pose == "tf_chain":
            bag.tf("/tf_static", headers[0] - 60_000, [("base_link", "os_sensor", EXTRINSIC)])
        for h_us in headers:
            cloud, valid, truth, t_us = make_cloud(convention, h_us, *shape, rng, per_pixel=per_pixel, t0_us=t0_us)
            bag.cloud("/points", h_us, "os_sensor", cloud, LAYOUTS[convention][1])
            truths.append((valid, truth, t_us))
    return path, truths
