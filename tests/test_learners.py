"""Learners against a hand-written reference of the update rules, convergence and regret growth."""
import math

import numpy as np
import pytest

from m3ed_eval.errors import InputError
from m3ed_eval.learners import HindsightLearner, make_learner, regret


def _ref_bin(x, bins, beta):
    return min(int(math.floor(x * bins / beta)), bins - 1)


class RefApg:
    """The paper's rule written out per cell with plain Python floats."""

    def __init__(self, bins, beta, horizon, ogd_lr=None):
        self.bins, self.beta, self.lr = bins, beta, ogd_lr
        self.delta = [[0.0] * bins for _ in range(horizon)]
        self.alpha = [[0.0] * bins for _ in range(horizon)]

    def predict(self, r, s):
        out = []
        for x in r:
            x = min(max(x, 0.0), self.beta)
            out.append(x + self.delta[s][_ref_bin(x, self.bins, self.beta)])
        return out

    def update(self, r, r_star, s):
        groups = {}
        for x, y in zip(r, r_star):
            x = min(max(x, 0.0), self.beta)
            y = min(max(y, 0.0), self.beta)
            i = _ref_bin(x, self.bins, self.beta)
            groups.setdefault(i, []).append((x + self.delta[s][i], y))
        for i, pairs in groups.items():
            n = len(pairs)
            diff = sum(e for e, _ in pairs) / n - sum(y for _, y in pairs) / n
            d = (diff > 0) - (diff < 0)
            if self.lr is not None:
                self.delta[s][i] -= self.lr * d / 2
                continue
            a, a2 = self.alpha[s][i], self.alpha[s][i] + n
            self.delta[s][i] = math.sqrt(a / a2) * self.delta[s][i] - self.beta * d / (4 * math.sqrt(a2))
            self.alpha[s][i] = a2


