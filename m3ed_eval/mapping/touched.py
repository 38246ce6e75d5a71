"""Which voxels one scan touches: each ray classified, hit voxels marked, free runs walked.

The results are per-block 512-bit sets (walked in fixed chunks on dense grids, merged after).
"""

import numpy as np
from numba import njit

from m3ed_eval.mapping.bundles import Deferred
from m3ed_eval.mapping.keys import (
    BLOCK_MASK,
    BLOCK_SHIFT,
    BLOCK_WORDS,
    DONE,
    EMPTY,
    NEED_BLOCKS,
    VOXEL_INDEX_LIMIT,
    find_block,
    finite3,
    in_bounds,
    local_index,
    obtain_block,
    pack_block,
    row_key,
    voxel_key,
)
from m3ed_eval.mapping.walk import norm_f32, truncated_end, walk_ends, walk_start, walk_step

# ray kinds decided by classify_rays
KIND_HIT = 0  # return in (min_range, max_range]: free run + occupied end voxel
KIND_FREE = 1  # beyond max range (or a free no-return ray): free run only
KIND_NONFINITE = 2
KIND_TOO_SHORT = 3  # range <= min_range, including zero-length rays
KIND_OUT_OF_BOUNDS = 4

# azimuth sectors of the ray directions: the walk's job order, so that a chunk of jobs covers
# one wedge of space (threads' grids then overlap little)
N_SECTORS = 64


@njit(cache=True, nogil=True)
def classify_rays(origins, points, free_from, geometry, out):
    """Decide per return what it does to the map (KIND_*) and where its walk ends.

    origins, points: (N, 3) float32; rows from free_from on hold directions of no-return rays
    (free out to max_range). out (Classified) gets kinds (N,) int8, ends (N, 3) float32 and
    sector (N,) int8 (the azimuth sector of a walked ray, -1 for the others; see
    azimuth_sector), and box (3, 4) int64: per axis the smallest and largest voxel key of the
    walked rays' origins and ends (columns 0, 1) and of their origins alone (columns 2, 3).
    Returns the largest |key difference| sum over walked rays (a bound on walk length).
    """
    min_range, max_range, inv_res = geometry.min_range, geometry.max_range, geometry.inv_res
    kinds, ends, sector, box = out.kinds, out.ends, out.sector, out.box
    mr32 = np.float32(max_range)
    longest = 0
    for a in range(3):
        box[a, 0] = box[a, 2] = VOXEL_INDEX_LIMIT
        box[a, 1] = box[a, 3] = -VOXEL_INDEX_LIMIT
    for i in range(points.shape[0]):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        if not (finite3(ox, oy, oz) and finite3(px, py, pz)):
            kinds[i] = KIND_NONFINITE
            continue
        if i >= free_from:
            dx, dy, dz = px, py, pz
            rng = np.inf if (dx != 0 or dy != 0 or dz != 0) else 0.0
        else:
            dx = px - ox
            dy = py - oy
            dz = pz - oz
            rng = norm_f32(dx, dy, dz)
        if rng <= min_range:
            # far away a float32 ray can have length 0: a point out of the key range is counted as such
            kinds[i] = KIND_TOO_SHORT if in_bounds(ox, oy, oz, inv_res) else KIND_OUT_OF_BOUNDS
            continue
        if rng <= max_range:
            kind = KIND_HIT
            ex, ey, ez = px, py, pz
        else:
            kind = KIND_FREE
            ex, ey, ez = truncated_end(ox, oy, oz, dx, dy, dz, mr32)
        if not (in_bounds(ox, oy, oz, inv_res) and in_bounds(ex, ey, ez, inv_res)):
            kinds[i] = KIND_OUT_OF_BOUNDS
            continue
        kinds[i] = kind
        sector[i] = azimuth_sector(ex - ox, ey - oy)
        ends[i, 0] = ex
        ends[i, 1] = ey
        ends[i, 2] = ez
        span = 0
        for a in range(3):
            ko = voxel_key(origins[i, a], inv_res)
            ke = voxel_key(ends[i, a], inv_res)
            span += abs(ke - ko)
            box[a, 0] = min(box[a, 0], min(ko, ke))
            box[a, 1] = max(box[a, 1], max(ko, ke))
            box[a, 2] = min(box[a, 2], ko)
            box[a, 3] = max(box[a, 3], ko)
        if span > longest:
            longest = span
    return longest


