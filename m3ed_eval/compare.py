"""`apgame-eval compare`: one table of a metric per (data file, noise, learner) across run and batch folders.

`compare` is pure but for reading each folder's config.json (FolderResults in, Comparison out); text, CSV
rows and a booktabs LaTeX tabular are made from it.
"""

from __future__ import annotations

import json
import math
import os
import stat
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError, printable
from .formulas import baseline_of, display_name
from .limits import MAX_COMPARE_CONFIG_BYTES, MAX_COMPARE_CSV_BYTES
from .metrics import reduction_pct
from .outputs.files import BATCH_SUMMARY, RUN_CONFIG, RUN_SUMMARY
from .outputs.folder import OUTPUT_ONLY_OPTIONS
from .outputs.read import FolderResults, folder_kind, number, read_results
from .schema import CHOICE_PARAM, CHOICE_SUMMARY, DISPLAY_NAMES, INTERVAL_COLUMNS

KEY_COLUMNS = ("dataset", "noise", "learner")
# Metrics that are an error against r* (lower is better): only these get a reduction vs the baseline.
ERROR_METRICS = ("mae", "mae_view")
# Columns of summary.csv / batch_summary.csv that hold text, not a number: never a --metric.
TEXT_COLUMNS = KEY_COLUMNS + (
    "sequence",
    "level",
    "skip_reasons",
    "complete",
    "gain_unit",
    "deskew",
    "no_return_free",
    "seeds",
)
# Parameters that do not decide a run's numbers, or that are the row's own key (noise, learners) or
# differ by design between the compared runs (seed); path options are compared through the files read.
UNCOMPARED_PARAMETERS = OUTPUT_ONLY_OPTIONS + (
    "max_map_gb",
    "noise",
    "learners",
    "expected",
    "seed",
    "poses",
    "extrinsic",
    "metadata",
)
# Parameters that change what the numbers mean (their unit or item): checked across every folder.
UNIT_PARAMETERS = ("level", "gain_unit")
# Spreadsheets run a cell starting with one of these as a formula (OWASP "CSV injection").
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}


@dataclass
class Comparison:
    """The metric of each row in each folder, its std over seeds (batches) and its reduction vs the same
    folder's baseline (percent, error metrics only). A row is (data file, noise, learner)."""

    metric: str
    labels: list  # one per folder, in the order given: the column names
    keys: list  # (data file identity, noise, learner) in order of first appearance
    names: dict  # data file identity -> the dataset name shown (the first folder's)
    values: dict  # (key, label) -> float or None (absent from that folder, or blank there)
    reductions: dict  # (key, label) -> 100 (1 - value / baseline value) or None
    stds: dict = field(default_factory=dict)  # (key, label) -> std over seeds (batch folders) or None
    batch_labels: tuple = ()  # labels of the batch folders (their cells carry ± std)
    notes: list = field(default_factory=list)  # one line per thing a reader should know (incomplete runs)
    warnings: list = field(default_factory=list)  # one line per parameter the folders differ in
    # (key, label) -> (low, high), the 95% interval of the metric (a batch: pooled over seeds), where known
    intervals: dict = field(default_factory=dict)

    @property
    def has_reduction(self) -> bool:
        return self.metric in ERROR_METRICS

    def row_names(self, key) -> tuple:
        return (self.names[key[0]], key[1], key[2])

    def _label_columns(self, label: str) -> list[str]:
        columns = [label]
        if label in self.batch_labels:
            columns.append(f"{label}_std")
        if self.has_reduction:
            columns.append(f"{label}_reduction_pct")
        return columns

    def csv_columns(self) -> list[str]:
        return [csv_safe(c) for c in list(KEY_COLUMNS) + [c for lb in self.labels for c in self._label_columns(lb)]]

    def csv_rows(self) -> list[dict]:
        """Rows keyed by csv_columns(); text cells a spreadsheet would run as a formula start with '."""
        per_label = [(label, [csv_safe(c) for c in self._label_columns(label)]) for label in self.labels]
        with_std, rows = set(self.batch_labels), []
        for key in self.keys:
            row = {c: csv_safe(v) for c, v in zip(KEY_COLUMNS, self.row_names(key))}
            for label, columns in per_label:
                cells = [self.values.get((key, label))]
                if label in with_std:
                    cells.append(self.stds.get((key, label)))
                if self.has_reduction:
                    cells.append(self.reductions.get((key, label)))
                row.update(zip(columns, cells))
            rows.append(row)
        return rows


