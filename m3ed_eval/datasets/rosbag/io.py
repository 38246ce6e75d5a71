"""Opening ROS 1 / ROS 2 bags with rosbags' AnyReader (0.9 to 0.11) and streaming their messages safely.

Registers the Ouster packet types bags often lack, checks each topic's definition and index count,
and turns every rosbags failure into InputError.
"""

from __future__ import annotations

import sqlite3
import struct
import warnings
from contextlib import contextmanager
from pathlib import Path

from ...errors import InputError
from ...limits import MAX_MESSAGE_BYTES, MIN_BAG_MESSAGE_BYTES

PACKET_MSGDEF = "uint8[] buf\n"
PACKET_TYPES = ("ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg")
STRING_TYPE = "std_msgs/msg/String"
CLOUD_TYPE = "sensor_msgs/msg/PointCloud2"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
POSE_STAMPED_TYPE = "geometry_msgs/msg/PoseStamped"
POSE_COV_STAMPED_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
POSE_TYPES = (ODOMETRY_TYPE, POSE_STAMPED_TYPE, POSE_COV_STAMPED_TYPE)


def _stamped(prefix: str = "") -> dict[str, str]:
    return {f"{prefix}header.stamp.sec": "number", f"{prefix}header.stamp.nanosec": "number"}


def _pose(prefix: str) -> dict[str, str]:
    return {f"{prefix}position.{a}": "number" for a in "xyz"} | {f"{prefix}orientation.{a}": "number" for a in "xyzw"}


# Every field the readers take from a message, by type: "a.b" a nested field, "a[]." the items
# of a list; a leaf is a "number", "string" or "bytes" (a uint8 list). A bag whose definition of
# one of these types lacks one is refused before its messages are read (check_definition).
READ_FIELDS: dict[str, dict[str, str]] = {
    ODOMETRY_TYPE: _stamped() | _pose("pose.pose."),
    POSE_COV_STAMPED_TYPE: _stamped() | _pose("pose.pose."),
    POSE_STAMPED_TYPE: _stamped() | _pose("pose."),
    TF_TYPE: _stamped("transforms[].")
    | {"transforms[].header.frame_id": "string", "transforms[].child_frame_id": "string"}
    | {f"transforms[].transform.translation.{a}": "number" for a in "xyz"}
    | {f"transforms[].transform.rotation.{a}": "number" for a in "xyzw"},
    STRING_TYPE: {"data": "string"},
    CLOUD_TYPE: _stamped()
    | {"header.frame_id": "string", "data": "bytes"}
    | dict.fromkeys(("height", "width", "point_step", "row_step", "is_bigendian"), "number")
    | {"fields[].name": "string", "fields[].offset": "number", "fields[].datatype": "number"},
    **dict.fromkeys(PACKET_TYPES, {"buf": "bytes"}),
}
STRING_BASES = ("string", "wstring")
BYTE_BASES = ("uint8", "int8", "byte", "char")


def _rosbags_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    from rosbags.serde import SerdeError
    from rosbags.typesys import TypesysError

    # Truncated or corrupt files surface as low-level errors deep inside rosbags' parsers.
    return (
        AnyReaderError,
        ReaderError1,
        ReaderError2,
        SerdeError,
        TypesysError,
        sqlite3.Error,
        struct.error,
        EOFError,
        OSError,
        KeyError,
        IndexError,
        AssertionError,
        UnicodeDecodeError,
    )


def bag_paths(path: Path) -> Path:
    """The path AnyReader opens: a ROS 1 file or a ROS 2 folder (a lone .mcap/.db3 -> its folder)."""
    path = Path(path)
    if path.is_file() and path.suffix in {".mcap", ".db3"}:
        if (path.parent / "metadata.yaml").exists():
            return path.parent
        raise InputError(f"{path}: a ROS 2 bag is read as its folder with metadata.yaml; none found beside this file")
    return path


