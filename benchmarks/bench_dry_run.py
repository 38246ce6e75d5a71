"""Benchmark of the dry run (prepare_scan + counterfactual_gain) against integrate() of the same sweep.

Run: python benchmarks/bench_dry_run.py [--scans 20] [--rays 1024]; ratios per pair, warm, in one process.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from bench_map import make_sweeps


def warm_up(sweep, rays, resolution, max_range):
    """Every kernel of both paths once, serial and parallel (compile or cache load); returns seconds."""
    from m3ed_eval.mapping import OccupancyMap

    t0 = time.perf_counter()
    m = OccupancyMap(resolution=resolution, max_range=max_range)
    o, p, d = sweep
    for n_pts, n_rays in ((64, 8), (len(p), rays)):
        probe = m.probe_rays(o, d[:n_rays])
        touch = m.prepare_scan(o, p[:n_pts])
        m.counterfactual_gain(probe, touch)
        m.integrate_prepared(touch)
        m.integrate(o, p[:n_pts])
        m.realized_gain(probe)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=20)
    ap.add_argument("--columns", type=int, default=2048)
    ap.add_argument("--beams", type=int, default=64)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--resolution", type=float, default=0.2)
    ap.add_argument("--max-range", type=float, default=50.0)
    args = ap.parse_args()
    sweeps = make_sweeps(args.scans, args.columns, args.beams)
    from m3ed_eval.kernel_threads import kernel_threads
    from m3ed_eval.mapping import OccupancyMap

    cold_s = warm_up(sweeps[0], args.rays, args.resolution, args.max_range)
    print(
        f"{args.scans} synthetic {args.columns}x{args.beams} town sweeps, res {args.resolution} m, max range "
        f"{args.max_range} m, {args.rays} probe rays; kernel threads {kernel_threads()}\n"
        f"cold start of both paths (JIT compile or cache load, one sweep): {cold_s:.2f} s "
        "(NUMBA_CACHE_DIR=$(mktemp -d) for a fresh compile)"
    )
    # plain: integrate(); dry: the dry run on the same map before it, then integrate_prepared()
    plain = OccupancyMap(resolution=args.resolution, max_range=args.max_range)
    dry = OccupancyMap(resolution=args.resolution, max_range=args.max_range)
    rng = np.random.default_rng(0)
    rows = []
    for o, p, d in sweeps:
        probe = dry.probe_rays(o, d[rng.choice(len(d), args.rays, replace=False)])
        t = [time.perf_counter()]
        touch = dry.prepare_scan(o, p)
        t.append(time.perf_counter())
        dry.counterfactual_gain(probe, touch)
        t.append(time.perf_counter())
        dry.integrate_prepared(touch)
        t.append(time.perf_counter())
        plain.integrate(o, p)
        t.append(time.perf_counter())
        prep, cf, apply, integrate = np.diff(t)
        rows.append((prep, cf, apply, integrate, touch.nbytes, len(p)))
    prep, cf, apply, integrate, nbytes, n_pts = (np.array(c) for c in zip(*rows))
    assert plain.stats() == dry.stats(), "integrate_prepared must leave the map integrate leaves"
    ratio = (prep + cf) / integrate
    shared = (prep + apply) / integrate
    ms = 1e3
    print(
        f"per sweep (mean ms): integrate {ms * integrate.mean():.1f}; prepare_scan {ms * prep.mean():.1f} + "
        f"counterfactual_gain {ms * cf.mean():.2f}; integrate_prepared {ms * apply.mean():.1f}"
    )
    print(
        f"dry run / integrate, per pair: median {np.median(ratio):.2f}x, mean {ratio.mean():.2f}x, "
        f"max {ratio.max():.2f}x (target <= 1.2x)"
    )
    print(
        f"shared walk (prepare_scan + integrate_prepared) / integrate: median {np.median(shared):.2f}x, "
        f"mean {shared.mean():.2f}x"
    )
    print(
        f"touch size: mean {nbytes.mean() / 2**20:.2f} MiB, max {nbytes.max() / 2**20:.2f} MiB "
        f"({(nbytes / n_pts).mean():.1f} bytes per return)"
    )


if __name__ == "__main__":
    main()
