"""One evaluation run: stream scans -> predict gains -> noise -> integrate -> realized gains -> score.

`run_evaluation` makes one pass per noise type with a fresh map and writes the run's outputs, in named
steps around `run.RunOutputs`: prepare, feed, finish, or salvage a run cut short (the parts live in `run/`).
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from . import compile_helper
from .checkpoint import (
    CHECKPOINT_FILE,
    Checkpoint,
    RunIdentity,
    StreamPoint,
    file_identity,
    load_checkpoint,
    require_checkpoint,
    save_checkpoint,
)
from .config import OptionError, RunConfig
from .errors import InputError, RunFailed
from .interrupts import signals_deferred
from .limits import CLOUD_PIXELS, GB, MIN_MAP_GB, PREFETCH_DEPTH, MemoryPlan
from .outputs.folder import claim, hold_folder, provenance
from .outputs.read import RunResult
from .outputs.write import check_writable, created_folders, remove_empty_folders
from .progress import progress
from .run import NoisePass, Prefetcher, RunOutputs, ScanStream, config_document, describe_skips
from .run.workers import (
    PassWorker,
    raise_worker_error,
    runs_concurrently,
    start_workers,
    walks_ahead,
    worker_error,
)

__all__ = ["default_out_dir", "describe_skips", "memory_plan", "run_evaluation"]


def _note(message: str) -> None:
    sys.stderr.write(f"apgame-eval: {message}\n")
    sys.stderr.flush()


def _warn(message: str) -> None:
    sys.stderr.write(f"apgame-eval: warning: {message}\n")
    sys.stderr.flush()


def default_out_dir(dataset_name: str) -> Path:
    """The CLI's folder when --out is not given: out/<dataset name>."""
    return Path("out") / dataset_name


# options that ask for files: a run kept in memory refuses them rather than drop what they ask for
FILE_OPTIONS = ("export_map", "save_rays", "checkpoint_every")


def _check_in_memory(config: RunConfig, resume: bool) -> None:
    if resume:
        raise InputError("--resume: a run kept in memory (no out_dir) has no folder to continue")
    for name in FILE_OPTIONS:
        value = getattr(config.output, name)
        if value:
            raise OptionError(name, value, f"{type(value)(0)} without out_dir (a run kept in memory writes no files)")


def run_evaluation(
    data_path,
    config: RunConfig,
    out_dir=None,
    quiet: bool = False,
    warn=_warn,
    overwrite: bool = False,
    command_line: list[str] | None = None,
    concurrent_passes: bool = True,
    resume: bool = False,
) -> RunResult:
    """Run every noise pass over `data_path`, write steps/summary/timing/offsets CSVs and config.json.

    `out_dir` is the run's folder, or a function of the dataset's name giving it (the CLI's
    `default_out_dir`), or None: then nothing is written and the returned RunResult holds the
    rows of steps.csv and summary.csv in memory, as the files would (options that ask for files
    raise OptionError).

    The recording is read and decoded once, on a prefetch thread; the noise passes, each with its
    own map and learners, run concurrently on threads over the GIL-free kernels (or one after
    the other per scan with `concurrent_passes=False`: the files are byte-identical either way).
    A folder holding another configuration's results is refused (InputError naming --overwrite)
    unless `overwrite`; an earlier run's files are removed before the run starts. A run holds its
    folder locked from start to end (run_folder.hold_folder: a second run into it is refused) and
    never writes through a link there.
    steps.csv grows row by row, the first pass's rows as they come and each later pass's rows
    (kept in a temporary file meanwhile) once the passes before it are done, so that the rows come
    pass by pass. summary.csv and config.json are written atomically, summary.csv last, its
    `complete` column false for a run cut short, into disk room held since the start (a full disk
    still takes them). Ctrl-C re-raises KeyboardInterrupt after writing the summary (further
    signals are held back meanwhile); a failure after the start, a write error naming its file
    included, becomes RunFailed (exit 1). Bad options raise config.OptionError and bad inputs
    InputError, both before any output is written; so does a folder that cannot take the first files.
    With `config.output.checkpoint_every` N the run's state goes to OUT/checkpoint.npz every N
    scans (at the end of a planning window), once every pass has taken them; `resume` continues
    the run of the folder `out_dir` from there (InputError when it holds no checkpoint of this
    data and these options), with steps.csv and summary.csv as an uninterrupted run writes them.
    A run that completes removes its checkpoint. On an empty kernel cache a second process compiles
    the map's update kernels meanwhile (compile_helper), ended with the run.
    """
    config = config.checked()
    if out_dir is None:
        _check_in_memory(config, resume)
    concurrently = runs_concurrently(len(config.noise.noise), concurrent_passes)
    # started before the data is opened: its compiling overlaps the packet decoder's
    with compile_helper.helping(config, concurrently):
        return _open_and_evaluate(
            data_path, config, out_dir, quiet, warn, overwrite, command_line, concurrently, resume
        )


