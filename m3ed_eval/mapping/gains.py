"""Per-ray information gains (docs/method.md, "Gains"): expected gain before a scan, realized after.

The probe's V_j and entropies are recorded CSR-style by gain_rays and re-read by realized_*.
"""

import numpy as np
from numba import njit

from m3ed_eval.formulas import EXTRA_FORMULAS
from m3ed_eval.mapping.bundles import GainOut, RayRecord
from m3ed_eval.mapping.entropy import ENTROPY_CACHE, entropy_bits, memo_index, probability_of, updated
from m3ed_eval.mapping.keys import EMPTY, find_block, finite3, in_bounds, local_index, pack_block, voxel_key
from m3ed_eval.mapping.walk import ray_keys, truncated_end

# columns of GainOut.extra, one per formula besides fsmi (docs/method.md, "Expected-gain formulas")
VISIBLE_ENTROPY = EXTRA_FORMULAS.index("visible-entropy")
UNKNOWN = EXTRA_FORMULAS.index("unknown")
AVERAGE_ENTROPY = EXTRA_FORMULAS.index("average-entropy")


@njit(cache=True, nogil=True)
def _gather_states(buf, n, arrays, g_block, g_local, g_known, g_l):
    """The block key, local index, known flag and log-odds (0 when unknown) of the n voxels in buf."""
    table_keys, table_vals, log_odds, known = arrays.table_keys, arrays.table_vals, arrays.log_odds, arrays.known
    cur_key = np.int64(EMPTY)
    cur_slot = np.int64(-1)
    for k in range(n):
        ix, iy, iz = buf[k, 0], buf[k, 1], buf[k, 2]
        bkey = pack_block(ix, iy, iz)
        loc = local_index(ix, iy, iz)
        if bkey != cur_key:
            cur_key = bkey
            cur_slot = find_block(table_keys, table_vals, bkey)
        g_block[k] = bkey
        g_local[k] = loc
        g_known[k] = cur_slot >= 0 and known[cur_slot, loc] != 0
        g_l[k] = log_odds[cur_slot, loc] if g_known[k] else np.float32(0.0)


@njit(cache=True, nogil=True)
def _other_formulas_step(visible, unknown, average, open_ray, prod_free, o, h, known):
    """The running sums of visible-entropy, unknown and average-entropy after one more voxel
    (probability o, entropy h, reached with probability prod_free); open_ray: no p > 0.5 before it."""
    visible += prod_free * h
    if open_ray:
        average += h
        if not known:
            unknown += 1.0
        open_ray = o <= 0.5
    return visible, unknown, average, open_ray


@njit(cache=True, nogil=True)
def gain_rays(origins, dirs, geometry, arrays, model, out, record):
    """Expected gain (docs/method.md, "Gains") of rays from origins along dirs out to max_range.

    V_j = the free walk plus the end voxel (both ends included); out (GainOut) gets the gains
    and |V_j|, and, when out.extra has a row per ray, the other formulas' gains in the same walk
    (columns VISIBLE_ENTROPY, UNKNOWN, AVERAGE_ENTROPY). With record.on, the voxels and their entropies before the scan are stored in
    record (CSR by record.offsets) for realized gain; record.offsets is written either way.
    Rays with a non-finite or zero input, or leaving the key range, get gain 0 and |V| = 0.
    Returns the number of record entries written.
    """
    res, inv_res, max_range = geometry.res, geometry.inv_res, geometry.max_range
    hit, miss, lo, hi = model.hit, model.miss, model.lo, model.hi
    gains, counts, extra = out.gains, out.counts, out.extra
    with_extra = extra.shape[0] > 0
    extra[:] = 0.0  # rays skipped below keep 0 in every formula
    offsets = record.offsets
    mr32 = np.float32(max_range)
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
        if not (finite3(ox, oy, oz) and finite3(dx, dy, dz)):
            continue
        if dx == 0 and dy == 0 and dz == 0:
            continue
        ex, ey, ez = truncated_end(ox, oy, oz, dx, dy, dz, mr32)
        if not (in_bounds(ox, oy, oz, inv_res) and in_bounds(ex, ey, ez, inv_res)):
            continue
        n = ray_keys((ox, oy, oz), (ex, ey, ez), res, inv_res, buf)
        buf[n, 0] = voxel_key(ex, inv_res)
        buf[n, 1] = voxel_key(ey, inv_res)
        buf[n, 2] = voxel_key(ez, inv_res)
        n += 1
        # gather the voxels' states first: these loads do not depend on each other, so
        # their cache misses overlap
        _gather_states(buf, n, arrays, g_block, g_local, g_known, g_l)
        prod_free = 1.0  # probability that the beam got through all voxels so far
        miss_gain = 0.0  # entropy removed by misses on all voxels so far
        r = 0.0
        visible = 0.0  # sum of P(the beam reaches k) H(o_k)
        unknown = 0.0  # unknown voxels before the first one with p > 0.5
        average = 0.0  # sum of H(o_k) up to and including the first voxel with p > 0.5
        open_ray = True  # no voxel with p > 0.5 met yet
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
            if with_extra:
                visible, unknown, average, open_ray = _other_formulas_step(
                    visible, unknown, average, open_ray, prod_free, o, h, g_known[k]
                )
            r += prod_free * o * (miss_gain + h - h_hit)
            miss_gain += h - h_miss
            prod_free *= 1.0 - o
            if record.on:
                record.block[pos] = g_block[k]
                record.local[pos] = g_local[k]
                record.h[pos] = h
            pos += 1
        r += prod_free * miss_gain
        gains[j] = r
        counts[j] = n
        if with_extra:
            extra[j, VISIBLE_ENTROPY] = visible
            extra[j, UNKNOWN] = unknown
            extra[j, AVERAGE_ENTROPY] = average
        if not record.on:
            pos = 0
    offsets[dirs.shape[0]] = pos
    return pos


