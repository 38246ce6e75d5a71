"""KITTI-style scan folders as a scan source: `velodyne/*.bin` (or `.npy`, `.ply`), `times.txt`, poses.

Each scan is a point cloud without per-point times, placed with the one pose at its times.txt time.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError, printable
from ..limits import (
    MAX_BEAM_RESIDUAL_SPACINGS,
    MAX_CALIB_BYTES,
    MAX_CLOUD_POINTS,
    MAX_FOLDER_SCANS,
    MAX_OFF_MODEL_SHARE,
    MAX_PLY_HEADER_BYTES,
    MAX_TIMES_TEXT_BYTES,
)
from .pose_files import (
    KITTI_COLUMNS,
    check_rotations,
    kitti_matrices,
    read_kitti_pose_table,
    read_number_table,
    read_pose_file,
    read_text,
    seconds_to_us,
)
from .poses import PoseTable
from .scan import Scan, scan_selection
from .source import SkipCounter, check_regular_file, time_range_us
from .validate import check_second_return

__all__ = [
    "KittiFolderDataset",
    "convert_kitti_folder",
    "is_kitti_folder",
    "read_scan_points",
    "SCAN_FOLDER",
    "SCAN_SUFFIXES",
]

SCAN_FOLDER = "velodyne"
TIMES_FILE = "times.txt"
CALIB_FILE = "calib.txt"
POSES_FILE = "poses.txt"
SCAN_SUFFIXES = (".bin", ".npy", ".ply")
BIN_POINT_BYTES = 16  # float32 x y z intensity
NOT_A_BAG = "a KITTI folder's scans and poses are files"  # why bag-only options are refused


def is_kitti_folder(path: str | Path) -> bool:
    """A folder with a `velodyne/` scan folder or a `times.txt` (the reader says what is missing)."""
    p = Path(path)
    return p.is_dir() and ((p / SCAN_FOLDER).is_dir() or (p / TIMES_FILE).is_file())


# ------------------------------------------------------------------ one scan file


def _bin_layout(path: Path) -> int:
    """Points of a .bin scan, from its size."""
    size = os.stat(path).st_size
    if size % BIN_POINT_BYTES:
        raise InputError(
            f"{path}: {size} bytes, not a whole number of {BIN_POINT_BYTES}-byte points (float32 x y z intensity)"
        )
    if size // BIN_POINT_BYTES > MAX_CLOUD_POINTS:
        raise InputError(f"{path}: {size // BIN_POINT_BYTES} points, more than the {MAX_CLOUD_POINTS} a scan may hold")
    return size // BIN_POINT_BYTES


def _read_bin(path: Path) -> np.ndarray:
    _bin_layout(path)
    return np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3]


def _npy_layout(path: Path) -> tuple[tuple, bool, np.dtype, int]:
    """(shape, fortran order, dtype, data offset) of a .npy scan, from its header, checked against its size."""
    with open(path, "rb") as f:
        try:
            version = np.lib.format.read_magic(f)
            read_header = (
                np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            )
            shape, fortran, dtype = read_header(f)  # numpy bounds the header (10,000 bytes)
        except (ValueError, OSError, SyntaxError) as exc:
            raise InputError(f"{path}: not a .npy array file ({printable(str(exc)[:100])})") from None
        offset = f.tell()
    if dtype not in (np.dtype("<f4"), np.dtype("<f8"), np.dtype(">f4"), np.dtype(">f8")):
        raise InputError(f"{path}: a .npy of {dtype}; expected float32 or float64 points")
    if len(shape) != 2 or shape[1] not in (3, 4):
        raise InputError(f"{path}: a .npy of shape {shape}; expected (N, 3) or (N, 4) points")
    if shape[0] > MAX_CLOUD_POINTS:
        raise InputError(f"{path}: {shape[0]} points, more than the {MAX_CLOUD_POINTS} a scan may hold")
    needed = offset + shape[0] * shape[1] * dtype.itemsize
    if os.stat(path).st_size < needed:
        raise InputError(f"{path}: declares {shape} but holds {os.stat(path).st_size} bytes of {needed}; truncated")
    return shape, fortran, dtype, offset


def _read_npy(path: Path) -> np.ndarray:
    shape, fortran, dtype, offset = _npy_layout(path)
    values = np.fromfile(path, dtype=dtype, count=shape[0] * shape[1], offset=offset)
    values = values.reshape(shape[::-1]).T if fortran else values.reshape(shape)
    return values[:, :3]


PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


def _ply_header_lines(path: Path) -> tuple[list[str], int]:
    """The header's lines (after `ply`, before `end_header`) and the body's offset in bytes."""
    with open(path, "rb") as f:
        head = f.read(MAX_PLY_HEADER_BYTES)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(
            f"{path}: not a PLY file (no 'ply' ... 'end_header' in its first {MAX_PLY_HEADER_BYTES} bytes)"
        )
    newline = head.find(b"\n", end)
    if newline < 0:
        raise InputError(f"{path}: PLY header ends without a newline after end_header")
    return head[:end].decode("ascii", errors="replace").splitlines()[1:], newline + 1


def _ply_vertex_count(path: Path, words: list[str], count, props) -> int:
    if count is not None or props:
        raise InputError(f"{path}: PLY header declares the vertex element twice")
    try:
        return int(words[2])
    except ValueError:
        raise InputError(f"{path}: PLY vertex count {printable(words[2])!r} is not a number") from None


def _ply_header(path: Path) -> tuple[str, int, list[tuple[str, str]], int]:
    """(format, vertex count, vertex properties (name, numpy type), body offset) of a .ply file whose
    first element is the vertices, each of scalar properties (x, y, z among them)."""
    lines, offset = _ply_header_lines(path)
    fmt, count, props, element = None, None, [], None
    for line in lines:
        words = line.split()
        if words[:1] == ["format"] and len(words) >= 2:
            fmt = words[1]
        elif words[:1] == ["element"] and len(words) == 3:
            element = words[1]
            if element == "vertex":
                count = _ply_vertex_count(path, words, count, props)
            elif count is None:
                raise InputError(
                    f"{path}: PLY element {printable(element)!r} before the vertices; expected vertices first"
                )
        elif words[:1] == ["property"] and element == "vertex":
            if len(words) != 3 or words[1] not in PLY_TYPES:
                raise InputError(f"{path}: PLY vertex property {printable(line.strip())!r}; expected a scalar number")
            props.append((words[2], PLY_TYPES[words[1]]))
    if fmt not in ("binary_little_endian", "ascii"):
        raise InputError(f"{path}: PLY format {printable(fmt)!r}; expected binary_little_endian or ascii")
    if count is None or not all(axis in [name for name, _ in props] for axis in "xyz"):
        raise InputError(f"{path}: PLY without a vertex element of x, y, z properties")
    if not 0 <= count <= MAX_CLOUD_POINTS:
        raise InputError(f"{path}: {count} PLY vertices; expected 0 to {MAX_CLOUD_POINTS} points")
    return fmt, count, props, offset


def _ply_layout(path: Path) -> tuple[str, int, list[tuple[str, str]], int]:
    """_ply_header, with a binary body's size checked against the declared vertices."""
    fmt, count, props, offset = _ply_header(path)
    size = os.stat(path).st_size
    if fmt == "binary_little_endian":
        itemsize = sum(np.dtype(kind).itemsize for _, kind in props)
        if size < offset + count * itemsize:
            raise InputError(
                f"{path}: declares {count} vertices of {itemsize} bytes, but holds "
                f"{size - offset} bytes after the header; truncated"
            )
    return fmt, count, props, offset


