"""Resource limits of a run, checked before anything is allocated: option bounds and memory estimates.

Pure Python (no numba), so that config, mapping and the readers share one definition of each limit.
"""

from __future__ import annotations

import math
import os

# option bounds far above any useful run, low enough that their arrays fit a workstation
MAX_RAYS = 1_000_000  # rays per scan: a 2048 x 128 sweep has 262,144 beams
MAX_BINS = 100_000
MAX_HORIZON = 1000  # scans planned together (their ray records are held at once)
# --candidates H: views compared at each scan (1 is no choice; each candidate is a dry run per scan)
MIN_CANDIDATES, MAX_CANDIDATES = 2, 50
MAX_LEARNER_CELLS = 10_000_000  # horizon x bins: each offset learner holds a few float64 per cell
MAX_VOXELS_PER_RAY = 100_000  # --max-range / --resolution: the walk of one ray
MIN_MAP_GB = 0.01  # the map's first pool and walk grids (a few MB) must fit
MAX_MAP_GB = 1e9  # an exabyte: far above any machine, and its bytes still an int64
# bag messages: the largest Ouster sweep is 2048 x 128 = 262,144 points, about 12 MB as a PointCloud2
MAX_CLOUD_POINTS = 1 << 22
MAX_MESSAGE_BYTES = 64 << 20
# packet captures (pcap, pcapng): a record or block over MAX_CAPTURE_BLOCK_BYTES is refused before it
# is read (the largest Ouster packet, 128 beams dual return, is 33 KB; an IPv4 datagram at most 64 KB);
# interfaces of one pcapng section; IPv4 datagrams reassembled at once (more pending fragments: the
# oldest datagram is dropped as incomplete, so a capture of stray fragments holds at most 64 x 64 KB)
MAX_CAPTURE_BLOCK_BYTES = 1 << 20
MAX_CAPTURE_INTERFACES = 256
MAX_PENDING_DATAGRAMS = 64

# run --config FILE: option values (a run's config.json is a few kB), read whole before parsing
MAX_OPTIONS_FILE_BYTES = 1 << 20

# A bag's index states its message counts (rosbag2's metadata.yaml, MCAP's statistics) and they
# are refused above the bag's size in bytes / MIN_BAG_MESSAGE_BYTES: every message costs its
# storage at least a byte (ROS 1 keeps 12 index bytes a message; empty MCAP records with regular
# stamps take 5.5 bytes each even under zstd -19), so a larger count is a forged or corrupt index.
MIN_BAG_MESSAGE_BYTES = 1

# disk room held for a run's summary (run.outputs.RunOutputs._summary_room): the widest cell fmt writes
# ('-1.234567891e-100'; counts stay under 17 digits) and the skip reasons and counts of one pass
CELL_CHARS = 17
SKIP_REASONS_CHARS = 256

# checkpoints: the JSON manifest (a few KB per pass, plus one entry per saved ray record) and its nesting
MAX_CHECKPOINT_MANIFEST_BYTES = 64 << 20
MAX_CHECKPOINT_DEPTH = 64

# bytes of one entry of a ray's gain record (RayProbe: block key int64, local int16, entropy float64)
RECORD_ENTRY_BYTES = 8 + 2 + 8
GB = 1e9


def voxels_per_ray(max_range: float, resolution: float) -> int:
    """Voxels a ray of max_range crosses along one axis, rounded up."""
    return math.ceil(max_range / resolution)


def record_span(max_range: float, inv_resolution: float) -> int:
    """Record entries reserved per ray: a 3D walk steps at most 3 times per voxel along its length."""
    return 3 * (math.ceil(max_range * inv_resolution) + 2) + 8


def window_record_bytes(horizon: int, rays: int, max_range: float, resolution: float) -> int:
    """Bytes of the gain records of one planning window: horizon scans of `rays` rays each."""
    return horizon * rays * record_span(max_range, 1.0 / resolution) * RECORD_ENTRY_BYTES