@pytest.mark.parametrize("name", ["apg", "ogd"])
@pytest.mark.parametrize("bins,beta,horizon", [(10, 1.0, 1), (7, 2.5, 3), (100, 1.0, 1)])
def test_offset_learners_match_hand_written_reference(name, bins, beta, horizon):
    rng = np.random.default_rng(bins * 31 + horizon)
    learner = make_learner(name, bins=bins, beta=beta, horizon=horizon, ogd_lr=0.07)
    ref = RefApg(bins, beta, horizon, ogd_lr=0.07 if name == "ogd" else None)
    for t in range(60):
        k = int(rng.integers(1, 40))
        r = rng.uniform(-0.2 * beta, 1.3 * beta, k)  # out-of-range values exercise the clip
        r[: k // 5] = beta  # exactly beta falls in the last bin
        r_star = r + rng.normal(-0.1 * beta, 0.2 * beta, k)
        s = t % horizon
        np.testing.assert_allclose(learner.predict(r, s), ref.predict(r.tolist(), s), rtol=0, atol=1e-12)
        learner.update(r, r_star, s)
        ref.update(r.tolist(), r_star.tolist(), s)
        np.testing.assert_allclose(learner.delta, np.array(ref.delta), rtol=0, atol=1e-12)
    assert np.any(learner.delta != 0)


def test_apg_error_falls_when_realized_is_expected_minus_a_constant_per_bin():
    bins, beta = 10, 1.0
    rng = np.random.default_rng(5)
    c = rng.uniform(0.0, 0.3, bins)
    learner = make_learner("apg", bins=bins, beta=beta)
    errors = []
    for _ in range(400):
        r = rng.uniform(0.3, 1.0, 64)
        r_star = r - c[np.minimum((r * bins / beta).astype(int), bins - 1)]
        errors.append(np.mean(np.abs(learner.predict(r) - r_star)))
        learner.update(r, r_star)
    errors = np.array(errors)
    assert errors[-20:].mean() < 0.25 * errors[:5].mean()
    assert errors[-20:].mean() < errors[100:120].mean()
    np.testing.assert_allclose(learner.delta[0, 3:], -c[3:], atol=0.02)


def test_baseline_is_the_clipped_expected_gain():
    b = make_learner("baseline", beta=2.0)
    r = np.array([-1.0, 0.5, 3.0])
    np.testing.assert_array_equal(b.predict(r), [0.0, 0.5, 2.0])
    b.update(r, r - 1)
    np.testing.assert_array_equal(b.predict(r), [0.0, 0.5, 2.0])


def test_hindsight_offsets_are_the_brute_force_best_fixed_offsets():
    rng = np.random.default_rng(9)
    bins, beta = 4, 1.0
    h = HindsightLearner(bins, beta)
    rs, stars = [], []
    for _ in range(30):
        r = rng.uniform(0, 1, 9)
        r_star = np.clip(r + rng.normal(0.1, 0.3, 9), 0, 1)
        h.update(r, r_star)
        rs.append(r), stars.append(r_star)
    r, r_star = np.concatenate(rs), np.concatenate(stars)
    cell = np.minimum((r * bins).astype(int), bins - 1)
    grid = np.linspace(-1, 1, 4001)
    best_total = 0.0
    for i in range(bins):
        res = (r_star - r)[cell == i]
        losses = np.abs(grid[:, None] - res[None, :]).sum(axis=1)
        best_total += losses.min()
        # the median is a minimiser; any brute-force grid value does no better
        assert np.sum(np.abs(h.offsets()[0, i] - res)) <= losses.min() + 1e-9
    assert h.total_loss() <= best_total + 1e-9
    assert h.total_loss() >= best_total - 2 * 1e-3 * r.size  # grid step bounds the gap
    assert h.n_rays == r.size
    assert h.view_errors().shape == (30,)


def _run_sequence(kind, T_max, rays, checkpoints, seed=0):
    """Regret of apg and baseline against hindsight at each checkpoint T (scans)."""
    bins, beta = 5, 1.0
    rng = np.random.default_rng(seed)
    apg = make_learner("apg", bins=bins, beta=beta)
    hind = HindsightLearner(bins, beta)
    target = rng.uniform(0.2, 0.4, bins)  # per-bin point the adversary plays around
    loss_apg = loss_base = 0.0
    out = {}
    for t in range(1, T_max + 1):
        r = (rng.integers(0, bins, rays) + 0.5) / bins
        est = apg.predict(r)
        cell = np.minimum((r * bins).astype(int), bins - 1)
        if kind == "adversarial":
            # an adaptive adversary: the realized gain lands on the far side of the estimate
            r_star = np.where(est < target[cell], target[cell] + 0.3, target[cell] - 0.2)
        else:
            r_star = np.clip(r - 0.15 + rng.normal(0, 0.1, rays), 0, beta)
        loss_apg += np.abs(est - r_star).sum()
        loss_base += np.abs(r - r_star).sum()
        apg.update(r, r_star)
        hind.update(r, r_star)
        if t in checkpoints:
            out[t] = (regret(loss_apg, hind), regret(loss_base, hind))
    return out


def _slope(ts, values):
    return np.polyfit(np.log(ts), np.log(values), 1)[0]


@pytest.mark.parametrize("kind", ["adversarial", "stochastic"])
def test_apg_regret_grows_sublinearly_and_baseline_linearly(kind):
    ts = np.unique(np.logspace(2, 4, 7).astype(int))
    out = _run_sequence(kind, int(ts[-1]), rays=8, checkpoints=set(ts.tolist()))
    apg = np.array([out[t][0] for t in ts])
    base = np.array([out[t][1] for t in ts])
    assert np.all(apg > 0) and np.all(base > 0)
    apg_slope, base_slope = _slope(ts, apg), _slope(ts, base)
    assert apg_slope < 0.8, apg_slope
    # baseline never learns: its regret is linear in T (per-scan regret does not shrink); the
    # adaptive adversary's split settles while apg converges, which bends the early part.
    assert base_slope > 0.8, base_slope
    upper = ts >= 1000
    assert _slope(ts[upper], base[upper]) > 0.85
    assert apg[-1] / ts[-1] < 0.25 * apg[0] / ts[0]


def test_bad_parameters_name_the_option():
    with pytest.raises(InputError, match="--bins"):
        make_learner("apg", bins=0)
    with pytest.raises(InputError, match="--beta"):
        make_learner("apg", beta=0.0)
    with pytest.raises(InputError, match="--beta"):
        make_learner("apg", beta=-1.0)
    with pytest.raises(InputError, match="--horizon"):
        make_learner("apg", horizon=0)
    with pytest.raises(InputError, match="--ogd-lr"):
        make_learner("ogd", ogd_lr=0.0)
    with pytest.raises(InputError, match="--learners"):
        make_learner("oracle")


# -- hindsight with bounded memory: against a brute-force in-memory reference -------------------


def _hindsight_reference(calls, bins, beta, horizon):
    """Offsets (np.median per cell of r* - r), ℓ* and per-step view errors from all rays at once."""
    cells, res, steps = [], [], []
    for n_call, (r, r_star, s, step) in enumerate(calls):
        r, r_star = np.clip(r, 0, beta), np.clip(r_star, 0, beta)
        cells.append(s * bins + np.minimum(np.floor(r * bins / beta).astype(int), bins - 1))
        res.append(r_star - r)
        steps.append(np.full(r.size, n_call if step is None else step))
    cells, res, steps = np.concatenate(cells), np.concatenate(res), np.concatenate(steps)
    offsets = np.zeros(horizon * bins)
    counts = np.bincount(cells, minlength=horizon * bins)
    for c in np.nonzero(counts)[0]:
        offsets[c] = np.median(res[cells == c])
    signed = offsets[cells] - res
    uniq, inverse = np.unique(steps, return_inverse=True)
    views = np.abs(np.bincount(inverse, weights=signed, minlength=uniq.size))
    return offsets.reshape(horizon, bins), float(np.sum(np.abs(signed))), views, counts


def _awkward_gains(rng, k, bins, beta, skip_bin):
    """Gains on cell edges, histogram edges, 0, beta, out of range and in between; never in skip_bin."""
    pick = rng.integers(0, 5, k)
    r = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [rng.integers(0, bins + 1, k) * beta / bins,  # cell edges, beta included
         rng.integers(0, 65, k) * beta / 64,  # edges of the residual histogram
         rng.choice([0.0, beta, -0.3 * beta, 1.4 * beta], k),
         rng.integers(0, 4, k) * beta / 3],  # few distinct values: ties
        rng.uniform(0, beta, k),
    )
    in_skip = np.minimum(np.floor(np.clip(r, 0, beta) * bins / beta), bins - 1) == skip_bin
    r[in_skip] = (skip_bin + 1.5) * beta / bins if skip_bin + 1 < bins else 0.0
    return r