@njit(cache=True, nogil=True)
def azimuth_sector(dx, dy):
    """Sector in [0, N_SECTORS) of the direction (dx, dy), counter-clockwise from +x.

    A monotone stand-in for atan2 (the "diamond angle" in [0, 4), dx / (|dx| + |dy|) per
    quadrant), a few operations instead of a transcendental call per ray.
    """
    s = abs(dx) + abs(dy)
    if s == 0:
        return 0
    if dy >= 0:
        a = dy / s if dx >= 0 else 1 - dx / s
    else:
        a = 2 - dy / s if dx < 0 else 3 + dx / s
    return min(np.int64(a * (N_SECTORS / 4)), N_SECTORS - 1)


@njit(cache=True, nogil=True)
def order_by_sector(sector, out):
    """The walked rays (sector >= 0) into out, by sector and in ray order within one (a
    counting sort); returns how many. This is the walk's job order."""
    start = np.zeros(N_SECTORS + 1, dtype=np.int64)
    for i in range(sector.shape[0]):
        if sector[i] >= 0:
            start[sector[i] + 1] += 1
    for q in range(N_SECTORS):
        start[q + 1] += start[q]
    n = start[N_SECTORS]
    for i in range(sector.shape[0]):
        q = sector[i]
        if q >= 0:
            out[start[q]] = i
            start[q] += 1
    return n


@njit(cache=True, nogil=True)
def start_block(slot, block_stamp, scan_bits, scan_id):
    """Start this scan's 512-bit 'already touched' set of a block, once per block and scan."""
    block_stamp[slot] = scan_id
    for w in range(scan_bits.shape[1]):
        scan_bits[slot, w] = 0


@njit(cache=True, nogil=True)
def mark_hits(classified, inv_res, arrays, sets, start):
    """Mark the end voxel of every KIND_HIT ray in the scan's touched and hit sets.

    Per block, a scan stamp and a 512-bit set (one cache line) say which voxels this scan
    already holds (block_stamp / scan_bits), and a second stamped set which of them are hits
    (hit_stamp / hit_bits). Resumable: returns (status, ray index to resume at) when the
    block pool is full.
    """
    kinds, ends = classified.kinds, classified.ends
    scan_id = sets.scan_id
    for i in range(start, kinds.shape[0]):
        if kinds[i] != KIND_HIT:
            continue
        kx, ky, kz = row_key(ends, i, inv_res)
        bkey = pack_block(kx, ky, kz)
        slot = obtain_block(arrays.table_keys, arrays.table_vals, arrays.block_keys, arrays.counters, bkey)
        if slot < 0:
            return NEED_BLOCKS, i
        if sets.block_stamp[slot] != scan_id:
            start_block(slot, sets.block_stamp, sets.scan_bits, scan_id)
        if sets.hit_stamp[slot] != scan_id:
            start_block(slot, sets.hit_stamp, sets.hit_bits, scan_id)
        loc = local_index(kx, ky, kz)
        bit = np.int64(1) << (loc & 63)
        sets.scan_bits[slot, loc >> 6] |= bit
        sets.hit_bits[slot, loc >> 6] |= bit
    return DONE, kinds.shape[0]


# saved walk state of a deferred ray (Deferred): kx, ky, kz, steps (int64) and tmx, tmy, tmz (float64)
DEFER_INTS = 4
DEFER_FLOATS = 3


@njit(cache=True, nogil=True)
def save_walk(deferred, n, i, key, steps, tmax):
    """Save ray i's walk state (to finish it later) as entry n of deferred; returns n + 1."""
    deferred.ray[n] = i
    deferred.ints[n, 0], deferred.ints[n, 1], deferred.ints[n, 2] = key
    deferred.ints[n, 3] = steps
    deferred.floats[n, 0], deferred.floats[n, 1], deferred.floats[n, 2] = tmax
    return n + 1


@njit(cache=True, nogil=True, inline="always")
def block_changes(dim, key, step):
    """Whether the step along axis dim entered another block: the stepped axis wrapped its 3 low bits."""
    # one branch per axis: indexing a tuple by a run-time axis would go through memory
    if dim == 0:
        return (key[0] & BLOCK_MASK) == (0 if step[0] > 0 else BLOCK_MASK)
    if dim == 1:
        return (key[1] & BLOCK_MASK) == (0 if step[1] > 0 else BLOCK_MASK)
    return (key[2] & BLOCK_MASK) == (0 if step[2] > 0 else BLOCK_MASK)


