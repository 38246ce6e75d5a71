"""ROS 1 / ROS 2 bags (sqlite3, mcap) as a scan source: Ouster packets or PointCloud2 posed by
Odometry, PoseStamped or TF (poses read first, LiDAR streamed); and packet bags to M3ED files.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ..ouster import MAX_METADATA_BYTES, SensorInfo, parse_metadata
from ..ouster.framer import PacketFramer
from ..packet_scans import PacketScans, write_m3ed
from ..poses import PoseTable, invert_rigid
from ..scan import scan_selection
from ..source import read_bounded_text, sensor_description, time_range_us
from ..validate import DEFAULT_MIN_VALID_COLUMNS, check_min_valid_columns, check_second_return
from .cloud import parse_cloud
from .io import (
    CLOUD_TYPE,
    PACKET_TYPES,
    POSE_TYPES,
    STRING_TYPE,
    TF_TYPE,
    bag_files,
    bag_paths,
    iter_messages,
    open_bag,
    ros2_storage,
    topic_table,
)
from .poses import load_extrinsic, read_pose_topic, read_tf

__all__ = ["RosbagDataset", "convert_bag"]

# The frame Ouster drivers give their points (decode_sweep's XYZ is in it) for packet bags.
PACKET_SENSOR_FRAME = "os_sensor"
LIDAR_TYPES = (*PACKET_TYPES, CLOUD_TYPE)


def _short_type(msgtype: str) -> str:
    return msgtype.replace("/msg/", "/")


class RosbagDataset(PacketScans):
    """Scans from a ROS bag, with the interface of M3EDDataset.

    LiDAR: an Ouster packet topic (ouster_ros / ouster_sensor_msgs PacketMsg, with the sensor
    metadata from a std_msgs/String topic or `metadata_path`) or a sensor_msgs/PointCloud2 topic.
    Poses, T_world_sensor: `pose_path` (an M3ED pose_gt.h5), a nav_msgs/Odometry,
    geometry_msgs/PoseStamped or PoseWithCovarianceStamped topic, or the TF chain from
    `world_frame` (default: the root of the tree) to the LiDAR frame (the clouds'
    header.frame_id, `os_sensor` for packets). `extrinsic` (4x4, or a .npy / text file of 16
    numbers) places the sensor in the pose's child frame: T_world_sensor = T_world_child @ E.
    The table is kept as M3ED keeps it, `sensor_T_world` (its inverse) read back through
    PoseTable.from_inverse, so that a converted file's poses are these to the bit.
    Topic choice: with no lidar_topic / pose_topic the only topic of a suitable type is taken
    (packet topics named *imu* are IMU packets, never LiDAR); pose topics are preferred to TF
    unless world_frame is given.

    Packet sweeps (runs of one frame id) are numbered in bag order, incomplete ones included
    (they are skipped and counted); clouds by message order. `start`/`stop`/`step` select by
    that number; `len()` counts the selection (for packet bags after one pass over the packets,
    without decoding them). Skips are counted in `skipped`: "incomplete_sweep",
    "outside_pose_table", "empty_cloud" (no valid point, or width 0), "oversized_cloud" (over
    limits.MAX_CLOUD_POINTS points, not read), "bad_cloud" (a cloud after the first that does not
    decode or whose fields or data do not fit its layout; the first is checked when the bag is
    opened, so a topic of unreadable clouds is refused up front), "time_reversed" (a scan
    starting before the previous one), and for packets "bad_packet" (a sweep that lost a
    malformed packet: wrong size or undecodable; such packets are dropped, never fatal, and
    counted in `bad_packets`) and the reasons of validation.check_sweep ("no_valid_columns",
    "bad_packet", "bad_timestamps", "too_few_valid_columns"; `min_valid_columns` is the least
    share of valid columns, default 0.5).
    """

    receive_clock = "bag"

    def __init__(
        self,
        path,
        lidar_topic: str | None = None,
        pose_topic: str | None = None,
        world_frame: str | None = None,
        extrinsic=None,
        deskew: bool = True,
        start: int = 0,
        stop: int | None = None,
        step: int = 1,
        pose_path=None,
        metadata_path=None,
        min_valid_columns: float = DEFAULT_MIN_VALID_COLUMNS,
        second_return: bool = False,
        **unknown,
    ):
        self.path = Path(path)
        if unknown:
            raise InputError(f"{self.path}: option(s) {', '.join(sorted(unknown))} do not apply to ROS bags")
        selection = scan_selection(self.path, start, stop, step)
        self.start, self.stop, self.step = selection.start, selection.stop, selection.step
        self.deskew = bool(deskew)
        self.min_valid_columns = check_min_valid_columns(min_valid_columns, self.path)
        self.bad_packets = 0
        self._last_start_us: float | None = None
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self.skipped: dict[str, int] = {}
        self.extrinsic = load_extrinsic(extrinsic)
        self._extrinsic_arg = extrinsic
        self.pose_path = Path(pose_path) if pose_path is not None else None
        self.metadata_path = Path(metadata_path) if metadata_path is not None else None
        self.world_frame = world_frame
        self._n_sweeps: int | None = None
        self.clock = "packet timestamps"
        with open_bag(self.path) as reader:
            self.format = self._format(reader)
            self.topics = topic_table(reader, self.path)
            self.duration_s = max(reader.duration, 0) * 1e-9 if reader.message_count else 0.0
            self.lidar_topic = self._choose_lidar(lidar_topic)
            self.lidar_type = self.topics[self.lidar_topic]["type"]
            self.is_packets = self.lidar_type in PACKET_TYPES
            self.info: SensorInfo | None = None
            self.metadata_topic: str | None = None
            if self.is_packets:
                self.metadata_text = self._read_metadata(reader)
                source = str(self.metadata_path) if self.metadata_path else f"{self.path}:{self.metadata_topic}"
                self.info = parse_metadata(self.metadata_text, source=source)
                self.lidar_frame = PACKET_SENSOR_FRAME
            else:
                self.lidar_frame = self._first_cloud_frame(reader)
            self.second_return = check_second_return(second_return, self.info, f"{self.path}:{self.lidar_topic}")
            table, self.pose_source = self._read_poses(reader, pose_topic)
        # Held as M3ED holds poses, world -> sensor inverted on reading, so that convert writes
        # this inverse as is and the converted file reads back the very same bits.
        self.sensor_T_world = invert_rigid(table.T)
        self.poses = PoseTable.from_inverse(table.ts_us, self.sensor_T_world, source=table.source)

    # ------------------------------------------------------------------ discovery

    def _format(self, reader) -> str:
        if not reader.is2:
            return "ROS 1 bag"
        return f"ROS 2 bag ({ros2_storage(bag_paths(self.path))})"

    def _listing(self, types) -> str:
        found = [f"{t} ({_short_type(e['type'])})" for t, e in sorted(self.topics.items()) if e["type"] in types]
        return ", ".join(found)

    def _choose_lidar(self, lidar_topic: str | None) -> str:
        if lidar_topic is not None:
            entry = self.topics.get(lidar_topic)
            if entry is None:
                raise InputError(
                    f"{self.path}: --lidar-topic {lidar_topic} is not in the bag; LiDAR topics: {self._listing(LIDAR_TYPES) or 'none'}"
                )
            if entry["type"] not in LIDAR_TYPES:
                raise InputError(
                    f"{self.path}: --lidar-topic {lidar_topic} is {_short_type(entry['type'])}; expected "
                    f"sensor_msgs/PointCloud2 or an Ouster PacketMsg"
                )
            return lidar_topic
        # Ouster drivers publish IMU packets with the same PacketMsg type (/os_node/imu_packets).
        candidates = sorted(
            t
            for t, e in self.topics.items()
            if e["type"] in LIDAR_TYPES and not (e["type"] in PACKET_TYPES and "imu" in t.rsplit("/", 1)[-1])
        )
        if not candidates:
            have = ", ".join(f"{t} ({_short_type(e['type'])})" for t, e in sorted(self.topics.items())) or "none"
            raise InputError(
                f"{self.path}: no LiDAR topic (expected sensor_msgs/PointCloud2 or ouster_ros/PacketMsg); topics: {have}"
            )
        if len(candidates) > 1:
            raise InputError(
                f"{self.path}: several LiDAR topics: {self._listing(LIDAR_TYPES)}; choose one with --lidar-topic"
            )
        return candidates[0]

    def _read_metadata(self, reader) -> str:
        if self.metadata_path is not None:
            return read_bounded_text(self.metadata_path, "the --metadata JSON file", MAX_METADATA_BYTES)
        strings = [t for t, e in self.topics.items() if e["type"] == STRING_TYPE and "metadata" in t.rsplit("/", 1)[-1]]
        namespace = self.lidar_topic.rsplit("/", 1)[0]
        same_ns = [t for t in strings if t.rsplit("/", 1)[0] == namespace]
        chosen = same_ns if len(same_ns) == 1 else strings
        if len(chosen) != 1:
            what = (
                "no std_msgs/String metadata topic"
                if not chosen
                else f"several metadata topics ({', '.join(sorted(chosen))})"
            )
            raise InputError(
                f"{self.path}: Ouster packet topic {self.lidar_topic} needs the sensor metadata: {what}; pass --metadata FILE"
            )
        self.metadata_topic = chosen[0]
        for _, _, _, msg in iter_messages(reader, self.path, [self.metadata_topic]):
            if msg.data.strip():
                return msg.data
        raise InputError(
            f"{self.path}: metadata topic {self.metadata_topic} holds no metadata text; pass --metadata FILE"
        )

    def _first_cloud_frame(self, reader) -> str:
        """The first cloud's frame id; the cloud is parsed so that bad fields fail up front."""
        for _, _, _, msg in iter_messages(reader, self.path, [self.lidar_topic]):
            return parse_cloud(msg, f"{self.path}:{self.lidar_topic} message 0").frame_id
        return ""

    def _read_poses(self, reader, pose_topic: str | None) -> tuple[PoseTable, str]:
        if self.pose_path is not None:
            from ..pose_files import read_pose_file

            self._no_world_frame(f"--poses {self.pose_path} is given")
            table = read_pose_file(self.pose_path, times_from="a bag")
            if self.extrinsic is not None:
                table = PoseTable(table.ts_us, table.T @ self.extrinsic, source=table.source)
            return table, f"pose file {self.pose_path}"
        tf_topics = sorted(t for t, e in self.topics.items() if e["type"] == TF_TYPE)
        static = {t for t in tf_topics if t.endswith("tf_static")}
        if pose_topic is not None:
            entry = self.topics.get(pose_topic)
            if entry is None:
                raise InputError(
                    f"{self.path}: --pose-topic {pose_topic} is not in the bag; pose topics: "
                    f"{self._listing((*POSE_TYPES, TF_TYPE)) or 'none'}"
                )
            if entry["type"] in POSE_TYPES:
                self._no_world_frame(f"--pose-topic {pose_topic} is {_short_type(entry['type'])}")
                return self._pose_topic_table(reader, pose_topic)
            if entry["type"] == TF_TYPE:
                return self._tf_table(reader, sorted({pose_topic} | static), static)
            raise InputError(
                f"{self.path}: --pose-topic {pose_topic} is {_short_type(entry['type'])}; expected nav_msgs/Odometry, "
                f"geometry_msgs/PoseStamped, PoseWithCovarianceStamped or tf2_msgs/TFMessage"
            )
        candidates = sorted(t for t, e in self.topics.items() if e["type"] in POSE_TYPES)
        if tf_topics and (self.world_frame is not None or not candidates):
            return self._tf_table(reader, tf_topics, static)
        self._no_world_frame("the bag has no TF topic")
        if not candidates:
            raise InputError(
                f"{self.path}: no pose source: expected a nav_msgs/Odometry, geometry_msgs/PoseStamped or /tf topic, "
                f"or --poses FILE"
            )
        if len(candidates) > 1:
            raise InputError(
                f"{self.path}: several pose topics: {self._listing(POSE_TYPES)}; choose one with --pose-topic"
            )
        return self._pose_topic_table(reader, candidates[0])

    def _no_world_frame(self, why: str) -> None:
        if self.world_frame is not None:
            raise InputError(f"{self.path}: --world-frame applies to TF poses only, but {why}")

    def _pose_topic_table(self, reader, topic: str) -> tuple[PoseTable, str]:
        msgtype = self.topics[topic]["type"]
        return read_pose_topic(reader, self.path, topic, msgtype, self.extrinsic), f"{topic} ({_short_type(msgtype)})"

    def _tf_table(self, reader, topics: list[str], static: set[str]) -> tuple[PoseTable, str]:
        if not self.lidar_frame:
            raise InputError(f"{self.path}: the clouds on {self.lidar_topic} have no header.frame_id to look up in TF")
        table, world = read_tf(reader, self.path, topics, static, self.world_frame, self.lidar_frame, self.extrinsic)
        self.world_frame = world
        return table, f"TF {world} -> {self.lidar_frame} ({', '.join(topics)})"

    # ------------------------------------------------------------------ selection and size

    @property
    def n_sweeps(self) -> int:
        """Sweeps (packets, complete or not) or messages (clouds) in the bag, before selection."""
        if self._n_sweeps is None:
            if self.is_packets:
                with open_bag(self.path) as reader:
                    framer = PacketFramer(self.info, f"{self.path}:{self.lidar_topic}")
                    self._n_sweeps = sum(1 for _ in framer.sweeps(self._packet_buffers(reader)))
            else:
                self._n_sweeps = int(self.topics[self.lidar_topic]["count"])
        return self._n_sweeps

    def __len__(self) -> int:
        return len(range(self.n_sweeps)[slice(self.start, self.stop, self.step)])

    def input_files(self) -> list[Path]:
        files = bag_files(self.path)
        for extra in (self.pose_path, self.metadata_path):
            if extra is not None:
                files.append(extra)
        if isinstance(self._extrinsic_arg, (str, Path)):
            files.append(Path(self._extrinsic_arg))
        return files

    def describe(self) -> dict:
        """What `apgame-eval info` prints: the bag's topics and the chosen LiDAR / pose pair."""
        duration = self.duration_s
        topics = {
            t: {"type": _short_type(e["type"]), "messages": int(e["count"])}
            | ({"rate_hz": e["count"] / duration} if duration > 0 else {})
            for t, e in sorted(self.topics.items())
        }
        out = {
            "file": str(self.path),
            "format": self.format,
            "duration_s": duration,
            "topics": topics,
            "lidar_topic": f"{self.lidar_topic} ({_short_type(self.lidar_type)})",
            "lidar_frame": self.lidar_frame,
        }
        if self.is_packets:
            info = self.info
            out["metadata"] = str(self.metadata_path) if self.metadata_path else self.metadata_topic
            out["sensor"] = sensor_description(info)
            out.update(mode=info.mode, profile=info.profile, beams=info.h, columns=info.w)
            out["sweeps"] = self.n_sweeps
            out["column_times"] = self.clock
        else:
            out["clouds"] = self.n_sweeps
        out["selected_scans"] = len(self)
        out["pose_source"] = self.pose_source
        out["poses"] = len(self.poses)
        out["pose_time_us"] = time_range_us(self.poses.t_first_us, self.poses.t_last_us)
        out["extrinsic"] = "identity" if self.extrinsic is None else np.round(self.extrinsic, 6).tolist()
        out["deskew"] = self.deskew
        return out

    # ------------------------------------------------------------------ streaming

    def _packet_buffers(self, reader):
        for _, _, t_ns, msg in iter_messages(reader, self.path, [self.lidar_topic], skip_undecodable=True):
            yield (None if msg is None else msg.buf), t_ns

    def packet_sweeps(self, reader=None):
        """Yield (k, packets (P, packet_size) uint8, Sweep, column_ts_us (w,), reason) for every
        sweep k of the bag (no selection, no pose check). Reason is None for a usable sweep, else
        why it is not (see the class docstring); packets and Sweep are None for a sweep the framer
        could not complete, column_ts_us is None for any sweep with a reason."""
        if reader is None:
            with open_bag(self.path) as reader:
                yield from self.packet_sweeps(reader)
            return
        yield from self._framed_sweeps(self._packet_buffers(reader), f"{self.path}:{self.lidar_topic}")

    def __iter__(self):
        self.skipped = {}
        self._last_start_us = None
        with open_bag(self.path) as reader:
            if self.is_packets:
                yield from self._packet_scans(self.packet_sweeps(reader))
            else:
                yield from self._cloud_scans(reader)

    def _cloud_scans(self, reader):
        k = -1
        for _, _, _, msg in iter_messages(reader, self.path, [self.lidar_topic], skip_undecodable=True):
            k += 1
            if self._past_stop(k):
                break
            if not self._selected(k):
                continue
            # the first cloud's layout was checked at open: a later message that does not decode or
            # does not fit its own layout is a damaged message, skipped and counted as packets are
            try:
                cloud = None if msg is None else parse_cloud(msg, f"{self.path}:{self.lidar_topic} message {k}")
            except InputError:
                cloud = None
            if cloud is None:
                self._skip("bad_cloud")
                continue
            if cloud.oversized:
                self._skip("oversized_cloud")
                continue
            if not cloud.valid.any():
                self._skip("empty_cloud")
                continue
            range_m = np.where(cloud.valid, np.linalg.norm(cloud.xyz, axis=-1), 0.0)
            extra = {"frame_id": cloud.frame_id, "time_field": cloud.time_field, "organised": cloud.organised}
            scan = self._posed_scan(k, cloud.xyz, range_m, cloud.valid, cloud.column_ts_us, None, None, extra)
            if scan is not None:
                yield scan


def convert_bag(bag_path, out_prefix, quiet: bool = True, **options) -> dict:
    """Write an Ouster packet bag as `<out_prefix>_data.h5` + `<out_prefix>_pose_gt.h5` (M3ED layout)
    that `run` scores exactly as the bag (the same steps.csv, byte for byte): packet_scans.write_m3ed.
    `options` are RosbagDataset's keywords. Returns a summary dict.
    """
    ds = RosbagDataset(bag_path, **options)
    if not ds.is_packets:
        raise InputError(
            f"{ds.path}: {ds.lidar_topic} is sensor_msgs/PointCloud2; only Ouster packet bags convert to M3ED "
            f"(M3ED stores raw packets); run the bag directly instead"
        )
    return write_m3ed(ds, out_prefix, quiet, ds.lidar_topic)