def default_max_map_gb() -> float:
    """Half the machine's physical memory in GB (os.sysconf), or 4 GB where it cannot be read."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2 / GB
    except (ValueError, OSError, AttributeError):
        return 4.0


# files `compare` reads: a summary.csv of 10^6 rows is ~300 MB; a config.json is a few KB
MAX_COMPARE_CSV_BYTES = 512 << 20
MAX_COMPARE_CONFIG_BYTES = 1 << 20
# batch manifests: hand-written TOML of a few KB; a batch of more jobs is a mistake (or several batches)
MAX_MANIFEST_BYTES = 1 << 20
MAX_BATCH_JOBS = 100_000

# ---- one run's memory: --max-map-gb shared by the passes, their ray records and the scans held ----
PREFETCH_DEPTH = 1  # scans read ahead of the passes
PASS_QUEUE_DEPTH = 1  # scans a pass may lag behind the reader
# bytes per pixel of one scan held (xyz, range, valid, its world points and origins: ~100 measured)
SCAN_BYTES_PER_PIXEL = 128
# bytes per pixel a pass needs while it works on a scan (noisy points, integrate's copies, walk
# jobs and deferred rays: ~130-150 measured with tracemalloc)
PASS_WORK_BYTES_PER_PIXEL = 192
# bytes per pixel of one candidate scan prepared for dry runs (--candidates), kept by each pass while
# the scan is a candidate: its noisy world points and origins as float64
PREPARED_SCAN_BYTES_PER_PIXEL = 64
# pixels counted for a point-cloud scan (no sensor metadata): the largest Ouster sweep, 2048 x 128
CLOUD_PIXELS = 2048 * 128
# a doubling block pool holds its old arrays and the doubled ones at once: 3x the old bytes
POOL_GROWTH_COPIES = 3
# the walk grids (a cache: a smaller grid only walks slower, the map is the same) take at most
# this share of a map's budget
GRID_BUDGET_SHARE = 1 / 8


def pool_growth_bytes(pool_bytes: int) -> int:
    """Bytes a block pool of `pool_bytes` holds while it doubles (old and new arrays)."""
    return POOL_GROWTH_COPIES * int(pool_bytes)


def grid_budget_bytes(map_bytes: int) -> int:
    """Bytes of its map's budget the walk grids may take."""
    return int(map_bytes * GRID_BUDGET_SHARE)


def scans_held(horizon: int, workers: int) -> int:
    """Scans alive at once: a planning window's, the reader's look-ahead and the one it is making,
    and each pass worker's queue."""
    return horizon + PREFETCH_DEPTH + 1 + workers * PASS_QUEUE_DEPTH


def lookahead_items(candidates: int) -> int:
    """Items the stream holds behind the one it gives with --candidates H: the H - 1 next evaluable
    ones, and as many scans without beams among them at most (beyond, fewer candidates)."""
    return 2 * (candidates - 1) if candidates else 0


def views_held(candidates: int, walk_ahead: bool) -> int:
    """Views a pass holds at a scan (the scan itself and the next evaluable ones): --candidates H, or
    2 for a pass that walks the next scan ahead (run.ahead), else 0 (the stream looks no further)."""
    return candidates or (2 if walk_ahead else 0)


def probe_record_bytes(rays: int, max_range: float, resolution: float) -> int:
    """Bytes of one probe's gain records at most (and of the writing space each map keeps for them)."""
    return window_record_bytes(1, rays, max_range, resolution)


