"""How often the summary's 95% intervals hold the true mean, and how often they miss the run's own
mean: the shipped circular block resampler on AR(1) series around a known mean, by series length.

Not a speed measurement: the numbers behind docs/method.md's "Fewer than 50 steps give blank
intervals" (the resampler is called below that length too, which block_bootstrap leaves blank).
`--non-circular` resamples with blocks that stop at the last step instead (starts 0 .. n - block,
the rule before the circular blocks), written out here for the comparison.

    python benchmarks/bootstrap_coverage.py [--series 400] [--resamples 1000] [--rho 0.5]
"""

import argparse

import numpy as np

from m3ed_eval.statistics import BOOTSTRAP_BLOCK_STEPS, INTERVAL_LEVEL, _segment_resample_sums


def ar1_series(n, rho, rng, mean=1.0, burn_in=50):
    """n steps of x_t = rho x_(t-1) + e_t (unit normal e) around `mean`, after a burn-in."""
    x = np.zeros(n + burn_in)
    e = rng.normal(size=n + burn_in)
    for t in range(1, n + burn_in):
        x[t] = rho * x[t - 1] + e[t]
    return x[burn_in:] + mean


def interval(values, resamples, rng, circular, block=BOOTSTRAP_BLOCK_STEPS):
    """The 95% percentile interval of the mean of `values`, circular blocks (as shipped) or not."""
    n = values.size
    if circular:
        means = _segment_resample_sums(values[None], block, resamples, rng)[0] / n
    else:
        blocks = -(-n // block)
        starts = rng.integers(0, n - block + 1, size=(resamples, blocks))
        means = np.array([np.concatenate([values[s : s + block] for s in row])[:n].mean() for row in starts])
    return tuple(np.quantile(means, [(1 - INTERVAL_LEVEL) / 2, (1 + INTERVAL_LEVEL) / 2]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--series", type=int, default=400)
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--rho", type=float, default=0.5)
    ap.add_argument("--lengths", default="11,20,30,50,100")
    ap.add_argument("--non-circular", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print(f"AR(1), rho {args.rho}, {args.series} series a length, {args.resamples} resamples each")
    print("steps  covers the true mean  misses the series' own mean")
    for n in (int(v) for v in args.lengths.split(",")):
        covered = missed = 0
        for _ in range(args.series):
            x = ar1_series(n, args.rho, rng)
            low, high = interval(x, args.resamples, rng, circular=not args.non_circular)
            covered += low <= 1.0 <= high
            missed += not (low <= x.mean() <= high)
        print(f"{n:5d}  {covered / args.series:20.1%}  {missed / args.series:27.1%}")


if __name__ == "__main__":
    main()
