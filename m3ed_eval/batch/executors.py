"""Where a batch's jobs run: one after another in this process, on a local process pool or on a Dask
cluster; each yields (job, result) as jobs finish and stops handing out jobs after Ctrl-C.
"""

from __future__ import annotations

import os
import time

from .. import interrupts
from ..errors import InputError, RunFailed
from .manifest import Job

EXECUTORS = ("local", "dask")


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def run_job(job: Job) -> dict:
    """Run one job (in whatever process it lands in); never raises except on Ctrl-C.

    Returns {label, status: ok|failed, exit_kind, exit_code, error, warnings, seconds}.
    """
    from ..checkpoint import resumable
    from ..pipeline import run_evaluation

    warnings: list[str] = []
    t0 = time.perf_counter()
    result = dict(label=job.label, status="ok", exit_kind="", exit_code=0, error="", warnings=warnings)
    try:
        # a batch owns its job folders: a job whose configuration changed is simply rerun, an
        # unfinished one of the same configuration continues from its checkpoint
        resume = job.config.output.checkpoint_every > 0 and resumable(job.out_dir, job.config.flat(), job.data_path)
        run_evaluation(
            job.data_path, job.config, job.out_dir, quiet=True, warn=warnings.append, overwrite=True, resume=resume
        )
    except InputError as exc:
        result.update(status="failed", exit_kind="input_error", exit_code=exc.exit_code, error=_one_line(exc))
    except RunFailed as exc:
        result.update(status="failed", exit_kind="run_failed", exit_code=exc.exit_code, error=_one_line(exc))
    except Exception as exc:
        result.update(
            status="failed", exit_kind="internal_error", exit_code=1, error=_one_line(f"{type(exc).__name__}: {exc}")
        )
    result["seconds"] = time.perf_counter() - t0
    return result


def _in_process(jobs, n_jobs, scheduler):
    """Jobs one after another in this process (the default, --jobs 1)."""
    return ((job, run_job(job)) for job in jobs)


def _process_pool(jobs, n_jobs, scheduler):
    """Jobs on a local pool of n_jobs worker processes, results as they finish."""
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # Never fork: numba's and h5py's state in a forked child is not safe.
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    context = multiprocessing.get_context(method)
    stop = context.Event()
    pool = ProcessPoolExecutor(
        max_workers=n_jobs,
        mp_context=context,
        initializer=_init_worker,
        initargs=(stop, max(1, (os.cpu_count() or 1) // n_jobs)),
    )

    def results():
        try:
            futures = {pool.submit(_pool_job, job): job for job in jobs}
            order = {future: i for i, future in enumerate(futures)}
            running = set(futures)
            while running:  # short waits: a signal held back from the futures' lock code is raised between them
                done, running = wait(running, timeout=interrupts.WAIT_POLL_S, return_when=FIRST_COMPLETED)
                interrupts.raise_pending()
                for future in sorted(done, key=order.get):
                    yield futures[future], _future_result(futures[future], future.result)
        except BaseException:
            stop.set()  # jobs already handed to a worker return at once instead of running
            raise
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    return results()


_STOP_EVENT = None  # in a pool worker: set by the batch process after Ctrl-C


def _init_worker(stop_event, cores: int) -> None:
    global _STOP_EVENT
    _STOP_EVENT = stop_event
    # The map's kernels use every core; n workers share them instead of oversubscribing (the
    # passes of a job split the worker's share). Results do not depend on the thread count.
    from .. import kernel_threads

    kernel_threads.set_cores(min(cores, kernel_threads.cores()))


def _pool_job(job: Job) -> dict:
    if _STOP_EVENT is not None and _STOP_EVENT.is_set():
        return cancelled(job, "batch interrupted before the job started")
    return run_job(job)


def _future_result(job: Job, get) -> dict:
    """A finished future's result; a worker that died (or could not unpickle) becomes a failure."""
    try:
        return get()
    except Exception as exc:
        return dict(
            label=job.label,
            status="failed",
            exit_kind="worker_error",
            exit_code=1,
            error=_one_line(f"{type(exc).__name__}: {exc}"),
            warnings=[],
            seconds=None,
        )


def cancelled(job: Job, error: str) -> dict:
    return dict(
        label=job.label, status="failed", exit_kind="cancelled", exit_code=130, error=error, warnings=[], seconds=None
    )


def import_dask():
    try:
        import dask.distributed
    except ImportError:
        raise InputError(
            "--executor dask: dask.distributed is not installed; "
            "pip install 'apgame-eval[distributed]' (or use --jobs N for a local pool)"
        ) from None
    return dask.distributed


def _dask(jobs, n_jobs, scheduler):
    """Jobs on a Dask cluster: `scheduler`, or a local cluster of n_jobs single-thread workers.

    Connects before returning, so an unreachable scheduler is an InputError before any output.
    """
    distributed = import_dask()
    cluster = None
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect to a Dask scheduler ({exc})") from None
    else:
        cluster = distributed.LocalCluster(
            n_workers=n_jobs, threads_per_worker=1, processes=True, dashboard_address=None
        )
        client = distributed.Client(cluster)

    def results():
        try:
            futures = {client.submit(run_job, job, pure=False): job for job in jobs}
            try:
                finished = distributed.as_completed(futures)
                while not finished.is_empty():
                    batch = finished.next_batch(block=False)
                    if not batch:
                        time.sleep(interrupts.WAIT_POLL_S)
                        interrupts.raise_pending()
                    for future in batch:
                        yield futures[future], _future_result(futures[future], future.result)
            except BaseException:
                client.cancel(list(futures))
                raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()

    return results()


_START = {"in-process": _in_process, "local": _process_pool, "dask": _dask}


def start_jobs(kind: str, jobs, n_jobs: int, scheduler: str | None):
    """(job, result) pairs as the jobs finish on executor `kind` (in-process, local or dask); a Dask
    executor connects here, so that an unreachable scheduler is an InputError before any job runs."""
    return _START[kind](jobs, n_jobs, scheduler)
