"""Every output column of a run (steps.csv, summary.csv, timing.csv, ...), its type, unit and formula, defined once.

Writers, readers, batch, plots and docs read the names here; the numbers in them are metrics.py's.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from .config import option_specs
from .formulas import FSMI, full_names
from .metrics import (  # lived here before
    LearnerTally,
    PassTally,
    StepSeries,
    calibration_rows,
    offset_rows,
    reduction_pct,
    regret,
    summary_rows,
)
from .outputs.files import RUN_CHOICES, RUN_STEPS, RUN_SUMMARY, RUN_TIMING
from .statistics import BOOTSTRAP_BLOCK_STEPS, BOOTSTRAP_MIN_BLOCKS, BOOTSTRAP_RESAMPLES

__all__ = [
    "CALIBRATION",
    "CALIBRATION_COLUMNS",
    "CHOICE_REFERENCES",
    "CHOICES",
    "CHOICES_COLUMNS",
    "CHOICE_SUMMARY",
    "DISPLAY_NAMES",
    "FILE_COLUMNS",
    "INTERVAL_COLUMNS",
    "MAP_PLY_PROPERTIES",
    "OFFSETS",
    "OFFSETS_COLUMNS",
    "RAYS_ARRAYS",
    "REDUCTION_INTERVAL",
    "STEP_BASE",
    "STEP_PER_FORMULA",
    "STEP_PER_LEARNER",
    "STEP_TAIL",
    "SUMMARY_BASE",
    "SUMMARY_COLUMNS",
    "SUMMARY_PARAMS",
    "SUMMARY_TAIL",
    "SUMMARY_STATS",
    "TIMING",
    "TIMING_COLUMNS",
    "Array",
    "Column",
    "column_types",
    "outputs_markdown",
    "parse_cell",
    "steps_columns",
    "summary_columns",
    # metrics.py's, re-exported
    "LearnerTally",
    "PassTally",
    "offset_rows",
    "reduction_pct",
    "regret",
    "summary_rows",
    "StepSeries",
    "calibration_rows",
]


@dataclass(frozen=True)
class Column:
    name: str
    type: type  # int, float, bool or str: what a cell reads back as (a blank cell is None)
    unit: str  # "gain" = the run's --gain-unit (bits-per-ray or bits-per-voxel); "" = none
    meaning: str


def _columns(*specs) -> tuple[Column, ...]:
    return tuple(Column(*spec) for spec in specs)


STEP_BASE = _columns(
    ("noise", str, "", "noise type of the pass: none, gaussian or impulse"),
    ("step", int, "", "evaluated scan number within the pass, from 0"),
    ("scan_index", int, "", "index of the sweep in the recording"),
    ("t_us", int, "us", "sweep end time (ts_end) on the recording's clock"),
    ("t_s", float, "s", "sweep end time relative to the pass's first evaluated sweep"),
    ("n_points", int, "", "returns integrated into the map (after noise)"),
    ("n_rays", int, "", "rays the scan's gains were measured on (= --rays; beams drawn with replacement if fewer)"),
    ("expected", float, "gain", "view expected gain r_t = mean over the K rays of clip(g_j, 0, beta)"),
    ("realized", float, "gain", "view realized gain r*_t = mean over the K rays of clip(g*_j, 0, beta)"),
    ("expected_raw_mean", float, "gain", "mean over the K rays of the unclipped expected gains g_j"),
    ("realized_raw_mean", float, "gain", "mean over the K rays of the unclipped realized gains g*_j"),
)
STEP_PER_FORMULA = _columns(
    (
        "expected@{formula}",
        float,
        "gain",
        "with --expected: r_t of a formula other than fsmi (mean over the K rays of its clipped gains)",
    ),
    ("expected_raw_mean@{formula}", float, "gain", "with --expected: mean of that formula's unclipped per-ray gains"),
)
STEP_PER_LEARNER = _columns(
    ("estimate_{learner}", float, "gain", "the learner's estimate (ray level: mean of the scan's K ray estimates)"),
    ("error_{learner}", float, "gain", "mean |estimate - r*| over the scan's items at the run's level"),
)
STEP_TAIL = _columns(
    (
        "regret",
        float,
        "gain",
        "view level with apg: rho(t), apg's losses so far - l* of the steps so far (exact); blank at ray level",
    ),
    ("known_voxels", int, "", "voxels of the map ever updated, after the scan"),
    ("map_entropy_bits", float, "bits", "entropy of the known voxels, after the scan"),
)

SUMMARY_BASE = _columns(
    ("dataset", str, "", "sequence name"),
    ("noise", str, "", "noise type of the pass"),
    (
        "learner",
        str,
        "",
        "baseline, apg, ogd, apg-ctx (apg-ctx-<feature> with several), apg-median or hindsight; `<learner>@<formula>` for an --expected formula but fsmi",
    ),
    ("level", str, "", "what one learner item is: view (one per scan) or ray (K per scan)"),
    ("steps", int, "", "scans evaluated in the pass"),
    ("items", int, "", "learner items scored: steps at view level, steps x K at ray level"),
    ("mae", float, "gain", "mean estimation error: mean over items of |estimate - r*|"),
    ("mae_view", float, "gain", "mean over scans of |mean of the scan's estimates - r*_t| (= mae at view level)"),
    ("reduction_pct", float, "%", "100 (1 - mae / mae of baseline); for x@f, of baseline@f"),
    (
        "regret",
        float,
        "gain",
        "apg and apg-median: the learner's item losses - l*, the best fixed offsets' loss (hindsight of the "
        "same formula); apg-ctx: the same against the best fixed offsets of its own cells (s, bin(r), bin(z))",
    ),
    ("clipped_pct", float, "%", "share of per-ray expected gains above beta (of the row's formula)"),
    ("negative_pct", float, "%", "share of per-ray expected gains below 0 (of the row's formula)"),
    ("skipped_scans", int, "", "scans not scored: skipped by the reader or without any beam"),
    ("skip_reasons", str, "", "the skipped scans by reason, reason=count separated by spaces (e.g. corrupt_chunk=1)"),
    (
        "out_of_range_points",
        int,
        "",
        "returns and rays not integrated: outside the map's key range (+-2^23 voxels "
        "around the first origin) or not finite; over 1% of a pass's points stops the run",
    ),
    ("complete", bool, "", "false for a pass cut short (interrupt, failure)"),
)
# Run parameters repeated on every summary row, as (summary column, RunConfig field): a column
# takes its option's long name with underscores, as config.json's parameters and manifests do.
SUMMARY_PARAMS = (
    ("seed", "seed"), ("resolution", "resolution"), ("max_range", "max_range"), ("min_range", "min_range"),
    ("rays", "rays"), ("bins", "bins"), ("beta", "beta"), ("gain_unit", "gain_unit"),
    ("horizon", "horizon"), ("ogd_lr", "ogd_lr"), ("gaussian_frac", "gaussian_frac"),
    ("impulse_prob", "impulse_prob"), ("impulse_low", "impulse_low"), ("impulse_high", "impulse_high"),
    ("deskew", "deskew"), ("no_return_free", "no_return_free"),
    ("start", "start"), ("stop", "stop"), ("step", "step"),
)  # fmt: skip
# Columns added since, after the parameters so that the earlier columns stay a prefix of the header.
SUMMARY_TAIL = _columns(
    ("context_feature", str, "", "apg-ctx: its context feature (unknown-share, range or motion); blank elsewhere"),
    (
        "burn_in_steps",
        int,
        "",
        "apg-ctx with apg: the steps until its running mean error fell below apg's and stayed below to the "
        "end of the pass (0: below from the first step); blank elsewhere and when it is not below at the end",
    ),
)
_BOOTSTRAP = (
    f"circular block bootstrap over steps, blocks of {BOOTSTRAP_BLOCK_STEPS} scans, {BOOTSTRAP_RESAMPLES:,} resamples"
)
# after the run parameters, so that the columns before them stay as they were
SUMMARY_STATS = _columns(
    (
        "mae_ci_low",
        float,
        "gain",
        f"lower end of the 95% interval of mae ({_BOOTSTRAP}, seeded by --seed); blank under "
        f"{BOOTSTRAP_MIN_BLOCKS * BOOTSTRAP_BLOCK_STEPS} steps and for hindsight at ray level",
    ),
    ("mae_ci_high", float, "gain", "upper end of the 95% interval of mae"),
    (
        "reduction_ci_low",
        float,
        "%",
        "lower end of the 95% interval of reduction_pct, from the same resampled steps for the learner "
        "and baseline (paired); blank where a resample's baseline error is 0",
    ),
    ("reduction_ci_high", float, "%", "upper end of the 95% interval of reduction_pct"),
    (
        "wilcoxon_p",
        float,
        "",
        "two-sided p-value of the paired Wilcoxon signed-rank test (as scipy.stats.wilcoxon) of the learner's per-step "
        "errors (error_<learner>) against baseline's; blank for baseline and where every difference is 0",
    ),
    (
        "mcb",
        float,
        "gain^2",
        "miscalibration of the view estimates: their mean squared error against r*_t minus that of their "
        "isotonic recalibration (calibration_<noise>.csv); blank for hindsight",
    ),
    (
        "dsc",
        float,
        "gain^2",
        "discrimination: mean squared error of the constant mean r*_t minus that of the recalibration",
    ),
    ("unc", float, "gain^2", "uncertainty: variance of r*_t over the steps; mcb - dsc + unc = mean squared error"),
)
# the summary columns holding the interval of a metric (table, compare)
INTERVAL_COLUMNS = {"mae": ("mae_ci_low", "mae_ci_high"), "reduction_pct": ("reduction_ci_low", "reduction_ci_high")}
REDUCTION_INTERVAL = INTERVAL_COLUMNS["reduction_pct"]
SUMMARY_COLUMNS = (
    tuple(c.name for c in SUMMARY_BASE)
    + tuple(c for c, _ in SUMMARY_PARAMS)
    + tuple(c.name for c in SUMMARY_TAIL)
    + tuple(c.name for c in SUMMARY_STATS)
)
# With --candidates H (only then, so that a run without keeps its files as they were): the choice
# columns and the option, after all the others.
CHOICE_SUMMARY = _columns(
    (
        "choice_regret",
        float,
        "gain",
        "mean of regret_choice (choices.csv) over the steps with 2 candidates or more; random: the uniform pick's",
    ),
    ("hit_rate", float, "", "share of steps whose pick is a maximiser of the realized gains r*_c (0 .. 1)"),
    ("kendall_tau", float, "", "mean of Kendall's tau-b over the steps where it is defined"),
    ("tied_pct", float, "%", "share of steps where the largest estimate is shared by several candidates"),
)
CHOICE_PARAM = ("candidates", "candidates")
# the reference rows of choices.csv beside the learners; `random` also gets a summary row
CHOICE_REFERENCES = ("random", "oracle")


def summary_columns(candidates: int = 0) -> tuple[str, ...]:
    """summary.csv's header: SUMMARY_COLUMNS, with the choice columns and `candidates` when H > 0."""
    if not candidates:
        return SUMMARY_COLUMNS
    return SUMMARY_COLUMNS + tuple(c.name for c in CHOICE_SUMMARY) + (CHOICE_PARAM[0],)


