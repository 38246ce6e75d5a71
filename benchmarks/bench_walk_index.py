"""What a cheaper voxel index would buy the walk: today's per-step grid bookkeeping against one
linear index stepped with dilated-integer arithmetic, on one thread, same rays, same voxels.

An experiment for the speed issue, not the shipped walk. Both loops take OctoMap's steps
(walk.walk_start / walk_step decisions) and mark the same 512-bit cell sets; they differ only in
how a step finds its cell and bit:
- grid: per step the cell from the key (shift, subtract, bounds test, two multiplies), then the
  voxel's bit from the key's low bits, as touched.walk_rays_grid does;
- linear: v = cell << 9 | voxel-in-cell, with the x and y cell counts rounded up to powers of
  two, so that a step is v's axis field plus or minus one ((v | ~m) + c) & m, and the cell and
  bit are v >> 9 and v & 511. The grid then holds up to 4x the cells.

    python benchmarks/bench_walk_index.py [--repeats 6] [--beams 64] [--columns 2048]
"""

import argparse
import time

import numpy as np
from numba import njit

from m3ed_eval.mapping.keys import BLOCK_SHIFT, BLOCK_WORDS, local_index
from m3ed_eval.mapping.walk import walk_ends, walk_start, walk_step

MAX_STEPS = 100_000


@njit(cache=True, nogil=True)
def walk_grid(rays, res, lo, n, meta, bits, scan_id):
    """Today's bookkeeping: cell and bit from the key at every step. Returns the steps."""
    origins, ends = rays
    inv_res = 1 / res
    bx0, by0, bz0 = lo[0], lo[1], lo[2]
    nx, ny, nz = np.uint64(n[0]), np.uint64(n[1]), np.uint64(n[2])
    stamp_hi = np.int64(scan_id) << 32
    total = 0
    for i in range(origins.shape[0]):
        same, key, step, tmax, tdelta, end_key, length = walk_start(
            (origins[i, 0], origins[i, 1], origins[i, 2]), (ends[i, 0], ends[i, 1], ends[i, 2]), res, inv_res
        )
        if same:
            continue
        steps = np.int64(0)
        while True:
            kx, ky, kz = key
            gx = np.uint64((kx >> BLOCK_SHIFT) - bx0)
            gy = np.uint64((ky >> BLOCK_SHIFT) - by0)
            gz = np.uint64((kz >> BLOCK_SHIFT) - bz0)
            if gx >= nx or gy >= ny or gz >= nz:
                break
            g = (gz * ny + gy) * nx + gx
            # a cell's first visit in the scan clears its set and stamps it (a dry walk's start_cell);
            # written out here: the same lines as an inline="always" helper made both loops 2.5x slower
            m = meta[g]
            if np.uint64(m - stamp_hi - 1) >= np.uint64(0xFFFFFFFF):
                if (m >> 32) != scan_id:
                    for w in range(BLOCK_WORDS):
                        bits[g * np.uint64(BLOCK_WORDS) + np.uint64(w)] = 0
                    meta[g] = stamp_hi | 1
            loc = local_index(kx, ky, kz)
            bits[g * np.uint64(BLOCK_WORDS) + np.uint64(loc >> 6)] |= np.int64(1) << (loc & 63)
            steps += 1
            if steps > MAX_STEPS:
                break
            _, key, tmax = walk_step(key, step, tmax, tdelta)
            if walk_ends(key, end_key, tmax, length):
                break
        total += steps
    return total


@njit(cache=True, nogil=True, inline="always")
def dilated_add(v, not_mask, mask, one):
    """v with its field `mask` plus `one` (the field's +1 or -1, both dilated), other bits kept."""
    return (((v | not_mask) + one) & mask) | (v & not_mask)


@njit(cache=True, nogil=True)
def linear_index(key, lo, x_bits, y_bits):
    """v = ((gz << y_bits | gy) << x_bits | gx) << 9 | lz << 6 | ly << 3 | lx."""
    kx, ky, kz = key
    g = ((((kz >> BLOCK_SHIFT) - lo[2]) << y_bits | ((ky >> BLOCK_SHIFT) - lo[1])) << x_bits) | (
        (kx >> BLOCK_SHIFT) - lo[0]
    )
    return (g << 9) | local_index(kx, ky, kz)