def _open_and_evaluate(data_path, config, out_dir, quiet, warn, overwrite, command_line, concurrently, resume):
    """run_evaluation once its options are checked: the data opened, the folder claimed, the passes run."""
    from .datasets import open_dataset

    flat = config.flat()
    ds = open_dataset(data_path, **config.dataset_options())
    for note in getattr(ds, "notes", ()):  # what the source cannot do (KITTI: no deskew; a cut capture), said once
        warn(note)
    plan = memory_plan(config, ds, concurrently)
    if out_dir is None:
        identity = RunIdentity(str(data_path), flat, [], provenance(command_line))
        return _evaluate(_Run(ds, config, None, data_path, None, identity, quiet, warn, concurrently, plan))
    out = Path(out_dir(ds.name) if callable(out_dir) else out_dir)
    if resume:
        require_checkpoint(out)  # before the folder is made
    made = created_folders(out)
    try:
        out = check_writable(out)
        with hold_folder(out):  # one run at a time in a folder
            keeps_state = resume or config.output.checkpoint_every > 0
            files = [file_identity(p) for p in ds.input_files()] if keeps_state else []
            identity = RunIdentity(str(data_path), flat, files, provenance(command_line))
            checkpoint = load_checkpoint(out, identity) if resume else None
            if checkpoint is None:
                claim(out, flat, data_path, overwrite)  # no stale summary vouches for new steps
            else:
                identity.provenance = _resumed_provenance(checkpoint, identity.provenance)
            return _evaluate(_Run(ds, config, out, data_path, checkpoint, identity, quiet, warn, concurrently, plan))
    except InputError:
        remove_empty_folders(made)  # bad input writes nothing, not even the folder
        raise


@dataclass
class _Run:
    """What one run is given: the dataset, the checked options, its folder (None: in memory), the
    checkpoint it resumes (or None), its identity, and how it reports and shares memory."""

    ds: object
    config: RunConfig
    out: Path | None
    data_path: object
    checkpoint: Checkpoint | None
    identity: RunIdentity
    quiet: bool
    warn: object
    concurrently: bool
    plan: MemoryPlan


def _evaluate(run: _Run) -> RunResult:
    """run_evaluation in its folder, held (or in memory, out None): prepare, feed, finish; or
    salvage what a run cut short has done."""
    passes, stream, spooled = _prepare(run)
    config_doc = config_document(run.config, run.ds, run.data_path, run.identity.provenance)
    with RunOutputs(run.ds, run.config, run.out, passes, config_doc) as outputs:
        outputs.open(run.checkpoint, spooled)
        stop = threading.Event()
        workers: list[PassWorker] = []
        try:
            t_start = time.perf_counter()
            workers = start_workers(passes, run.concurrently, stop)
            _feed(run, stream, workers, outputs)
            result = _finish(run, outputs, time.perf_counter() - t_start)
        except _NothingEvaluated as exc:
            outputs.discard()  # bad input: leave nothing behind
            raise InputError(
                f"{run.data_path}: no scan could be evaluated ({exc}); check the pose file (--poses) "
                "and --start/--stop/--step"
            ) from None
        except BaseException as exc:
            _salvage(run, exc, outputs, workers, stop)
    if run.out is not None:
        (run.out / CHECKPOINT_FILE).unlink(missing_ok=True)  # a complete run has nothing to resume
    return result


