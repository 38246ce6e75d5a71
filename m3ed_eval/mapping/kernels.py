"""Numba kernels of the occupancy map: OctoMap-exact voxel walk, block hash table, updates, gains.

Everything here works on flat numpy arrays owned by `OccupancyMap`; no Python objects in loops.
"""
import numpy as np
from numba import njit, prange
from numba.cpython.unsafe.numbers import trailing_zeros

BLOCK_SHIFT = 3                      # 8 x 8 x 8 voxels per block
BLOCK_SIDE = 1 << BLOCK_SHIFT
BLOCK_VOXELS = BLOCK_SIDE ** 3
BLOCK_MASK = BLOCK_SIDE - 1
KEY_BITS = 21                        # bits per axis of a packed block key
KEY_OFFSET = 1 << (KEY_BITS - 1)
# voxel indices must stay inside what a packed block key can hold (+-2^23 voxels per axis)
VOXEL_INDEX_LIMIT = KEY_OFFSET << BLOCK_SHIFT
EMPTY = -1

# ray kinds decided by classify_rays
KIND_HIT = 0          # return in (min_range, max_range]: free run + occupied end voxel
KIND_FREE = 1         # beyond max range (or a free no-return ray): free run only
KIND_NONFINITE = 2
KIND_TOO_SHORT = 3    # range <= min_range, including zero-length rays
KIND_OUT_OF_BOUNDS = 4

# statuses returned by resumable kernels
DONE = 0
NEED_BLOCKS = 1

_HASH_MULT = np.int64(-7046029254386353131)   # 0x9E3779B97F4A7C15 as a signed 64-bit value


@njit(cache=True)
def voxel_key(c, inv_res):
    """OctoMap's coordToKey without the 2^15 offset: floor(c * (1/res)) in double."""
    return np.int64(np.floor(np.float64(c) * inv_res))


@njit(cache=True)
def pack_block(ix, iy, iz):
    bx = (ix >> BLOCK_SHIFT) + KEY_OFFSET
    by = (iy >> BLOCK_SHIFT) + KEY_OFFSET
    bz = (iz >> BLOCK_SHIFT) + KEY_OFFSET
    return (bx << (2 * KEY_BITS)) | (by << KEY_BITS) | bz


@njit(cache=True)
def local_index(ix, iy, iz):
    return (ix & BLOCK_MASK) | ((iy & BLOCK_MASK) << BLOCK_SHIFT) | ((iz & BLOCK_MASK) << (2 * BLOCK_SHIFT))


@njit(cache=True)
def unpack_voxel(block_key, local):
    """Voxel index (ix, iy, iz) of a packed block key and a local index."""
    field = (1 << KEY_BITS) - 1
    bx = ((block_key >> (2 * KEY_BITS)) & field) - KEY_OFFSET
    by = ((block_key >> KEY_BITS) & field) - KEY_OFFSET
    bz = (block_key & field) - KEY_OFFSET
    ix = (bx << BLOCK_SHIFT) | (local & BLOCK_MASK)
    iy = (by << BLOCK_SHIFT) | ((local >> BLOCK_SHIFT) & BLOCK_MASK)
    iz = (bz << BLOCK_SHIFT) | ((local >> (2 * BLOCK_SHIFT)) & BLOCK_MASK)
    return ix, iy, iz


@njit(cache=True, inline='always')
def _hash_slot(key, mask):
    # fold the three axis fields together first: low product bits only see low key bits
    h = (key ^ (key >> KEY_BITS) ^ (key >> (2 * KEY_BITS))) * _HASH_MULT
    h = h ^ (h >> 32)
    return h & mask


@njit(cache=True, inline='always')
def find_block(table_keys, table_vals, key):
    """Block slot of a packed block key, or -1 when the block does not exist."""
    mask = table_keys.shape[0] - 1
    i = _hash_slot(key, mask)
    while True:
        k = table_keys[i]
        if k == key:
            return table_vals[i]
        if k == EMPTY:
            return -1
        i = (i + 1) & mask


@njit(cache=True, inline='always')
def insert_block(table_keys, table_vals, key, slot):
    mask = table_keys.shape[0] - 1
    i = _hash_slot(key, mask)
    while table_keys[i] != EMPTY:
        i = (i + 1) & mask
    table_keys[i] = key
    table_vals[i] = slot


@njit(cache=True)
def rehash(block_keys, n_blocks, table_keys, table_vals):
    """Fill an empty (all EMPTY) table with the first n_blocks blocks."""
    for s in range(n_blocks):
        insert_block(table_keys, table_vals, block_keys[s], s)


@njit(cache=True, inline='always')
def obtain_block(table_keys, table_vals, block_keys, counters, key):
    """Slot of a block, created (unknown voxels) if missing; -1 when the pool or table is full.

    counters[0] is the number of blocks in use; the caller grows the arrays and retries on -1.
    """
    slot = find_block(table_keys, table_vals, key)
    if slot >= 0:
        return slot
    n = counters[0]
    # keep the table at most half full so that probing stays short
    if n >= block_keys.shape[0] or 2 * (n + 1) > table_keys.shape[0]:
        return -1
    insert_block(table_keys, table_vals, key, n)
    block_keys[n] = key
    counters[0] = n + 1
    return n