@njit(cache=True, nogil=True)
def walk_linear(rays, res, lo, field_bits, meta, bits, scan_id):
    """The same steps on the linear index (every ray inside the grid: no bounds test); field_bits:
    the x and y cell counts' log2. Returns the steps."""
    origins, ends = rays
    inv_res = 1 / res
    x_bits, y_bits = field_bits
    mx = np.int64(7) | (((np.int64(1) << x_bits) - 1) << 9)
    my = (np.int64(7) << 3) | (((np.int64(1) << y_bits) - 1) << (9 + x_bits))
    mz = ~(mx | my)
    stamp_hi = np.int64(scan_id) << 32
    total = 0
    for i in range(origins.shape[0]):
        same, key, step, tmax, tdelta, end_key, length = walk_start(
            (origins[i, 0], origins[i, 1], origins[i, 2]), (ends[i, 0], ends[i, 1], ends[i, 2]), res, inv_res
        )
        if same:
            continue
        v = linear_index(key, lo, x_bits, y_bits)
        v_end = linear_index(end_key, lo, x_bits, y_bits)
        # a field's -1 is all its bits (two's complement within the field)
        one_x = np.int64(1) if step[0] >= 0 else mx
        one_y = np.int64(8) if step[1] >= 0 else my
        one_z = np.int64(64) if step[2] >= 0 else mz
        tmx, tmy, tmz = tmax
        tdx, tdy, tdz = tdelta
        steps = np.int64(0)
        while True:
            g = v >> 9
            # a cell's first visit in the scan clears its set and stamps it (a dry walk's start_cell);
            # written out here: the same lines as an inline="always" helper made both loops 2.5x slower
            m = meta[g]
            if np.uint64(m - stamp_hi - 1) >= np.uint64(0xFFFFFFFF):
                if (m >> 32) != scan_id:
                    for w in range(BLOCK_WORDS):
                        bits[g * BLOCK_WORDS + w] = 0
                    meta[g] = stamp_hi | 1
            bits[v >> 6] |= np.int64(1) << (v & 63)
            steps += 1
            if steps > MAX_STEPS:
                break
            # walk_step's choice, ties to the later axis
            if tmx < tmy:
                if tmx < tmz:
                    v = dilated_add(v, ~mx, mx, one_x)
                    tmx += tdx
                else:
                    v = dilated_add(v, ~mz, mz, one_z)
                    tmz += tdz
            elif tmy < tmz:
                v = dilated_add(v, ~my, my, one_y)
                tmy += tdy
            else:
                v = dilated_add(v, ~mz, mz, one_z)
                tmz += tdz
            if v == v_end or min(tmx, min(tmy, tmz)) > length:
                break
        total += steps
    return total


def sweep_rays(columns, beams, seed=0):
    """One sweep from a fixed origin: columns x beams directions over +-22.5 degrees, ranges 2-50 m."""
    rng = np.random.default_rng(seed)
    azimuth, elevation = np.meshgrid(
        np.linspace(0, 2 * np.pi, columns, endpoint=False), np.linspace(-0.39, 0.39, beams)
    )
    directions = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1
    ).reshape(-1, 3)
    origin = np.array([10.13, -3.27, 1.61])
    ends = (origin + directions * rng.uniform(2, 50, len(directions))[:, None]).astype(np.float32)
    return np.broadcast_to(origin, ends.shape).astype(np.float32), ends


def marked_voxels(meta, bits, scan_id, cell_xyz):
    """Sorted (x, y, z) voxel offsets from the grid's first block of every bit set in this scan."""
    cells = np.flatnonzero((meta >> 32) == scan_id)
    words = bits.reshape(-1, BLOCK_WORDS)[cells].view(np.uint64)
    set_bits = (words[:, :, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
    c, w, b = np.nonzero(set_bits)
    loc = w * 64 + b
    gx, gy, gz = cell_xyz(cells[c])
    xyz = np.stack([gx * 8 + (loc & 7), gy * 8 + ((loc >> 3) & 7), gz * 8 + (loc >> 6)], 1)
    return xyz[np.lexsort(xyz.T[::-1])]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=6)
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--columns", type=int, default=2048)
    args = ap.parse_args()
    res = 0.2
    origins, ends = sweep_rays(args.columns, args.beams)
    keys = np.floor(np.vstack([origins, ends]) * (1 / res)).astype(np.int64)
    lo = (keys.min(0) >> BLOCK_SHIFT) - 1
    n = (keys.max(0) >> BLOCK_SHIFT) + 1 - lo + 1
    x_bits, y_bits = int(n[0] - 1).bit_length(), int(n[1] - 1).bit_length()
    cells_grid = int(np.prod(n))
    cells_linear = (1 << (x_bits + y_bits)) * int(n[2])
    print(f"{len(ends)} rays; grid {n.tolist()} = {cells_grid} cells, linear {cells_linear} cells")
    meta_g, bits_g = np.zeros(cells_grid, np.int64), np.zeros(cells_grid * BLOCK_WORDS, np.int64)
    meta_l, bits_l = np.zeros(cells_linear, np.int64), np.zeros(cells_linear * BLOCK_WORDS, np.int64)
    print("repeat  grid ms  ns/step  linear ms  ns/step  grid/linear")
    for r in range(1, args.repeats + 1):  # the first includes compiling (empty cache)
        t = time.perf_counter()
        steps_g = walk_grid((origins, ends), res, lo, n, meta_g, bits_g, r)
        t_g = time.perf_counter() - t
        t = time.perf_counter()
        steps_l = walk_linear((origins, ends), res, lo, (x_bits, y_bits), meta_l, bits_l, r)
        t_l = time.perf_counter() - t
        assert steps_g == steps_l
        print(
            f"{r:6d} {t_g * 1e3:8.1f} {t_g / steps_g * 1e9:8.2f} {t_l * 1e3:10.1f}"
            f" {t_l / steps_l * 1e9:8.2f} {t_g / t_l:12.3f}"
        )
    a = marked_voxels(meta_g, bits_g, args.repeats, lambda g: (g % n[0], g // n[0] % n[1], g // (n[0] * n[1])))
    b = marked_voxels(
        meta_l,
        bits_l,
        args.repeats,
        lambda g: (g & ((1 << x_bits) - 1), g >> x_bits & ((1 << y_bits) - 1), g >> (x_bits + y_bits)),
    )
    print(f"{steps_g} steps, {len(a)} voxels; same voxels: {np.array_equal(a, b)}")


if __name__ == "__main__":
    main()
