"""Dry runs of the integration (prepare_scan, counterfactual_gain, integrate_prepared) against the truth
they stand for: a deep copy of the map, integrate() of the same scan on it, and its realized_gain.

Every comparison is bit for bit (np.array_equal), on maps, gains and the block pool's arrays in slot order.
"""

import copy

import numpy as np
import pytest
import thread_kit

import m3ed_eval.mapping.occupancy as occupancy
import m3ed_eval.mapping.pool as pool
from m3ed_eval.datasets.synth import Trajectory, build_scene
from m3ed_eval.errors import MapBudgetExceeded
from m3ed_eval.mapping import OccupancyMap
from m3ed_eval.mapping.dryrun import TouchPool


def map_state(m: OccupancyMap) -> dict:
    """Copies of everything integrate writes: the pool's arrays (slot order, table, bookkeeping),
    the running totals, the scan counter and the key frame."""
    p = m._pool
    state = {name: getattr(p, name).copy() for name, _ in p.PER_BLOCK}
    state.update(table_keys=p.table_keys.copy(), table_vals=p.table_vals.copy(), counters=p.counters.copy())
    state.update(totals=m._totals.copy(), scan_id=np.array(m._scan_id), offset=np.array(m._offset))
    return state


def assert_same_state(a: dict, b: dict):
    assert a.keys() == b.keys()
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def check_dry_run(m: OccupancyMap, scan: dict, probe, touch=None):
    """Prepare (unless given) and dry-run `scan` on m, compare with a copy that integrates it, then
    integrate_prepared on m: both maps must end alike. Returns (r* of the dry run, the touch)."""
    before = map_state(m)
    touch = touch or m.prepare_scan(**scan)
    dry = m.counterfactual_gain(probe, touch)
    assert_same_state(map_state(m), before)  # neither writes the map
    truth_map = copy.deepcopy(m)
    truth_stats = truth_map.integrate(**scan)
    truth = probe.realized_gain(truth_map)
    assert np.array_equal(dry, truth)
    assert touch.n_voxels == truth_stats.voxels_updated
    stats = m.integrate_prepared(touch)
    assert stats == truth_stats
    assert_same_state(map_state(m), map_state(truth_map))
    assert np.array_equal(probe.realized_gain(m), truth)
    return dry, touch


def sensor_dirs(n, rng):
    d = rng.normal(size=(n, 3)) * [1.0, 1.0, 0.25]
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def random_scan(rng, origin, n, kind):
    """A scan of n returns around origin; kind adds no-return rays, per-ray origins (deskew) and
    hostile rows (NaN, inf, out of the key range, zero length, within min_range)."""
    dirs = sensor_dirs(n, rng)
    ranges = rng.uniform(0.5, 9.0, n)  # some beyond the map's 8 m max range
    deskew = "deskew" in kind
    origins = origin + (rng.normal(size=(n, 3)) * 0.05 if deskew else 0.0)
    points = origins + dirs * ranges[:, None]
    if "hostile" in kind:
        rows = rng.choice(n, 40, replace=False)
        points[rows[:8], 0] = np.nan
        points[rows[8:14], 1] = np.inf
        points[rows[14:20]] = 1e9  # beyond max range: cut to it
        points[rows[20:26]] = origins[rows[20:26]] if deskew else origin  # zero length
        points[rows[26:40]] = (origins[rows[26:40]] if deskew else origin) + dirs[rows[26:40]] * 0.05
        if deskew:
            origins[rows[:3]] = np.nan
            origins[rows[36:40], 2] = -np.inf
            origins[rows[14:17]] = 1e9  # outside the key range (the returns ride along)
            points[rows[14:17]] = 1e9 + dirs[rows[14:17]] * 2.0
    scan = {"origins": origins if deskew else origin, "points": points}
    if "no_return" in kind:
        k = n // 4
        scan["no_return_dirs"] = sensor_dirs(k, rng)
        if deskew:
            scan["no_return_origins"] = origin + rng.normal(size=(k, 3)) * 0.05
        if "hostile" in kind:
            scan["no_return_dirs"][:3] = [[np.nan, 0, 0], [0, 0, 0], [1e30, 1e30, 1e30]]
    return scan