def _awkward_sequence(seed, bins, beta, horizon, n_calls, max_rays):
    rng = np.random.default_rng(seed)
    calls = []
    for t in range(n_calls):
        k = int(rng.integers(0, max_rays + 1))
        r = _awkward_gains(rng, k, bins, beta, skip_bin=bins // 2)
        r_star = np.where(rng.random(k) < 0.5, _awkward_gains(rng, k, bins, beta, skip_bin=-1),
                          r + rng.normal(0, 0.2 * beta, k))
        s = int(rng.integers(0, horizon))
        step = None if seed % 2 else int(rng.integers(0, n_calls // 3 + 1))  # repeated, unordered steps
        calls.append((r, r_star, s, step))
    return calls


def _assert_matches_reference(h, calls, bins, beta, horizon):
    offsets, l_star, views, counts = _hindsight_reference(calls, bins, beta, horizon)
    np.testing.assert_array_equal(h.offsets(), offsets)
    # the summation order is numpy's over the whole array, so the bits are the same
    assert h.total_loss() == l_star
    np.testing.assert_array_equal(h.view_errors(), views)
    assert h.n_rays == counts.sum()
    return counts


@pytest.mark.parametrize("seed,bins,beta,horizon", [(0, 6, 1.0, 1), (1, 12, 2.5, 3), (2, 1, 1.0, 2), (3, 100, 0.7, 1)])
def test_bounded_hindsight_equals_brute_force_reference(seed, bins, beta, horizon, tmp_path):
    calls = _awkward_sequence(seed, bins, beta, horizon, n_calls=40, max_rays=300)
    h = HindsightLearner(bins, beta, horizon, spill_dir=str(tmp_path), chunk_rays=1024)
    checkpoint = len(calls) // 2
    for i, (r, r_star, s, step) in enumerate(calls):
        h.update(r, r_star, s, step=step)
        if i + 1 == checkpoint:  # answers mid-sequence, then more rays appended to the same file
            _assert_matches_reference(h, calls[:checkpoint], bins, beta, horizon)
    counts = _assert_matches_reference(h, calls, bins, beta, horizon)
    seen = counts[counts > 0]
    if bins > 1:
        assert np.any(counts == 0) and np.any(seen % 2 == 0) and np.any(seen % 2 == 1)
    np.testing.assert_array_equal(h.ray_losses().sum(), np.sum(h.ray_losses()))


def test_bounded_hindsight_narrows_large_median_bins_exactly():
    # one cell holding 300k rays: the median bin holds far more rays than are ever read back
    rng = np.random.default_rng(4)
    bins, beta = 2, 1.0
    calls = [(rng.uniform(0, 0.5, 30000), rng.uniform(0, 1, 30000) ** 3, 0, None) for _ in range(10)]
    h = HindsightLearner(bins, beta, chunk_rays=1 << 16)
    for r, r_star, s, step in calls:
        h.update(r, r_star, s, step=step)
    _assert_matches_reference(h, calls, bins, beta, 1)


def test_bounded_hindsight_narrowing_to_the_last_float(monkeypatch):
    # nothing read back until a bin holds one value: every median comes from sub-histograms,
    # including residuals one subnormal apart, where narrowing cannot split any further
    import m3ed_eval.learners as learners_module

    monkeypatch.setattr(learners_module, "_COLLECT_MAX", 0)
    tiny = np.nextafter(0.0, 1.0)
    rng = np.random.default_rng(11)
    calls = []
    for t in range(12):
        k = 50
        r = np.where(rng.random(k) < 0.5, 0.0, rng.uniform(0, 1, k))
        r_star = np.where(r == 0.0, rng.choice([0.0, tiny, 2 * tiny, 3 * tiny], k), rng.uniform(0, 1, k))
        calls.append((r, r_star, 0, t % 4))
    h = HindsightLearner(3, 1.0, chunk_rays=1024)
    for r, r_star, s, step in calls:
        h.update(r, r_star, s, step=step)
    _assert_matches_reference(h, calls, 3, 1.0, 1)


def test_bounded_hindsight_empty_and_zero_ray_updates():
    h = HindsightLearner(4, 1.0, horizon=2)
    assert h.total_loss() == 0.0 and h.view_errors().size == 0
    np.testing.assert_array_equal(h.offsets(), np.zeros((2, 4)))
    h.update(np.zeros(0), np.zeros(0), 1)  # a call without rays is no view
    h.update(np.array([0.2, 0.9]), np.array([0.5, 0.1]), 1)
    np.testing.assert_allclose(h.offsets()[1], [0.5 - 0.2, 0.0, 0.0, 0.1 - 0.9])
    assert h.total_loss() == 0.0
    assert h.view_errors().shape == (1,)
    with pytest.raises(ValueError):
        h.update(np.array([np.nan]), np.array([0.5]))


def test_bounded_hindsight_close_keeps_answers_and_deletes_the_file():
    rng = np.random.default_rng(2)
    h = HindsightLearner(5, 1.0)
    for _ in range(5):
        h.update(rng.uniform(0, 1, 100), rng.uniform(0, 1, 100))
    spill = h._file
    before = (h.offsets(), h.total_loss(), h.view_errors())
    h.close()
    assert spill.closed
    np.testing.assert_array_equal(h.offsets(), before[0])
    assert h.total_loss() == before[1]
    np.testing.assert_array_equal(h.view_errors(), before[2])
    with pytest.raises(ValueError, match="closed"):
        h.update(np.array([0.1]), np.array([0.2]))
    # without close, garbage collection deletes the file
    g = HindsightLearner(5, 1.0)
    g.update(np.array([0.1]), np.array([0.2]))
    spill = g._file
    del g
    import gc

    gc.collect()
    assert spill.closed


def _traced_peak_bytes(n_rays, rays_per_call=4096):
    import tracemalloc

    rng = np.random.default_rng(0)
    tracemalloc.start()
    h = HindsightLearner(100, 1.0, chunk_rays=1 << 16)
    for step in range(n_rays // rays_per_call):
        r = rng.uniform(0, 1, rays_per_call)
        h.update(r, np.clip(r + rng.normal(0, 0.2, rays_per_call), 0, 1), step=step)
    h.total_loss(), h.view_errors(), h.offsets()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    h.close()
    return peak


def test_bounded_hindsight_memory_does_not_grow_with_the_rays():
    _traced_peak_bytes(1 << 14)  # compile the kernels outside the measurement
    small = _traced_peak_bytes(200_000)
    large = _traced_peak_bytes(2_000_000)  # 32 MB of records if they were kept in memory
    assert large - small < 2 * 2**20, (small, large)
    assert large < 8 * 2**20, large
