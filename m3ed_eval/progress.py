"""Progress bars that stay quiet in logs.

A live tqdm bar on a terminal; when stderr is not a terminal, a line at most every 30 s.
"""
import sys

from tqdm import tqdm


def progress(iterable=None, *, total=None, desc=None, quiet=False, unit="scan"):
    """Wrap `iterable` in a tqdm bar; disabled with `quiet`, throttled when not on a terminal."""
    interactive = sys.stderr.isatty()
    return tqdm(
        iterable,
        total=total,
        desc=desc,
        unit=unit,
        disable=quiet,
        mininterval=0.1 if interactive else 30.0,
        maxinterval=10.0 if interactive else 60.0,
        dynamic_ncols=interactive,
        ncols=None if interactive else 100,
        leave=True,
        ascii=not interactive,  # plain characters in log files
    )