def _read_ply(path: Path) -> np.ndarray:
    fmt, count, props, offset = _ply_layout(path)
    names = [name for name, _ in props]
    size = os.stat(path).st_size
    if fmt == "binary_little_endian":
        dtype = np.dtype([(name, "<" + kind) for name, kind in props])
        vertices = np.fromfile(path, dtype=dtype, count=count, offset=offset)
        return np.stack([vertices[axis].astype(np.float64) for axis in "xyz"], axis=1)
    # ascii: a number is at least 2 bytes ("0 "), so a file larger than this cannot be all vertices
    limit = offset + count * len(props) * 64 + 4096
    if size > limit:
        raise InputError(f"{path}: {size} bytes for {count} ASCII PLY vertices; refused (at most {limit})")
    with open(path, "rb") as f:
        f.seek(offset)
        body = f.read().decode("ascii", errors="replace").split()
    if len(body) < count * len(props):
        raise InputError(f"{path}: declares {count} vertices of {len(props)} numbers but holds {len(body)} numbers")
    try:
        values = np.array(body[: count * len(props)], dtype=np.float64).reshape(count, len(props))
    except ValueError:
        raise InputError(f"{path}: ASCII PLY vertices hold something that is not a number") from None
    return values[:, [names.index(axis) for axis in "xyz"]]


