"""Sensor poses from a bag: Odometry / PoseStamped topics or a TF chain, with a fixed extrinsic.

Everything ends as a PoseTable of T_world_sensor, read in one pass before any LiDAR message.
"""

from __future__ import annotations

from array import array
from collections import deque
from pathlib import Path

import numpy as np

from ...errors import InputError
from ...limits import MAX_CALIB_BYTES
from ..poses import RIGID_TOL, PoseTable, check_rigid, invert_rigid, quaternion_to_matrix
from ..source import check_regular_file
from .io import ODOMETRY_TYPE, POSE_COV_STAMPED_TYPE, iter_messages, stamp_us

# A pose that never changes is valid at any time; PoseTable needs two finite stamps around it.
CONSTANT_SPAN_US = 1e18


def load_extrinsic(extrinsic, option: str = "--extrinsic") -> np.ndarray | None:
    """A 4x4 rigid transform from an array or a .npy / text file with 16 numbers (row-major)."""
    if extrinsic is None:
        return None
    if isinstance(extrinsic, (str, Path)):
        p = Path(extrinsic)
        if not p.exists():
            raise InputError(f"{p}: {option} file not found")
        check_regular_file(p, f"an {option} file of 16 numbers")
        if p.stat().st_size > MAX_CALIB_BYTES:  # 16 numbers: bounded before it is read
            raise InputError(
                f"{p}: {p.stat().st_size} bytes, more than the {MAX_CALIB_BYTES} an {option} file may hold"
            )
        try:
            values = np.load(p) if p.suffix == ".npy" else np.loadtxt(p, delimiter=None, ndmin=1, comments="#")
        except (ValueError, OSError) as exc:
            raise InputError(f"{p}: {option} expected 16 numbers (a 4x4 matrix), could not read them ({exc})") from exc
        source = str(p)
    else:
        values = extrinsic
        source = option
    try:
        values = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{source}: {option} expected a 4x4 matrix of numbers") from exc
    if values.size != 16:
        raise InputError(f"{source}: {option} expected 16 numbers (a 4x4 matrix), got {values.size}")
    T = values.reshape(4, 4)
    check_rigid(T[None], source, name=option)
    return T


