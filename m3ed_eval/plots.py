"""Figures of a run or batch folder for papers: error, scatter, offsets, regret, map and bars (`apgame-eval plot`).

`figure()` returns a matplotlib Figure (the CLI saves it); every file read is untrusted, bounded and checked first.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import os
import zipfile
from array import array
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import limits
from .errors import InputError
from .formulas import display_name
from .noise import NOISE_KINDS
from .outputs.files import BATCH_SUMMARY, RUN_CHOICES, RUN_CONFIG, RUN_STEPS, RUN_SUMMARY
from .schema import CALIBRATION, CALIBRATION_COLUMNS, DISPLAY_NAMES, SUMMARY_BASE

KINDS = ("error", "scatter", "offsets", "regret", "map", "bars", "calibration")
# a run made with --candidates also has this kind; `all` draws it where its choices.csv is there
CHOICE_KIND = "choices"
X_AXES = ("step", "scan", "time")
FORMATS = ("png", "pdf", "svg")
STEP_COLUMNS = ("noise", "step", "scan_index", "t_us", "expected", "realized")
OFFSET_COLUMNS = ("learner", "s", "bin", "bin_low", "bin_high", "delta", "alpha")
# Learners are told apart by line style and marker as well as colour (prints in grey, colour-blind readers).
STYLES = {
    "baseline": dict(color="#0072B2", linestyle="-", marker="o"),
    "apg": dict(color="#D55E00", linestyle="-.", marker="s"),
    "ogd": dict(color="#009E73", linestyle=":", marker="^"),
    "hindsight": dict(color="#444444", linestyle="--", marker=None),
    "random": dict(color="#888888", linestyle="--", marker="D"),
}
HATCHES = {"baseline": "", "apg": "//", "ogd": "..", "hindsight": "xx", "random": "\\\\"}
X_LABELS = {"step": "step (evaluated scan)", "scan": "scan index", "time": "time since the first scan (s)"}
PANEL_MIN_IN = 2.2  # narrowest panel of a line plot; square histogram panels may be 1.6 in
SQUARE_MIN_IN = 1.6
CHOICE_PANEL_MIN_IN = 3.2  # a regret curve above the hit-rate bars of four picks, their names legible


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise InputError("plot: matplotlib is not installed; pip install 'apgame-eval[plot]'") from None
    matplotlib.use("Agg", force=True)  # files only, never a window (also on machines without a display)
    import matplotlib.pyplot as plt

    return plt


def _style(learner: str) -> dict:
    return STYLES.get(learner, dict(color=None, linestyle="-", marker="x"))


def _label(learner: str) -> str:
    return display_name(learner, DISPLAY_NAMES)


# ---------------------------------------------------------------- reading untrusted files


def _not_there(message: str) -> InputError:
    """The error of a kind whose data the folder does not hold (no map, no offsets): `all` skips that kind."""
    error = InputError(message)
    error.not_there = True
    return error


def _regular_file(path: Path, what: str) -> None:
    if not path.is_file():  # also refuses a folder or a FIFO, whose read would block
        raise InputError(f"{path}: not a regular file (expected {what})")


def _bounded_lines(fh, path: Path):
    """The file's lines, each at most MAX_CSV_LINE_BYTES (a longer one is bad input, not read whole)."""
    while True:
        line = fh.readline(limits.MAX_CSV_LINE_BYTES + 1)
        if not line:
            return
        if len(line) > limits.MAX_CSV_LINE_BYTES:
            raise InputError(f"{path}: a line longer than {limits.MAX_CSV_LINE_BYTES} characters")
        yield line


def _cell_number(path: Path, line: int, column: str, text: str) -> float:
    """A CSV cell as a float, NaN when blank; InputError naming the file, line and column otherwise."""
    if text == "":
        return math.nan
    try:
        value = float(text)
    except ValueError:
        value = math.inf
    if not math.isfinite(value):
        raise InputError(f"{path}: line {line}: {column} = {text[:40]!r}: expected a finite number or blank")
    return value


def read_csv_columns(path, required, what: str, numeric=()) -> tuple[list[str], dict, dict]:
    """(header, {text column: list of str}, {numeric column: float array}) of a CSV written by apgame-eval.

    Streams the file: at most MAX_CSV_ROWS rows of MAX_CSV_COLUMNS cells; every row has the header's
    cell count; the `numeric` columns present are parsed as they are read (blank = NaN, no inf).
    """
    path = Path(path)
    _regular_file(path, what)
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.reader(_bounded_lines(fh, path))
            header = next(reader, [])
            if len(header) > limits.MAX_CSV_COLUMNS:
                raise InputError(f"{path}: {len(header)} columns, over the limit of {limits.MAX_CSV_COLUMNS}")
            missing = [c for c in required if c not in header]
            if missing:
                raise InputError(f"{path}: not {what} (missing column(s) {', '.join(missing)})")
            index = {c: i for i, c in enumerate(header)}
            numbers = {c: (index[c], array("d")) for c in numeric if c in index}
            texts = {c: (i, []) for c, i in index.items() if c not in numbers}
            for line, row in enumerate(reader, start=2):
                if line - 1 > limits.MAX_CSV_ROWS:
                    raise InputError(f"{path}: more than {limits.MAX_CSV_ROWS} rows, over the limit of plot")
                if len(row) != len(header):
                    raise InputError(f"{path}: line {line}: {len(row)} cells, expected {len(header)} as in the header")
                for column, (i, values) in numbers.items():
                    values.append(_cell_number(path, line, column, row[i]))
                for i, values in texts.values():
                    values.append(row[i])
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read {what} ({getattr(exc, 'strerror', None) or exc})") from None
    text_columns = {c: values for c, (_, values) in texts.items()}
    return header, text_columns, {c: np.frombuffer(values, dtype=float) for c, (_, values) in numbers.items()}


def read_steps(run_dir) -> tuple[list[str], dict]:
    """(learners, {noise: {column: float array per step}}) from RUN_DIR/steps.csv (every column but noise)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run folder (expected the --out folder of apgame-eval run)")
    path = run_dir / RUN_STEPS
    if not path.exists():
        raise InputError(f"{path}: no steps.csv (expected the --out folder of apgame-eval run)")
    what = "a steps.csv of apgame-eval run"
    _regular_file(path, what)
    with open(path, encoding="utf-8", errors="replace") as fh:
        first = fh.readline(limits.MAX_CSV_LINE_BYTES)
    header = next(csv.reader([first]), [])
    learners = [c[len("error_") :] for c in header if c.startswith("error_")]
    _, texts, numbers = read_csv_columns(path, STEP_COLUMNS, what, numeric=[c for c in header if c != "noise"])
    if not learners:
        raise InputError(f"{path}: not {what} (missing column(s) error_<learner>)")
    noise = np.asarray(texts["noise"])
    by_noise = {n: {c: v[noise == n] for c, v in numbers.items()} for n in dict.fromkeys(texts["noise"])}
    if not by_noise:
        raise InputError(f"{path}: no steps to plot (the run evaluated no scan)")
    return learners, by_noise


def _summary_rows(folder: Path) -> list[dict]:
    """summary.csv rows as dicts of text, empty when it is not there (a run cut short before its first summary)."""
    path = folder / RUN_SUMMARY
    if not path.exists():
        return []
    header, texts, _ = read_csv_columns(path, ("noise", "learner"), "a summary.csv of apgame-eval run")
    return [dict(zip(header, cells)) for cells in zip(*(texts[c] for c in header))]


def run_parameters(run_dir) -> dict:
    """The run's parameters from config.json, checked where a figure uses them (beta, level, units, ...)."""
    path = Path(run_dir) / RUN_CONFIG
    if not path.exists():
        raise InputError(f"{path}: missing (expected the config.json that apgame-eval run writes first)")
    _regular_file(path, "a config.json of apgame-eval run")
    try:
        if path.stat().st_size > limits.MAX_JSON_BYTES:
            raise InputError(f"{path}: over {limits.MAX_JSON_BYTES} bytes, not a config.json of apgame-eval run")
        params = json.loads(path.read_text(encoding="utf-8")).get("parameters")
    except (OSError, ValueError, AttributeError, RecursionError) as exc:
        raise InputError(f"{path}: not a config.json of apgame-eval run ({type(exc).__name__})") from None
    if not isinstance(params, dict):
        raise InputError(f"{path}: no 'parameters' object")
    checks = {
        "beta": lambda v: isinstance(v, (int, float)) and 0 < v <= 1e9,
        "resolution": lambda v: isinstance(v, (int, float)) and 1e-6 <= v <= 1e6,
        "bins": lambda v: isinstance(v, int) and 1 <= v <= limits.MAX_BINS,
        "horizon": lambda v: isinstance(v, int) and 1 <= v <= limits.MAX_HORIZON,
        "level": lambda v: v in ("view", "ray"),
        "gain_unit": lambda v: v in ("bits-per-ray", "bits-per-voxel"),
        "learners": lambda v: isinstance(v, list) and len(v) <= 16 and all(isinstance(x, str) for x in v),
    }
    for name, ok in checks.items():
        if name not in params or not ok(params[name]) or isinstance(params[name], bool):
            raise InputError(f"{path}: parameters.{name} = {str(params.get(name))[:40]!r} is missing or out of range")
    return params


