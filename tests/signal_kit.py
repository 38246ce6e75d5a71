"""A signal delivered as if it had arrived while the main thread ran lock code (a frame of a thread
blocked in Queue.get), for tests that use conftest's `signal_handlers` (the CLI's handlers installed)."""

import contextlib
import queue
import signal
import sys
import threading
import time

from m3ed_eval import interrupts


@contextlib.contextmanager
def thread_blocked_in_a_queue():
    """A thread blocked in Queue.get (inside threading.Condition.wait): its innermost frame."""
    q: queue.Queue = queue.Queue()
    thread = threading.Thread(target=q.get, daemon=True)
    thread.start()
    frame = innermost_frame_once_in(thread, "wait")
    assert frame.f_globals["__name__"] == "threading"
    try:
        yield frame
    finally:
        q.put(None)
        thread.join()


def innermost_frame_once_in(thread, function_name: str, timeout_s: float = 10):
    """`thread`'s innermost frame, once it runs the function of that name (asserted within timeout_s)."""
    deadline = time.monotonic() + timeout_s
    frame = None
    while time.monotonic() < deadline and (frame is None or frame.f_code.co_name != function_name):
        time.sleep(0.001)
        frame = sys._current_frames().get(thread.ident)
    assert frame is not None and frame.f_code.co_name == function_name, frame
    return frame


def deliver(signum, frame) -> None:
    """The installed handler called as on `signum` arriving while `frame` runs: in lock code it must not raise."""
    try:
        signal.getsignal(signum)(signum, frame)
    except KeyboardInterrupt as exc:  # pytest would stop the whole session on it
        raise AssertionError(f"raised inside lock code: {exc!r}") from None


def hold_back(signum, retry_timer: bool = False) -> None:
    """`signum` as if it had arrived in lock code: held back, to be raised at the next safe point.
    Without `retry_timer` no 5 ms retry can land outside the test's pytest.raises (pytest would stop
    the whole session on a KeyboardInterrupt): only the waiting loops raise it."""
    if not retry_timer:
        without_retry_timer()
    with thread_blocked_in_a_queue() as frame:
        deliver(signum, frame)


def without_retry_timer() -> None:
    """Only the waiting loops raise a held signal from now on (the test shows that they do)."""
    signal.signal(signal.SIGALRM, signal.SIG_IGN)


def nothing_held() -> bool:
    """Whether raise_pending() raises nothing (a KeyboardInterrupt would stop pytest's whole session)."""
    try:
        interrupts.raise_pending()
    except KeyboardInterrupt:
        return False
    return True
