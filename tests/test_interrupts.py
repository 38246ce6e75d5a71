"""A signal is raised in the main thread only outside the Python code that keeps a lock's state: held
back inside threading's or queue's code, raised by the next waiting loop or a short timer, never breaking a lock."""

import signal
import sys
import threading
import time
import types

import pytest
from signal_kit import hold_back, innermost_frame_once_in, nothing_held, thread_blocked_in_a_queue
from tqdm import tqdm

from m3ed_eval import interrupts
from m3ed_eval.errors import Terminated
from m3ed_eval.run import workers


def test_lock_code_is_threadings_and_its_callers_frames_not_ours():
    with thread_blocked_in_a_queue() as frame:
        assert interrupts.in_lock_code(frame)
        assert interrupts.in_lock_code(frame.f_back)  # queue.get, which called it
    assert not interrupts.in_lock_code(sys._getframe())


def test_our_code_run_inside_a_loop_over_tqdm_is_not_lock_code():
    """A decoder's loop `for sweep in progress(...)` runs the package's code under tqdm's __iter__."""
    stop = threading.Event()
    pass_worker = types.SimpleNamespace(fed=0, stop=stop)

    def items():
        workers.PassWorker.wait_fed(pass_worker, 1)  # the package's own code, sleeping until stop
        yield 1

    thread = threading.Thread(target=lambda: list(tqdm(items(), disable=True)), daemon=True)
    thread.start()
    try:
        frame = innermost_frame_once_in(thread, "wait_fed")
        assert any(f.f_globals.get("__name__", "").startswith("tqdm") for f in _callers(frame))
        assert not interrupts.in_lock_code(frame)
    finally:
        stop.set()
        thread.join()


def _callers(frame):
    while frame is not None:
        yield frame
        frame = frame.f_back


def test_a_first_signal_taken_while_deferring_is_dropped_and_the_next_one_ends_the_run(signal_handlers):
    handler = signal.getsignal(signal.SIGTERM)
    with interrupts.signals_deferred():
        handler(signal.SIGTERM, sys._getframe())  # as if it came while the handlers were swapped
        interrupts.raise_pending()
    assert nothing_held()  # dropped
    with pytest.raises(KeyboardInterrupt):
        signal.getsignal(signal.SIGINT)(signal.SIGINT, sys._getframe())


def test_raising_a_held_signal_leaves_another_owners_alarm_armed(signal_handlers):
    signal.signal(signal.SIGALRM, lambda signum, frame: None)  # someone else's SIGALRM
    signal.setitimer(signal.ITIMER_REAL, 30)
    hold_back(signal.SIGTERM, retry_timer=True)  # the retry timer is not ours to use here
    with pytest.raises(Terminated):
        interrupts.raise_pending()
    assert signal.getitimer(signal.ITIMER_REAL)[0] > 0


@pytest.mark.parametrize("signum,raised", [(signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, Terminated)])
def test_a_signal_in_our_code_is_raised_at_once(signal_handlers, signum, raised):
    with pytest.raises(raised) as caught:
        signal.getsignal(signum)(signum, sys._getframe())
    assert getattr(caught.value, "signum", signal.SIGINT) == signum
    for other in interrupts.ENDING_SIGNALS:  # the first one only: the others do nothing from now on
        signal.getsignal(other)(other, sys._getframe())


def test_a_signal_in_lock_code_is_held_until_the_main_threads_next_wait_loop(signal_handlers):
    hold_back(signal.SIGTERM)
    other = threading.Thread(target=interrupts.raise_pending)  # only the main thread raises it
    other.start()
    other.join()
    with pytest.raises(Terminated) as caught:
        interrupts.raise_pending()
    assert caught.value.signum == signal.SIGTERM
    interrupts.raise_pending()  # raised once


def test_a_held_signal_is_raised_by_the_timer_once_the_main_thread_left_lock_code(signal_handlers):
    hold_back(signal.SIGHUP, retry_timer=True)
    with pytest.raises(Terminated) as caught:
        time.sleep(60)  # no waiting loop here: the retry timer raises it in this frame
    assert caught.value.signum == signal.SIGHUP


def test_nothing_is_raised_while_signals_are_deferred(signal_handlers):
    hold_back(signal.SIGINT)
    with interrupts.signals_deferred():
        interrupts.raise_pending()
        signal.raise_signal(signal.SIGALRM)  # a retry timer firing meanwhile does not raise either
    with pytest.raises(KeyboardInterrupt):
        interrupts.raise_pending()


# Where a handler raising inside Condition.wait (under every Queue get or put) breaks its lock: the
# signal arrives as wait enters the method that takes the lock back, or as it returns from the one
# that let it go (a profile hook raises it at that point). Raised there, the `with` block's exit
# releases a lock no one holds: "RuntimeError: release unlocked lock".
BREAKING_POINTS = {
    "taking the lock back": ("call", "_acquire_restore"),
    "having let it go": ("return", "_release_save"),
}


@pytest.mark.parametrize("point", BREAKING_POINTS)
def test_a_signal_at_a_lock_breaking_point_of_a_wait_is_raised_after_it_with_the_lock_whole(signal_handlers, point):
    event_wanted, method = BREAKING_POINTS[point]
    code = getattr(threading.Condition, method).__code__
    hit = []

    def profile(frame, event, arg):
        if event == event_wanted and frame.f_code is code:
            sys.setprofile(None)
            hit.append(True)
            signal.raise_signal(signal.SIGTERM)

    cond = threading.Condition(threading.Lock())
    raised = None
    sys.setprofile(profile)
    try:
        with cond:
            cond.wait(0)
    except BaseException as exc:  # what a broken lock raises is the failure shown
        raised = exc
    finally:
        sys.setprofile(None)
    assert hit and raised is None and not cond._lock.locked(), repr(raised)
    with pytest.raises(Terminated):
        interrupts.raise_pending()  # the waiting loop's next look
