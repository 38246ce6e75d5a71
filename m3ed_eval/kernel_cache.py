"""The note `run` prints once when numba has to compile the kernels (10-20 s, first run only).

numba's cache=True keeps compiled kernels on disk: one index file
(<module>.<function>-<line>.py<XY>.nbi) per function, in the package's __pycache__ folders or
under NUMBA_CACHE_DIR. An index that is missing, or was written by another numba version or for
other source text, means that function is compiled again.
"""

from __future__ import annotations

import contextlib
import pickle
import sys

COMPILING_NOTE = "apgame-eval: compiling the numba kernels once (10-20 s); later runs start at once"

_noted = False  # once per process, however many runs it makes


def kernels_cached() -> bool:
    """True when the cache holds, for this source, numba and Python version, the realized-gain kernel
    and a scan's world-rays kernel (clean or noisy).

    Every run's first step compiles both, the realized gain after the map's other kernels. The
    compile helper (compile_helper) compiles the first but never the second, so a helper that
    finished while its run was stopped early, or a run stopped part-way, still leaves the next run
    to say that it compiles and to start a helper. Reading an index compiles nothing. numba's index
    reader is internal: should it or a kernel's name change, the answer is True (no note, no
    helper) rather than a failed run or a note on every run (test_cli_run then fails).
    """
    try:
        from .datasets.scan import _noisy_rays_world, _valid_rays_world
        from .mapping.gains import realized_from_record

        def cached(kernel) -> bool:
            return bool(kernel._cache._cache_file._load_index())

        return cached(realized_from_record) and (cached(_valid_rays_world) or cached(_noisy_rays_world))
    except (ImportError, AttributeError):
        return True
    except (OSError, EOFError, ValueError, pickle.UnpicklingError):  # an unreadable index: numba recompiles
        return False


@contextlib.contextmanager
def compiling_note():
    """Within it, the first kernel numba compiles prints COMPILING_NOTE on stderr if the cache was
    empty. Printed when compiling starts, not before, so that bad input still fails in one line."""
    if _noted or kernels_cached():
        yield
        return
    from numba.core import event

    class FirstCompile(event.Listener):
        def on_start(self, _event):
            global _noted
            if not _noted:
                _noted = True
                from tqdm import tqdm

                tqdm.write(COMPILING_NOTE, file=sys.stderr)  # above a progress bar, if one is drawn

        def on_end(self, _event):
            pass

    with event.install_listener("numba:compile", FirstCompile()):
        yield
