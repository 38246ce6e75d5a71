"""Shared test helpers: run the console entry point in-process or in a child process, read the CSV files it wrote,
make one noise pass fail part-way."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from m3ed_eval.cli import main
from m3ed_eval.run import NoisePass


def exit_code(argv) -> int:
    """Run `apgame-eval ARGV` in this process (output left to the caller's capture); its exit code."""
    with pytest.raises(SystemExit) as exit_info:
        main(list(argv))
    return exit_info.value.code


def cli(argv, capsys):
    """Run `apgame-eval -q ARGV` in this process; (exit code, stdout, stderr)."""
    code = exit_code(["-q", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


REPO = Path(__file__).resolve().parents[1]  # this file sits at tests/: the checkout it tests
SAMPLE = REPO / "data_samples" / "synth_town_data.h5"  # the committed sample drive


def cli_process(args, env=None, **kwargs) -> subprocess.Popen:
    """`apgame-eval -q ARGS` started in a child process running this checkout (text stdout and stderr piped);
    env: variables set for the child on top of this process's (e.g. NUMBA_NUM_THREADS)."""
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "m3ed_eval.cli", "-q", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)  # fmt: skip


def python_run(args, env=None, **kwargs) -> subprocess.CompletedProcess:
    """`python ARGS` run to its end in a child process that imports this checkout (text stdout and stderr
    captured); env: variables set for the child on top of this process's (e.g. TMPDIR)."""
    env = {**os.environ, **(env or {}), "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, *args], env=env, capture_output=True, text=True, **kwargs)


# the CLI's own footprint (Python, numpy, numba, h5py) is a few hundred MB; every refused
# value or file the tests give would take GBs if it were allocated
PEAK_RSS_LIMIT_MB = 600

# runs the CLI as its only child, then reports the child's exit code and peak RSS (kB on Linux)
_MEASURE = (
    "import resource, subprocess, sys\n"
    "p = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
    "sys.stderr.write(p.stderr)\n"
    "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
)


def run_cli_measured(*args, timeout=300):
    """(exit code, stderr, peak RSS in MB) of `apgame-eval -q ARGS` in a fresh process."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    done = subprocess.run([sys.executable, "-c", _MEASURE, sys.executable, "-m", "m3ed_eval.cli", "-q", *args],
                          capture_output=True, text=True, env=env, timeout=timeout, check=False)  # fmt: skip
    code, rss_kb = (int(v) for v in done.stdout.split())
    return code, done.stderr, rss_kb / 1024


def rows_in(path) -> int:
    """Data rows of a CSV file being written (header not counted); -1 while it does not exist."""
    try:
        return len(Path(path).read_text().splitlines()) - 1
    except OSError:
        return -1


# report.fmt writes floats with 10 significant digits: a cell is within this relative distance
# of the value it stands for (half a unit of the 10th digit).
CSV_REL = 5e-10


def cells_tolerance(*cells):
    """Absolute tolerance of a sum or difference of CSV cells: each adds up to CSV_REL of its size."""
    return CSV_REL * sum(abs(c) for c in cells)


def read_csv(path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def csv_header(path) -> list[str]:
    with open(path, newline="", encoding="utf-8") as fh:
        return next(csv.reader(fh))


# A launcher small enough that its fork adds nothing: it runs the CLI as its only child and prints
# the child's exit code and peak RSS (kB), so that the test process's own size is not counted.
_PEAK_LAUNCHER = (
    "import resource, subprocess, sys\n"
    "p = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)\n"
    "sys.stderr.write(p.stderr)\n"
    "print(p.returncode, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
)


def cli_peak_rss(args) -> tuple[int, str, float]:
    """(exit code, stderr, peak RSS in MB) of `apgame-eval -q ARGS` run in a fresh child process."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    command = [sys.executable, "-c", _PEAK_LAUNCHER, sys.executable, "-m", "m3ed_eval.cli", "-q", *args]
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300, check=False)
    code, rss_kb = (int(v) for v in done.stdout.split())
    return code, done.stderr, rss_kb / 1024


def fail_pass_at(monkeypatch, exc, noise, at_scan):
    """The `noise` pass raises `exc` on reaching scan `at_scan`; the other passes go on meanwhile."""
    original = NoisePass.window

    def window(self, items):
        if self.noise == noise and items[0][0].index >= at_scan:
            raise exc
        return original(self, items)

    monkeypatch.setattr(NoisePass, "window", window)
