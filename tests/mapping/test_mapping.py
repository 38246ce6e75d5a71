"""OccupancyMap against a pure-Python reference map, brute-force gains and hand-made edge cases.

The reference walks rays with its own textbook 3-D DDA written from docs/method.md ("The map": OctoMap's insertPointCloud semantics).
"""

import importlib
import math
import pkgutil

import numpy as np
import pytest
import thread_kit
from fuzz_kit import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numba.core.registry import CPUDispatcher

import m3ed_eval.mapping
from m3ed_eval.errors import InputError
from m3ed_eval.mapping import OccupancyMap

F32 = np.float32


# ---------------------------------------------------------------------------- reference map
def lodds(p):
    return F32(math.log(p / (1 - p)))


def prob(L):
    return 1.0 - 1.0 / (1.0 + math.exp(float(L)))


def ent(p):
    if p <= 0 or p >= 1:
        return 0.0
    return -(p * math.log2(p) + (1 - p) * math.log2(1 - p))


def ref_key(c, res):
    return math.floor(float(c) * (1.0 / res))


def ref_traverse(o, e, res):
    """Free voxels of the segment o -> e (float32 triples): origin voxel on, end voxel off."""
    start = tuple(ref_key(c, res) for c in o)
    stop = tuple(ref_key(c, res) for c in e)
    if start == stop:
        return []
    diff = [F32(e[a] - o[a]) for a in range(3)]
    sq = F32(F32(diff[0] * diff[0]) + F32(diff[1] * diff[1]))
    sq = F32(sq + F32(diff[2] * diff[2]))
    length = F32(math.sqrt(float(sq)))
    unit = [F32(diff[a] / length) for a in range(3)]
    cell = list(start)
    step, t_next, t_inc = [0] * 3, [math.inf] * 3, [math.inf] * 3
    for a in range(3):
        if unit[a] != 0:
            step[a] = 1 if unit[a] > 0 else -1
            face = (cell[a] + 0.5) * res + float(F32(step[a] * res / 2))
            t_next[a] = (face - float(o[a])) / float(unit[a])
            t_inc[a] = res / abs(float(unit[a]))
    out = [tuple(cell)]
    while True:
        if t_next[0] < t_next[1]:
            a = 0 if t_next[0] < t_next[2] else 2
        else:
            a = 1 if t_next[1] < t_next[2] else 2
        cell[a] += step[a]
        t_next[a] += t_inc[a]
        if tuple(cell) == stop or min(t_next) > float(length):
            return out
        out.append(tuple(cell))


def ref_end_at_range(o, p, max_range):
    """o + float32-normalised (p - o) * max_range, float32 throughout."""
    diff = [F32(p[a] - o[a]) for a in range(3)]
    sq = F32(F32(diff[0] * diff[0]) + F32(diff[1] * diff[1]))
    n = F32(math.sqrt(float(F32(sq + F32(diff[2] * diff[2])))))
    return tuple(F32(o[a] + F32(F32(diff[a] / n) * F32(max_range))) for a in range(3))


class RefMap:
    """Dict of voxel index -> float32 log-odds, integrating scans as docs/method.md ("The map") describes."""

    def __init__(self, res, max_range, min_range=0.0, p_hit=0.7, p_miss=0.4, cmin=0.12, cmax=0.97):
        self.res, self.max_range, self.min_range = res, max_range, min_range
        self.hit, self.miss = lodds(p_hit), lodds(p_miss)
        self.lo, self.hi = lodds(cmin), lodds(cmax)
        self.cells = {}

    def scan_updates(self, origins, points):
        occupied, free = set(), set()
        for o64, p64 in zip(origins, points):
            o = tuple(F32(v) for v in o64)
            p = tuple(F32(v) for v in p64)
            if not all(math.isfinite(v) for v in o + p):
                continue
            d = [F32(p[a] - o[a]) for a in range(3)]
            rng = math.sqrt(float(F32(F32(F32(d[0] * d[0]) + F32(d[1] * d[1])) + F32(d[2] * d[2]))))
            if rng <= self.min_range:
                continue
            if rng <= self.max_range:
                free.update(ref_traverse(o, p, self.res))
                occupied.add(tuple(ref_key(c, self.res) for c in p))
            else:
                free.update(ref_traverse(o, ref_end_at_range(o, p, self.max_range), self.res))
        return occupied, free - occupied

    def integrate(self, origins, points):
        occupied, free = self.scan_updates(origins, points)
        for cells, delta in ((occupied, self.hit), (free, self.miss)):
            for c in cells:
                v = F32(self.cells.get(c, F32(0)) + delta)
                self.cells[c] = min(max(v, self.lo), self.hi)
        return occupied | free


def assert_same_as_ref(m, ref):
    idx, _ = m.known_voxels()
    ours = {tuple(int(v) for v in k) for k in idx}
    assert ours == set(ref.cells)
    if ref.cells:
        keys = np.array(sorted(ref.cells), dtype=np.float64)
        expected = np.array([ref.cells[tuple(int(v) for v in k)] for k in keys], dtype=F32)
        np.testing.assert_array_equal(m.log_odds((keys + 0.5) * ref.res), expected)


