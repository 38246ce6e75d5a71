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
