"""`OccupancyMap`: a sparse log-odds voxel map with OctoMap's semantics, and the per-ray gains.

State lives in a `BlockPool` of flat arrays; every loop runs in the numba kernel modules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from m3ed_eval import kernel_threads
from m3ed_eval.errors import InputError
from m3ed_eval.formulas import EXTRA_FORMULAS, FORMULAS, FSMI
from m3ed_eval.limits import grid_budget_bytes, record_span
from m3ed_eval.mapping import dryrun, export, gains, touched, updates
from m3ed_eval.mapping.bundles import (
    Classified,
    Deferred,
    GainOut,
    Geometry,
    Jobs,
    RayRecord,
    RayWalk,
    SensorModel,
    WorkerGrid,
)
from m3ed_eval.mapping.discretize import discrete_ends
from m3ed_eval.mapping.entropy import ENTROPY_UNITS_PER_BIT, new_entropy_cache
from m3ed_eval.mapping.keys import DONE, VOXEL_INDEX_LIMIT, unpack_voxel
from m3ed_eval.mapping.pool import BlockPool, WalkGrids

# The walk's rays, the updates' blocks and the gain rays are each cut into this many chunks,
# fixed whatever the thread count (up to this many threads share them), so that results
# never depend on the number of threads
PARALLEL_CHUNKS = 16
PARALLEL_MIN_RAYS = 4096  # below this one worker walks: faster than starting threads
PARALLEL_MIN_GAIN_RAYS = 256


def _workers(n_items: int, min_items: int) -> int:
    """How many workers split a kernel's chunks: the calling thread's share, one below min_items."""
    return min(kernel_threads.kernel_threads(), PARALLEL_CHUNKS) if n_items >= min_items else 1


def _split_chunks(kernel, args, workers):
    """kernel(*args, first, last) for each worker's run of the PARALLEL_CHUNKS chunks, side by side;
    their results in worker order."""
    return kernel_threads.split(
        lambda w: kernel(*args, *kernel_threads.chunk_range(PARALLEL_CHUNKS, w, workers)), workers
    )


def logodds(p: float) -> np.float32:
    """log(p / (1 - p)) rounded to float32, as OctoMap's logodds()."""
    return np.float32(math.log(p / (1.0 - p)))


@dataclass(frozen=True)
class IntegrateStats:
    """Counts of one integrate() call. `skipped` = sum of the skipped_* counts."""

    rays: int  # rays given (returns + no-return rays)
    rays_used: int  # rays that changed the map (hits + free-only rays)
    hits: int  # returns in (min_range, max_range]: an occupied end voxel
    beyond_max_range: int  # returns beyond max_range: free up to max_range
    no_return_rays: int  # no-return rays integrated as free (no_return_free=True)
    skipped_nonfinite: int
    skipped_min_range: int  # range <= min_range, including zero-length rays
    skipped_out_of_bounds: int
    voxels_updated: int
    voxels_occupied: int  # of voxels_updated, those that got the hit update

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

    expected_gain (K,) bits (fsmi), expected_gains (formula -> (K,) bits, every formula asked for)
    and voxel_counts (K,) |V_j| come from the same traversal;
    after the scan, OccupancyMap.realized_gain(probe) gives r*_j = sum over V_j of
    H(before) - H(after). The record is CSR: ray j's voxels are entries offsets[j] to
    offsets[j + 1] of block_keys (packed block key), local (voxel in block), h_before (bits).
    """

    def __init__(
        self, expected_gain, voxel_counts, offsets, block_keys, local, h_before, offset_voxels=(0, 0, 0), others=None
    ):
        self.expected_gain = expected_gain
        # formula -> (K,) bits: fsmi (the same array as expected_gain) and the others asked for
        self.expected_gains = {FSMI: expected_gain, **(others or {})}
        self.voxel_counts = voxel_counts
        self.offsets = offsets
        self.block_keys = block_keys
        self.local = local
        self.h_before = h_before
        self.offset_voxels = np.asarray(offset_voxels, dtype=np.int64)  # key frame -> world indices

    def voxel_indices(self, j: int) -> np.ndarray:
        """The (n, 3) integer voxel indices of V_j, origin first."""
        a, b = self.offsets[j], self.offsets[j + 1]
        out = np.empty((b - a, 3), dtype=np.int64)
        for t in range(a, b):
            out[t - a] = unpack_voxel(self.block_keys[t], self.local[t])
        return out + self.offset_voxels

    def realized_gain(self, occupancy_map: OccupancyMap) -> np.ndarray:
        """Same as occupancy_map.realized_gain(self) (kept for callers of the probe)."""
        return occupancy_map.realized_gain(self)


def _formula_columns(extra: np.ndarray, wanted) -> dict:
    """{formula: (K,) gains} of the `wanted` formulas from the gain kernel's extra columns."""
    return {f: np.ascontiguousarray(extra[:, EXTRA_FORMULAS.index(f)]) for f in wanted}


