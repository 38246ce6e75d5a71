"""OccupancyMap against OctoMap itself (octomap-python): same known voxels, same probabilities.

Synthetic OS1-64-like scans into a scene of planes and boxes (octomap_kit), several origins.
"""

import numpy as np
import pytest
from octomap_kit import MAX_RANGE, RES, octomap_voxels, synthetic_scans, voxel_keys
from oracles import octomap

from m3ed_eval.mapping import OccupancyMap

pytestmark = pytest.mark.oracle


@pytest.fixture(scope="module")
def both_maps():
    """OctoMap's tree and ours fed the same scans: (tree, its known voxels and log-odds, ours, the returns
    beyond the max range)."""
    tree = octomap().OcTree(RES)  # OctoMap's default sensor model and clamping
    ours = OccupancyMap(
        resolution=RES,
        max_range=MAX_RANGE,
        prob_hit=tree.getProbHit(),
        prob_miss=tree.getProbMiss(),
        clamp_min=tree.getClampingThresMin(),
        clamp_max=tree.getClampingThresMax(),
    )
    beyond = 0
    for origin, pts in synthetic_scans(n_scans=6, columns=2048):
        tree.insertPointCloud(pts, origin, maxrange=MAX_RANGE, lazy_eval=False, discretize=False)
        st = ours.integrate(origin, pts)
        beyond += st.beyond_max_range
    return tree, octomap_voxels(tree), ours, beyond


def test_same_known_voxels_and_probabilities_as_octomap(both_maps):
    tree, (o_idx, o_val), ours, beyond = both_maps
    assert beyond > 1000  # the scans do exercise max-range truncation
    m_idx, _ = ours.known_voxels()
    o_keys, m_keys = voxel_keys(o_idx), voxel_keys(m_idx)
    assert len(np.unique(o_keys)) == len(o_keys)
    agreement = len(np.intersect1d(o_keys, m_keys)) / len(np.union1d(o_keys, m_keys))
    print(f"known voxels: octomap {len(o_keys)}, ours {len(m_keys)}, identical set share {agreement:.6%}")
    assert len(o_keys) > 50_000
    assert agreement >= 0.999
    # probabilities on every voxel octomap knows, by querying our map at the voxel centres
    centers = (o_idx + 0.5) * RES
    o_prob = 1.0 - 1.0 / (1.0 + np.exp(o_val))
    diff = np.abs(ours.probability(centers) - o_prob)
    close = np.mean(diff <= 1e-4)
    print(f"probability within 1e-4 on {close:.6%} of octomap's voxels, max diff {diff.max():.3g}")
    assert close >= 0.999
    # float32 log-odds like OctoMap's, so the values are not merely close but equal
    assert np.mean(ours.log_odds(centers) == o_val.astype(np.float32)) >= 0.999
    # the scans reach both clamping bounds
    assert o_val.min() == pytest.approx(tree.getClampingThresMinLog(), abs=1e-6)
    assert o_val.max() == pytest.approx(tree.getClampingThresMaxLog(), abs=1e-6)


def test_occupied_and_free_counts_match_octomap(both_maps):
    _, (_, o_val), ours, _ = both_maps
    st = ours.stats()
    assert st["known"] == len(o_val)
    assert st["occupied"] == int(np.count_nonzero(o_val > 0))  # OctoMap's threshold p > 0.5
    assert st["free"] == int(np.count_nonzero(o_val <= 0))