CHOICES = _columns(
    ("noise", str, "", "noise type of the pass"),
    ("step", int, "", "steps.csv's step of the scan t the choice is made at"),
    ("scan_index", int, "", "index of the sweep t in the recording"),
    ("learner", str, "", "an online learner, or the references random (a uniform pick) and oracle (the best)"),
    ("n_candidates", int, "", "views compared: t and the next evaluable sweeps, up to --candidates (fewer at the end)"),
    (
        "chosen_scan",
        int,
        "",
        "scan_index of the candidate with the largest estimate (ties: the earliest); blank for random",
    ),
    ("best_scan", int, "", "scan_index of the earliest candidate with the largest counterfactual realized gain r*_c"),
    (
        "regret_choice",
        float,
        "gain",
        "max over c of r*_c - r* of the pick (>= 0); random: the mean over c of max r* - r*_c",
    ),
    ("hit", float, "", "1 if the pick is a maximiser of r*_c, else 0; random: the share of maximisers"),
    (
        "kendall_tau",
        float,
        "",
        "Kendall's tau-b between the estimates and r*_c over the candidates; blank where either is constant",
    ),
    ("tied", bool, "", "the largest estimate is shared by several candidates; blank for random"),
)
CHOICES_COLUMNS = tuple(c.name for c in CHOICES)

