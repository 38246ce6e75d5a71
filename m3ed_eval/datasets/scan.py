"""The `Scan` every data source yields: one LiDAR sweep with per-column times and world poses.

Readers (m3ed, rosbag) build Scans; the pipeline only ever sees this interface.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass
class Scan:
    """One sweep, arrays in measurement (staggered) order: row = beam, column = measurement.

    xyz (h, w, 3) float64 metres in the sensor frame; range_m (h, w) float64 (0 = no return);
    valid (h, w) bool (a return in a valid column); column_ts_us (w,) float64 microseconds;
    column_poses (w, 4, 4) T_world_sensor per column (all equal without deskew).
    lut_direction / lut_offset (h, w, 3), when the source has a beam model, give
    xyz = range_m * lut_direction + lut_offset for every pixel, so that a changed range
    (noise) moves the point along its true beam and no-return pixels still have a direction.
    """

    index: int
    ts_start_us: int
    ts_end_us: int
    xyz: np.ndarray
    range_m: np.ndarray
    valid: np.ndarray
    column_ts_us: np.ndarray
    column_poses: np.ndarray
    lut_direction: np.ndarray | None = None
    lut_offset: np.ndarray | None = None
    extra: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.range_m.shape

    @property
    def n_points(self) -> int:
        return int(np.count_nonzero(self.valid))

    def points_world(self) -> np.ndarray:
        """The valid returns (N, 3) in the world frame, row-major order of `valid`."""
        rows, cols = np.nonzero(self.valid)
        T = self.column_poses[cols]
        p = self.xyz[rows, cols]
        return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]

    def origins_world(self) -> np.ndarray:
        """The sensor origin (N, 3) in the world frame for each valid return, same order."""
        _, cols = np.nonzero(self.valid)
        return self.column_poses[cols, :3, 3].copy()

    def directions_sensor(self) -> np.ndarray:
        """Unit beam directions (h, w, 3) in the sensor frame; zero where none is known."""
        if self.lut_direction is not None:
            return self.lut_direction
        norm = np.linalg.norm(self.xyz, axis=-1, keepdims=True)
        out = np.zeros_like(self.xyz)
        np.divide(self.xyz, norm, out=out, where=(norm > 0) & self.valid[..., None])
        return out

    def with_ranges(self, range_m: np.ndarray) -> "Scan":
        """A copy whose returns sit at new ranges (h, w) along the same beams; 0 stays no return."""
        range_m = np.asarray(range_m, dtype=np.float64)
        if self.lut_direction is not None:
            xyz = range_m[..., None] * self.lut_direction + self.lut_offset
        else:
            old = np.where(self.range_m > 0, self.range_m, 1.0)
            xyz = self.xyz * (range_m / old)[..., None]
        valid = self.valid & (range_m > 0)
        xyz = np.where(valid[..., None], xyz, 0.0)
        return replace(self, xyz=xyz, range_m=np.where(valid, range_m, 0.0), valid=valid)
