"""`OccupancyMap`: a sparse log-odds voxel map with OctoMap's semantics, and the per-ray gains.

State lives in flat numpy arrays (hashed 8^3 blocks); all loops run in `kernels` (numba).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from m3ed_eval.errors import InputError
from m3ed_eval.mapping import kernels as K


PARALLEL_CHUNKS = 2        # fixed, so that results never depend on the thread count
PARALLEL_MIN_RAYS = 4096   # below this one serial walk is faster than starting threads
PARALLEL_MIN_GAIN_RAYS = 256
# cells (8^3 blocks) of a thread's dense walk grid, 80 bytes each: at most 40 MiB per thread
GRID_MAX_CELLS = 1 << 19
GRID_PAD_BLOCKS = 1        # walks may end a voxel past their end key (float rounding)


def logodds(p: float) -> np.float32:
    """log(p / (1 - p)) rounded to float32, as OctoMap's logodds()."""
    return np.float32(math.log(p / (1.0 - p)))


@dataclass(frozen=True)
class IntegrateStats:
    """Counts of one integrate() call. `skipped` = sum of the skipped_* counts."""

    rays: int                  # rays given (returns + no-return rays)
    rays_used: int             # rays that changed the map (hits + free-only rays)
    hits: int                  # returns in (min_range, max_range]: an occupied end voxel
    beyond_max_range: int      # returns beyond max_range: free up to max_range
    no_return_rays: int        # no-return rays integrated as free (no_return_free=True)
    skipped_nonfinite: int
    skipped_min_range: int     # range <= min_range, including zero-length rays
    skipped_out_of_bounds: int
    voxels_updated: int
    voxels_occupied: int       # of voxels_updated, those that got the hit update

    @property
    def skipped(self) -> int:
        return self.skipped_nonfinite + self.skipped_min_range + self.skipped_out_of_bounds

    def as_dict(self) -> dict:
        d = dict(self.__dict__)
        d["skipped"] = self.skipped
        return d

    def __getitem__(self, name):
        return self.as_dict()[name]


class RayProbe:
    """V_j and the voxel entropies of K rays, taken before a scan is integrated.

    expected_gain (K,) bits and voxel_counts (K,) |V_j| come from the same traversal;
    realized_gain(map) after the scan gives r*_j = sum over V_j of H(before) - H(after).
    """

    def __init__(self, expected_gain, voxel_counts, offsets, rec_block, rec_local, rec_h):
        self.expected_gain = expected_gain
        self.voxel_counts = voxel_counts
        self._offsets = offsets
        self._block = rec_block
        self._local = rec_local
        self._h_before = rec_h

    def voxel_indices(self, j: int) -> np.ndarray:
        """The (n, 3) integer voxel indices of V_j, origin first."""
        a, b = self._offsets[j], self._offsets[j + 1]
        out = np.empty((b - a, 3), dtype=np.int64)
        for t in range(a, b):
            out[t - a] = K.unpack_voxel(self._block[t], self._local[t])
        return out

    def realized_gain(self, occupancy_map: "OccupancyMap") -> np.ndarray:
        out = np.zeros(len(self.voxel_counts), dtype=np.float64)
        m = occupancy_map
        args = (self._offsets, self._block, self._local, self._h_before, m._table_keys,
                m._table_vals, m._log_odds, m._known, out)
        if len(out) >= PARALLEL_MIN_GAIN_RAYS and numba.get_num_threads() > 1:
            K.realized_from_record_parallel(*args, *m._entropy_cache)
        else:
            K.realized_from_record(*args, m._entropy_cache[0][0], m._entropy_cache[1][0])
        return out


