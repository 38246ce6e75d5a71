"""Where the wall and CPU time of an `apgame-eval run` go, per thread and per function, kernels included.

Run: python benchmarks/profile_run.py [--top N] DATA_H5 [run options...]   (e.g. --serial-passes, --noise none)
With NUMBA_CACHE_DIR=$(mktemp -d) it also lists what numba compiled, kernel by kernel (the cold start).
"""

from __future__ import annotations

import functools
import inspect
import os
import queue
import sys
import threading
import time
import types
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

_CLOCK = time.perf_counter
_CPU = time.thread_time  # this thread's CPU: a kernel's other workers (the kernel threads) are not in it


class Timers:
    """Per-thread stacks of timed calls: each call's own (exclusive) wall time goes to its label.

    A frame's own time is its elapsed time minus that of the timed calls made inside it, so the
    labels of one thread add up to the thread's timed wall time exactly; what is left of a
    thread's lifetime outside any timed call is the thread's root label's own time.
    """

    def __init__(self):
        self.local = threading.local()
        self.lock = threading.Lock()
        self.own_s = defaultdict(float)  # (thread name, label) -> own wall seconds
        self.calls = defaultdict(int)
        self.own_cpu_s = defaultdict(float)  # (thread name, label) -> own CPU seconds of the calling thread
        self.thread_cpu_s = defaultdict(float)  # thread name -> CPU seconds of its root calls
        self.thread_wall_s = defaultdict(float)
        self.thread_runnable_s = defaultdict(float)  # thread name -> seconds runnable, waiting for a core
        self.task_cpu_s = {}  # native thread id -> CPU seconds, the latest read (threads end)
        self.native_ids = {}  # native thread id -> thread name

    def wrap(self, func, label):
        timers = self

        @functools.wraps(func)
        def timed(*args, **kwargs):
            local = timers.local
            stack = getattr(local, "stack", None)
            root = not stack
            if root:
                stack = local.stack = []
                sched0 = _schedstat()
            t0, c0 = _CLOCK(), _CPU()
            stack.append([0.0, 0.0])
            try:
                return func(*args, **kwargs)
            finally:
                elapsed, cpu = _CLOCK() - t0, _CPU() - c0
                child_wall, child_cpu = stack.pop()
                key = (threading.current_thread().name, label)
                with timers.lock:
                    timers.own_s[key] += elapsed - child_wall
                    timers.own_cpu_s[key] += cpu - child_cpu
                    timers.calls[key] += 1
                    if root:
                        timers.thread_wall_s[key[0]] += elapsed
                        timers.thread_cpu_s[key[0]] += cpu
                        on_cpu, runnable = (b - a for a, b in zip(sched0, _schedstat()))
                        timers.thread_runnable_s[key[0]] += runnable
                        timers.native_ids[threading.get_native_id()] = key[0]
                        # threads a library started for this thread may end with it: their CPU is read now
                        for tid, task_cpu in _task_cpu_s().items():
                            timers.task_cpu_s[tid] = max(timers.task_cpu_s.get(tid, 0.0), task_cpu)
                if stack:
                    stack[-1][0] += elapsed
                    stack[-1][1] += cpu

        timed.__wrapped_by_profiler__ = True
        return timed


def _schedstat() -> tuple[float, float]:
    """(seconds on a core, seconds runnable but waiting for one) of the calling thread, from the kernel."""
    try:
        with open("/proc/thread-self/schedstat") as fh:
            on_cpu_ns, waiting_ns, _ = fh.read().split()
    except OSError:
        return 0.0, 0.0
    return int(on_cpu_ns) / 1e9, int(waiting_ns) / 1e9


class CompileTimes:
    """Seconds numba spent compiling each function (its own share: callees compiled inside it are theirs)."""

    def __init__(self):
        from numba.core import event

        self.own_s = defaultdict(float)
        self.signatures = defaultdict(int)
        self._stack = []
        timer = self

        class Listener(event.Listener):
            def on_start(self, ev):
                f = ev.data["dispatcher"].py_func
                timer._stack.append([time.perf_counter(), 0.0, f"{f.__module__}.{f.__qualname__}"])

            def on_end(self, ev):
                t0, child, name = timer._stack.pop()
                elapsed = time.perf_counter() - t0
                timer.own_s[name] += elapsed - child
                timer.signatures[name] += 1
                if timer._stack:
                    timer._stack[-1][1] += elapsed

        event.register("numba:compile", Listener())

    def report(self, top: int) -> None:
        if not self.own_s:
            return
        total = sum(self.own_s.values())
        print(f"\nnumba compiled for {total:.2f} s (a warm cache compiles nothing); own seconds, signatures:")
        for name, s in sorted(self.own_s.items(), key=lambda kv: -kv[1])[:top]:
            print(f"  {s:7.2f} {self.signatures[name]:3d}  {name}")


