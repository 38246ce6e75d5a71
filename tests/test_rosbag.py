"""ROS bag input: packet bags against the HDF5 path, PointCloud2 time conventions, pose sources,
TF chains, `convert`, and bad input through the CLI. Every bag is written here with rosbags."""
from __future__ import annotations

import sqlite3
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from m3ed_eval.cli import main
from m3ed_eval.datasets import open_dataset
from m3ed_eval.datasets.m3ed import M3EDDataset, read_pose_table
from m3ed_eval.datasets.poses import invert_rigid, matrix_to_quaternion
from m3ed_eval.datasets.rosbag import RosbagDataset
from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.errors import InputError

PACKET_TOPIC = "/os_node/lidar_packets"
METADATA_TOPIC = "/os_node/metadata"


# ----------------------------------------------------------------------------- bag writing


class Bag:
    """A rosbags writer (ROS 1 file or ROS 2 sqlite3 folder) with message builders."""

    def __init__(self, path: Path, version: str):
        self.path = path
        self.ros1 = version == "ros1"
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        for name in ("ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg"):
            self.store.register(get_types_from_msg("uint8[] buf", name))
        self.writer = Writer1(path) if self.ros1 else Writer2(path)
        self.conns = {}
        self.T = self.store.types

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, t_ns: int, msg) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        ser = self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr
        self.writer.write(self.conns[topic], int(t_ns), bytes(ser(msg, msgtype)))

    def time(self, t_us: float):
        sec, nanosec = divmod(int(round(t_us * 1000)), 10**9)
        return self.T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)

    def header(self, t_us: float, frame: str):
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=self.time(t_us), frame_id=frame)
        return self.T["std_msgs/msg/Header"](stamp=self.time(t_us), frame_id=frame)

    def pose(self, M: np.ndarray):
        q = matrix_to_quaternion(M[:3, :3])
        return self.T["geometry_msgs/msg/Pose"](
            position=self.T["geometry_msgs/msg/Point"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            orientation=self.T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )

    def transform(self, M: np.ndarray):
        q = matrix_to_quaternion(M[:3, :3])
        return self.T["geometry_msgs/msg/Transform"](
            translation=self.T["geometry_msgs/msg/Vector3"](x=M[0, 3], y=M[1, 3], z=M[2, 3]),
            rotation=self.T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
        )

    def odometry(self, topic, t_us, M, frame="world", child="os_sensor"):
        zero = self.T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        msg = self.T["nav_msgs/msg/Odometry"](
            header=self.header(t_us, frame),
            child_frame_id=child,
            pose=self.T["geometry_msgs/msg/PoseWithCovariance"](pose=self.pose(M), covariance=np.zeros(36)),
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

    def tf(self, topic, t_us, links):
        """links: (parent, child, 4x4) stamped at t_us."""
        tfs = [
            self.T["geometry_msgs/msg/TransformStamped"](header=self.header(t_us, p), child_frame_id=c, transform=self.transform(M))
            for p, c, M in links
        ]
        self.write(topic, "tf2_msgs/msg/TFMessage", t_us * 1000, self.T["tf2_msgs/msg/TFMessage"](transforms=tfs))

    def string(self, topic, t_ns, text):
        self.write(topic, "std_msgs/msg/String", t_ns, self.T["std_msgs/msg/String"](data=text))

    def packet(self, topic, msgtype, t_ns, buf):
        self.write(topic, msgtype, t_ns, self.T[msgtype](buf=np.asarray(buf, dtype=np.uint8)))

    def cloud(self, topic, t_us, frame, points: np.ndarray, datatypes: dict, bigendian=False):
        """points: a structured array (height, width) whose dtype carries offsets and itemsize."""
        PointField = self.T["sensor_msgs/msg/PointField"]
        height, width = points.shape
        fields = [
            PointField(name=n, offset=points.dtype.fields[n][1], datatype=datatypes[n], count=1)
            for n in points.dtype.names
        ]
        msg = self.T["sensor_msgs/msg/PointCloud2"](
            header=self.header(t_us, frame), height=height, width=width, fields=fields, is_bigendian=bigendian,
            point_step=points.dtype.itemsize, row_step=points.dtype.itemsize * width,
            data=np.frombuffer(points.tobytes(), np.uint8), is_dense=False,
        )  # fmt: skip
        self.write(topic, "sensor_msgs/msg/PointCloud2", t_us * 1000, msg)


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
            body = struct.pack("<H", schema_ids[msgtype]) + _mcap_str(msgtype) + _mcap_str("ros2msg") + _mcap_str(defs[msgtype])
            out.append(_mcap_record(0x03, body))
        body = struct.pack("<HH", topic_id, schema_ids[msgtype]) + _mcap_str(name) + _mcap_str("cdr") + struct.pack("<I", 0)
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


@pytest.fixture(scope="module")
def synth_seqs(tmp_path_factory):
    out = {}
    for profile in ("LEGACY", "RNG19_RFL8_SIG16_NIR16"):
        root = tmp_path_factory.mktemp(profile.lower()[:6])
        data, poses = synthesize(root / "seq", scans=4, mode="512x10", beams=16, profile=profile, seed=3)
        with h5py.File(data, "r") as f:
            packets = f["/ouster/data"][()]
            meta = f["/ouster/metadata"][()]
            meta = meta.decode() if isinstance(meta, bytes) else str(meta)
        with h5py.File(poses, "r") as f:
            ts_us, T = f["ts"][()], invert_rigid(f["Ln_T_L0"][()])
        out[profile] = dict(data=data, poses=poses, packets=packets, metadata=meta, pose_ts=ts_us, pose_T=T)
    return out


def column_time_ns(packet: np.ndarray, profile: str) -> int:
    start = 0 if profile == "LEGACY" else 32  # RNG19 packets open with a 32-byte header
    return int(packet[start : start + 8].view("<u8")[0])


def write_packet_bag(path, version, seq, profile, msgtype, pose_kind, drop=(), ros_minus_sensor_us=0):
    """The synthetic sweeps' packets (M3ED's trailing byte kept, as in M3ED's bags), the
    metadata string and the ground truth poses as Odometry or a TF link world -> os_sensor.
    Packets are received at their first column's time plus `ros_minus_sensor_us`, the offset
    of the ROS clock (bag times, pose stamps) from the sensor's clock."""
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
                    bag.packet(PACKET_TOPIC, msgtype, column_time_ns(packet, profile) + shift_ns, packet)
    return path


def assert_same_scans(got, want, atol=1e-9):
    assert [s.index for s in got] == [s.index for s in want]
    for a, b in zip(got, want):
        assert (a.ts_start_us, a.ts_end_us) == (b.ts_start_us, b.ts_end_us)
        np.testing.assert_array_equal(a.column_ts_us, b.column_ts_us)
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.range_m, b.range_m)
        np.testing.assert_allclose(a.points_world(), b.points_world(), rtol=0, atol=atol)
        np.testing.assert_allclose(a.column_poses, b.column_poses, rtol=0, atol=atol)


@pytest.mark.parametrize(
    "version, profile, msgtype, pose_kind, strip",
    [
        ("ros1", "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", False),
        ("ros2", "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", True),
        ("ros2", "RNG19_RFL8_SIG16_NIR16", "ouster_sensor_msgs/msg/PacketMsg", "tf", True),
    ],
)
def test_packet_bag_matches_hdf5(tmp_path, synth_seqs, version, profile, msgtype, pose_kind, strip):
    seq = synth_seqs[profile]
    path = write_packet_bag(bag_path(tmp_path, version), version, seq, profile, msgtype, pose_kind)
    if strip:  # the metadata String keeps its definition: rosbags then reads none of the defaults
        strip_definitions(path, msgtype, "nav_msgs/msg/Odometry" if pose_kind == "odometry" else "tf2_msgs/msg/TFMessage")
    ds = open_dataset(path)
    assert isinstance(ds, RosbagDataset)
    want = list(M3EDDataset(seq["data"]))
    assert len(ds) == len(want) == 4
    assert ds.info.profile == profile and ds.info.w == 512 and ds.info.h == 16
    got = list(ds)
    assert ds.skipped == {}
    assert_same_scans(got, want)
    d = ds.describe()
    assert d["lidar_topic"].startswith(PACKET_TOPIC) and d["sweeps"] == 4
    assert set(d["topics"]) == {PACKET_TOPIC, METADATA_TOPIC, "/os_node/imu_packets", "/odom" if pose_kind == "odometry" else "/tf"}


def test_packet_bag_mcap_storage(tmp_path, synth_seqs):
    seq = synth_seqs["LEGACY"]
    src = write_packet_bag(tmp_path / "sq", "ros2", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    path = sqlite_bag_to_mcap(src, tmp_path / "mc")
    ds = RosbagDataset(path)
    assert ds.format == "ROS 2 bag (mcap)"
    assert_same_scans(list(ds), list(M3EDDataset(seq["data"])))
    assert len(list(RosbagDataset(path / "mc.mcap"))) == 4  # the storage file names its folder


def test_packet_bag_incomplete_sweeps_and_selection(tmp_path, synth_seqs):
    seq = synth_seqs["LEGACY"]
    # The bag starts mid-sweep 0 (its first 3 packets missing) and loses one packet of sweep 2.
    drop = {(0, 0), (0, 1), (0, 2), (2, 17)}
    path = write_packet_bag(tmp_path / "gaps.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", drop)
    ds = RosbagDataset(path)
    got = list(ds)
    want = [s for s in M3EDDataset(seq["data"]) if s.index in (1, 3)]
    assert ds.skipped == {"incomplete_sweep": 2}
    assert_same_scans(got, want)
    sub = RosbagDataset(path, start=1, step=2)
    assert len(sub) == 2
    assert [s.index for s in sub] == [1, 3]
    no_deskew = list(RosbagDataset(path, deskew=False, start=1, stop=2))
    ref = [s for s in M3EDDataset(seq["data"], deskew=False) if s.index == 1]
    assert_same_scans(no_deskew, ref)


def test_packet_bag_sensor_clock_not_on_ros_time(tmp_path, synth_seqs):
    """A sensor counting from power-on: column times keep their spacing, moved to the receive
    time of each sweep's first packet, so they land on the ROS clock of the poses."""
    seq = synth_seqs["LEGACY"]
    shift_us = 1_600_000_000_000_000
    path = write_packet_bag(tmp_path / "boot.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry",
                            ros_minus_sensor_us=shift_us)  # fmt: skip
    ds = RosbagDataset(path)
    got = list(ds)
    want = list(M3EDDataset(seq["data"]))
    assert len(got) == len(want) == 4 and ds.skipped == {}
    assert ds.clock.startswith("bag receive time")
    for a, b in zip(got, want):
        np.testing.assert_allclose(a.column_ts_us - shift_us, b.column_ts_us, rtol=0, atol=0.5)
        assert abs(a.ts_start_us - shift_us - b.ts_start_us) <= 1
        # 0.25 us time quantisation at ROS epoch times, at a few m/s: well under 1e-5 m.
        np.testing.assert_allclose(a.points_world(), b.points_world(), rtol=0, atol=1e-5)


def test_packet_bag_with_metadata_file_and_pose_file(tmp_path, synth_seqs):
    seq = synth_seqs["LEGACY"]
    path = tmp_path / "bare.bag"
    with Bag(path, "ros1") as bag:
        for sweep in seq["packets"]:
            for packet in sweep:
                bag.packet("/ouster/packets", "ouster_ros/msg/PacketMsg", column_time_ns(packet, "LEGACY"), packet)
    with pytest.raises(InputError, match="needs the sensor metadata"):
        RosbagDataset(path)
    meta = tmp_path / "meta.json"
    meta.write_text(seq["metadata"])
    ds = RosbagDataset(path, metadata_path=meta, pose_path=seq["poses"])
    assert_same_scans(list(ds), list(M3EDDataset(seq["data"])))
    assert meta in ds.input_files() and Path(seq["poses"]) in ds.input_files()


def test_convert_round_trip(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    path = write_packet_bag(tmp_path / "drive.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    prefix = tmp_path / "out" / "drive"
    with pytest.raises(SystemExit) as exc:
        main(["-q", "convert", str(path), str(prefix)])
    assert exc.value.code == 0, capsys.readouterr().err
    data, poses = Path(f"{prefix}_data.h5"), Path(f"{prefix}_pose_gt.h5")
    # Byte for byte the synthetic M3ED file's packets and sweep times.
    with h5py.File(data, "r") as f, h5py.File(seq["data"], "r") as g:
        np.testing.assert_array_equal(f["/ouster/data"][()], g["/ouster/data"][()])
        np.testing.assert_array_equal(f["/ouster/ts_start"][()], g["/ouster/ts_start"][()])
        np.testing.assert_array_equal(f["/ouster/ts_end"][()], g["/ouster/ts_end"][()])
    with h5py.File(poses, "r") as f:
        assert f["Ln_T_L0"].shape == (len(seq["pose_ts"]), 4, 4)
        np.testing.assert_array_equal(f["ts"][()], seq["pose_ts"])
    # The converted world is the sensor frame at the first sweep's start.
    first_start = float(M3EDDataset(seq["data"]).ts_start_us[0])
    T_world_L0 = read_pose_table(seq["poses"]).interpolate([first_start])[0]
    np.testing.assert_allclose(read_pose_table(poses).interpolate([first_start])[0], np.eye(4), atol=1e-12)
    converted = list(M3EDDataset(data))
    from_bag = list(RosbagDataset(path))
    assert [s.index for s in converted] == [s.index for s in from_bag] == [0, 1, 2, 3]
    for a, b in zip(converted, from_bag):
        np.testing.assert_array_equal(a.column_ts_us, b.column_ts_us)
        pts = a.points_world() @ T_world_L0[:3, :3].T + T_world_L0[:3, 3]
        np.testing.assert_allclose(pts, b.points_world(), rtol=0, atol=1e-8)


# ----------------------------------------------------------------------------- PointCloud2

FLOAT32, FLOAT64, UINT32, UINT16, UINT8 = 7, 8, 6, 4, 2
# Layouts of real drivers: field order, types, padding.
LAYOUTS = {
    "t": (  # ouster_ros: x y z (pad) intensity t reflectivity ring ambient range, 48 bytes
        {"names": ["x", "y", "z", "intensity", "t", "ring"], "formats": ["<f4", "<f4", "<f4", "<f4", "<u4", "<u2"],
         "offsets": [0, 4, 8, 16, 20, 26], "itemsize": 48},
        {"x": FLOAT32, "y": FLOAT32, "z": FLOAT32, "intensity": FLOAT32, "t": UINT32, "ring": UINT16},
    ),
    "time": (  # velodyne: x y z intensity ring time, 22 bytes packed
        {"names": ["x", "y", "z", "intensity", "ring", "time"], "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
         "offsets": [0, 4, 8, 12, 16, 18], "itemsize": 22},
        {"x": FLOAT32, "y": FLOAT32, "z": FLOAT32, "intensity": FLOAT32, "ring": UINT16, "time": FLOAT32},
    ),
    "timestamp": (  # time first, float64 coordinates
        {"names": ["timestamp", "x", "y", "z", "intensity"], "formats": ["<f8", "<f8", "<f8", "<f8", "u1"],
         "offsets": [0, 8, 16, 24, 32], "itemsize": 40},
        {"timestamp": FLOAT64, "x": FLOAT64, "y": FLOAT64, "z": FLOAT64, "intensity": UINT8},
    ),
    "timestamp_ns": (  # livox_ros_driver2: float64 absolute nanoseconds
        {"names": ["x", "y", "z", "intensity", "tag", "line", "timestamp"],
         "formats": ["<f4", "<f4", "<f4", "<f4", "u1", "u1", "<f8"], "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 26},
        {"x": FLOAT32, "y": FLOAT32, "z": FLOAT32, "intensity": FLOAT32, "tag": UINT8, "line": UINT8, "timestamp": FLOAT64},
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


@pytest.mark.parametrize("convention", ["t", "time", "timestamp", "timestamp_ns", "header"])
@pytest.mark.parametrize("shape", [(4, 64), (1, 300)], ids=["organised", "unorganised"])
def test_pointcloud2_time_conventions(tmp_path, convention, shape):
    version = "ros2" if convention in ("t", "timestamp") else "ros1"
    path, truths = write_cloud_bag(bag_path(tmp_path, version), version, convention, shape)
    ds = RosbagDataset(path)
    assert ds.info is None and len(ds) == 3
    scans = list(ds)
    assert ds.skipped == {} and [s.index for s in scans] == [0, 1, 2]
    for scan, (valid, truth, t_us) in zip(scans, truths):
        assert scan.extra["time_field"] == convention.split("_")[0]
        if shape[0] > 1:
            assert scan.shape == shape
            np.testing.assert_array_equal(scan.valid, valid)
        else:
            assert scan.shape == (1, int(valid.sum()))  # NaN and zero points dropped
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=1e-8)
        cols = np.nonzero(scan.valid)[1]
        np.testing.assert_allclose(scan.column_ts_us[cols], t_us, rtol=0, atol=1e-3)
        np.testing.assert_allclose(scan.range_m[scan.valid], np.linalg.norm(scan.xyz[scan.valid], axis=-1), rtol=1e-12)
        # Noise moves a point along its ray: half the range is half the vector.
        half = scan.with_ranges(scan.range_m * 0.5)
        np.testing.assert_allclose(half.xyz[scan.valid], scan.xyz[scan.valid] * 0.5, rtol=1e-12)


@pytest.mark.parametrize("convention", ["t", "timestamp", "timestamp_ns"])
def test_pointcloud2_at_ros_epoch_times(tmp_path, convention):
    """At real ROS stamps, times quantise to 0.25 us: points stay within 2e-5 m of the truth."""
    path, truths = write_cloud_bag(tmp_path / "epoch.bag", "ros1", convention, (1, 300), t0_us=EPOCH_US)
    scans = list(RosbagDataset(path))
    assert len(scans) == 3
    for scan, (_, truth, _) in zip(scans, truths):
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=2e-5)


def test_pointcloud2_per_pixel_times_keep_each_point_time(tmp_path):
    path, truths = write_cloud_bag(tmp_path / "stagger.bag", "ros1", "t", (4, 64), per_pixel=True)
    scans = list(RosbagDataset(path))
    for scan, (valid, truth, _) in zip(scans, truths):
        assert scan.shape == (1, int(valid.sum())) and not scan.extra["organised"]
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=1e-8)


def test_pointcloud2_no_deskew_uses_end_pose(tmp_path):
    path, truths = write_cloud_bag(tmp_path / "nd.bag", "ros1", "t", (1, 200))
    for scan, (_, _, t_us) in zip(RosbagDataset(path, deskew=False), truths):
        expected = motion(np.ceil(t_us.max()))[0]
        np.testing.assert_allclose(scan.column_poses, np.broadcast_to(expected, scan.column_poses.shape), atol=1e-9)


# ----------------------------------------------------------------------------- pose sources


@pytest.mark.parametrize("source", ["tf_chain", "odometry_base", "pose_cov_base"])
def test_chain_with_static_extrinsic_matches_closed_form(tmp_path, source):
    path, truths = write_cloud_bag(tmp_path / source, "ros2", "t", (1, 150), pose=source)
    extrinsic = None
    if source == "odometry_base":
        extrinsic = tmp_path / "extrinsic.txt"
        np.savetxt(extrinsic, EXTRINSIC)
    elif source == "pose_cov_base":
        extrinsic = tmp_path / "extrinsic.npy"
        np.save(extrinsic, EXTRINSIC)
    ds = RosbagDataset(path, extrinsic=extrinsic)
    if source == "tf_chain":
        assert ds.world_frame == "odom"  # the root of os_sensor's tree
        assert "odom -> os_sensor" in ds.pose_source
    scans = list(ds)
    assert len(scans) == 3
    for scan, (_, truth, t_us) in zip(scans, truths):
        np.testing.assert_allclose(scan.column_poses, motion(t_us), rtol=0, atol=1e-9)
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=1e-8)


def test_bad_extrinsic(tmp_path):
    path, _ = write_cloud_bag(tmp_path / "e.bag", "ros1", "t", (1, 20), n_clouds=1)
    bad = tmp_path / "e.txt"
    bad.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match="expected 16 numbers"):
        RosbagDataset(path, extrinsic=bad)
    with pytest.raises(InputError, match="not a rigid transform"):
        RosbagDataset(path, extrinsic=np.diag([2.0, 1.0, 1.0, 1.0]))


def test_tf_two_dynamic_links_and_named_world(tmp_path):
    """map -> odom (dynamic, 7 Hz, a fixed offset), odom -> base_link (dynamic, 50 Hz, moving),
    base_link -> os_sensor (static); a decoy frame hangs off map."""
    rng = np.random.default_rng(1)
    map_T_odom = np.eye(4)
    map_T_odom[:3, :3] = rot_z(-0.7)
    map_T_odom[:3, 3] = [100.0, -20.0, 3.0]
    header = T0_US
    path = tmp_path / "chain"
    with Bag(path, "ros2") as bag:
        for t_us in pose_times(header - 300_000, header + 400_000, 7.0):
            bag.tf("/tf", t_us, [("map", "odom", map_T_odom), ("map", "decoy", np.eye(4))])
        for t_us in pose_times(header - 100_000, header + 300_000, 50.0):
            bag.tf("/tf", t_us, [("odom", "base_link", motion(t_us)[0] @ invert_rigid(EXTRINSIC))])
        bag.tf("/tf_static", header - 200_000, [("base_link", "os_sensor", EXTRINSIC)])
        cloud, valid, _, t_us = make_cloud("t", header, 1, 100, rng)
        bag.cloud("/points", header, "os_sensor", cloud, LAYOUTS["t"][1])
    for world, expected_left in (("map", map_T_odom), ("odom", np.eye(4))):
        scan = next(iter(RosbagDataset(path, world_frame=world)))
        np.testing.assert_allclose(scan.column_poses, expected_left @ motion(t_us), rtol=0, atol=1e-9)
    with pytest.raises(InputError, match="no frame 'nowhere'"):
        RosbagDataset(path, world_frame="nowhere")


def test_scans_outside_pose_table_are_skipped(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "short.bag"
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.pose_stamped("/pose", t_us, motion(t_us)[0])
        for k in range(3):  # the third cloud ends after the last pose
            cloud, *_ = make_cloud("t", T0_US + 60_000 * k, 1, 50, rng)
            bag.cloud("/points", T0_US + 60_000 * k, "os_sensor", cloud, LAYOUTS["t"][1])
    ds = RosbagDataset(path)
    assert [s.index for s in ds] == [0, 1]
    assert ds.skipped == {"outside_pose_table": 1}


# ----------------------------------------------------------------------------- topic choice and bad input


def run_cli(args, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main(args)
    err = capsys.readouterr().err
    return exc.value.code, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("apgame-eval: error:")
    for frag in fragments:
        assert frag in lines[0], lines[0]


def two_cloud_bag(path):
    rng = np.random.default_rng(3)
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        for topic in ("/front/points", "/rear/points"):
            cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
            bag.cloud(topic, T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    return path


def test_two_lidar_candidates(tmp_path, capsys):
    path = two_cloud_bag(tmp_path / "two.bag")
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "several LiDAR topics", "/front/points", "/rear/points", "--lidar-topic")
    ds = RosbagDataset(path, lidar_topic="/rear/points")
    assert ds.lidar_topic == "/rear/points" and len(list(ds)) == 1


def test_info_prints_topics_and_choice(tmp_path, capsys):
    path, _ = write_cloud_bag(tmp_path / "one.bag", "ros1", "t", (1, 50), n_clouds=2)
    with pytest.raises(SystemExit) as exc:
        main(["info", str(path)])
    out = capsys.readouterr().out
    assert exc.value.code == 0
    n_poses = len(pose_times(T0_US - 50_000, T0_US + 300_000))
    for text in ("ROS 1 bag", f"geometry_msgs/PoseStamped, {n_poses} messages", "sensor_msgs/PointCloud2, 2 messages",
                 "/points (sensor_msgs/PointCloud2)", "/pose (geometry_msgs/PoseStamped)"):  # fmt: skip
        assert text in out, out
    d = RosbagDataset(two_cloud_bag(tmp_path / "two.bag"), lidar_topic="/front/points").describe()
    assert d["lidar_topic"] == "/front/points (sensor_msgs/PointCloud2)"
    assert d["pose_source"] == "/odom (nav_msgs/Odometry)"
    assert d["clouds"] == 1 and d["selected_scans"] == 1


def test_no_lidar_topic(tmp_path, capsys):
    path = tmp_path / "odom_only.bag"
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US, T0_US + 100_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "no LiDAR topic", "/odom")


def test_two_pose_candidates_and_no_pose(tmp_path, capsys):
    rng = np.random.default_rng(4)
    path = tmp_path / "poses.bag"
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
            bag.pose_stamped("/gt", t_us, motion(t_us)[0])
        cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "several pose topics", "/gt", "/odom", "--pose-topic")
    assert len(list(RosbagDataset(path, pose_topic="/gt"))) == 1
    for kw in ({"world_frame": "map"}, {"world_frame": "map", "pose_topic": "/gt"}):
        with pytest.raises(InputError, match="--world-frame applies to TF poses only"):
            RosbagDataset(path, **kw)
    lonely = tmp_path / "lonely.bag"
    with Bag(lonely, "ros1") as bag:
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    code, err = run_cli(["info", str(lonely)], capsys)
    assert_one_line_error(code, err, "no pose source")


@pytest.mark.parametrize("version", ["ros1", "ros2"])
def test_truncated_bag(tmp_path, capsys, version):
    path, _ = write_cloud_bag(bag_path(tmp_path, version), version, "t", (1, 300), n_clouds=3)
    target = path if version == "ros1" else next(path.glob("*.db3"))
    raw = target.read_bytes()
    target.write_bytes(raw[: len(raw) // 2])
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, str(path))


def test_pointcloud2_without_xyz_and_big_endian(tmp_path, capsys):
    path = tmp_path / "noz.bag"
    dtype = np.dtype({"names": ["x", "y", "intensity"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 12})
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        bag.cloud("/points", T0_US, "os_sensor", np.zeros((1, 5), dtype), {"x": FLOAT32, "y": FLOAT32, "intensity": FLOAT32})
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "no z field", "x, y, intensity")
    big = tmp_path / "big.bag"
    rng = np.random.default_rng(5)
    with Bag(big, "ros1") as bag:
        cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1], bigendian=True)
    code, err = run_cli(["info", str(big)], capsys)
    assert_one_line_error(code, err, "big-endian")


def test_packet_topic_without_metadata(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    path = tmp_path / "nometa.bag"
    with Bag(path, "ros1") as bag:
        for t_us, M in zip(seq["pose_ts"], seq["pose_T"]):
            bag.odometry("/odom", t_us, M)
        for packet in seq["packets"][0]:
            bag.packet(PACKET_TOPIC, "ouster_ros/msg/PacketMsg", column_time_ns(packet, "LEGACY"), packet)
    for cmd in (["info", str(path)], ["convert", str(path), str(tmp_path / "x")]):
        code, err = run_cli(cmd, capsys)
        assert_one_line_error(code, err, "needs the sensor metadata", "--metadata")


def test_convert_rejects_pointcloud2(tmp_path, capsys):
    path, _ = write_cloud_bag(tmp_path / "clouds.bag", "ros1", "t", (1, 50), n_clouds=1)
    code, err = run_cli(["convert", str(path), str(tmp_path / "x")], capsys)
    assert_one_line_error(code, err, "PointCloud2", "only Ouster packet bags convert")
    assert not list(tmp_path.glob("x*"))


def test_run_on_a_packet_bag_scores_as_on_the_hdf5_file(tmp_path, synth_seqs, capsys):
    import csv

    seq = synth_seqs["LEGACY"]
    bag = write_packet_bag(bag_path(tmp_path, "ros1"), "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    options = ["--noise", "none,impulse", "--rays", "64", "--max-range", "20"]
    outs = {}
    for name, source in (("bag", bag), ("h5", seq["data"])):
        outs[name] = tmp_path / f"out_{name}"
        code, err = run_cli(["-q", "run", str(source), "--out", str(outs[name]), *options], capsys)
        assert code == 0, err

    def rows(name, table):
        with open(outs[name] / table, newline="") as f:
            return list(csv.DictReader(f))

    for table, skip in (("steps.csv", set()), ("summary.csv", {"dataset"})):
        got, want = rows("bag", table), rows("h5", table)
        assert len(got) == len(want) > 0
        for a, b in zip(got, want):
            assert a.keys() == b.keys()
            for key in a.keys() - skip:
                try:
                    assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-9, abs=1e-9), (table, key)
                except ValueError:  # text columns (noise, learner, gain unit, blanks) must match exactly
                    assert a[key] == b[key], (table, key)