def csv_safe(cell):
    """A text cell prefixed with ' when a spreadsheet would run it as a formula; numbers as they are."""
    if isinstance(cell, str) and cell.startswith(FORMULA_STARTS):
        return "'" + cell
    return cell


def folder_labels(paths) -> list[str]:
    """Column names: the shortest trailing parts of the folder paths that tell them all apart."""
    parts = [Path(p).resolve().parts for p in paths]
    if len(set(parts)) < len(parts):
        twice = next(str(p) for p, q in zip(paths, parts) if parts.count(q) > 1)
        raise InputError(f"{twice}: folder given twice")
    for n in range(1, max(len(p) for p in parts) + 1):
        labels = ["/".join(p[-n:]) for p in parts]
        if len(set(labels)) == len(labels):
            return labels
    return [str(p) for p in paths]  # not reached: distinct resolved paths differ in some suffix


def read_folder(folder) -> FolderResults:
    """read_results, after checking that the summary file is a regular file of a bounded size."""
    kind = folder_kind(folder)
    source = Path(folder) / (RUN_SUMMARY if kind == "run" else BATCH_SUMMARY)
    size = source.stat().st_size
    if size > MAX_COMPARE_CSV_BYTES:
        raise InputError(
            f"{source}: {size} bytes, over the {MAX_COMPARE_CSV_BYTES} bytes a summary of apgame-eval can reach"
        )
    return read_results(folder)


# ---------------------------------------------------------------- what produced each row


def _read_config(path: Path) -> dict | None:
    """A run's config.json as a dict; None when it is absent, not a regular file, too large or not JSON.

    Opened without following links and without blocking (a FIFO), size checked before reading.
    """
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError:
        return None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode) or info.st_size > MAX_COMPARE_CONFIG_BYTES:
            return None
        doc = json.loads(os.read(fd, MAX_COMPARE_CONFIG_BYTES + 1))
    except (ValueError, RecursionError, OSError):
        return None
    finally:
        os.close(fd)
    return doc if isinstance(doc, dict) and isinstance(doc.get("parameters"), dict) else None


def _file_identity(record) -> tuple | None:
    """(file name, size, metadata hash) of an input_files record of config.json."""
    if not isinstance(record, dict) or not isinstance(record.get("path"), str):
        return None
    size, digest = record.get("size_bytes"), record.get("metadata_sha256")
    if not isinstance(size, int) or not isinstance(digest, (str, type(None))):
        return None
    return (Path(record["path"]).name, size, digest)


@dataclass
class Origin:
    """What produced a folder's rows of one dataset name: the data file and the parameters (None: unknown)."""

    data: tuple | None
    parameters: dict | None


def _origin(doc: dict | None) -> Origin:
    if doc is None:
        return Origin(None, None)
    files = doc.get("input_files") if isinstance(doc.get("input_files"), list) else []
    identities = [_file_identity(r) for r in files]
    parameters = {k: _hashable(v) for k, v in doc["parameters"].items() if k not in UNCOMPARED_PARAMETERS}
    # the pose and metadata files (whatever path named them) are part of what was evaluated
    parameters["other input files"] = tuple(f"{i[0]} ({i[1]} bytes)" for i in identities[1:] if i is not None)
    return Origin(identities[0] if identities else None, parameters)


def _hashable(value):
    return tuple(_hashable(v) for v in value) if isinstance(value, list) else value


def _safe_part(text) -> bool:
    return isinstance(text, str) and text not in ("", ".", "..") and not any(c in text for c in "/\\\0")


def folder_origins(folder: FolderResults) -> dict[str, Origin]:
    """Dataset name -> Origin, from the run's config.json or, in a batch, one job's config.json per sequence.

    Job folders are found from batch_summary's own cells only when these are plain folder names and a seed.
    """
    if folder.kind == "run":
        doc = _read_config(folder.path / RUN_CONFIG)
        names = {row["dataset"] for row in folder.rows}
        origin = _origin(doc)
        return {
            name: origin if (doc is not None and doc.get("dataset") == name) else Origin(None, None) for name in names
        }
    origins, root = {}, folder.path.resolve()
    for row in folder.rows:
        name = row["dataset"]
        if name in origins:
            continue
        seeds = (row.get("seeds") or "").split()
        doc = None
        if _safe_part(name) and _safe_part(row["noise"]) and seeds and seeds[0].isdigit():
            job = folder.path / name / row["noise"] / f"seed{int(seeds[0])}"
            if job.resolve().is_relative_to(root):  # a linked job folder elsewhere is not read
                doc = _read_config(job / RUN_CONFIG)
        origins[name] = _origin(doc)
    return origins