READERS = {".bin": _read_bin, ".npy": _read_npy, ".ply": _read_ply}
LAYOUTS = {".bin": _bin_layout, ".npy": _npy_layout, ".ply": _ply_layout}


def check_scan_file(path: Path) -> None:
    """A regular file whose size or header declares a readable scan (InputError otherwise), not read."""
    check_regular_file(path, "a scan file")
    LAYOUTS[path.suffix](path)


def read_scan_points(path) -> np.ndarray:
    """The (N, 3) float64 points of one scan file (.bin KITTI float32 x y z i, .npy (N, 3|4), .ply).

    Sizes are checked against what the file holds before anything is read (InputError)."""
    path = Path(path)
    check_regular_file(path, "a scan file")
    reader = READERS.get(path.suffix)
    if reader is None:
        raise InputError(f"{path}: not a scan file; expected one of {', '.join(SCAN_SUFFIXES)}")
    return np.asarray(reader(path), dtype=np.float64)


def cloud_returns(points: np.ndarray) -> np.ndarray:
    """The returns of a scan's points: finite ones off the origin (a point at 0 is no return)."""
    return points[np.all(np.isfinite(points), axis=1) & np.any(points != 0, axis=1)]


# ------------------------------------------------------------------ the folder


def _scan_order(name: str):
    """Natural order: KITTI's 000000.bin by number, other names by their digit runs."""
    return [(0, int(part), "") if part.isdigit() else (1, 0, part) for part in re.split(r"(\d+)", name) if part]


def list_scan_files(folder: Path) -> list[Path]:
    """The scan files of `folder` (one kind of SCAN_SUFFIXES), in natural name order."""
    if not folder.is_dir():
        raise InputError(f"{folder}: no scan folder (expected {SCAN_FOLDER}/ with *.bin, *.npy or *.ply scans)")
    by_kind: dict[str, list[Path]] = {}
    with os.scandir(folder) as entries:
        for entry in entries:
            suffix = Path(entry.name).suffix
            if suffix in SCAN_SUFFIXES:
                by_kind.setdefault(suffix, []).append(Path(entry.path))
                if sum(len(v) for v in by_kind.values()) > MAX_FOLDER_SCANS:
                    raise InputError(f"{folder}: more than {MAX_FOLDER_SCANS} scan files; refused")
    if not by_kind:
        raise InputError(f"{folder}: no *.bin, *.npy or *.ply scans")
    if len(by_kind) > 1:
        counts = ", ".join(f"{len(v)} {k}" for k, v in sorted(by_kind.items()))
        raise InputError(f"{folder}: scans of several kinds ({counts}); expected one kind per folder")
    (files,) = by_kind.values()
    return sorted(files, key=lambda p: _scan_order(p.name))


def read_times_us(path: Path) -> np.ndarray:
    """times.txt: one time in seconds a line, strictly increasing, as whole microseconds."""
    values, lines = read_number_table(
        path, "times file (one time in seconds a line)", MAX_TIMES_TEXT_BYTES, MAX_FOLDER_SCANS
    )
    if len(values) == 0:
        raise InputError(f"{path}: no times; expected one time in seconds a line, one per scan")
    if values.shape[1] != 1:
        raise InputError(f"{path}:{lines[0]}: {values.shape[1]} numbers; expected one time in seconds a line")
    ts_us = np.rint(seconds_to_us(path, lines, values[:, 0]))
    back = np.nonzero(np.diff(ts_us) <= 0)[0]
    if back.size:
        k = int(back[0]) + 1
        raise InputError(
            f"{path}:{lines[k]}: time {values[k, 0]:.17g} s is not after line {lines[k - 1]} "
            f"({values[k - 1, 0]:.17g} s); expected strictly increasing times, one per scan"
        )
    return ts_us