# ---------------------------------------------------------------------------- walk and updates
coord = st.floats(-3.0, 3.0, allow_nan=False, width=32)


@st.composite
def small_scans(draw):
    n_scans = draw(st.integers(1, 3))
    scans = []
    for _ in range(n_scans):
        n = draw(st.integers(0, 12))
        per_ray = draw(st.booleans())
        o = np.array([draw(coord) for _ in range(3)])
        origins = (
            np.array([[draw(coord) for _ in range(3)] for _ in range(n)]).reshape(n, 3)
            if per_ray
            else np.broadcast_to(o, (n, 3))
        )
        points = np.array([[draw(st.floats(-6.0, 6.0, allow_nan=False)) for _ in range(3)] for _ in range(n)]).reshape(
            n, 3
        )
        scans.append((o if not per_ray else origins, origins.reshape(n, 3), points))
    return scans


@settings(max_examples=examples(60), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    scans=small_scans(),
    res=st.sampled_from([0.1, 0.2, 0.25, 0.3]),
    min_range=st.sampled_from([0.0, 0.4]),
    max_range=st.sampled_from([2.5, 4.0, 20.0]),
)
def test_equals_reference_map_voxel_for_voxel(scans, res, min_range, max_range):
    m = OccupancyMap(resolution=res, max_range=max_range, min_range=min_range)
    ref = RefMap(res, max_range, min_range)
    for given_origin, origins, points in scans:
        m.integrate(given_origin, points)
        ref.integrate(origins, points)
    assert_same_as_ref(m, ref)


def test_reference_agrees_on_many_rays_and_clamps():
    rng = np.random.default_rng(7)
    m = OccupancyMap(resolution=0.2, max_range=3.0)
    ref = RefMap(0.2, 3.0)
    for _s in range(7):  # repeated scans of the same area reach both clamping bounds
        o = rng.uniform(-0.3, 0.3, 3)
        pts = o + rng.normal(size=(300, 3)) * 1.5
        pts[:20] = [1.01, 0.53, -0.27]
        st_ = m.integrate(o, pts)
        touched = ref.integrate(np.broadcast_to(o, pts.shape), pts)
        assert st_.voxels_updated == len(touched)
    assert_same_as_ref(m, ref)
    vals = np.array(list(ref.cells.values()))
    assert vals.min() == lodds(0.12) and vals.max() == lodds(0.97)


def test_beyond_max_range_is_free_only_and_endpoint_is_occupied():
    m = OccupancyMap(resolution=0.5, max_range=4.0)
    m.integrate([0.1, 0.1, 0.1], [[3.1, 0.1, 0.1], [0.1, 9.6, 0.1]])
    # the return at 3 m: cells x = 0..5 free, x = 6 occupied
    p = m.probability([[x * 0.5 + 0.25, 0.25, 0.25] for x in range(8)])
    np.testing.assert_allclose(p[:6], 0.4, atol=1e-6)
    np.testing.assert_allclose(p[6], 0.7, atol=1e-6)
    assert p[7] == 0.5
    # the 9.5 m return: free up to 4.1 m (voxel 8 holds the end), nothing occupied
    p = m.probability([[0.25, y * 0.5 + 0.25, 0.25] for y in range(1, 12)])
    np.testing.assert_allclose(p[:7], 0.4, atol=1e-6)
    assert (p[8:] == 0.5).all()
    assert m.stats()["occupied"] == 1


def test_occupied_wins_over_free_within_a_scan():
    m = OccupancyMap(resolution=0.2, max_range=10.0)
    # the second ray passes through the first ray's end voxel
    st_ = m.integrate([0.05, 0.05, 0.05], [[1.05, 0.05, 0.05], [3.05, 0.05, 0.05]])
    assert m.probability([[1.1, 0.1, 0.1]])[0] == pytest.approx(0.7, abs=1e-6)
    assert m.probability([[0.5, 0.1, 0.1]])[0] == pytest.approx(0.4, abs=1e-6)  # once only
    assert st_.voxels_updated == 16 and st_.voxels_occupied == 2


def test_no_return_free_option():
    dirs = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [np.nan, 0, 1]])
    off = OccupancyMap(resolution=0.25, max_range=2.0)
    st_off = off.integrate([0.1, 0.1, 0.1], np.zeros((0, 3)), no_return_dirs=dirs)
    assert off.stats()["known"] == 0 and st_off.rays_used == 0
    on = OccupancyMap(resolution=0.25, max_range=2.0, no_return_free=True)
    st_on = on.integrate([0.1, 0.1, 0.1], np.zeros((0, 3)), no_return_dirs=dirs)
    assert st_on.no_return_rays == 1 and st_on.skipped == 2
    # free from z = 0.1 up to the voxel holding z = 2.1 (excluded): voxels 0..7
    assert on.stats() == {**on.stats(), "known": 8, "occupied": 0}
    ref = RefMap(0.25, 2.0)
    ref.integrate([[0.1, 0.1, 0.1]], [[0.1, 0.1, 100.0]])
    assert_same_as_ref(on, ref)


