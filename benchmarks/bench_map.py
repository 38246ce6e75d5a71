"""Benchmark of the occupancy map step against OctoMap's insertPointCloud on the same sweeps.

Run: python benchmarks/bench_map.py [--scans 30] [--octomap-scans 5]   (DUFOMap too with the bench extra)
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from m3ed_eval.datasets.synth import Trajectory, build_scene


def os1_directions(columns=2048, beams=64, fov_deg=33.2):
    """Unit beam directions (beams*columns, 3) of an OS1-64-like sensor, sensor frame."""
    elev = np.deg2rad(np.linspace(fov_deg / 2, -fov_deg / 2, beams))[:, None]
    azim = 2 * np.pi * (1 - np.arange(columns) / columns)[None, :]
    d = np.stack([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev) * np.ones_like(azim)], axis=-1)
    return d.reshape(-1, 3)


def make_sweeps(n, columns, beams, seed=0, period_us=100_000):
    """(origin (3,), points (N, 3), all world directions (beams*columns, 3)) per sweep."""
    traj = Trajectory(t0_us=0.0)
    scene = build_scene("town", seed, traj, length_m=traj.speed_mps * n * period_us * 1e-6 + 80)
    d_sensor = os1_directions(columns, beams)
    sweeps = []
    for i in range(n):
        t_us = i * period_us
        T = traj.T_ground_sensor([t_us])[0]
        dirs = d_sensor @ T[:3, :3].T
        origins = np.broadcast_to(T[:3, 3], dirs.shape)
        rng, _ = scene.cast(origins, dirs, t_us)
        ok = np.isfinite(rng)
        sweeps.append((T[:3, 3].copy(), T[:3, 3] + dirs[ok] * rng[ok, None], dirs))
    return sweeps


def dufomap_mapper(resolution, threads):
    """DUFOMap (UFOMap-based C++, ray-casting every point into its free and occupied voxels) with no
    inflation of hits or unknown space (d_s = d_p = 0): the plain update ours does; None without dufomap."""
    try:
        from dufomap import dufomap
    except ImportError:
        print("DUFOMap: not installed (pip install -e '.[bench]'), left out")
        return None
    return dufomap(resolution, 0.0, 0, num_threads=threads)


def interleaved_integrations(sweeps, resolution, max_range, threads):
    """Per sweep, in turn: our integrate, our integrate with discretize=True, DUFOMap's run (on the
    returns within max_range): each sweep's three timings share the same moment of a busy machine."""
    from m3ed_eval.mapping import OccupancyMap

    plain = OccupancyMap(resolution=resolution, max_range=max_range)
    disc = OccupancyMap(resolution=resolution, max_range=max_range, discretize=True)
    dufo = dufomap_mapper(resolution, threads)
    seconds = {"integrate": 0.0, "discretize": 0.0, "dufomap": 0.0}
    rays = 0
    for origin, points, _ in sweeps:
        t0 = time.perf_counter()
        plain.integrate(origin, points)
        t1 = time.perf_counter()
        rays += disc.integrate(origin, points).rays
        t2 = time.perf_counter()
        seconds["integrate"] += t1 - t0
        seconds["discretize"] += t2 - t1
        if dufo is not None:
            near = np.linalg.norm(points - origin, axis=1) <= max_range
            pose = np.eye(4)
            pose[:3, 3] = origin
            cloud = np.ascontiguousarray(points[near], dtype=np.float32)
            t3 = time.perf_counter()
            dufo.run(cloud, pose, cloud_transform=False)  # points are in the world frame already
            seconds["dufomap"] += time.perf_counter() - t3
    n = len(sweeps)
    ms = {k: 1e3 * v / n for k, v in seconds.items()}
    print(
        f"interleaved, {n} sweeps, {threads} threads each: integrate {ms['integrate']:.1f} ms/scan, "
        f"discretize=True {ms['discretize']:.1f} ms/scan ({seconds['integrate'] / seconds['discretize']:.2f}x; "
        f"{rays / n:.0f} distinct end voxels/scan; {disc.stats()['known']} known voxels against "
        f"{plain.stats()['known']})"
    )
    if dufo is not None:
        print(
            f"  DUFOMap run {ms['dufomap']:.1f} ms/scan: ours integrate / DUFOMap = "
            f"{seconds['dufomap'] / seconds['integrate']:.2f}x speed"
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=30)
    ap.add_argument("--octomap-scans", type=int, default=5)
    ap.add_argument("--columns", type=int, default=2048)
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--resolution", type=float, default=0.2)
    ap.add_argument("--max-range", type=float, default=50.0)
    args = ap.parse_args()

    t0 = time.perf_counter()
    sweeps = make_sweeps(args.scans, args.columns, args.beams)
    t_gen = time.perf_counter() - t0
    n_pts = np.mean([len(p) for _, p, _ in sweeps])
    from m3ed_eval.kernel_threads import kernel_threads

    print(
        f"{args.scans} synthetic {args.columns}x{args.beams} sweeps (town scene), "
        f"{n_pts:.0f} returns/sweep, res {args.resolution} m, max range {args.max_range} m "
        f"(generated in {t_gen:.1f} s); kernel threads {kernel_threads()} "
        "(set NUMBA_NUM_THREADS to change)"
    )

    t0 = time.perf_counter()
    from m3ed_eval.mapping import OccupancyMap

    warm = OccupancyMap(resolution=args.resolution, max_range=args.max_range)
    o, p, d = sweeps[0]
    pr = warm.probe_rays(o, d[:8])  # the serial kernels
    warm.integrate(o, p[:64])
    warm.realized_gain(pr)
    warm.probe_rays(o, d[: args.rays])  # the parallel ones (and the thread pool)
    warm.integrate(o, p)
    warm.stats()
    cold_s = time.perf_counter() - t0
    del warm
    print(
        f"cold start (import + JIT compile or cache load + one sweep): {cold_s:.2f} s "
        f"(run with NUMBA_CACHE_DIR=$(mktemp -d) to see a fresh compile)"
    )

    m = OccupancyMap(resolution=args.resolution, max_range=args.max_range)
    rng = np.random.default_rng(0)
    t_probe = t_int = t_real = 0.0
    voxels = 0
    for o, p, d in sweeps:
        sample = d[rng.choice(len(d), args.rays, replace=False)]
        a = time.perf_counter()
        probe = m.probe_rays(o, sample)
        b = time.perf_counter()
        st = m.integrate(o, p)
        c = time.perf_counter()
        m.realized_gain(probe)
        m.stats()
        e = time.perf_counter()
        t_probe += b - a
        t_int += c - b
        t_real += e - c
        voxels += st.voxels_updated
    total = t_probe + t_int + t_real
    ours = len(sweeps) / total
    st = m.stats()
    print(
        f"ours: {ours:.2f} scans/s full step (probe {args.rays} rays {1e3 * t_probe / len(sweeps):.1f} ms"
        f" + integrate {1e3 * t_int / len(sweeps):.1f} ms + realized gain/stats "
        f"{1e3 * t_real / len(sweeps):.1f} ms per scan); {voxels / len(sweeps):.0f} voxel "
        f"updates/scan; integrate alone {len(sweeps) / t_int:.2f} scans/s"
    )
    print(f"  map: {st['known']} known voxels, {st['blocks']} blocks, {st['bytes'] / 2**20:.1f} MiB")
    peak_ours = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak memory so far (ru_maxrss, incl. the {len(sweeps)} sweeps held in memory): {peak_ours:.0f} MiB")

    interleaved_integrations(sweeps, args.resolution, args.max_range, kernel_threads())

    import octomap

    tree = octomap.OcTree(args.resolution)
    n_oct = min(args.octomap_scans, len(sweeps))
    t0 = time.perf_counter()
    for o, p, _ in sweeps[:n_oct]:
        tree.insertPointCloud(p, o, maxrange=args.max_range, lazy_eval=False, discretize=False)
    t_oct = time.perf_counter() - t0
    oct_rate = n_oct / t_oct
    print(f"octomap-python insertPointCloud: {oct_rate:.3f} scans/s ({n_oct} scans, {t_oct / n_oct:.2f} s/scan)")
    print(
        f"ratio ours full step / octomap insertion: {ours / oct_rate:.1f}x "
        f"(integrate alone: {len(sweeps) / t_int / oct_rate:.1f}x)"
    )
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak memory (ru_maxrss, whole process, after octomap too): {peak_mib:.0f} MiB")


if __name__ == "__main__":
    main()