def _prepare(run: _Run) -> tuple[list[NoisePass], ScanStream, dict]:
    """The scan stream and a fresh pass per noise type; on resume both are put back where the
    checkpoint left them, checked before anything is written. Also the rows later passes had
    spooled at the checkpoint ({noise: (bytes, rows)})."""
    stream = ScanStream(run.ds, run.config, run.checkpoint, run.plan.walk_ahead)
    passes = [NoisePass(run.config, noise, run.plan) for noise in run.config.noise.noise]
    checkpoint, spooled = run.checkpoint, {}
    if checkpoint is not None:
        spooled = checkpoint.restore_passes(passes)
        stream.skip_done()
        n = len(run.ds)
        last = "" if checkpoint.last_scan_index is None else f", up to scan index {checkpoint.last_scan_index}"
        _note(
            f"resuming {run.out} from its checkpoint: {checkpoint.position} of {n} scans done{last}; "
            f"continuing with scan {checkpoint.position + 1} of {n}"
        )
    return passes, stream, spooled


def _feed(run: _Run, stream: ScanStream, workers: list[PassWorker], outputs: RunOutputs) -> None:
    """The stream, read on a prefetch thread, to every worker scan by scan, a checkpoint every
    --checkpoint-every scans; then the end of the stream, once every pass has taken it."""
    config, ds, checkpoint = run.config, run.ds, run.checkpoint
    consumed = checkpoint.position if checkpoint is not None else 0  # items of the stream the passes took
    first, saved_at = consumed, consumed
    outputs.hold(stream)  # closed after the prefetcher, whose thread reads it
    items = outputs.hold(Prefetcher(stream, depth=PREFETCH_DEPTH))
    noises = ",".join(config.noise.noise)
    with contextlib.closing(progress(total=len(ds), desc=f"{ds.name} [{noises}]", quiet=run.quiet)) as bar:
        bar.update(consumed)
        for item, reader_skipped, scans_sha256 in items:
            for w in workers:
                w.put(item)
            consumed += 1
            raise_worker_error(workers)
            bar.update(1)
            if _checkpoint_due(config, consumed, saved_at):
                for w in workers:  # a checkpoint holds every pass at the same scan
                    w.wait_fed(consumed - first)
                raise_worker_error(workers)
                point = StreamPoint(consumed, reader_skipped, scans_sha256, int(item[0].index))
                save_checkpoint(run.out, outputs.passes, point, outputs.row_files, run.identity)
                saved_at = consumed
        for w in workers:
            w.put(None)
        for w in workers:
            w.join()
    raise_worker_error(workers)


def _finish(run: _Run, outputs: RunOutputs, wall_s: float) -> RunResult:
    """The stream is done: later passes' rows into steps.csv, each pass's timing and extras, the
    run's timing row, the one-bin warning, then config.json and summary.csv."""
    outputs.drain_spools()
    passes = outputs.passes
    for p in passes:
        p.close_out(outputs.files, outputs.timing_writer)
    scan_passes = sum(p.tally.steps for p in passes)
    outputs.timing_writer.write(
        dict(
            noise=",".join(run.config.noise.noise),
            kind="run",
            step=scan_passes,
            seconds=wall_s,
            scans_per_s=scan_passes / wall_s if wall_s > 0 else None,
        )
    )
    if passes[0].tally.steps == 0:  # every pass saw the same scans
        ds = run.ds
        raise _NothingEvaluated(describe_skips(passes[0].skip_counts(ds.skipped)) or f"{len(ds)} scans selected")
    message = next((m for m in (p.one_bin_warning() for p in passes) if m), None)
    if message:
        run.warn(message)
    outputs.close()  # every row on disk (a close can report a lost write) before the summary
    return outputs.write_summary()


