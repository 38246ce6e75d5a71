"""Online estimators of the realized gain from the expected gain (DESIGN.md section 6).

baseline (r itself), apg (the paper's improvement function), ogd (constant rate), hindsight (ℓ*).
"""
from __future__ import annotations

import os
import tempfile
import weakref
from array import array

import numpy as np
from numba import njit

from .errors import InputError

ONLINE_LEARNERS = ("baseline", "apg", "ogd")
LEARNERS = ONLINE_LEARNERS + ("hindsight",)


def check_learner_params(bins: int, beta: float, horizon: int, ogd_lr: float) -> None:
    """InputError naming the option when a learner parameter cannot work."""
    if int(bins) != bins or bins < 1:
        raise InputError(f"--bins {bins}: expected an integer >= 1")
    if not (np.isfinite(beta) and beta > 0):
        raise InputError(f"--beta {beta}: expected a finite value > 0")
    if int(horizon) != horizon or horizon < 1:
        raise InputError(f"--horizon {horizon}: expected an integer >= 1")
    if not (np.isfinite(ogd_lr) and ogd_lr > 0):
        raise InputError(f"--ogd-lr {ogd_lr}: expected a finite value > 0")


class _Binned:
    """Shared geometry: b equal bins on [0, beta] per horizon position s (a value == beta goes last).

    Inputs are clipped to [0, beta] here, so callers may pass clipped or raw gains alike.
    """

    def __init__(self, bins: int = 100, beta: float = 1.0, horizon: int = 1):
        check_learner_params(bins, beta, horizon, 1.0)
        self.bins = int(bins)
        self.beta = float(beta)
        self.horizon = int(horizon)

    def clip(self, x) -> np.ndarray:
        return np.clip(np.asarray(x, dtype=np.float64), 0.0, self.beta)

    def bin_index(self, r_clipped: np.ndarray) -> np.ndarray:
        idx = np.floor(r_clipped * self.bins / self.beta).astype(np.int64)
        return np.minimum(idx, self.bins - 1)

    def _check_s(self, s: int) -> int:
        if not 0 <= s < self.horizon:
            raise ValueError(f"horizon position s={s} outside [0, {self.horizon})")
        return int(s)


class BaselineLearner(_Binned):
    """The expected gain taken as the estimate of the realized gain; never learns."""

    name = "baseline"

    def predict(self, r, s: int = 0) -> np.ndarray:
        self._check_s(s)
        return self.clip(r)

    def update(self, r, r_star, s: int = 0) -> None:
        self._check_s(s)


class _OffsetLearner(_Binned):
    """An offset table delta (horizon, bins), 0 at start; estimate = r + delta[s, bin(r)]."""

    def __init__(self, bins: int = 100, beta: float = 1.0, horizon: int = 1):
        super().__init__(bins, beta, horizon)
        self.delta = np.zeros((self.horizon, self.bins))

    def predict(self, r, s: int = 0) -> np.ndarray:
        s = self._check_s(s)
        r = self.clip(r)
        return r + self.delta[s, self.bin_index(r)]

    def _cell_signs(self, r, r_star, s: int):
        """Per bin holding rays: (bins touched, ray counts, sign of mean estimate - mean r*)."""
        s = self._check_s(s)
        r = self.clip(r)
        r_star = self.clip(r_star)
        if r.shape != r_star.shape:
            raise ValueError(f"r {r.shape} and r_star {r_star.shape} differ in shape")
        cells = self.bin_index(r)
        est = r + self.delta[s, cells]
        n = np.bincount(cells, minlength=self.bins)
        sum_est = np.bincount(cells, weights=est, minlength=self.bins)
        sum_star = np.bincount(cells, weights=r_star, minlength=self.bins)
        touched = np.nonzero(n)[0]
        d = np.sign(sum_est[touched] / n[touched] - sum_star[touched] / n[touched])
        return s, touched, n[touched], d


class ApgLearner(_OffsetLearner):
    """The paper's improvement function: FTRL on the sign of the mean error, eta = beta/sqrt(alpha).

    Per (s, i) with n > 0 rays: alpha' = alpha + n; delta <- sqrt(alpha/alpha') delta
    - beta d / (4 sqrt(alpha')); alpha <- alpha'.
    """

    name = "apg"

    def __init__(self, bins: int = 100, beta: float = 1.0, horizon: int = 1):
        super().__init__(bins, beta, horizon)
        self.alpha = np.zeros((self.horizon, self.bins))

    def update(self, r, r_star, s: int = 0) -> None:
        s, touched, n, d = self._cell_signs(r, r_star, s)
        alpha = self.alpha[s, touched]
        alpha_new = alpha + n
        self.delta[s, touched] = np.sqrt(alpha / alpha_new) * self.delta[s, touched] - self.beta * d / (
            4.0 * np.sqrt(alpha_new)
        )
        self.alpha[s, touched] = alpha_new


