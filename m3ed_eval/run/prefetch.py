"""Work on a background thread with a bounded queue between it and the consumer: the reader runs ahead of the map step.

`Prefetcher(items, depth)` iterates `items` on a worker thread; an error there is raised again, unchanged, by the consumer.
"""

from __future__ import annotations

import queue
import threading

from .. import interrupts

_END = object()


def put_unless_stopped(q: queue.Queue, item, stop: threading.Event) -> bool:
    """Put `item` on the bounded queue `q`, waiting for room while `stop` is not set; False if it was."""
    while not stop.is_set():
        try:
            q.put(item, timeout=interrupts.WAIT_POLL_S)
            return True
        except queue.Full:
            continue
        finally:
            interrupts.raise_pending()  # a signal held back from the queue's lock code
    interrupts.raise_pending()  # stop.is_set() is lock code too
    return False


def join_interruptibly(thread: threading.Thread) -> None:
    """Wait for `thread` in short joins, so that Ctrl-C reaches the waiting (main) thread."""
    while thread.is_alive():
        thread.join(timeout=interrupts.WAIT_POLL_S)
        interrupts.raise_pending()
    interrupts.raise_pending()  # is_alive() is lock code too


class _Failure:
    def __init__(self, exc: BaseException):
        self.exc = exc


class Prefetcher:
    """Iterate `items` on a daemon thread, at most `depth` items ahead of the consumer.

    `max_held` counts the most items ever waiting in the queue (never above `depth`). An
    exception raised by `items` is raised again by the consumer's next(), with its traceback;
    `close()` (or leaving its `with` block) stops the worker after its current item.
    """

    def __init__(self, items, depth: int = 2, name: str = "prefetch"):
        if int(depth) != depth or depth < 1:
            raise ValueError(f"prefetch depth {depth}: expected an integer >= 1")
        self.depth = int(depth)
        self.max_held = 0
        self._queue: queue.Queue = queue.Queue(maxsize=self.depth)
        self._stop = threading.Event()
        self._count_lock = threading.Lock()
        self._thread = threading.Thread(target=self._work, args=(items,), name=name, daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        if not put_unless_stopped(self._queue, item, self._stop):
            return False
        with self._count_lock:
            self.max_held = max(self.max_held, self._queue.qsize())
        return True

    def _work(self, items) -> None:
        try:
            for item in items:
                if not self._put(item):
                    return
        except BaseException as exc:
            self._put(_Failure(exc))
            return
        self._put(_END)

    def __iter__(self):
        return self

    def __next__(self):
        while True:
            try:
                item = self._queue.get(timeout=interrupts.WAIT_POLL_S)
            except queue.Empty:
                if not self._thread.is_alive() and self._queue.empty():
                    raise StopIteration from None
                continue
            finally:
                interrupts.raise_pending()  # a signal held back from the queue's lock code
            if item is _END:
                self._stop.set()
                raise StopIteration
            if isinstance(item, _Failure):
                self._stop.set()
                raise item.exc
            return item

    def close(self) -> None:
        """Stop the worker (it finishes the item it is making) and wait for it."""
        self._stop.set()
        while self._thread.is_alive():
            try:
                while True:
                    self._queue.get_nowait()
            except queue.Empty:
                pass
            self._thread.join(timeout=interrupts.WAIT_POLL_S)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