def default_typestore():
    """ROS 2 Humble types plus the Ouster packet messages, for bags that carry no definitions."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    register_packet_types(store)
    return store


def type_definitions(store) -> dict:
    """A typestore's table of type name -> (constants, fields), the one rosbags API that moved
    between the versions pyproject allows: `FIELDDEFS` in 0.9, renamed `fielddefs` during 0.10."""
    definitions = getattr(store, "fielddefs", None)
    return definitions if definitions is not None else store.FIELDDEFS


STORAGE_SUFFIXES = {".db3": "sqlite3", ".mcap": "mcap"}


def ros2_storage(folder: Path) -> str:
    """The storage ("sqlite3", "mcap") of a ROS 2 bag folder, from its files' suffixes (".db3.zstd"
    when compressed): rosbags 0.9 names it in the reader's metadata dict, later ones nowhere public."""
    kinds = {kind for p in Path(folder).iterdir() for suffix, kind in STORAGE_SUFFIXES.items() if suffix in p.suffixes}
    return "+".join(sorted(kinds)) or "?"


def register_packet_types(store) -> None:
    """Add the Ouster PacketMsg types (`uint8[] buf`) to `store` where it does not know them."""
    from rosbags.typesys import get_types_from_msg

    for name in PACKET_TYPES:
        if name not in type_definitions(store):
            store.register(get_types_from_msg(PACKET_MSGDEF, name))