def _salvage(run: _Run, exc: BaseException, outputs: RunOutputs, workers: list[PassWorker], stop) -> None:
    """A run cut short by `exc` (Ctrl-C, a signal, an error here or in a worker): the workers stop
    after the scan in hand, what the run did is saved, and the cause is raised again: Ctrl-C as
    itself, an error as RunFailed naming what was kept (and the checkpoint to resume from)."""
    with signals_deferred():  # a second Ctrl-C or kill must not cut the summary short
        stop.set()  # workers finish the scan in hand, then stop
        for w in workers:
            w.join()
        cause = worker_error(workers) or exc
        note = outputs.save_cut_short()
    out, data_path = run.out, run.data_path
    if out is not None and (out / CHECKPOINT_FILE).is_file():  # the CLI says how to continue
        cause.checkpoint_folder = out
    if isinstance(cause, KeyboardInterrupt):  # also SIGTERM and SIGHUP (errors.Terminated)
        raise cause from None
    if not isinstance(cause, Exception):
        raise exc
    detail = cause if isinstance(cause, (InputError, RunFailed, OSError)) else f"{type(cause).__name__}: {cause}"
    if out is None:
        kept = "a run kept in memory keeps nothing of it (give out_dir to keep partial outputs)"
        raise RunFailed(f"{data_path}: run stopped part-way ({detail}); {kept}") from cause
    failed = RunFailed(f"{data_path}: run stopped part-way ({detail}); partial outputs in {out} ({note})")
    failed.checkpoint_folder = getattr(cause, "checkpoint_folder", None)
    raise failed from cause


def memory_plan(config: RunConfig, ds, concurrently: bool) -> MemoryPlan:
    """How this run shares --max-map-gb (limits.MemoryPlan); InputError naming it when the maps'
    shares would not hold their first blocks."""
    noises, m, lrn = config.noise.noise, config.map, config.learners
    info = ds.info
    pixels = int(info.w) * int(info.h) if getattr(info, "w", None) and getattr(info, "h", None) else CLOUD_PIXELS
    shares = (len(noises), concurrently, len(noises) if concurrently else 1, lrn.horizon, config.gains.rays)
    geometry = (m.max_range, m.resolution, pixels, lrn.candidates)
    plan = MemoryPlan(m.map_budget_bytes, *shares, *geometry, walks_ahead(lrn.candidates, concurrently))
    if plan.walk_ahead and plan.map_bytes < MIN_MAP_GB * GB:  # a budget too tight to walk ahead: not walked
        plan = MemoryPlan(m.map_budget_bytes, *shares, *geometry)
    if lrn.candidates and plan.map_bytes < MIN_MAP_GB * GB:
        raise OptionError(
            "candidates",
            lrn.candidates,
            f"fewer views: the look-ahead needs about {plan.lookahead_bytes / GB:.3g} GB "
            f"({plan.describe()}), leaving under the {MIN_MAP_GB} GB a map needs to start; "
            "raise --max-map-gb or lower --candidates",
        )
    if plan.map_bytes < MIN_MAP_GB * GB:
        raise InputError(
            f"{plan.describe()}: under the {MIN_MAP_GB} GB a map needs to start; raise --max-map-gb "
            "(or fewer --noise passes, --horizon or --rays)"
        )
    return plan


def _checkpoint_due(config: RunConfig, consumed: int, saved_at: int) -> bool:
    """--checkpoint-every scans since the last checkpoint, at the end of a planning window (a
    window is predicted from the map before its first scan: it cannot be cut)."""
    every = config.output.checkpoint_every
    return every > 0 and consumed - saved_at >= every and consumed % config.learners.horizon == 0


class _NothingEvaluated(Exception):
    """The first pass scored no scan; the message gives the reader's skip reasons."""


def _resumed_provenance(checkpoint, now: dict) -> dict:
    """The interrupted run's provenance (its command line and start) with this resume added to `resumed`."""
    then = checkpoint.provenance
    resumed = list(then.get("resumed") or [])
    resumed.append(
        {
            "command_line": now["command_line"],
            "started_utc": now["started_utc"],
            "from_scan_item": checkpoint.position,
            "after_scan_index": checkpoint.last_scan_index,
        }
    )
    return dict(then, resumed=resumed)