# ---------------------------------------------------------------------------- bad input
def test_bad_rays_are_skipped_and_counted_map_stays_correct():
    o = np.array([0.3, -0.2, 0.1])
    good = np.array([[2.0, 1.0, 0.5], [-1.5, 0.4, 0.2], [30.0, 0.0, 0.0]])
    bad = np.array([[np.nan, 0, 0], [np.inf, 1, 1], [1, -np.inf, 2], o, o + 1e-9])
    m = OccupancyMap(resolution=0.2, max_range=10.0, min_range=0.5)
    pts = np.concatenate([good[:1], bad, good[1:], [o + [0.3, 0, 0]]])
    st_ = m.integrate(o, pts)
    assert st_.hits == 2 and st_.beyond_max_range == 1
    assert st_.skipped_nonfinite == 3 and st_.skipped_min_range == 3 and st_.skipped == 6
    ref = RefMap(0.2, 10.0, 0.5)
    ref.integrate(np.broadcast_to(o, good.shape), good)
    assert_same_as_ref(m, ref)
    # NaN / inf origins per ray
    origins = np.broadcast_to(o, (3, 3)).copy()
    origins[0, 1] = np.nan
    origins[2, 0] = -np.inf
    st2 = m.integrate(origins, good)
    assert st2.skipped_nonfinite == 2 and st2.rays_used == 1
    ref.integrate(origins[1:2], good[1:2])
    assert_same_as_ref(m, ref)


def test_empty_scans_and_zero_length_rays_leave_map_unchanged():
    m = OccupancyMap(resolution=0.2, max_range=10.0)
    m.integrate([0, 0, 0], [[1.0, 1.0, 1.0]])
    before = m.recount()
    st_ = m.integrate([0, 0, 0], np.zeros((0, 3)))
    assert st_.rays == 0 and st_.voxels_updated == 0
    st_ = m.integrate([0.5, 0.5, 0.5], [[0.5, 0.5, 0.5]] * 4)  # points at the origin
    assert st_.skipped_min_range == 4 and st_.voxels_updated == 0
    st_ = m.integrate([np.nan, 0, 0], [[1.0, 2.0, 3.0]])
    assert st_.skipped_nonfinite == 1
    assert m.recount() == before and m.stats()["known"] == before["known"]


def test_bad_shapes_and_parameters_raise_input_error():
    m = OccupancyMap()
    with pytest.raises(InputError):
        m.integrate([0, 0], [[1, 2, 3]])
    with pytest.raises(InputError):
        m.integrate(np.zeros((2, 3)), np.ones((3, 3)))
    with pytest.raises(InputError):
        m.probability(np.ones((4, 2)))
    with pytest.raises(InputError):
        OccupancyMap(resolution=0)
    with pytest.raises(InputError):
        OccupancyMap(max_range=5, min_range=6)
    with pytest.raises(InputError):
        OccupancyMap(clamp_min=0.6)


def test_out_of_key_range_is_skipped():
    m = OccupancyMap(resolution=0.2, max_range=1e9)
    st_ = m.integrate([0, 0, 0], [[3.0e6, 0, 0], [1.0, 0.0, 0.0]])
    assert st_.skipped_out_of_bounds == 1 and st_.hits == 1


# ---------------------------------------------------------------------------- gains
def brute_expected_gain(L_list, hit, miss, lo, hi):
    """Enumerate every occupancy configuration of the ray's voxels (independent voxels)."""

    def after(L, d):
        return min(max(F32(F32(L) + d), lo), hi)

    o = [prob(L) for L in L_list]
    h = [ent(p) for p in o]
    total = 0.0
    n = len(o)
    for mask in range(1 << n):
        pr = 1.0
        for i in range(n):
            pr *= o[i] if mask >> i & 1 else 1 - o[i]
        first = next((i for i in range(n) if mask >> i & 1), n)
        g = sum(h[i] - ent(prob(after(L_list[i], miss))) for i in range(first))
        if first < n:
            g += h[first] - ent(prob(after(L_list[first], hit)))
        total += pr * g
    return total


