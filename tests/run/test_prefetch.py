"""The prefetching reader: bounded read-ahead, errors handed over unchanged, and a clean stop."""

import functools
import queue
import signal
import threading
import time

import pytest
from signal_kit import hold_back, without_retry_timer

from m3ed_eval.errors import InputError, Terminated
from m3ed_eval.run.prefetch import Prefetcher, join_interruptibly, put_unless_stopped


def test_items_come_in_order_and_the_queue_never_holds_more_than_its_bound():
    made = []

    def items():
        for i in range(200):
            made.append(i)
            yield i

    stream = Prefetcher(items(), depth=3)
    got = []
    for item in stream:
        got.append(item)
        if item % 10 == 0:
            time.sleep(0.01)  # a slow consumer: the worker fills the queue and waits
        # made so far: what was consumed, what waits in the queue, and the one in the worker's hand
        assert len(made) <= len(got) + 3 + 1
    assert got == list(range(200))
    assert 1 <= stream.max_held <= 3


def test_an_error_on_the_worker_reaches_the_consumer_unchanged():
    error = InputError("seq_data.h5:/ouster/data[2]: truncated packet")

    def items():
        yield 0
        yield 1
        raise error

    stream = Prefetcher(items(), depth=2)
    assert next(stream) == 0 and next(stream) == 1
    with pytest.raises(InputError) as info:
        next(stream)
    assert info.value is error


def test_close_stops_the_worker_after_its_current_item():
    made = []
    endless_started = threading.Event()

    def endless():
        i = 0
        while True:
            endless_started.set()
            made.append(i)
            yield i
            i += 1

    stream = Prefetcher(endless(), depth=2)
    assert next(stream) == 0
    endless_started.wait(5)
    stream.close()
    count = len(made)
    time.sleep(0.2)
    assert len(made) == count and not stream._thread.is_alive()


def test_depth_must_be_a_positive_integer():
    with pytest.raises(ValueError):
        Prefetcher(iter(()), depth=0)


def _nothing_until(release):
    release.wait(60)
    yield 1


def _full_queue():
    full = queue.Queue(maxsize=1)
    full.put(0)
    return full


def _thread_waiting_for(release):
    thread = threading.Thread(target=release.wait, daemon=True)
    thread.start()
    return thread


# each makes a wait that lasts until `release` is set (a put: its stop event)
WAITS = {
    "the consumer waiting for an item": lambda release: functools.partial(next, Prefetcher(_nothing_until(release))),
    "a put waiting for room": lambda release: functools.partial(put_unless_stopped, _full_queue(), 1, release),
    "a join of a running thread": lambda release: functools.partial(join_interruptibly, _thread_waiting_for(release)),
}


@pytest.mark.parametrize("wait", WAITS)
def test_a_held_signal_is_raised_by_the_main_threads_waiting_loop(signal_handlers, wait):
    """A signal held back from lock code (m3ed_eval.interrupts), with no retry timer: the loop raises
    it between its short waits, instead of waiting on (here until the test gives up, and fails)."""
    without_retry_timer()
    release = threading.Event()
    give_up = threading.Timer(20, release.set)
    give_up.start()
    waiting = WAITS[wait](release)
    hold_back(signal.SIGTERM)
    try:
        with pytest.raises(Terminated):
            waiting()
    finally:
        release.set()
        give_up.cancel()