@njit(cache=True, nogil=True)
def gain_rays_chunks(origins, dirs, geometry, arrays, model, out, record, span, used, first, last):
    """gain_rays on chunks first..last-1 of len(used) fixed contiguous chunks of the rays (one
    worker's run of them: kernel_threads.split runs the workers side by side).

    Chunk c records from record.*[first_c * span] on and writes its offsets (relative to its
    own records) to record.offsets[first_c + c : last_c + c + 1]; used[c] gets its record count.
    """
    k = dirs.shape[0]
    n_chunks = used.shape[0]
    for c in range(first, last):
        a = k * c // n_chunks
        b = k * (c + 1) // n_chunks
        r0 = a * span if record.on else 0
        r1 = b * span if record.on else 1
        extra = out.extra[a:b] if out.extra.shape[0] > 0 else out.extra
        chunk_out = GainOut(out.gains[a:b], out.counts[a:b], extra)
        chunk_record = RayRecord(
            record.on, record.block[r0:r1], record.local[r0:r1], record.h[r0:r1], record.offsets[a + c : b + c + 1]
        )
        used[c] = gain_rays(origins[a:b], dirs[a:b], geometry, arrays, model, chunk_out, chunk_record)


@njit(cache=True, nogil=True)
def realized_from_record(record, arrays, touch, model, out, cache_l, cache_h):
    """r*_j = sum over the recorded V_j of H(before) - H(now), or H(after) the touch's scan
    (TouchArrays, dryrun.ScanTouch) were integrated now: a touched voxel's after is its
    log-odds now (0 in a block not yet created, as integrate reads it) updated by a hit or a
    miss, any other voxel's its state now. With an empty touch, the map as it is."""
    offsets, rec_block, rec_local, rec_h = record.offsets, record.block, record.local, record.h
    table_keys, table_vals, log_odds, known = arrays.table_keys, arrays.table_vals, arrays.log_odds, arrays.known
    cur_key = np.int64(EMPTY)
    cur_slot = np.int64(-1)
    cur_touch = np.int64(-1)
    n_hit = touch.hit_bits.shape[0]
    for j in range(offsets.shape[0] - 1):
        s = 0.0
        for t in range(offsets[j], offsets[j + 1]):
            bkey = rec_block[t]
            if bkey != cur_key:
                cur_key = bkey
                cur_slot = find_block(table_keys, table_vals, bkey)
                cur_touch = find_block(touch.table_keys, touch.table_vals, bkey)
            loc = np.int64(rec_local[t])
            word, bit = loc >> 6, loc & 63
            h_now = 1.0
            if cur_touch >= 0 and (touch.bits[cur_touch, word] >> bit) & 1 != 0:
                L = log_odds[cur_slot, loc] if cur_slot >= 0 else np.float32(0.0)
                hit = cur_touch < n_hit and (touch.hit_bits[cur_touch, word] >> bit) & 1 != 0
                L = updated(L, model.hit if hit else model.miss, model.lo, model.hi)
            elif cur_slot >= 0 and known[cur_slot, loc]:
                L = log_odds[cur_slot, loc]
            else:
                s += rec_h[t] - h_now
                continue
            m = memo_index(L)
            if cache_l[m] != L:
                cache_l[m] = L
                cache_h[m] = entropy_bits(probability_of(L))
            h_now = cache_h[m]
            s += rec_h[t] - h_now
        out[j] = s


@njit(cache=True, nogil=True)
def realized_from_record_chunks(record, arrays, touch, model, out, cache_l, cache_h, first, last):
    """realized_from_record on chunks first..last-1 of the fixed contiguous chunks of the rays
    (one memo row each; one worker's run of them); each r*_j is summed in the same order as serially."""
    k = out.shape[0]
    n_chunks = cache_l.shape[0]
    for c in range(first, last):
        a = k * c // n_chunks
        b = k * (c + 1) // n_chunks
        chunk_record = RayRecord(record.on, record.block, record.local, record.h, record.offsets[a : b + 1])
        realized_from_record(chunk_record, arrays, touch, model, out[a:b], cache_l[c], cache_h[c])
