"""How sure each number of a run is: circular block bootstrap intervals, paired Wilcoxon p-values and
the calibration of the view estimates (isotonic reliability curve, MSE = MCB - DSC + UNC). Maths only.

Every function takes per-step series (float arrays, one value per scored step) and returns a result
object; a series too short for the statistic gives blanks (None), never an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# scipy.optimize takes ~0.3 s to import: imported where used, so that the commands that load this
# module without computing a calibration (info, convert, plot, ...) do not pay it

__all__ = [
    "BOOTSTRAP_BLOCK_STEPS",
    "BOOTSTRAP_MIN_BLOCKS",
    "BOOTSTRAP_RESAMPLES",
    "BOOTSTRAP_STREAM",
    "INTERVAL_LEVEL",
    "BootstrapIntervals",
    "Calibration",
    "Interval",
    "block_bootstrap",
    "bootstrap_generator",
    "calibration",
    "wilcoxon_p",
]

BOOTSTRAP_BLOCK_STEPS = 10  # scans per block: the gains of nearby scans of a drive are correlated
# blocks a segment needs for an interval: with fewer, the resamples share most of their steps and the
# interval is far too narrow (benchmarks/bootstrap_coverage.py: a 95% interval held the mean of 64% of
# 20-step AR(1) series, 83% at 50)
BOOTSTRAP_MIN_BLOCKS = 5
BOOTSTRAP_RESAMPLES = 2000
INTERVAL_LEVEL = 0.95
# SeedSequence([*seeds, BOOTSTRAP_STREAM]): two entries (a run) never meet the noise and ray streams'
# three-entry sequences ([seed, scan_index, stream]); never renumber it, or every published interval changes
BOOTSTRAP_STREAM = 2
# resamples drawn and summed at once: bounds the gathered block sums to about this many float64
_GATHER_BUDGET = 1 << 22


@dataclass(frozen=True)
class Interval:
    """A two-sided interval; both ends None where it is not defined (too few steps, a zero baseline)."""

    low: float | None = None
    high: float | None = None


@dataclass(frozen=True)
class BootstrapIntervals:
    """Per series name: the interval of its mean, and of its reduction against the baseline in percent,
    100 (1 - mean / baseline mean), both from the same resampled blocks (paired)."""

    mean: dict
    reduction: dict
    resamples: int
    block_steps: int


@dataclass(frozen=True)
class Calibration:
    """Isotonic calibration of estimates x against outcomes y (Dimitriadis, Gneiting and Jordan, PNAS 2021).

    mse = S(x), mcb = S(x) - S(x_iso), dsc = S(mean y) - S(x_iso), unc = S(mean y), with S the mean
    squared error against y and x_iso the isotonic regression of y on x; mse = mcb - dsc + unc.
    The reliability curve is the step function x -> x_iso, one entry per constant piece: its range
    of estimates (low, high), their mean, the calibrated value and the number of items.
    """

    mse: float
    mcb: float
    dsc: float
    unc: float
    estimate_low: np.ndarray
    estimate_high: np.ndarray
    estimate_mean: np.ndarray
    calibrated: np.ndarray
    count: np.ndarray


def bootstrap_generator(seeds) -> np.random.Generator:
    """The generator of a bootstrap: fixed by the run's seed (a batch: its seeds), so intervals repeat."""
    entropy = [int(s) for s in seeds] + [BOOTSTRAP_STREAM]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))


def _circular_window_sums(values: np.ndarray, length: int) -> np.ndarray:
    """(series, n): the sum of each series over the `length` steps from every start, wrapping past the end."""
    wrapped = np.concatenate([values, values[:, : length - 1]], axis=1)
    return np.lib.stride_tricks.sliding_window_view(wrapped, length, axis=1).sum(axis=2)


