"""The threads the map's kernels run on: a kernel's fixed chunks split over Python threads.

The kernels release the GIL (nogil), so plain threads run them side by side; numba's own thread
pool (parallel=True) is never started, which saves its compile time and works on any threading layer.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor, wait

from . import interrupts

_local = threading.local()  # .threads: the calling thread's share of the cores
_lock = threading.Lock()
_cores: int | None = None  # the process's cores, when set (a batch worker's share)
_pool: ThreadPoolExecutor | None = None
MAX_POOL_THREADS = 64


def cores() -> int:
    """The cores this process's kernels may use: NUMBA_NUM_THREADS (by default the CPUs the
    process may run on), or what set_cores() gave."""
    if _cores is not None:
        return _cores
    import numba

    return max(1, int(numba.config.NUMBA_NUM_THREADS))


def set_cores(n: int) -> None:
    """This process's cores from now on (a batch worker's share of the machine)."""
    global _cores
    _cores = max(1, int(n))


def kernel_threads() -> int:
    """How many threads the calling thread's kernels split over (set_kernel_threads, else cores())."""
    limit = cores()
    return min(getattr(_local, "threads", None) or limit, limit)


def set_kernel_threads(n: int) -> None:
    """The calling thread's share of the cores (thread-local: a noise pass's share)."""
    _local.threads = max(1, int(n))


def chunk_range(n_chunks: int, worker: int, workers: int) -> tuple[int, int]:
    """Worker `worker`'s contiguous run [first, last) of n_chunks fixed chunks."""
    return n_chunks * worker // workers, n_chunks * (worker + 1) // workers


def split(task, workers: int) -> list:
    """task(w) for w in range(workers) side by side, w = 0 on the calling thread and the others on
    the process's kernel threads; their results in w order once every one has returned.

    An error is raised only after all have returned: no task still writes into shared arrays then.
    """
    if workers <= 1:
        return [task(0)]
    pool = _executor()
    futures = []
    try:
        for w in range(1, workers):  # a submit that fails leaves the ones before it running: waited for
            futures.append(pool.submit(task, w))
        first = task(0)
    finally:
        _wait_all(futures)
    return [first] + [f.result() for f in futures]


def _wait_all(futures) -> None:
    """Until every future is done, even through a Ctrl-C (raised once they are)."""
    interrupted = None
    while True:
        try:
            done = not wait(futures, timeout=interrupts.WAIT_POLL_S).not_done
            interrupts.raise_pending()  # a signal held back from the futures' lock code
            if done:
                break
        except KeyboardInterrupt as exc:
            interrupted = exc
    if interrupted is not None:
        raise interrupted


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            # threads are made on demand; the callers' shares keep the busy ones within the cores
            _pool = ThreadPoolExecutor(max_workers=MAX_POOL_THREADS, thread_name_prefix="kernel")
        return _pool
