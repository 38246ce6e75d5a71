"""Named bundles of the arrays and scalars the mapping kernels share (numba takes named tuples).

A kernel's signature names a handful of bundles instead of twenty arrays in a fixed order, so that
adding an array edits one bundle and a swapped pair of same-typed arrays cannot pass unnoticed.
Bundles hold arrays and scalars only, never other bundles: flat tuples unbox and type fastest.
"""

from collections import namedtuple

# The map's state (BlockPool): the hash table from packed block key to slot, the blocks' keys,
# counters[0] = blocks in use, and per block its 512 log-odds (float32) and known flags (uint8).
MapArrays = namedtuple("MapArrays", ["table_keys", "table_vals", "block_keys", "counters", "log_odds", "known"])

# One scan's touched sets: per block a scan stamp and a 512-bit set of the voxels the scan holds,
# and a second stamped set of those that are hits. Bits are int64 for the walks, uint64 (views of
# the same memory) for the updates.
ScanSets = namedtuple("ScanSets", ["block_stamp", "scan_bits", "hit_stamp", "hit_bits", "scan_id"])

# OctoMap's sensor model as float32 log-odds: the hit and miss updates and the clamping bounds.
SensorModel = namedtuple("SensorModel", ["hit", "miss", "lo", "hi"])

# Voxel size in metres and its inverse (OctoMap's resolution_factor), and the range limits in metres.
Geometry = namedtuple("Geometry", ["res", "inv_res", "min_range", "max_range"])

# classify_rays' outputs per ray: kind (KIND_*), walk end (float32 x, y, z), azimuth sector, and the
# scan's key box (3, 4).
Classified = namedtuple("Classified", ["kinds", "ends", "sector", "box"])

# The free walks of one scan: origins and ends (N, 3) float32, the voxel size and its inverse, and
# the step bound; `dry` for a dry run (OccupancyMap.prepare_scan: the walk reads nothing of the map).
# Flat, not holding a Geometry (bundles never nest).
RayWalk = namedtuple("RayWalk", ["origins", "ends", "res", "inv_res", "max_steps", "dry"])

# The walk's jobs (ray indices in job order) cut into chunks: chunk c is ids[chunk_start[c]:chunk_start[c + 1]].
Jobs = namedtuple("Jobs", ["ids", "chunk_start"])

# One worker's dense grid over the scan's blocks (WalkGrids rows): its first block and size per
# axis, per cell a stamp + slot, the cell's 512-bit set, and the cells visited. All workers' rows
# (2D) make the scan's grids; worker w walks on row w (OccupancyMap._walk_on_grids).
WorkerGrid = namedtuple("WorkerGrid", ["lo", "n", "meta", "bits", "cells"])

# Rays a worker could not finish on its grid: the ray, its walk state (kx, ky, kz, steps as int64;
# tmx, tmy, tmz as float64), in job order, and per chunk how many there are.
Deferred = namedtuple("Deferred", ["ray", "ints", "floats", "counts"])

# Per-ray gain outputs: fsmi's expected gain (bits), |V_j|, and the other formulas' gains (K, 3)
# in formulas.EXTRA_FORMULAS order, or a (0, 3) array when only fsmi is wanted.
GainOut = namedtuple("GainOut", ["gains", "counts", "extra"])

# A probe's CSR record of V_j: ray j's voxels are entries offsets[j] .. offsets[j + 1] of block
# (packed block key), local (voxel in block) and h (entropy before the scan, bits); `on` False
# when only the gains are wanted (nothing is recorded).
RayRecord = namedtuple("RayRecord", ["on", "block", "local", "h", "offsets"])

# A prepared scan (dryrun.ScanTouch) as the kernels take it: the hash table from packed block key to
# the touch's block, per block its key and 512-bit set of touched voxels, and the hit sets of the first
# hit_bits.shape[0] blocks (those holding a hit; the others have none).
TouchArrays = namedtuple("TouchArrays", ["table_keys", "table_vals", "block_keys", "bits", "hit_bits"])