@njit(cache=True, nogil=True)
def finish_rays(walk, deferred, n_jobs, arrays, sets):
    """Finish the deferred rays deferred.ray[:n_jobs] from their saved walk state (save_walk),
    creating the blocks they meet, and add their voxels to the scan's touched sets.

    In job order, so blocks are created in the order of one serial walk of all jobs. Returns
    (status, job to redo) when the pool is full (redoing a ray only revisits its own voxels).
    """
    origins, ends = walk.origins, walk.ends
    scan_id = sets.scan_id
    cur_key = np.int64(EMPTY)
    cur_slot = np.int64(-1)
    for job in range(n_jobs):
        i = deferred.ray[job]
        _, _, step, _, tdelta, end_key, length = walk_start(
            (origins[i, 0], origins[i, 1], origins[i, 2]),
            (ends[i, 0], ends[i, 1], ends[i, 2]),
            walk.res,
            walk.inv_res,
        )
        key = (deferred.ints[job, 0], deferred.ints[job, 1], deferred.ints[job, 2])
        steps = deferred.ints[job, 3]
        tmax = (deferred.floats[job, 0], deferred.floats[job, 1], deferred.floats[job, 2])
        new_block = True
        while True:
            kx, ky, kz = key
            if new_block:
                bkey = pack_block(kx, ky, kz)
                if bkey != cur_key:
                    slot = find_block(arrays.table_keys, arrays.table_vals, bkey)
                    if slot < 0:  # a new block: the reason the ray was deferred
                        slot = obtain_block(
                            arrays.table_keys, arrays.table_vals, arrays.block_keys, arrays.counters, bkey
                        )
                        if slot < 0:
                            return NEED_BLOCKS, job
                    cur_key = bkey
                    cur_slot = slot
                    if sets.block_stamp[cur_slot] != scan_id:
                        start_block(cur_slot, sets.block_stamp, sets.scan_bits, scan_id)
            loc = local_index(kx, ky, kz)
            sets.scan_bits[cur_slot, loc >> 6] |= np.int64(1) << (loc & 63)
            steps += 1
            if steps > walk.max_steps:
                break
            dim, key, tmax = walk_step(key, step, tmax, tdelta)
            new_block = block_changes(dim, key, step)
            if walk_ends(key, end_key, tmax, length):
                break
    return DONE, n_jobs


@njit(cache=True, nogil=True)
def start_cell(dry, grid_bits, g, bkey, job, arrays, sets):
    """A grid cell's first visit in the scan: its set starts as its block's shared set (or empty
    in a dry walk); returns its meta, scan_id << 32 | (block slot + 1), or in a dry walk
    scan_id << 32 | (job + 1)."""
    stamp_hi = np.int64(sets.scan_id) << 32
    base = g * np.uint64(BLOCK_WORDS)
    if dry:
        for w in range(BLOCK_WORDS):
            grid_bits[base + np.uint64(w)] = 0
        return stamp_hi | (job + 1)
    slot = find_block(arrays.table_keys, arrays.table_vals, bkey)
    shared = slot >= 0 and sets.block_stamp[slot] == sets.scan_id
    for w in range(BLOCK_WORDS):
        grid_bits[base + np.uint64(w)] = sets.scan_bits[slot, w] if shared else 0
    return stamp_hi | (slot + 1)