class MemoryPlan:
    """How one run shares --max-map-gb (`budget_bytes`): first what does not grow with the map,
    the scans held, the work on a scan and the ray records of each pass working at once (all
    passes when they run concurrently, one at a time when serial) and each map's record writing
    space; the rest in equal shares to the maps, all alive for the whole run (`map_bytes` each),
    whose block pool and walk grids stay within it. The interpreter, numba and the libraries
    come on top (tests/run/test_limits.py bounds them)."""

    def __init__(
        self,
        budget_bytes: int,
        passes: int,
        concurrent: bool,
        workers: int,
        horizon: int,
        rays: int,
        max_range: float,
        resolution: float,
        pixels: int,
        candidates: int = 0,
        walk_ahead: bool = False,
    ):
        self.budget_bytes, self.passes = int(budget_bytes), int(passes)
        self.candidates = int(candidates)
        self.walk_ahead = bool(walk_ahead)  # the passes walk their next scan ahead (run.ahead)
        views = views_held(candidates, walk_ahead)
        working = self.passes if concurrent else 1
        probe = probe_record_bytes(rays, max_range, resolution)
        self.scans_bytes = scans_held(horizon, workers) * pixels * SCAN_BYTES_PER_PIXEL
        self.work_bytes = working * (pixels * PASS_WORK_BYTES_PER_PIXEL + (horizon + 1) * probe)
        self.scratch_bytes = self.passes * probe
        # --candidates H: the scans read ahead, each pass's prepared candidates and a candidate's probe;
        # a walk ahead the same for H = 2 (the next scan read and prepared) without the probe
        self.lookahead_bytes = (
            lookahead_items(views) * pixels * SCAN_BYTES_PER_PIXEL
            + self.passes * views * pixels * PREPARED_SCAN_BYTES_PER_PIXEL
            + (working * probe if candidates else 0)
        )
        fixed = self.scans_bytes + self.work_bytes + self.scratch_bytes + self.lookahead_bytes
        self.map_bytes = max(0, (self.budget_bytes - fixed) // self.passes)

    def describe(self) -> str:
        """The shares in words, for messages."""
        gb = lambda n: f"{n / GB:.3g} GB"  # noqa: E731
        return (
            f"--max-map-gb {gb(self.budget_bytes)[:-3]}: {gb(self.scans_bytes)} for the scans held, "
            f"{gb(self.work_bytes + self.scratch_bytes)} for the work on a scan and its ray records, "
            + (f"{gb(self.lookahead_bytes)} for the {self._lookahead_name()}, " if self.lookahead_bytes else "")
            + f"{gb(self.map_bytes)} for "
            + ("the map" if self.passes == 1 else f"each of the {self.passes} maps")
        )

    def _lookahead_name(self) -> str:
        return "--candidates look-ahead" if self.candidates else "next scans walked ahead"


# HDF5 inputs: an uncompressed chunk above this is refused (a 4 MB file can hold one gzip chunk of
# 3 GB, and reading any element of it inflates all of it); a pose table above MAX_POSES is
# refused before it is read (1e7 poses: 28 hours at 100 Hz, 1.3 GB of float64 matrices).
MAX_CHUNK_BYTES = 256 << 20
MAX_POSES = 10_000_000

# Pose tables (every source's PoseTable): consecutive poses further apart than a drive can move
# (MAX_POSE_SPEED_MPS, plus POSE_JUMP_SLACK_M for jitter between near-simultaneous samples), or
# a position further than MAX_POSE_DISTANCE_M from the world origin (Earth-centred coordinates
# stay within 6,400 km), are bad input: such a pose would throw its scans far outside the map.
MAX_POSE_SPEED_MPS = 100.0
POSE_JUMP_SLACK_M = 1.0
MAX_POSE_DISTANCE_M = 1e8

# Text pose files (TUM, KITTI) and KITTI folders, bounded before they are read: a TUM line is ~150
# bytes, so 256 MiB holds 1.7 million poses (4.7 hours at 100 Hz); a times.txt line is ~20 bytes;
# a calib.txt holds 5 lines of 12 numbers (an --extrinsic file 16). Scan headers: .ply ones
# MAX_PLY_HEADER_BYTES (below), .npy ones numpy's own bound (10,000 bytes).
MAX_POSE_TEXT_BYTES = 256 << 20
MAX_TIMES_TEXT_BYTES = 64 << 20
MAX_CALIB_BYTES = 64 << 10
MAX_FOLDER_SCANS = 1_000_000  # scan files of one folder: 28 hours at 10 Hz
# convert of a KITTI folder (--metadata): a point further off its nearest beam than this share of
# the beam's altitude spacing, or of a column, was not taken by that sensor (a point taken by it sits
# within float32 rounding, 1e-6 of a spacing). A folder with more than MAX_OFF_MODEL_SHARE of its
# points so far off is refused: another sensor's metadata puts a third to a half of them off (a
# 16-beam drive against 32, 64 or 128 beams), clouds changed after capture (deskewed, downsampled,
# merged) most of them, and packets cannot carry either
MAX_BEAM_RESIDUAL_SPACINGS = 0.25
MAX_OFF_MODEL_SHARE = 0.01

# apgame-eval plot: every size taken from an option or from a file it reads is bounded
# narrower, the legend's longest entry and a panel's labels no longer fit (a journal's column is 3.3-3.5 in)
MIN_FIGURE_WIDTH_IN = 3.0
MAX_FIGURE_IN = 60.0  # width, and the height the panels need
MAX_DPI = 1200
MAX_CANVAS_PIXELS = 100_000_000  # width x height at --dpi: 400 MB of RGBA while drawing
MAX_PLOT_PANELS = 60
MAX_CSV_ROWS = 2_000_000  # rows of one CSV file read by plot (a 100,000-scan run of 3 noise types is 300,000)
MAX_CSV_LINE_BYTES = 1 << 16
MAX_CSV_COLUMNS = 1000
MAX_JSON_BYTES = 1 << 20  # a run's config.json
MAX_PLY_HEADER_BYTES = 1 << 16
MAX_MAP_VERTICES = 1 << 24  # occupied voxels of map_<noise>.ply: 16.8 M, 268 MB of float32 x, y, z, p
MAX_MAP_IMAGE_SIDE = 4000  # cells of the map's top view along x or y (coarser cells beyond)
MAX_NPZ_MEMBERS = 64
MAX_NPZ_VALUES = 50_000_000  # values of one array of rays_<noise>.npz (400 MB of float64)
MAX_DRAWN_POSITIONS = 8  # horizon positions s drawn in the offsets figure (evenly spread over the horizon)
# scan times, int64 microseconds, read within +-2**62 (any later sum of two stays in int64; ~146,000 years)
MAX_TIME_US = 1 << 62
