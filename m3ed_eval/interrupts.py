"""How a signal ends a run: the first SIGINT, SIGTERM or SIGHUP is raised in the main thread as Ctrl-C
is, but never inside the Python code that keeps a lock's state (threading, queue, ...), which it would break.

A handler's exception lands between any two bytecodes. Inside `threading.Condition.wait` (under every
`queue.Queue` get or put) that can leave the lock released when its `with` block releases it again:
"RuntimeError: release unlocked lock" instead of an orderly end. Such a signal is held back and raised
at the next safe point: the main thread's waiting loops call raise_pending() between their short waits,
and a 5 ms timer (SIGALRM) retries while the main thread runs other code.
"""

from __future__ import annotations

import contextlib
import signal
import threading

from .errors import Terminated

ENDING_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
RETRY_S = 0.005
# the longest single wait of a waiting loop: between two, the main thread raises a held signal
# (raise_pending()) and any thread looks whether its run has stopped
WAIT_POLL_S = 0.1
# Packages whose Python code holds a lock across bytecodes (a Condition's wait, a Queue's get, tqdm's
# pair of write locks): a signal found running any of their frames is held back.
LOCK_KEEPING_PACKAGES = frozenset({"threading", "queue", "concurrent", "multiprocessing", "tqdm"})

_pending: int | None = None  # a signal received but not raised yet
_ended = False  # the first ending signal has arrived
_deferring = 0  # inside signals_deferred(): nothing is raised


def end_like_ctrl_c_on(signums=ENDING_SIGNALS) -> None:
    """SIGINT/SIGTERM/SIGHUP (Ctrl-C, kill, timeout, schedulers) end a run alike: summary kept,
    marked incomplete. Only in the main thread, and only where no one else installed a handler."""
    if threading.current_thread() is not threading.main_thread():
        return
    for signum in signums:
        # respect a handler someone else installed (or an ignored signal, as nohup leaves SIGHUP)
        if signal.getsignal(signum) in (signal.SIG_DFL, signal.default_int_handler, None):
            signal.signal(signum, _end_on_first_signal)
    if hasattr(signal, "setitimer") and signal.getsignal(signal.SIGALRM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGALRM, _retry)


def _end_on_first_signal(signum, frame) -> None:
    """The first SIGINT, SIGTERM or SIGHUP ends the process as Ctrl-C does; from then on these
    signals are ignored, so that a second one cannot cut short the summary being saved (or the
    exit after it): the process ends with the first signal's code."""
    global _pending, _ended
    if _ended:  # a second one, arrived before this one's handler had set the others aside
        return
    _ended = True
    for other in ENDING_SIGNALS:
        # a handler that does nothing, not SIG_IGN: a second signal already on its way when this
        # one is set would find SIG_IGN and make Python print "Signal N ignored due to race condition"
        signal.signal(other, _ignore)
    _pending = signum
    _raise_where_safe(frame)


def _retry(signum, frame) -> None:
    _raise_where_safe(frame)


def _raise_where_safe(frame) -> None:
    if _pending is None or _deferring:
        return
    if in_lock_code(frame):
        if signal.getsignal(signal.SIGALRM) is _retry:
            signal.setitimer(signal.ITIMER_REAL, RETRY_S)
        return
    raise_pending()


def in_lock_code(frame) -> bool:
    """Whether `frame` runs code of LOCK_KEEPING_PACKAGES, or code they called: the frames from
    `frame` out to the first of this package's own are looked at, so that the package's code run
    under a lock package's frame (a loop over tqdm(...)) is not taken for lock code."""
    while frame is not None:
        package = (frame.f_globals.get("__name__") or "").partition(".")[0]
        if package == _OWN_PACKAGE:
            return False
        if package in LOCK_KEEPING_PACKAGES:
            return True
        frame = frame.f_back
    return False


_OWN_PACKAGE = __name__.partition(".")[0]


def raise_pending() -> None:
    """Raise the signal held back (KeyboardInterrupt for SIGINT, else Terminated), if there is one
    and this is the main thread: the main thread's waiting loops call this between their waits."""
    global _pending
    if _pending is None or _deferring or threading.current_thread() is not threading.main_thread():
        return
    signum, _pending = _pending, None
    if signal.getsignal(signal.SIGALRM) is _retry:  # only our own retry timer
        signal.setitimer(signal.ITIMER_REAL, 0)
    raise KeyboardInterrupt if signum == signal.SIGINT else Terminated(signum)


@contextlib.contextmanager
def signals_deferred():
    """SIGINT, SIGTERM and SIGHUP are held back (dropped: the run is ending anyway) while a run cut
    short saves what it can; the handlers before are back afterwards. Only the main thread can.

    A first signal that still got through (while the handlers were being swapped) is dropped too,
    and the next one ends the process as a first one does. One held back before is raised by the
    next waiting loop (in-process batch jobs: the next job's).
    """
    global _deferring, _pending, _ended
    ended_before = _ended
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    # counted first and last: signal.signal runs the handlers of signals already arrived, and a
    # retry timer's must not raise a held signal while the handlers are being swapped
    _deferring += 1
    held = {signum: signal.getsignal(signum) for signum in ENDING_SIGNALS}
    try:
        for signum, handler in held.items():
            if handler not in (signal.SIG_IGN, None):
                signal.signal(signum, _ignore)
        yield
    finally:
        for signum, handler in held.items():
            if handler is not None:
                signal.signal(signum, handler)
        if _deferring == 1 and _ended and not ended_before:
            _pending, _ended = None, False
        _deferring -= 1


def _ignore(signum, frame) -> None:
    """A signal once the run is ending (a second one, or one while the summary is written): nothing to do."""
