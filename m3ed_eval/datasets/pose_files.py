"""Pose files as `--poses` takes them: M3ED's pose_gt.h5, TUM text and KITTI text, told apart by content.

TUM (`t x y z qx qy qz qw`, t in seconds, as evo and KISS-ICP write them) carries its own times; KITTI
(12 numbers a line, the top 3 rows of T_world_sensor) has one pose per scan and takes the scans' times.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import h5py
import numpy as np

from ..errors import InputError, printable
from ..limits import MAX_POSE_TEXT_BYTES, MAX_POSES, MAX_TIME_US
from .poses import RIGID_TOL, PoseTable, quaternion_to_matrix
from .source import check_regular_file

__all__ = [
    "read_pose_file",
    "read_kitti_pose_table",
    "read_number_table",
    "read_text",
    "KITTI_COLUMNS",
    "TUM_COLUMNS",
]

TUM_COLUMNS = 8
KITTI_COLUMNS = 12
BINARY_PROBE_BYTES = 4096  # a file with a NUL byte among its first bytes is binary, not a text pose file
KINDS = "an M3ED pose_gt.h5, a TUM file (t x y z qx qy qz qw a line) or a KITTI file (12 numbers a line)"


def read_text(path: Path, what: str, max_bytes: int) -> str:
    """The UTF-8 text of a regular file of at most `max_bytes` bytes, checked before it is read."""
    check_regular_file(path, what)
    size = os.stat(path).st_size
    if size > max_bytes:
        raise InputError(f"{path}: {size} bytes, more than the {max_bytes} a {what} may hold; refused")
    with open(path, "rb") as f:
        raw = f.read(max_bytes + 1)
    if len(raw) > max_bytes:  # grew since the stat
        raise InputError(f"{path}: more than the {max_bytes} bytes a {what} may hold; refused")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise InputError(f"{path}:{line}: not UTF-8 text (expected {what})") from None


def read_number_table(path: Path, what: str, max_bytes: int, max_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """(values (M, C) float64, line numbers (M,)) of a text file of C finite numbers a line, blank lines
    and `#` comments skipped, C set by the first such line; InputError naming the first bad line.

    Lines are read one at a time into one array of at most `max_rows` rows (no more than the text can
    hold), so memory stays near the (bounded) file's size whatever its lines: millions of blank or
    one-character lines cost no more than their bytes."""
    text = read_text(path, what, max_bytes)
    values: np.ndarray | None = None
    numbers: np.ndarray | None = None
    m = 0
    for number, line in enumerate(io.StringIO(text), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if values is None:  # each row takes at least 2 characters a number ("0 ")
            rows = min(max_rows, text.count("\n") + 1, len(text) // (2 * len(fields)) + 1)
            values, numbers = np.empty((rows, len(fields))), np.empty(rows, dtype=np.int64)
        if len(fields) != values.shape[1]:
            raise InputError(
                f"{path}:{number}: {len(fields)} numbers, expected {values.shape[1]} as on the first line ({what})"
            )
        if m >= len(values):
            raise InputError(f"{path}: more than {max_rows} lines of numbers, the most a {what} may hold; refused")
        try:
            values[m] = [float(f) for f in fields]
        except ValueError:
            bad = next(f for f in fields if not _is_number(f))
            raise InputError(f"{path}:{number}: {printable(bad[:40])!r} is not a number ({what})") from None
        if not np.all(np.isfinite(values[m])):
            raise InputError(f"{path}:{number}: NaN or inf ({what})")
        numbers[m] = number
        m += 1
    if values is None:
        return np.empty((0, 0)), np.empty(0, dtype=np.int64)
    return values[:m], numbers[:m]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _check_times(path: Path, lines: np.ndarray, ts_us: np.ndarray) -> None:
    """Strictly increasing times, else InputError naming the line that breaks the order."""
    back = np.nonzero(np.diff(ts_us) <= 0)[0]
    if back.size:
        k = int(back[0]) + 1
        what = "repeats the time of" if ts_us[k] == ts_us[k - 1] else "goes back in time from"
        raise InputError(
            f"{path}:{lines[k]}: time {ts_us[k] * 1e-6:.17g} s {what} line {lines[k - 1]} "
            f"({ts_us[k - 1] * 1e-6:.17g} s); expected strictly increasing times"
        )


def check_rotations(path: Path, lines: np.ndarray, T: np.ndarray) -> None:
    """Each rotation orthonormal with det +1 (to RIGID_TOL), else InputError naming its line."""
    R = T[:, :3, :3]
    ortho = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bad = (ortho > RIGID_TOL) | (np.abs(det - 1.0) > RIGID_TOL)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise InputError(
            f"{path}:{lines[k]}: the rotation is not orthonormal (|R^T R - I| = {ortho[k]:.2g}, "
            f"det R = {det[k]:.6g}); expected a rigid transform"
        )


def kitti_matrices(values: np.ndarray) -> np.ndarray:
    """(M, 12) rows of KITTI numbers (the top 3 rows of a 4x4, row-major) as (M, 4, 4)."""
    T = np.zeros((len(values), 4, 4))
    T[:, :3, :] = values.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    return T


def seconds_to_us(path: Path, lines: np.ndarray, seconds: np.ndarray) -> np.ndarray:
    """Times in seconds (a text file's column, lines: their line numbers) as microseconds; InputError
    naming the line for a finite time past +-MAX_TIME_US (no int64 microsecond stamp holds it; a
    product that overflowed would warn and turn inf). NaN and inf are left for the caller to name."""
    far = np.nonzero(np.isfinite(seconds) & ~(np.abs(seconds) < MAX_TIME_US * 1e-6))[0]
    if far.size:
        k = int(far[0])
        raise InputError(
            f"{path}:{lines[k]}: time {seconds[k]:.17g} s is beyond +-{MAX_TIME_US * 1e-6:.4g} s, "
            "which microsecond stamps cannot hold"
        )
    return seconds * 1e6


def _tum_table(path: Path, values: np.ndarray, lines: np.ndarray) -> PoseTable:
    ts_us = seconds_to_us(path, lines, values[:, 0])
    _check_times(path, lines, ts_us)
    q_xyzw = values[:, 4:8]
    norm = np.linalg.norm(q_xyzw, axis=1)
    # text keeps a quaternion to its printed digits: a unit one within RIGID_TOL is renormalised
    bad = np.abs(norm - 1.0) > RIGID_TOL
    if np.any(bad):
        k = int(np.argmax(bad))
        raise InputError(
            f"{path}:{lines[k]}: quaternion (qx qy qz qw) of norm {norm[k]:.6g}, expected a unit quaternion "
            "(the rotation would not be orthonormal)"
        )
    q_wxyz = np.concatenate([q_xyzw[:, 3:], q_xyzw[:, :3]], axis=1) / norm[:, None]
    T = np.zeros((len(values), 4, 4))
    T[:, :3, :3] = quaternion_to_matrix(q_wxyz)
    T[:, :3, 3] = values[:, 1:4]
    T[:, 3, 3] = 1.0
    return PoseTable(ts_us, T, source=str(path))


def read_kitti_pose_table(path: Path, scan_times_us, times_from: str) -> PoseTable:
    """A file that must be KITTI (a KITTI folder's poses.txt), one pose per scan at `scan_times_us`."""
    values, lines = read_number_table(path, "KITTI pose file", MAX_POSE_TEXT_BYTES, MAX_POSES)
    if len(values) == 0 or values.shape[1] != KITTI_COLUMNS:
        got = f"{values.shape[1]} numbers on line {lines[0]}" if len(values) else "no poses"
        raise InputError(f"{path}: {got}; expected a KITTI pose file of {KITTI_COLUMNS} numbers a line")
    return _kitti_table(path, values, lines, scan_times_us, times_from)


def _kitti_table(path: Path, values, lines, scan_times_us, times_from: str | None) -> PoseTable:
    T = kitti_matrices(values)
    check_rotations(path, lines, T)
    if scan_times_us is None:
        raise InputError(
            f"{path}: a KITTI pose file holds no times (one pose per scan) and {times_from or 'this source'} gives "
            "none to pair them with; use a TUM pose file (t x y z qx qy qz qw)"
        )
    scan_times_us = np.asarray(scan_times_us, dtype=np.float64)
    if len(scan_times_us) != len(T):
        raise InputError(
            f"{path}: {len(T)} KITTI poses for {len(scan_times_us)} scans ({times_from}); expected one pose per scan"
        )
    return PoseTable(scan_times_us, T, source=str(path))


def read_pose_file(path, scan_times_us=None, times_from: str | None = None) -> PoseTable:
    """T_world_sensor from an M3ED pose h5, a TUM or a KITTI pose file, whichever `path` holds.

    A KITTI file's i-th pose is at `scan_times_us[i]` (every scan of the recording, before any
    selection, `times_from` naming where those times come from); without scan times a KITTI file is
    refused. Text files are bounded (limits.MAX_POSE_TEXT_BYTES) before they are read; a line that is
    not numbers, a wrong count of numbers, times not strictly increasing and rotations that are not
    orthonormal are refused naming the file and line (InputError).
    """
    from .m3ed import read_pose_table

    path = Path(path)
    check_regular_file(path, "a pose file")
    with open(path, "rb") as f:
        head = f.read(BINARY_PROBE_BYTES)
    if h5py.is_hdf5(path):  # its signature at 0, 512, 1024, ... (after a user block)
        return read_pose_table(path)
    if b"\x00" in head or path.suffix in (".h5", ".hdf5"):  # text never holds NUL
        raise InputError(f"{path}: not an HDF5 file, nor TUM or KITTI text; expected {KINDS}")
    values, lines = read_number_table(path, "pose file", MAX_POSE_TEXT_BYTES, MAX_POSES)
    if len(values) == 0:
        raise InputError(f"{path}: no poses (only blank or # comment lines); expected {KINDS}")
    columns = values.shape[1]
    if columns == TUM_COLUMNS:
        return _tum_table(path, values, lines)
    if columns == KITTI_COLUMNS:
        return _kitti_table(path, values, lines, scan_times_us, times_from)
    raise InputError(f"{path}:{lines[0]}: {columns} numbers on the first pose line; expected {KINDS}")
