"""compile_helper: after the helper a run compiles none of the map's kernels; a run ends its helper.

Each child process gets NUMBA_CACHE_DIR set to a folder of the test's own, empty at first, so that what
it compiles does not depend on what the package's __pycache__ holds (the two pass layouts' runs share
one such folder: see the test).
"""

import json
import os
import subprocess
import sys
import time

import pytest
from cli_helpers import REPO, SAMPLE

from m3ed_eval import compile_helper, kernel_cache
from m3ed_eval.config import RunConfig

# A run of the CLI in this process that lists, on its last stdout line, the numba kernels it compiled.
RUN_LISTING_COMPILES = r"""
import json, sys
from numba.core import event
compiled = []
class Listener(event.Listener):
    def on_start(self, e):
        f = e.data["dispatcher"].py_func
        compiled.append(f.__module__ + "." + f.__qualname__)
    def on_end(self, e):
        pass
event.register("numba:compile", Listener())
from m3ed_eval.cli import main
try:
    main(sys.argv[1:])
except SystemExit as done:
    assert not done.code, done.code
print(json.dumps(sorted(set(compiled))))
"""


def _env(cache_dir, threads: int) -> dict:
    return dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), NUMBA_NUM_THREADS=str(threads), PYTHONPATH=str(REPO))


def _sample_run(out, *options) -> list[str]:
    """The CLI arguments of a 3-scan run of the committed sample into `out`."""
    return ["-q", "run", str(SAMPLE), "--stop", "3", *options, "--out", str(out)]


def _helper_then_run(cache_dir, noise: list[str], concurrently: bool, out) -> tuple[list[str], str]:
    """The helper for a run of these passes, then the run on the cache it filled: the kernels the run
    compiled, and its stderr."""
    config = RunConfig().replace(noise=noise).checked()
    env = _env(cache_dir, threads=2)
    args = compile_helper.helper_args(config, concurrently)
    helper = subprocess.run(
        [sys.executable, "-m", "m3ed_eval.compile_helper", *args, str(os.getpid())], env=env, timeout=600
    )
    assert helper.returncode == 0
    run = _sample_run(out, "--noise", ",".join(noise))
    done = subprocess.run(
        [sys.executable, "-c", RUN_LISTING_COMPILES, *run], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.splitlines()[-1]), done.stderr


def test_after_the_helper_a_run_compiles_none_of_the_maps_kernels(tmp_path, monkeypatch):
    """Both pass layouts on one cache (a cold compile is the suite's dearest step): three concurrent
    passes on 1 thread each first, then one pass walking ahead on 2 threads, whose helper must compile
    what the first pair did not (the walk ahead's dry-run kernels and the 2-thread chunked calls: six
    kernels, measured). So the second layout is checked for those six only; a kernel both layouts use
    that its helper skipped would go unseen (both helpers call integrate_small_scans, which
    integrates the first scan and probes as any pass does)."""
    monkeypatch.setattr("m3ed_eval.kernel_threads.cores", lambda: 2)  # as the children's NUMBA_NUM_THREADS
    cache = tmp_path / "cache"
    compiled, stderr = _helper_then_run(cache, ["none", "gaussian", "impulse"], True, tmp_path / "three")
    assert compiled, "the run compiled nothing: the decoder at least is the run's own"
    assert [k for k in compiled if k.startswith("m3ed_eval.mapping.")] == []
    # the helper alone does not make the cache read as filled: the run still says it compiles, once
    assert stderr.count(kernel_cache.COMPILING_NOTE) == 1, stderr
    assert list(cache.rglob("gains.realized_from_record-*.nbi")), "no index for the realized gain"
    compiled, _ = _helper_then_run(cache, ["none"], False, tmp_path / "one")
    assert [k for k in compiled if k.startswith("m3ed_eval.mapping.")] == []
    later = subprocess.run(  # a later run, on the cache these filled, says nothing of compiling
        [sys.executable, "-m", "m3ed_eval.cli", *_sample_run(tmp_path / "later")],
        env=_env(cache, threads=2), capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert later.returncode == 0 and "compiling" not in later.stderr, later.stderr


def test_helper_args_follow_the_map_options_and_the_passes_share():
    config = RunConfig().replace(noise=["none"], no_return_free=True, discretize=True).checked()
    threads, no_return_free, discretize, walk_ahead = compile_helper.helper_args(config, concurrently=False)
    assert (no_return_free, discretize, walk_ahead) == ("1", "1", "1")
    three = RunConfig().replace(noise=["none", "gaussian", "impulse"]).checked()
    shared = compile_helper.helper_args(three, concurrently=True)
    assert int(shared[0]) == max(1, int(threads) // 3) and shared[3] == "0"  # concurrent passes do not walk ahead


def test_a_run_on_an_empty_cache_starts_a_helper_and_ends_it(tmp_path, monkeypatch):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))  # the helper's cache: empty
    monkeypatch.setattr(kernel_cache, "kernels_cached", lambda: False)
    monkeypatch.setattr("m3ed_eval.kernel_threads.cores", lambda: 2)
    with compile_helper.helping(RunConfig().checked(), concurrently=True) as helper:
        assert helper is not None and "m3ed_eval.compile_helper" in helper.args
        time.sleep(0.2)
        assert helper.poll() is None  # still compiling when the (short) run ends
    assert helper.returncode is not None  # ended and reaped, not left to compile on after its run
    if os.path.isdir("/proc/self"):
        assert not os.path.exists(f"/proc/{helper.pid}")


def _ended(pid: int) -> bool:
    """The process is gone, or a zombie nobody reaped yet (its code no longer runs)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except OSError:
        return True


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads process states through /proc")
def test_a_helper_whose_run_was_killed_ends_on_its_own(tmp_path):
    # a "run" that starts a helper and exits at once without stopping it, as a killed run would
    start_and_leave = (
        "import os, subprocess, sys; "
        "p = subprocess.Popen([sys.executable, '-m', 'm3ed_eval.compile_helper', '1', '0', '0', '0', str(os.getpid())]); "
        "print(p.pid)"
    )
    env = _env(tmp_path / "cache", threads=1)
    done = subprocess.run([sys.executable, "-c", start_and_leave], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    helper_pid = int(done.stdout)
    deadline = time.monotonic() + 120
    while not _ended(helper_pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _ended(helper_pid), "the helper outlived its run"
    # it ended on its own account, long before it would have compiled its last kernel
    assert not list((tmp_path / "cache").rglob("gains.realized_from_record-*.nbi"))


def test_no_helper_when_switched_off(monkeypatch):
    monkeypatch.setattr(kernel_cache, "kernels_cached", lambda: False)
    monkeypatch.setattr("m3ed_eval.kernel_threads.cores", lambda: 2)
    monkeypatch.setenv(compile_helper.ENV_SWITCH, "0")
    assert compile_helper.start(RunConfig().checked(), concurrently=True) is None


def test_no_helper_on_one_core_or_a_filled_cache(monkeypatch):
    monkeypatch.setattr(kernel_cache, "kernels_cached", lambda: False)
    monkeypatch.setattr("m3ed_eval.kernel_threads.cores", lambda: 1)
    assert compile_helper.start(RunConfig().checked(), concurrently=True) is None
    monkeypatch.setattr(kernel_cache, "kernels_cached", lambda: True)
    monkeypatch.setattr("m3ed_eval.kernel_threads.cores", lambda: 2)
    assert compile_helper.start(RunConfig().checked(), concurrently=True) is None