TIMING = _columns(
    ("noise", str, "", "noise type of the pass (kind=run: every noise type, comma-separated)"),
    ("kind", str, "", "step (one scan of a pass), pass (a whole pass) or run (the whole run, last row)"),
    ("step", int, "", "step of the row (kind=step), steps evaluated (kind=pass), or scan-passes (kind=run)"),
    ("scan_index", int, "", "index of the sweep (kind=step)"),
    (
        "seconds",
        float,
        "s",
        "wall time of the step; the pass's own busy time (kind=pass); the run's wall time (kind=run)",
    ),
    (
        "scans_per_s",
        float,
        "1/s",
        "steps per busy second of the pass (kind=pass); scan-passes per wall second (kind=run)",
    ),
)
TIMING_COLUMNS = tuple(c.name for c in TIMING)

OFFSETS = _columns(
    (
        "learner",
        str,
        "",
        "the offset learner: apg, ogd or apg-median, and each of them per other --expected formula "
        "(apg@unknown, ...); apg-ctx, whose cells are split by its context, has no rows",
    ),
    ("s", int, "", "position in the planning horizon, 0 .. horizon-1"),
    ("bin", int, "", "bin of the expected gain, 0 .. bins-1"),
    ("bin_low", float, "gain", "lower edge of the bin, bin * beta / bins"),
    ("bin_high", float, "gain", "upper edge of the bin, (bin + 1) * beta / bins"),
    ("delta", float, "gain", "the learned offset at the end of the pass: estimate = clip(r + delta, 0, beta)"),
    ("alpha", float, "", "apg: items the cell has seen (its learning rate is beta / sqrt(alpha)); blank for ogd"),
)
OFFSETS_COLUMNS = tuple(c.name for c in OFFSETS)