def _integers(path: Path, column: str, values: np.ndarray, top: int, why: str) -> np.ndarray:
    """`values` as int64 when every one is an integer in [0, top); InputError naming the first other."""
    bad = np.flatnonzero(np.isnan(values) | (values < 0) | (values >= top) | (values != np.floor(values)))
    if bad.size:
        raise InputError(
            f"{path}: line {bad[0] + 2}: {column} = {values[bad[0]]:.15g}: expected an integer 0 .. {top - 1} ({why})"
        )
    return values.astype(np.int64)


def read_offsets(path, bins: int = limits.MAX_BINS, horizon: int = limits.MAX_HORIZON) -> dict:
    """{learner: (s x bin delta array, bin edges, s x bin alpha array or None)} from an offsets_<noise>.csv.

    `bins` and `horizon` are the run's (config.json): a cell outside them is bad input, so that
    no size taken from the file is allocated unchecked.
    """
    path = Path(path)
    numeric = OFFSET_COLUMNS[1:]
    _, texts, a = read_csv_columns(path, OFFSET_COLUMNS, "an offsets_<noise>.csv of apgame-eval run", numeric)
    if not texts["learner"]:
        raise _not_there(f"{path}: no offsets in it (the run had no apg or ogd learner)")
    s = _integers(path, "s", a["s"], horizon, f"the run's horizon is {horizon}")
    b = _integers(path, "bin", a["bin"], bins, f"the run has {bins} bins")
    for column in ("bin_low", "bin_high", "delta"):
        blank = np.flatnonzero(np.isnan(a[column]))
        if blank.size:
            raise InputError(f"{path}: line {blank[0] + 2}: {column} is blank; expected a number")
    if np.any(a["bin_low"] >= a["bin_high"]):
        raise InputError(f"{path}: line {np.argmax(a['bin_low'] >= a['bin_high']) + 2}: bin_low is not below bin_high")
    if np.any(a["alpha"] < 0):
        raise InputError(f"{path}: line {np.argmax(a['alpha'] < 0) + 2}: alpha is negative; expected an item count")
    learner = np.asarray(texts["learner"])
    tables = {}
    for name in dict.fromkeys(texts["learner"]):
        rows = learner == name
        ls, lb = s[rows], b[rows]
        shape = (int(ls.max()) + 1, int(lb.max()) + 1)
        cells = ls * shape[1] + lb
        if np.unique(cells).size != cells.size:
            raise InputError(f"{path}: learner {name} holds a (s, bin) cell twice")
        delta = np.full(shape, np.nan)
        alpha = np.full(shape, np.nan)
        delta[ls, lb], alpha[ls, lb] = a["delta"][rows], a["alpha"][rows]
        edges = np.full(shape[1] + 1, np.nan)
        edges[lb], edges[lb + 1] = a["bin_low"][rows], a["bin_high"][rows]
        tables[name] = (delta, edges, None if np.isnan(alpha).all() else alpha)
    return tables


PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def read_ply_vertices(path) -> dict:
    """{property: float array} of a binary little-endian PLY's vertices (x, y, z, p or probability).

    The header is read alone (at most MAX_PLY_HEADER_BYTES); its vertex count times the vertex
    size must be what the file holds after it, and the count at most MAX_MAP_VERTICES.
    """
    path = Path(path)
    what = "map_<noise>.ply of apgame-eval run --export-map"
    _regular_file(path, what)
    try:
        with open(path, "rb") as fh:
            head = fh.read(limits.MAX_PLY_HEADER_BYTES)
            size = os.fstat(fh.fileno()).st_size
    except OSError as exc:
        raise InputError(f"{path}: cannot read the map ({exc.strerror or exc})") from None
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        raise InputError(
            f"{path}: not a PLY file with a header under {limits.MAX_PLY_HEADER_BYTES} bytes (expected {what})"
        )
    header = head[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise InputError(f"{path}: expected a binary little-endian PLY")
    elements = [line.split() for line in header if line.startswith("element")]
    if [e[:2] for e in elements] != [["element", "vertex"]] or len(elements[0]) != 3 or not elements[0][2].isdigit():
        raise InputError(f"{path}: expected one element, 'element vertex <count>' (as {what})")
    count = int(elements[0][2])
    fields = []
    for words in (line.split() for line in header if line.startswith("property")):
        if len(words) != 3 or words[1] not in PLY_TYPES:
            raise InputError(
                f"{path}: vertex property {' '.join(words[1:])[:40]}: expected 'property float|double <name>'"
            )
        fields.append((words[2], PLY_TYPES[words[1]]))
    try:
        dtype = np.dtype(fields)
    except (TypeError, ValueError):
        raise InputError(f"{path}: the vertex properties repeat a name or have none") from None
    if not {"x", "y", "z"} <= set(dtype.names or ()):
        raise InputError(f"{path}: the vertices have no x, y, z")
    body = size - (end + len(b"end_header\n"))
    if count > limits.MAX_MAP_VERTICES or count * dtype.itemsize != body:
        raise InputError(
            f"{path}: the header declares {count} vertices ({count * dtype.itemsize} bytes) but {body} bytes follow it"
            + (f"; at most {limits.MAX_MAP_VERTICES} vertices" if count > limits.MAX_MAP_VERTICES else "")
        )
    vertices = np.fromfile(path, dtype=dtype, count=count, offset=end + len(b"end_header\n"))
    out = {name: vertices[name].astype(float) for name in ("x", "y", "z")}
    if not all(np.isfinite(v).all() for v in out.values()):
        raise InputError(f"{path}: a vertex coordinate is NaN or infinite")
    return out | {name: vertices[name].copy() for name in dtype.names if name not in out}  # p kept as stored


def read_npz(path, required=()) -> dict:
    """{name: array} of an uncompressed or deflated .npz, each member checked before it is inflated.

    The zip directory's sizes and each .npy header (dtype, shape) must agree and stay under
    MAX_NPZ_VALUES values; object arrays (pickles) are refused.
    """
    path = Path(path)
    what = "a rays_<noise>.npz of apgame-eval run --save-rays"
    _regular_file(path, what)
    arrays = {}
    try:
        with zipfile.ZipFile(path) as archive:
            members = archive.infolist()
            if len(members) > limits.MAX_NPZ_MEMBERS:
                raise InputError(f"{path}: {len(members)} arrays, over the limit of {limits.MAX_NPZ_MEMBERS}")
            for info in members:
                name = info.filename.removesuffix(".npy")
                with archive.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    read_header = {
                        (1, 0): np.lib.format.read_array_header_1_0,
                        (2, 0): np.lib.format.read_array_header_2_0,
                    }.get(version)
                    if read_header is None:
                        raise InputError(f"{path}: array {name}: .npy format {version}, expected 1.0 or 2.0")
                    shape, fortran, dtype = read_header(fh)
                    values = math.prod(shape)
                    if dtype.hasobject or dtype.kind not in "biuf" or values > limits.MAX_NPZ_VALUES:
                        raise InputError(
                            f"{path}: array {name} of {dtype} {shape}: expected numbers, at most "
                            f"{limits.MAX_NPZ_VALUES} values"
                        )
                    if fh.tell() + values * dtype.itemsize != info.file_size:
                        raise InputError(
                            f"{path}: array {name} declares {shape} {dtype} but its member holds {info.file_size} bytes"
                        )
                    data = np.frombuffer(fh.read(values * dtype.itemsize), dtype=dtype)
                arrays[name] = data.reshape(shape, order="F" if fortran else "C")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, NotImplementedError) as exc:
        raise InputError(f"{path}: not {what} ({exc})") from None
    missing = [name for name in required if name not in arrays]
    if missing:
        raise InputError(f"{path}: not {what} (missing {', '.join(missing)})")
    lengths = {arrays[name].shape for name in arrays}
    if len(lengths) > 1:
        raise InputError(f"{path}: its arrays differ in shape ({', '.join(str(s) for s in sorted(lengths))})")
    return arrays