class OgdLearner(_OffsetLearner):
    """The same sign step with a constant rate: delta <- delta - lr d / 2."""

    name = "ogd"

    def __init__(self, bins: int = 100, beta: float = 1.0, horizon: int = 1, ogd_lr: float = 0.1):
        super().__init__(bins, beta, horizon)
        check_learner_params(bins, beta, horizon, ogd_lr)
        self.lr = float(ogd_lr)

    def update(self, r, r_star, s: int = 0) -> None:
        s, touched, _, d = self._cell_signs(r, r_star, s)
        self.delta[s, touched] -= self.lr * d / 2.0


# Records spilled per scored ray: 16 bytes, aligned, appended to an anonymous temporary file.
_RECORD = np.dtype([("step", "<i4"), ("cell", "<i4"), ("res", "<f8")])
_HIST_BINS = 64  # per-cell histogram of r* - r over [-beta, beta], kept in memory
_SUB_BINS = 256  # sub-histogram used to narrow a median bin that holds many rays
_COLLECT_MAX = 4096  # a median bin with at most this many rays is read back and sorted
_INT32 = np.iinfo(np.int32)


@njit(cache=True)
def _monotone_bin(v, lo_half, scale, n_bins):
    """floor((v/2 - lo/2) * scale) clamped to [0, n_bins): never decreasing in v, whatever the scale."""
    x = (0.5 * v - lo_half) * scale
    if x >= n_bins:
        return n_bins - 1
    if x >= 1.0:
        return int(x)
    return 0  # also the NaN of 0 * inf


@njit(cache=True)
def _histogram_add(cells, residuals, lo_half, scale, n_bins, counts, mins, maxs):
    for i in range(cells.size):
        v = residuals[i]
        k = cells[i] * n_bins + _monotone_bin(v, lo_half, scale, n_bins)
        counts[k] += 1
        if v < mins[k]:
            mins[k] = v
        if v > maxs[k]:
            maxs[k] = v


@njit(cache=True)
def _select_scan(cells, residuals, slots, q_lo, q_hi, q_collect, q_scale, q_fill, collected,
                 sub_counts, sub_mins, sub_maxs, n_sub):
    """One chunk of a selection pass: each query is a closed value interval of one cell.

    A collecting query copies its values into `collected` at q_fill; a refining one
    histograms them into n_sub sub-bins of its interval (counts, min, max per sub-bin).
    slots[2 c], slots[2 c + 1]: the (at most two, disjoint) queries of cell c, -1 if none.
    """
    for i in range(cells.size):
        c = cells[i]
        v = residuals[i]
        for j in range(2):
            q = slots[2 * c + j]
            if q < 0:
                break
            if v < q_lo[q] or v > q_hi[q]:
                continue
            if q_collect[q]:
                collected[q_fill[q]] = v
                q_fill[q] += 1
            else:
                k = q * n_sub + _monotone_bin(v, 0.5 * q_lo[q], q_scale[q], n_sub)
                sub_counts[k] += 1
                if v < sub_mins[k]:
                    sub_mins[k] = v
                if v > sub_maxs[k]:
                    sub_maxs[k] = v
            break


@njit(cache=True)
def _scatter_add(index, weights, out):
    """out[index[i]] += weights[i] in ray order, the summation order of numpy.bincount."""
    for i in range(index.size):
        out[index[i]] += weights[i]


def _interval_scale(lo: np.ndarray, hi: np.ndarray, n_bins: int) -> np.ndarray:
    half_width = 0.5 * hi - 0.5 * lo  # halves: no overflow even for beta near the float maximum
    with np.errstate(divide="ignore", over="ignore"):  # a subnormal width: no split (inf scale)
        return np.where(half_width > 0, n_bins / np.where(half_width > 0, half_width, 1.0), np.inf)


def _pairwise_split(n: int) -> int:
    """Where numpy's pairwise summation splits a block of n > 128 values (numpy/_core loops_utils)."""
    half = n // 2
    return half - half % 8