CALIBRATION = _columns(
    ("learner", str, "", "the online learner whose view estimates are calibrated"),
    ("piece", int, "", "constant piece of the isotonic fit, in increasing order of the estimate, from 0"),
    ("estimate_low", float, "gain", "smallest view estimate in the piece"),
    ("estimate_high", float, "gain", "largest view estimate in the piece"),
    ("estimate_mean", float, "gain", "mean view estimate of the piece's steps"),
    ("calibrated", float, "gain", "the isotonic regression of r*_t on the estimate: mean r*_t of the piece's steps"),
    ("count", int, "", "steps in the piece"),
    ("mse", float, "gain^2", "the learner's mean squared error of the view estimates against r*_t"),
    ("mcb", float, "gain^2", "miscalibration, as summary.csv's mcb"),
    ("dsc", float, "gain^2", "discrimination, as summary.csv's dsc"),
    ("unc", float, "gain^2", "uncertainty, as summary.csv's unc"),
)
CALIBRATION_COLUMNS = tuple(c.name for c in CALIBRATION)

# a file's columns by name; a per-learner name ("estimate_{learner}") stands for any learner
FILE_COLUMNS = {
    RUN_STEPS: STEP_BASE + STEP_PER_FORMULA + STEP_PER_LEARNER + STEP_TAIL,
    RUN_SUMMARY: SUMMARY_BASE + SUMMARY_TAIL + SUMMARY_STATS + CHOICE_SUMMARY,
    RUN_TIMING: TIMING,
    RUN_CHOICES: CHOICES,
    "offsets.csv": OFFSETS,
    "calibration.csv": CALIBRATION,
}
_OPTION_TYPES = {"int": int, "float": float, "bool": bool}  # config's option kinds; the others are text


def column_types(file: str, columns) -> dict[str, type | None]:
    """{column: int, float, bool or str} for `columns` of a run's `file` (steps.csv, summary.csv,
    timing.csv, offsets_<noise>.csv, calibration_<noise>.csv); None for a column the file does not define."""
    file = (
        "offsets.csv" if file.startswith("offsets_") else "calibration.csv" if file.startswith("calibration_") else file
    )
    known = {c.name: c.type for c in FILE_COLUMNS[file] if "{" not in c.name}
    per_learner = [c for c in FILE_COLUMNS[file] if "{" in c.name]
    patterns = [(_name_pattern(c.name), c.type) for c in per_learner]
    if file == RUN_SUMMARY:
        kinds = {spec.name: spec.kind for spec in option_specs()}
        known.update({col: _OPTION_TYPES.get(kinds[name], str) for col, name in SUMMARY_PARAMS + (CHOICE_PARAM,)})
    return {name: known.get(name) or next((t for p, t in patterns if p.fullmatch(name)), None) for name in columns}


def _name_pattern(name: str) -> re.Pattern:
    """The column names a templated name stands for: {learner} any learner's full name
    (`apg`, `apg@visible-entropy`), {formula} any formula's."""
    learner, formula = r"[\w-]+(?:@[\w-]+)?", r"[\w-]+"
    escaped = re.escape(name).replace(r"\{learner\}", learner).replace(r"\{formula\}", formula)
    return re.compile(escaped)


