"""A second process that compiles the map's update kernels while a run on an empty cache compiles the rest.

numba compiles one kernel at a time in a process. On an empty kernel cache `run` starts this helper,
which integrates two small synthetic scans as the run's passes will; the run then loads those kernels
from the shared cache instead of compiling them, if the helper got there first (else it compiles them).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

# seconds a run waits for the helper to end once asked to (it is killed after that)
STOP_WAIT_S = 5.0
# set to 0 to start no helper (the run then compiles every kernel itself)
ENV_SWITCH = "APGAME_EVAL_COMPILE_HELPER"
# seconds between the helper's looks at whether its run still lives
PARENT_CHECK_S = 0.5


def helper_args(config, concurrently: bool) -> list[str]:
    """The command-line arguments of the helper for a run of `config` (checked) whose passes run
    concurrently or not: the share of the cores each pass's kernels split over, the map options that
    pick kernels, and whether the passes walk ahead (run.workers decides all three)."""
    from .run.workers import pass_threads, walks_ahead

    m = config.map
    threads = pass_threads(len(config.noise.noise), concurrently)
    walk_ahead = walks_ahead(config.learners.candidates, concurrently)
    return [str(threads), *(str(int(flag)) for flag in (m.no_return_free, m.discretize, walk_ahead))]


def start(config, concurrently: bool) -> subprocess.Popen | None:
    """The helper for a run of `config`, when the kernel cache is empty and the process has a second
    core to give it (and APGAME_EVAL_COMPILE_HELPER is not 0); else None. Its output is discarded."""
    from .kernel_cache import kernels_cached
    from .kernel_threads import cores

    if os.environ.get(ENV_SWITCH, "1") == "0" or cores() < 2 or kernels_cached():
        return None
    env = dict(os.environ)
    # the helper must import this very source (its cache entries are keyed by the files): a source
    # tree on sys.path by other means than an install is put on the child's path, an install is not
    # (site-packages ahead of the standard library would shadow it)
    package_root = str(Path(__file__).resolve().parents[1])
    if package_root not in _site_dirs():
        env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    args = [*helper_args(config, concurrently), str(os.getpid())]
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "m3ed_eval.compile_helper", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            env=env,
        )
    except OSError:  # no process to spare: the run compiles everything itself, as without a helper
        return None


def _site_dirs() -> set[str]:
    import site

    dirs = [*site.getsitepackages(), site.getusersitepackages()]
    return {str(Path(d).resolve()) for d in dirs}


def stop(helper: subprocess.Popen | None) -> None:
    """End the helper if it still runs (a short run ends first): no process outlives its run."""
    if helper is None or helper.poll() is not None:
        return
    helper.terminate()
    try:
        helper.wait(timeout=STOP_WAIT_S)
    except subprocess.TimeoutExpired:
        helper.kill()
        helper.wait()


@contextlib.contextmanager
def helping(config, concurrently: bool):
    """Within it the helper of a run of `config` runs (start(): when the cache is empty); ended on the
    way out (stop())."""
    helper = start(config, concurrently)
    try:
        yield helper
    finally:
        stop(helper)


def integrate_small_scans(threads: int, no_return_free: bool, discretize: bool, walk_ahead: bool) -> None:
    """Compile what a pass's map step uses, as a pass with this share of the cores and these map
    options calls it: integrate, then (walking ahead) prepare_scan and integrate_prepared, then a
    probe and its realized gain. Enough returns for the chunked kernels, blocks enough to grow the pool."""
    import numpy as np

    from .kernel_threads import set_kernel_threads
    from .mapping import OccupancyMap
    from .mapping.occupancy import PARALLEL_MIN_GAIN_RAYS, PARALLEL_MIN_RAYS

    set_kernel_threads(threads)
    rng = np.random.default_rng(0)
    m = OccupancyMap(
        resolution=0.2, max_range=20.0, no_return_free=no_return_free, discretize=discretize, initial_blocks=16
    )
    for scan in range(2):
        origins = np.array([0.5 * scan, 0.0, 1.0]) + rng.normal(size=(PARALLEL_MIN_RAYS, 3)) * 0.01
        points = origins + rng.normal(size=origins.shape) * [8.0, 8.0, 1.0]
        no_return = (
            dict(no_return_dirs=rng.normal(size=(64, 3)), no_return_origins=origins[:64]) if no_return_free else {}
        )
        if walk_ahead and scan == 1:  # a pass walks ahead once the first scan fixed the key frame
            m.integrate_prepared(m.prepare_scan(origins, points, **no_return))
        else:
            m.integrate(origins, points, **no_return)
    probe = m.probe_rays(origins[0], rng.normal(size=(PARALLEL_MIN_GAIN_RAYS, 3)))
    m.realized_gain(probe)


def _end_with_parent(parent_pid: int) -> None:
    """A thread that ends this process once its run has gone (a run killed outright cannot stop its
    helper): the parent then is no longer this process's parent."""
    import threading
    import time

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(PARENT_CHECK_S)
        os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


if __name__ == "__main__":
    threads_arg, *flags, parent_arg = sys.argv[1:]
    _end_with_parent(int(parent_arg))
    integrate_small_scans(int(threads_arg), *(flag == "1" for flag in flags))
