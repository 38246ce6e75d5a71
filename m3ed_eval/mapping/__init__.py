"""Sparse occupancy map with OctoMap's update semantics, the voxel walk and the per-ray gains.

`OccupancyMap` is the public entry point; `kernels` holds the numba code it drives.
"""
from m3ed_eval.mapping.occupancy import IntegrateStats, OccupancyMap, RayProbe, logodds

__all__ = ["OccupancyMap", "RayProbe", "IntegrateStats", "logodds"]