def parse_cell(kind: type, text: str):
    """The value a CSV cell's text stands for, by its column's type: None when blank, true/false
    as bool, integers as int, numbers as float, anything else as text; ValueError otherwise."""
    if text == "":
        return None
    if kind is bool:
        if text not in ("true", "false"):
            raise ValueError("expected true or false")
        return text == "true"
    if kind is int:
        if not re.fullmatch(r"-?[0-9]+", text):
            raise ValueError("expected an integer")
        return int(text)
    if kind is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError("expected a number") from None
    return text


@dataclass(frozen=True)
class Array:
    """One array of rays_<noise>.npz, or one vertex property of map_<noise>.ply."""

    name: str
    dtype: str  # as written: numpy's dtype string for the .npz, the PLY type for the .ply
    shape: str
    unit: str  # as Column.unit
    meaning: str


RAYS_ARRAYS = (
    Array("step", "<i8", "(N,)", "", "steps.csv's step of the ray's scan; N = K rays x the scans saved"),
    Array("scan_index", "<i8", "(N,)", "", "index of the ray's sweep in the recording"),
    Array("expected", "<f8", "(N,)", "gain", "the ray's expected gain clip(g_j, 0, beta), before the scan"),
    Array("realized", "<f8", "(N,)", "gain", "the ray's realized gain clip(g*_j, 0, beta), what the scan removed"),
    Array("estimate_{learner}", "<f8", "(N,)", "gain", "`--level ray`: the learner's estimate of the ray's g*_j"),
    Array("view_estimate_{learner}", "<f8", "(S,)", "gain", "`--level view`: its estimate of r*_t; S = scans saved"),
)
MAP_PLY_PROPERTIES = (
    Array("x", "float", "(V,)", "m", "voxel centre, (i + 0.5) x --resolution; V = the occupied voxels"),
    Array("y", "float", "(V,)", "m", "voxel centre, as x"),
    Array("z", "float", "(V,)", "m", "voxel centre, as x"),
    Array("probability", "float", "(V,)", "", "occupancy probability of the voxel at the end of the pass, > 0.5"),
)

DISPLAY_NAMES = {
    "baseline": "Baseline",
    "apg": "Ours (apg)",
    "ogd": "OGD",
    "apg-median": "Median (apg-median)",
    "hindsight": "Hindsight (best fixed)",
    "random": "Random pick",  # --candidates: the references of the choice
    "oracle": "Oracle (best view)",
}


def steps_columns(learners, formulas=(FSMI,)) -> list[str]:
    """steps.csv header for the online learners and the --expected formulas, in the order of STEP_BASE,
    STEP_PER_FORMULA (formulas other than fsmi), STEP_PER_LEARNER (each learner of each formula), STEP_TAIL."""
    others = [f for f in formulas if f != FSMI]
    per_formula = [c.name.format(formula=f) for f in others for c in STEP_PER_FORMULA]
    names = full_names(learners, formulas)
    per_learner = [c.name.format(learner=name) for c in STEP_PER_LEARNER for name in names]
    return [c.name for c in STEP_BASE] + per_formula + per_learner + [c.name for c in STEP_TAIL]


def _table(columns) -> list[str]:
    lines = ["| column | type | unit | meaning |", "|---|---|---|---|"]
    units = {"gain": "`--gain-unit`", "gain^2": "(`--gain-unit`)²", "": ""}
    for c in columns:
        meaning = c.meaning.replace("|", chr(92) + "|")
        lines.append(f"| `{c.name}` | {c.type.__name__} | {units.get(c.unit, c.unit)} | {meaning} |")
    return lines


def _array_table(arrays, dtype_header: str) -> list[str]:
    lines = [f"| name | {dtype_header} | shape | unit | meaning |", "|---|---|---|---|---|"]
    units = {"gain": "`--gain-unit`", "": ""}
    for a in arrays:
        lines.append(f"| `{a.name}` | `{a.dtype}` | {a.shape} | {units.get(a.unit, a.unit)} | {a.meaning} |")
    return lines