def read_rays(path) -> dict:
    """{name: array} of a rays_<noise>.npz (run --save-rays N): per ray step, scan_index, expected, realized, ..."""
    arrays = read_npz(path, ("step", "expected", "realized"))
    if arrays["step"].ndim != 1:
        raise InputError(f"{path}: arrays of shape {arrays['step'].shape}; expected one value per ray")
    return arrays


# ---------------------------------------------------------------- what to draw


@dataclass
class Group:
    """One panel: a run's pass of one noise type, or a batch's seeds of one (sequence, noise)."""

    title: str
    runs: list  # run folders: one for a run, one per seed for a batch
    noise: str

    @property
    def seeds(self) -> str:
        return f"{len(self.runs)} seeds" if len(self.runs) > 1 else "1 seed"


def is_batch(folder) -> bool:
    return (Path(folder) / BATCH_SUMMARY).is_file()


def groups(folder) -> list[Group]:
    """A run: one group per noise type of its steps.csv. A batch: one per (sequence, noise), its seeds' folders."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: no such folder (expected a run folder of apgame-eval run or batch's --out)")
    if not is_batch(folder):
        _, by_noise = _read_steps_once(folder)
        found = [Group(f"noise: {noise}", [folder], noise) for noise in by_noise]
    else:
        by_key: dict[tuple, list] = {}
        for steps in sorted(folder.glob("*/*/seed*/steps.csv")):
            job = steps.parent
            by_key.setdefault((job.parent.parent.name, job.parent.name), []).append(job)
            if len(by_key) > limits.MAX_PLOT_PANELS:
                break
        if not by_key:
            raise InputError(f"{folder}: a batch folder without job folders (<sequence>/<noise>/seed<k>/steps.csv)")
        # sequences by name, their noise types in a run's order (none, gaussian, impulse), not by name
        rank = {kind: i for i, kind in enumerate(NOISE_KINDS)}
        keys = sorted(by_key, key=lambda key: (key[0], rank.get(key[1], len(rank)), key[1]))
        found = [Group(f"{sequence} / {noise}", by_key[(sequence, noise)], noise) for sequence, noise in keys]
    if len(found) > limits.MAX_PLOT_PANELS:
        raise InputError(f"{folder}: more than {limits.MAX_PLOT_PANELS} panels to draw, over the limit of one figure")
    return found


@functools.lru_cache(maxsize=8)
def _cached_steps(run: Path, identity: tuple) -> tuple[list[str], dict]:
    return read_steps(run)


def _read_steps_once(run: Path) -> tuple[list[str], dict]:
    """read_steps(run), read once per figure set (the cache knows the file by size, mtime and inode)."""
    try:
        stat = (run / RUN_STEPS).stat()
        identity = (stat.st_size, stat.st_mtime_ns, stat.st_ino)
    except OSError:
        return read_steps(run)  # which names what is wrong
    return _cached_steps(run, identity)


def _steps(run: Path, noise: str) -> tuple[list[str], dict]:
    """read_steps(run)'s arrays of one noise type."""
    learners, by_noise = _read_steps_once(run)
    if noise not in by_noise:
        raise InputError(f"{run / 'steps.csv'}: no steps of noise {noise}")
    return learners, by_noise[noise]


def _unit(params: dict) -> str:
    return params["gain_unit"]


# ---------------------------------------------------------------- layout


