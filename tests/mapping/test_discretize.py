"""discrete_ends against a plain loop over the returns: one ray per distinct end voxel, to its centre."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from m3ed_eval.mapping import OccupancyMap
from m3ed_eval.mapping.discretize import discrete_ends

RES = 0.2
REPO = Path(__file__).resolve().parents[2]


def loop_reference(points, origins):
    """The first return of each voxel (floor(float32 coordinate / res) in double), its centre, its origin."""
    seen, ends, starts, rest = set(), [], [], []
    for p, o in zip(points, origins):
        if not np.isfinite(p).all():
            rest.append((p, o))
            continue
        key = tuple(int(np.floor(float(c) * (1.0 / RES))) for c in p)
        if key not in seen:
            seen.add(key)
            ends.append([np.float32((k + 0.5) * RES) for k in key])
            starts.append(o)
    ends += [p for p, _ in rest]
    starts += [o for _, o in rest]
    return np.array(ends, np.float32), np.array(starts, np.float32)


def test_discrete_ends_match_a_loop_over_the_returns():
    rng = np.random.default_rng(3)
    points = rng.uniform(-3, 3, (4000, 3)).astype(np.float32)
    points[::7] = points[::7] // RES * RES  # returns on voxel borders
    points[5] = np.nan
    points[9, 1] = np.inf
    origins = rng.uniform(-0.1, 0.1, (4000, 3)).astype(np.float32)  # one origin per return (deskew)
    ends, starts = discrete_ends(points, origins, 1.0 / RES, RES)
    want_ends, want_starts = loop_reference(points, origins)
    assert 2 < len(want_ends) < 4000
    np.testing.assert_array_equal(ends, want_ends)  # NaN rows compare equal here
    np.testing.assert_array_equal(starts, want_starts)


def test_discretized_map_walks_fewer_rays_and_differs_from_the_plain_one():
    rng = np.random.default_rng(4)
    d = rng.normal(size=(20000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    points = d * rng.uniform(2.0, 6.0, (20000, 1))
    plain = OccupancyMap(resolution=RES, max_range=5.0)
    disc = OccupancyMap(resolution=RES, max_range=5.0, discretize=True)
    st_plain = plain.integrate(np.zeros(3), points)
    st_disc = disc.integrate(np.zeros(3), points)
    voxels = {tuple(k) for k in np.floor(points.astype(np.float32).astype(np.float64) * (1.0 / RES)).astype(int)}
    assert st_plain.rays == 20000
    assert st_disc.rays == len(voxels) < 20000
    assert st_disc.hits < st_plain.hits
    assert plain.stats()["known"] != disc.stats()["known"]


DISCRETIZED_CHILD = """
import hashlib, json, sys
import numpy as np
from m3ed_eval import kernel_threads
from m3ed_eval.mapping import OccupancyMap
m = OccupancyMap(resolution=0.2, max_range=12.0, discretize=True)
rng = np.random.default_rng(11)
rays = []
for s in range(3):
    origin = np.array([1.3 * s, 0.4 * s, 1.5])
    rays.append(m.integrate(origin, origin + rng.normal(size=(30000, 3)) * [8.0, 8.0, 1.5]).rays)
p, h = m._pool, hashlib.sha256()
for a in (p.block_keys[: p.n_blocks], p.log_odds[: p.n_blocks], p.known[: p.n_blocks]):
    h.update(np.ascontiguousarray(a).tobytes())
json.dump({"threads": kernel_threads.kernel_threads(), "rays": rays, "blocks": h.hexdigest()}, sys.stdout)
"""


def test_discretized_map_does_not_depend_on_thread_count():
    runs = {}
    for threads in (1, 2, 4):
        env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), PYTHONPATH=str(REPO))
        args = [sys.executable, "-c", DISCRETIZED_CHILD]
        done = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600, cwd=REPO)
        assert done.returncode == 0, done.stderr
        runs[threads] = json.loads(done.stdout)
    assert [runs[t]["threads"] for t in (1, 2, 4)] == [1, 2, 4]
    assert all(n < 30000 for n in runs[1]["rays"])  # discretized: fewer rays than returns
    assert runs[2] == {**runs[1], "threads": 2} and runs[4] == {**runs[1], "threads": 4}