def outputs_markdown() -> str:
    """docs/outputs.md: every column of every run file, from the definitions above."""
    params = ", ".join(f"`{col}` (`--{field.replace('_', '-')}`)" for col, field in SUMMARY_PARAMS)
    parts = [
        "# Output columns",
        "",
        "Generated from `m3ed_eval/schema.py` (`python -m m3ed_eval.schema > docs/outputs.md`); a test keeps",
        "the two the same. Gains are in the run's `--gain-unit`: `bits-per-ray` (entropy summed along",
        "the ray's voxels) or `bits-per-voxel` (divided by the ray's voxel count).",
        'Floats are written with at most 10 significant digits (`format(v, ".10g")`, `.0` added where',
        "that reads as an integer, -0.0 written as `0.0`); a blank cell means not applicable.",
        "",
        "## steps.csv",
        "",
        "One row per evaluated scan and noise type, written and flushed as the run goes; learners",
        "in the order of `--learners` (baseline always first), fsmi's (plain names) first, then those of",
        "each other `--expected` formula, named `<learner>@<formula>` (`estimate_apg@unknown`).",
        "",
        *_table(STEP_BASE + STEP_PER_FORMULA + STEP_PER_LEARNER + STEP_TAIL),
        "",
        "## summary.csv",
        "",
        "One row per (noise, learner), written atomically when the run ends or is cut short.",
        "",
        *_table(SUMMARY_BASE),
        "",
        f"Then the run parameters, repeated on every row, each of its option's type: {params}.",
        "Then:",
        "",
        *_table(SUMMARY_TAIL),
        "",
        "Then how sure each number is (the statistics of each learner's per-step series; docs/method.md,",
        '"How sure each number is"):',
        "",
        *_table(SUMMARY_STATS),
        "",
        "With `--candidates H` (and only then, so that a run without keeps its files as they were) the",
        "choice columns follow the ones above, then `candidates` (`--candidates`) comes last, and a row",
        "`random` per noise type gives the uniform pick's choice_regret and hit_rate (its other cells",
        "blank); the hindsight row leaves them blank.",
        "",
        *_table(CHOICE_SUMMARY),
        "",
        "## choices.csv",
        "",
        "With `--candidates H`: one row per (noise, step, learner), written and flushed as the run goes,",
        "pass by pass like steps.csv; per step the online learners in steps.csv's order, then `random`",
        "and `oracle`. The candidates of scan t are t and the next evaluable sweeps; see docs/method.md",
        '("Choosing among the next recorded views").',
        "",
        *_table(CHOICES),
        "",
        "## offsets_<noise>.csv",
        "",
        "The improvement function each offset learner holds at the end of a pass, one row per cell.",
        "",
        *_table(OFFSETS),
        "",
        "## calibration_<noise>.csv",
        "",
        "The reliability curve of each online learner's view estimates (at ray level: the mean of the",
        "scan's ray estimates) against the realized view gain r*_t: the isotonic regression of r*_t on",
        "the estimate, one row per constant piece, and the split of the mean squared error into",
        "miscalibration, discrimination and uncertainty (Dimitriadis, Gneiting and Jordan, PNAS 2021),",
        "repeated on each of the learner's rows. Equal estimates fall in one piece.",
        "",
        *_table(CALIBRATION),
        "",
        "## rays_<noise>.npz",
        "",
        "With `--save-rays N`: the per-ray gains and estimates of each pass's first N scored scans, one",
        "numpy `.npz` archive per pass (uncompressed; `numpy.load(path)`), the data behind",
        "`plot --kind scatter`. One element per ray, scan after scan in step order, the scan's K rays",
        "in their sampling order; learners are the online ones of steps.csv (`baseline` first).",
        "",
        *_array_table(RAYS_ARRAYS, "dtype"),
        "",
        "## map_<noise>.ply",
        "",
        "With `--export-map`: the final map of each pass, binary little-endian PLY 1.0 (opens in",
        "CloudCompare, Open3D, MeshLab). One `element vertex` per voxel with p > 0.5, in block order,",
        "and a `comment` line giving the voxel size. Coordinates are in metres, in the world frame of the",
        "poses the run used (an M3ED file: the sensor frame L0 at the first pose, as `Ln_T_L0` says); x,",
        "y and z are `double` instead of `float` when the map lies far from that frame's origin, where",
        "float32 would round them by more than a small fraction of a voxel.",
        "",
        *_array_table(MAP_PLY_PROPERTIES, "PLY type"),
        "",
        "## timing.csv",
        "",
        "Wall-clock times, kept apart so that steps.csv and summary.csv stay byte-identical.",
        "",
        *_table(TIMING),
        "",
    ]
    return "\n".join(parts)


if __name__ == "__main__":
    print(outputs_markdown(), end="")
