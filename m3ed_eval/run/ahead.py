"""The next scan of a noise pass walked on a background thread while the pass finishes the current one.

`AheadWalk` runs one pass's dry walks (OccupancyMap.prepare_scan) one at a time on its own thread; the
pass integrates each touch at its scan's step (integrate_prepared: the same map, bit for bit).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

from .. import kernel_threads

# False: no pass walks ahead (the run as before the overlap; tests and benchmarks compare the two)
WALK_AHEAD = True


class AheadWalk:
    """One pass's walks ahead: at most one walk running, on one thread, the touches kept by scan index
    until the pass takes them. A walk and the map's own walk share the map's walk grids and a walk's
    touch pool, so the pass calls `settle()` before it walks a scan itself (integrate, prepare_scan)."""

    def __init__(self, name: str):
        self.name = name
        self._executor: ThreadPoolExecutor | None = None
        self._walks: dict[int, Future] = {}  # scan index -> its walk, running, queued or done

    def start(self, index: int, prepare, threads: int) -> None:
        """Walk scan `index` (prepare(): its ScanTouch) on the background thread unless it is walked
        already; the walk's kernels split over `threads` threads, the pass's own share of the cores."""
        if index in self._walks:
            return
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"walk-{self.name}")
        self._walks[index] = self._executor.submit(_walk, prepare, threads)

    def take(self, index: int):
        """The touch of scan `index` once its walk is done (its error raised here), or None when the
        scan was not walked ahead."""
        walk = self._walks.pop(index, None)
        return None if walk is None else walk.result()

    def settle(self) -> None:
        """Until no walk runs (their touches, or errors, wait for take())."""
        for walk in list(self._walks.values()):
            walk.exception()

    def close(self) -> None:
        """Drop the walks not started, wait for the one running, end the thread: a pass that stops
        (at its end, on an error or a signal) leaves no thread behind and the map unshared."""
        for walk in self._walks.values():
            walk.cancel()
        self._walks.clear()
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None


def _walk(prepare, threads: int):
    kernel_threads.set_kernel_threads(threads)  # thread-local: the pass's share, not the process's
    return prepare()
