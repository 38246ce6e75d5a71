"""Readers of what `run` and `batch` wrote: summary.csv, batch_summary.csv and steps.csv of a folder, and
`RunResult`, one run's tables with typed values (`load_run`, `evaluate`). Every reader raises InputError naming the file.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

from ..config import RunConfig, option_specs
from ..errors import InputError
from ..schema import SUMMARY_COLUMNS, column_types, parse_cell
from .files import BATCH_SUMMARY, RUN_CHOICES, RUN_CONFIG, RUN_STEPS, RUN_SUMMARY

__all__ = [
    "FRAME_DTYPES",
    "FolderResults",
    "RunResult",
    "folder_kind",
    "load_run",
    "number",
    "read_results",
    "read_table",
    "read_typed",
]


def number(path, line: int, column: str, text: str | None) -> float:
    """A CSV cell as a float, NaN when blank; InputError naming the file, line and column otherwise."""
    if text is None or text == "":
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise InputError(f"{path}: line {line}: {column} = {text!r}: expected a number") from None


def read_table(path, required=(), what: str = "a CSV file of apgame-eval") -> tuple[list[str], list[dict]]:
    """(header, rows) of a CSV file; InputError when it cannot be read, lacks a `required` column or
    has a row of another length than the header (every file of ours is a full table: a short row is a
    cut or edited file, not blanks)."""
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh)
            header = list(reader.fieldnames or [])
            rows = list(reader)
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read {what} ({getattr(exc, 'strerror', None) or exc})") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise InputError(f"{path}: not {what} (missing column(s) {', '.join(missing)})")
    for line, row in enumerate(rows, start=2):
        # DictReader files extra cells under None and fills missing ones with None
        if None in row or None in row.values():
            raise InputError(f"{path}: line {line}: expected {len(header)} cells, as the header has")
    return header, rows


@dataclass
class FolderResults:
    """One run or batch folder's summary: `kind` run|batch, rows keyed (dataset, noise, learner)."""

    path: Path
    kind: str
    source: Path  # the summary file read
    header: list
    rows: list  # dicts with dataset, noise, learner and the file's own columns
    complete: bool

    def value_column(self, metric: str) -> str:
        """The column that holds `metric`: itself in a run, `<metric>_mean` in a batch."""
        return metric if self.kind == "run" else f"{metric}_mean"


def folder_kind(folder) -> str:
    """'batch' when the folder holds batch_summary.csv, 'run' when it holds summary.csv."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder (expected a run folder of apgame-eval run or batch's --out)")
    if (folder / BATCH_SUMMARY).is_file():
        return "batch"
    if (folder / RUN_SUMMARY).is_file():
        return "run"
    raise InputError(f"{folder}: neither {RUN_SUMMARY} (a run folder) nor {BATCH_SUMMARY} (a batch folder) is there")


def read_results(folder) -> FolderResults:
    """The summary of a run folder (summary.csv) or a batch folder (batch_summary.csv)."""
    folder = Path(folder)
    kind = folder_kind(folder)
    if kind == "run":
        source = folder / RUN_SUMMARY
        header, rows = read_table(source, ("dataset", "noise", "learner"), "a summary.csv of apgame-eval run")
        complete = all(r.get("complete", "true") == "true" for r in rows)
    else:
        source = folder / BATCH_SUMMARY
        header, rows = read_table(source, ("sequence", "noise", "learner"), "a batch_summary.csv of apgame-eval batch")
        rows = [dict(row, dataset=row["sequence"]) for row in rows]
        complete = True
    return FolderResults(folder, kind, source, header, rows, complete)


# pandas dtypes of the schema's types: nullable, so that a blank cell is missing whatever the column
FRAME_DTYPES = {int: "Int64", float: "float64", bool: "boolean", str: "string"}


class RunResult:
    """One run's summary.csv and steps.csv rows as dicts of typed values (int, float, bool, str;
    None for a blank cell), its RunConfig (`config`) and the scans it skipped (`skips`: noise ->
    {reason: count}). `out_dir` is the run's folder, None for a run kept in memory; a folder's
    steps are read from its steps.csv when first asked for. `summary_frame()` and `steps_frame()`
    give the same tables as pandas DataFrames (pandas is optional). Two results are equal when
    their tables, configs and skips are (wherever they are kept)."""

    def __init__(
        self, summary: list[dict], config, skips: dict, out_dir=None, steps=None, steps_columns=None, choices=None
    ):
        self.summary = summary
        self.config = config
        self.skips = skips
        self.out_dir = None if out_dir is None else Path(out_dir)
        self._steps = steps
        self._steps_columns = None if steps_columns is None else list(steps_columns)
        self._choices = choices

    @property
    def choices(self) -> list[dict]:
        """choices.csv's rows (with --candidates; else none), one per (noise, step, learner), pass by pass."""
        if self._choices is None:
            path = None if self.out_dir is None else self.out_dir / RUN_CHOICES
            if path is None or not path.exists():
                return []
            _, self._choices = read_typed(path, ("noise", "step", "learner"))
        return self._choices

    @property
    def steps(self) -> list[dict]:
        """steps.csv's rows, one per evaluated scan and noise type, pass by pass."""
        if self._steps is None:
            if self.out_dir is None:
                return []
            self._steps_columns, self._steps = read_typed(self.out_dir / RUN_STEPS, ("noise", "step"))
        return self._steps

    @property
    def complete(self) -> bool:
        """False when the run was cut short (summary.csv's `complete` column)."""
        return all(row.get("complete") is not False for row in self.summary)

    def summary_frame(self):
        """summary.csv as a pandas DataFrame, its dtypes from the column types (`FRAME_DTYPES`)."""
        return _frame(RUN_SUMMARY, list(self.summary[0]) if self.summary else list(SUMMARY_COLUMNS), self.summary)

    def steps_frame(self):
        """steps.csv as a pandas DataFrame, its dtypes from the column types (`FRAME_DTYPES`)."""
        steps = self.steps
        return _frame(RUN_STEPS, list(steps[0]) if steps else list(self._steps_columns or ()), steps)

    def __eq__(self, other) -> bool:
        if not isinstance(other, RunResult):
            return NotImplemented
        return self._compared() == other._compared()

    def _compared(self) -> tuple:
        return self.summary, self.steps, self.choices, self.config, self.skips

    __hash__ = None

    def __repr__(self) -> str:
        where = "in memory" if self.out_dir is None else str(self.out_dir)
        state = "complete" if self.complete else "incomplete"
        return f"<RunResult {where}: {len(self.summary)} summary rows, {state}>"


