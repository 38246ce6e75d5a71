"""Shared test kit for the map against OctoMap: OS1-64-like scans of a scene of planes and boxes,
several origins, and an OctoMap tree's known voxels as arrays."""

from __future__ import annotations

import functools

import numpy as np

RES = 0.2
MAX_RANGE = 25.0
OCTO_TREE_DEPTH = 16


def os1_like_dirs(columns, beams=64, fov_deg=33.2):
    """Unit beam directions (beams*columns, 3) of a spinning 64-beam lidar, row-major."""
    elev = np.deg2rad(np.linspace(fov_deg / 2, -fov_deg / 2, beams))[:, None]
    azim = 2 * np.pi * (1 - np.arange(columns) / columns)[None, :] + 0.0137
    d = np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev) * np.ones_like(azim)], axis=-1)
    return d.reshape(-1, 3)


def cast_scene(origin, dirs):
    """Range to the first surface of a fixed scene along each unit dir (inf for none)."""
    t_best = np.full(len(dirs), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        # ground z = 0 and a far wall at x = 30 (beyond max range), a side wall at y = -9
        for axis, value in ((2, 0.0), (0, 30.0), (1, -9.0)):
            t = (value - origin[axis]) / dirs[:, axis]
            t_best = np.where((t > 1e-6) & (t < t_best), t, t_best)
        boxes = [
            ((4.0, -2.0, 0.0), (7.3, 1.7, 2.6)),
            ((-6.1, 3.0, 0.0), (-3.3, 8.2, 4.1)),
            ((1.05, 5.5, 0.4), (2.35, 6.9, 1.3)),
            ((-2.0, -6.0, 0.0), (-1.4, -5.4, 7.0)),
        ]
        for lo, hi in boxes:
            t1 = (np.array(lo) - origin) / dirs
            t2 = (np.array(hi) - origin) / dirs
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tn <= tf) & (tn > 1e-6)
            t_best = np.where(hit & (tn < t_best), tn, t_best)
    return t_best


@functools.cache  # both OctoMap modules insert the same scans: cast once per worker
def synthetic_scans(n_scans, columns):
    """((origin (3,), points (N, 3)) per scan): arrays shared by every caller, not to be written."""
    dirs = os1_like_dirs(columns)
    scans = []
    for s in range(n_scans):
        origin = np.array([0.37 * s - 0.61, 0.113 * s + 0.05, 1.73 + 0.021 * s])
        if s % 3 == 2:  # an origin on voxel corners: the walk's ties and float32 borders
            origin = np.round(origin / RES) * RES
        rng = cast_scene(origin, dirs)
        ok = np.isfinite(rng)
        scans.append((origin, origin + dirs[ok] * rng[ok, None]))
    return tuple(scans)


def octomap_voxels(tree):
    """Every known voxel of an OctoMap tree: (indices (N, 3) int64, log-odds (N,)), in no set order.

    Pruned leaves (bigger than one voxel) are expanded into all voxels they cover.
    """
    depths, coords, values = [], [], []
    for leaf in tree.begin_leafs():
        depths.append(leaf.getDepth())
        coords.append(leaf.getCoordinate())
        values.append(leaf.getValue())
    side = 1 << (OCTO_TREE_DEPTH - np.asarray(depths, dtype=np.int64))  # voxels along a leaf's edge
    scaled = np.asarray(coords, dtype=np.float64).reshape(-1, 3) / RES
    values = np.asarray(values)
    # a voxel's centre floors to its index; a bigger leaf's centre is a voxel corner, half its side above the first
    first = np.where((side == 1)[:, None], np.floor(scaled), np.floor(scaled + 0.5) - (side // 2)[:, None])
    first = first.astype(np.int64)
    idx, vals = [], []
    for n in np.unique(side):
        leaves = side == n
        offsets = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), -1).reshape(-1, 3)
        idx.append((first[leaves][:, None, :] + offsets[None]).reshape(-1, 3))
        vals.append(np.repeat(values[leaves], n**3))
    return np.concatenate(idx), np.concatenate(vals)


def voxel_keys(indices):
    """One int64 per voxel index row (|index| < 2**20), for set operations in numpy."""
    indices = np.asarray(indices, dtype=np.int64)
    assert len(indices) == 0 or np.abs(indices).max() < 1 << 20, "voxel indices beyond the keys' range"
    shifted = indices + (1 << 20)
    return (shifted[:, 0] << 42) | (shifted[:, 1] << 21) | shifted[:, 2]