def _as_xyz(name: str, a, n: int | None = None, shift=None) -> np.ndarray:
    """(N, 3) float32 C array from (3,) or (N, 3); a (3,) input is broadcast to n rows.

    shift (3,) float64 metres is subtracted in float64 before the float32 rounding (positions
    in the map's frame); directions take none.
    """
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and arr.shape == (3,) and n is not None:
        arr = np.broadcast_to(arr, (n, 3))
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InputError(f"OccupancyMap: {name} must have shape (3,) or (N, 3), got {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise InputError(f"OccupancyMap: {name} has {arr.shape[0]} rows, expected {n}")
    with np.errstate(over="ignore", invalid="ignore"):
        if shift is not None and shift.any():
            arr = arr - shift
        return np.ascontiguousarray(arr, dtype=np.float32)


def _ray_counts(kinds, n_ret) -> dict:
    """IntegrateStats' ray counts from the kinds of the returns (kinds[:n_ret]) and no-return rays."""
    kr, kn = kinds[:n_ret], kinds[n_ret:]
    counts = np.bincount(kr, minlength=5)
    noret_used = int(np.count_nonzero(kn == touched.KIND_FREE))
    skipped = np.bincount(kn, minlength=5) if kn.shape[0] else np.zeros(5, dtype=np.int64)
    return {
        "rays": int(kinds.shape[0]),
        "rays_used": int(counts[touched.KIND_HIT] + counts[touched.KIND_FREE]) + noret_used,
        "hits": int(counts[touched.KIND_HIT]),
        "beyond_max_range": int(counts[touched.KIND_FREE]),
        "no_return_rays": noret_used,
        "skipped_nonfinite": int(counts[touched.KIND_NONFINITE] + skipped[touched.KIND_NONFINITE]),
        "skipped_min_range": int(counts[touched.KIND_TOO_SHORT] + skipped[touched.KIND_TOO_SHORT]),
        "skipped_out_of_bounds": int(counts[touched.KIND_OUT_OF_BOUNDS] + skipped[touched.KIND_OUT_OF_BOUNDS]),
    }


def _until_done(pool, step):
    """Run a resumable kernel, step(resume) -> (status, resume) from resume 0, until DONE, growing
    the pool whenever it is full (step reads the pool's arrays afresh at each call)."""
    resume = 0
    while True:
        status, resume = step(resume)
        if status == DONE:
            return resume
        pool.grow()


# The map's keys are re-centred on a multiple of this distance (in whole voxels) nearest the
# first origin: drives within half of it of the world origin keep offset 0 (bit-identical
# keys to an un-shifted map), and UTM-like coordinates in whole kilometres shift exactly
ANCHOR_QUANTUM_M = 1000.0


class OccupancyMap:
    """Sparse log-odds occupancy map updated exactly like OctoMap's insertPointCloud.

    Voxel i spans [i*res, (i+1)*res) per axis (OctoMap key = i + 2^15). Keys are kept relative
    to `offset_voxels`, fixed by the first origin given (see _anchor); every method takes and
    returns world coordinates and indices. A voxel is occupied when
    p > 0.5, free when known and p <= 0.5, unknown (p = 0.5, H = 1 bit) when never updated.
    Log-odds are float32 like OctoMap's; updates are L <- clamp(L + logodds(p_hit|p_miss)).
    """

    # attributes a checkpoint leaves out (m3ed_eval.checkpoint saves the others): scratch space
    NOT_STATE = ("_grids", "_scratch", "_touch_pool", "_no_touch", "_dry_stamp")

    def __init__(
        self,
        resolution=0.2,
        max_range=50.0,
        min_range=0.0,
        prob_hit=0.7,
        prob_miss=0.4,
        clamp_min=0.12,
        clamp_max=0.97,
        no_return_free=False,
        initial_blocks=1024,
        max_bytes=None,
        discretize=False,
    ):
        checks = [
            (resolution > 0 and math.isfinite(resolution), "resolution", "a positive number"),
            (max_range > 0 and math.isfinite(max_range), "max_range", "a positive number"),
            (0 <= min_range < max_range, "min_range", "in [0, max_range)"),
            (0.5 < prob_hit < 1, "prob_hit", "in (0.5, 1)"),
            (0 < prob_miss < 0.5, "prob_miss", "in (0, 0.5)"),
            (0 < clamp_min < 0.5 < clamp_max < 1, "clamp_min/clamp_max", "0 < clamp_min < 0.5 < clamp_max < 1"),
        ]
        for ok, name, expected in checks:
            if not ok:
                raise InputError(f"OccupancyMap: {name} must be {expected}")
        self.resolution = float(resolution)
        self.inv_resolution = 1.0 / self.resolution  # OctoMap's resolution_factor
        self.max_range = float(max_range)
        self.min_range = float(min_range)
        self.prob_hit, self.prob_miss = float(prob_hit), float(prob_miss)
        self.clamp_min, self.clamp_max = float(clamp_min), float(clamp_max)
        self.no_return_free = bool(no_return_free)
        # OctoMap's insertPointCloud(..., discretize=True): one ray per distinct end voxel (mapping/discretize.py)
        self.discretize = bool(discretize)
        self._hit = logodds(prob_hit)
        self._miss = logodds(prob_miss)
        self._lo = logodds(clamp_min)
        self._hi = logodds(clamp_max)
        # max_bytes: the block pool never grows past it (MapBudgetExceeded, before allocating)
        self._pool = BlockPool(initial_blocks, max_bytes)
        self._grids = WalkGrids(None if max_bytes is None else grid_budget_bytes(max_bytes))
        self._scratch = None  # probe writing space (see _record_scratch), not map state
        self._touch_pool = None  # prepare_scan's writing space (dryrun.TouchPool), not map state
        # the dry runs' stamps in the touch pool and the walk grids: negative, so that they never meet
        # an integrate's scan id (1, 2, ...) in the grids both use, nor an earlier dry run's
        self._dry_stamp = 0
        self._no_touch = dryrun.no_touch()  # realized_gain: nothing more integrated
        self._entropy_cache = new_entropy_cache(PARALLEL_CHUNKS)
        # [known, occupied, entropy units, voxels updated, voxels hit] per chunk
        self._chunk_totals = np.zeros((PARALLEL_CHUNKS, 5), dtype=np.int64)
        self.last_deferred_rays = 0
        # [known, occupied, entropy of known voxels in 2^-32 bit]: integers, so the totals
        # are the same whatever order (serial or threads) the voxels were updated in
        self._totals = np.zeros(3, dtype=np.int64)
        self._scan_id = 0
        # world position of the key frame's 0 (whole voxels, fixed by the first origin seen)
        self.offset_voxels: np.ndarray | None = None
        self._shift = np.zeros(3, dtype=np.float64)

    def _anchor(self, positions) -> np.ndarray:
        """The key frame's origin in metres (float64), fixed at the first finite position given.

        The offset is a whole number of voxels (voxel boundaries stay on multiples of the
        resolution in world coordinates) and a multiple of ANCHOR_QUANTUM_M rounded to whole
        voxels. Every position is taken to the key frame as float32(world - shift), the
        subtraction in float64, so that far-away drives keep float32's precision near 0.
        """
        if self.offset_voxels is None:
            arr = np.asarray(positions, dtype=np.float64)
            if arr.ndim not in (1, 2) or arr.shape[-1] != 3:
                return self._shift  # _as_xyz names the bad shape
            arr = arr.reshape(-1, 3)
            finite = arr[np.isfinite(arr).all(axis=1)]
            if finite.shape[0] == 0:
                return self._shift
            quantum = max(1, round(ANCHOR_QUANTUM_M * self.inv_resolution))
            self.offset_voxels = quantum * np.rint(finite[0] / (quantum * self.resolution)).astype(np.int64)
            self._shift = self.offset_voxels * self.resolution
        return self._shift

    @property
    def _model(self) -> SensorModel:
        return SensorModel(self._hit, self._miss, self._lo, self._hi)

    @property
    def _geometry(self) -> Geometry:
        return Geometry(self.resolution, self.inv_resolution, self.min_range, self.max_range)

    @property
    def _offset(self) -> np.ndarray:
        return np.zeros(3, np.int64) if self.offset_voxels is None else self.offset_voxels

    @property
    def n_blocks(self) -> int:
        return self._pool.n_blocks

    # ---- integration ---------------------------------------------------------------------
    def integrate(self, origins, points, no_return_dirs=None, no_return_origins=None):
        """Integrate one scan (docs/method.md, "The map"); returns an IntegrateStats of counts.

        origins: (3,) one sensor origin, or (N, 3) one per return (deskewed scans).
        points: (N, 3) world-frame returns. no_return_dirs (M, 3): directions of no-return
        pixels, used only when no_return_free (free up to max_range), from no_return_origins
        (M, 3) or the single origin. NaN/inf rows and rows within min_range are skipped and
        counted; each voxel gets at most one update per scan and occupied wins over free.
        """
        org, pts, n_ret = self._scan_rays(origins, points, no_return_dirs, no_return_origins)
        classified, longest = self._classify(org, pts, n_ret)
        self._scan_id += 1
        sid = self._scan_id
        self._mark_hits(classified, self._pool, sid)
        self._walk_free(self._ray_walk(org, classified, longest, dry=False), classified, sid)
        return self._apply_scan(sid, _ray_counts(classified.kinds, n_ret))

    def prepare_scan(self, origins, points, no_return_dirs=None, no_return_origins=None) -> dryrun.ScanTouch:
        """The voxels integrate(same arguments) would update, and how, without writing the map.

        The scan's rays are classified, its hits marked and its free runs walked exactly as
        integrate does, into a ScanTouch (docs/method.md, "Dry runs"). It depends on the map
        only through its geometry and key frame (fixed here if no position fixed it before),
        so it stays exact while the map integrates other scans: counterfactual_gain(probe,
        touch) and integrate_prepared(touch) can come at any later time.
        """
        org, pts, n_ret = self._scan_rays(origins, points, no_return_dirs, no_return_origins)
        classified, longest = self._classify(org, pts, n_ret)
        if self._touch_pool is None:
            self._touch_pool = dryrun.TouchPool(budget_bytes=self._pool.budget_bytes)
        tp = self._touch_pool
        tp.start()
        self._dry_stamp -= 1
        sid = self._dry_stamp
        self._mark_hits(classified, tp, sid)
        n_hit = tp.n_blocks
        walk = self._ray_walk(org, classified, longest, dry=True)
        jobs, grids, n_cells, deferred = self._walk_on_grids(walk, classified, tp.arrays(), tp.scan_sets(sid))
        _until_done(
            tp, lambda at: dryrun.merge_dry_grids(grids, n_cells, tp.arrays(), tp.scan_sets(sid), tp.first_job, at)
        )
        n_grid = tp.n_blocks
        n_deferred = touched.gather_deferred(jobs.chunk_start, deferred)
        if n_deferred:  # rays that left the grid (a grid cut to its budget): finished serially
            job_of_ray = np.empty(org.shape[0], dtype=np.int64)
            job_of_ray[jobs.ids] = np.arange(jobs.ids.shape[0])

            def finish(at):
                args = (job_of_ray, tp.arrays(), tp.scan_sets(sid), tp.first_job)
                return dryrun.finish_dry(walk, deferred, n_deferred, at, *args)

            _until_done(tp, finish)
        arrays = dryrun.compact(tp, sid, n_hit, n_grid)
        return dryrun.ScanTouch(arrays, _ray_counts(classified.kinds, n_ret), self._frame(), n_deferred)

    def integrate_prepared(self, touch: dryrun.ScanTouch) -> IntegrateStats:
        """integrate() of the scan `touch` was prepared from (prepare_scan), without walking it
        again: the same map arrays, slots and IntegrateStats, bit for bit."""
        self._check_touch(touch)
        self._scan_id += 1
        sid = self._scan_id
        p = self._pool
        _until_done(p, lambda at: dryrun.touch_into_sets(touch.arrays, p.arrays(), p.scan_sets(sid), at))
        self.last_deferred_rays = touch.deferred_rays
        return self._apply_scan(sid, touch.ray_counts)

    def counterfactual_gain(self, probe: RayProbe, touch: dryrun.ScanTouch) -> np.ndarray:
        """(K,) r*_j in bits that realized_gain(probe) would give if `touch` were integrated now
        (bit for bit); writes nothing to the map."""
        self._check_touch(touch)
        return self._realized(probe, touch.arrays)

    def _frame(self) -> tuple:
        """What a touch depends on: the geometry, the no-return rule and the key frame."""
        return (self.resolution, self.min_range, self.max_range, self.no_return_free, tuple(self._offset.tolist()))

    def _check_touch(self, touch):
        if touch.frame != self._frame() and touch.n_blocks:
            raise ValueError("OccupancyMap: the touch was prepared by a map of another geometry or key frame")

    def _mark_hits(self, classified, pool, sid):
        _until_done(
            pool, lambda at: touched.mark_hits(classified, self.inv_resolution, pool.arrays(), pool.scan_sets(sid), at)
        )

    def _scan_rays(self, origins, points, no_return_dirs, no_return_origins):
        """(origins (N, 3), ends or directions (N, 3), returns n_ret) of a scan in the key frame,
        float32: the returns first, then the no-return rays (directions) when no_return_free."""
        shift = self._anchor(origins)
        pts = _as_xyz("points", np.zeros((0, 3)) if points is None else points, shift=shift)
        org = _as_xyz("origins", origins, pts.shape[0], shift=shift)
        if self.discretize:
            pts, org = discrete_ends(pts, org, self.inv_resolution, self.resolution)
        n_ret = pts.shape[0]
        if self.no_return_free and no_return_dirs is not None:
            dirs = _as_xyz("no_return_dirs", no_return_dirs)
            n_noret = dirs.shape[0]
            src = origins if no_return_origins is None else no_return_origins
            if no_return_origins is None and np.asarray(origins).ndim != 1:
                raise InputError(
                    "OccupancyMap: no_return_dirs need no_return_origins when the scan has an origin per return"
                )
            dorg = _as_xyz("no_return_origins", src, n_noret, shift=shift)
            pts = np.concatenate([pts, dirs])
            org = np.concatenate([org, dorg])
        return org, pts, n_ret

    def _classify(self, org, pts, n_ret):
        n = pts.shape[0]
        classified = Classified(
            kinds=np.empty(n, dtype=np.int8),
            ends=np.empty((n, 3), dtype=np.float32),
            sector=np.full(n, -1, dtype=np.int8),
            box=np.empty((3, 4), dtype=np.int64),
        )
        longest = touched.classify_rays(org, pts, n_ret, self._geometry, classified)
        return classified, longest

    def _ray_walk(self, org, classified, longest, dry):
        return RayWalk(org, classified.ends, self.resolution, self.inv_resolution, longest + 8, dry)

    def _apply_scan(self, sid, ray_counts) -> IntegrateStats:
        """Update every voxel in the scan's touched sets (stamped sid); the scan's IntegrateStats."""
        # every voxel of the scan is in its block's touched set now (hits in the hit set);
        # p's arrays are read afresh because the walk may have grown the pool
        p = self._pool
        n_blocks = updates.stamped_blocks(p.block_stamp, p.n_blocks, sid, p.scan_blocks)
        update_args = (p.scan_sets(sid, unsigned=True), p.arrays(), self._model)
        workers = _workers(ray_counts["rays"], PARALLEL_MIN_RAYS)
        if workers > 1:
            _split_chunks(
                updates.apply_updates_chunks, (p.scan_blocks, n_blocks, *update_args, self._chunk_totals), workers
            )
            totals = self._chunk_totals.sum(axis=0)
        else:
            self._chunk_totals[0] = 0
            updates.apply_updates(p.scan_blocks, 0, n_blocks, *update_args, self._chunk_totals[0])
            totals = self._chunk_totals[0]
        self._totals += totals[:3]
        return IntegrateStats(**ray_counts, voxels_updated=int(totals[3]), voxels_occupied=int(totals[4]))

    def set_log_odds(self, points, log_odds):
        """Set the voxels holding points (M, 3) to known with the given float32 log-odds.

        For prior maps and tests; values must be finite and are clamped to the clamping range,
        as OctoMap's setNodeValue does, so that later updates behave as OctoMap's would.
        """
        pts = _as_xyz("points", points, shift=self._anchor(points))
        vals = np.ascontiguousarray(np.broadcast_to(np.asarray(log_odds, np.float32), (pts.shape[0],)))
        ok = np.isfinite(pts).all(axis=1) & np.isfinite(vals)
        vals = np.clip(vals, np.float32(self._lo), np.float32(self._hi)).astype(np.float32)
        ok &= (np.abs(np.floor(pts.astype(np.float64) * self.inv_resolution)) < VOXEL_INDEX_LIMIT).all(axis=1)
        if not ok.all():
            raise InputError(
                "OccupancyMap.set_log_odds: points and log_odds must be finite and inside the map's key range"
            )
        self._pool.set_voxels(pts, vals, self.inv_resolution, self._totals)

    def _walk_free(self, walk, classified, sid):
        """Add the free voxels of every walked ray to its block's touched set (scan_bits).

        The walked rays' grid walk (_walk_on_grids) leaves per worker a dense grid of sets,
        OR-ed into the blocks' sets. The rays that met a missing block (the map's frontier) or
        left the grid are saved per chunk and finished serially in job order, creating blocks.
        So the map, and the order in which blocks are created (their slots), is that of one
        serial walk of the jobs, whatever the number of threads.
        """
        p = self._pool
        sets = p.scan_sets(sid)
        jobs, all_grids, n_cells, deferred = self._walk_on_grids(walk, classified, p.arrays(), sets)
        touched.merge_grids(all_grids, n_cells, sets)
        n_deferred = touched.gather_deferred(jobs.chunk_start, deferred)
        self.last_deferred_rays = n_deferred
        done = 0
        while done < n_deferred:
            rest = Deferred(deferred.ray[done:], deferred.ints[done:], deferred.floats[done:], deferred.counts)
            # the pool's arrays are read afresh: finish_rays grows it
            status, job = touched.finish_rays(walk, rest, n_deferred - done, p.arrays(), p.scan_sets(sid))
            done += job
            if status != DONE:
                p.grow()

    def _walk_on_grids(self, walk, classified, arrays, sets):
        """Walk the scan's rays on the workers' grids; returns (jobs, grids, cells per worker, deferred).

        The walked rays, ordered by azimuth sector (the job order), are cut into
        PARALLEL_CHUNKS equal chunks. Workers (the threads; one for small scans) walk runs of
        whole chunks, each on its own dense grid over the scan's blocks without creating
        blocks; the rays they could not finish are saved in `deferred`, per chunk.
        """
        sector = classified.sector
        ids = np.empty(sector.shape[0], dtype=np.int64)
        n_jobs = touched.order_by_sector(sector, ids)
        jobs = Jobs(ids[:n_jobs], np.arange(PARALLEL_CHUNKS + 1, dtype=np.int64) * n_jobs // PARALLEL_CHUNKS)
        workers = _workers(sector.shape[0], PARALLEL_MIN_RAYS)
        grids = self._grids
        grid_lo, grid_n = grids.prepare(workers, classified.box)
        all_grids = WorkerGrid(grid_lo, grid_n, grids.meta, grids.touched, grids.visited)
        n_cells = np.zeros(workers, dtype=np.int64)
        deferred = Deferred(
            np.empty(n_jobs, dtype=np.int64),
            np.empty((n_jobs, touched.DEFER_INTS), dtype=np.int64),
            np.empty((n_jobs, touched.DEFER_FLOATS), dtype=np.float64),
            np.zeros(PARALLEL_CHUNKS, dtype=np.int64),
        )

        def walk_share(w):
            grid = WorkerGrid(grid_lo, grid_n, grids.meta[w], grids.touched[w], grids.visited[w])
            first, last = kernel_threads.chunk_range(PARALLEL_CHUNKS, w, workers)
            n_cells[w] = touched.walk_chunks(walk, jobs, first, last, arrays, sets, grid, deferred)

        kernel_threads.split(walk_share, workers)
        return jobs, all_grids, n_cells, deferred

    # ---- queries -------------------------------------------------------------------------
    def _lookup(self, points):
        return self._pool.lookup(_as_xyz("points", points, shift=self._shift), self.inv_resolution)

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
    def _record_scratch(self, cap: int):
        """Room for `cap` voxel records (block, local index, entropy), reused from probe to probe:
        the probe keeps compact copies, so only the writing space is shared (no fresh pages each scan)."""
        scratch = self._scratch
        if scratch is None or scratch[0].shape[0] < cap:
            scratch = (np.empty(cap, dtype=np.int64), np.empty(cap, dtype=np.int16), np.empty(cap, dtype=np.float64))
            self._scratch = scratch
        return scratch

    def _gain_rays(self, origins, dirs, record, formulas=(FSMI,)):
        d = _as_xyz("dirs", dirs)
        o = _as_xyz("origins", origins, d.shape[0], shift=self._anchor(origins))
        k = d.shape[0]
        expected = np.empty(k, dtype=np.float64)
        counts = np.empty(k, dtype=np.int64)
        unknown_formulas = [f for f in formulas if f not in FORMULAS]
        if unknown_formulas:
            raise ValueError(f"unknown expected-gain formula(s) {unknown_formulas}; expected any of {FORMULAS}")
        wanted = [f for f in EXTRA_FORMULAS if f in formulas]
        extra = np.empty((k if wanted else 0, len(EXTRA_FORMULAS)), dtype=np.float64)
        span = record_span(self.max_range, self.inv_resolution)
        rec_block, rec_local, rec_h = self._record_scratch(k * span if record else 1)
        arrays = self._pool.arrays()
        out = GainOut(expected, counts, extra)
        workers = _workers(k, PARALLEL_MIN_GAIN_RAYS)
        if workers > 1:
            c = PARALLEL_CHUNKS
            raw = np.empty(k + c, dtype=np.int64)
            used = np.zeros(c, dtype=np.int64)
            scratch = RayRecord(record, rec_block, rec_local, rec_h, raw)
            args = (o, d, self._geometry, arrays, self._model, out, scratch, span, used)
            _split_chunks(gains.gain_rays_chunks, args, workers)
            if not record:
                return expected, counts, _formula_columns(extra, wanted)
            parts_off, parts = [np.zeros(1, dtype=np.int64)], []
            base = 0
            for q in range(c):
                a, b = k * q // c, k * (q + 1) // c
                parts_off.append(raw[a + q + 1 : b + q + 1] + base)
                parts.append(slice(a * span, a * span + used[q]))
                base += used[q]
            offsets = np.concatenate(parts_off)
            rec = [np.concatenate([r[sl] for sl in parts]) for r in (rec_block, rec_local, rec_h)]
            return RayProbe(
                expected, counts, offsets, *rec, offset_voxels=self._offset, others=_formula_columns(extra, wanted)
            )
        offsets = np.empty(k + 1, dtype=np.int64)
        used = gains.gain_rays(
            o, d, self._geometry, arrays, self._model, out, RayRecord(record, rec_block, rec_local, rec_h, offsets)
        )
        if record:
            return RayProbe(
                expected,
                counts,
                offsets,
                rec_block[:used].copy(),
                rec_local[:used].copy(),
                rec_h[:used].copy(),
                offset_voxels=self._offset,
                others=_formula_columns(extra, wanted),
            )
        return expected, counts, _formula_columns(extra, wanted)

    def expected_gain(self, origins, dirs) -> np.ndarray:
        """(K,) expected entropy reduction in bits of rays from origins along dirs (docs/method.md, "Gains")."""
        return self._gain_rays(origins, dirs, False)[0]

    def ray_voxel_counts(self, origins, dirs) -> np.ndarray:
        """(K,) |V_j|: voxels from the origin voxel to the max-range voxel, both included."""
        return self._gain_rays(origins, dirs, False)[1]

    def expected_gains(self, origins, dirs, formulas=FORMULAS) -> dict:
        """{formula: (K,) expected gain in bits} of each of `formulas`, all from one walk of the rays."""
        expected, _, others = self._gain_rays(origins, dirs, False, formulas)
        return {f: expected if f == FSMI else others[f] for f in formulas}

    def probe_rays(self, origins, dirs, formulas=(FSMI,)) -> RayProbe:
        """Record V_j and entropies before a scan; also gives the expected gains of `formulas`
        (fsmi always, as expected_gain) and |V_j|."""
        return self._gain_rays(origins, dirs, True, formulas)

    def map_arrays(self):
        """The map's state as the kernels read it (MapArrays): read afresh, an integrate may replace them."""
        return self._pool.arrays()

    def realized_gain(self, probe: RayProbe) -> np.ndarray:
        """(K,) r*_j = sum over the probe's V_j of H(before the scan) - H(now), in bits."""
        return self._realized(probe, self._no_touch)

    def _realized(self, probe, touch_arrays):
        out = np.zeros(len(probe.voxel_counts), dtype=np.float64)
        record = RayRecord(True, probe.block_keys, probe.local, probe.h_before, probe.offsets)
        args = (record, self._pool.arrays(), touch_arrays, self._model, out)
        workers = _workers(len(out), PARALLEL_MIN_GAIN_RAYS)
        if workers > 1:
            _split_chunks(gains.realized_from_record_chunks, (*args, *self._entropy_cache), workers)
        else:
            gains.realized_from_record(*args, self._entropy_cache[0][0], self._entropy_cache[1][0])
        return out

    # ---- summaries and export ------------------------------------------------------------
    def stats(self) -> dict:
        """known, occupied, free voxel counts, entropy_bits (sum of H over known voxels), bytes."""
        known, occupied, entropy_units = (int(v) for v in self._totals)
        entropy = entropy_units / ENTROPY_UNITS_PER_BIT
        nbytes = self._pool.nbytes + self._grids.nbytes
        return {
            "known": int(known),
            "occupied": int(occupied),
            "free": int(known - occupied),
            "entropy_bits": float(entropy),
            "bytes": int(nbytes),
            "blocks": self.n_blocks,
        }

    def recount(self) -> dict:
        """stats() recomputed from every voxel (the running totals should agree)."""
        t = np.zeros(3, dtype=np.float64)
        export.recount(self._pool.log_odds, self._pool.known, self.n_blocks, t)
        return {"known": int(t[0]), "occupied": int(t[1]), "free": int(t[0] - t[1]), "entropy_bits": float(t[2])}

    def known_voxels(self, min_probability=None):
        """(indices (N, 3) int64, probability (N,)) of known voxels, p > min_probability if given."""
        thr = -np.inf if min_probability is None else _logodds_threshold(min_probability)
        centers, probs = self._collect(thr, world=False)
        return np.floor(centers * self.inv_resolution).astype(np.int64) + self._offset, probs

    def _collect(self, min_log_odds, world=True):
        """Centres (metres; in the key frame unless world) and probabilities of known voxels."""
        p = self._pool
        n = export.count_above(p.log_odds, p.known, p.n_blocks, min_log_odds)
        centers = np.empty((n, 3), dtype=np.float64)
        probs = np.empty(n, dtype=np.float64)
        export.collect_voxels(
            p.block_keys, p.n_blocks, p.log_odds, p.known, min_log_odds, self.resolution, centers, probs
        )
        if world:
            centers += self._offset * self.resolution
        return centers, probs

    def occupied_voxels(self):
        """(centers (N, 3) metres, probability (N,)) of the occupied voxels (p > 0.5)."""
        return self._collect(0.0)

    def export_ply(self, path, min_probability=0.5) -> int:
        """Write voxel centres with p > min_probability as a binary little-endian PLY.

        Vertex properties: x, y, z (world metres; float, or double when the map's keys are
        re-centred away from the world origin), float probability. Returns the count.
        """
        centers, probs = self._collect(_logodds_threshold(min_probability))
        export.write_ply(path, centers, probs, self.resolution, double_xyz=bool(self._offset.any()))
        return len(probs)


def _logodds_threshold(p):
    if not 0.0 <= p < 1.0:
        raise InputError(f"OccupancyMap: min_probability must be in [0, 1), got {p}")
    return -np.inf if p == 0.0 else float(math.log(p / (1.0 - p)))