# ---------------------------------------------------------------- the comparison


def _finite_or_none(source, line: int, column: str, text) -> float | None:
    value = number(source, line, column, text)
    if math.isinf(value):
        raise InputError(f"{source}: line {line}: {column} = {text!r}: expected a finite number")
    return None if math.isnan(value) else value


def _interval(source, line: int, row: dict, columns) -> tuple | None:
    """(low, high) of a row's interval columns; None where either end is blank."""
    low, high = (_finite_or_none(source, line, c, row[c]) for c in columns)
    return None if low is None or high is None else (low, high)


def _reduction(value, baseline) -> float | None:
    reduction = reduction_pct(value, baseline)
    return reduction if reduction is not None and math.isfinite(reduction) else None


def _check_metric(metric: str) -> None:
    if metric in TEXT_COLUMNS:
        raise InputError(
            f"--metric {metric}: a text column, not a number; choose a numeric column such as {', '.join(ERROR_METRICS)}"
            " or regret"
        )


def compare(folders: list[FolderResults], metric: str = "mae") -> Comparison:
    """Gather `metric` (a batch: its mean and std over seeds) per (data file, noise, learner) from each folder.

    Rows of different folders line up when they were computed from the same data file (its name, size and
    metadata hash in config.json), whatever name the run or the batch gave it. Linear in the total number
    of rows: every lookup is a dict lookup, each row is visited once per pass.
    """
    if not folders:
        raise InputError("compare: give at least one run or batch folder")
    _check_metric(metric)
    labels = folder_labels([f.path for f in folders])
    origins = [folder_origins(f) for f in folders]
    keys_of = _dataset_keys(origins)
    order: dict[tuple, None] = {}  # the rows in order of first appearance (a dict: O(1) membership)
    names: dict = {}
    values, stds, reductions, notes, batch_labels, intervals = {}, {}, {}, [], [], {}
    lacking_ids = _folders_without(folders, metric)
    for folder, label, dataset_key in zip(folders, labels, keys_of):
        column = folder.value_column(metric)
        if id(folder) in lacking_ids:  # its cells stay blank: the other folders are still compared
            notes.append(f"{folder.source}: no column {column}; its {metric} cells are blank")
            _add_rows(folder, dataset_key, order, names)
            continue
        std_column = f"{metric}_std" if folder.kind == "batch" and f"{metric}_std" in folder.header else None
        ends = INTERVAL_COLUMNS.get(metric, ())
        interval_columns = ends if all(c in folder.header for c in ends) and ends else None
        if std_column:
            batch_labels.append(label)
        if not folder.complete:
            notes.append(
                f"{folder.source}: the run was cut short (complete = false); its values cover part of the drive"
            )
        mine = {}
        for line, row in enumerate(folder.rows, start=2):
            data = dataset_key[row["dataset"]]
            key = (data, row["noise"], row["learner"])
            if key in mine:
                raise InputError(
                    f"{folder.source}: line {line}: a second row for {row['dataset']}, {row['noise']}, {row['learner']}"
                )
            mine[key] = _finite_or_none(folder.source, line, column, row[column])
            if std_column:
                stds[(key, label)] = _finite_or_none(folder.source, line, std_column, row[std_column])
            if interval_columns:
                intervals[(key, label)] = _interval(folder.source, line, row, interval_columns)
            names.setdefault(data, row["dataset"])
            order.setdefault(key)
        for key, value in mine.items():
            values[(key, label)] = value
            if metric in ERROR_METRICS:
                reductions[(key, label)] = _reduction(value, mine.get((key[0], key[1], baseline_of(key[2]))))
    notes += _alias_notes(labels, keys_of, names)
    notes += [
        f"{f.path}: no readable config.json; its parameters were not checked"
        for f, o in zip(folders, origins)
        if any(v.parameters is None for v in o.values())
    ]
    warnings = parameter_warnings(labels, origins, keys_of, names, metric)
    return Comparison(
        metric,
        labels,
        _grouped(order),
        names,
        values,
        reductions,
        stds,
        tuple(batch_labels),
        [printable(n) for n in notes],
        [printable(w) for w in warnings],
        intervals=intervals,
    )


def _grouped(order: dict) -> list[tuple]:
    """The rows by data file, then noise, then learner, each in order of first appearance: a learner that
    only a later folder has (apg-median) sits with its data and noise, not after every other row."""
    ranks = [{}, {}, {}]
    for key in order:
        for level, rank in enumerate(ranks):
            rank.setdefault(key[level], len(rank))
    return sorted(order, key=lambda key: tuple(rank[key[level]] for level, rank in enumerate(ranks)))


