"""Walking the next scan ahead: the files and maps of a run walking in step, one walk at a time, no
walk left running when a pass ends or is cut short, and when a run walks ahead at all."""

import csv
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from cli_helpers import fail_pass_at

from m3ed_eval import pipeline
from m3ed_eval.config import RunConfig
from m3ed_eval.errors import MapBudgetExceeded
from m3ed_eval.limits import GB, MIN_MAP_GB
from m3ed_eval.pipeline import run_evaluation
from m3ed_eval.run import NoisePass, ahead
from m3ed_eval.run.ahead import AheadWalk
from m3ed_eval.run.workers import runs_concurrently

CLOSE_OUT, TAKE = NoisePass.close_out, AheadWalk.take  # before any test wraps them
POOL_ARRAYS = ("block_keys", "log_odds", "known", "table_keys", "table_vals", "counters")


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    from m3ed_eval.datasets.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("ahead") / "drive", scans=7, mode="512x10", beams=16, seed=5)[0]


def _run(data, out, monkeypatch, walk: bool, force=False, **options):
    """A run of `data` into `out` walking ahead or not (`force`: whatever the rule says); its maps'
    arrays at the pass's end, by noise, and the touches walked ahead that the passes integrated."""
    monkeypatch.setattr(ahead, "WALK_AHEAD", walk)
    if force:
        monkeypatch.setattr(pipeline, "walks_ahead", lambda *args: walk)
    maps, integrated = {}, {}
    close_out, take = CLOSE_OUT, TAKE

    def keep_map(self, outputs, timing_writer):
        maps[self.noise] = {name: getattr(self.map._pool, name).copy() for name in POOL_ARRAYS}
        return close_out(self, outputs, timing_writer)

    def counted_take(self, index):
        touch = take(self, index)
        integrated[self.name] = integrated.get(self.name, 0) + (touch is not None)
        return touch

    monkeypatch.setattr(NoisePass, "close_out", keep_map)
    monkeypatch.setattr(AheadWalk, "take", counted_take)
    concurrent = options.pop("concurrent", True)
    config = RunConfig.from_options(rays=32, max_range=15.0, **options)
    run_evaluation(data, config, out, quiet=True, warn=lambda m: None, concurrent_passes=concurrent)
    return maps, integrated


def _files(out):
    return {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.suffix == ".csv" and p.name != "timing.csv"}


@pytest.mark.parametrize(
    "options",
    [
        dict(concurrent=False, horizon=1),  # serial passes: one thread feeds the three, each walking ahead
        dict(concurrent=False, horizon=3, no_return_free=True),
        dict(concurrent=True, horizon=2, noise=("gaussian",)),  # one pass: "concurrent" is one thread
        dict(concurrent=True, horizon=1, force=True),  # a thread a pass, walked ahead though the rule says not
    ],
)
def test_walking_ahead_writes_the_files_and_maps_of_walking_in_step(drive, tmp_path, monkeypatch, options):
    force = options.pop("force", False)
    in_step, none_ahead = _run(drive, tmp_path / "in_step", monkeypatch, walk=False, force=force, **dict(options))
    walked, integrated = _run(drive, tmp_path / "ahead", monkeypatch, walk=True, force=force, **dict(options))
    assert not any(none_ahead.values())
    with open(tmp_path / "ahead" / "steps.csv", newline="") as fh:
        noises = {r["noise"] for r in csv.DictReader(fh)}
    # every scan but the first of each pass was walked ahead and integrated from its touch
    assert integrated == {noise: 6 for noise in noises}
    files = _files(tmp_path / "ahead")
    assert files == _files(tmp_path / "in_step")
    assert {"steps.csv", "summary.csv", *(f"offsets_{n}.csv" for n in noises)} <= files.keys()
    assert walked.keys() == in_step.keys() == noises
    for noise in noises:
        for name in POOL_ARRAYS:
            assert np.array_equal(walked[noise][name], in_step[noise][name]), (noise, name)