def test_expected_gain_matches_enumeration_on_random_rays():
    rng = np.random.default_rng(3)
    m = OccupancyMap(resolution=0.25, max_range=1.9)
    origins = rng.uniform(-2, 2, (12, 3))
    dirs = rng.normal(size=(12, 3))
    probe = m.probe_rays(origins, dirs)
    # give every voxel of every ray a random state (some stay unknown)
    for j in range(12):
        vox = probe.voxel_indices(j)
        keep = rng.uniform(size=len(vox)) < 0.8
        m.set_log_odds((vox[keep] + 0.5) * 0.25, rng.uniform(-2.0, 3.4, keep.sum()))
    gains = m.expected_gain(origins, dirs)
    counts = m.ray_voxel_counts(origins, dirs)
    for j in range(12):
        o32 = tuple(F32(v) for v in origins[j])
        e = ref_end_at_range(o32, tuple(F32(v) for v in origins[j] + dirs[j]), 1.9)
        cells = ref_traverse(o32, e, 0.25) + [tuple(ref_key(c, 0.25) for c in e)]
        assert [tuple(v) for v in probe.voxel_indices(j)] == cells
        assert counts[j] == len(cells) and 8 <= len(cells) <= 16
        L = m.log_odds((np.array(cells) + 0.5) * 0.25)
        expect = brute_expected_gain(list(L), m._hit, m._miss, m._lo, m._hi)
        assert gains[j] == pytest.approx(expect, rel=1e-9, abs=1e-12)


def brute_formula_gains(L_list, known_list):
    """The other expected-gain formulas of one ray from its voxels' log-odds and known flags, in
    the words of docs/method.md: unknown voxels count as p = 0.5, H = 1 bit."""
    o = [prob(L) if k else 0.5 for L, k in zip(L_list, known_list)]
    h = [ent(p) for p in o]
    n = len(o)
    reach = [math.prod(1.0 - o[i] for i in range(k)) for k in range(n)]
    stop = next((k for k in range(n) if o[k] > 0.5), n - 1)  # the first voxel with p > 0.5 (or the last)
    return {
        "visible-entropy": sum(reach[k] * h[k] for k in range(n)),
        "unknown": float(sum(1 for k in range(stop + 1) if not known_list[k])),
        "average-entropy": sum(h[: stop + 1]) / (stop + 1) * (stop + 1),
    }


def random_formula_map(seed, n_rays=40, res=0.25, max_range=2.4):
    """A small map whose rays' voxels hold random states (some unknown, some occupied), the rays, and
    each ray's reference voxel list from the test's own walker."""
    rng = np.random.default_rng(seed)
    m = OccupancyMap(resolution=res, max_range=max_range)
    origins = rng.uniform(-2, 2, (n_rays, 3))
    dirs = rng.normal(size=(n_rays, 3))
    probe = m.probe_rays(origins, dirs)
    for j in range(n_rays):
        vox = probe.voxel_indices(j)
        keep = rng.uniform(size=len(vox)) < 0.7
        high = 3.4 if j % 3 else -0.1  # every third ray free or unknown all along
        m.set_log_odds((vox[keep] + 0.5) * res, rng.uniform(-2.0, high, keep.sum()))
    cells = []
    for j in range(n_rays):
        o32 = tuple(F32(v) for v in origins[j])
        e = ref_end_at_range(o32, tuple(F32(v) for v in origins[j] + dirs[j]), max_range)
        cells.append(ref_traverse(o32, e, res) + [tuple(ref_key(c, res) for c in e)])
    return m, origins, dirs, cells


@pytest.mark.parametrize("seed", [5, 6])
def test_each_expected_gain_formula_matches_a_per_ray_reference(seed):
    from m3ed_eval.formulas import FORMULAS

    res = 0.25
    m, origins, dirs, cells = random_formula_map(seed, res=res)
    gains = m.expected_gains(origins, dirs)
    assert list(gains) == list(FORMULAS)
    counts = m.ray_voxel_counts(origins, dirs)
    seen_stop = seen_open = 0
    for j, ray_cells in enumerate(cells):
        centres = (np.array(ray_cells) + 0.5) * res
        L, known = m.log_odds(centres), m.is_known(centres)
        assert counts[j] == len(ray_cells)
        expect = brute_formula_gains(list(L), list(known))
        for formula, value in expect.items():
            assert gains[formula][j] == pytest.approx(value, rel=1e-9, abs=1e-9), (formula, j)
        occupied = [prob(v) > 0.5 and k for v, k in zip(L, known)]
        seen_stop += any(occupied[:-1])
        seen_open += not any(occupied)
    assert seen_stop > 5 and seen_open > 0  # rays stopped by an occupied voxel and rays that are not


def test_expected_gain_formulas_closed_forms_on_a_straight_ray():
    res, R = 0.2, 2.0
    m = OccupancyMap(resolution=res, max_range=R)
    o = np.array([0.1, 0.1, 0.1])
    d = np.array([[1.0, 0.0, 0.0]])
    n = 11  # x = 0.1 .. 2.1: voxels 0..10
    g = m.expected_gains(o, d)
    # all unknown: every voxel 1 bit, reached with probability 2^-k
    assert g["unknown"][0] == n and g["average-entropy"][0] == pytest.approx(n, rel=1e-12)
    assert g["visible-entropy"][0] == pytest.approx(sum(0.5**k for k in range(n)), rel=1e-12)
    # a wall at voxel 3 (p = 0.97), free before it (p = 0.12), unknown behind it
    cells = (np.arange(n)[:, None] * [1, 0, 0] + 0.5) * res
    m.set_log_odds(cells[:3], lodds(0.12))
    m.set_log_odds(cells[3:4], lodds(0.97))
    g = m.expected_gains(o, d)
    p_lo, p_hi = prob(lodds(0.12)), prob(lodds(0.97))
    assert g["unknown"][0] == 0.0  # the unknown voxels lie behind the wall
    assert g["average-entropy"][0] == pytest.approx(3 * ent(p_lo) + ent(p_hi), rel=1e-12)
    reach_wall = (1 - p_lo) ** 3
    behind = sum(0.5**k for k in range(n - 4))
    visible = sum((1 - p_lo) ** k * ent(p_lo) for k in range(3)) + reach_wall * (ent(p_hi) + (1 - p_hi) * behind)
    assert g["visible-entropy"][0] == pytest.approx(visible, rel=1e-12)