class HindsightLearner(_Binned):
    """The best fixed offset per (s, bin) in hindsight: the median of r* - r in the cell.

    Not an online learner, but its memory is bounded by the offset table, not by the number of
    rays: every ray is appended as a 16-byte record (step, cell, r* - r) to an anonymous
    temporary file (in `spill_dir` if given), and only a histogram of r* - r per cell
    (horizon x bins x 64 bins of count, min, max) plus one int64 per update call (its step) stay
    in memory. The answers are computed on demand by streaming the file in chunks of
    `chunk_rays` records: the median bin of each cell from the histogram, its exact order
    statistics by reading back that bin (narrowed first by sub-histograms when it is large),
    then one pass for ℓ* and the per-step view errors, summed in the same order as numpy sums
    the whole array, so results equal the in-memory computation. `close()` (at the end of a
    pass) keeps the answers and deletes the file; garbage collection deletes it too.

    An exact -0.0 residual is stored as +0.0, so a zero offset is always +0.0.
    """

    name = "hindsight"

    def __init__(self, bins: int = 100, beta: float = 1.0, horizon: int = 1, spill_dir: str | None = None,
                 chunk_rays: int = 1 << 18):
        super().__init__(bins, beta, horizon)
        if int(chunk_rays) != chunk_rays or chunk_rays < 1024:
            raise ValueError(f"chunk_rays {chunk_rays}: expected an integer >= 1024")
        self.chunk_rays = int(chunk_rays)
        self.spill_dir = spill_dir
        n = self.horizon * self.bins * _HIST_BINS
        self._hist_counts = np.zeros(n, np.int64)
        self._hist_mins = np.full(n, np.inf)
        self._hist_maxs = np.full(n, -np.inf)
        self._hist_lo_half = -0.5 * self.beta
        self._hist_scale = float(_interval_scale(np.array(-self.beta), np.array(self.beta), _HIST_BINS))
        self._call_steps = array("q")  # the step of every update call that brought rays
        self._n_rays = 0
        self._n_updates = 0
        self._file = None
        self._file_closer = None
        self._closed = False
        self._answers = None  # (offsets, ℓ*, view errors) until the next update

    # -- recording ---------------------------------------------------------------------------

    def update(self, r, r_star, s: int = 0, step: int | None = None) -> None:
        """Record one scan's rays; `step` groups rays into views (default: one per call)."""
        if self._closed:
            raise ValueError("hindsight learner is closed: no more updates")
        s = self._check_s(s)
        r = self.clip(r).ravel()
        r_star = self.clip(r_star).ravel()
        if r.shape != r_star.shape:
            raise ValueError(f"r {r.shape} and r_star {r_star.shape} differ in size")
        step = self._n_updates if step is None else int(step)
        if not _INT32.min <= step <= _INT32.max:
            raise ValueError(f"step {step} outside the int32 range")
        self._n_updates += 1
        self._answers = None
        if r.size == 0:
            return
        residuals = (r_star - r) + 0.0  # + 0.0 turns -0.0 into +0.0, one sign for one value
        if np.isnan(residuals).any():
            raise ValueError("hindsight update: r or r_star holds NaN")
        cells = (s * self.bins + self.bin_index(r)).astype(np.int32)
        _histogram_add(cells, residuals, self._hist_lo_half, self._hist_scale, _HIST_BINS,
                       self._hist_counts, self._hist_mins, self._hist_maxs)
        records = np.empty(r.size, _RECORD)
        records["step"] = step
        records["cell"] = cells
        records["res"] = residuals
        self._spill_file().write(records.tobytes())
        self._call_steps.append(step)
        self._n_rays += r.size

    def _spill_file(self):
        if self._file is None:
            self._file = tempfile.TemporaryFile(dir=self.spill_dir)
            self._file_closer = weakref.finalize(self, self._file.close)
        return self._file

    def _read(self, start: int, count: int, buffer: np.ndarray) -> np.ndarray:
        """Records [start, start + count) into buffer (a uint8 array of chunk_rays records)."""
        view = memoryview(buffer)[: count * _RECORD.itemsize]
        done = 0
        while done < view.nbytes:
            got = os.preadv(self._file.fileno(), [view[done:]], start * _RECORD.itemsize + done)
            if got <= 0:
                raise OSError("hindsight spill file is shorter than the rays recorded")
            done += got
        return buffer[: view.nbytes].view(_RECORD)

    def _chunks(self):
        """All records in recording order, chunk_rays at a time (one reused buffer)."""
        if self._n_rays == 0:
            return
        self._file.flush()
        buffer = np.empty(min(self.chunk_rays, self._n_rays) * _RECORD.itemsize, np.uint8)
        for start in range(0, self._n_rays, self.chunk_rays):
            yield self._read(start, min(self.chunk_rays, self._n_rays - start), buffer)

    # -- answers -----------------------------------------------------------------------------

    def _ensure_open(self):
        if self._closed:
            raise ValueError("hindsight learner is closed: its rays are gone")

    def _compute(self):
        if self._answers is None:
            self._ensure_open()
            offsets = self._median_offsets()
            total, views = self._loss_pass(offsets)
            self._answers = (offsets, total, views)
        return self._answers

    def _median_offsets(self) -> np.ndarray:
        """Per cell 0.5 (x_lo + x_hi), x at ranks (n-1)//2 and n//2 of the sorted r* - r (as np.median)."""
        n_cells = self.horizon * self.bins
        counts = self._hist_counts.reshape(n_cells, _HIST_BINS)
        per_cell = counts.sum(axis=1)
        seen = np.nonzero(per_cell)[0]
        offsets = np.zeros(n_cells)
        if seen.size == 0:
            return offsets
        # targets: the lower then the upper middle rank of every seen cell
        t_cell = np.concatenate((seen, seen))
        rank = np.concatenate(((per_cell[seen] - 1) // 2, per_cell[seen] // 2))
        cum = np.cumsum(counts[t_cell], axis=1)
        b = np.sum(cum <= rank[:, None], axis=1)
        flat = t_cell * _HIST_BINS + b
        t_count = counts[t_cell, b]
        t_rank = rank - (cum[np.arange(t_cell.size), b] - t_count)
        # the values of one histogram bin are exactly those between its min and max
        t_lo, t_hi = self._hist_mins[flat].copy(), self._hist_maxs[flat].copy()
        value = self._select(t_cell, t_rank, t_lo, t_hi, t_count)
        offsets[seen] = 0.5 * (value[: seen.size] + value[seen.size:])
        return offsets

    def _select(self, t_cell, t_rank, t_lo, t_hi, t_count) -> np.ndarray:
        """The value of rank t_rank among the rays of cell t_cell within [t_lo, t_hi], per target."""
        value = np.full(t_cell.size, np.nan)
        resolved = np.zeros(t_cell.size, bool)
        forced = np.zeros(t_cell.size, bool)  # narrowing made no progress: read the bin back
        n_cells = self.horizon * self.bins
        while True:
            ties = ~resolved & (t_lo == t_hi)
            value[ties] = t_lo[ties]
            resolved |= ties
            pending = np.nonzero(~resolved)[0]
            if pending.size == 0:
                return value
            # one query per distinct (cell, interval): both middle ranks often share a bin
            query_of = {}
            for t in pending.tolist():
                query_of.setdefault((int(t_cell[t]), float(t_lo[t]), float(t_hi[t])), []).append(t)
            queries = list(query_of.values())
            first = np.array([ts[0] for ts in queries])
            q_lo, q_hi, q_count = t_lo[first], t_hi[first], t_count[first]
            q_collect = (q_count <= _COLLECT_MAX) | forced[first]
            q_scale = _interval_scale(q_lo, q_hi, _SUB_BINS)
            q_start = np.cumsum(np.where(q_collect, q_count, 0)) - np.where(q_collect, q_count, 0)
            q_fill = q_start.copy()
            collected = np.empty(int(np.sum(q_count[q_collect])))
            slots = np.full(2 * n_cells, -1, np.int64)
            for q, t in enumerate(first.tolist()):
                c = int(t_cell[t])
                slots[2 * c + (1 if slots[2 * c] >= 0 else 0)] = q
            n_sub = len(queries) * _SUB_BINS
            sub_counts = np.zeros(n_sub, np.int64)
            sub_mins, sub_maxs = np.full(n_sub, np.inf), np.full(n_sub, -np.inf)
            for rec in self._chunks():
                _select_scan(np.ascontiguousarray(rec["cell"]), np.ascontiguousarray(rec["res"]), slots,
                             q_lo, q_hi, q_collect, q_scale, q_fill, collected,
                             sub_counts, sub_mins, sub_maxs, _SUB_BINS)
            if not np.array_equal(q_fill - q_start, np.where(q_collect, q_count, 0)):
                raise RuntimeError("hindsight spill file disagrees with its histogram")
            for q, ts in enumerate(queries):
                if q_collect[q]:
                    ordered = np.sort(collected[q_start[q]: q_start[q] + q_count[q]])
                    for t in ts:
                        value[t] = ordered[t_rank[t]]
                        resolved[t] = True
                    continue
                sc = sub_counts[q * _SUB_BINS: (q + 1) * _SUB_BINS]
                cum = np.cumsum(sc)
                for t in ts:
                    b = int(np.searchsorted(cum, t_rank[t], side="right"))
                    new_count = sc[b]
                    forced[t] = new_count == t_count[t]
                    t_rank[t] -= cum[b] - new_count
                    t_count[t] = new_count
                    t_lo[t], t_hi[t] = sub_mins[q * _SUB_BINS + b], sub_maxs[q * _SUB_BINS + b]

    def _loss_pass(self, offsets: np.ndarray) -> tuple[float, np.ndarray]:
        """ℓ* = Σ |offset - (r* - r)| and per step |Σ (offset - (r* - r))|, in numpy's summation order.

        numpy sums an array of n values pairwise: the halves split at _pairwise_split(n), down
        to blocks of <= 128 summed by its unrolled loop. Walking that tree here, and letting
        np.sum add every sub-block of <= chunk_rays records read in order, gives the same bits
        as np.sum over all rays at once; the per-step sums go in ray order like np.bincount.
        """
        steps = np.unique(np.frombuffer(self._call_steps, dtype=np.int64)) if self._n_rays else np.zeros(0, np.int64)
        step_sums = np.zeros(steps.size)
        if self._n_rays == 0:
            return 0.0, step_sums
        self._file.flush()
        buffer = np.empty(min(self.chunk_rays, self._n_rays) * _RECORD.itemsize, np.uint8)

        def block_sum(start: int, count: int) -> float:
            rec = self._read(start, count, buffer)
            signed = offsets[rec["cell"]] - rec["res"]
            _scatter_add(np.searchsorted(steps, rec["step"]), signed, step_sums)
            return float(np.sum(np.abs(signed)))

        def tree_sum(start: int, count: int) -> float:
            if count <= self.chunk_rays:
                return block_sum(start, count)
            half = _pairwise_split(count)
            return tree_sum(start, half) + tree_sum(start + half, count - half)

        return tree_sum(0, self._n_rays), np.abs(step_sums)

    @property
    def n_rays(self) -> int:
        return self._n_rays

    def offsets(self) -> np.ndarray:
        """Best fixed offsets (horizon, bins); 0 for cells never seen."""
        return self._compute()[0].reshape(self.horizon, self.bins).copy()

    def predict(self, r, s: int = 0) -> np.ndarray:
        """r + the hindsight offset of its cell, from every ray recorded so far (in-sample)."""
        s = self._check_s(s)
        r = self.clip(r)
        return r + self._compute()[0][s * self.bins + self.bin_index(r)]

    def ray_losses(self) -> np.ndarray:
        """|r + offset - r*| for every recorded ray, in recording order (an O(rays) array)."""
        offsets = self._compute()[0]
        parts = [np.abs(offsets[rec["cell"]] - rec["res"]) for rec in self._chunks()]
        return np.concatenate(parts) if parts else np.zeros(0)

    def total_loss(self) -> float:
        """ℓ*: the smallest total absolute loss any fixed per-cell offset table achieves."""
        return self._compute()[1]

    def view_errors(self) -> np.ndarray:
        """Per recorded step (in increasing step order): |Σ estimates - Σ r*| with the hindsight offsets."""
        return self._compute()[2].copy()

    def close(self) -> None:
        """Compute and keep the answers, then delete the spill file; later updates raise ValueError."""
        if self._closed:
            return
        self._compute()
        if self._file_closer is not None:
            self._file_closer()
        self._file = None
        self._closed = True


def regret(learner_total_loss: float, hindsight: HindsightLearner) -> float:
    """ρ(T) = Σ losses of the learner - ℓ* over the same rays."""
    return float(learner_total_loss) - hindsight.total_loss()


def make_learner(name: str, bins: int = 100, beta: float = 1.0, horizon: int = 1, ogd_lr: float = 0.1):
    """A learner by name: baseline, apg, ogd or hindsight."""
    check_learner_params(bins, beta, horizon, ogd_lr)
    if name == "baseline":
        return BaselineLearner(bins, beta, horizon)
    if name == "apg":
        return ApgLearner(bins, beta, horizon)
    if name == "ogd":
        return OgdLearner(bins, beta, horizon, ogd_lr)
    if name == "hindsight":
        return HindsightLearner(bins, beta, horizon)
    raise InputError(f"--learners {name}: unknown learner, expected any of {', '.join(LEARNERS)}")