def table_from_samples(ts_us, T, extrinsic: np.ndarray | None, source: str) -> PoseTable:
    """Sort by time, keep the first of equal stamps, apply the extrinsic, validate."""
    ts_us = np.asarray(ts_us, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    if len(ts_us) == 0:
        raise InputError(f"{source}: no poses in the bag")
    order = np.argsort(ts_us, kind="stable")
    ts_us, T = ts_us[order], T[order]
    keep = np.concatenate([[True], np.diff(ts_us) > 0])
    ts_us, T = ts_us[keep], T[keep]
    if extrinsic is not None:
        T = T @ extrinsic
    return PoseTable(ts_us, T, source=source)


def read_pose_topic(reader, path: Path, topic: str, msgtype: str, extrinsic) -> PoseTable:
    """T_world_sensor from nav_msgs/Odometry, PoseStamped or PoseWithCovarianceStamped."""
    samples = array("d")
    for _, _, _, msg in iter_messages(reader, path, [topic]):
        pose = msg.pose.pose if msgtype in (ODOMETRY_TYPE, POSE_COV_STAMPED_TYPE) else msg.pose
        p, q = pose.position, pose.orientation
        samples.extend((stamp_us(msg.header.stamp), p.x, p.y, p.z, q.w, q.x, q.y, q.z))
    ts_us, T = samples_to_poses(samples, f"{path}:{topic}")
    return table_from_samples(ts_us, T, extrinsic, f"{path}:{topic}")


def samples_to_poses(samples: array, source: str) -> tuple[np.ndarray, np.ndarray]:
    """A flat buffer of (t_us, x, y, z, qw, qx, qy, qz) samples to stamps (M,) and (M, 4, 4).

    A quaternion more than RIGID_TOL off unit norm (zero included) is bad input naming `source`, the
    sample and its stamp, as a TUM file's is: a rotation would not be orthonormal, and renormalising
    one of norm 2 would hide a writer's bug. NaN is left for PoseTable to name.
    """
    raw = np.frombuffer(samples, dtype=np.float64).reshape(-1, 8) if len(samples) else np.zeros((0, 8))
    q = raw[:, 4:]
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    off = np.nonzero(np.abs(norm[:, 0] - 1.0) > RIGID_TOL)[0]
    if off.size:
        k = int(off[0])
        raise InputError(
            f"{source}: pose {k} (stamp {raw[k, 0]:.0f} us) has a quaternion (qw qx qy qz) of norm "
            f"{norm[k, 0]:.6g}; expected a unit quaternion"
        )
    T = np.zeros((len(raw), 4, 4))
    T[:, 3, 3] = 1.0
    T[:, :3, :3] = quaternion_to_matrix(q / norm)
    T[:, :3, 3] = raw[:, 1:4]
    return raw[:, 0].copy(), T


def _frame(name: str) -> str:
    return name.lstrip("/")  # ROS 1 frames are often written "/base_link"


class TfTree:
    """All transforms of a bag's TF topics: static links (the latest value) and dynamic ones."""

    def __init__(self, path: Path):
        self.path = path
        self.static: dict[tuple[str, str], np.ndarray] = {}
        # Per dynamic link a flat float64 buffer of (t_us, x, y, z, qw, qx, qy, qz) samples:
        # 64 bytes a sample, as /tf of a long drive holds millions of transforms.
        self.dynamic: dict[tuple[str, str], array] = {}
        # child -> (parent, the topic that first linked them): a frame has one parent, as in tf2.
        self.parent_of: dict[str, tuple[str, str]] = {}

    @classmethod
    def read(cls, reader, path: Path, topics: list[str], static_topics: set[str]) -> TfTree:
        tree = cls(path)
        for topic, _, _, msg in iter_messages(reader, path, topics):
            for tf in msg.transforms:
                parent, child = _frame(tf.header.frame_id), _frame(tf.child_frame_id)
                if parent == child:
                    continue
                tree._link(parent, child, topic)
                p, q = tf.transform.translation, tf.transform.rotation
                sample = (stamp_us(tf.header.stamp), p.x, p.y, p.z, q.w, q.x, q.y, q.z)
                if topic in static_topics:
                    where = f"{path}:{topic} {parent} -> {child}"
                    tree.static[(parent, child)] = samples_to_poses(array("d", sample), where)[1][0]
                else:
                    tree.dynamic.setdefault((parent, child), array("d")).extend(sample)
        tree._check_acyclic()
        return tree

    def _link(self, parent: str, child: str, topic: str) -> None:
        """Record parent -> child; a child re-published under another parent is bad input (tf2
        keeps one parent per frame, and a second one would make the chain ambiguous)."""
        known = self.parent_of.setdefault(child, (parent, topic))
        if known[0] != parent:
            raise InputError(
                f"{self.path}: TF frame {child!r} has two parents, {known[0]!r} (on {known[1]}) and {parent!r} "
                f"(on {topic}); a TF tree gives every frame one parent"
            )

    def _check_acyclic(self) -> None:
        """Refuse a loop of parents (a -> b -> a): a TF tree has a root above every frame."""
        rooted: set[str] = set()
        for start in self.parent_of:
            walk: list[str] = []
            frame = start
            while frame in self.parent_of and frame not in rooted:
                if frame in walk:
                    loop = walk[walk.index(frame) :][::-1]  # parent -> child order
                    first = loop.index(min(loop))  # named from its first frame in sort order, whatever the walk
                    loop = loop[first:] + loop[: first + 1]
                    raise InputError(
                        f"{self.path}: TF frames form a cycle, {' -> '.join(loop)}; a TF tree has no cycle"
                    )
                walk.append(frame)
                frame = self.parent_of[frame][0]
            rooted.update(walk)

    @property
    def frames(self) -> set[str]:
        return {f for edge in (*self.static, *self.dynamic) for f in edge}

    def root_of(self, frame: str) -> str:
        """The top of the tree above `frame` (the frame with no parent)."""
        while frame in self.parent_of:  # read() refused cycles
            frame = self.parent_of[frame][0]
        return frame

    def path_between(self, world: str, target: str) -> list[tuple[str, str, bool]]:
        """Links (parent, child, forward) leading from `world` to `target`, by breadth-first search."""
        for name, what in ((world, "--world-frame"), (target, "LiDAR frame")):
            if name not in self.frames:
                known = ", ".join(sorted(self.frames)) or "none"
                raise InputError(f"{self.path}: TF has no frame {name!r} ({what}); frames: {known}")
        adjacent: dict[str, list[tuple[str, tuple[str, str, bool]]]] = {}
        for parent, child in (*self.static, *self.dynamic):
            adjacent.setdefault(parent, []).append((child, (parent, child, True)))
            adjacent.setdefault(child, []).append((parent, (parent, child, False)))
        previous: dict[str, tuple[str, tuple[str, str, bool]] | None] = {world: None}
        queue = deque([world])
        while queue:
            frame = queue.popleft()
            for nxt, link in adjacent.get(frame, []):
                if nxt not in previous:
                    previous[nxt] = (frame, link)
                    queue.append(nxt)
        if target not in previous:
            raise InputError(f"{self.path}: TF has no chain of transforms from {world!r} to {target!r}")
        links = []
        frame = target
        while previous[frame] is not None:
            frame, link = previous[frame]
            links.append(link)
        return links[::-1]

    def chain(self, world: str, target: str) -> tuple[np.ndarray, np.ndarray]:
        """T_world_target (M, 4, 4) at times ts_us (M,).

        Sampling: the chain is evaluated at the stamps of its most frequent dynamic link, within
        the time span every dynamic link covers; the other dynamic links are interpolated there
        (linear translation, SLERP rotation). A dynamic link seen once counts as constant.
        A chain of constant links is one pose valid at any time.
        """
        links = self.path_between(world, target)
        tables: dict[tuple[str, str], PoseTable] = {}
        constant: dict[tuple[str, str], np.ndarray] = {}
        for parent, child, _ in links:
            key = (parent, child)
            if key in self.dynamic:
                source = f"{self.path}: TF {parent} -> {child}"
                ts, mats = samples_to_poses(self.dynamic[key], source)
                if len(np.unique(ts)) >= 2:
                    tables[key] = table_from_samples(ts, mats, None, source)
                else:
                    constant[key] = mats[-1]
            else:
                constant[key] = self.static[key]
        if tables:
            base = max(tables.values(), key=len)
            t0 = max(t.t_first_us for t in tables.values())
            t1 = min(t.t_last_us for t in tables.values())
            ts_us = base.ts_us[(base.ts_us >= t0) & (base.ts_us <= t1)]
            if len(ts_us) < 2:
                names = ", ".join(f"{p} -> {c}" for p, c in tables)
                raise InputError(f"{self.path}: the dynamic TF links {names} do not overlap in time")
        else:
            ts_us = np.array([-CONSTANT_SPAN_US, CONSTANT_SPAN_US])
        T = np.broadcast_to(np.eye(4), (len(ts_us), 4, 4)).copy()
        for parent, child, forward in links:
            key = (parent, child)
            link = tables[key].interpolate(ts_us) if key in tables else np.broadcast_to(constant[key], T.shape)
            T = T @ (link if forward else invert_rigid(np.ascontiguousarray(link)))
        return ts_us, T


def read_tf(
    reader,
    path: Path,
    topics: list[str],
    static_topics: set[str],
    world_frame: str | None,
    target_frame: str,
    extrinsic,
) -> tuple[PoseTable, str]:
    """T_world_sensor from the TF chain world_frame -> target_frame (world: the tree's root if None)."""
    tree = TfTree.read(reader, path, topics, static_topics)
    if not tree.frames:
        raise InputError(f"{path}: the TF topics {', '.join(topics)} hold no transforms")
    target = _frame(target_frame)
    if target not in tree.frames:
        known = ", ".join(sorted(tree.frames))
        raise InputError(f"{path}: TF has no frame {target!r} (the LiDAR frame); frames: {known}")
    world = _frame(world_frame) if world_frame else tree.root_of(target)
    ts_us, T = tree.chain(world, target)
    source = f"{path}: TF {world} -> {target}"
    return table_from_samples(ts_us, T, extrinsic, source), world