def _folders_without(folders: list[FolderResults], metric: str) -> set[int]:
    """The ids of the folders without the metric's column; InputError when no folder has it."""
    lacking = [f for f in folders if f.value_column(metric) not in f.header]
    if len(lacking) == len(folders):  # nothing to compare
        raise InputError(f"{lacking[0].source}: no column {lacking[0].value_column(metric)} for --metric {metric}")
    return {id(f) for f in lacking}


def _add_rows(folder: FolderResults, dataset_key: dict, order: dict, names: dict) -> None:
    """The rows of a folder without the metric, so that they are listed (blank) where they belong."""
    for row in folder.rows:
        data = dataset_key[row["dataset"]]
        order.setdefault((data, row["noise"], row["learner"]))
        names.setdefault(data, row["dataset"])


def _dataset_keys(origins: list[dict[str, Origin]]) -> list[dict[str, tuple]]:
    """Per folder, dataset name -> the row identity of its data: the data file where config.json names it.

    A name without a known data file takes the file another folder's same name has; two names of one
    folder on the same file (two batch entries of one file) stay apart by name.
    """
    by_name = {}
    for folder in origins:
        for name, origin in folder.items():
            if origin.data is not None:
                by_name.setdefault(name, origin.data)
    result = []
    for folder in origins:
        uses = Counter(o.data for o in folder.values() if o.data is not None)
        keys = {}
        for name, origin in folder.items():
            data = origin.data if origin.data is not None else by_name.get(name)
            if data is None:
                keys[name] = ("name", name)
            else:
                keys[name] = ("file", *data) if uses[data] < 2 else ("file", *data, name)
        result.append(keys)
    return result


def _alias_notes(labels, keys_of, names) -> list[str]:
    """A note for each data file that the folders name differently (their rows are lined up)."""
    aliases: dict[tuple, dict[str, list]] = {}
    for label, keys in zip(labels, keys_of):
        for name, key in keys.items():
            aliases.setdefault(key, {}).setdefault(name, []).append(label)
    notes = []
    for key, by_name in aliases.items():
        if len(by_name) > 1:
            named = "; ".join(f"'{n}' in {', '.join(ls)}" for n, ls in by_name.items())
            notes.append(f"one data file ({key[1]}) under several names, lined up as '{names.get(key)}': {named}")
    return notes


def _shown(value) -> str:
    if isinstance(value, tuple):
        return ",".join(str(v) for v in value) or "none"
    return "none" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def parameter_warnings(labels, origins, keys_of, names, metric: str = "mae") -> list[str]:
    """One line per parameter in which folders differ: level and gain unit across all folders (the table's
    units), every other parameter where two folders hold the same data file. `--candidates` changes only
    the choice columns (every other number is the same with and without it), so it counts for those alone."""
    ignored = () if metric in {c.name for c in CHOICE_SUMMARY} else (CHOICE_PARAM[0],)
    return _unit_warnings(labels, origins) + _same_data_warnings(labels, origins, keys_of, names, ignored)


def _unit_warnings(labels, origins) -> list[str]:
    """The UNIT_PARAMETERS in which any two folders differ, whatever data they hold."""
    warnings = []
    for parameter in UNIT_PARAMETERS:
        seen = {}
        for label, folder in zip(labels, origins):
            for origin in folder.values():
                if origin.parameters is not None and parameter in origin.parameters:
                    seen.setdefault(_shown(origin.parameters[parameter]), []).append(label)
        if len(seen) > 1:
            listed = "; ".join(f"{value} in {', '.join(dict.fromkeys(ls))}" for value, ls in seen.items())
            warnings.append(f"the folders differ in {parameter} ({listed}): their numbers are not in the same terms")
    return warnings


def _same_data_warnings(labels, origins, keys_of, names, ignored=()) -> list[str]:
    """The other parameters in which folders differ on the same data file, one line per parameter and values."""
    differences: dict[tuple, list] = {}  # (parameter, (label, value) pairs) -> dataset names
    per_data: dict[tuple, list] = {}
    for label, folder, keys in zip(labels, origins, keys_of):
        for name, origin in folder.items():
            if origin.parameters is not None:
                per_data.setdefault(keys[name], []).append((label, origin.parameters))
    for data, entries in per_data.items():
        if len({label for label, _ in entries}) < 2:
            continue
        for parameter in dict.fromkeys(p for _, params in entries for p in params):
            if parameter in UNIT_PARAMETERS or parameter in ignored:
                continue
            pairs = tuple((label, _shown(params.get(parameter))) for label, params in entries)
            if len({value for _, value in pairs}) > 1:
                differences.setdefault((parameter, pairs), []).append(names.get(data, data[-1]))
    warnings = []
    for (parameter, pairs), datasets in differences.items():
        listed = ", ".join(f"{label} {value}" for label, value in pairs)
        shown = ", ".join(datasets[:3]) + (f" and {len(datasets) - 3} more" if len(datasets) > 3 else "")
        warnings.append(f"the folders differ in {parameter} on {shown}: {listed}")
    return warnings