def _is_dispatcher(obj) -> bool:
    from numba.core.registry import CPUDispatcher

    return isinstance(obj, CPUDispatcher)


def _defines_kernels(mod) -> bool:
    return any(_is_dispatcher(v) and v.py_func.__module__ == mod.__name__ for v in vars(mod).values())


class _KernelModule(types.ModuleType):
    """A stand-in for a kernel module in the namespace of a Python caller: its kernels timed, the rest as is."""

    def __init__(self, mod, wrapped):
        super().__init__(mod.__name__, mod.__doc__)
        self.__dict__.update(vars(mod))
        self.__dict__.update(wrapped)


def instrument(timers: Timers, package: str = "m3ed_eval") -> int:
    """Time every Python function and method of the package, and every numba kernel where Python calls it.

    A kernel module's own namespace is left alone (its kernels resolve the kernels they call there
    when numba compiles them); a kernel is timed in the namespaces of the Python modules that import
    it, by name or through its module (replaced by a _KernelModule). Returns the count of wrapped
    callables.
    """
    mods = [m for name, m in sorted(sys.modules.items()) if name.startswith(package) and m is not None]
    done = {}

    def timed(obj, label):
        if id(obj) not in done:
            done[id(obj)] = timers.wrap(obj, label)
        return done[id(obj)]

    def plain(f):
        return (
            isinstance(f, types.FunctionType)
            and not inspect.isgeneratorfunction(f)
            and f.__module__.startswith(package)
        )

    kernel_mods = {m.__name__ for m in mods if _defines_kernels(m)}
    for mod in mods:
        short = mod.__name__.removeprefix(package + ".")
        for name, value in list(vars(mod).items()):
            if plain(value):
                setattr(mod, name, timed(value, f"{value.__module__.removeprefix(package + '.')}.{value.__name__}"))
            elif isinstance(value, type) and value.__module__ == mod.__name__:
                _instrument_class(value, timed, short)
            elif mod.__name__ in kernel_mods:
                continue  # a kernel module's globals are its kernels' globals: untouched
            elif _is_dispatcher(value):
                f = value.py_func
                setattr(mod, name, timed(value, f"kernel {f.__module__.removeprefix(package + '.')}.{f.__name__}"))
            elif isinstance(value, types.ModuleType) and value.__name__ in kernel_mods:
                kmod = value.__name__.removeprefix(package + ".")
                wrapped = {
                    k: timed(v, f"kernel {kmod}.{k}")
                    for k, v in vars(value).items()
                    if _is_dispatcher(v) and v.py_func.__module__ == value.__name__
                }
                setattr(mod, name, _KernelModule(value, wrapped))
    return len(done)


def _instrument_class(cls, timed, short):
    for name, raw in list(vars(cls).items()):
        if name.startswith("__") and name not in ("__call__", "__next__", "__enter__", "__exit__"):
            continue
        label = f"{short}.{cls.__name__}.{name}"
        if isinstance(raw, staticmethod):
            setattr(cls, name, staticmethod(timed(raw.__func__, label)))
        elif isinstance(raw, property) and raw.fget is not None:
            setattr(cls, name, property(timed(raw.fget, label), raw.fset, raw.fdel, raw.__doc__))
        elif isinstance(raw, types.FunctionType) and not inspect.isgeneratorfunction(raw):
            setattr(cls, name, timed(raw, label))


def instrument_waits(timers: Timers) -> None:
    """Blocking hand-offs between the threads, under their own labels."""
    queue.Queue.get = timers.wrap(queue.Queue.get, "wait: queue.get")
    queue.Queue.put = timers.wrap(queue.Queue.put, "wait: queue.put")
    time.sleep = timers.wrap(time.sleep, "wait: time.sleep")
    threading.Thread.join = timers.wrap(threading.Thread.join, "wait: Thread.join")