KINDS = ["returns", "no_return", "deskew", "deskew_no_return", "hostile", "hostile_deskew_no_return"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("n", [700, 6000])  # 6000: the threads' walk and updates (PARALLEL_MIN_RAYS)
def test_dry_run_is_integrating_a_copy(kind, n):
    rng = np.random.default_rng(KINDS.index(kind) * 10_000 + n)
    no_return_free = "no_return" in kind
    m = OccupancyMap(resolution=0.2, max_range=8.0, min_range=0.1, no_return_free=no_return_free, initial_blocks=16)
    m.integrate(**random_scan(rng, np.array([0.1, 0.2, 1.0]), n, kind))
    for s in range(1, 4):
        origin = np.array([0.7 * s, 0.3 * s, 1.0])
        scan = random_scan(rng, origin, n, kind)
        # 300 gain rays: the threads' record kernel (PARALLEL_MIN_GAIN_RAYS)
        probe = m.probe_rays(origin, sensor_dirs(300, rng))
        dry, touch = check_dry_run(m, scan, probe)
        assert np.count_nonzero(dry) > 100  # the scan changes the probed rays: the comparison has teeth
        assert touch.nbytes == sum(a.nbytes for a in touch.arrays)
    if "hostile" in kind:
        stats = m.integrate_prepared(m.prepare_scan(**scan))
        assert stats.skipped_nonfinite >= 14 and stats.skipped_min_range >= 16
        assert stats.skipped_out_of_bounds >= (3 if "deskew" in kind else 0)


def test_touch_prepared_early_is_exact_after_the_map_grew():
    """Touches made on the first map are used after later scans created the blocks they hold."""
    rng = np.random.default_rng(3)
    m = OccupancyMap(resolution=0.2, max_range=8.0, initial_blocks=16)
    origins = [np.array([1.5 * s, 0.2 * s, 1.0]) for s in range(5)]
    scans = [random_scan(rng, o, 5000, "returns") for o in origins]
    m.integrate(**scans[0])
    touches = [m.prepare_scan(**scan) for scan in scans]
    blocks_then = m.n_blocks
    for s in range(1, 5):
        for later in range(s, 5):
            probe = m.probe_rays(origins[later], sensor_dirs(300, rng))
            truth_map = copy.deepcopy(m)
            truth_map.integrate(**scans[later])
            assert np.array_equal(m.counterfactual_gain(probe, touches[later]), probe.realized_gain(truth_map))
        if s < 4:
            m.integrate(**scans[s])
    assert m.n_blocks > blocks_then
    # the last touch, prepared before the map grew, integrates into the same slots as integrate
    check_dry_run(m, scans[4], m.probe_rays(origins[4], sensor_dirs(64, rng)), touch=touches[4])


@pytest.mark.parametrize("grid_cells", [12, 200])
def test_rays_leaving_the_walk_grid_keep_integrates_block_order(monkeypatch, grid_cells):
    """Walk grids cut to a few cells: most rays leave the grid and are finished serially, in the dry
    run and in integrate alike, and every pool starts small so that each kernel grows it."""
    monkeypatch.setattr(pool, "GRID_MAX_CELLS", grid_cells)
    monkeypatch.setattr(occupancy, "PARALLEL_MIN_RAYS", 1024)
    rng = np.random.default_rng(grid_cells)
    m = OccupancyMap(resolution=0.2, max_range=8.0, initial_blocks=16)
    m.integrate(**random_scan(rng, np.array([0.0, 0.0, 1.0]), 3000, "returns"))
    for s in range(1, 4):
        m._touch_pool = TouchPool(16)
        origin = np.array([2.0 * s, -1.0 * s, 1.0])
        scan = random_scan(rng, origin, 3000, "deskew")
        _, touch = check_dry_run(m, scan, m.probe_rays(origin, sensor_dirs(300, rng)))
        assert touch.deferred_rays > 500
        assert m._touch_pool.block_keys.shape[0] >= touch.n_blocks > 16  # the touch pool grew


def town_sweeps(n_scans, columns=512, beams=16, period_us=100_000):
    """Deskewed sweeps of the synthetic town (each column at its own pose), with the no-return beams."""
    traj = Trajectory(t0_us=0.0)
    scene = build_scene("town", 0, traj, length_m=traj.speed_mps * n_scans * period_us * 1e-6 + 60)
    elev = np.deg2rad(np.linspace(16.6, -16.6, beams))[:, None]
    azim = 2 * np.pi * (1 - np.arange(columns) / columns)[None, :]
    ones = np.ones_like(azim)
    d_sensor = np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev) * ones], axis=-1)
    sweeps = []
    for i in range(n_scans):
        t_us = i * period_us + np.arange(columns) * period_us / columns
        T = np.repeat(traj.T_ground_sensor(t_us)[None], beams, axis=0).reshape(-1, 4, 4)
        dirs = np.einsum("nij,nj->ni", T[:, :3, :3], d_sensor.reshape(-1, 3))
        origins = T[:, :3, 3]
        rng_m, _ = scene.cast(origins, dirs, np.repeat(t_us[None], beams, axis=0).reshape(-1), 60.0)
        ok = np.isfinite(rng_m)
        scan = {"origins": origins[ok], "points": origins[ok] + dirs[ok] * rng_m[ok, None]}
        scan.update(no_return_dirs=dirs[~ok], no_return_origins=origins[~ok])
        sweeps.append((origins[0], dirs, scan))
    return sweeps


def test_dry_run_on_the_synthetic_town():
    rng = np.random.default_rng(5)
    m = OccupancyMap(resolution=0.2, max_range=30.0, no_return_free=True)
    sweeps = town_sweeps(4)
    touches = {}
    for i, (origin, dirs, scan) in enumerate(sweeps):
        sample = dirs[rng.choice(len(dirs), 512, replace=False)]
        probe = m.probe_rays(origin, sample)
        for j in range(i + 1, len(sweeps)):  # later candidates, from this map
            touches.setdefault(j, m.prepare_scan(**sweeps[j][2]))
            truth_map = copy.deepcopy(m)
            truth_map.integrate(**sweeps[j][2])
            assert np.array_equal(m.counterfactual_gain(probe, touches[j]), probe.realized_gain(truth_map))
        dry, _ = check_dry_run(m, scan, probe, touch=touches.get(i))
        assert np.count_nonzero(dry) > 100


