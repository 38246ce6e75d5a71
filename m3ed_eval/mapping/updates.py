"""Log-odds updates: one scan's touched sets applied block by block, and direct overwrites.

Running totals (known, occupied, entropy units) are kept as integers so any order adds up alike.
"""

import numpy as np
from numba import njit
from numba.cpython.unsafe.numbers import trailing_zeros

from m3ed_eval.mapping.entropy import ENTROPY_CACHE, entropy_bits, entropy_fixed, memo_index, probability_of, updated
from m3ed_eval.mapping.keys import BLOCK_WORDS, local_index, obtain_block, pack_block, row_key


@njit(cache=True, nogil=True)
def stamped_blocks(block_stamp, n_blocks, scan_id, out):
    """Slots of the blocks this scan touched, in slot order, into out; returns the count."""
    n = 0
    for s in range(n_blocks):
        if block_stamp[s] == scan_id:
            out[n] = s
            n += 1
    return n


@njit(cache=True, nogil=True)
def apply_updates(blocks, first, last, sets, arrays, model, totals):
    """Update every voxel of the scan's touched sets of blocks[first:last]: hit where the
    hit set has it, miss elsewhere.

    Block by block, in voxel order, so log_odds / known ((blocks, 512)) are read nearly in
    order. sets (ScanSets) holds the sets as uint64. totals (int64) gets the changes of
    [known, occupied, entropy of known voxels in units of 2^-32 bit] and the counts
    [voxels updated, voxels hit] (integers add up the same in any order: totals never
    depend on threads); the model's log-odds are float32.
    Log-odds take few distinct values, so each (value, hit or miss) transition is memoized:
    the new value, and the entropy units and occupancy before and after.
    """
    scan_bits, hit_stamp, hit_bits, scan_id = sets.scan_bits, sets.hit_stamp, sets.hit_bits, sets.scan_id
    log_odds, known = arrays.log_odds, arrays.known
    one = np.uint64(1)
    memo_l = np.full((2, ENTROPY_CACHE), np.nan, dtype=np.float32)
    memo_after = np.empty((2, ENTROPY_CACHE), dtype=np.float32)
    memo_units = np.empty((2, ENTROPY_CACHE, 2), dtype=np.int64)  # before, after
    memo_occ = np.empty((2, ENTROPY_CACHE, 2), dtype=np.int64)
    n_new = 0
    n_occ = 0
    units = 0
    n_upd = 0
    n_hit = 0
    for b in range(first, last):
        slot = blocks[b]
        hits_live = hit_stamp[slot] == scan_id
        for wi in range(BLOCK_WORDS):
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
                    after = updated(before, model.hit if h else model.miss, model.lo, model.hi)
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


@njit(cache=True, nogil=True)
def apply_updates_chunks(blocks, n_blocks, sets, arrays, model, chunk_totals, first, last):
    """apply_updates on chunks first..last-1 of the fixed chunks of the blocks (one row of
    chunk_totals each; one worker's run of them); the chunks hold disjoint voxels."""
    n_chunks = chunk_totals.shape[0]
    for c in range(first, last):
        chunk_totals[c, :] = 0
        # chunk c's blocks, not to be confused with the run of chunks first..last-1
        block_first = n_blocks * c // n_chunks
        block_last = n_blocks * (c + 1) // n_chunks
        apply_updates(blocks, block_first, block_last, sets, arrays, model, chunk_totals[c])


@njit(cache=True, nogil=True)
def set_voxels(points, values, inv_res, arrays, totals, start):
    """Overwrite the log-odds of the voxels holding points (a prior map); resumable."""
    log_odds, known = arrays.log_odds, arrays.known
    for i in range(start, points.shape[0]):
        ix, iy, iz = row_key(points, i, inv_res)
        bkey = pack_block(ix, iy, iz)
        slot = obtain_block(arrays.table_keys, arrays.table_vals, arrays.block_keys, arrays.counters, bkey)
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