def _as_xyz(name: str, a, n: int | None = None) -> np.ndarray:
    """(N, 3) float32 C array from (3,) or (N, 3); a (3,) input is broadcast to n rows."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (3,) and n is not None:
        arr = np.broadcast_to(arr, (n, 3))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"OccupancyMap: {name} must have shape (3,) or (N, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise InputError(f"OccupancyMap: {name} has {arr.shape[0]} rows, expected {n}")
    with np.errstate(over="ignore", invalid="ignore"):
        return np.ascontiguousarray(arr, dtype=np.float32)


class OccupancyMap:
    """Sparse log-odds occupancy map updated exactly like OctoMap's insertPointCloud.

    Voxel i spans [i*res, (i+1)*res) per axis (OctoMap key = i + 2^15). A voxel is occupied when
    p > 0.5, free when known and p <= 0.5, unknown (p = 0.5, H = 1 bit) when never updated.
    Log-odds are float32 like OctoMap's; updates are L <- clamp(L + logodds(p_hit|p_miss)).
    """

    def __init__(self, resolution=0.2, max_range=50.0, min_range=0.0, prob_hit=0.7,
                 prob_miss=0.4, clamp_min=0.12, clamp_max=0.97, no_return_free=False,
                 initial_blocks=1024):
        checks = [
            (resolution > 0 and math.isfinite(resolution), "resolution", "a positive number"),
            (max_range > 0 and math.isfinite(max_range), "max_range", "a positive number"),
            (0 <= min_range < max_range, "min_range", "in [0, max_range)"),
            (0.5 < prob_hit < 1, "prob_hit", "in (0.5, 1)"),
            (0 < prob_miss < 0.5, "prob_miss", "in (0, 0.5)"),
            (0 < clamp_min < 0.5 < clamp_max < 1, "clamp_min/clamp_max",
             "0 < clamp_min < 0.5 < clamp_max < 1"),
        ]
        for ok, name, expected in checks:
            if not ok:
                raise InputError(f"OccupancyMap: {name} must be {expected}")
        self.resolution = float(resolution)
        self.inv_resolution = 1.0 / self.resolution   # OctoMap's resolution_factor
        self.max_range = float(max_range)
        self.min_range = float(min_range)
        self.prob_hit, self.prob_miss = float(prob_hit), float(prob_miss)
        self.clamp_min, self.clamp_max = float(clamp_min), float(clamp_max)
        self.no_return_free = bool(no_return_free)
        self._hit = logodds(prob_hit)
        self._miss = logodds(prob_miss)
        self._lo = logodds(clamp_min)
        self._hi = logodds(clamp_max)
        n = 1 << max(4, int(initial_blocks - 1).bit_length())
        self._table_keys = np.full(2 * n, K.EMPTY, dtype=np.int64)
        self._table_vals = np.full(2 * n, -1, dtype=np.int32)
        self._block_keys = np.full(n, K.EMPTY, dtype=np.int64)
        self._log_odds = np.zeros((n, K.BLOCK_VOXELS), dtype=np.float32)
        self._known = np.zeros((n, K.BLOCK_VOXELS), dtype=np.uint8)
        self._block_stamp = np.zeros(n, dtype=np.int64)
        self._scan_bits = np.zeros((n, K.BLOCK_VOXELS // 64), dtype=np.int64)
        self._hit_stamp = np.zeros(n, dtype=np.int64)
        self._hit_bits = np.zeros((n, K.BLOCK_VOXELS // 64), dtype=np.int64)
        self._scan_blocks = np.zeros(n, dtype=np.int64)
        self._entropy_cache = K.new_entropy_cache(PARALLEL_CHUNKS)
        # [known, occupied, entropy units, voxels updated, voxels hit] per chunk
        self._chunk_totals = np.zeros((PARALLEL_CHUNKS, 5), dtype=np.int64)
        # parallel walkers' dense grids: per thread and cell a stamp + block slot, the list of
        # cells visited in the scan and (_chunk_touched) the cells' 512-bit touched sets; a
        # scan that wants a bigger grid walks a cut one and the grid grows for the next scan
        self._grid_meta = np.zeros((PARALLEL_CHUNKS, 0), dtype=np.int64)
        self._grid_visited = np.zeros((PARALLEL_CHUNKS, 0), dtype=np.int64)
        self._chunk_touched = np.zeros((PARALLEL_CHUNKS, 0), dtype=np.int64)
        self._chunk_touched_next = K.GRID_WORDS << 17
        self.last_deferred_rays = 0
        self._counters = np.zeros(1, dtype=np.int64)   # [blocks in use]
        # [known, occupied, entropy of known voxels in 2^-32 bit]: integers, so the totals
        # are the same whatever order (serial or threads) the voxels were updated in
        self._totals = np.zeros(3, dtype=np.int64)
        self._scan_id = 0

    # ---- storage -------------------------------------------------------------------------
    @property
    def n_blocks(self) -> int:
        return int(self._counters[0])

    def _grow_blocks(self):
        """Double the block pool and the hash table (rehash)."""
        n_old = self._block_keys.shape[0]
        n_new = 2 * n_old
        used = self.n_blocks

        def grown(a, fill):
            b = np.full((n_new,) + a.shape[1:], fill, dtype=a.dtype)
            b[:used] = a[:used]
            return b

        self._block_keys = grown(self._block_keys, K.EMPTY)
        self._log_odds = grown(self._log_odds, 0)
        self._known = grown(self._known, 0)
        self._block_stamp = grown(self._block_stamp, 0)
        self._scan_bits = grown(self._scan_bits, 0)
        self._hit_stamp = grown(self._hit_stamp, 0)
        self._hit_bits = grown(self._hit_bits, 0)
        self._scan_blocks = grown(self._scan_blocks, 0)
        self._table_keys = np.full(2 * n_new, K.EMPTY, dtype=np.int64)
        self._table_vals = np.full(2 * n_new, -1, dtype=np.int32)
        K.rehash(self._block_keys, used, self._table_keys, self._table_vals)

    # ---- integration ---------------------------------------------------------------------
    def integrate(self, origins, points, no_return_dirs=None, no_return_origins=None):
        """Integrate one scan (DESIGN section 4); returns an IntegrateStats of counts.

        origins: (3,) one sensor origin, or (N, 3) one per return (deskewed scans).
        points: (N, 3) world-frame returns. no_return_dirs (M, 3): directions of no-return
        pixels, used only when no_return_free (free up to max_range), from no_return_origins
        (M, 3) or the single origin. NaN/inf rows and rows within min_range are skipped and
        counted; each voxel gets at most one update per scan and occupied wins over free.
        """
        pts = _as_xyz("points", np.zeros((0, 3)) if points is None else points)
        org = _as_xyz("origins", origins, pts.shape[0])
        n_ret = pts.shape[0]
        n_noret = 0
        if self.no_return_free and no_return_dirs is not None:
            dirs = _as_xyz("no_return_dirs", no_return_dirs)
            n_noret = dirs.shape[0]
            src = origins if no_return_origins is None else no_return_origins
            if no_return_origins is None and np.asarray(origins).ndim != 1:
                raise InputError("OccupancyMap: no_return_dirs need no_return_origins "
                                 "when the scan has an origin per return")
            dorg = _as_xyz("no_return_origins", src, n_noret)
            pts = np.concatenate([pts, dirs])
            org = np.concatenate([org, dorg])
        n = pts.shape[0]
        kinds = np.empty(n, dtype=np.int8)
        ends = np.empty((n, 3), dtype=np.float32)
        side = np.full(n, -1, dtype=np.int8)
        box = np.empty((3, 4), dtype=np.int64)
        longest = K.classify_rays(org, pts, n_ret, self.min_range, self.max_range,
                                  self.inv_resolution, kinds, ends, side, box)
        self._scan_id += 1
        sid = self._scan_id
        start = 0
        while True:
            status, start = K.mark_hits(ends, kinds, self.inv_resolution, self._table_keys,
                                        self._table_vals, self._block_keys, self._counters,
                                        self._block_stamp, self._scan_bits, self._hit_stamp,
                                        self._hit_bits, sid, start)
            if status == K.DONE:
                break
            self._grow_blocks()
        self._walk_free(org, ends, kinds, side, box, longest + 8, sid)
        # every voxel of the scan is in its block's touched set now (hits in the hit set)
        n_blocks = K.stamped_blocks(self._block_stamp, self.n_blocks, sid, self._scan_blocks)
        args = (self._scan_blocks, self._scan_bits.view(np.uint64), self._hit_stamp,
                self._hit_bits.view(np.uint64), sid, self._log_odds, self._known, self._hit,
                self._miss, self._lo, self._hi)
        if n >= PARALLEL_MIN_RAYS and numba.get_num_threads() > 1:
            K.apply_updates_parallel(args[0], n_blocks, *args[1:], self._chunk_totals)
            totals = self._chunk_totals.sum(axis=0)
        else:
            self._chunk_totals[0] = 0
            K.apply_updates(args[0], 0, n_blocks, *args[1:], self._chunk_totals[0])
            totals = self._chunk_totals[0]
        self._totals += totals[:3]
        n_touched, n_occupied = int(totals[3]), int(totals[4])
        kr, kn = kinds[:n_ret], kinds[n_ret:]
        counts = np.bincount(kr, minlength=5)
        noret_used = int(np.count_nonzero(kn == K.KIND_FREE))
        skipped = np.bincount(kn, minlength=5) if n_noret else np.zeros(5, dtype=np.int64)
        return IntegrateStats(
            rays=n, rays_used=int(counts[K.KIND_HIT] + counts[K.KIND_FREE]) + noret_used,
            hits=int(counts[K.KIND_HIT]), beyond_max_range=int(counts[K.KIND_FREE]),
            no_return_rays=noret_used,
            skipped_nonfinite=int(counts[K.KIND_NONFINITE] + skipped[K.KIND_NONFINITE]),
            skipped_min_range=int(counts[K.KIND_TOO_SHORT] + skipped[K.KIND_TOO_SHORT]),
            skipped_out_of_bounds=int(counts[K.KIND_OUT_OF_BOUNDS]
                                      + skipped[K.KIND_OUT_OF_BOUNDS]),
            voxels_updated=n_touched, voxels_occupied=n_occupied)

    def set_log_odds(self, points, log_odds):
        """Set the voxels holding points (M, 3) to known with the given float32 log-odds.

        For prior maps and tests; values must be finite and are clamped to the clamping range,
        as OctoMap's setNodeValue does, so that later updates behave as OctoMap's would.
        """
        pts = _as_xyz("points", points)
        vals = np.ascontiguousarray(np.broadcast_to(np.asarray(log_odds, np.float32),
                                                    (pts.shape[0],)))
        ok = np.isfinite(pts).all(axis=1) & np.isfinite(vals)
        vals = np.clip(vals, np.float32(self._lo), np.float32(self._hi)).astype(np.float32)
        ok &= (np.abs(np.floor(pts.astype(np.float64) * self.inv_resolution))
               < K.VOXEL_INDEX_LIMIT).all(axis=1)
        if not ok.all():
            raise InputError("OccupancyMap.set_log_odds: points and log_odds must be finite "
                             "and inside the map's key range")
        start = 0
        while start < pts.shape[0]:
            start = K.set_voxels(pts, vals, self.inv_resolution, self._table_keys,
                                 self._table_vals, self._block_keys, self._counters,
                                 self._log_odds, self._known, self._totals, start)
            if start < pts.shape[0]:
                self._grow_blocks()

    def _walk_free(self, org, ends, kinds, side, box, max_steps, sid):
        """Add the free voxels of every walked ray to its block's touched set (scan_bits).

        Large scans are walked by PARALLEL_CHUNKS threads, one half-plane of ray directions
        each (little overlap), each in a dense grid over the scan's blocks, without creating
        blocks; their sets are then OR-ed into the blocks' sets. The rays that met a missing
        block (the map's frontier) or left the grid are saved and finished serially, creating
        blocks. The union of the walks, and so the map, is the same as one serial walk, and
        blocks are created in the same order.
        """
        no_int = np.zeros((1, K.DEFER_INTS), dtype=np.int64)
        no_float = np.zeros((1, K.DEFER_FLOATS), dtype=np.float64)
        if kinds.shape[0] >= PARALLEL_MIN_RAYS and numba.get_num_threads() > 1:
            jobs = self._walk_parallel(org, ends, kinds, side, box, max_steps, sid)
            from_saved = True
        else:
            jobs = (np.flatnonzero(side >= 0), no_int, no_float)
            from_saved = False
        n_jobs = len(jobs[0])
        done = 0
        while done < n_jobs:
            saved = (jobs[1][done:], jobs[2][done:]) if from_saved else (no_int, no_float)
            status, job = K.walk_rays(
                org, ends, kinds, self.resolution, self.inv_resolution, max_steps,
                jobs[0][done:], n_jobs - done, from_saved, *saved, self._table_keys,
                self._table_vals, self._block_keys, self._counters, self._block_stamp,
                self._scan_bits, sid)
            done += job
            if status != K.DONE:
                self._grow_blocks()

    def _walk_parallel(self, org, ends, kinds, side, box, max_steps, sid):
        """The threads' walks and the merge of their sets; returns the deferred rays (ids,
        saved walk integers, saved walk floats), in group order."""
        c = PARALLEL_CHUNKS
        groups = [np.flatnonzero(side == g) for g in range(c)]
        longest_group = max(len(g) for g in groups) + 1
        ray_ids = np.zeros((c, longest_group), dtype=np.int64)
        for k, g in enumerate(groups):
            ray_ids[k, :len(g)] = g
        n_rays = np.array([len(g) for g in groups], dtype=np.int64)
        words = max(self._chunk_touched_next, K.GRID_WORDS)
        if self._chunk_touched.shape[1] < words:
            self._chunk_touched = np.empty((c, words), dtype=np.int64)
        cap = self._chunk_touched.shape[1] // K.GRID_WORDS
        if self._grid_meta.shape[1] < cap:
            self._grid_meta = np.zeros((c, cap), dtype=np.int64)
            self._grid_visited = np.empty((c, cap), dtype=np.int64)
        grid_lo, grid_n, wanted = _walk_grid(box, cap)
        if wanted > cap:
            cells = min(wanted, GRID_MAX_CELLS)
            self._chunk_touched_next = K.GRID_WORDS << (cells - 1).bit_length()
        n_cells = np.zeros(c, dtype=np.int64)
        n_defer = np.zeros(c, dtype=np.int64)
        d_ray = np.empty((c, longest_group), dtype=np.int64)
        d_int = np.empty((c, longest_group, K.DEFER_INTS), dtype=np.int64)
        d_float = np.empty((c, longest_group, K.DEFER_FLOATS), dtype=np.float64)
        K.walk_rays_grid_parallel(org, ends, kinds, self.resolution, self.inv_resolution,
                                  max_steps, ray_ids, n_rays, self._table_keys,
                                  self._table_vals, self._block_stamp, self._scan_bits,
                                  grid_lo, grid_n, self._grid_meta, self._chunk_touched,
                                  self._grid_visited, sid, n_cells, d_ray, d_int, d_float,
                                  n_defer)
        K.merge_grids(self._grid_meta, self._chunk_touched, self._grid_visited, n_cells,
                      self._block_stamp, self._scan_bits, sid)
        jobs = tuple(np.concatenate([a[k, :n_defer[k]] for k in range(c)])
                     for a in (d_ray, d_int, d_float))
        self.last_deferred_rays = len(jobs[0])
        return jobs

    # ---- queries -------------------------------------------------------------------------
    def _lookup(self, points):
        pts = _as_xyz("points", points)
        L = np.empty(pts.shape[0], dtype=np.float32)
        known = np.empty(pts.shape[0], dtype=np.bool_)
        K.lookup_log_odds(pts, self.inv_resolution, self._table_keys, self._table_vals,
                          self._log_odds, self._known, L, known)
        return L, known

    def log_odds(self, points) -> np.ndarray:
        """(M,) float32 log-odds of the voxels holding points (float32, like OctoMap); 0 unknown."""
        return self._lookup(points)[0]

    def is_known(self, points) -> np.ndarray:
        return self._lookup(points)[1]

    def probability(self, points) -> np.ndarray:
        """(M,) occupancy probability, 0.5 where unknown."""
        L = self._lookup(points)[0].astype(np.float64)
        return 1.0 - 1.0 / (1.0 + np.exp(L))

    # ---- gains ---------------------------------------------------------------------------
    def _gain_rays(self, origins, dirs, record):
        d = _as_xyz("dirs", dirs)
        o = _as_xyz("origins", origins, d.shape[0])
        k = d.shape[0]
        gains = np.empty(k, dtype=np.float64)
        counts = np.empty(k, dtype=np.int64)
        span = 3 * (int(math.ceil(self.max_range * self.inv_resolution)) + 2) + 8
        cap = k * span if record else 1
        rec_block = np.empty(cap, dtype=np.int64)
        rec_local = np.empty(cap, dtype=np.int16)
        rec_h = np.empty(cap, dtype=np.float64)
        args = (o, d, self.max_range, self.resolution, self.inv_resolution, self._table_keys,
                self._table_vals, self._log_odds, self._known, self._hit, self._miss, self._lo,
                self._hi, record, gains, counts, rec_block, rec_local, rec_h)
        if k >= PARALLEL_MIN_GAIN_RAYS and numba.get_num_threads() > 1:
            c = PARALLEL_CHUNKS
            raw = np.empty(k + c, dtype=np.int64)
            used = np.zeros(c, dtype=np.int64)
            K.gain_rays_parallel(*args, raw, span, used)
            if not record:
                return gains, counts
            parts_off, parts = [np.zeros(1, dtype=np.int64)], []
            base = 0
            for q in range(c):
                a, b = k * q // c, k * (q + 1) // c
                parts_off.append(raw[a + q + 1:b + q + 1] + base)
                parts.append(slice(a * span, a * span + used[q]))
                base += used[q]
            offsets = np.concatenate(parts_off)
            rec = [np.concatenate([r[sl] for sl in parts]) for r in (rec_block, rec_local, rec_h)]
            return RayProbe(gains, counts, offsets, *rec)
        offsets = np.empty(k + 1, dtype=np.int64)
        used = K.gain_rays(*args, offsets)
        if record:
            return RayProbe(gains, counts, offsets, rec_block[:used].copy(),
                            rec_local[:used].copy(), rec_h[:used].copy())
        return gains, counts

    def expected_gain(self, origins, dirs) -> np.ndarray:
        """(K,) expected entropy reduction in bits of rays from origins along dirs (DESIGN 5)."""
        return self._gain_rays(origins, dirs, False)[0]

    def ray_voxel_counts(self, origins, dirs) -> np.ndarray:
        """(K,) |V_j|: voxels from the origin voxel to the max-range voxel, both included."""
        return self._gain_rays(origins, dirs, False)[1]

    def probe_rays(self, origins, dirs) -> RayProbe:
        """Record V_j and entropies before a scan; also gives expected gains and |V_j|."""
        return self._gain_rays(origins, dirs, True)

    # ---- summaries and export ------------------------------------------------------------
    def stats(self) -> dict:
        """known, occupied, free voxel counts, entropy_bits (sum of H over known voxels), bytes."""
        known, occupied, entropy_units = (int(v) for v in self._totals)
        entropy = entropy_units / K.ENTROPY_UNITS_PER_BIT
        nbytes = sum(a.nbytes for a in (self._table_keys, self._table_vals, self._block_keys,
                                        self._log_odds, self._known, self._block_stamp,
                                        self._scan_bits, self._hit_stamp, self._hit_bits,
                                        self._scan_blocks, self._grid_meta, self._grid_visited,
                                        self._chunk_touched))
        return {"known": int(known), "occupied": int(occupied), "free": int(known - occupied),
                "entropy_bits": float(entropy), "bytes": int(nbytes), "blocks": self.n_blocks}

    def recount(self) -> dict:
        """stats() recomputed from every voxel (the running totals should agree)."""
        t = np.zeros(3, dtype=np.float64)
        K.recount(self._log_odds, self._known, self.n_blocks, t)
        return {"known": int(t[0]), "occupied": int(t[1]), "free": int(t[0] - t[1]),
                "entropy_bits": float(t[2])}

    def known_voxels(self, min_probability=None):
        """(indices (N, 3) int64, probability (N,)) of known voxels, p > min_probability if given."""
        thr = -np.inf if min_probability is None else _logodds_threshold(min_probability)
        centers, probs = self._collect(thr)
        return np.floor(centers * self.inv_resolution).astype(np.int64), probs

    def _collect(self, min_log_odds):
        n = K.count_above(self._log_odds, self._known, self.n_blocks, min_log_odds)
        centers = np.empty((n, 3), dtype=np.float64)
        probs = np.empty(n, dtype=np.float64)
        K.collect_voxels(self._block_keys, self.n_blocks, self._log_odds, self._known,
                         min_log_odds, self.resolution, centers, probs)
        return centers, probs

    def occupied_voxels(self):
        """(centers (N, 3) metres, probability (N,)) of the occupied voxels (p > 0.5)."""
        return self._collect(0.0)

    def export_ply(self, path, min_probability=0.5) -> int:
        """Write voxel centres with p > min_probability as a binary little-endian PLY.

        Vertex properties: float x, y, z (metres), float probability. Returns the count.
        """
        centers, probs = self._collect(_logodds_threshold(min_probability))
        rec = np.empty(len(probs), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                          ("probability", "<f4")])
        rec["x"], rec["y"], rec["z"] = centers[:, 0], centers[:, 1], centers[:, 2]
        rec["probability"] = probs
        header = ("ply\nformat binary_little_endian 1.0\n"
                  "comment apgame-eval occupied voxels, resolution "
                  f"{self.resolution:g} m\nelement vertex {len(probs)}\n"
                  "property float x\nproperty float y\nproperty float z\n"
                  "property float probability\nend_header\n")
        try:
            with open(path, "wb") as f:
                f.write(header.encode("ascii"))
                f.write(rec.tobytes())
        except OSError as exc:
            raise InputError(f"{path}: cannot write PLY ({exc.strerror})") from None
        return len(probs)


def _logodds_threshold(p):
    if not 0.0 <= p < 1.0:
        raise InputError(f"OccupancyMap: min_probability must be in [0, 1), got {p}")
    return -np.inf if p == 0.0 else float(math.log(p / (1.0 - p)))


def _walk_grid(box, max_cells):
    """(first block (3,), blocks (3,), cells wanted) of the threads' walk grid: the box of
    the walked keys (classify_rays' box), cut to max_cells around the origins (rays
    leaving it finish serially).
    """
    if box[0, 0] > box[0, 1]:   # nothing to walk
        return np.zeros(3, dtype=np.int64), np.ones(3, dtype=np.int64), 1
    lo = (box[:, 0] >> K.BLOCK_SHIFT) - GRID_PAD_BLOCKS
    hi = (box[:, 1] >> K.BLOCK_SHIFT) + GRID_PAD_BLOCKS
    centre = ((box[:, 2] + box[:, 3]) // 2) >> K.BLOCK_SHIFT
    n = hi - lo + 1
    wanted = math.prod(int(v) for v in n)
    while math.prod(int(v) for v in n) > max_cells:
        a = int(np.argmax(n))
        keep = max(1, max_cells // (math.prod(int(v) for v in n) // int(n[a])))
        lo[a] = min(max(lo[a], centre[a] - keep // 2), hi[a] - keep + 1)
        n[a] = keep
        hi[a] = lo[a] + keep - 1
    return lo, n, wanted