@njit(cache=True)
def _axis_start(k, o, d, res):
    """step, tMax, tDelta of one axis, with OctoMap's float32 / double mix."""
    big = np.finfo(np.float64).max
    if d > 0:
        step = 1
    elif d < 0:
        step = -1
    else:
        return 0, big, big
    border = (np.float64(k) + 0.5) * res + np.float64(np.float32(step * res * 0.5))
    return step, (border - np.float64(o)) / np.float64(d), res / abs(np.float64(d))


@njit(cache=True)
def walk_start(ox, oy, oz, ex, ey, ez, res, inv_res):
    """Initial state of OctoMap's computeRayKeys walk from float32 origin to float32 end.

    Returns (same, keys, steps, tmax, tdelta, end keys, length): `same` when both points share
    a voxel (OctoMap then walks nothing). The direction is end - origin normalised in float32.
    """
    kx, ky, kz = voxel_key(ox, inv_res), voxel_key(oy, inv_res), voxel_key(oz, inv_res)
    kex, key_, kez = voxel_key(ex, inv_res), voxel_key(ey, inv_res), voxel_key(ez, inv_res)
    same = kx == kex and ky == key_ and kz == kez
    dx = ex - ox
    dy = ey - oy
    dz = ez - oz
    length = np.float32(np.sqrt(np.float64(dx * dx + dy * dy + dz * dz)))
    if same:
        length = np.float32(1.0)   # unused; keeps the division below harmless
    dx = dx / length
    dy = dy / length
    dz = dz / length
    sx, tmx, tdx = _axis_start(kx, ox, dx, res)
    sy, tmy, tdy = _axis_start(ky, oy, dy, res)
    sz, tmz, tdz = _axis_start(kz, oz, dz, res)
    return (same, kx, ky, kz, sx, sy, sz, tmx, tmy, tmz, tdx, tdy, tdz, kex, key_, kez,
            np.float64(length))


@njit(cache=True, inline='always')
def _step(kx, ky, kz, sx, sy, sz, tmx, tmy, tmz, tdx, tdy, tdz):
    """One step of the walk: advance the axis of the smallest tMax (ties go to the later
    axis, as OctoMap's comparisons do); returns that axis and the new keys and tMax."""
    if tmx < tmy:
        dim = 0 if tmx < tmz else 2
    else:
        dim = 1 if tmy < tmz else 2
    if dim == 0:
        kx += sx
        tmx += tdx
    elif dim == 1:
        ky += sy
        tmy += tdy
    else:
        kz += sz
        tmz += tdz
    return dim, kx, ky, kz, tmx, tmy, tmz


@njit(cache=True, inline='always')
def _walk_ends(kx, ky, kz, kex, key_, kez, tmx, tmy, tmz, length):
    """OctoMap's stopping rule after a step: the end key, or the smallest tMax past the
    ray length."""
    return (kx == kex and ky == key_ and kz == kez) or min(tmx, min(tmy, tmz)) > length


@njit(cache=True)
def ray_keys(ox, oy, oz, ex, ey, ez, res, inv_res, out):
    """OctoMap's computeRayKeys: the free voxels from origin to end, end voxel excluded.

    Inputs are float32; out is (n_max, 3) int64. Returns how many keys were written (0 when
    origin and end share a voxel, exactly as OctoMap); steps as _step, stops as _walk_ends.
    """
    (same, kx, ky, kz, sx, sy, sz, tmx, tmy, tmz, tdx, tdy, tdz, kex, key_, kez,
     length) = walk_start(ox, oy, oz, ex, ey, ez, res, inv_res)
    if same:
        return 0
    n_max = out.shape[0]
    out[0, 0] = kx
    out[0, 1] = ky
    out[0, 2] = kz
    n = 1
    while n < n_max:
        dim, kx, ky, kz, tmx, tmy, tmz = _step(kx, ky, kz, sx, sy, sz, tmx, tmy, tmz,
                                               tdx, tdy, tdz)
        if _walk_ends(kx, ky, kz, kex, key_, kez, tmx, tmy, tmz, length):
            break
        out[n, 0] = kx
        out[n, 1] = ky
        out[n, 2] = kz
        n += 1
    return n


@njit(cache=True)
def _norm_f32(dx, dy, dz):
    """OctoMap's Vector3::norm(): float32 sum of squares, square root in double."""
    return np.sqrt(np.float64(dx * dx + dy * dy + dz * dz))


@njit(cache=True)
def _in_bounds(x, y, z, inv_res):
    lim = VOXEL_INDEX_LIMIT
    return (abs(voxel_key(x, inv_res)) < lim and abs(voxel_key(y, inv_res)) < lim
            and abs(voxel_key(z, inv_res)) < lim)


@njit(cache=True)
def truncated_end(ox, oy, oz, dx, dy, dz, max_range_f32):
    """origin + normalized(d) * max_range, in OctoMap's float32 arithmetic."""
    nrm = np.float32(_norm_f32(dx, dy, dz))
    ux = dx / nrm
    uy = dy / nrm
    uz = dz / nrm
    return ox + ux * max_range_f32, oy + uy * max_range_f32, oz + uz * max_range_f32


