"""M3ED `<seq>_data.h5` + `<seq>_pose_gt.h5`: a streaming reader that yields Scans, and a writer.

The reader holds one sweep at a time (memory O(one sweep)); the writer makes files in M3ED layout.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import h5py
import numpy as np

from ..errors import InputError
from ..limits import MAX_CHUNK_BYTES, MAX_POSES, MAX_TIME_US
from .ouster import MAX_METADATA_BYTES, SensorInfo, decode_sweep, parse_metadata, xyz_lut
from .pose_files import read_pose_file
from .poses import PoseTable, column_poses
from .scan import Scan, fill_column_times, scan_selection
from .source import SkipCounter, check_regular_file, sensor_description, time_range_us
from .validate import (
    DEFAULT_MIN_VALID_COLUMNS,
    OUTSIDE_WINDOW,
    check_min_valid_columns,
    check_second_return,
    check_sweep,
    column_clock,
    sweep_problem,
)

__all__ = ["M3EDDataset", "M3EDWriter", "write_pose_file", "pose_path_for", "read_pose_table"]

DATA_SUFFIX = "_data.h5"
POSE_SUFFIX = "_pose_gt.h5"


def pose_path_for(data_path: str | Path) -> Path:
    """`<seq>_pose_gt.h5` beside `<seq>_data.h5` (or beside `<name>.h5` for other names)."""
    p = Path(data_path)
    stem = p.name[: -len(DATA_SUFFIX)] if p.name.endswith(DATA_SUFFIX) else p.stem
    return p.with_name(stem + POSE_SUFFIX)


# At open, up to PROBE_READS sweeps are decoded to check the metadata against the packets; PROBE_SWEEPS
# of them failing the packet checks in a row means the metadata does not describe the data.
PROBE_READS = 16
PROBE_SWEEPS = 4

# h5py's chunk cache is 1 MiB by default: a file with many sweeps per chunk would decompress the
# whole chunk for every sweep. The reader sizes it to hold one chunk of /ouster/data, within these bounds.
MIN_CHUNK_CACHE_BYTES = 1 << 20
MAX_CHUNK_CACHE_BYTES = 1 << 30


def _open_h5(path: Path, what: str, **cache) -> h5py.File:
    check_regular_file(path, what)
    if not h5py.is_hdf5(path):
        raise InputError(f"{path}: not an HDF5 file (expected {what})")
    try:
        return h5py.File(path, "r", **cache)
    except OSError as exc:
        raise InputError(f"{path}: cannot open as HDF5 ({exc})") from None


# soft links followed while resolving one name (HDF5's own limit, H5L_NUM_LINKS, is 16)
MAX_SOFT_LINK_HOPS = 16


def _object(f: h5py.File, name: str, path: Path, hops: int = 0):
    """The object at `name` (a path from the root), None when absent, reached without leaving the file.

    Each link on the way is looked at before it is followed: an external link (into another file,
    which may be a FIFO that blocks forever, or another drive) is refused, a soft link is resolved
    inside this file by the same rule, and user-defined links are refused.
    """
    obj = f["/"]
    parts = [part for part in name.split("/") if part]
    for k, part in enumerate(parts):
        where = "/" + "/".join(parts[: k + 1])
        link = obj.get(part, getlink=True) if isinstance(obj, h5py.Group) else None
        if link is None:
            return None
        if isinstance(link, h5py.ExternalLink):
            raise InputError(
                f"{path}:{where}: an external link to {link.filename!r}:{link.path}; refused, data must be inside the file"
            )
        if isinstance(link, h5py.SoftLink):
            if hops >= MAX_SOFT_LINK_HOPS:
                raise InputError(f"{path}:{where}: more than {MAX_SOFT_LINK_HOPS} soft links in a row; refused")
            target = link.path if link.path.startswith("/") else f"{obj.name.rstrip('/')}/{link.path}"
            obj = _object(f, target, path, hops + 1)
        elif isinstance(link, h5py.HardLink):
            obj = obj[part]
        else:
            raise InputError(f"{path}:{where}: a user-defined link; refused, data must be inside the file")
    return obj


def _dataset(f: h5py.File, name: str, path: Path) -> h5py.Dataset:
    """The dataset `name`, checked before any element is read: reached by links inside the file
    (`_object`), its data inside the file (no external storage, no virtual sources in other
    files), every declared element stored (`_check_stored`), chunks of at most MAX_CHUNK_BYTES."""
    obj = _object(f, name, path)
    if not isinstance(obj, h5py.Dataset):
        raise InputError(f"{path}: no dataset /{name} (expected an M3ED {'pose' if '/' not in name else 'data'} file)")
    if obj.external:
        raise InputError(
            f"{path}:/{name}: stored in external files ({obj.external[0][0]!r}...); refused, data must be inside the file"
        )
    if obj.is_virtual:
        outside = [src.file_name for src in obj.virtual_sources() if src.file_name != "."]
        if outside:
            raise InputError(
                f"{path}:/{name}: a virtual dataset reading {outside[0]!r}; refused, data must be inside the file"
            )
    if obj.chunks is not None:
        chunk_bytes = math.prod(obj.chunks) * obj.dtype.itemsize
        if chunk_bytes > MAX_CHUNK_BYTES:
            raise InputError(
                f"{path}:/{name}: chunks of {tuple(obj.chunks)} hold {chunk_bytes / 2**20:.0f} MiB uncompressed "
                f"(at most {MAX_CHUNK_BYTES >> 20} MiB); refused: reading one element inflates its whole chunk"
            )
    _check_stored(obj, path)
    return obj


def _read(ds: h5py.Dataset, path: Path, key=()):
    """ds[key]; a read error (a fletcher32 checksum mismatch, a chunk that does not decompress) is bad input."""
    try:
        return ds[key]
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{path}:{ds.name}: cannot be read, the file is damaged ({str(exc)[:120]})") from None


def _check_stored(ds: h5py.Dataset, path: Path) -> None:
    """Refuse a dataset that declares more than the file stores, before any of it is read.

    A shape costs nothing to declare (a 7 KB file can declare 3e8 sweeps): every chunk of a
    chunked dataset must be allocated, a contiguous one must hold all its bytes, and the
    sources of a virtual one must cover it. Unwritten parts would read as fill values, so a
    file that passes holds real data for each declared element, at most one compressed chunk
    per chunk's worth of elements.
    """
    if ds.size == 0:
        return
    shape = tuple(int(n) for n in ds.shape)
    if ds.is_virtual:
        covered = sum(int(src.vspace.get_select_npoints()) for src in ds.virtual_sources())
        stored, needed, what = covered, int(ds.size), "elements mapped by its virtual sources"
    elif ds.chunks is not None:
        needed = math.prod(-(-n // c) for n, c in zip(shape, ds.chunks))
        stored, what = int(ds.id.get_num_chunks()), f"chunks of {tuple(ds.chunks)}"
    else:
        needed, stored, what = int(ds.size) * ds.dtype.itemsize, int(ds.id.get_storage_size()), "bytes"
    if stored < needed:
        raise InputError(
            f"{path}:{ds.name}: declares shape {shape} ({needed} {what}) but the file stores "
            f"{stored}; refused: a truncated or unwritten dataset"
        )


def _chunk_cache_bytes(data: h5py.Dataset) -> int:
    """A chunk cache that holds one chunk of `data` (and at least h5py's default)."""
    if data.chunks is None:
        return MIN_CHUNK_CACHE_BYTES
    nbytes = int(np.prod(data.chunks, dtype=np.int64)) * data.dtype.itemsize
    return int(min(max(nbytes + (nbytes >> 4), MIN_CHUNK_CACHE_BYTES), MAX_CHUNK_CACHE_BYTES))


def _metadata_text(ds: h5py.Dataset, path: Path) -> str:
    """The metadata JSON from a string dataset: bytes or str, scalar or one element, or raw uint8.

    Its size is bounded (MAX_METADATA_BYTES) before it is read: a uint8 dataset by its length, a
    string dataset by holding one string (of at most that many bytes when fixed-length)."""
    name = "/ouster/metadata"
    if ds.dtype == np.uint8:
        if ds.ndim != 1 or ds.size > MAX_METADATA_BYTES:
            raise InputError(
                f"{path}:{name}: uint8 of shape {ds.shape}; expected the JSON text's bytes, at most "
                f"{MAX_METADATA_BYTES} of them"
            )
    elif h5py.check_string_dtype(ds.dtype) is not None or ds.dtype.kind in "SU":
        if ds.size != 1:
            raise InputError(f"{path}:{name}: expected one JSON string, got an array of shape {ds.shape}")
        if ds.dtype.itemsize > MAX_METADATA_BYTES:
            raise InputError(f"{path}:{name}: a string of {ds.dtype.itemsize} bytes (at most {MAX_METADATA_BYTES})")
    else:
        raise InputError(f"{path}:{name}: expected a JSON string, got a {ds.dtype} dataset")
    value = _read(ds, path)
    if isinstance(value, np.ndarray):
        if value.dtype == np.uint8 and value.ndim == 1:
            value = value.tobytes()
        elif value.size == 1:
            value = value.reshape(-1)[0]
        else:
            raise InputError(f"{path}:/ouster/metadata: expected one JSON string, got an array of shape {value.shape}")
    if isinstance(value, (bytes, np.bytes_)):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            raise InputError(f"{path}:/ouster/metadata: not UTF-8 text") from None
    if isinstance(value, str):
        return value
    raise InputError(f"{path}:/ouster/metadata: expected a JSON string, got {type(value).__name__}")


def read_pose_table(pose_path: str | Path) -> PoseTable:
    """M3ED ground truth (`Ln_T_L0`, `ts` in microseconds) as a PoseTable of T_world_sensor.

    Shapes, dtypes and the pose count (at most MAX_POSES) are checked before anything is read."""
    path = Path(pose_path)
    with _open_h5(path, "an M3ED <seq>_pose_gt.h5 pose file") as f:
        matrices, stamps = _dataset(f, "Ln_T_L0", path), _dataset(f, "ts", path)
        for ds in (matrices, stamps):
            if not np.issubdtype(ds.dtype, np.number):
                raise InputError(f"{path}:{ds.name}: expected a numeric dataset, got {ds.dtype}")
            if ds.size == 0:
                raise InputError(f"{path}:{ds.name}: empty; expected at least 2 poses")
        if matrices.ndim != 3 or matrices.shape[1:] != (4, 4):
            raise InputError(f"{path}:/Ln_T_L0: expected shape (M, 4, 4), got {matrices.shape}")
        n_poses = matrices.shape[0]
        if n_poses > MAX_POSES:
            raise InputError(f"{path}:/Ln_T_L0: {n_poses} poses, more than the {MAX_POSES} a pose table may hold")
        if stamps.shape != (n_poses,):
            raise InputError(f"{path}:/ts: expected {n_poses} timestamps (one per pose), got shape {stamps.shape}")
        Ln_T_L0, ts_us = _read(matrices, path), _read(stamps, path)
    return PoseTable.from_inverse(ts_us, Ln_T_L0, source=str(path))


class M3EDDataset(SkipCounter):
    """Streams an M3ED sequence one LiDAR sweep at a time and yields Scans with world poses.

    Per sweep: the packets of `/ouster/data[i]` are decoded; each column's time is its packet
    timestamp (ns / 1000, on the ts_start clock in M3ED). When a sweep's packet timestamps are
    zero or more than a second outside [ts_start, ts_end] (another clock), its column times fall
    back to a linear ramp from ts_start to ts_end by measurement id. Columns that did not arrive
    take the time of their valid neighbours. With `deskew` each column gets the pose
    interpolated at its time (lerp + SLERP); without it every column gets the pose at ts_end.
    Scans whose time range leaves the pose table are skipped and counted in `skipped`
    ("outside_pose_table"), as are sweeps whose chunk cannot be read, decompressed or fails its
    fletcher32 checksum ("corrupt_chunk") and sweeps that fail validation.check_sweep
    ("incomplete_sweep", "no_valid_columns", "bad_packet", "bad_timestamps",
    "too_few_valid_columns", with `min_valid_columns` the least share of valid columns, default
    0.5, "damaged_packets") or whose valid column times lie partly inside and partly outside
    [ts_start, ts_end] +- 1 s ("bad_timestamps").
    At open time the metadata is checked against the data (packet size, packets per sweep x
    columns per packet = the mode's width, and the first sweeps' packets: see
    _check_metadata_fits_packets) and the sweep times: ts_start must not decrease and ts_end
    must not precede ts_start (sweeps in reversed time order are bad input, InputError, never
    reordered or skipped: a file in the wrong order is the wrong file). Every dataset read, in
    the data and the pose file, is checked before it is read (`_dataset`): links out of the
    file, storage outside it, declared-but-unstored elements and chunks over MAX_CHUNK_BYTES
    are refused; a read error in the times, metadata or poses is bad input.
    `start`/`stop`/`step` select sweeps as a Python slice does; `len()` is the selection's size.
    """

    def __init__(
        self,
        data_path,
        pose_path=None,
        deskew: bool = True,
        start: int = 0,
        stop: int | None = None,
        step: int = 1,
        min_valid_columns: float = DEFAULT_MIN_VALID_COLUMNS,
        second_return: bool = False,
    ):
        self.data_path = Path(data_path)
        self.pose_path = Path(pose_path) if pose_path is not None else pose_path_for(self.data_path)
        self.deskew = bool(deskew)
        name = self.data_path.name
        self.name = name[: -len(DATA_SUFFIX)] if name.endswith(DATA_SUFFIX) else self.data_path.stem
        self.skipped: dict[str, int] = {}
        path = self.data_path
        self.min_valid_columns = check_min_valid_columns(min_valid_columns, path)
        with _open_h5(path, "an M3ED <seq>_data.h5 file") as f:
            data = _dataset(f, "ouster/data", path)
            meta = _dataset(f, "ouster/metadata", path)
            if data.ndim != 3 or data.dtype != np.uint8:
                raise InputError(
                    f"{path}:/ouster/data: expected uint8 (sweeps, packets, bytes), got {data.dtype} {data.shape}"
                )
            stamps = {what: _dataset(f, f"ouster/{what}", path) for what in ("ts_start", "ts_end")}
            for what, ts in stamps.items():  # shapes first: reading a declared 3e8 stamps would take GBs
                if ts.shape != data.shape[:1]:
                    raise InputError(
                        f"{path}:/ouster/{what}: expected {data.shape[0]} timestamps (one per sweep), "
                        f"got shape {ts.shape}"
                    )
            ts_start, ts_end = (np.asarray(_read(ts, path)) for ts in stamps.values())
            self.n_sweeps, self.packets_per_sweep, self.packet_stride = (int(n) for n in data.shape)
            self._cache_bytes = _chunk_cache_bytes(data)
            self.info: SensorInfo = parse_metadata(_metadata_text(meta, path), source=f"{path}:/ouster/metadata")
        size = self.info.packet_size
        if self.packet_stride not in (size, size + 1):
            raise InputError(
                f"{path}:/ouster/data: packets of {self.packet_stride} bytes, expected {size} (or {size + 1} with "
                f"M3ED's trailing byte) for {self.info.profile} with {self.info.h} beams"
            )
        if self.packets_per_sweep < 1:
            raise InputError(f"{path}:/ouster/data: no packets per sweep")
        self.second_return = check_second_return(second_return, self.info, path)
        info = self.info
        if self.packets_per_sweep * info.columns_per_packet != info.w:
            raise InputError(
                f"{path}:/ouster/data: {self.packets_per_sweep} packets per sweep x {info.columns_per_packet} columns per "
                f"packet = {self.packets_per_sweep * info.columns_per_packet} columns, but the metadata's lidar_mode "
                f"{info.mode} has {info.w}"
            )
        for what, ts in (("ts_start", ts_start), ("ts_end", ts_end)):
            if (
                not (np.issubdtype(ts.dtype, np.integer) or np.issubdtype(ts.dtype, np.floating))
                or not np.all(np.isfinite(ts))
                or np.any(np.abs(ts) >= MAX_TIME_US)
            ):
                raise InputError(f"{path}:/ouster/{what}: expected finite real timestamps in microseconds")
        self.ts_start_us = ts_start.astype(np.int64)
        self.ts_end_us = ts_end.astype(np.int64)
        _check_sweep_times(path, self.ts_start_us, self.ts_end_us)
        self.indices = range(self.n_sweeps)[scan_selection(path, start, stop, step)]
        if not self.pose_path.exists():
            if pose_path is not None:
                raise InputError(f"{self.pose_path}: no such pose file (given with --poses for {path})")
            raise InputError(
                f"{path}: pose file not found (tried {self.pose_path}); pass --poses to name the <seq>_pose_gt.h5 file"
            )
        # a KITTI pose file's i-th pose is sweep i's at its ts_end, the time --no-deskew places it at
        self.poses = read_pose_file(self.pose_path, scan_times_us=self.ts_end_us, times_from=f"{path}:/ouster/ts_end")
        self._check_metadata_fits_packets()

    def _sweeps(self, indices):
        """(index, packets (P, B) or None when its chunk cannot be read) for each sweep of `indices`."""
        with _open_h5(self.data_path, "an M3ED <seq>_data.h5 file", rdcc_nbytes=self._cache_bytes) as f:
            data = _object(f, "ouster/data", self.data_path)
            for i in indices:
                try:
                    packets = data[i]  # one (P, B) chunk per sweep
                except (OSError, ValueError, RuntimeError):  # h5py: a chunk that fails to decompress or its checksum
                    packets = None
                yield i, packets

    def _check_metadata_fits_packets(self) -> None:
        """Decode the first sweeps and refuse metadata their packets contradict (InputError).

        A sweep whose packets agree with each other but carry valid columns outside the column
        window contradicts `column_window`; when the first PROBE_SWEEPS readable sweeps with valid
        columns (at least 2) all fail the packet checks, the metadata does not describe the packets
        (lidar_mode, udp_profile_lidar, columns_per_packet, pixels_per_column). One damaged sweep
        among good ones is only skipped, when the scans are read.
        """
        info, path = self.info, self.data_path
        failed: list[tuple[int, str]] = []
        for i, packets in self._sweeps(range(min(self.n_sweeps, PROBE_READS))):
            if packets is None:
                continue
            problem = sweep_problem(decode_sweep(packets, info, source=f"{path}:/ouster/data[{i}]"), info, 0.0)
            if problem is None:
                return
            reason, detail = problem
            if reason in ("no_valid_columns", "incomplete_sweep"):
                continue
            if detail.startswith(OUTSIDE_WINDOW):
                raise InputError(
                    f"{path}:/ouster/metadata: column_window {list(info.column_window)} does not fit the data: the "
                    f"packets of sweep {i} carry {detail}"
                )
            failed.append((i, detail))
            if len(failed) >= PROBE_SWEEPS:
                break
        if len(failed) >= 2:
            raise InputError(
                f"{path}:/ouster/metadata: does not describe the packets of /ouster/data (sweeps "
                f"{', '.join(str(i) for i, _ in failed)}: {failed[0][1]}); check lidar_mode, udp_profile_lidar, "
                "columns_per_packet and pixels_per_column"
            )

    def __len__(self) -> int:
        return len(self.indices)

    def input_files(self) -> list[Path]:
        return [self.data_path, self.pose_path]

    def _outside_pose_table(self) -> np.ndarray:
        """(selected,) bool from ts_start/ts_end alone, without decoding any sweep."""
        idx = np.asarray(self.indices, dtype=np.int64)
        t0 = self.ts_start_us[idx] if self.deskew else self.ts_end_us[idx]
        t1 = self.ts_end_us[idx]
        return (t0 < self.poses.t_first_us) | (t1 > self.poses.t_last_us)

    def describe(self) -> dict:
        """What `apgame-eval info` prints: sensor, sweeps, duration, pose coverage, skips."""
        info = self.info
        outside = self._outside_pose_table()
        duration_s = float(self.ts_end_us[-1] - self.ts_start_us[0]) * 1e-6 if self.n_sweeps else 0.0
        pose_span_s = (self.poses.t_last_us - self.poses.t_first_us) * 1e-6
        in_table = (self.ts_end_us >= self.poses.t_first_us) & (self.ts_start_us <= self.poses.t_last_us)
        return {
            "file": str(self.data_path),
            "format": "M3ED HDF5",
            "sensor": sensor_description(info),
            "mode": info.mode,
            "profile": info.profile,
            "beams": info.h,
            "columns": info.w,
            "packets": {
                "per_sweep": self.packets_per_sweep,
                "bytes_each": self.packet_stride,
                "packet_size": info.packet_size,
            },
            "sweeps": self.n_sweeps,
            "selected_scans": len(self),
            "time_us": time_range_us(self.ts_start_us[0], self.ts_end_us[-1]) if self.n_sweeps else None,
            "duration_s": duration_s,
            "pose_file": str(self.pose_path),
            "poses": len(self.poses),
            "pose_rate_hz": (len(self.poses) - 1) / pose_span_s if pose_span_s > 0 else 0.0,
            "pose_time_us": time_range_us(self.poses.t_first_us, self.poses.t_last_us),
            "pose_coverage": {"sweeps_overlapping": int(in_table.sum()), "sweeps": self.n_sweeps},
            "deskew": self.deskew,
            "scans_outside_pose_table": int(outside.sum()),
            "scans_to_evaluate": int(len(self) - outside.sum()),
        }

    def _column_times_us(self, sweep, ts_start_us: float, ts_end_us: float) -> np.ndarray | None:
        """Column times in us; None (skip as bad_timestamps) when they are partly off the clock."""
        w = self.info.w
        ramp = ts_start_us + (ts_end_us - ts_start_us) * np.arange(w) / max(w - 1, 1)
        ok = sweep.column_valid
        if not ok.any():
            return ramp
        t = sweep.timestamps_ns.astype(np.float64) * 1e-3
        clock = column_clock(t[ok], ts_start_us, ts_end_us)
        if clock == "mixed":
            return None
        if clock == "outside":
            return ramp
        return fill_column_times(t, ok)

    def __iter__(self):
        self.skipped = {}
        info = self.info
        direction, offset = xyz_lut(info)
        for i, packets in self._sweeps(self.indices):
            source = f"{self.data_path}:/ouster/data[{i}]"
            if packets is None:
                self._skip("corrupt_chunk")
                continue
            sweep = decode_sweep(packets, info, source=source, second=self.second_return)
            reason = check_sweep(sweep, info, self.min_valid_columns)
            if reason is not None:
                self._skip(reason)
                continue
            ts_start_us, ts_end_us = int(self.ts_start_us[i]), int(self.ts_end_us[i])
            column_ts_us = self._column_times_us(sweep, float(ts_start_us), float(ts_end_us))
            if column_ts_us is None:
                self._skip("bad_timestamps")
                continue
            poses_per_column = column_poses(self.poses, column_ts_us, ts_end_us, self.deskew)
            if poses_per_column is None:
                self._skip("outside_pose_table")
                continue
            yield Scan(
                index=int(i),
                ts_start_us=ts_start_us,
                ts_end_us=ts_end_us,
                xyz=sweep.xyz,
                range_m=sweep.range_m,
                valid=sweep.valid,
                column_ts_us=column_ts_us,
                column_poses=poses_per_column,
                lut_direction=direction,
                lut_offset=offset,
                column_valid=sweep.column_valid,
                extra=sweep.scan_extra(),
            )


def _check_sweep_times(path: Path, ts_start: np.ndarray, ts_end: np.ndarray) -> None:
    """ts_start non-decreasing and ts_end >= ts_start, else InputError naming the first bad sweep."""
    back = np.nonzero(np.diff(ts_start) < 0)[0]
    if back.size:
        i = int(back[0]) + 1
        raise InputError(
            f"{path}:/ouster/ts_start: sweeps in reversed time order (sweep {i} starts at {int(ts_start[i])} us, "
            f"before sweep {i - 1} at {int(ts_start[i - 1])} us); expected non-decreasing start times"
        )
    inverted = np.nonzero(ts_end < ts_start)[0]
    if inverted.size:
        i = int(inverted[0])
        raise InputError(
            f"{path}:/ouster/ts_end: sweep {i} ends at {int(ts_end[i])} us, before its start {int(ts_start[i])} us"
        )


class M3EDWriter:
    """Writes `<out_prefix>_data.h5` in M3ED layout, one sweep at a time.

    `/ouster/data` (S, P, packet_size + 1) uint8 with M3ED's trailing zero byte, chunks
    (1, P, B), lzf; `/ouster/ts_start`, `/ouster/ts_end` int64 microseconds; `/ouster/metadata`
    the JSON text. The file is written under a `.partial` name and renamed on a clean close,
    so an interrupted write never leaves a file that looks complete. Use as a context manager.
    """

    def __init__(
        self, out_prefix, metadata_text: str, packet_size: int, packets_per_sweep: int, attrs: dict | None = None
    ):
        self.data_path = Path(f"{out_prefix}{DATA_SUFFIX}")
        self._tmp_path = self.data_path.with_name(self.data_path.name + ".partial")
        self.metadata_text = metadata_text
        self.packet_size = int(packet_size)
        self.packets_per_sweep = int(packets_per_sweep)
        self.attrs = dict(attrs or {})
        self.n_sweeps = 0
        self._file: h5py.File | None = None

    def __enter__(self) -> M3EDWriter:
        self.data_path.parent.mkdir(parents=True, exist_ok=True)
        f = h5py.File(self._tmp_path, "w")
        self._file = f
        for key, value in self.attrs.items():
            f.attrs[key] = value
        g = f.create_group("ouster")
        g.create_dataset("metadata", data=self.metadata_text)
        P, B = self.packets_per_sweep, self.packet_size + 1
        self._data = g.create_dataset(
            "data", shape=(0, P, B), maxshape=(None, P, B), dtype=np.uint8, chunks=(1, P, B), compression="lzf"
        )
        self._ts_start = g.create_dataset("ts_start", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(4096,))
        self._ts_end = g.create_dataset("ts_end", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(4096,))
        return self

    def write_sweep(self, packets: np.ndarray, ts_start_us: int, ts_end_us: int) -> None:
        """Append one sweep's packets (P, packet_size) uint8 and its start / end time in us."""
        if self._file is None:
            raise RuntimeError("M3EDWriter.write_sweep outside its `with` block")
        packets = np.asarray(packets)
        if packets.dtype != np.uint8 or packets.shape != (self.packets_per_sweep, self.packet_size):
            raise ValueError(
                f"write_sweep: expected uint8 packets of shape ({self.packets_per_sweep}, {self.packet_size}), "
                f"got {packets.dtype} {packets.shape}"
            )
        n = self.n_sweeps
        row = np.zeros((self.packets_per_sweep, self.packet_size + 1), np.uint8)
        row[:, : self.packet_size] = packets
        self._data.resize(n + 1, axis=0)
        self._data[n] = row
        for ds, value in ((self._ts_start, ts_start_us), (self._ts_end, ts_end_us)):
            ds.resize(n + 1, axis=0)
            ds[n] = int(value)
        self.n_sweeps = n + 1

    def __exit__(self, exc_type, exc, tb) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.close()
        if exc_type is None:
            os.replace(self._tmp_path, self.data_path)
        else:
            self._tmp_path.unlink(missing_ok=True)


def write_pose_file(path, ts_us, Ln_T_L0) -> Path:
    """Write an M3ED `<seq>_pose_gt.h5`: `Ln_T_L0` float64 (M, 4, 4) and `ts` float64 (M,) us.

    Written under a `.partial` name and renamed when complete.
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset("Ln_T_L0", data=np.asarray(Ln_T_L0, dtype=np.float64))
            f.create_dataset("ts", data=np.asarray(ts_us, dtype=np.float64).reshape(-1))
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