@njit(cache=True, nogil=True)
def walk_rays_grid(walk, ray_ids, job_base, arrays, sets, grid, n_cells, deferred):
    """Walk the rays ray_ids (HIT / FREE rays, as ray_keys; jobs job_base on) on one worker's
    dense grid of blocks, without allocating and without creating blocks.

    The grid covers blocks grid.lo + [0, grid.n) per axis; cell g = (z * ny + y) * nx + x
    holds grid.meta[g] = scan_id << 32 | (slot + 1) (slot -1: no such block; scan ids stay
    below 2^31) once this scan visited it, and its 512-bit set grid.bits[8g : 8g + 8], started
    from the block's shared set (the scan's hits). So each step costs a few integer
    operations and two loads, without a block-change test and hash lookup, whose branch
    mispredicts.
    A ray that meets a missing block or leaves the grid is saved to `deferred` in job order
    (to be finished by finish_rays); the shared table and sets are only read. grid.cells lists
    the visited cells (for merge_grids), n_cells of them so far. Returns (cells visited,
    rays deferred). Which rays are deferred, and where, depends only on the ray and the grid's
    box, never on which worker walks it or what it walked before.
    A dry walk (walk.dry) reads nothing of the map: every cell counts as a block, its meta
    holds scan_id << 32 | (first job that visited it + 1), and only rays leaving the grid are
    deferred (dryrun.merge_dry_grids and finish_dry take it from there).
    """
    origins, ends = walk.origins, walk.ends
    grid_meta, grid_bits, grid_cells = grid.meta, grid.bits, grid.cells
    scan_id = sets.scan_id
    bx0, by0, bz0 = grid.lo[0], grid.lo[1], grid.lo[2]
    unx, uny, unz = np.uint64(grid.n[0]), np.uint64(grid.n[1]), np.uint64(grid.n[2])
    stamp_hi = np.int64(scan_id) << 32
    n_defer = np.int64(0)  # not a literal 0: that would compile save_walk once more for it
    for job in range(ray_ids.shape[0]):
        i = ray_ids[job]
        same, key, step, tmax, tdelta, end_key, length = walk_start(
            (origins[i, 0], origins[i, 1], origins[i, 2]),
            (ends[i, 0], ends[i, 1], ends[i, 2]),
            walk.res,
            walk.inv_res,
        )
        if same:
            continue
        steps = np.int64(0)
        while True:
            kx, ky, kz = key
            # unsigned offsets: one test per axis, and indices without negative wraparound
            gx = np.uint64((kx >> BLOCK_SHIFT) - bx0)
            gy = np.uint64((ky >> BLOCK_SHIFT) - by0)
            gz = np.uint64((kz >> BLOCK_SHIFT) - bz0)
            if gx >= unx or gy >= uny or gz >= unz:
                n_defer = save_walk(deferred, n_defer, i, key, steps, tmax)
                break
            g = (gz * uny + gy) * unx + gx
            meta = grid_meta[g]
            # one test in the common case: visited in this scan and the block exists, that is
            # meta - stamp_hi in [1, 2^32)
            if np.uint64(meta - stamp_hi - 1) >= np.uint64(0xFFFFFFFF):
                if (meta >> 32) != scan_id:  # first visit of this cell in this scan
                    if n_cells >= grid_cells.shape[0]:  # only if the grid outgrew the list
                        n_defer = save_walk(deferred, n_defer, i, key, steps, tmax)
                        break
                    meta = start_cell(walk.dry, grid_bits, g, pack_block(kx, ky, kz), job_base + job, arrays, sets)
                    grid_meta[g] = meta
                    grid_cells[n_cells] = g
                    n_cells += 1
                if (meta & 0xFFFFFFFF) == 0:  # no such block: finish_rays creates it
                    n_defer = save_walk(deferred, n_defer, i, key, steps, tmax)
                    break
            loc = local_index(kx, ky, kz)
            word = g * np.uint64(BLOCK_WORDS) + np.uint64(loc >> 6)
            grid_bits[word] |= np.int64(1) << (loc & 63)
            steps += 1
            if steps > walk.max_steps:
                break
            _, key, tmax = walk_step(key, step, tmax, tdelta)
            if walk_ends(key, end_key, tmax, length):
                break
    return n_cells, n_defer


@njit(cache=True, nogil=True)
def walk_chunks(walk, jobs, first, last, arrays, sets, grid, deferred):
    """Chunks first..last-1 of the jobs on one worker's grid, one after the other (kernel_threads.split
    runs the workers side by side: the chunks are fixed by the data and every output is per chunk or an
    order-free union, so results never depend on the workers).

    Chunk c's deferred rays go to the same range of deferred as its jobs (deferred.counts[c]
    of them). Returns the worker's cells visited.
    """
    n_cells = np.int64(0)  # not a literal 0: that would compile walk_rays_grid once more for it
    for c in range(first, last):
        a, b = jobs.chunk_start[c], jobs.chunk_start[c + 1]
        chunk_deferred = Deferred(deferred.ray[a:b], deferred.ints[a:b], deferred.floats[a:b], deferred.counts)
        n_cells, deferred.counts[c] = walk_rays_grid(
            walk, jobs.ids[a:b], a, arrays, sets, grid, n_cells, chunk_deferred
        )
    return n_cells


@njit(cache=True, nogil=True)
def gather_deferred(chunk_start, deferred):
    """Move every chunk's deferred rays to the front of `deferred`, in chunk order (so in job
    order); returns how many. Moves only go forward, so in place is safe."""
    n = 0
    for c in range(deferred.counts.shape[0]):
        a = chunk_start[c]
        for t in range(a, a + deferred.counts[c]):
            # element by element: slice assignments would build array views per ray
            deferred.ray[n] = deferred.ray[t]
            for k in range(DEFER_INTS):
                deferred.ints[n, k] = deferred.ints[t, k]
            for k in range(DEFER_FLOATS):
                deferred.floats[n, k] = deferred.floats[t, k]
            n += 1
    return n


@njit(cache=True, nogil=True)
def merge_grids(grids, n_cells, sets):
    """OR the workers' grid sets into the blocks' shared sets (the union, in any order)."""
    for c in range(n_cells.shape[0]):
        for t in range(n_cells[c]):
            g = grids.cells[c, t]
            slot = (grids.meta[c, g] & 0xFFFFFFFF) - 1
            if slot < 0:
                continue
            if sets.block_stamp[slot] != sets.scan_id:
                start_block(slot, sets.block_stamp, sets.scan_bits, sets.scan_id)
            for w in range(BLOCK_WORDS):
                sets.scan_bits[slot, w] |= grids.bits[c, g * BLOCK_WORDS + w]
