"""Benchmark of a whole `apgame-eval run` on a synthetic 2048x10 OS1-64 drive: speed, memory, cold start.

Run: /work/venv/bin/python benchmarks/bench_run.py [--scans 100] [--rays 1024] [--data PREFIX]
"""
from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# A child that runs the CLI and reports its own peak resident memory on exit.
CHILD = (
    "import atexit, resource, sys\n"
    "atexit.register(lambda: sys.stderr.write('MAXRSS_KB %d\\n' % resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))\n"
    "from m3ed_eval.cli import main\n"
    "main(sys.argv[1:])\n"
)


def run_child(args, cache_dir):
    """(wall seconds, peak RSS MiB, stdout) of one CLI run in a fresh interpreter."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", CHILD, *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"run failed ({proc.returncode}): {proc.stderr.strip()}")
    kb = [int(line.split()[1]) for line in proc.stderr.splitlines() if line.startswith("MAXRSS_KB")]
    return wall, kb[-1] / 1024.0, proc.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scans", type=int, default=100)
    ap.add_argument("--rays", type=int, default=1024)
    ap.add_argument("--resolution", type=float, default=0.2)
    ap.add_argument("--max-range", type=float, default=50.0)
    ap.add_argument("--data", default=None, help="Reuse <prefix>_data.h5 instead of synthesizing one.")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="bench_run_") as tmp:
        tmp = Path(tmp)
        if args.data is None:
            from m3ed_eval.datasets.synth import synthesize

            t0 = time.perf_counter()
            data, _ = synthesize(tmp / "bench", scans=args.scans, mode="2048x10", beams=64, seed=0, scene="town")
            print(f"synthesized {args.scans} sweeps 2048x10 x 64 beams in {time.perf_counter() - t0:.1f} s "
                  f"({data.stat().st_size / 2**20:.1f} MiB)")
        else:
            data = Path(f"{args.data}_data.h5")
        common = ["--rays", str(args.rays), "--resolution", str(args.resolution), "--max-range", str(args.max_range)]

        cache = tmp / "numba_cache"
        short = ["-q", "run", str(data), "--noise", "none", "--stop", "3", *common]
        cold, _, _ = run_child([*short, "--out", str(tmp / "cold")], cache)
        warm, _, _ = run_child([*short, "--out", str(tmp / "warm")], cache)
        print(f"cold start (3-scan run, empty numba cache): {cold:.1f} s; warm: {warm:.1f} s; "
              f"compile cost ~{cold - warm:.1f} s")

        out = tmp / "full"
        wall, rss_mib, table = run_child(["-q", "run", str(data), *common, "--out", str(out)], cache)
        with open(out / "timing.csv", newline="") as fh:
            passes = [r for r in csv.DictReader(fh) if r["kind"] == "pass"]
        print(f"whole run: {len(passes)} passes x {args.scans} scans, {args.rays} rays, res {args.resolution} m, "
              f"max range {args.max_range} m: {wall:.1f} s wall, peak RSS {rss_mib:.0f} MiB")
        for r in passes:
            print(f"  pass {r['noise']:9s} {float(r['scans_per_s']):6.2f} scans/s ({float(r['seconds']):.1f} s)")
        print(table)


if __name__ == "__main__":
    main()