# ---------------------------------------------------------------- formats


def _cell(value, spec: str, blank: str) -> str:
    return blank if value is None or not math.isfinite(value) else format(value, spec)


def _value_cell(result: Comparison, key, label: str, blank: str, plus_minus: str, interval: bool = False) -> str:
    text = _cell(result.values.get((key, label)), ".4f", blank)
    std = result.stds.get((key, label))
    if label in result.batch_labels and text != blank and std is not None:
        text += f"{plus_minus}{_cell(std, '.4f', blank)}"
    ends = result.intervals.get((key, label))
    if interval and text != blank and ends is not None:
        text += f" [{ends[0]:.4f}, {ends[1]:.4f}]"
    return text


def format_text(result: Comparison) -> str:
    """The table as aligned text: key columns, then per folder the metric (± std over seeds for a batch)
    and, for an error metric, its reduction (%). Text from the files has its control characters escaped."""
    per_label = ["red. %"] if result.has_reduction else []
    header = ["dataset", "noise", "learner"] + [h for label in result.labels for h in (label, *per_label)]
    body = []
    for key in result.keys:
        dataset, noise, learner = result.row_names(key)
        cells = [dataset, noise, display_name(learner, DISPLAY_NAMES)]
        for label in result.labels:
            cells.append(_value_cell(result, key, label, "-", " ± "))
            if result.has_reduction:
                cells.append(_cell(result.reductions.get((key, label)), ".1f", "-"))
        body.append(cells)
    header, body = [printable(c) for c in header], [[printable(c) for c in row] for row in body]
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]

    def line(cells):
        keys = [c.ljust(w) for c, w in zip(cells[:3], widths)]
        numbers = [c.rjust(w) for c, w in zip(cells[3:], widths[3:])]
        return "  ".join(keys + numbers).rstrip()

    title = f"{printable(result.metric)} per (dataset, noise, learner)"
    if result.batch_labels:
        title += "; batch: mean ± std over seeds"
    if result.has_reduction:
        title += "; red. % = reduction vs the same folder's baseline"
    return "\n".join([title, line(header), *(line(row) for row in body)])


def batch_table(folder) -> str | None:
    """The table `batch` prints at its end: mae (mean ± std over seeds) of the batch folder; None when no
    job gave a result."""
    results = read_folder(folder)
    return format_text(compare([results], "mae")) if results.rows else None


def latex_escape(text: str) -> str:
    """LaTeX specials escaped, control characters written as visible \\xNN (never passed through)."""
    return "".join(LATEX_SPECIAL.get(ch, ch) for ch in printable(text))


def format_latex(result: Comparison) -> str:
    """A booktabs tabular (needs \\usepackage{booktabs}): per folder the metric (± std for a batch, then its
    95% interval in brackets where the folder has one) and, for an error metric, its reduction; an
    undefined cell is --."""
    n, per = len(result.labels), (2 if result.has_reduction else 1)
    lines = [r"\begin{tabular}{lll" + "r" * per * n + "}", r"\toprule"]
    lines.append(
        " & ".join(["", "", ""] + [rf"\multicolumn{{{per}}}{{c}}{{{latex_escape(lb)}}}" for lb in result.labels])
        + r" \\"
    )
    lines.append(" ".join(rf"\cmidrule(lr){{{4 + per * i}-{3 + per * (i + 1)}}}" for i in range(n)))
    per_label = [latex_escape(result.metric)] + ([r"Red.\ (\%)"] if result.has_reduction else [])
    lines.append(" & ".join(["Dataset", "Noise", "Learner"] + per_label * n) + r" \\")
    lines.append(r"\midrule")
    for key in result.keys:
        dataset, noise, learner = result.row_names(key)
        cells = [latex_escape(dataset), latex_escape(noise), latex_escape(display_name(learner, DISPLAY_NAMES))]
        for label in result.labels:
            cells.append(_value_cell(result, key, label, "--", r" $\pm$ ", interval=True))
            if result.has_reduction:
                cells.append(_cell(result.reductions.get((key, label)), ".1f", "--"))
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines) + "\n"