def read_calib_tr(path: Path) -> np.ndarray:
    """calib.txt's `Tr:` (12 numbers, LiDAR to camera 0: the KITTI pose frame) as a 4x4 rigid transform."""
    text = read_text(path, "KITTI calib.txt", MAX_CALIB_BYTES)
    for number, line in enumerate(text.splitlines(), start=1):
        key, _, rest = line.partition(":")
        if key.strip() not in ("Tr", "Tr_velo_to_cam"):
            continue
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise InputError(f"{path}:{number}: Tr holds something that is not a number") from None
        if values.shape != (KITTI_COLUMNS,) or not np.all(np.isfinite(values)):
            raise InputError(f"{path}:{number}: Tr has {values.size} numbers; expected {KITTI_COLUMNS} finite ones")
        T = kitti_matrices(values[None])
        check_rotations(path, np.array([number]), T)
        return T[0]
    raise InputError(f"{path}: no 'Tr:' line (the LiDAR-to-camera transform KITTI poses need)")


class KittiFolderDataset(SkipCounter):
    """Scans of a KITTI-style folder, with the interface of M3EDDataset.

    FOLDER/velodyne/ holds one scan a file, all .bin (KITTI: float32 x y z intensity), all .npy
    ((N, 3) or (N, 4) float32/float64) or all .ply (binary little endian or ascii, x y z), taken in
    natural name order; FOLDER/times.txt one time in seconds per scan (kept to the microsecond).
    Poses: `pose_path` (an M3ED pose h5, TUM or KITTI file; a KITTI file has one pose per scan at
    the times.txt times), else FOLDER/poses.txt (KITTI). The pose frame follows the KITTI odometry
    convention: poses P_i are of the left camera and calib.txt's `Tr` takes LiDAR points into it,
    so T_world_lidar = P_i @ Tr; `extrinsic` (a file of 16 numbers, as for bags) replaces Tr, and
    without either the poses are the LiDAR's own (identity, said once in `notes`).
    No point carries a time, so scans are never deskewed: every point of scan i is placed with the
    pose at times.txt's t_i (interpolated, never extrapolated; scans outside the pose table are
    skipped as "outside_pose_table"). Points that are not finite or sit at the origin (no return)
    are dropped; a scan left without points is skipped as "empty_cloud". Every file's size and header
    is checked at open (InputError); a body that does not match them (an ASCII .ply with words among
    its numbers, a file changed since) is skipped as "unreadable_scan". A scan is an
    unorganised cloud (1, N): each point its own column, no beam model.
    """

    def __init__(
        self,
        path,
        pose_path=None,
        deskew: bool = True,
        start: int = 0,
        stop: int | None = None,
        step: int = 1,
        extrinsic=None,
        second_return: bool = False,
        **ignored,
    ):
        from .rosbag.poses import load_extrinsic

        # min_valid_columns (sweep columns) has no meaning for point clouds: every run passes it
        ignored.pop("min_valid_columns", None)
        self.path = Path(path)
        if ignored:
            raise InputError(f"{self.path}: option(s) {', '.join(sorted(ignored))} do not apply to KITTI folders")
        check_second_return(second_return, None, self.path)  # a cloud carries one return
        self.name = self.path.resolve().name
        self.skipped: dict[str, int] = {}
        self.info = None
        self.deskew = False
        self.requested_deskew = bool(deskew)
        self.indices = None
        self.scan_files = list_scan_files(self.path / SCAN_FOLDER)
        self.scan_kind = self.scan_files[0].suffix
        for scan_file in self.scan_files:  # sizes and headers, so that a bad file stops the run before it starts
            check_scan_file(scan_file)
        self.times_path = self.path / TIMES_FILE
        if not self.times_path.exists():
            raise InputError(f"{self.path}: no {TIMES_FILE} (one time in seconds per scan file of {SCAN_FOLDER}/)")
        self.ts_us = read_times_us(self.times_path)
        if len(self.ts_us) != len(self.scan_files):
            raise InputError(
                f"{self.times_path}: {len(self.ts_us)} times for {len(self.scan_files)} scan files in "
                f"{self.path / SCAN_FOLDER}; expected one time per scan"
            )
        self.indices = range(len(self.scan_files))[scan_selection(self.path, start, stop, step)]
        self.notes = [
            f"{self.path}: KITTI scans carry no per-point times; every scan is placed with one pose (no deskew)"
        ]
        self.calib_path = self.path / CALIB_FILE
        self._extrinsic_arg = extrinsic
        if extrinsic is not None:
            self.extrinsic, self.extrinsic_source = load_extrinsic(extrinsic), f"--extrinsic {extrinsic}"
        elif self.calib_path.exists():
            self.extrinsic, self.extrinsic_source = read_calib_tr(self.calib_path), f"Tr of {self.calib_path}"
        else:
            self.extrinsic, self.extrinsic_source = None, "identity (no calib.txt)"
            self.notes.append(
                f"{self.path}: no {CALIB_FILE}; the poses are taken as the LiDAR's own (identity extrinsic)"
            )
        self.pose_path = Path(pose_path) if pose_path is not None else self.path / POSES_FILE
        self.poses = self._read_poses(pose_path is not None)

    def _read_poses(self, given: bool) -> PoseTable:
        if not self.pose_path.exists():
            if given:
                raise InputError(f"{self.pose_path}: no such pose file (given with --poses for {self.path})")
            raise InputError(f"{self.path}: no {POSES_FILE}; pass --poses FILE (TUM, KITTI or M3ED pose h5)")
        if given:
            table = read_pose_file(self.pose_path, scan_times_us=self.ts_us, times_from=str(self.times_path))
        else:  # the folder's own poses.txt is KITTI by definition: refused, not guessed, otherwise
            table = read_kitti_pose_table(self.pose_path, self.ts_us, str(self.times_path))
        if self.extrinsic is None:
            return table
        return PoseTable(table.ts_us, table.T @ self.extrinsic, source=table.source)

    def __len__(self) -> int:
        return len(self.indices)

    def input_files(self) -> list[Path]:
        # the scan folder as one entry (config.json sums its size): a record per scan would make a
        # long drive's config.json larger than the 1 MiB that plot and compare read
        files = [self.path / SCAN_FOLDER, self.times_path, self.pose_path]
        if self._extrinsic_arg is not None:
            files.append(Path(self._extrinsic_arg))
        elif self.calib_path.exists():
            files.append(self.calib_path)
        return files

    def _outside(self) -> np.ndarray:
        t = self.ts_us[np.asarray(self.indices, dtype=np.int64)]
        return (t < self.poses.t_first_us) | (t > self.poses.t_last_us)

    def describe(self) -> dict:
        """What `apgame-eval info` prints: scans, times, the pose source and frame, coverage."""
        outside = self._outside()
        span_s = (self.poses.t_last_us - self.poses.t_first_us) * 1e-6
        return {
            "file": str(self.path),
            "format": f"KITTI scan folder ({SCAN_FOLDER}/*{self.scan_kind})",
            "scans": len(self.scan_files),
            "selected_scans": len(self),
            "time_us": time_range_us(self.ts_us[0], self.ts_us[-1]),
            "duration_s": float(self.ts_us[-1] - self.ts_us[0]) * 1e-6,
            "pose_file": str(self.pose_path),
            "poses": len(self.poses),
            "pose_rate_hz": (len(self.poses) - 1) / span_s if span_s > 0 else 0.0,
            "pose_time_us": time_range_us(self.poses.t_first_us, self.poses.t_last_us),
            "extrinsic": self.extrinsic_source,
            "deskew": "no (KITTI scans carry no per-point times)",
            "scans_outside_pose_table": int(outside.sum()),
            "scans_to_evaluate": int(len(self) - outside.sum()),
        }

    def __iter__(self):
        self.skipped = {}
        for i in self.indices:
            t_us = float(self.ts_us[i])
            if not self.poses.covers(t_us, t_us):
                self._skip("outside_pose_table")
                continue
            try:
                points = read_scan_points(self.scan_files[i])
            except InputError:  # a body its checked header does not describe, as M3ED's corrupt chunks
                self._skip("unreadable_scan")
                continue
            points = cloud_returns(points)
            if len(points) == 0:
                self._skip("empty_cloud")
                continue
            n = len(points)
            yield Scan(
                index=int(i),
                ts_start_us=int(t_us),
                ts_end_us=int(t_us),
                xyz=np.ascontiguousarray(points[None]),
                range_m=np.linalg.norm(points, axis=1)[None],
                valid=np.ones((1, n), dtype=bool),
                column_ts_us=np.full(n, t_us),
                column_poses=np.repeat(self.poses.interpolate([t_us]), n, axis=0),
                extra={"file": str(self.scan_files[i])},
            )


