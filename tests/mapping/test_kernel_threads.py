"""kernel_threads: a kernel's chunks split over Python threads, the thread-local share, a batch worker's cores."""

import signal
import threading
import time

import numpy as np
import pytest
from signal_kit import hold_back, without_retry_timer

from m3ed_eval import kernel_threads
from m3ed_eval.batch import executors
from m3ed_eval.errors import Terminated
from m3ed_eval.mapping import OccupancyMap
from m3ed_eval.run import workers


@pytest.fixture
def cores(monkeypatch):
    """Restores the process's cores, and this thread's share, after a test that sets them."""
    monkeypatch.setattr(kernel_threads, "_cores", None)
    monkeypatch.setattr(kernel_threads, "_local", threading.local())
    monkeypatch.setattr(executors, "_STOP_EVENT", None)
    return kernel_threads


def test_chunk_ranges_cover_every_chunk_once_in_order():
    for n_chunks in (1, 5, 16):
        for workers_n in range(1, n_chunks + 1):
            ranges = [kernel_threads.chunk_range(n_chunks, w, workers_n) for w in range(workers_n)]
            assert ranges[0][0] == 0 and ranges[-1][1] == n_chunks
            assert all(a[1] == b[0] for a, b in zip(ranges, ranges[1:]))
            assert all(last > first for first, last in ranges)  # no worker idles while chunks are left


def test_split_runs_the_tasks_side_by_side_the_first_on_the_calling_thread():
    both_started = threading.Barrier(3, timeout=10)  # passes only if all three run at once

    def task(w):
        both_started.wait()
        return w, threading.get_ident()

    results = kernel_threads.split(task, 3)
    assert [w for w, _ in results] == [0, 1, 2]
    assert results[0][1] == threading.get_ident()
    assert len({ident for _, ident in results}) == 3


def test_an_error_is_raised_only_once_every_task_has_returned():
    finished = []

    def task(w):
        if w == 0:
            raise ValueError("chunk 0")
        time.sleep(0.2)
        finished.append(w)

    with pytest.raises(ValueError, match="chunk 0"):
        kernel_threads.split(task, 2)
    assert finished == [1]

    def late_failure(w):
        if w == 1:
            raise KeyError("chunk 1")
        return w

    with pytest.raises(KeyError):
        kernel_threads.split(late_failure, 2)


def test_a_held_signal_is_raised_once_every_task_has_returned(signal_handlers):
    """A signal held back from lock code (m3ed_eval.interrupts): the wait for the kernel threads raises
    it between its short waits, but only once no task still writes into shared arrays."""
    without_retry_timer()
    finished = []

    def task(w):
        if w == 0:
            hold_back(signal.SIGTERM)
            return
        time.sleep(0.3)
        finished.append(w)

    with pytest.raises(Terminated):
        kernel_threads.split(task, 2)
    assert finished == [1]


def test_the_share_is_per_thread_and_never_above_the_process_cores(cores):
    cores.set_cores(4)
    assert cores.kernel_threads() == 4
    seen = {}

    def other():
        cores.set_kernel_threads(2)
        seen["other"] = cores.kernel_threads()

    t = threading.Thread(target=other)
    t.start()
    t.join()
    assert seen["other"] == 2 and cores.kernel_threads() == 4  # the other thread's share stays its own
    cores.set_kernel_threads(8)
    assert cores.kernel_threads() == 4
    cores.set_kernel_threads(1)
    assert cores.kernel_threads() == 1


class _IdlePass:
    """What PassWorker needs of a pass, for a worker that is stopped before its first item."""

    def __init__(self, noise):
        self.noise = noise

    def end_walks(self):
        pass


def test_a_batch_workers_share_of_the_cores_reaches_its_passes(cores):
    cores.set_cores(8)
    executors._init_worker(threading.Event(), 2)
    assert cores.cores() == 2
    stop = threading.Event()
    stop.set()  # the workers' threads return at once
    started = workers.start_workers([_IdlePass("none"), _IdlePass("gaussian")], concurrent=True, stop=stop)
    serial = workers.start_workers([_IdlePass("none")], concurrent=False, stop=stop)
    for w in started + serial:
        w.thread.join()
    assert [w.threads for w in started] == [1, 1] and serial[0].threads == 2


def _map_after(threads: int):
    kernel_threads.set_kernel_threads(threads)
    rng = np.random.default_rng(7)
    m = OccupancyMap(resolution=0.25, max_range=10.0)
    out = []
    for s in range(2):
        origin = np.array([0.7 * s, 0.2, 1.0])
        probe = m.probe_rays(origin, rng.normal(size=(600, 3)))
        m.integrate(origin, origin + rng.normal(size=(6000, 3)) * [5.0, 5.0, 1.0])
        out.append((probe.expected_gain, probe.block_keys, m.realized_gain(probe)))
    n = m.n_blocks
    return out, m._pool.block_keys[:n].copy(), m._pool.log_odds[:n].copy()


def test_the_map_on_split_threads_equals_the_map_on_one(cores):
    cores.set_cores(4)
    result = {}
    for threads in (1, 4):  # on a thread of its own: the share is thread-local
        t = threading.Thread(target=lambda n=threads: result.__setitem__(n, _map_after(n)))
        t.start()
        t.join()
    (steps_1, keys_1, lo_1), (steps_4, keys_4, lo_4) = result[1], result[4]
    np.testing.assert_array_equal(keys_1, keys_4)
    np.testing.assert_array_equal(lo_1, lo_4)
    for a, b in zip(steps_1, steps_4):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