def test_fused_formulas_equal_each_formula_alone_and_fsmi_is_unchanged(monkeypatch):
    import m3ed_eval.mapping.occupancy as occupancy
    from m3ed_eval.formulas import FORMULAS

    m, origins, dirs, _ = random_formula_map(7, n_rays=301, max_range=3.0)
    alone_fsmi = m.probe_rays(origins, dirs)
    for min_rays in (10**9, 16):  # serial and parallel kernels
        monkeypatch.setattr(occupancy, "PARALLEL_MIN_GAIN_RAYS", min_rays)
        fused = m.probe_rays(origins, dirs, FORMULAS)
        assert list(fused.expected_gains) == list(FORMULAS)
        assert fused.expected_gains["fsmi"] is fused.expected_gain
        np.testing.assert_array_equal(fused.expected_gain, alone_fsmi.expected_gain)
        np.testing.assert_array_equal(fused.voxel_counts, alone_fsmi.voxel_counts)
        np.testing.assert_array_equal(fused.offsets, alone_fsmi.offsets)
        np.testing.assert_array_equal(fused.h_before, alone_fsmi.h_before)
        for formula in FORMULAS[1:]:
            alone = m.probe_rays(origins, dirs, (formula,))
            assert list(alone.expected_gains) == ["fsmi", formula]
            np.testing.assert_array_equal(alone.expected_gains[formula], fused.expected_gains[formula])
            np.testing.assert_array_equal(
                m.expected_gains(origins, dirs, (formula,))[formula], alone.expected_gains[formula]
            )
        bad = np.array([[0, 0, 0], [np.nan, 1, 0]])
        for formula, values in m.expected_gains(origins[:2], bad).items():
            assert values.tolist() == [0.0, 0.0], formula
    with pytest.raises(ValueError, match="unknown expected-gain formula"):
        m.probe_rays(origins, dirs, ("rear-side",))


def test_expected_gain_special_cases():
    res, R = 0.2, 2.0
    m = OccupancyMap(resolution=res, max_range=R)
    o = np.array([0.1, 0.1, 0.1])
    d = np.array([[1.0, 0.0, 0.0]])
    n = int(m.ray_voxel_counts(o, d)[0])
    assert n == 11  # x = 0.1 .. 2.1: voxels 0..10
    hit, miss, lo, hi = lodds(0.7), lodds(0.4), lodds(0.12), lodds(0.97)
    dm = 1 - ent(prob(miss))
    dh = 1 - ent(prob(hit))
    # all unknown: P_k = 2^-k
    closed = sum(0.5**k * ((k - 1) * dm + dh) for k in range(1, n + 1)) + 0.5**n * n * dm
    assert m.expected_gain(o, d)[0] == pytest.approx(closed, rel=1e-12)
    # a fully free ray at the lower clamp: misses change nothing, only a hit would
    cells = (np.arange(n)[:, None] * [1, 0, 0] + 0.5) * res
    m.set_log_odds(cells, lo)
    p_lo = prob(lo)
    h_gain = ent(p_lo) - ent(prob(min(max(F32(lo + hit), lo), hi)))
    assert m.expected_gain(o, d)[0] == pytest.approx((1 - (1 - p_lo) ** n) * h_gain, rel=1e-9)
    # a wall at the upper clamp at voxel 3, free (lower clamp) before it, unknown after
    m2 = OccupancyMap(resolution=res, max_range=R)
    m2.set_log_odds(cells[:3], lo)
    m2.set_log_odds(cells[3:4], hi)
    p_hi = prob(hi)
    before_wall = sum((1 - p_lo) ** k * p_lo * h_gain for k in range(3))
    reach_wall = (1 - p_lo) ** 3
    wall_hit = ent(p_hi) - ent(prob(hi))  # = 0, clamped
    behind = n - 4
    wall_miss = ent(p_hi) - ent(prob(F32(hi + miss)))
    tail = sum(0.5**k * ((k - 1) * dm + dh) for k in range(1, behind + 1)) + 0.5**behind * behind * dm
    expect = before_wall + reach_wall * (p_hi * wall_hit + (1 - p_hi) * (wall_miss + tail))
    assert m2.expected_gain(o, d)[0] == pytest.approx(expect, rel=1e-9)


