"""Online estimators of the realized gain from the expected gain (DESIGN.md section 6).

baseline (r itself), apg (the paper's improvement function), ogd (constant rate), hindsight (ℓ*).
"""
from __future__ import annotations

import numpy as np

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


class HindsightLearner(_Binned):
    """The best fixed offset per (s, bin) in hindsight: the median of r* - r in the cell.

    Not an online learner: it keeps every ray it is shown (cell int32, residual r* - r float64,
    step int32: 16 bytes a ray, so O(rays) memory) and answers from all of them. `total_loss()`
    is ℓ* = Σ |r + offset - r*| over the rays seen so far.
    """

    name = "hindsight"

    def __init__(self, bins: int = 100, beta: float = 1.0, horizon: int = 1):
        super().__init__(bins, beta, horizon)
        self._cells: list[np.ndarray] = []
        self._residuals: list[np.ndarray] = []
        self._steps: list[np.ndarray] = []
        self._n_updates = 0
        self._cache = None

    def update(self, r, r_star, s: int = 0, step: int | None = None) -> None:
        """Record one scan's rays; `step` groups rays into views (default: one per call)."""
        s = self._check_s(s)
        r = self.clip(r)
        r_star = self.clip(r_star)
        self._cells.append((s * self.bins + self.bin_index(r)).astype(np.int32))
        self._residuals.append(r_star - r)
        self._steps.append(np.full(r.shape, self._n_updates if step is None else step, dtype=np.int32))
        self._n_updates += 1
        self._cache = None

    def _data(self):
        if self._cache is None:
            cells = np.concatenate(self._cells) if self._cells else np.zeros(0, np.int32)
            res = np.concatenate(self._residuals) if self._residuals else np.zeros(0)
            steps = np.concatenate(self._steps) if self._steps else np.zeros(0, np.int32)
            n_cells = self.horizon * self.bins
            offsets = np.zeros(n_cells)
            order = np.lexsort((res, cells))
            sorted_cells, sorted_res = cells[order], res[order]
            counts = np.bincount(sorted_cells, minlength=n_cells)
            starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
            has = counts > 0
            lo = starts[has] + (counts[has] - 1) // 2
            hi = starts[has] + counts[has] // 2
            offsets[has] = 0.5 * (sorted_res[lo] + sorted_res[hi])
            self._cache = (cells, res, steps, offsets)
        return self._cache

    @property
    def n_rays(self) -> int:
        return int(sum(c.size for c in self._cells))

    def offsets(self) -> np.ndarray:
        """Best fixed offsets (horizon, bins); 0 for cells never seen."""
        return self._data()[3].reshape(self.horizon, self.bins).copy()

    def predict(self, r, s: int = 0) -> np.ndarray:
        """r + the hindsight offset of its cell, from every ray recorded so far (in-sample)."""
        s = self._check_s(s)
        r = self.clip(r)
        return r + self._data()[3][s * self.bins + self.bin_index(r)]

    def ray_losses(self) -> np.ndarray:
        """|r + offset - r*| for every recorded ray, in recording order."""
        cells, res, _, offsets = self._data()
        return np.abs(offsets[cells] - res)

    def total_loss(self) -> float:
        """ℓ*: the smallest total absolute loss any fixed per-cell offset table achieves."""
        return float(np.sum(self.ray_losses()))

    def view_errors(self) -> np.ndarray:
        """Per recorded step: |Σ estimates - Σ r*| with the hindsight offsets."""
        cells, res, steps, offsets = self._data()
        if steps.size == 0:
            return np.zeros(0)
        uniq, inverse = np.unique(steps, return_inverse=True)
        return np.abs(np.bincount(inverse, weights=offsets[cells] - res, minlength=uniq.size))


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
