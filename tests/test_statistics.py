"""statistics.py against independent references: a direct block-resampling loop, scipy's Wilcoxon test
on the same differences, a pool-adjacent-violators fit written here, and the MSE computed here."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from stats_kit import pava_reference, scipy_wilcoxon

from m3ed_eval.outputs.csv_format import fmt_float
from m3ed_eval.statistics import (
    BOOTSTRAP_STREAM,
    block_bootstrap,
    calibration,
    wilcoxon_p,
)


def _circular_block(values, start, block):
    """`block` consecutive steps from `start`, wrapping from the last step to the first."""
    return values[(start + np.arange(block)) % values.size]


def _direct_means(values, block, resamples, rng):
    """Each resample built by hand: circular blocks of consecutive steps concatenated, cut to n, averaged."""
    n = values.size
    blocks = -(-n // block)
    starts = rng.integers(0, n, size=(resamples, blocks))
    means = []
    for row in starts:
        steps = np.concatenate([_circular_block(values, s, block) for s in row])[:n]
        means.append(np.mean(steps))
    return np.array(means)


def _rng(seeds):
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([*seeds, BOOTSTRAP_STREAM])))


@pytest.mark.parametrize("n", [50, 57, 250])
def test_block_bootstrap_matches_a_direct_resampling_loop(n):
    gen = np.random.default_rng(n)
    base = gen.gamma(2.0, 0.05, n)
    learner = base * gen.uniform(0.6, 1.1, n)
    result = block_bootstrap({"baseline": base, "apg": learner}, seeds=(7,), resamples=300)
    # the loop: one generator, the starts drawn for all resamples at once, the same blocks for both
    rng = _rng((7,))
    blocks = -(-n // 10)
    starts = rng.integers(0, n, size=(300, blocks))
    by_hand = {}
    for name, values in (("baseline", base), ("apg", learner)):
        by_hand[name] = np.array(
            [np.mean(np.concatenate([_circular_block(values, s, 10) for s in row])[:n]) for row in starts]
        )
    for name in ("baseline", "apg"):
        low, high = np.quantile(by_hand[name], [0.025, 0.975])
        assert result.mean[name].low == pytest.approx(low, rel=1e-12)
        assert result.mean[name].high == pytest.approx(high, rel=1e-12)
    red = 100.0 * (1.0 - by_hand["apg"] / by_hand["baseline"])
    low, high = np.quantile(red, [0.025, 0.975])
    assert result.reduction["apg"].low == pytest.approx(low, rel=1e-10, abs=1e-10)
    assert result.reduction["apg"].high == pytest.approx(high, rel=1e-10, abs=1e-10)
    # the baseline against itself: a reduction of exactly 0 in every resample
    assert result.reduction["baseline"].low == pytest.approx(0.0, abs=1e-12)


def test_block_bootstrap_segments_resample_each_segment_with_its_own_blocks():
    gen = np.random.default_rng(3)
    parts = [gen.uniform(0, 1, 53), gen.uniform(0, 2, 71)]
    result = block_bootstrap({"baseline": np.concatenate(parts)}, seeds=(1, 2), resamples=200, segments=[53, 71])
    rng = _rng((1, 2))
    sums = np.zeros(200)
    for part in parts:  # segment after segment, each with its own starts from the one generator
        sums += _direct_means(part, 10, 200, rng) * part.size
    low, high = np.quantile(sums / 124, [0.025, 0.975])
    assert result.mean["baseline"].low == pytest.approx(low, rel=1e-12)
    assert result.mean["baseline"].high == pytest.approx(high, rel=1e-12)


@pytest.mark.parametrize("n", [0, 1, 9, 10, 20, 49])
def test_block_bootstrap_of_fewer_steps_than_five_blocks_is_blank(n):
    result = block_bootstrap({"baseline": np.arange(n) + 1.0, "apg": np.ones(n) / 2})
    for intervals in (result.mean, result.reduction):
        assert all(iv.low is None and iv.high is None for iv in intervals.values())


def test_block_bootstrap_of_a_segment_under_five_blocks_is_blank():
    gen = np.random.default_rng(8)
    result = block_bootstrap({"baseline": gen.uniform(0, 1, 120)}, segments=[80, 40])
    assert result.mean["baseline"].low is None


def test_block_bootstrap_draws_every_step_equally_often():
    # circular blocks: over all n starts each step is in exactly `block` windows, so the mean of the
    # resampled means converges on the series' mean (closed form), even for a steep trend, where
    # blocks that stop at the last step draw the first and last steps less often
    values = np.linspace(1.0, 0.0, 55) ** 3
    rng = _rng((0,))
    means = _direct_means(values, 10, 20000, rng)
    # 20,000 resamples: the Monte Carlo error of their mean is below 1e-3 of the series' spread
    assert np.mean(means) == pytest.approx(values.mean(), abs=2e-3)
    result = block_bootstrap({"baseline": values}, seeds=(0,))
    assert result.mean["baseline"].low < values.mean() < result.mean["baseline"].high


def test_block_bootstrap_is_the_same_twice_and_changes_with_the_seed():
    gen = np.random.default_rng(5)
    series = {"baseline": gen.uniform(0, 1, 120), "apg": gen.uniform(0, 1, 120)}
    assert block_bootstrap(series, seeds=(4,)) == block_bootstrap(series, seeds=(4,))
    assert block_bootstrap(series, seeds=(4,)).mean != block_bootstrap(series, seeds=(5,)).mean


def test_block_bootstrap_zero_baseline_gives_a_blank_reduction():
    result = block_bootstrap({"baseline": np.zeros(60), "apg": np.ones(60)})
    assert result.reduction["apg"] == result.reduction["baseline"]
    assert result.reduction["apg"].low is None
    assert result.mean["apg"].low == 1.0 and result.mean["apg"].high == 1.0


@pytest.mark.parametrize("n", [6, 40, 400])
def test_wilcoxon_p_is_scipys_on_the_same_differences(n):
    gen = np.random.default_rng(n)
    base = gen.uniform(0, 1, n)
    learner = base + gen.normal(-0.05, 0.2, n)
    expected = scipy_wilcoxon(learner - base).pvalue  # the one-sample form on the differences
    assert wilcoxon_p(learner, base) == pytest.approx(expected, rel=1e-12)


# The branches of scipy's method="auto", each by the differences that reach it: sizes around its
# bounds (13 and 50 differences), with ties and zero differences (small integer steps) or without.
WILCOXON_CASES = {
    "exact, distinct": (st.integers(1, 50), False),
    "sign flips, ties or zeros": (st.integers(1, 13), True),
    "normal, ties or zeros": (st.integers(14, 60), True),
    "normal, distinct": (st.integers(51, 120), False),
}


@pytest.mark.parametrize("case", WILCOXON_CASES)
@settings(max_examples=20, deadline=None)  # scipy takes ~0.17 s a sign-flip case
@given(data=st.data())
def test_wilcoxon_p_equals_scipys_and_writes_the_same_cell_in_every_branch(case, data):
    sizes, tied = WILCOXON_CASES[case]
    n = data.draw(sizes)
    seed = data.draw(st.integers(0, 2**32 - 1))
    gen = np.random.default_rng(seed)
    base = gen.uniform(0, 1, n)
    if tied:  # steps of 1/8 (exact in binary): equal magnitudes and zeros are common
        diff = gen.integers(-3, 4, n) / 8.0
    else:
        diff = gen.normal(data.draw(st.floats(-0.5, 0.5)), 0.2, n)
    learner = base + diff
    if not (learner - base != 0).any():
        assert wilcoxon_p(learner, base) is None
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = float(scipy_wilcoxon(learner, base).pvalue)
    got = wilcoxon_p(learner, base)
    assert got == pytest.approx(expected, rel=1e-12, abs=1e-300)
    assert fmt_float(got) == fmt_float(expected)  # the summary.csv cell


def test_wilcoxon_p_undefined_cases_are_blank():
    x = np.linspace(0, 1, 20)
    assert wilcoxon_p(x, x) is None  # every difference zero
    assert wilcoxon_p([], []) is None
    assert wilcoxon_p([np.nan, 1.0], [0.0, 0.0]) is None
    with pytest.raises(ValueError, match="one series of steps each"):
        wilcoxon_p(np.ones((3, 2)), np.zeros((3, 2)))  # not pooled into one test


@pytest.mark.parametrize("seed", range(4))
def test_isotonic_fit_matches_pool_adjacent_violators(seed):
    gen = np.random.default_rng(seed)
    x = np.round(gen.uniform(0, 1, 60), 1)  # many ties among the estimates
    y = np.clip(x + gen.normal(0, 0.3, 60), 0, None)
    cal = calibration(x, y)
    ux = np.unique(x)
    counts = np.array([np.sum(x == v) for v in ux])
    ymeans = np.array([np.mean(y[x == v]) for v in ux])
    reference = pava_reference(ymeans, counts)
    pieces = zip(cal.estimate_low, cal.estimate_high, cal.calibrated)
    fitted = np.concatenate([[c] * int(np.sum((ux >= lo) & (ux <= hi))) for lo, hi, c in pieces])
    np.testing.assert_allclose(fitted, reference, rtol=0, atol=1e-12)
    assert int(cal.count.sum()) == 60
    x_iso = reference[np.searchsorted(ux, x)]
    assert cal.mcb == pytest.approx(np.mean((x - y) ** 2) - np.mean((x_iso - y) ** 2), abs=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_decomposition_adds_up_to_the_mean_squared_error(seed):
    gen = np.random.default_rng(seed)
    x = gen.uniform(0, 2, 500)
    y = 0.5 * x + gen.gamma(1.0, 0.2, 500)
    cal = calibration(x, y)
    mse = np.mean((x - y) ** 2)
    assert cal.mse == pytest.approx(mse, rel=1e-12)
    assert cal.mcb - cal.dsc + cal.unc == pytest.approx(mse, abs=1e-12)
    assert cal.unc == pytest.approx(np.var(y), abs=1e-12)
    assert cal.mcb >= -1e-12 and cal.dsc >= -1e-12  # the isotonic fit beats x itself and the constant


def test_perfectly_calibrated_estimate_has_no_miscalibration():
    levels = np.array([0.1, 0.3, 0.35, 0.8])
    x = np.repeat(levels, 4)
    y = x + np.tile([-0.05, 0.05, -0.02, 0.02], 4)  # E[y | x] = x for each level, exactly
    cal = calibration(x, y)
    assert abs(cal.mcb) < 1e-12
    assert cal.dsc == pytest.approx(cal.unc - np.mean((x - y) ** 2), abs=1e-12)
    np.testing.assert_allclose(cal.calibrated, levels, atol=1e-12)


def test_an_offset_removes_miscalibration_but_adds_no_discrimination():
    gen = np.random.default_rng(9)
    x = gen.uniform(0, 1, 300)
    y = x + gen.normal(0, 0.1, 300)
    off, on = calibration(x + 0.3, y), calibration(x, y)
    assert off.mcb > on.mcb + 0.05
    assert off.dsc == pytest.approx(on.dsc, abs=1e-12)  # a shift of x leaves its ranking, and the fit


def test_calibration_without_items_is_none():
    assert calibration([], []) is None


def test_constant_outcomes_discriminate_exactly_zero_never_a_rounding_error_below():
    # every outcome equal: unc and the fit's score are both 0 in exact arithmetic, and both a rounding
    # error in floating point, where their difference can fall below 0 (scipy's fit, computed here
    # the way the module computes it, shows that it does for these draws)
    from scipy.optimize import isotonic_regression

    gen = np.random.default_rng(0)
    raw_below_zero = 0
    for _ in range(20):
        x, y = gen.uniform(0, 1, 11), np.full(11, 0.1)
        fit = isotonic_regression(np.full(11, 0.1), weights=np.ones(11), increasing=True)
        unc, score_iso = np.mean((np.mean(y) - y) ** 2), np.mean((fit.x - y) ** 2)
        raw_below_zero += unc - score_iso < 0
        cal = calibration(x, y)
        assert cal.dsc >= 0.0 and cal.mcb >= 0.0 and cal.dsc == pytest.approx(0.0, abs=1e-30)
    assert raw_below_zero > 0  # the case exists: without the floor, dsc would be negative here