def _frame(file: str, columns: list[str], rows: list[dict]):
    """The rows as a DataFrame whose dtypes follow the schema's column types (text for unknown columns)."""
    try:
        import pandas as pd
    except ImportError:
        raise ImportError(
            f"a DataFrame of {file} needs pandas (pip install pandas); without it RunResult.summary and "
            "RunResult.steps hold the same rows as lists of dicts"
        ) from None
    types = column_types(file, columns)
    data = {c: pd.Series([row[c] for row in rows], dtype=FRAME_DTYPES[types[c] or str]) for c in columns}
    return pd.DataFrame(data, columns=columns)


def read_typed(path, required=()) -> tuple[list[str], list[dict]]:
    """(header, rows) of a run's CSV file, each cell parsed by its column's type (schema); InputError
    naming the file, line and column for a cell of another type, a row of another length."""
    path = Path(path)
    header, rows = read_table(path, required, f"a {path.name} of apgame-eval run")
    types = column_types(path.name, header)
    typed = []
    for line, row in enumerate(rows, start=2):
        values = {}
        for column in header:
            try:
                values[column] = parse_cell(types[column] or str, row[column])
            except ValueError as exc:
                raise InputError(f"{path}: line {line}: {column} = {row[column]!r}: {exc}") from None
        typed.append(values)
    return header, typed


def load_run(folder) -> RunResult:
    """The RunResult of a run folder (what `apgame-eval run --out FOLDER` or `evaluate(..., out_dir=FOLDER)`
    wrote): summary.csv, steps.csv and config.json, typed as `evaluate` keeps them in memory."""
    try:
        folder = Path(folder)
    except TypeError:
        raise TypeError(f"load_run(): folder must be a path (str or os.PathLike), not {folder!r}") from None
    if folder_kind(folder) == "batch":
        raise InputError(
            f"{folder}: a batch folder; load_run reads one run: one of its job folders <sequence>/<noise>/seed<k>"
        )
    _, summary = read_typed(folder / RUN_SUMMARY, ("dataset", "noise", "learner"))
    steps_columns, steps = read_typed(folder / RUN_STEPS, ("noise", "step"))
    config_path = folder / RUN_CONFIG
    try:
        doc = json.loads(config_path.read_text(encoding="utf-8"))
        parameters, skips = doc["parameters"], doc.get("skipped_scans", {})
        if not isinstance(parameters, dict) or not isinstance(skips, dict):
            raise TypeError("parameters and skipped_scans must be objects")
        names = {spec.name for spec in option_specs() if spec.kind == "names"}  # JSON lists, tuples in RunConfig
        config = RunConfig.from_options(**{k: tuple(v) if k in names else v for k, v in parameters.items()})
    except OSError as exc:
        raise InputError(
            f"{config_path}: cannot read a config.json of apgame-eval run ({exc.strerror or exc})"
        ) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{config_path}: not a config.json of apgame-eval run ({exc})") from None
    return RunResult(summary, config, skips, folder, steps=steps, steps_columns=steps_columns)