# ------------------------------------------------------------------ convert to M3ED


@dataclass
class CloudPixels:
    """One cloud through a sensor's beam model: its range image and what became of its points."""

    range_mm: np.ndarray  # (h, w) int64, measurement order, 0 = no return
    kept: int
    off_model: int  # further off every beam than MAX_BEAM_RESIDUAL_SPACINGS, outside the column window or range
    collisions: int  # on the model, but another point of the cloud took the pixel nearer
    max_error_mm: float  # the largest distance of a kept point from where the pixel decodes to


def cloud_pixels(points_m: np.ndarray, info) -> CloudPixels:
    """The range image `info`'s sensor would have sent for a cloud of sensor-frame returns (N, 3) m.

    Each point goes to the pixel whose beam it lies nearest in angle (ouster.lut.pixels_of_points),
    at its range along that beam rounded to the profile's range step. A point is off the model when
    its angle off that beam exceeds MAX_BEAM_RESIDUAL_SPACINGS of the beam's altitude spacing or of
    a column, its column lies outside the column window, or its range does not fit the profile's
    range field; of points sharing a pixel the nearest is kept (a first return).
    """
    from .ouster import layout_for, window_mask, xyz_lut
    from .ouster.lut import pixels_of_points

    layout = layout_for(info)
    step_mm = 1 << layout.range_shift
    px = pixels_of_points(points_m, info)
    # a range past the profile's field (up to inf, for a float32-max coordinate) is off the model: held
    # just past the field before the integer cast, which it would otherwise overflow
    past_field = float(int(layout.range_mask) + 1)
    steps = np.rint(np.nan_to_num(px["range_mm"] / step_mm, nan=past_field, posinf=past_field, neginf=0.0))
    range_mm = np.clip(steps, 0.0, past_field).astype(np.int64) * step_mm
    on_model = (
        (px["altitude_residual"] <= MAX_BEAM_RESIDUAL_SPACINGS)
        & (px["column_residual"] <= MAX_BEAM_RESIDUAL_SPACINGS)
        & window_mask(info)[px["column"]]
        & (range_mm >= step_mm)
        & (range_mm <= int(layout.range_mask) * step_mm)
    )
    pixel = (px["beam"] * info.w + px["column"])[on_model]
    ranges = range_mm[on_model]
    order = np.lexsort((ranges, pixel))  # by pixel, the nearest first
    first = np.ones(order.size, bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    kept = order[first]
    image = np.zeros(info.h * info.w, np.int64)
    image[pixel[kept]] = ranges[kept]
    direction, offset = xyz_lut(info)
    beam, column = np.divmod(pixel[kept], info.w)
    decoded = ranges[kept, None] * 0.001 * direction[beam, column] + offset[beam, column]
    error_mm = np.linalg.norm(decoded - np.asarray(points_m)[on_model][kept], axis=1) * 1000.0
    return CloudPixels(
        range_mm=image.reshape(info.h, info.w),
        kept=int(kept.size),
        off_model=int(np.count_nonzero(~on_model)),
        collisions=int(order.size - kept.size),
        max_error_mm=float(error_mm.max(initial=0.0)),
    )


# the reader's column times are float64(stamp ns) * 1e-3: a stamp within this many ns of t_us * 1000
# makes them t_us exactly (at clock times since 1970 one stamp in seven needs a nudge of up to 256 ns)
STAMP_SEARCH_NS = 500


def column_stamp_ns(t_us: int) -> int:
    """The packet timestamp (ns) of a column at whole microsecond `t_us`, as near t_us * 1000 as the
    M3ED reader's arithmetic allows it to read back exactly t_us; 0 (no sensor time, so the reader
    takes ts_start..ts_end) for a time the unsigned 64-bit stamp cannot carry (before 0, after 2554)."""
    base = int(t_us) * 1000
    if t_us <= 0 or base + STAMP_SEARCH_NS >= 1 << 64:
        return 0
    for nudge in sorted(range(-STAMP_SEARCH_NS, STAMP_SEARCH_NS + 1), key=abs):
        if float(np.float64(np.uint64(base + nudge)) * 1e-3) == float(t_us):
            return base + nudge
    return base


def convert_kitti_folder(
    path, out_prefix, metadata_path=None, pose_path=None, extrinsic=None, quiet: bool = True, **others
) -> dict:
    """Write a KITTI folder as `<out_prefix>_data.h5` + `<out_prefix>_pose_gt.h5` (M3ED layout), its
    clouds as the packets of the sensor `metadata_path` describes (the Ouster metadata JSON of the
    sensor that took them).

    Scan i becomes sweep i (scans unreadable, empty or left without a kept point: all-zero packets,
    which every reader skips): each return (KittiFolderDataset's points, before its pose) through
    cloud_pixels, every column in the column window valid with the scan's times.txt time
    (column_stamp_ns), ts_start = ts_end = it, so that no reader deskews it. The pose file holds the
    folder reader's pose table (KITTI poses @ Tr, or --poses) inverted: the M3ED reader's poses are
    T_world_sensor and its points the sensor frame the clouds are in (the LUT applies
    lidar_to_sensor), so each scan lands where the folder run puts it. More than
    MAX_OFF_MODEL_SHARE of the points off the model is an InputError and nothing is written.
    Returns a summary dict.
    """
    from ..progress import progress
    from . import _refuse_bag_options
    from .m3ed import M3EDWriter, write_pose_file
    from .ouster import MAX_METADATA_BYTES, encode_sweep, parse_metadata
    from .poses import invert_rigid
    from .source import read_bounded_text

    path = Path(path)
    _refuse_bag_options(path, others, keep=(), what=NOT_A_BAG)  # as run and info refuse them
    if others:
        raise TypeError(f"convert_kitti_folder: unknown options {sorted(others)}")
    if metadata_path is None:
        raise InputError(
            f"{path}: a KITTI folder holds point clouds, which become Ouster packets only through the beam "
            "model they were taken with; pass --metadata SENSOR.json (the Ouster metadata of that sensor)"
        )
    ds = KittiFolderDataset(path, pose_path=pose_path, extrinsic=extrinsic)
    metadata_path = Path(metadata_path)
    text = read_bounded_text(metadata_path, "the --metadata JSON file", MAX_METADATA_BYTES)
    info = parse_metadata(text, source=str(metadata_path))
    blank = np.zeros((info.packets_per_frame, info.packet_size), np.uint8)
    counts = {"kept": 0, "off_model": 0, "collisions": 0, "blank_scans": 0}
    max_error_mm = 0.0
    with M3EDWriter(out_prefix, text, info.packet_size, info.packets_per_frame) as writer:
        bar = progress(range(len(ds.scan_files)), desc="convert", quiet=quiet, unit="scan")
        try:
            for i in bar:
                t_us = int(ds.ts_us[i])
                try:
                    points = cloud_returns(read_scan_points(ds.scan_files[i]))
                except InputError:  # as the reader: a body its checked header does not describe
                    points = np.zeros((0, 3))
                cloud = cloud_pixels(points, info)
                for key in ("kept", "off_model", "collisions"):
                    counts[key] += getattr(cloud, key)
                max_error_mm = max(max_error_mm, cloud.max_error_mm)
                if cloud.kept == 0:
                    counts["blank_scans"] += 1
                    writer.write_sweep(blank, t_us, t_us)
                    continue
                stamps_ns = np.full(info.w, column_stamp_ns(t_us), np.uint64)
                writer.write_sweep(encode_sweep(cloud.range_mm, info, stamps_ns, frame_id=i % (1 << 16)), t_us, t_us)
        finally:
            bar.close()
        total = counts["kept"] + counts["off_model"] + counts["collisions"]
        if total == 0:
            raise InputError(f"{path}: no scan holds a point (all empty or unreadable); nothing written")
        if counts["off_model"] > MAX_OFF_MODEL_SHARE * total:
            raise InputError(
                f"{metadata_path}: {counts['off_model']} of the {total} points of {path} lie off this sensor's "
                f"beams ({info.h} beams, {info.mode}); not the sensor that took the clouds, nothing written"
            )
    pose_file = write_pose_file(f"{out_prefix}_pose_gt.h5", ds.poses.ts_us, invert_rigid(ds.poses.T))
    return {
        "data": str(writer.data_path),
        "poses": str(pose_file),
        "sweeps": writer.n_sweeps,
        "pose_count": len(ds.poses),
        "pose_source": ds.poses.source,
        "points": total,
        **counts,
        "max_error_mm": max_error_mm,
    }