def _task_cpu_s() -> dict[int, float]:
    """CPU seconds (user + system) of every live thread of this process, by native id."""
    tick = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[int(tid)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def _group(thread: str) -> str:
    return "pass threads" if thread.startswith("pass-") else thread


def report(timers: Timers, run_wall_s: float, scan_passes: int, cpu_before: dict, top: int) -> None:
    per = 1e3 / max(scan_passes, 1)
    by_group = defaultdict(float)
    rows = defaultdict(lambda: [0.0, 0, 0.0])
    for (thread, label), s in timers.own_s.items():
        group = _group(thread)
        by_group[group] += s
        row = rows[(group, label)]
        row[0] += s
        row[1] += timers.calls[(thread, label)]
        row[2] += timers.own_cpu_s[(thread, label)]
    print(f"\nrun wall {run_wall_s:.2f} s, {scan_passes} scan-passes: {run_wall_s * per:.1f} ms of wall a scan-pass")
    print("\nWall time by thread group (ms per scan-pass; a group's threads add up, they ran side by side)")
    for group, total in sorted(by_group.items(), key=lambda kv: -kv[1]):
        items = sorted(((s, n, c, label) for (g, label), (s, n, c) in rows.items() if g == group), reverse=True)
        shown = items[:top]
        named = sum(item[0] for item in shown)
        print(f"\n{group}: {total * per:.1f} ms (the top {len(shown)} labels: {100 * named / total:.1f}%)")
        print(f"  {'wall ms':>9} {'share':>6} {'CPU ms':>8} {'calls':>7}  label")
        for s, n, c, label in shown:
            print(f"  {s * per:9.2f} {100 * s / total:5.1f}% {c * per:8.2f} {n:7d}  {label}")
        rest = total - named
        if rest > 0:
            print(f"  {rest * per:9.2f} {100 * rest / total:5.1f}% {'':16}  ({len(items) - len(shown)} more labels)")
    print("\nEach thread's wall time: on a core, runnable but waiting for a core, blocked (ms per scan-pass)")
    print(f"  {'wall':>8} {'on CPU':>8} {'waiting':>8} {'blocked':>8}  thread")
    for name in sorted(timers.thread_wall_s):
        wall, cpu, waiting = timers.thread_wall_s[name], timers.thread_cpu_s[name], timers.thread_runnable_s[name]
        blocked = wall - cpu - waiting
        print(f"  {wall * per:8.1f} {cpu * per:8.1f} {waiting * per:8.1f} {blocked * per:8.1f}  {name}")
    after = dict(timers.task_cpu_s)
    for tid, task_cpu in _task_cpu_s().items():
        after[tid] = max(after.get(tid, 0.0), task_cpu)
    python_threads = set(timers.native_ids)
    numba_cpu = sum(v - cpu_before.get(t, 0.0) for t, v in after.items() if t not in python_threads)
    total_cpu = sum(os.times()[:2]) - cpu_before.get("process", 0.0)
    print("\nCPU time (ms per scan-pass)")
    cpu_groups = defaultdict(float)
    for name, s in timers.thread_cpu_s.items():
        cpu_groups[_group(name)] += s
    for group, s in sorted(cpu_groups.items(), key=lambda kv: -kv[1]):
        print(f"  {s * per:10.1f}  {group} (its own CPU)")
    print(
        f"  {numba_cpu * per:10.1f}  threads not started by Python (a library's own; the kernels run on Python threads)"
    )
    rest = total_cpu - numba_cpu - sum(cpu_groups.values())
    print(f"  {rest * per:10.1f}  the rest (threads that ended unseen, untimed code)")
    print(f"  {total_cpu * per:10.1f}  the process, from the run's start ({total_cpu / run_wall_s:.2f} cores busy)")


def main():
    args = sys.argv[1:]
    top = 25
    if args[:1] == ["--top"]:
        top, args = int(args[1]), args[2:]
    if not args or args[0].startswith("-"):
        sys.exit(__doc__.strip())
    import importlib
    import pkgutil
    import tempfile

    import m3ed_eval
    from m3ed_eval import cli

    for info in pkgutil.walk_packages(m3ed_eval.__path__, "m3ed_eval."):
        try:  # every module before instrumenting: a run imports some of them late
            importlib.import_module(info.name)
        except ImportError:
            pass  # optional third-party readers (ouster-sdk, rosbags extras)
    compile_times = CompileTimes()
    timers = Timers()
    n = instrument(timers)
    instrument_waits(timers)
    print(f"timing {n} functions, methods and kernel call sites")
    with tempfile.TemporaryDirectory(prefix="profile_run_") as tmp:
        out = Path(tmp) / "out"
        cpu_before = _task_cpu_s()
        cpu_before["process"] = sum(os.times()[:2])
        t0 = time.perf_counter()
        try:
            cli.main(["-q", "run", *args, "--out", str(out)])
        except SystemExit as exc:
            if exc.code:
                raise
        wall = time.perf_counter() - t0
        import csv

        with open(out / "timing.csv", newline="") as fh:
            scan_passes = sum(int(r["step"]) for r in csv.DictReader(fh) if r["kind"] == "pass")
    report(timers, wall, scan_passes, cpu_before, top)
    compile_times.report(top)


if __name__ == "__main__":
    main()