def _figure(plt, n: int, width: float, min_panel_in: float, aspect: float, rows_per_panel: int = 1, extra_in=0.5):
    """A figure `width` inches wide with n panels, as many across as fit; each panel `rows_per_panel` axes tall.

    Unused grid cells are removed (no empty panel). Returns (fig, [[axes of panel i]]).
    """
    across = max(1, min(n, int(width // min_panel_in)))
    rows = math.ceil(n / across)
    across = math.ceil(n / rows)  # balanced rows: 3 panels fill one row rather than 2 + 1
    height = rows * (width / across) * aspect + extra_in
    if height > limits.MAX_FIGURE_IN:
        raise InputError(
            f"{n} panels at --width {width:g} need a figure {height:.0f} in tall, over the limit of "
            f"{limits.MAX_FIGURE_IN:g} in; plot fewer runs or a wider figure"
        )
    heights = ([3] + [2] * (rows_per_panel - 1)) * rows
    fig, axes = plt.subplots(
        rows * rows_per_panel,
        across,
        figsize=(width, height),
        squeeze=False,
        layout="constrained",
        gridspec_kw=dict(height_ratios=heights),
    )
    out = []
    for i in range(rows * across):
        r, c = divmod(i, across)
        cells = [axes[r * rows_per_panel + k][c] for k in range(rows_per_panel)]
        if i < n:
            out.append(cells)
        else:
            for ax in cells:
                fig.delaxes(ax)
    return fig, out


def _legend_below(fig, axes, width: float) -> None:
    """One legend for the figure, below the panels, so that it covers no curve."""
    handles, labels = {}, {}
    for ax in axes:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles[label], labels[label] = handle, label
    if handles:
        entry_in = 0.45 + 0.07 * max(len(label) for label in labels)  # handle + text at fontsize small
        ncols = max(1, min(len(handles), int((width - 0.2) // entry_in)))
        fig.legend(
            list(handles.values()),
            list(labels),
            loc="outside lower center",
            fontsize="small",
            ncols=ncols,
            frameon=False,
        )
        # the legend gets its own room: the panels keep the height they were given
        fig.set_figheight(fig.get_figheight() + 0.19 * math.ceil(len(handles) / ncols))


def _x_values(series: dict, x: str) -> np.ndarray:
    if x == "step":
        return series["step"]
    if x == "scan":
        return series["scan_index"]
    if "t_s" in series:
        return series["t_s"]
    return (series["t_us"] - series["t_us"][0]) / 1e6


def rolling_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each step (fewer at the start); NaN values are left out."""
    ok = ~np.isnan(values)
    sums = np.cumsum(np.where(ok, values, 0.0))
    counts = np.cumsum(ok)
    lag_sums, lag_counts = np.zeros_like(sums), np.zeros_like(counts)
    if window < len(values):
        lag_sums[window:], lag_counts[window:] = sums[:-window], counts[:-window]
    with np.errstate(invalid="ignore", divide="ignore"):
        return (sums - lag_sums) / (counts - lag_counts)


def _mean_std(curves: list) -> tuple[np.ndarray, np.ndarray | None]:
    """Mean and sample std (ddof 1) over seeds, step by step over the steps every seed has; std None for one."""
    n = min(len(c) for c in curves)
    stack = np.vstack([c[:n] for c in curves])
    if len(curves) == 1:
        return stack[0], None
    with np.errstate(invalid="ignore"):
        return np.nanmean(stack, axis=0), np.nanstd(stack, axis=0, ddof=1)


def _band(ax, xs, mean, std, name: str, label: str, marks: int) -> None:
    ax.plot(xs, mean, label=label, linewidth=1.2, markersize=3.5, markevery=marks, **_style(name))
    if std is not None:
        ax.fill_between(xs, mean - std, mean + std, color=_style(name)["color"], alpha=0.18, linewidth=0)


# ---------------------------------------------------------------- the kinds


def hindsight_view_errors(expected: np.ndarray, realized: np.ndarray, bins: int, beta: float) -> np.ndarray:
    """Per step |clip(r + c[bin(r)], 0, beta) - r*| with c the best fixed offset per bin over the whole pass.

    The error of the hindsight floor at each view (view level, horizon 1): its mean is the
    hindsight row's mae in summary.csv.
    """
    from .hindsight import best_fixed_offset
    from .learners import Binning

    binning = Binning(bins, beta, 1)
    r, r_star = binning.clip(expected), binning.clip(realized)
    cells = binning.bin_index(r)
    offsets = np.zeros(bins)
    order = np.argsort(cells, kind="stable")  # each bin's items together, in step order
    starts = np.flatnonzero(np.diff(cells[order], prepend=-1))
    for items in np.split(order, starts[1:]):
        offsets[cells[items[0]]] = best_fixed_offset(r[items], r_star[items], beta)[0]
    return np.abs(np.clip(r + offsets[cells], 0.0, beta) - r_star)


def _hindsight_curve(group: Group, params: dict, window: int):
    """(rolling error curves per seed, label) of hindsight's fixed offsets, or (pass means, label) when
    its per-view error cannot be rebuilt from steps.csv (ray level, or a horizon over 1)."""
    if not {"hindsight", "apg"} & set(params["learners"]):
        return [], ""  # the run computed no hindsight (it comes with apg or when asked for)
    if params["level"] == "view" and params["horizon"] == 1:
        curves = []
        for run in group.runs:
            series = _steps(run, group.noise)[1]
            errors = hindsight_view_errors(series["expected"], series["realized"], params["bins"], params["beta"])
            curves.append(rolling_mean(errors, window))
        return curves, _label("hindsight")
    means = []
    for run in group.runs:
        for line, row in enumerate(_summary_rows(run), start=2):
            if row["noise"] == group.noise and row["learner"] == "hindsight" and row.get("mae"):
                means.append(_cell_number(run / RUN_SUMMARY, line, "mae", row["mae"]))
    return means, f"{_label('hindsight')}: mean of the pass"


def draw_error(plt, folder, width: float, x: str = "step", window: int = 10):
    """Each learner's error over time (rolling mean; a batch: mean ± std over seeds), hindsight's own too."""
    import matplotlib.ticker as ticker

    items = groups(folder)
    fig, axes = _figure(plt, len(items), width, PANEL_MIN_IN, 0.72)
    for group, (ax,) in zip(items, axes):
        params = run_parameters(group.runs[0])
        learners, series = _steps(group.runs[0], group.noise)
        xs_all = _x_values(series, x)
        per_run = [_steps(run, group.noise)[1] for run in group.runs]
        for name in learners:
            mean, std = _mean_std([rolling_mean(s[f"error_{name}"], window) for s in per_run])
            _band(ax, xs_all[: len(mean)], mean, std, name, _label(name), max(1, len(mean) // 8))
        curves, label = _hindsight_curve(group, params, window)
        if curves and isinstance(curves[0], np.ndarray):
            mean, std = _mean_std(curves)
            _band(ax, xs_all[: len(mean)], mean, std, "hindsight", label, len(mean) + 1)
            if len(mean) == 1:  # a one-step pass: a line of one point shows nothing, a mark does
                ax.lines[-1].set_marker("o")
        elif curves:
            ax.axhline(float(np.mean(curves)), label=label, linewidth=1.2, **_style("hindsight"))
        what = "per ray" if params["level"] == "ray" else "per view"
        seeds = f", {group.seeds} (mean ± std)" if len(group.runs) > 1 else ""
        ax.set_title(f"{group.title}{seeds}\nrolling mean of the last {window} steps", fontsize="small")
        ax.set_xlabel(X_LABELS[x])
        if x == "step":  # steps are whole: a short pass got ticks at 2.5, one step an axis of -0.04 .. 0.04
            ax.xaxis.set_major_locator(ticker.MaxNLocator(integer=True, min_n_ticks=1))
            if 0 < len(xs_all) < 10:
                ax.set_xlim(float(xs_all[0]) - 0.5, float(xs_all[-1]) + 0.5)
        ax.set_ylabel(f"error {what} ({_unit(params)})")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    _legend_below(fig, [a for (a,) in axes], width)
    return fig


def _scatter_items(group: Group, run: Path, params: dict) -> tuple[dict, np.ndarray, int | None]:
    """({learner: estimates}, realized, saved scans or None): per ray from rays_<noise>.npz at --level ray, else per view."""
    learners, series = _steps(run, group.noise)
    rays_path = run / f"rays_{group.noise}.npz"
    if params["level"] == "ray" and rays_path.exists():
        rays = read_rays(rays_path)
        estimates = {name: rays[f"estimate_{name}"] for name in learners if f"estimate_{name}" in rays}
        return {"baseline": rays["expected"], **estimates}, rays["realized"], int(np.unique(rays["step"]).size)
    estimates = {name: series[f"estimate_{name}"] for name in learners if f"estimate_{name}" in series}
    return {"baseline": series["expected"], **estimates}, series["realized"], None


def draw_scatter(plt, folder, width: float, bins: int = 40):
    """2-D histograms of (estimate, realized r*) before correction (baseline) and after (apg), one colour scale."""
    import matplotlib.colors as colors
    import matplotlib.ticker as ticker

    items = groups(folder)
    panels, saved, level = [], set(), "view"
    for group in items:
        params = run_parameters(group.runs[0])
        beta = float(params["beta"])
        counts = {}
        for run in group.runs:  # a batch: the seeds' items pooled
            estimates, realized, scans = _scatter_items(group, run, params)
            saved.add(scans)
            after = "apg" if "apg" in estimates else next((n for n in estimates if n != "baseline"), "baseline")
            for name in dict.fromkeys(("baseline", after)):  # once when baseline is the only learner
                ok = ~(np.isnan(estimates[name]) | np.isnan(realized))
                hist = np.histogram2d(estimates[name][ok], realized[ok], bins=bins, range=[[0, beta], [0, beta]])[0]
                counts[name] = counts.get(name, 0) + hist
        level = "ray" if None not in saved else "view"
        panels.append((group, params, beta, counts))
    top = max(float(c.max()) for *_, counts in panels for c in counts.values())
    if level == "ray":  # one bin of thousands of rays would flatten the rest on a linear scale
        norm = colors.LogNorm(vmin=1, vmax=max(top, 10.0))
    else:
        norm = colors.Normalize(vmin=0, vmax=max(top, 1.0))
    fig, axes = _figure(plt, sum(len(c) for *_, c in panels), width, SQUARE_MIN_IN, 1.15, extra_in=1.1)
    across = max(i for i in range(1, len(axes) + 1) if axes[i - 1][0].get_subplotspec().rowspan.start == 0)
    image, index = None, 0
    for group, params, beta, counts in panels:  # two histograms a group; one when baseline is the only learner
        unit = _unit(params)
        for (name, hist), when in zip(counts.items(), ("before", "after")):
            (ax,) = axes[index]
            edges = np.linspace(0, beta, bins + 1)
            image = ax.pcolormesh(
                edges, edges, np.ma.masked_equal(hist.T, 0), cmap="viridis", norm=norm, shading="flat", rasterized=True
            )
            ax.plot([0, beta], [0, beta], color="#888888", linewidth=0.8, linestyle="--")
            ax.set_xlim(0, beta)
            ax.set_ylim(0, beta)
            ax.set_box_aspect(1)
            ax.locator_params(nbins=3)
            ax.tick_params(labelsize="x-small")
            pooled = f", {group.seeds} pooled" if len(group.runs) > 1 else ""
            ax.set_title(f"{group.title}{pooled}\n{when}: {_label(name)}", fontsize="x-small")
            ax.set_xlabel(f"{'expected r' if name == 'baseline' else 'estimate'} ({unit})", fontsize="x-small")
            if index % across == 0:  # one y label per row of panels
                ax.set_ylabel(f"realized r* ({unit})", fontsize="x-small")
            index += 1
    what = "rays" if level == "ray" else "views"
    bar = fig.colorbar(image, ax=[a for (a,) in axes], location="bottom", shrink=0.6, aspect=30)
    bar.set_label(f"{what} per cell", fontsize="small")
    # a column of square panels leaves the layout slack it gives back at the bottom, where the bar's
    # ticks slipped a few pixels off a tall figure: keep a margin of 0.15 in there
    height = fig.get_size_inches()[1]
    fig.get_layout_engine().set(rect=(0, 0.15 / height, 1, 1 - 0.15 / height))
    bar.ax.tick_params(labelsize="x-small")
    if level == "view":
        bar.locator = ticker.MaxNLocator(integer=True)
        bar.update_ticks()
    if level == "ray":
        scans = sorted(s for s in saved if s is not None)
        fig.suptitle(
            f"per ray: only the first {'/'.join(map(str, scans))} scans, saved by --save-rays", fontsize="small"
        )
    elif params["level"] == "ray":
        fig.suptitle("per view: no rays_<noise>.npz (run with --save-rays N for rays)", fontsize="small")
    return fig


def _offsets_path(run: Path, noise: str) -> Path:
    return run / f"offsets_{noise}.csv"


def _full(cells: np.ndarray, shape: tuple) -> np.ndarray:
    """`cells` (s x bin, as a file held them) in an array of the run's shape, NaN where the file had none."""
    out = np.full(shape, np.nan)
    out[: cells.shape[0], : cells.shape[1]] = cells
    return out


def _drawn_positions(horizon: int) -> list[int]:
    return sorted({round(v) for v in np.linspace(0, horizon - 1, min(horizon, limits.MAX_DRAWN_POSITIONS))})


def draw_offsets(plt, folder, width: float):
    """δ per bin as lines (per learner, per drawn horizon position; a batch: mean ± std over seeds) and
    the items per bin below; a cell no item reached is a gap (its δ is the initial 0, not learned), a grey rug
    marks the bins never reached."""
    items = groups(folder)
    loaded = []
    for group in items:
        params = run_parameters(group.runs[0])
        tables = []
        for run in group.runs:
            path = _offsets_path(run, group.noise)
            if not path.exists():
                raise _not_there(f"{path}: no offsets file (written by apgame-eval run with the apg or ogd learner)")
            tables.append(read_offsets(path, params["bins"], params["horizon"]))
        loaded.append((group, params, tables))
    fig, axes = _figure(plt, len(items), width, PANEL_MIN_IN, 0.9, rows_per_panel=2)
    for (group, params, tables), (top, bottom) in zip(loaded, axes):
        learners = list(dict.fromkeys(name for t in tables for name in t))
        shape = (params["horizon"], params["bins"])  # read_offsets keeps every cell inside them
        edges = np.linspace(0.0, float(params["beta"]), params["bins"] + 1)
        centres = (edges[:-1] + edges[1:]) / 2
        counts = [_full(t["apg"][2], shape) for t in tables if "apg" in t and t["apg"][2] is not None]
        items_by_s = np.nansum(counts, axis=0) if counts else None  # summed over seeds
        items_per_bin = items_by_s.sum(axis=0) if counts else None
        positions = _drawn_positions(params["horizon"])
        for name in learners:
            for s in positions:
                mean, std = _mean_std([_full(t[name][0], shape)[s] for t in tables if name in t])
                if counts:  # δ of a cell no item reached is the initial 0: shown as a gap
                    mean = np.where(items_by_s[s] > 0, mean, np.nan)
                label = _label(name) + (f", s = {s}" if len(positions) > 1 else "")
                style = dict(_style(name), alpha=1.0 - 0.6 * positions.index(s) / max(1, len(positions) - 1))
                top.plot(centres, mean, label=label, drawstyle="steps-mid", linewidth=1.1, markersize=3, **style)
                if std is not None:
                    top.fill_between(centres, mean - std, mean + std, step="mid", color=style["color"], alpha=0.15)
        unit = _unit(params)
        for ax in (top, bottom):
            ax.set_xlim(edges[0], edges[-1])
            ax.grid(True, alpha=0.3)
        if items_per_bin is not None and np.any(items_per_bin == 0):  # a grey rug under the bins never reached
            top.fill_between(
                centres,
                0,
                0.05,
                where=items_per_bin == 0,
                step="mid",
                color="#AAAAAA",
                linewidth=0,
                transform=top.get_xaxis_transform(),
                label="bin never reached (δ = 0)",
            )
        top.axhline(0, color="#888888", linewidth=0.6)
        seeds = f", {group.seeds} (mean ± std)" if len(group.runs) > 1 else ""
        top.set_title(f"{group.title}{seeds}", fontsize="small")
        top.set_ylabel(f"δ ({unit})", fontsize="small")
        top.tick_params(labelbottom=False)
        if items_per_bin is not None:
            bottom.stairs(items_per_bin, edges, fill=True, color="#0072B2", alpha=0.8)
            bottom.set_ylabel("items per bin" + (" (all seeds)" if len(group.runs) > 1 else ""), fontsize="small")
        else:
            in_file = np.isfinite(_full(tables[0][learners[0]][0], shape)[0]).astype(float)
            bottom.stairs(in_file, edges, fill=True, color="#0072B2", alpha=0.8)
            bottom.set_ylabel("bins in the file", fontsize="small")
        bottom.yaxis.get_major_locator().set_params(integer=True)
        bottom.set_ylim(bottom=0)
        bottom.set_xlabel(f"expected gain r ({unit})")
    _legend_below(fig, [a for pair in axes for a in pair], width)
    return fig


def _log_ticks(axis, low: float, high: float) -> None:
    """At least two labelled ticks on a log axis that spans less than a few decades."""
    import matplotlib.ticker as ticker

    decades = math.log10(high / low) if low > 0 and high > low else 0.0
    if decades >= 3:
        return
    subs = (1.0, 2.0, 5.0) if decades >= 1 else (1.0, 2.0, 3.0, 5.0)
    axis.set_major_locator(ticker.LogLocator(base=10, subs=subs))
    axis.set_major_formatter(ticker.FuncFormatter(lambda value, _: f"{value:g}"))
    axis.set_minor_formatter(ticker.NullFormatter())


def draw_regret(plt, folder, width: float):
    """ρ(t) of apg against t on log-log axes (a batch: mean ± std over seeds), t^0.5 and t^0.75 guides."""
    items = groups(folder)
    fig, axes = _figure(plt, len(items), width, PANEL_MIN_IN, 0.72)
    for group, (ax,) in zip(items, axes):
        curves = []
        for run in group.runs:
            series = _steps(run, group.noise)[1]
            if "regret" not in series or np.isnan(series["regret"]).all():
                raise _not_there(f"{run / 'steps.csv'}: no regret (written at view level with the apg learner)")
            curves.append(series["regret"])
        mean, std = _mean_std(curves)
        t = np.arange(1, len(mean) + 1, dtype=float)
        shown = ~np.isnan(mean) & (mean > 0)
        if not shown.any():
            raise _not_there(f"{group.runs[0] / 'steps.csv'}: the regret is never positive")
        t, mean = t[shown], mean[shown]
        std = None if std is None else np.minimum(std[shown], 0.999 * mean)  # a log axis: keep the band above 0
        _band(ax, t, mean, std, "apg", f"{_label('apg')} ρ(t)", max(1, len(t) // 8))
        ax.set_xscale("log")
        ax.set_yscale("log")
        span = np.array([t[0], t[-1]])
        for exponent, style in ((0.5, ":"), (0.75, "--")):
            ax.plot(
                span,
                mean[-1] * (span / t[-1]) ** exponent,
                color="#888888",
                linestyle=style,
                linewidth=0.9,
                label=rf"$\propto t^{{{exponent:g}}}$",
            )
        ax.set_xlim(t[0] / 1.1, t[-1] * 1.1)
        low, high = ax.get_ylim()
        _log_ticks(ax.xaxis, t[0], t[-1])
        _log_ticks(ax.yaxis, low, high)
        seeds = f", {group.seeds} (mean ± std)" if len(group.runs) > 1 else ""
        ax.set_title(f"{group.title}{seeds}", fontsize="small")
        ax.set_xlabel("views t")
        ax.set_ylabel(f"regret ρ(t) ({_unit(run_parameters(group.runs[0]))})")
        ax.grid(True, which="both", alpha=0.3)
    _legend_below(fig, [a for (a,) in axes], width)
    return fig


def _map_path(run: Path, noise: str) -> Path:
    return run / f"map_{noise}.ply"


def sensor_path(run: Path, noise: str) -> tuple[np.ndarray | None, str]:
    """(N x 3 sensor positions at the pass's evaluated scans, "") from the run's pose file, or (None, why not)."""
    from .datasets.m3ed import read_pose_table

    try:
        doc = json.loads((run / RUN_CONFIG).read_text(encoding="utf-8"))
        files = [Path(f["path"]) for f in doc.get("input_files", [])[1:]]
    except (OSError, ValueError, AttributeError, KeyError, TypeError, RecursionError):
        return None, f"{run / RUN_CONFIG} names no pose file"
    files = [f for f in files if f.suffix == ".h5"]
    if not files:
        return None, "the run's poses are not in a pose file (a bag's TF)"
    if not files[0].is_file():
        return None, f"{files[0]}: not found"
    table = read_pose_table(files[0])
    t_us = np.clip(_steps(run, noise)[1]["t_us"], table.t_first_us, table.t_last_us)
    return table.interpolate(t_us)[:, :3, 3], ""


def _top_view(vertices: dict, resolution: float) -> tuple[np.ndarray, tuple]:
    """(highest z per x-y cell, NaN where none; extent), cells of `resolution`, coarser past MAX_MAP_IMAGE_SIDE."""
    xs, ys, zs = vertices["x"], vertices["y"], vertices["z"]
    span = max(float(np.ptp(xs)), float(np.ptp(ys)), resolution)
    cell = max(resolution, span / (limits.MAX_MAP_IMAGE_SIDE - 1))
    ix = np.floor((xs - xs.min()) / cell).astype(np.int64)
    iy = np.floor((ys - ys.min()) / cell).astype(np.int64)
    top = np.full((int(iy.max()) + 1, int(ix.max()) + 1), -np.inf)
    np.maximum.at(top, (iy, ix), zs)
    extent = (xs.min(), xs.min() + top.shape[1] * cell, ys.min(), ys.min() + top.shape[0] * cell)
    return np.where(np.isinf(top), np.nan, top), extent


def _why_no_map(run: Path) -> str:
    """Why a run folder holds no map: it ran without --export-map, it was cut short before its end
    (where maps are written), or the file went since."""
    if not run_parameters(run).get("export_map"):
        return "rerun apgame-eval run with --export-map"
    if any(row.get("complete") == "false" for row in _summary_rows(run)):
        return "the run was cut short before its end, where maps are written; resume or rerun it"
    return "the run had --export-map and the file is gone; rerun it to write the map again"


def draw_map(plt, folder, width: float):
    """Top view of each pass's final map (occupied voxels, highest z per cell, one colour scale) and the
    sensor path; a batch: its first seed per (sequence, noise)."""
    import matplotlib.colors as colors

    items = groups(folder)
    views, notes = [], []
    for group in items:
        run = group.runs[0]
        if not _map_path(run, group.noise).exists():
            raise _not_there(f"{_map_path(run, group.noise)}: no map; {_why_no_map(run)}")
        vertices = read_ply_vertices(_map_path(run, group.noise))
        if len(vertices["x"]) == 0:
            raise _not_there(f"{_map_path(run, group.noise)}: no occupied voxel to draw")
        top, extent = _top_view(vertices, float(run_parameters(run)["resolution"]))
        path, why = sensor_path(run, group.noise)
        if path is None:
            notes.append(f"map {group.title}: no sensor path drawn ({why})")
        views.append((group, top, extent, path))
    norm = colors.Normalize(
        vmin=min(float(np.nanmin(v[1])) for v in views), vmax=max(float(np.nanmax(v[1])) for v in views)
    )
    fig, axes = _figure(plt, len(items), width, PANEL_MIN_IN, 0.8)
    image = None
    for (group, top, extent, path), (ax,) in zip(views, axes):
        # antialiased resampling: a grid finer than the screen would otherwise alias into moiré
        image = ax.imshow(
            np.ma.masked_invalid(top),
            origin="lower",
            extent=extent,
            cmap="viridis",
            norm=norm,
            interpolation="antialiased",
            interpolation_stage="rgba",
        )
        if path is not None:
            ax.plot(path[:, 0], path[:, 1], color="#D55E00", linewidth=1.4, label="sensor path")
            ax.plot(path[:1, 0], path[:1, 1], color="#D55E00", marker="o", markersize=4, linestyle="none")
        ax.set_aspect("equal", adjustable="datalim")  # the box keeps its cell: the colour bar matches its height
        seed = f", {group.runs[0].name} of {group.seeds}" if len(group.runs) > 1 else ""
        ax.set_title(f"{group.title}{seed}", fontsize="small")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.colorbar(image, ax=[a for (a,) in axes], label="highest occupied z (m)", aspect=30, pad=0.02)
    _legend_below(fig, [a for (a,) in axes], width)
    fig.notes = notes
    return fig


def _bar_values(folder: Path, metric: str):
    """[(group label, learner, mean, std or None, seeds)] from batch_summary.csv or a run's summary.csv."""
    if is_batch(folder):
        path = folder / BATCH_SUMMARY
        columns = (f"{metric}_mean", f"{metric}_std", "count")
        _, texts, numbers = read_csv_columns(
            path,
            ("sequence", "noise", "learner") + columns,
            "a batch_summary.csv of apgame-eval batch",
            numeric=columns,
        )
        mean, std, seeds = numbers[columns[0]], numbers[columns[1]], numbers["count"]
        first = texts["sequence"]
    else:
        path = folder / RUN_SUMMARY
        if not path.exists():
            raise InputError(f"{path}: no summary.csv (expected a run folder of apgame-eval run or batch's --out)")
        _, texts, numbers = read_csv_columns(
            path, ("dataset", "noise", "learner", metric), "a summary.csv of apgame-eval run", numeric=(metric,)
        )
        mean = numbers[metric]
        std, seeds, first = np.full_like(mean, np.nan), np.ones_like(mean), texts["dataset"]
    if not texts["learner"]:
        raise InputError(f"{path}: no rows to draw")
    return [
        (f"{a}\n{b}", name, m, None if math.isnan(s) else s, k)
        for a, b, name, m, s, k in zip(first, texts["noise"], texts["learner"], mean, std, seeds)
    ]


def _metric_label(metric: str, unit: str) -> str:
    units = {c.name: c.unit for c in SUMMARY_BASE}
    if metric not in units:
        raise InputError(f"--metric {metric}: expected one of mae, mae_view, reduction_pct, regret")
    shown = {"gain": unit, "": None}.get(units[metric], units[metric])
    return f"{metric} ({shown})" if shown else metric


def draw_bars(plt, folder, width: float, metric: str = "mae"):
    """Mean ± std over seeds of `metric` per (sequence x noise) group and learner (a run: its values, no std)."""
    folder = Path(folder)
    values = _bar_values(folder, metric)
    unit = _unit(run_parameters(groups(folder)[0].runs[0]))
    names = list(dict.fromkeys(g for g, *_ in values))
    learners = list(dict.fromkeys(name for _, name, *_ in values))
    fig, axes = _figure(plt, 1, width, PANEL_MIN_IN, 0.55, extra_in=0.8)
    ax = axes[0][0]
    bar = 0.8 / len(learners)
    single = False
    for i, name in enumerate(learners):
        cells = {g: (m, s, k) for g, n, m, s, k in values if n == name}
        means = np.array([cells.get(g, (math.nan, None, 0))[0] for g in names])
        stds = np.array([cells.get(g, (math.nan, None, 0))[1] for g in names], dtype=float)  # None: no bar drawn
        xs = np.arange(len(names)) - 0.4 + bar * (i + 0.5)
        ax.bar(
            xs,
            np.nan_to_num(means),
            bar,
            yerr=stds if is_batch(folder) else None,
            capsize=2,
            label=_label(name),
            color=_style(name)["color"],
            hatch=HATCHES.get(name, ""),
            edgecolor="black",
            linewidth=0.5,
        )
        for x, g in zip(xs, names):
            if is_batch(folder) and g in cells and cells[g][2] == 1:
                single = True
                ax.annotate(
                    "1", (x, cells[g][0]), xytext=(0, 2), textcoords="offset points", ha="center", fontsize="xx-small"
                )
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, fontsize="small")
    ax.set_ylabel(_metric_label(metric, unit))
    if is_batch(folder):
        note = "mean ± std over seeds" + ("\n1 = a single seed, no error bar" if single else "")
    else:
        note = "one run: no error bars (plot a batch for ± std)"
    ax.set_title(note, fontsize="small")
    ax.grid(True, axis="y", alpha=0.3)
    _legend_below(fig, [ax], width)
    return fig


def _choices(run: Path, noise: str) -> tuple[list[str], dict]:
    """(learners and random in the file's order, {learner: {"regret_choice", "hit": arrays per step}}) of one
    noise type in RUN/choices.csv (the oracle left out: its regret is 0 by definition)."""
    path = run / RUN_CHOICES
    if not path.exists():
        raise _not_there(f"{path}: no choices.csv (written by a run with --candidates)")
    required = ("noise", "step", "learner", "regret_choice", "hit")
    _, texts, numbers = read_csv_columns(path, required, "a choices.csv of apgame-eval run", numeric=required[3:])
    noise_of, learner_of = np.asarray(texts["noise"]), np.asarray(texts["learner"])
    learners = [n for n in dict.fromkeys(texts["learner"]) if n != "oracle"]
    mine = noise_of == noise
    if not mine.any():
        raise InputError(f"{path}: no choices of noise {noise}")
    series = {n: {c: numbers[c][mine & (learner_of == n)] for c in required[3:]} for n in learners}
    return learners, series


def draw_choices(plt, folder, width: float, window: int = 10):
    """With --candidates: each learner's regret of its pick among the next recorded views over time (rolling
    mean; a batch: mean ± std over seeds) beside the random pick's, and below, the hit rates as bars."""
    items = groups(folder)
    fig, axes = _figure(plt, len(items), width, CHOICE_PANEL_MIN_IN, 0.9, rows_per_panel=2, extra_in=0.9)
    for group, (ax, ax_hit) in zip(items, axes):
        per_run = [_choices(run, group.noise) for run in group.runs]
        learners = per_run[0][0]
        hits = []
        for name in learners:
            curves = [rolling_mean(series[name]["regret_choice"], window) for _, series in per_run if name in series]
            mean, std = _mean_std(curves)
            _band(ax, np.arange(len(mean)), mean, std, name, _label(name), max(1, len(mean) // 8))
            hits.append([100.0 * float(np.mean(series[name]["hit"])) for _, series in per_run if name in series])
        positions = np.arange(len(learners))
        for x, name, values in zip(positions, learners, hits):
            spread = float(np.std(values, ddof=1)) if len(values) > 1 else None
            ax_hit.bar(x, float(np.mean(values)), yerr=spread, color=_style(name)["color"], hatch=HATCHES.get(name, ""))
        ax_hit.set_xticks(positions, [_label(n) for n in learners], fontsize="x-small", rotation=20)
        ax_hit.set_ylabel("hit rate (%)")
        ax_hit.set_ylim(0, 100)
        ax_hit.grid(True, axis="y", alpha=0.3)
        seeds = f", {group.seeds} (mean ± std)" if len(group.runs) > 1 else ""
        h = run_parameters(group.runs[0]).get("candidates")
        h = h if isinstance(h, int) and not isinstance(h, bool) else "?"  # config.json is untrusted
        ax.set_title(f"{group.title}{seeds}\npick among {h} views, mean of the last {window}", fontsize="small")
        ax.set_xlabel(X_LABELS["step"])
        ax.set_ylabel(f"regret ({_unit(run_parameters(group.runs[0]))})")
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
    _legend_below(fig, [a for a, _ in axes], width)
    return fig


def _calibration_path(run: Path, noise: str) -> Path:
    return run / f"calibration_{noise}.csv"


def read_calibration(path) -> dict:
    """learner -> (estimate_low, estimate_high, calibrated, (mcb, dsc, unc)) of a calibration_<noise>.csv,
    the pieces in the file's order; InputError naming the file and line of a blank or unordered cell."""
    path = Path(path)
    numeric = [c.name for c in CALIBRATION if c.type in (int, float)]
    _, texts, numbers = read_csv_columns(path, CALIBRATION_COLUMNS, "a calibration csv of apgame-eval run", numeric)
    for column in numeric:
        blank = np.flatnonzero(np.isnan(numbers[column]))
        if blank.size:
            raise InputError(f"{path}: line {int(blank[0]) + 2}: {column} is blank (expected a number)")
    out = {}
    learners = np.array(texts["learner"], dtype=object)
    for name in dict.fromkeys(texts["learner"]):
        rows = np.flatnonzero(learners == name)
        low, high, cal = (numbers[c][rows] for c in ("estimate_low", "estimate_high", "calibrated"))
        if np.any(low > high) or np.any(high[:-1] > low[1:]) or np.any(np.diff(cal) < 0):
            raise InputError(f"{path}: learner {name}: pieces out of order (not an isotonic fit)")
        split = tuple(float(numbers[c][rows[0]]) for c in ("mcb", "dsc", "unc"))
        out[name] = (low, high, cal, split)
    return out


def draw_calibration(plt, folder, width: float):
    """The reliability curve of each learner's view estimates: the isotonic fit of r* on the estimate as a
    step line (a batch: one per seed), the diagonal of a calibrated estimate, and in a corner of the
    panel each learner's MCB and DSC (a batch: their means over seeds)."""
    items = groups(folder)
    loaded = []
    for group in items:
        tables = []
        for run in group.runs:
            path = _calibration_path(run, group.noise)
            if not path.exists():
                raise _not_there(f"{path}: no calibration file (written by apgame-eval run since it has intervals)")
            tables.append(read_calibration(path))
        loaded.append((group, run_parameters(group.runs[0]), tables))
    fig, axes = _figure(plt, len(items), width, PANEL_MIN_IN, 1.0, extra_in=0.9)
    for (group, params, tables), (ax,) in zip(loaded, axes):
        learners = list(dict.fromkeys(name for t in tables for name in t))
        top, splits = 0.0, []
        for name in learners:
            fits = [t[name] for t in tables if name in t]
            for i, (low, high, cal, _) in enumerate(fits):
                xs, ys = np.column_stack([low, high]).ravel(), np.repeat(cal, 2)
                style = dict(_style(name), markersize=3, markevery=(0, 2))
                label = _label(name) if i == 0 else None
                ax.plot(xs, ys, label=label, linewidth=1.1, alpha=1.0 if len(tables) == 1 else 0.6, **style)
                top = max(top, float(np.max(xs)), float(np.max(ys)))
            mcb, dsc = (float(np.mean([fit[3][k] for fit in fits])) for k in (0, 1))
            splits.append(f"{_label(name)}: MCB {mcb:.3g}, DSC {dsc:.3g}")
        top = top if top > 0 else float(params["beta"])
        ax.plot([0, top], [0, top], color="#888888", linewidth=0.6, linestyle="--", label="calibrated (r* = estimate)")
        ax.set_xlim(0, top * 1.02)
        ax.set_ylim(0, top * 1.02)
        if splits:
            ax.text(0.98, 0.02, "\n".join(splits), transform=ax.transAxes, ha="right", va="bottom", fontsize="xx-small")
        ax.grid(True, alpha=0.3)
        unit = _unit(params)
        seeds = f", {group.seeds}" if len(group.runs) > 1 else ""
        ax.set_title(f"{group.title}{seeds}", fontsize="small")
        ax.set_xlabel(f"view estimate ({unit})", fontsize="small")
        ax.set_ylabel(f"isotonic mean of r* ({unit})", fontsize="small")
    _legend_below(fig, [pair[0] for pair in axes], width)
    return fig


DRAW = {
    "error": draw_error,
    "scatter": draw_scatter,
    "offsets": draw_offsets,
    "regret": draw_regret,
    "map": draw_map,
    "bars": draw_bars,
    CHOICE_KIND: draw_choices,
    "calibration": draw_calibration,
}


# ---------------------------------------------------------------- options, figures, files


def output_format(out) -> str:
    suffix = Path(out).suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise InputError(f"--out {out}: expected a file name ending in .png, .pdf or .svg")
    return suffix


def check_options(kind: str, out, width: float, x: str, window: int, dpi: int) -> None:
    """InputError naming the option whose value is out of range; nothing is read or drawn before this."""
    output_format(out)
    if kind not in KINDS + (CHOICE_KIND, "all"):
        raise InputError(f"--kind {kind}: expected one of {', '.join(KINDS + (CHOICE_KIND,))}, all")
    if x not in X_AXES:
        raise InputError(f"--x {x}: expected one of {', '.join(X_AXES)}")
    if not limits.MIN_FIGURE_WIDTH_IN <= width <= limits.MAX_FIGURE_IN:  # also NaN
        raise InputError(f"--width {width}: expected {limits.MIN_FIGURE_WIDTH_IN:g} to {limits.MAX_FIGURE_IN:g} inches")
    if not 20 <= dpi <= limits.MAX_DPI:
        raise InputError(f"--dpi {dpi}: expected 20 to {limits.MAX_DPI}")
    if not 1 <= window <= limits.MAX_CSV_ROWS:
        raise InputError(f"--window {window}: expected 1 to {limits.MAX_CSV_ROWS} steps")


def figure(folder, kind: str, width: float = 7.0, x: str = "step", window: int = 10):
    """The Figure of one kind for FOLDER (a run or a batch); InputError when its data is missing or bad.

    Map figures carry `fig.notes` (what they could not draw, e.g. no pose file for the sensor path).
    """
    if kind not in DRAW:
        raise InputError(f"--kind {kind}: expected one of {', '.join(KINDS + (CHOICE_KIND,))}")
    plt = _pyplot()
    options = dict(x=x, window=window) if kind == "error" else dict(window=window) if kind == CHOICE_KIND else {}
    before = set(plt.get_fignums())
    try:
        fig = DRAW[kind](plt, Path(folder), width, **options)
    except BaseException:
        for number in set(plt.get_fignums()) - before:  # a figure half drawn when a file turned out bad
            plt.close(number)
        raise
    if not hasattr(fig, "notes"):
        fig.notes = []
    fit_texts(fig)
    return fig


def _wrapped(text: str, share: float, keep_units: bool = True) -> str:
    """`text` with each line wrapped to `share` of its length (at least 8 characters a line), between
    words only: `bits-per-ray` stays whole, and with keep_units a unit in parentheses too."""
    import re
    import textwrap

    def fill(line: str) -> str:
        # a unit in parentheses, "(bits-per-ray)" or "(evaluated scan)", stays on one line if it can
        kept = re.sub(r"\([^()]*\)", lambda m: m.group().replace(" ", "\u00a0"), line) if keep_units else line
        width = max(8, int(len(line) * share))
        return textwrap.fill(kept, width, break_long_words=False, break_on_hyphens=False).replace("\u00a0", " ")

    return "\n".join(fill(line) or line for line in text.split("\n"))


def _leaves_along(extent, canvas, vertical: bool) -> bool:
    """Whether a text's box passes the canvas's edges along its lines (up and down for a rotated label)."""
    if vertical:
        return extent.y0 < canvas.y0 - 1 or extent.y1 > canvas.y1 + 1
    return extent.x0 < canvas.x0 - 1 or extent.x1 > canvas.x1 + 1


def fit_texts(fig, rounds: int = 3) -> None:
    """Wrap onto more lines the titles and axis labels that leave the canvas, and the titles and x labels
    wider than their panel (they would run into the next one), then lay the figure out again: a narrow
    --width, or three noise types across, would otherwise cut them off."""
    for _ in range(rounds):
        fig.draw_without_rendering()  # constrained layout places everything on a draw; no pixels needed
        renderer, canvas = fig.canvas.get_renderer(), fig.bbox
        candidates = [(fig._suptitle, canvas.width, False)] if fig._suptitle is not None else []
        for ax in fig.axes:
            box = ax.get_window_extent(renderer)
            # a panel squeezed by the layout's first passes is no measure: a floor of a share of the figure
            width, height = max(box.width, 0.3 * canvas.width), max(box.height, 0.2 * canvas.height)
            candidates += [(ax.title, width, False), (ax.xaxis.label, width, False), (ax.yaxis.label, height, True)]
        changed = False
        for text, room, vertical in candidates:
            if not text.get_visible() or not text.get_text():
                continue
            extent = text.get_window_extent(renderer)
            size = extent.height if vertical else extent.width
            # only an overflow along the text's lines is mended by wrapping them (not one past the bottom)
            leaves = _leaves_along(extent, canvas, vertical)
            if (leaves or (not vertical and size > 1.02 * room)) and size > 0:
                share = 0.95 * min(room, size) / size
                wrapped = _wrapped(text.get_text(), share)
                if wrapped == text.get_text():  # no room even for the unit on a line of its own
                    wrapped = _wrapped(text.get_text(), share, keep_units=False)
                changed |= wrapped != text.get_text()
                text.set_text(wrapped)
        for ax in fig.axes:  # category names under bars: upright when they run off the canvas
            ticks = [t for t in ax.get_xticklabels() if t.get_visible() and t.get_text()]
            if ticks and ticks[0].get_rotation() == 0:
                if any(_leaves_along(t.get_window_extent(renderer), canvas, False) for t in ticks):
                    ax.tick_params(axis="x", labelrotation=90)
                    changed = True
        if not changed:
            return


def figures(folder, kind: str, out, width: float = 7.0, x: str = "step", window: int = 10):
    """(file, Figure or None, reason skipped) for `kind`, or for each kind with `all` (into <out stem>_<kind><suffix>).

    With `all` a kind whose data the folder does not hold is named and skipped; a single kind, or
    a file that is there but bad, raises InputError.
    """
    out = Path(out)
    if kind != "all":
        yield out, figure(folder, kind, width, x, window), ""
        return
    found = groups(folder)  # a folder that is neither a run nor a batch fails here, once
    with_choices = any((run / RUN_CHOICES).exists() for group in found for run in group.runs)
    for name in KINDS + ((CHOICE_KIND,) if with_choices else ()):
        try:
            fig = figure(folder, name, width, x, window)
        except InputError as exc:
            if not getattr(exc, "not_there", False):
                raise  # a file that is there but bad is bad input, also with `all`
            yield None, None, f"{name}: {exc}"
            continue
        yield out.with_name(f"{out.stem}_{name}{out.suffix}"), fig, ""


def save_figure(fig, out, dpi: int) -> Path:
    """Write `fig` to `out` (format by suffix) and close it; the canvas is checked against MAX_CANVAS_PIXELS first."""
    import matplotlib.pyplot as plt

    out = Path(out)
    try:
        width_in, height_in = fig.get_size_inches()
        pixels = width_in * dpi * height_in * dpi
        if pixels > limits.MAX_CANVAS_PIXELS:
            raise InputError(
                f"--dpi {dpi}: a {width_in:.1f} x {height_in:.1f} in figure would be {pixels / 1e6:.0f} "
                f"megapixels, over the limit of {limits.MAX_CANVAS_PIXELS / 1e6:.0f}"
            )
        out.parent.mkdir(parents=True, exist_ok=True)
        buffer = io.BytesIO()  # drawn whole before the file is opened: a failed draw leaves no torn file
        fig.savefig(buffer, format=output_format(out), dpi=dpi)
        out.write_bytes(buffer.getvalue())
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write the figure ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return out
