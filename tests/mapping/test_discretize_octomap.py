"""OccupancyMap(discretize=True) against OctoMap's own discretized insertion (octomap-python).

The scans of octomap_kit (planes and boxes, several origins) go into both with
insertPointCloud(..., discretize=True): one ray per distinct end voxel, to its centre.
"""

import numpy as np
import pytest
from octomap_kit import MAX_RANGE, RES, octomap_voxels, synthetic_scans, voxel_keys
from oracles import octomap

from m3ed_eval.mapping import OccupancyMap

pytestmark = pytest.mark.oracle


def sensor_model(tree):
    return dict(
        prob_hit=tree.getProbHit(),
        prob_miss=tree.getProbMiss(),
        clamp_min=tree.getClampingThresMin(),
        clamp_max=tree.getClampingThresMax(),
    )


@pytest.fixture(scope="module")
def discretized_maps():
    tree = octomap().OcTree(RES)
    ours = OccupancyMap(resolution=RES, max_range=MAX_RANGE, discretize=True, **sensor_model(tree))
    plain = OccupancyMap(resolution=RES, max_range=MAX_RANGE, **sensor_model(tree))
    rays = []
    for origin, all_pts in synthetic_scans(n_scans=6, columns=2048):
        # grazing rays along the scene's infinite planes end kilometres away; OctoMap's 16-bit keys
        # (+-6.5 km at 0.2 m) wrap there when it discretizes, sending rays to wrapped voxels near
        # the origin: both maps get the returns of the first 1 km, where OctoMap's keys are exact
        pts = all_pts[np.linalg.norm(all_pts - origin, axis=1) < 1000.0]
        tree.insertPointCloud(pts, origin, maxrange=MAX_RANGE, lazy_eval=False, discretize=True)
        rays.append((ours.integrate(origin, pts).rays, pts))
        plain.integrate(origin, pts)
    return tree, ours, plain, rays


def test_one_ray_per_distinct_end_voxel(discretized_maps):
    _, _, _, rays = discretized_maps
    for n_rays, pts in rays:
        # OctoMap's key of a point: floor of its float32 coordinates times 1/res, in double
        voxels = {tuple(k) for k in np.floor(pts.astype(np.float32).astype(np.float64) * (1.0 / RES)).astype(int)}
        assert n_rays == len(voxels) < len(pts)


def test_same_voxels_and_log_odds_as_octomap_discretized(discretized_maps):
    tree, ours, plain, _ = discretized_maps
    o_idx, o_val = octomap_voxels(tree)
    m_idx, _ = ours.known_voxels()
    o_keys, m_keys = voxel_keys(o_idx), voxel_keys(m_idx)
    agreement = len(np.intersect1d(o_keys, m_keys)) / len(np.union1d(o_keys, m_keys))
    print(f"known voxels: octomap discretized {len(o_keys)}, ours {len(m_keys)}, identical set share {agreement:.6%}")
    assert len(o_keys) > 50_000
    assert agreement == 1.0
    centers = (o_idx + 0.5) * RES
    same = np.mean(ours.log_odds(centers) == o_val.astype(np.float32))
    print(f"identical float32 log-odds on {same:.6%} of octomap's voxels")
    assert same == 1.0
    st = ours.stats()
    assert st["known"] == len(o_val)
    assert st["occupied"] == int(np.count_nonzero(o_val > 0))
    # the discretized map is another map than the plain insertion's: the mode is not a no-op
    assert len(np.setxor1d(voxel_keys(plain.known_voxels()[0]), m_keys)) > 100
