"""The Python API: `evaluate` runs `apgame-eval run` from Python, in memory or into a folder.

Options are `run`'s by their long names with underscores (config.py); docs/api.md describes the whole API.
"""

from __future__ import annotations

import difflib
import os
import warnings

from .config import OptionError, RunConfig, option_specs
from .outputs.read import RunResult


def evaluate(data, out_dir=None, *, overwrite: bool = False, progress: bool = False, **run_options) -> RunResult:
    """Evaluate the recording `data` (an M3ED *_data.h5, a bag, ...) as `apgame-eval run` does.

    `run_options` are run's options by their long names with underscores (`rays=256`,
    `noise="none,impulse"` or `noise=["none", "impulse"]`, `max_range=30.0`); TypeError for an
    unknown name, config.OptionError naming the option for a value of the wrong type or range.
    With `out_dir=None` nothing is written to disk: the RunResult holds the rows of steps.csv and
    summary.csv in memory, the values the files would hold (options that ask for files,
    export_map, save_rays and checkpoint_every, raise OptionError). With a folder, the run writes
    its files there as `run --out` does (`overwrite` as `--overwrite`) and the result reads them.
    `progress` draws a progress bar on stderr. Bad input raises errors.InputError, a run that fails
    part-way errors.RunFailed; warnings (a poorly fitting --beta) are Python UserWarnings.
    """
    from .kernel_cache import compiling_note
    from .pipeline import run_evaluation

    config = RunConfig.from_options(**_checked_options(run_options))
    for name, value in (("overwrite", overwrite), ("progress", progress)):
        if not _is_bool(value):  # overwrite="no" would replace a folder's results
            raise TypeError(f"evaluate(): {name} must be True or False, not {value!r}")
    data = _path("data", data)
    out = None if out_dir is None else _path("out_dir", out_dir)
    with compiling_note():
        return run_evaluation(data, config, out, quiet=not progress, warn=_warn, overwrite=bool(overwrite))


def _path(name: str, value) -> str:
    """A str or path-like argument as a str; TypeError naming the argument otherwise."""
    try:
        return os.fspath(value)
    except TypeError:
        raise TypeError(f"evaluate(): {name} must be a path (str or os.PathLike), not {value!r}") from None


def _warn(message: str) -> None:
    warnings.warn(message, UserWarning, stacklevel=2)


def _checked_options(options: dict) -> dict:
    """`options` with each value of the type its option takes (paths as str, name lists as tuples);
    TypeError naming an unknown option, OptionError a value of another type. Ranges and choices are
    checked by RunConfig.checked(), as for the command line."""
    specs = {spec.name: spec for spec in option_specs()}
    checked = {}
    for name, value in options.items():
        spec = specs.get(name)
        if spec is None:
            close = difflib.get_close_matches(name, specs, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            where = "the options are apgame-eval run's, by their long names with underscores (docs/options.md)"
            raise TypeError(f"evaluate(): unknown run option {name!r}{hint}; {where}")
        checked[name] = _of_kind(spec, value)
    return checked


def _is_bool(value) -> bool:
    """Python's bool or numpy's."""
    return type(value).__name__ in ("bool", "bool_")


def _of_kind(spec, value):
    """`value` as option `spec` takes it; OptionError when it is of another type."""
    if value is None and spec.default is None:
        return None
    kind = spec.kind
    if kind == "bool":
        if not _is_bool(value):
            raise OptionError(spec.name, repr(value), "True or False")
        return bool(value)
    if kind in ("int", "float"):
        if isinstance(value, (str, bytes)) or _is_bool(value):
            raise OptionError(spec.name, repr(value), f"a number ({kind})")
        return value  # the section's check names a value that is not a number or out of range
    if kind == "path":
        if not isinstance(value, (str, os.PathLike)):
            raise OptionError(spec.name, repr(value), "a path (str or os.PathLike)")
        return os.fspath(value)
    if kind == "names":
        if isinstance(value, str):
            return value
        try:
            items = tuple(value)
        except TypeError:
            items = None
        if not items or not all(isinstance(item, str) for item in items):
            raise OptionError(spec.name, repr(value), "a comma list or a list of names")
        return items
    if not isinstance(value, str):
        raise OptionError(spec.name, repr(value), "a string")
    return value
