"""The threads that run the noise passes: one per pass sharing the cores, or one for all of them.

Each worker takes (scan, rays) items from a bounded queue and feeds its passes; an error stops the run and is raised by the feeder.
"""

from __future__ import annotations

import queue
import threading
import time

from .. import interrupts, kernel_threads
from ..limits import PASS_QUEUE_DEPTH
from . import ahead
from .noise_pass import NoisePass
from .prefetch import join_interruptibly, put_unless_stopped


class PassWorker:
    """The thread of some passes (all of them when passes do not run concurrently): takes (scan, rays)
    items from a bounded queue and feeds them to its passes in order."""

    def __init__(self, passes: list[NoisePass], threads: int, stop: threading.Event):
        self.passes, self.threads, self.stop = passes, threads, stop
        self.error: BaseException | None = None
        self.fed = 0  # items fed to every pass of this worker
        self.queue: queue.Queue = queue.Queue(maxsize=PASS_QUEUE_DEPTH)
        self.thread = threading.Thread(target=self._work, name="pass-" + "+".join(p.noise for p in passes), daemon=True)
        self.thread.start()

    def _work(self) -> None:
        kernel_threads.set_kernel_threads(self.threads)  # thread-local: this worker's share of the cores
        try:
            while not self.stop.is_set():
                try:
                    item = self.queue.get(timeout=interrupts.WAIT_POLL_S)
                except queue.Empty:
                    continue
                if item is None:
                    for p in self.passes:
                        p.finish()
                    return
                for p in self.passes:
                    p.feed(item)
                self.fed += 1
        except BaseException as exc:
            self.error = exc
            self.stop.set()
        finally:
            for p in self.passes:
                p.end_walks()  # no walk ahead outlives its pass's thread

    def put(self, item) -> None:
        put_unless_stopped(self.queue, item, self.stop)

    def join(self) -> None:
        join_interruptibly(self.thread)

    def wait_fed(self, items: int) -> None:
        """Until this worker's passes have taken `items` items (or the run is stopping)."""
        while self.fed < items and not self.stop.is_set():
            time.sleep(0.005)
            interrupts.raise_pending()


def runs_concurrently(passes: int, concurrent: bool) -> bool:
    """Whether the passes get a thread each (else one thread runs them, one scan at a time each)."""
    return concurrent and passes > 1


def walks_ahead(candidates: int, concurrent: bool) -> bool:
    """Whether each pass walks its next scan on a thread of its own (run.ahead) while it finishes the
    current one: where one pass works at a time (one pass, or passes one after the other on one
    thread), as measured (benchmarks/README.md: passes running concurrently fill the cores already,
    and walking ahead there cost 2-5 %); not with --candidates (it prepares its scans already)."""
    return ahead.WALK_AHEAD and not candidates and not concurrent


def start_workers(passes: list[NoisePass], concurrent: bool, stop: threading.Event) -> list[PassWorker]:
    """A thread per pass sharing the cores (`concurrent`, from runs_concurrently), or one thread for all passes."""
    threads = pass_threads(len(passes), concurrent)
    if not concurrent:
        return [PassWorker(passes, threads, stop)]
    return [PassWorker([p], threads, stop) for p in passes]


def pass_threads(passes: int, concurrent: bool) -> int:
    """The threads each pass's kernels split over: the cores, shared out among concurrent passes."""
    cores = kernel_threads.cores()
    return max(1, cores // passes) if concurrent else cores


def worker_error(workers) -> BaseException | None:
    return next((w.error for w in workers if w.error is not None), None)


def raise_worker_error(workers) -> None:
    error = worker_error(workers)
    if error is not None:
        raise error