def test_the_rule_walks_ahead_where_one_pass_works_at_a_time_and_never_with_candidates(monkeypatch):
    info = SimpleNamespace(info=SimpleNamespace(w=512, h=16))

    def plan(concurrent_passes=True, **options):
        config = RunConfig.from_options(**options).checked()
        return pipeline.memory_plan(config, info, runs_concurrently(len(config.noise.noise), concurrent_passes))

    assert plan(noise=("none",)).walk_ahead
    assert not plan().walk_ahead  # three passes, a thread each: they fill the cores already
    assert plan(concurrent_passes=False).walk_ahead  # three passes one after the other on one thread
    assert plan(noise=("none",), concurrent_passes=False).walk_ahead
    assert not plan(noise=("none",), candidates=3).walk_ahead
    monkeypatch.setattr(ahead, "WALK_AHEAD", False)
    assert not plan(noise=("none",)).walk_ahead


def test_a_budget_too_tight_to_walk_ahead_runs_walking_in_step():
    info = SimpleNamespace(info=SimpleNamespace(w=2048, h=128))
    config = RunConfig.from_options(noise=("none",))
    walking = pipeline.memory_plan(config.replace(max_map_gb=4).checked(), info, False)
    room = walking.lookahead_bytes  # what walking ahead takes: the next scan held and two touches
    assert walking.walk_ahead and room > 0
    tight = (MIN_MAP_GB * GB + walking.budget_bytes - walking.map_bytes - room // 2) / GB
    plan = pipeline.memory_plan(config.replace(max_map_gb=tight).checked(), info, False)
    assert not plan.walk_ahead and plan.lookahead_bytes == 0 and plan.map_bytes >= MIN_MAP_GB * GB


def test_a_run_cut_short_leaves_no_walk_running(drive, tmp_path, monkeypatch):
    fail_pass_at(monkeypatch, KeyboardInterrupt(), "gaussian", at_scan=3)
    with pytest.raises(KeyboardInterrupt):
        config = RunConfig.from_options(rays=16, max_range=15.0)  # serial passes: each walks ahead
        run_evaluation(drive, config, tmp_path, quiet=True, warn=print, concurrent_passes=False)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("walk-")]
    with open(tmp_path / "summary.csv", newline="") as fh:
        assert {r["complete"] for r in csv.DictReader(fh)} == {"false"}


def test_a_walk_that_fails_fails_the_pass_as_integrate_would(drive, tmp_path, monkeypatch):
    from m3ed_eval.errors import RunFailed
    from m3ed_eval.mapping import OccupancyMap

    def no_room(self, *args, **kwargs):
        raise MapBudgetExceeded(10**9, 10**6)

    monkeypatch.setattr(OccupancyMap, "prepare_scan", no_room)
    with pytest.raises(RunFailed, match="share of pass 'none'"):
        run_evaluation(drive, RunConfig.from_options(noise=("none",), rays=16, max_range=15.0), tmp_path, quiet=True)
    assert not [t.name for t in threading.enumerate() if t.name.startswith("walk-")]


def test_one_walk_at_a_time_its_error_at_take_and_close_waits_for_the_running_one():
    walk, started, release, ran = AheadWalk("t"), threading.Event(), threading.Event(), []

    def blocking():
        started.set()
        release.wait(10)
        ran.append("first")
        return "touch 1"

    walk.start(1, blocking, 1)
    walk.start(1, lambda: ran.append("again"), 1)  # walked already: not again
    walk.start(2, lambda: ran.append("second"), 1)
    assert started.wait(10)
    assert ran == []  # the second waits for the first: they share the touch pool and the grids
    threading.Timer(0.05, release.set).start()
    walk.close()  # the running walk ends, the queued one never starts, the thread is gone
    assert ran == ["first"] and walk.take(2) is None
    assert not [t.name for t in threading.enumerate() if t.name.startswith("walk-t")]

    def failing():
        raise MapBudgetExceeded(2, 1)

    walk.start(3, failing, 1)
    walk.start(4, lambda: "touch 4", 1)
    walk.settle()
    with pytest.raises(MapBudgetExceeded):
        walk.take(3)
    assert walk.take(4) == "touch 4" and walk.take(5) is None
    walk.close()