@njit(cache=True)
def classify_rays(origins, points, free_from, min_range, max_range, inv_res, kinds, ends, side,
                  box):
    """Decide per return what it does to the map (KIND_*) and where its walk ends.

    origins, points: (N, 3) float32; rows from free_from on hold directions of no-return rays
    (free out to max_range). kinds (N,) int8, ends (N, 3) float32 and side (N,) int8 (the
    half-plane dy >= 0 of the ray, to split work spatially between threads) are outputs, and
    box (3, 4) int64: per axis the smallest and largest voxel key of the walked rays' origins
    and ends (columns 0, 1) and of their origins alone (columns 2, 3).
    Returns the largest |key difference| sum over walked rays (a bound on walk length).
    """
    mr32 = np.float32(max_range)
    longest = 0
    for a in range(3):
        box[a, 0] = box[a, 2] = VOXEL_INDEX_LIMIT
        box[a, 1] = box[a, 3] = -VOXEL_INDEX_LIMIT
    for i in range(points.shape[0]):
        ox, oy, oz = origins[i, 0], origins[i, 1], origins[i, 2]
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        if not (np.isfinite(ox) and np.isfinite(oy) and np.isfinite(oz)
                and np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            kinds[i] = KIND_NONFINITE
            continue
        if i >= free_from:
            dx, dy, dz = px, py, pz
            rng = np.inf if (dx != 0 or dy != 0 or dz != 0) else 0.0
        else:
            dx = px - ox
            dy = py - oy
            dz = pz - oz
            rng = _norm_f32(dx, dy, dz)
        if rng <= min_range:
            kinds[i] = KIND_TOO_SHORT
            continue
        if rng <= max_range:
            kind = KIND_HIT
            ex, ey, ez = px, py, pz
        else:
            kind = KIND_FREE
            ex, ey, ez = truncated_end(ox, oy, oz, dx, dy, dz, mr32)
        if not (_in_bounds(ox, oy, oz, inv_res) and _in_bounds(ex, ey, ez, inv_res)):
            kinds[i] = KIND_OUT_OF_BOUNDS
            continue
        kinds[i] = kind
        side[i] = 1 if ey - oy >= 0 else 0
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


@njit(cache=True)
def _start_block(slot, block_stamp, scan_bits, scan_id):
    """Start this scan's 512-bit 'already touched' set of a block, once per block and scan."""
    block_stamp[slot] = scan_id
    for w in range(scan_bits.shape[1]):
        scan_bits[slot, w] = 0


@njit(cache=True)
def mark_hits(ends, kinds, inv_res, table_keys, table_vals, block_keys, counters,
              block_stamp, scan_bits, hit_stamp, hit_bits, scan_id, start):
    """Mark the end voxel of every KIND_HIT ray in the scan's touched and hit sets.

    Per block, a scan stamp and a 512-bit set (one cache line) say which voxels this scan
    already holds (block_stamp / scan_bits), and a second stamped set which of them are hits
    (hit_stamp / hit_bits). Resumable: returns (status, ray index to resume at) when the
    block pool is full.
    """
    for i in range(start, kinds.shape[0]):
        if kinds[i] != KIND_HIT:
            continue
        kx = voxel_key(ends[i, 0], inv_res)
        ky = voxel_key(ends[i, 1], inv_res)
        kz = voxel_key(ends[i, 2], inv_res)
        slot = obtain_block(table_keys, table_vals, block_keys, counters, pack_block(kx, ky, kz))
        if slot < 0:
            return NEED_BLOCKS, i
        if block_stamp[slot] != scan_id:
            _start_block(slot, block_stamp, scan_bits, scan_id)
        if hit_stamp[slot] != scan_id:
            _start_block(slot, hit_stamp, hit_bits, scan_id)
        loc = local_index(kx, ky, kz)
        bit = np.int64(1) << (loc & 63)
        scan_bits[slot, loc >> 6] |= bit
        hit_bits[slot, loc >> 6] |= bit
    return DONE, kinds.shape[0]


# saved walk state of a deferred ray: kx, ky, kz, steps (int64) and tmx, tmy, tmz (float64)
DEFER_INTS = 4
DEFER_FLOATS = 3


@njit(cache=True)
def _save_walk(defer_ray, defer_int, defer_float, n, i, kx, ky, kz, steps, tmx, tmy, tmz):
    """Save ray i's walk state (to finish it later); returns the new count."""
    defer_ray[n] = i
    defer_int[n, 0] = kx
    defer_int[n, 1] = ky
    defer_int[n, 2] = kz
    defer_int[n, 3] = steps
    defer_float[n, 0] = tmx
    defer_float[n, 1] = tmy
    defer_float[n, 2] = tmz
    return n + 1


@njit(cache=True)
def walk_rays(origins, ends, kinds, res, inv_res, max_steps, ray_ids, n_jobs, from_saved,
              saved_int, saved_float, table_keys, table_vals, block_keys, counters,
              block_stamp, scan_bits, scan_id):
    """Walk HIT / FREE rays (as ray_keys) and add their voxels to the scan's touched set.

    Jobs are the rays ray_ids[:n_jobs] from their start, or (from_saved) from their saved
    walk state saved_int / saved_float[:n_jobs]. Missing blocks are created; (status, job to
    redo) comes back when the pool is full (redoing a ray only revisits its own voxels).
    The walk is written out here, not per voxel through ray_keys, because a call per voxel
    costs more than the walk.
    """
    cur_key = np.int64(EMPTY)
    cur_slot = np.int64(-1)
    mask = table_keys.shape[0] - 1
    for job in range(n_jobs):
        i = ray_ids[job]
        if kinds[i] != KIND_HIT and kinds[i] != KIND_FREE:
            continue
        (same, kx, ky, kz, sx, sy, sz, tmx, tmy, tmz, tdx, tdy, tdz, kex, key_, kez,
         length) = walk_start(origins[i, 0], origins[i, 1], origins[i, 2],
                              ends[i, 0], ends[i, 1], ends[i, 2], res, inv_res)
        if same:
            continue
        steps = 0
        if from_saved:
            kx, ky, kz, steps = (saved_int[job, 0], saved_int[job, 1], saved_int[job, 2],
                                 saved_int[job, 3])
            tmx, tmy, tmz = saved_float[job, 0], saved_float[job, 1], saved_float[job, 2]
        new_block = True
        while True:
            # visit (kx, ky, kz): the origin voxel first, then every voxel the walk enters;
            # the block can only change when the stepped axis wraps its 3 low bits
            if new_block:
                bkey = pack_block(kx, ky, kz)
                if bkey != cur_key:
                    slot = -1
                    hs = _hash_slot(bkey, mask)
                    while table_keys[hs] != EMPTY:
                        if table_keys[hs] == bkey:
                            slot = table_vals[hs]
                            break
                        hs = (hs + 1) & mask
                    if slot < 0:   # a new block (rare): the slow path
                        slot = obtain_block(table_keys, table_vals, block_keys, counters, bkey)
                        if slot < 0:
                            return NEED_BLOCKS, job
                    cur_key = bkey
                    cur_slot = slot
                    if block_stamp[cur_slot] != scan_id:
                        _start_block(cur_slot, block_stamp, scan_bits, scan_id)
            loc = local_index(kx, ky, kz)
            scan_bits[cur_slot, loc >> 6] |= np.int64(1) << (loc & 63)
            steps += 1
            if steps > max_steps:
                break
            dim, kx, ky, kz, tmx, tmy, tmz = _step(kx, ky, kz, sx, sy, sz, tmx, tmy, tmz,
                                                   tdx, tdy, tdz)
            if dim == 0:
                new_block = (kx & BLOCK_MASK) == (0 if sx > 0 else BLOCK_MASK)
            elif dim == 1:
                new_block = (ky & BLOCK_MASK) == (0 if sy > 0 else BLOCK_MASK)
            else:
                new_block = (kz & BLOCK_MASK) == (0 if sz > 0 else BLOCK_MASK)
            if _walk_ends(kx, ky, kz, kex, key_, kez, tmx, tmy, tmz, length):
                break
    return DONE, n_jobs


GRID_WORDS = BLOCK_VOXELS // 64


@njit(cache=True)
def walk_rays_grid(origins, ends, kinds, res, inv_res, max_steps, ray_ids, n_jobs,
                   table_keys, table_vals, block_stamp, scan_bits, grid_lo, grid_n, grid_meta,
                   grid_bits, grid_cells, scan_id, defer_ray, defer_int, defer_float):
    """walk_rays for one thread: no allocation, its touched set in a dense grid of blocks.

    The grid covers blocks grid_lo + [0, grid_n) per axis; cell g = (z * ny + y) * nx + x
    holds grid_meta[g] = scan_id << 32 | (slot + 1) (slot -1: no such block; scan ids stay
    below 2^31) once this scan visited it, and its 512-bit set grid_bits[8g : 8g + 8], started
    from the block's shared set (the scan's hits). So each step costs a few integer
    operations and two loads, without the block-change test and hash lookup of walk_rays,
    whose branch mispredicts.
    A ray that meets a missing block or leaves the grid is saved to defer_* (to be finished
    by walk_rays); the shared table and sets are only read. grid_cells lists the visited
    cells (for merge_grids). Returns (cells visited, rays deferred).
    """
    bx0, by0, bz0 = grid_lo[0], grid_lo[1], grid_lo[2]
    unx, uny, unz = np.uint64(grid_n[0]), np.uint64(grid_n[1]), np.uint64(grid_n[2])
    stamp_hi = np.int64(scan_id) << 32
    n_cells = 0
    n_defer = 0
    for job in range(n_jobs):
        i = ray_ids[job]
        if kinds[i] != KIND_HIT and kinds[i] != KIND_FREE:
            continue
        (same, kx, ky, kz, sx, sy, sz, tmx, tmy, tmz, tdx, tdy, tdz, kex, key_, kez,
         length) = walk_start(origins[i, 0], origins[i, 1], origins[i, 2],
                              ends[i, 0], ends[i, 1], ends[i, 2], res, inv_res)
        if same:
            continue
        steps = 0
        while True:
            # unsigned offsets: one test per axis, and indices without negative wraparound
            gx = np.uint64((kx >> BLOCK_SHIFT) - bx0)
            gy = np.uint64((ky >> BLOCK_SHIFT) - by0)
            gz = np.uint64((kz >> BLOCK_SHIFT) - bz0)
            if gx >= unx or gy >= uny or gz >= unz:
                n_defer = _save_walk(defer_ray, defer_int, defer_float, n_defer, i,
                                     kx, ky, kz, steps, tmx, tmy, tmz)
                break
            g = (gz * uny + gy) * unx + gx
            meta = grid_meta[g]
            # one test in the common case: visited in this scan and the block exists, that is
            # meta - stamp_hi in [1, 2^32)
            if np.uint64(meta - stamp_hi - 1) >= np.uint64(0xFFFFFFFF):
                if (meta >> 32) != scan_id:   # first visit of this cell in this scan
                    if n_cells >= grid_cells.shape[0]:   # only if the grid outgrew the list
                        n_defer = _save_walk(defer_ray, defer_int, defer_float, n_defer, i,
                                             kx, ky, kz, steps, tmx, tmy, tmz)
                        break
                    slot = find_block(table_keys, table_vals, pack_block(kx, ky, kz))
                    shared = slot >= 0 and block_stamp[slot] == scan_id
                    for w in range(GRID_WORDS):
                        grid_bits[g * np.uint64(GRID_WORDS) + np.uint64(w)] = (
                            scan_bits[slot, w] if shared else 0)
                    meta = stamp_hi | (slot + 1)
                    grid_meta[g] = meta
                    grid_cells[n_cells] = g
                    n_cells += 1
                if (meta & 0xFFFFFFFF) == 0:   # no such block: the serial walk creates it
                    n_defer = _save_walk(defer_ray, defer_int, defer_float, n_defer, i,
                                         kx, ky, kz, steps, tmx, tmy, tmz)
                    break
            loc = local_index(kx, ky, kz)
            word = g * np.uint64(GRID_WORDS) + np.uint64(loc >> 6)
            grid_bits[word] |= np.int64(1) << (loc & 63)
            steps += 1
            if steps > max_steps:
                break
            dim, kx, ky, kz, tmx, tmy, tmz = _step(kx, ky, kz, sx, sy, sz, tmx, tmy, tmz,
                                                   tdx, tdy, tdz)
            if _walk_ends(kx, ky, kz, kex, key_, kez, tmx, tmy, tmz, length):
                break
    return n_cells, n_defer


@njit(cache=True, parallel=True)
def walk_rays_grid_parallel(origins, ends, kinds, res, inv_res, max_steps, ray_ids, n_rays,
                            table_keys, table_vals, block_stamp, scan_bits, grid_lo, grid_n,
                            grid_meta, grid_bits, grid_cells, scan_id, n_cells, defer_ray,
                            defer_int, defer_float, n_defer):
    """walk_rays_grid on fixed groups of rays (ray_ids[c, :n_rays[c]]) in parallel, one
    group per thread with its own grid row (grid_* [c]) and defer_* row.

    n_cells / n_defer get the counts. Groups are fixed by the caller, so results never
    depend on the number of threads.
    """
    for c in prange(ray_ids.shape[0]):
        nc, nd = walk_rays_grid(origins, ends, kinds, res, inv_res, max_steps, ray_ids[c],
                                n_rays[c], table_keys, table_vals, block_stamp, scan_bits,
                                grid_lo, grid_n, grid_meta[c], grid_bits[c], grid_cells[c],
                                scan_id, defer_ray[c], defer_int[c], defer_float[c])
        n_cells[c] = nc
        n_defer[c] = nd


@njit(cache=True)
def merge_grids(grid_meta, grid_bits, grid_cells, n_cells, block_stamp, scan_bits, scan_id):
    """OR the threads' grid sets into the blocks' shared sets (the union, in any order)."""
    for c in range(grid_cells.shape[0]):
        for t in range(n_cells[c]):
            g = grid_cells[c, t]
            slot = (grid_meta[c, g] & 0xFFFFFFFF) - 1
            if slot < 0:
                continue
            if block_stamp[slot] != scan_id:
                _start_block(slot, block_stamp, scan_bits, scan_id)
            for w in range(GRID_WORDS):
                scan_bits[slot, w] |= grid_bits[c, g * GRID_WORDS + w]


@njit(cache=True)
def entropy_bits(p):
    """Binary entropy in bits; 0 at p = 0 or 1."""
    if p <= 0.0 or p >= 1.0:
        return 0.0
    return -(p * np.log2(p) + (1.0 - p) * np.log2(1.0 - p))


@njit(cache=True)
def probability_of(log_odds):
    """OctoMap's probability(): 1 - 1 / (1 + exp(L)) in double."""
    return 1.0 - 1.0 / (1.0 + np.exp(np.float64(log_odds)))


ENTROPY_CACHE = 4096


def new_entropy_cache(rows):
    """Direct-mapped memos of H(p(L)) keyed by the float32 log-odds value (few distinct ones),
    one row per parallel worker."""
    return np.full((rows, ENTROPY_CACHE), np.nan, dtype=np.float32), np.zeros((rows, ENTROPY_CACHE))


@njit(cache=True)
def memo_index(L):
    """Slot of a float32 log-odds value in the entropy memo (direct-mapped).

    Callers test cache_l[i] == L inline and otherwise fill the slot with
    entropy_bits(probability_of(L)): the value is the same either way. (The test is written
    out at each use because a call passing arrays costs more than the memo saves.)
    """
    return np.int64(abs(np.float64(L)) * 4099.37) & (ENTROPY_CACHE - 1)


ENTROPY_UNITS_PER_BIT = 2.0 ** 32


@njit(cache=True)
def entropy_fixed(h):
    """Entropy in bits as an integer number of 2^-32 bit (rounded), for order-free totals."""
    return np.int64(h * ENTROPY_UNITS_PER_BIT + 0.5)


@njit(cache=True)
def updated(log_odds, delta, lo, hi):
    """One clamped log-odds update in float32, as OctoMap's updateNodeLogOdds."""
    v = log_odds + delta
    if v < lo:
        return lo
    if v > hi:
        return hi
    return v


@njit(cache=True)
def stamped_blocks(block_stamp, n_blocks, scan_id, out):
    """Slots of the blocks this scan touched, in slot order, into out; returns the count."""
    n = 0
    for s in range(n_blocks):
        if block_stamp[s] == scan_id:
            out[n] = s
            n += 1
    return n


@njit(cache=True)
def apply_updates(blocks, first, last, scan_bits, hit_stamp, hit_bits, scan_id, log_odds,
                  known, hit, miss, lo, hi, totals):
    """Update every voxel of the scan's touched sets of blocks[first:last]: hit where the
    hit set has it, miss elsewhere.

    Block by block, in voxel order, so log_odds / known ((blocks, 512)) are read nearly in
    order. scan_bits / hit_bits are the sets as uint64. totals (int64) gets the changes of
    [known, occupied, entropy of known voxels in units of 2^-32 bit] and the counts
    [voxels updated, voxels hit] (integers add up the same in any order: totals never
    depend on threads); hit, miss, lo, hi float32.
    Log-odds take few distinct values, so each (value, hit or miss) transition is memoized:
    the new value, and the entropy units and occupancy before and after.
    """
    one = np.uint64(1)
    memo_l = np.full((2, ENTROPY_CACHE), np.nan, dtype=np.float32)
    memo_after = np.empty((2, ENTROPY_CACHE), dtype=np.float32)
    memo_units = np.empty((2, ENTROPY_CACHE, 2), dtype=np.int64)   # before, after
    memo_occ = np.empty((2, ENTROPY_CACHE, 2), dtype=np.int64)
    n_new = 0
    n_occ = 0
    units = 0
    n_upd = 0
    n_hit = 0
    for b in range(first, last):
        slot = blocks[b]
        hits_live = hit_stamp[slot] == scan_id
        for wi in range(GRID_WORDS):
            bits = scan_bits[slot, wi]
            hbits = hit_bits[slot, wi] if hits_live else np.uint64(0)
            while bits != 0:
                tz = np.int64(trailing_zeros(bits))
                bits &= bits - one
                loc = wi * 64 + tz
                h = np.int64((hbits >> np.uint64(tz)) & one)
                before = log_odds[slot, loc]
                m = memo_index(before)
                if memo_l[h, m] != before:
                    after = updated(before, hit if h else miss, lo, hi)
                    memo_l[h, m] = before
                    memo_after[h, m] = after
                    memo_units[h, m, 0] = entropy_fixed(entropy_bits(probability_of(before)))
                    memo_units[h, m, 1] = entropy_fixed(entropy_bits(probability_of(after)))
                    memo_occ[h, m, 0] = 1 if before > 0 else 0
                    memo_occ[h, m, 1] = 1 if after > 0 else 0
                kn = np.int64(known[slot, loc])
                # an unknown voxel counts nothing before (known 0: no entropy, not occupied)
                n_new += 1 - kn
                units += memo_units[h, m, 1] - kn * memo_units[h, m, 0]
                n_occ += memo_occ[h, m, 1] - kn * memo_occ[h, m, 0]
                known[slot, loc] = 1
                log_odds[slot, loc] = memo_after[h, m]
                n_upd += 1
                n_hit += h
    totals[0] += n_new
    totals[1] += n_occ
    totals[2] += units
    totals[3] += n_upd
    totals[4] += n_hit


@njit(cache=True, parallel=True)
def apply_updates_parallel(blocks, n_blocks, scan_bits, hit_stamp, hit_bits, scan_id, log_odds,
                           known, hit, miss, lo, hi, chunk_totals):
    """apply_updates on fixed chunks of the blocks (one row of chunk_totals each) in
    parallel; the chunks hold disjoint voxels."""
    n_chunks = chunk_totals.shape[0]
    for c in prange(n_chunks):
        chunk_totals[c, :] = 0
        apply_updates(blocks, n_blocks * c // n_chunks, n_blocks * (c + 1) // n_chunks,
                      scan_bits, hit_stamp, hit_bits, scan_id, log_odds, known, hit, miss, lo,
                      hi, chunk_totals[c])


@njit(cache=True)
def recount(log_odds, known, n_blocks, totals):
    """Recompute [known, occupied, entropy_bits] over all blocks (a check on the totals)."""
    totals[:] = 0.0
    for s in range(n_blocks):
        for v in range(BLOCK_VOXELS):
            if known[s, v]:
                L = log_odds[s, v]
                totals[0] += 1.0
                if L > 0:
                    totals[1] += 1.0
                totals[2] += entropy_bits(probability_of(L))


@njit(cache=True)
def lookup_log_odds(points, inv_res, table_keys, table_vals, log_odds, known, out_l, out_known):
    """Log-odds and known flag of the voxels holding `points` (float32 (M, 3))."""
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        out_l[i] = 0.0
        out_known[i] = False
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            continue
        if not _in_bounds(x, y, z, inv_res):
            continue
        ix = voxel_key(x, inv_res)
        iy = voxel_key(y, inv_res)
        iz = voxel_key(z, inv_res)
        slot = find_block(table_keys, table_vals, pack_block(ix, iy, iz))
        if slot < 0:
            continue
        loc = local_index(ix, iy, iz)
        if known[slot, loc]:
            out_l[i] = log_odds[slot, loc]
            out_known[i] = True


@njit(cache=True)
def gain_rays(origins, dirs, max_range, res, inv_res, table_keys, table_vals, log_odds, known,
              hit, miss, lo, hi, record, gains, counts, rec_block, rec_local, rec_h, offsets):
    """Expected gain (DESIGN 5) of rays from origins along dirs out to max_range.

    V_j = the free walk plus the end voxel (both ends included). With `record`, the voxels and
    their entropies before the scan are stored (rec_*, CSR by offsets) for realized gain.
    Rays with a non-finite or zero input, or leaving the key range, get gain 0 and |V| = 0.
    """
    mr32 = np.float32(max_range)
    mask = table_keys.shape[0] - 1
    span = np.int64(np.ceil(max_range * inv_res)) + 2
    buf = np.empty((3 * span + 8, 3), dtype=np.int64)
    g_block = np.empty(buf.shape[0], dtype=np.int64)
    g_local = np.empty(buf.shape[0], dtype=np.int64)
    g_known = np.empty(buf.shape[0], dtype=np.bool_)
    g_l = np.empty(buf.shape[0], dtype=np.float32)
    memo_l = np.full(ENTROPY_CACHE, np.nan, dtype=np.float32)
    memo_v = np.empty((ENTROPY_CACHE, 4))
    zero = np.float32(0.0)
    unknown_h_hit = entropy_bits(probability_of(updated(zero, hit, lo, hi)))
    unknown_h_miss = entropy_bits(probability_of(updated(zero, miss, lo, hi)))
    pos = 0
    for j in range(dirs.shape[0]):
        offsets[j] = pos
        gains[j] = 0.0
        counts[j] = 0
        ox, oy, oz = origins[j, 0], origins[j, 1], origins[j, 2]
        dx, dy, dz = dirs[j, 0], dirs[j, 1], dirs[j, 2]
        if not (np.isfinite(ox) and np.isfinite(oy) and np.isfinite(oz)
                and np.isfinite(dx) and np.isfinite(dy) and np.isfinite(dz)):
            continue
        if dx == 0 and dy == 0 and dz == 0:
            continue
        ex, ey, ez = truncated_end(ox, oy, oz, dx, dy, dz, mr32)
        if not (_in_bounds(ox, oy, oz, inv_res) and _in_bounds(ex, ey, ez, inv_res)):
            continue
        n = ray_keys(ox, oy, oz, ex, ey, ez, res, inv_res, buf)
        buf[n, 0] = voxel_key(ex, inv_res)
        buf[n, 1] = voxel_key(ey, inv_res)
        buf[n, 2] = voxel_key(ez, inv_res)
        n += 1
        # gather the voxels' states first: these loads do not depend on each other, so
        # their cache misses overlap
        cur_key = np.int64(EMPTY)
        cur_slot = np.int64(-1)
        for k in range(n):
            ix, iy, iz = buf[k, 0], buf[k, 1], buf[k, 2]
            bkey = pack_block(ix, iy, iz)
            loc = local_index(ix, iy, iz)
            if bkey != cur_key:
                cur_key = bkey
                cur_slot = -1
                hs = _hash_slot(bkey, mask)
                while table_keys[hs] != EMPTY:
                    if table_keys[hs] == bkey:
                        cur_slot = table_vals[hs]
                        break
                    hs = (hs + 1) & mask
            g_block[k] = bkey
            g_local[k] = loc
            g_known[k] = cur_slot >= 0 and known[cur_slot, loc] != 0
            g_l[k] = log_odds[cur_slot, loc] if g_known[k] else np.float32(0.0)
        prod_free = 1.0      # probability that the beam got through all voxels so far
        miss_gain = 0.0      # entropy removed by misses on all voxels so far
        r = 0.0
        for k in range(n):
            if g_known[k]:
                # p, H, H after a hit, H after a miss: functions of L, memoized by L
                L = g_l[k]
                m = memo_index(L)
                if memo_l[m] != L:
                    memo_l[m] = L
                    memo_v[m, 0] = probability_of(L)
                    memo_v[m, 1] = entropy_bits(probability_of(L))
                    memo_v[m, 2] = entropy_bits(probability_of(updated(L, hit, lo, hi)))
                    memo_v[m, 3] = entropy_bits(probability_of(updated(L, miss, lo, hi)))
                o, h, h_hit, h_miss = memo_v[m, 0], memo_v[m, 1], memo_v[m, 2], memo_v[m, 3]
            else:
                o, h, h_hit, h_miss = 0.5, 1.0, unknown_h_hit, unknown_h_miss
            r += prod_free * o * (miss_gain + h - h_hit)
            miss_gain += h - h_miss
            prod_free *= 1.0 - o
            if record:
                rec_block[pos] = g_block[k]
                rec_local[pos] = g_local[k]
                rec_h[pos] = h
            pos += 1
        r += prod_free * miss_gain
        gains[j] = r
        counts[j] = n
        if not record:
            pos = 0
    offsets[dirs.shape[0]] = pos
    return pos


@njit(cache=True, parallel=True)
def gain_rays_parallel(origins, dirs, max_range, res, inv_res, table_keys, table_vals, log_odds,
                       known, hit, miss, lo, hi, record, gains, counts, rec_block, rec_local,
                       rec_h, offsets, span, used):
    """gain_rays on fixed contiguous halves of the rays in parallel.

    Half c records from rec_*[first_c * span] on and writes its offsets (relative to its own
    records) to offsets[first_c + c : last_c + c + 1]; used[c] gets its record count.
    """
    k = dirs.shape[0]
    n_chunks = used.shape[0]
    for c in prange(n_chunks):
        a = k * c // n_chunks
        b = k * (c + 1) // n_chunks
        r0 = a * span if record else 0
        r1 = b * span if record else 1
        used[c] = gain_rays(origins[a:b], dirs[a:b], max_range, res, inv_res, table_keys,
                            table_vals, log_odds, known, hit, miss, lo, hi, record, gains[a:b],
                            counts[a:b], rec_block[r0:r1], rec_local[r0:r1], rec_h[r0:r1],
                            offsets[a + c:b + c + 1])


@njit(cache=True)
def realized_from_record(offsets, rec_block, rec_local, rec_h, table_keys, table_vals,
                         log_odds, known, out, cache_l, cache_h):
    """r*_j = sum over the recorded V_j of H(before) - H(now)."""
    mask = table_keys.shape[0] - 1
    cur_key = np.int64(EMPTY)
    cur_slot = np.int64(-1)
    for j in range(offsets.shape[0] - 1):
        s = 0.0
        for t in range(offsets[j], offsets[j + 1]):
            bkey = rec_block[t]
            if bkey != cur_key:
                cur_key = bkey
                cur_slot = -1
                hs = _hash_slot(bkey, mask)
                while table_keys[hs] != EMPTY:
                    if table_keys[hs] == bkey:
                        cur_slot = table_vals[hs]
                        break
                    hs = (hs + 1) & mask
            loc = rec_local[t]
            h_now = 1.0
            if cur_slot >= 0 and known[cur_slot, loc]:
                L = log_odds[cur_slot, loc]
                m = memo_index(L)
                if cache_l[m] != L:
                    cache_l[m] = L
                    cache_h[m] = entropy_bits(probability_of(L))
                h_now = cache_h[m]
            s += rec_h[t] - h_now
        out[j] = s


@njit(cache=True, parallel=True)
def realized_from_record_parallel(offsets, rec_block, rec_local, rec_h, table_keys, table_vals,
                                  log_odds, known, out, cache_l, cache_h):
    """realized_from_record on fixed contiguous chunks of the rays (one memo row each) in
    parallel; each r*_j is summed in the same order as serially."""
    k = out.shape[0]
    n_chunks = cache_l.shape[0]
    for c in prange(n_chunks):
        a = k * c // n_chunks
        b = k * (c + 1) // n_chunks
        realized_from_record(offsets[a:b + 1], rec_block, rec_local, rec_h, table_keys,
                             table_vals, log_odds, known, out[a:b], cache_l[c], cache_h[c])


@njit(cache=True)
def collect_voxels(block_keys, n_blocks, log_odds, known, min_log_odds, res, centers, probs):
    """Centres and probabilities of known voxels with log-odds > min_log_odds; returns count."""
    n = 0
    for s in range(n_blocks):
        for v in range(BLOCK_VOXELS):
            if known[s, v] and log_odds[s, v] > min_log_odds:
                ix, iy, iz = unpack_voxel(block_keys[s], v)
                if n < centers.shape[0]:
                    centers[n, 0] = (ix + 0.5) * res
                    centers[n, 1] = (iy + 0.5) * res
                    centers[n, 2] = (iz + 0.5) * res
                    probs[n] = probability_of(log_odds[s, v])
                n += 1
    return n


@njit(cache=True)
def count_above(log_odds, known, n_blocks, min_log_odds):
    n = 0
    for s in range(n_blocks):
        for v in range(BLOCK_VOXELS):
            if known[s, v] and log_odds[s, v] > min_log_odds:
                n += 1
    return n


@njit(cache=True)
def set_voxels(points, values, inv_res, table_keys, table_vals, block_keys, counters,
               log_odds, known, totals, start):
    """Overwrite the log-odds of the voxels holding points (a prior map); resumable."""
    for i in range(start, points.shape[0]):
        ix = voxel_key(points[i, 0], inv_res)
        iy = voxel_key(points[i, 1], inv_res)
        iz = voxel_key(points[i, 2], inv_res)
        slot = obtain_block(table_keys, table_vals, block_keys, counters, pack_block(ix, iy, iz))
        if slot < 0:
            return i
        loc = local_index(ix, iy, iz)
        if known[slot, loc]:
            totals[2] -= entropy_fixed(entropy_bits(probability_of(log_odds[slot, loc])))
            if log_odds[slot, loc] > 0:
                totals[1] -= 1
        else:
            totals[0] += 1
            known[slot, loc] = 1
        log_odds[slot, loc] = values[i]
        totals[2] += entropy_fixed(entropy_bits(probability_of(values[i])))
        if values[i] > 0:
            totals[1] += 1
    return points.shape[0]