@contextmanager
def open_bag(path: Path):
    """An open AnyReader on `path`; every rosbags failure becomes an InputError naming the file."""
    from rosbags.highlevel import AnyReader

    errors = _rosbags_errors()
    target = bag_paths(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = AnyReader([target], default_typestore=default_typestore())
            reader.open()
    except errors as exc:
        raise InputError(f"{path}: not a readable ROS bag ({_short(exc)})") from exc
    try:
        _register_missing(reader)
        yield reader
    finally:
        try:
            reader.close()
        except errors:
            pass


def _register_missing(reader) -> None:
    """Types used by a connection but absent from the reader's store (rosbags only reads the
    definitions of ROS 2 bags when the first connection has one): take them from our defaults."""
    store = reader.typestore
    register_packet_types(store)
    known = type_definitions(store)
    defaults = None
    for conn in reader.connections:
        if conn.msgtype not in known:
            defaults = defaults or type_definitions(default_typestore())
            if conn.msgtype in defaults:
                wanted = {conn.msgtype: defaults[conn.msgtype]}
                # Register the nested types too, so that the message can be deserialised.
                stack = [conn.msgtype]
                while stack:
                    for _, desc in defaults[stack.pop()][1]:
                        for sub in _nested_names(desc):
                            if sub not in wanted and sub not in known:
                                wanted[sub] = defaults[sub]
                                stack.append(sub)
                store.register(wanted)


def _leaf_kind(definitions: dict, msgtype: str, dotted: str) -> str | None:
    """The kind ("number", "string", "bytes", "other") of field `dotted` (READ_FIELDS' notation)
    in the definition of `msgtype`; None when a field on the way is missing."""
    typename, desc = msgtype, None
    for part in dotted.split("."):
        if typename not in definitions:
            return None
        desc = dict(definitions[typename][1]).get(part.removesuffix("[]"))
        if desc is None:
            return None
        if part.endswith("[]"):
            if _node(desc) not in ("SEQUENCE", "ARRAY"):
                return "other"
            desc = desc[1][0]
        typename = desc[1] if _node(desc) == "NAME" else None
    if _node(desc) == "BASE":
        return "string" if desc[1][0] in STRING_BASES else "number"
    if _node(desc) in ("SEQUENCE", "ARRAY") and _node(desc[1][0]) == "BASE" and desc[1][0][1][0] in BYTE_BASES:
        return "bytes"
    return "other"


def check_definition(reader, path: Path, conn) -> None:
    """Refuse a connection whose message definition (the bag's, as rosbags registered it) lacks a
    field we read from its type, or holds it as another kind: a bag whose definitions do not
    match their type names, which would otherwise fail deep in the readers."""
    wanted = READ_FIELDS.get(conn.msgtype, {})
    definitions = type_definitions(reader.typestore)
    wrong = [
        f"{field} (a {kind})" for field, kind in wanted.items() if _leaf_kind(definitions, conn.msgtype, field) != kind
    ]
    if wrong:
        shown = ", ".join(wrong[:3]) + (f" and {len(wrong) - 3} more" if len(wrong) > 3 else "")
        raise InputError(
            f"{path}: topic {conn.topic} is {conn.msgtype}, but the bag's definition of that type lacks fields read "
            f"from it: {shown}; the definition does not match the type"
        )


def _node(desc) -> str:
    return getattr(desc[0], "name", "")


def _nested_names(desc) -> list[str]:
    if _node(desc) == "NAME":
        return [desc[1]]
    if _node(desc) in ("SEQUENCE", "ARRAY"):
        return _nested_names(desc[1][0])
    return []


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def iter_messages(reader, path: Path, topics: list[str], skip_undecodable: bool = False):
    """Yield (topic, msgtype, bag time ns, deserialised message) of `topics` in bag time order.

    A message that does not deserialise is an InputError, or with `skip_undecodable` yielded
    with message None (the caller counts it). A message over limits.MAX_MESSAGE_BYTES is an
    InputError (no sensor writes one; rosbags has decompressed it already)."""
    errors = _rosbags_errors()
    conns = [c for c in reader.connections if c.topic in topics]
    if not conns:
        return
    for conn in conns:
        check_definition(reader, path, conn)
    gen = reader.messages(connections=conns)
    while True:
        try:
            item = next(gen)
        except StopIteration:
            return
        except errors as exc:
            raise InputError(
                f"{path}: bag is truncated or corrupt while reading {', '.join(topics)} ({_short(exc)})"
            ) from exc
        conn, t_ns, raw = item
        if len(raw) > MAX_MESSAGE_BYTES:  # refused before deserialising, which would copy it again
            raise InputError(
                f"{path}: a {conn.msgtype} message on {conn.topic} holds {len(raw)} bytes, over the "
                f"limit of {MAX_MESSAGE_BYTES} bytes per message; refused"
            )
        try:
            msg = reader.deserialize(raw, conn.msgtype)
        except errors as exc:
            if skip_undecodable:
                yield conn.topic, conn.msgtype, t_ns, None
                continue
            raise InputError(f"{path}: cannot decode a {conn.msgtype} message on {conn.topic} ({_short(exc)})") from exc
        yield conn.topic, conn.msgtype, t_ns, msg


def topic_table(reader, path: Path) -> dict[str, dict]:
    """topic -> {type, count} from the bag's index (no message is read); counts the bag's bytes
    cannot hold (limits.MIN_BAG_MESSAGE_BYTES) are an InputError."""
    table: dict[str, dict] = {}
    for claimed in (getattr(r, "message_count", 0) for r in getattr(reader, "readers", ())):
        if not isinstance(claimed, int) or claimed < 0:  # rosbags would fail adding it up
            raise InputError(f"{path}: the bag's index claims {claimed!r} messages in all; the index is corrupt")
    for conn in reader.connections:
        entry = table.setdefault(conn.topic, {"type": conn.msgtype, "count": 0})
        count = conn.msgcount
        if not isinstance(count, int) or count < 0:  # rosbag2's metadata.yaml is plain text
            raise InputError(f"{path}: the bag's index claims {count!r} messages on {conn.topic}; the index is corrupt")
        entry["count"] += count
        if entry["type"] != conn.msgtype:
            entry["type"] = f"{entry['type']}|{conn.msgtype}"
    total = sum(entry["count"] for entry in table.values())
    size = sum(p.stat().st_size for p in bag_files(bag_paths(path)))
    if total * MIN_BAG_MESSAGE_BYTES > size:
        topic = max(table, key=lambda t: table[t]["count"])
        raise InputError(
            f"{path}: the bag's index claims {total} messages ({table[topic]['count']} on {topic}), more than its "
            f"{size} bytes can hold (a message takes at least {MIN_BAG_MESSAGE_BYTES} byte); the index is forged or corrupt"
        )
    return table


def bag_files(target: Path) -> list[Path]:
    """The files a bag is made of: a ROS 1 (or lone storage) file, or every file of a ROS 2 folder."""
    target = Path(target)
    return [p for p in sorted(target.iterdir()) if p.is_file()] if target.is_dir() else [target]


def stamp_us(stamp) -> float:
    """A ROS time (sec, nanosec) in microseconds."""
    return stamp.sec * 1e6 + stamp.nanosec * 1e-3
