"""Shared fixtures: small synthetic M3ED sequences made on the fly in temporary folders.

`synth_sequence` is one session-wide 1024x10 sequence; `make_synth` makes custom ones. A test that
asks for the `sdk` fixture (ouster-sdk) is an `oracle` test and runs in the oracle environment; a test
that reads or writes bags is a `rosbag` test, run again against the oldest rosbags allowed.
"""

from __future__ import annotations

import ast
import inspect
import os
import re
import signal
import threading
from pathlib import Path

import pytest
from hypothesis import settings

from m3ed_eval import interrupts
from m3ed_eval.datasets.synth import synthesize

# Property tests draw the same examples on every run of the check (a result is reproducible, a
# failure repeatable); HYPOTHESIS_PROFILE=explore draws fresh ones (with FUZZ_FACTOR, see fuzz_kit).
settings.register_profile("check", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False, database=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "check"))

SESSION_SCANS = 20

# Fixtures that bring a third-party oracle: a test using one is marked `oracle`.
ORACLE_FIXTURES = ("sdk",)


# Test files about bags (by file name, wherever they sit under tests/), and any other test whose
# own source reads or writes a bag.
BAG_MODULES = ("test_rosbag", "test_source")
_BAG_WORD = re.compile(r"\bbag|_bag\b|bag_kit")


_function_sources: dict[str, dict[int, str]] = {}  # file -> first line (decorators included) -> source


def _source(function) -> str:
    """A test function's source, decorators included, from its file parsed once: inspect.getsource
    tokenizes the file anew for each of the ~1,200 tests, seconds of every worker's collection."""
    code = inspect.unwrap(function).__code__
    if code.co_filename not in _function_sources:
        text = Path(code.co_filename).read_text(encoding="utf-8")
        lines = text.splitlines()
        spans = {}
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([node.lineno, *(d.lineno for d in node.decorator_list)])
                spans[first] = "\n".join(lines[first - 1 : node.end_lineno])
        _function_sources[code.co_filename] = spans
    found = _function_sources[code.co_filename].get(code.co_firstlineno)
    return found if found is not None else inspect.getsource(function)


def _touches_bags(item) -> bool:
    if item.path.stem in BAG_MODULES:
        return True
    try:
        return bool(_BAG_WORD.search(_source(item.function)))
    except (OSError, TypeError, AttributeError):
        return False


def pytest_collection_modifyitems(items):
    for item in items:
        if any(name in getattr(item, "fixturenames", ()) for name in ORACLE_FIXTURES):
            item.add_marker(pytest.mark.oracle)
        if isinstance(item, pytest.Function) and _touches_bags(item):
            item.add_marker(pytest.mark.rosbag)


@pytest.fixture
def sdk():
    """ouster-sdk's `ouster.sdk.core` (skipped, or an error with APGAME_ORACLES=required, without it)."""
    from oracles import ouster_core

    return ouster_core()


@pytest.fixture(scope="session")
def synth_sequence(tmp_path_factory):
    """(data_path, pose_path) of a 20-scan 1024x10 OS1-64 LEGACY town sequence, seed 0."""
    out = tmp_path_factory.mktemp("synth_sequence")
    return synthesize(out / "town", scans=SESSION_SCANS, mode="1024x10", profile="LEGACY", seed=0, scene="town")


@pytest.fixture(scope="session")
def long_sequence(tmp_path_factory):
    """(data_path, pose_path) of a 150-scan 512x10 16-beam sequence: long enough that a run in a child
    process is still going when a test signals it, even on a busy machine."""
    return synthesize(tmp_path_factory.mktemp("long") / "long", scans=150, mode="512x10", beams=16, seed=2)


@pytest.fixture
def make_synth():
    """make_synth(tmp_path, name="seq", **synthesize_options) -> (data_path, pose_path)."""

    def make(tmp_path, name: str = "seq", **options):
        options.setdefault("scans", 5)
        return synthesize(tmp_path / name, **options)

    return make


@pytest.fixture(scope="session")
def make_batch():
    """make_batch(manifest, data, out, name=None, export_map=False) -> out: a batch of `data` (as the manifest
    names it) with seeds 0 and 1, 32 rays, 20 m and noise none, run in-process; the sequence renamed if `name`."""
    from m3ed_eval.batch import run_batch

    def make(manifest, data, out, name=None, export_map=False):
        named = f'name = "{name}"\n' if name else ""
        manifest.write_text(f'[defaults]\nrays = 32\nmax_range = 20.0\nnoise = ["none"]\nseeds = [0, 1]\n'
                            f'export_map = {str(export_map).lower()}\n[[sequence]]\ndata = "{data}"\n{named}')  # fmt: skip
        run_batch(manifest, out, quiet=True, echo=lambda text: None)
        return out

    return make


@pytest.fixture(scope="session")
def result_folders(tmp_path_factory, make_batch):
    """Two tiny runs (run_a: 32 rays, run_b: 48 rays; noise none, impulse) and a two-seed batch of one sequence, maps exported.

    {"run_a": Path, "run_b": Path, "batch": Path, "data": data Path}
    """
    from m3ed_eval.config import RunConfig
    from m3ed_eval.pipeline import run_evaluation

    root = tmp_path_factory.mktemp("results")
    data, _ = synthesize(root / "tiny", scans=6, mode="512x10", beams=16, seed=2)
    folders = {"data": data}
    for name, rays in (("run_a", 32), ("run_b", 48)):
        config = RunConfig.from_options(noise=("none", "impulse"), rays=rays, max_range=20.0, learners=("baseline", "apg", "ogd"),
                           export_map=True)  # fmt: skip
        folders[name] = run_evaluation(data, config, root / name, quiet=True).out_dir
    folders["batch"] = make_batch(root / "manifest.toml", data.name, root / "batch", export_map=True)
    return folders


@pytest.fixture
def signal_handlers():
    """SIGINT, SIGTERM, SIGHUP and the retry timer's SIGALRM handled as `apgame-eval` handles them."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers need the main thread")
    signums = (*interrupts.ENDING_SIGNALS, signal.SIGALRM)
    signal.setitimer(signal.ITIMER_REAL, 0)  # no alarm left armed finds SIGALRM at its default
    before = {s: signal.getsignal(s) for s in signums}
    for s in signums:
        signal.signal(s, signal.SIG_DFL)
    interrupts.end_like_ctrl_c_on()
    yield
    signal.setitimer(signal.ITIMER_REAL, 0)
    interrupts._pending, interrupts._ended = None, False
    for s, handler in before.items():
        signal.signal(s, handler)