def test_probe_matches_expected_gain_and_realized_gain_is_entropy_change():
    rng = np.random.default_rng(11)
    res, R = 0.2, 4.0
    m = OccupancyMap(resolution=res, max_range=R)
    ref = RefMap(res, R)
    o = np.array([0.07, -0.13, 0.4])
    for _ in range(2):
        pts = o + rng.normal(size=(400, 3)) * 2.0
        m.integrate(o, pts)
        ref.integrate(np.broadcast_to(o, pts.shape), pts)
    dirs = rng.normal(size=(40, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    probe = m.probe_rays(o, dirs)
    np.testing.assert_array_equal(probe.expected_gain, m.expected_gain(o, dirs))
    np.testing.assert_array_equal(probe.voxel_counts, m.ray_voxel_counts(o, dirs))
    cells = [probe.voxel_indices(j) for j in range(40)]
    centers = [(c + 0.5) * res for c in cells]

    def known_h(points):
        return np.array([ent(prob(v)) if k else 1.0 for v, k in zip(m.log_odds(points), m.is_known(points))])

    h_before = [known_h(c) for c in centers]
    pts = o + rng.normal(size=(500, 3)) * 2.5
    occ, free = ref.scan_updates(np.broadcast_to(o, pts.shape), pts)
    touched_centers = (np.array(sorted(occ | free), dtype=np.float64) + 0.5) * res
    was_known = m.is_known(touched_centers)
    h_touched_before = np.array([ent(prob(v)) for v in m.log_odds(touched_centers)])
    stats_before = m.stats()
    ref.integrate(np.broadcast_to(o, pts.shape), pts)
    st_ = m.integrate(o, pts)
    assert st_.voxels_updated == len(touched_centers)
    realized = probe.realized_gain(m)
    for j in range(40):
        assert realized[j] == pytest.approx(np.sum(h_before[j] - known_h(centers[j])), abs=1e-9)
    assert np.any(realized > 0.01)
    # the map's total changes by the updated voxels' H(after) minus H(before) of those that
    # were known already (newly known voxels enter the total, unknown ones are not in it)
    h_touched_after = np.array([ent(prob(v)) for v in m.log_odds(touched_centers)])
    delta = m.stats()["entropy_bits"] - stats_before["entropy_bits"]
    # the map keeps its total in units of 2^-32 bit: at most one unit of rounding a voxel
    assert delta == pytest.approx(
        h_touched_after.sum() - h_touched_before[was_known].sum(), abs=len(touched_centers) * 2.0**-32 + 1e-9
    )
    assert m.stats()["known"] - stats_before["known"] == np.count_nonzero(~was_known)
    idx_now, p_now = m.known_voxels()
    h_now = {tuple(k): ent(p) for k, p in zip(idx_now, p_now)}
    full = m.recount()
    assert full["entropy_bits"] == pytest.approx(sum(h_now.values()), rel=1e-12)
    assert m.stats()["entropy_bits"] == pytest.approx(full["entropy_bits"], rel=1e-9)
    assert {k: m.stats()[k] for k in ("known", "occupied", "free")} == {
        k: full[k] for k in ("known", "occupied", "free")
    }


def test_gain_rays_with_bad_directions_are_zero():
    m = OccupancyMap(resolution=0.2, max_range=3.0)
    dirs = np.array([[0, 0, 0], [np.nan, 1, 0], [0, 0, 5.0]])
    g = m.expected_gain([0, 0, 0.05], dirs)
    c = m.ray_voxel_counts([0, 0, 0.05], dirs)
    assert g[0] == 0 and g[1] == 0 and g[2] > 0
    assert c[0] == 0 and c[1] == 0 and c[2] == 16  # 0.05 .. 3.05 m: voxels 0..15


# ---------------------------------------------------------------------------- storage
def test_growth_over_a_long_drive_and_memory_follows_volume():
    def drive(length_m, seed=0):
        rng = np.random.default_rng(seed)
        m = OccupancyMap(resolution=0.5, max_range=6.0, initial_blocks=16)
        ref = RefMap(0.5, 6.0)
        xs = np.arange(0.0, length_m, 25.0)
        for x in xs:
            o = np.array([x, 0.3 * math.sin(x / 200.0) * 100.0, 1.5])
            pts = o + rng.normal(size=(40, 3)) * [4.0, 4.0, 1.0]
            m.integrate(o, pts)
            if length_m <= 2000:
                ref.integrate(np.broadcast_to(o, pts.shape), pts)
        return m, ref

    short, ref = drive(2000.0)
    assert_same_as_ref(short, ref)  # correct across many rehashes
    long, _ = drive(4000.0)
    s1, s2 = short.stats(), long.stats()
    assert short.n_blocks > 16 * 8 and long.n_blocks > short.n_blocks
    assert 1.7 < long.n_blocks / short.n_blocks < 2.3
    assert 1.7 < s2["known"] / s1["known"] < 2.3
    # bytes: at most ~4x the block payload (pool and table grow by doubling) plus buffers
    per_block = 512 * (4 + 1) + 64 + 8 + 8
    for m, s in ((short, s1), (long, s2)):
        assert s["bytes"] < 4 * per_block * m.n_blocks + 16 * 2**20


def test_ply_export_is_readable(tmp_path):
    rng = np.random.default_rng(5)
    m = OccupancyMap(resolution=0.2, max_range=8.0)
    o = np.zeros(3)
    for _ in range(3):
        m.integrate(o, rng.normal(size=(200, 3)) * 3)
    path = tmp_path / "map.ply"
    n = m.export_ply(path)
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    assert f"element vertex {n}" in header
    props = [h.split()[-1] for h in header if h.startswith("property")]
    assert props == ["x", "y", "z", "probability"]
    assert all(h.split()[1] == "float" for h in header if h.startswith("property"))
    body = np.frombuffer(raw[end:], dtype="<f4").reshape(-1, 4)
    assert len(body) == n == m.stats()["occupied"] > 0
    centers, probs = m.occupied_voxels()
    np.testing.assert_allclose(body[:, :3], centers, atol=1e-5)
    np.testing.assert_allclose(body[:, 3], m.probability(body[:, :3]), atol=1e-6)
    assert (body[:, 3] > 0.5).all()
    # a stricter threshold keeps only the surer voxels
    assert m.export_ply(tmp_path / "sure.ply", min_probability=0.8) == np.sum(probs > 0.8)


def test_parallel_walk_gives_the_serial_map(monkeypatch):
    """Big scans are walked by the threads with a serial finish; the map must not change.

    The third map gets walk grids of only 12 cells (8^3 blocks), so most rays leave the
    grid and are finished by the serial walk: the hand-over path.
    """
    import m3ed_eval.mapping.occupancy as occupancy
    import m3ed_eval.mapping.pool as pool

    rng = np.random.default_rng(21)
    scans = []
    for s in range(3):
        o = np.array([0.9 * s, 0.2, 1.1])
        scans.append((o, o + rng.normal(size=(6000, 3)) * [6.0, 6.0, 1.0]))
    maps = []
    # serial; parallel (deferring rays at the frontier); parallel with tiny thread grids
    for min_rays, grid_cells in ((10**9, None), (1024, None), (1024, 12)):
        monkeypatch.setattr(occupancy, "PARALLEL_MIN_RAYS", min_rays)
        monkeypatch.setattr(pool, "GRID_MAX_CELLS", grid_cells or pool.GRID_MAX_CELLS)
        m = OccupancyMap(resolution=0.2, max_range=8.0, initial_blocks=16)
        for o, pts in scans[:1] if grid_cells else scans:
            m.integrate(o, pts)
        maps.append(m)
    assert maps[1].last_deferred_rays > 0
    assert maps[2].last_deferred_rays > 5000
    one = OccupancyMap(resolution=0.2, max_range=8.0)
    monkeypatch.undo()  # full-size grid again
    monkeypatch.setattr(occupancy, "PARALLEL_MIN_RAYS", 10**9)
    one.integrate(*scans[0])
    keys = ("known", "occupied", "entropy_bits")
    assert [one.stats()[k] for k in keys] == [maps[2].stats()[k] for k in keys]
    (ia, pa), (ib, pb) = maps[0].known_voxels(), maps[1].known_voxels()
    oa, ob = np.lexsort(ia.T), np.lexsort(ib.T)
    np.testing.assert_array_equal(ia[oa], ib[ob])
    np.testing.assert_array_equal(pa[oa], pb[ob])
    sa, sb = maps[0].stats(), maps[1].stats()
    # integer totals: the entropy is the same to the last bit, not merely close
    assert sa["known"] == sb["known"] and sa["occupied"] == sb["occupied"]
    assert sa["entropy_bits"] == sb["entropy_bits"]
    ref = RefMap(0.2, 8.0)
    for o, pts in scans:
        ref.integrate(np.broadcast_to(o, pts.shape), pts)
    assert_same_as_ref(maps[1], ref)


def test_parallel_gain_rays_equal_serial(monkeypatch):
    import m3ed_eval.mapping.occupancy as occupancy

    rng = np.random.default_rng(8)
    m = OccupancyMap(resolution=0.2, max_range=6.0)
    m.integrate([0.1, 0.2, 0.3], rng.normal(size=(3000, 3)) * 3)
    origins = rng.uniform(-1, 1, (301, 3))
    dirs = rng.normal(size=(301, 3))
    probes = []
    for min_rays in (10**9, 16):
        monkeypatch.setattr(occupancy, "PARALLEL_MIN_GAIN_RAYS", min_rays)
        probes.append(m.probe_rays(origins, dirs))
        np.testing.assert_array_equal(m.expected_gain(origins, dirs), probes[-1].expected_gain)
    m.integrate([0.0, 0.0, 0.0], rng.normal(size=(3000, 3)) * 4)
    a, b = probes
    np.testing.assert_array_equal(a.expected_gain, b.expected_gain)
    np.testing.assert_array_equal(a.voxel_counts, b.voxel_counts)
    np.testing.assert_array_equal(a.realized_gain(m), b.realized_gain(m))
    for j in (0, 150, 151, 300):
        np.testing.assert_array_equal(a.voxel_indices(j), b.voxel_indices(j))


def test_set_log_odds_clamps_like_octomaps_set_node_value():
    m = OccupancyMap(resolution=0.5, max_range=5.0)
    pts = np.array([[0.25, 0.25, 0.25], [1.25, 0.25, 0.25], [2.25, 0.25, 0.25]])
    m.set_log_odds(pts, np.array([5.0, -9.0, 0.5]))
    lo, hi = np.float32(lodds(0.12)), np.float32(lodds(0.97))
    np.testing.assert_array_equal(m.log_odds(pts), np.array([hi, lo, np.float32(0.5)], dtype=np.float32))
    # a hit on a voxel at the upper clamp stays there, as in OctoMap (no value above it can exist)
    m.integrate(np.array([0.25, 0.25, 3.0]), pts[:1])
    assert m.log_odds(pts[:1])[0] == hi


def test_export_ply_never_writes_through_a_symbolic_link(tmp_path):
    m = OccupancyMap(resolution=0.2, max_range=10.0)
    m.integrate(np.zeros(3), np.array([[3.0, 0.0, 0.0]]))
    target = tmp_path / "elsewhere.txt"
    target.write_text("keep me")
    link = tmp_path / "map_none.ply"
    link.symlink_to(target)
    with pytest.raises(InputError, match="map_none.ply"):
        m.export_ply(link)
    assert target.read_text() == "keep me"
    plain = tmp_path / "map.ply"
    assert m.export_ply(plain) == 1 and plain.read_bytes().startswith(b"ply\n")


# ---------------------------------------------------------------------------- threads
# The map step gives bit-identical state and gains whatever NUMBA_NUM_THREADS is (1, 2, 4, 16).
#
# Each thread count runs in its own interpreter (NUMBA_NUM_THREADS is read when numba is imported); the
# child prints digests of the map's block arrays in slot order, the running totals and every
# per-ray gain, and the parent compares them across thread counts.


CHILD = r"""
import json, sys
from m3ed_eval import kernel_threads
import numpy as np
from m3ed_eval.mapping import OccupancyMap

rng = np.random.default_rng(4)
m = OccupancyMap(resolution=0.2, max_range=12.0, initial_blocks=16)
out = {"threads": kernel_threads.kernel_threads(), "steps": []}
for s in range(3):
    origin = np.array([1.3 * s, 0.4 * s, 1.5])
    # enough rays and gain rays for every parallel path (walk, updates, gains)
    points = origin + rng.normal(size=(30000, 3)) * [8.0, 8.0, 1.5]
    dirs = rng.normal(size=(700, 3))
    probe = m.probe_rays(origin, dirs)
    stats = m.integrate(origin, points)
    realized = m.realized_gain(probe)
    # (stats' bytes are left out: each worker has its own walk grid)
    totals = {k: v for k, v in m.stats().items() if k != "bytes"}
    out["steps"].append({"integrate": stats.as_dict(), "stats": totals,
                         "gains": digest(probe.expected_gain, probe.voxel_counts, realized),
                         "deferred": m.last_deferred_rays})
p = m._pool
n = p.n_blocks
out["blocks"] = digest(p.block_keys[:n], p.log_odds[:n], p.known[:n])
json.dump(out, sys.stdout)
"""


def run_child(threads):
    return thread_kit.run_child(CHILD, threads)


# 16 threads on this 2-core machine: one chunk per worker, oversubscribed but still exact
@pytest.mark.parametrize("threads", [2, 4, 16])
def test_map_state_and_gains_do_not_depend_on_thread_count(threads):
    one = run_child(1)
    many = run_child(threads)
    assert one["threads"] == 1 and many["threads"] == threads
    # the walk hands rays over at the frontier in every scan: that path is covered too
    assert all(step["deferred"] > 0 for step in one["steps"])
    assert many["steps"] == one["steps"]
    assert many["blocks"] == one["blocks"]


def test_every_kernel_releases_the_gil_and_is_cached():
    """So that reading and decoding the next scan and the noise passes overlap (issue 10)."""
    kernels = {}
    for info in pkgutil.walk_packages(m3ed_eval.__path__, "m3ed_eval."):
        module = importlib.import_module(info.name)
        for name, obj in vars(module).items():
            if isinstance(obj, CPUDispatcher) and obj.py_func.__module__ == module.__name__:
                kernels[f"{info.name}.{name}"] = obj
    assert len(kernels) > 60 and any(k.startswith("m3ed_eval.datasets.ouster.") for k in kernels)
    assert [k for k, d in kernels.items() if not d.targetoptions.get("nogil")] == []
    assert [k for k, d in kernels.items() if type(d._cache).__name__ != "FunctionCache"] == []