def _segment_resample_sums(values, block, resamples, rng) -> np.ndarray:
    """(series, resamples): sums of `resamples` circular block resamples of one segment's n steps.

    A resample is ceil(n / block) blocks of `block` consecutive steps, each starting uniformly at
    0 .. n - 1 and wrapping past the last step to the first (Politis and Romano's circular blocks:
    every step is drawn equally often, so the resampled means centre on the mean), concatenated and
    cut to n steps (the last block keeps its first steps). The starts come as
    rng.integers(0, n, size=(resamples, blocks)), drawn in row chunks (the same numbers as one draw).
    """
    n = values.shape[1]
    blocks = -(-n // block)
    tail = n - (blocks - 1) * block
    whole, last = _circular_window_sums(values, block), _circular_window_sums(values, tail)
    chunk = max(1, _GATHER_BUDGET // (blocks * values.shape[0]))
    sums = np.empty((values.shape[0], resamples))
    for first in range(0, resamples, chunk):
        rows = min(chunk, resamples - first)
        starts = rng.integers(0, n, size=(rows, blocks))
        sums[:, first : first + rows] = whole[:, starts[:, :-1]].sum(axis=2) + last[:, starts[:, -1]]
    return sums


def block_bootstrap(
    series: dict,
    baseline: str = "baseline",
    seeds=(0,),
    block_steps: int = BOOTSTRAP_BLOCK_STEPS,
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = INTERVAL_LEVEL,
    segments=None,
) -> BootstrapIntervals:
    """Circular block bootstrap percentile intervals of each series' mean over steps, and of its
    reduction against `baseline` (the same resampled steps for every series: a paired interval).

    `series`: name -> per-step values, all of one length. `segments` (lengths adding up to it) marks
    independent stretches (a batch's seeds, one after the other): each is resampled by its own blocks,
    in order, and the resampled steps pooled. Blank intervals when a segment is shorter than
    BOOTSTRAP_MIN_BLOCKS blocks or a statistic is undefined (a baseline mean of 0, a name without a
    baseline).
    """
    names = list(series)
    values = np.array([np.asarray(series[n], dtype=np.float64) for n in names]).reshape(len(names), -1)
    total = values.shape[1]
    segments = [total] if segments is None else [int(s) for s in segments]
    if sum(segments) != total:
        raise ValueError(f"segments of {sum(segments)} steps for series of {total}")
    blank = {n: Interval() for n in names}
    if not names or min(segments, default=0) < BOOTSTRAP_MIN_BLOCKS * block_steps or not np.isfinite(values).all():
        return BootstrapIntervals(blank, dict(blank), resamples, block_steps)
    rng = bootstrap_generator(seeds)
    sums = np.zeros((len(names), resamples))
    first = 0
    for length in segments:
        sums += _segment_resample_sums(values[:, first : first + length], block_steps, resamples, rng)
        first += length
    means = sums / total
    tails = [(1.0 - level) / 2.0, (1.0 + level) / 2.0]
    mean = {n: Interval(*map(float, np.quantile(means[i], tails))) for i, n in enumerate(names)}
    reduction = dict(blank)
    if baseline in names:
        base = means[names.index(baseline)]
        if np.all(base > 0):
            for i, n in enumerate(names):
                reduction[n] = Interval(*map(float, np.quantile(100.0 * (1.0 - means[i] / base), tails)))
    return BootstrapIntervals(mean, reduction, resamples, block_steps)


# How the two-sided paired signed-rank test gets its p-value, by sample size n (zero differences
# counted) as scipy.stats.wilcoxon's default method="auto" does, so that the p-values are scipy's:
# the exact null distribution up to EXACT_MAX_N without ties or zero differences, an exact sign-flip
# enumeration up to SIGN_FLIP_MAX_N with them, else the normal approximation (tie-corrected, no
# continuity correction). Written here because importing scipy.stats costs every run ~0.8 s.
WILCOXON_EXACT_MAX_N = 50
WILCOXON_SIGN_FLIP_MAX_N = 13


def wilcoxon_p(errors, baseline_errors) -> float | None:
    """Two-sided p-value of the paired Wilcoxon signed-rank test of per-step `errors` against
    `baseline_errors` (as scipy.stats.wilcoxon with its defaults: zero differences dropped from the
    ranks); None where it is undefined (no steps, every difference zero, values not finite)."""
    a, b = np.asarray(errors, dtype=np.float64), np.asarray(baseline_errors, dtype=np.float64)
    if a.ndim != 1 or b.ndim != 1:
        raise ValueError(f"wilcoxon_p: one series of steps each, not arrays of shape {a.shape} and {b.shape}")
    if a.size == 0 or a.shape != b.shape or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return None
    d = a - b
    nonzero = d != 0
    if not nonzero.any():
        return None
    ranks, tie_sizes = _ranks_of_nonzero(d, nonzero)
    r_plus = float(np.sum((d > 0).astype(np.float64) * ranks))
    ties, zeros = bool(np.any(tie_sizes > 1)), not nonzero.all()
    if d.size <= WILCOXON_EXACT_MAX_N and not (ties or zeros):
        p = _exact_p(r_plus, d.size)
    elif d.size <= WILCOXON_SIGN_FLIP_MAX_N:
        p = _sign_flip_p(r_plus, np.where(nonzero, ranks, 0.0))
    else:
        p = _normal_p(r_plus, int(nonzero.sum()), tie_sizes)
    return p if math.isfinite(p) else None


def _ranks_of_nonzero(d, nonzero):
    """Average ranks (1 = smallest) of |d| among the nonzero differences (0 at the zeros), and the
    sizes of their groups of equal |d|."""
    magnitude = np.abs(d[nonzero])
    order = np.argsort(magnitude, kind="mergesort")
    sorted_magnitude = magnitude[order]
    starts = np.flatnonzero(np.r_[True, sorted_magnitude[1:] != sorted_magnitude[:-1]])
    tie_sizes = np.diff(np.r_[starts, magnitude.size])
    # a group of equal values from rank s + 1 to s + t shares their mean, s + (t + 1) / 2
    group_rank = starts + (tie_sizes + 1) / 2.0
    sorted_ranks = np.repeat(group_rank, tie_sizes)
    ranks_nonzero = np.empty(magnitude.size)
    ranks_nonzero[order] = sorted_ranks
    ranks = np.zeros(d.size)
    ranks[nonzero] = ranks_nonzero
    return ranks, tie_sizes


def _exact_p(r_plus: float, n: int) -> float:
    """From the exact null distribution of the sum of positive ranks 1..n (2**n equally likely sign
    patterns): each tail summed directly up to the mean, as 1 - the other tail past it."""
    pmf = _signed_rank_pmf(n)
    mean = n * (n + 1) / 4

    def cdf(k):
        return pmf[: k + 1].sum() if k <= mean else 1 - pmf[k + 1 :].sum()

    def sf(k):
        return pmf[k:].sum() if k <= mean else 1 - pmf[:k].sum()

    p = 2 * min(sf(math.floor(r_plus)), cdf(math.ceil(r_plus)))
    return float(min(max(p, 0.0), 1.0))


def _signed_rank_pmf(n: int) -> np.ndarray:
    """P(sum of positive ranks = k), k = 0 .. n(n+1)/2: rank j joins the sum or not with one half
    each (every value a multiple of 2**-n: exact in float64 for n <= 50)."""
    pmf = np.ones(1)
    for j in range(1, n + 1):
        grown = np.zeros(pmf.size + j)
        grown[: pmf.size] = pmf * 0.5
        grown[j:] += pmf * 0.5
        pmf = grown
    return pmf


def _sign_flip_p(r_plus: float, ranks) -> float:
    """Exact permutation p-value over all 2**n sign patterns of the differences (a zero stays out
    of the sum whatever its sign): twice the smaller tail's share, at most 1."""
    n = ranks.size
    patterns = (np.arange(1 << n)[:, None] >> np.arange(n)[None, :]) & 1
    null = patterns.astype(np.float64) @ ranks  # sums of multiples of 0.5: exact
    tail = min(np.count_nonzero(null <= r_plus), np.count_nonzero(null >= r_plus))
    return float(min(2 * (tail / (1 << n)), 1.0))


def _normal_p(r_plus: float, count: int, tie_sizes) -> float:
    """Normal approximation: z = (R+ - n(n+1)/4) / sqrt((n(n+1)(2n+1) - sum(t^3 - t)/2) / 24) over the
    n nonzero differences with t their tie group sizes; p = 2 Phi(-|z|)."""
    n = float(count)
    t = tie_sizes.astype(np.float64)
    se = math.sqrt((n * (n + 1.0) * (2.0 * n + 1.0) - float(np.sum(t**3 - t)) / 2) / 24)
    z = (r_plus - n * (n + 1.0) * 0.25) / se
    return 2 * _normal_cdf(-abs(z))


def _normal_cdf(x: float) -> float:
    """Phi(x) by erf near 0 and erfc in the tails (where 0.5 + 0.5 erf would lose the digits)."""
    y = x * _SQRT_HALF
    return (
        0.5 + 0.5 * math.erf(y) if abs(y) < _SQRT_HALF else (0.5 * math.erfc(-y) if y < 0 else 1 - 0.5 * math.erfc(y))
    )


_SQRT_HALF = math.sqrt(0.5)


def calibration(estimates, realized) -> Calibration | None:
    """The isotonic calibration of `estimates` against `realized` (one item each); None without items.

    Equal estimates are one point of the fit (their outcomes averaged, weighted by their count), so
    the calibrated value is a function of the estimate.
    """
    x, y = np.asarray(estimates, dtype=np.float64), np.asarray(realized, dtype=np.float64)
    if x.size == 0 or x.shape != y.shape or not (np.isfinite(x).all() and np.isfinite(y).all()):
        return None
    unique_x, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    mean_y = np.bincount(inverse, weights=y) / counts
    from scipy.optimize import isotonic_regression

    fit = isotonic_regression(mean_y, weights=counts.astype(np.float64), increasing=True)
    x_iso = fit.x[inverse]
    score = float(np.mean((x - y) ** 2))
    score_iso = float(np.mean((x_iso - y) ** 2))
    unc = float(np.mean((np.mean(y) - y) ** 2))
    starts, ends = fit.blocks[:-1], fit.blocks[1:]
    weighted_x = np.add.reduceat(unique_x * counts, starts)
    count = np.add.reduceat(counts, starts)
    # the identity and the constant mean are both increasing in the estimate, so the isotonic fit
    # scores no worse than either: mcb, dsc >= 0, and a difference a rounding error below 0 is 0
    # (it read as a negative "discrimination" of -1e-17 in a spreadsheet)
    return Calibration(
        mse=score,
        mcb=max(score - score_iso, 0.0),
        dsc=max(unc - score_iso, 0.0),
        unc=unc,
        estimate_low=unique_x[starts],
        estimate_high=unique_x[ends - 1],
        estimate_mean=weighted_x / count,
        calibrated=fit.x[starts],
        count=count.astype(np.int64),
    )