def test_an_empty_or_unusable_scan_touches_nothing():
    rng = np.random.default_rng(12)
    m = OccupancyMap(resolution=0.2, max_range=8.0, no_return_free=True)
    m.integrate(**random_scan(rng, np.zeros(3), 500, "returns"))
    probe = m.probe_rays(np.zeros(3), sensor_dirs(40, rng))
    nan_rows = np.full((30, 3), np.nan)
    for scan in ({"origins": np.zeros(3), "points": np.zeros((0, 3))}, {"origins": nan_rows, "points": nan_rows}):
        dry, touch = check_dry_run(m, scan, probe)
        assert touch.n_blocks == 0 and np.array_equal(dry, np.zeros(40))


def test_a_dry_run_stays_within_the_maps_budget():
    """A scan reaching ~10^5 blocks: its dry run would need more than the map's budget for its
    writing space, so it is refused before allocating, and the map is left as it was."""
    rng = np.random.default_rng(11)
    budget = 6_000_000
    m = OccupancyMap(resolution=0.2, max_range=60.0, max_bytes=budget)
    m.integrate(np.zeros(3), np.array([[1.0, 0.0, 0.0]]))
    before = map_state(m)
    dirs = rng.normal(size=(40000, 3))
    far = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * rng.uniform(5, 60, (40000, 1))
    with pytest.raises(MapBudgetExceeded, match="--max-map-gb 0.006"):
        m.prepare_scan(np.zeros(3), far)
    assert m._touch_pool.nbytes <= budget
    assert_same_state(map_state(m), before)


def test_a_touch_from_another_map_is_refused():
    rng = np.random.default_rng(9)
    scan = random_scan(rng, np.zeros(3), 200, "returns")
    touch = OccupancyMap(resolution=0.2, max_range=8.0).prepare_scan(**scan)
    other = OccupancyMap(resolution=0.25, max_range=8.0)
    other.integrate(**scan)
    with pytest.raises(ValueError, match="another geometry or key frame"):
        other.integrate_prepared(touch)
    probe = other.probe_rays(np.zeros(3), sensor_dirs(8, rng))
    with pytest.raises(ValueError, match="another geometry or key frame"):
        other.counterfactual_gain(probe, touch)


# ---------------------------------------------------------------------------- threads
# Each thread count runs in its own interpreter (NUMBA_NUM_THREADS is read when numba is imported); the child
# prints digests of every touch, every dry-run gain and the final map, and whether each dry run
# equalled integrating a copy.

CHILD = r"""
import copy, json, sys
from m3ed_eval import kernel_threads
import numpy as np
from m3ed_eval.mapping import OccupancyMap

rng = np.random.default_rng(4)
m = OccupancyMap(resolution=0.2, max_range=12.0, initial_blocks=16, no_return_free=True)
out = {"threads": kernel_threads.kernel_threads(), "steps": [], "exact": []}
scans = []
for s in range(4):
    origin = np.array([1.3 * s, 0.4 * s, 1.5])
    origins = origin + rng.normal(size=(30000, 3)) * 0.05
    scans.append((origin, {"origins": origins, "points": origins + rng.normal(size=(30000, 3)) * [8.0, 8.0, 1.5],
                           "no_return_dirs": rng.normal(size=(5000, 3)), "no_return_origins": origins[:5000]}))
touches = [m.prepare_scan(**scan) for _, scan in scans]
for s, (origin, scan) in enumerate(scans):
    probe = m.probe_rays(origin, rng.normal(size=(700, 3)))
    dry = [m.counterfactual_gain(probe, t) for t in touches[s:]]
    truth = copy.deepcopy(m)
    truth.integrate(**scan)
    out["exact"].append(bool(np.array_equal(dry[0], probe.realized_gain(truth))))
    stats = m.integrate_prepared(touches[s])
    t = touches[s].arrays
    out["steps"].append({"integrate": stats.as_dict(), "touch": digest(*t), "dry": digest(*dry)})
p = m._pool
n = p.n_blocks
out["blocks"] = digest(p.block_keys[:n], p.log_odds[:n], p.known[:n], p.table_keys, p.table_vals)
json.dump(out, sys.stdout)
"""


def run_child(threads):
    return thread_kit.run_child(CHILD, threads)


@pytest.mark.parametrize("threads", [2, 4])
def test_dry_runs_do_not_depend_on_thread_count(threads):
    one, many = run_child(1), run_child(threads)
    assert one["threads"] == 1 and many["threads"] == threads
    assert one["exact"] == many["exact"] == [True] * 4
    assert many["steps"] == one["steps"]
    assert many["blocks"] == one["blocks"]
