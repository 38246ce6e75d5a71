"""Command-line interface: parses options and hands them to `pipeline`, `batch` and the readers.

No numerics live here. Errors become one line on stderr and an exit code (README: "Errors, exit codes, determinism").
"""

from __future__ import annotations

import shlex
import signal
import sys
import traceback

import click

from . import __version__, interrupts, limits
from .errors import ApgameError, InputError, OptionError, RunFailed, Terminated, printable


def _show_version(ctx: click.Context, _param, value: bool) -> None:
    """-V / --version: the package version and, run from a git checkout, its commit (none when git is
    missing or slow: the version alone is printed, never an error)."""
    if not value or ctx.resilient_parsing:
        return
    from .outputs.folder import git_commit  # the one lookup, also what config.json records

    commit = git_commit()
    click.echo(f"apgame-eval, version {__version__}" + (f" (git commit {commit})" if commit else ""))
    ctx.exit()


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option(
    "-V",
    "--version",
    is_flag=True,
    expose_value=False,
    is_eager=True,
    callback=_show_version,
    help="Show the version (and the git commit, from a checkout) and exit.",
)
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.option("--quiet", "-q", is_flag=True, help="No progress bars.")
@click.pass_context
def cli(ctx: click.Context, debug: bool, quiet: bool) -> None:
    """Offline evaluator of expected vs realized LiDAR information gain (M3ED, ROS bags, Ouster pcaps and OSF).

    --quiet and --debug may also be given after the command.
    """
    ctx.ensure_object(dict)
    ctx.obj["debug"] = debug
    ctx.obj["quiet"] = quiet


def _click_option(spec):
    """One click option from a config.OptionSpec: the flag, type, default and help come from config.py."""
    flag = "--" + spec.name.replace("_", "-")
    shown = "[default" not in spec.help
    if spec.kind == "bool":
        if spec.default is False:
            return click.option(flag, spec.name, is_flag=True, default=False, help=spec.help)
        return click.option(f"{flag}/--no-{flag[2:]}", spec.name, default=True, show_default=shown, help=spec.help)
    if spec.kind == "names":
        return click.option(flag, spec.name, default=",".join(spec.default), show_default=True, help=spec.help)
    types = {"int": int, "float": float, "path": click.Path(path_type=str)}
    kind = click.Choice(spec.choices) if spec.choices else types.get(spec.kind)
    shown = shown and spec.default is not None
    flags = (flag, spec.alias) if spec.alias else (flag,)
    return click.option(*flags, spec.name, type=kind, default=spec.default, show_default=shown, help=spec.help)


def _options(func, specs):
    for spec in reversed(specs):
        func = _click_option(spec)(func)
    return func


class SectionedCommand(click.Command):
    """A command whose --help lists the run options under the section headings of docs/options.md
    (the command's own options first, under "Options")."""

    def format_options(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        from .config import option_specs, section_title

        section_of = {spec.name: section_title(spec.section) for spec in option_specs()}
        groups: dict[str, list] = {"Options": []}
        for param in self.get_params(ctx):
            record = param.get_help_record(ctx)
            if record is not None and not isinstance(param, click.Argument):
                groups.setdefault(section_of.get(param.name, "Options"), []).append(record)
        for title, records in groups.items():
            if records:
                with formatter.section(title):
                    formatter.write_dl(records)


def run_options(func):
    """Every option of `run`, declared once in config.py (values checked by RunConfig.checked())."""
    from .config import option_specs

    return _options(func, [s for s in option_specs() if s.flag])


def bag_options(func):
    """The options only the bag readers take (--lidar-topic, --pose-topic, ...), as `run` declares them."""
    from .config import option_specs

    return _options(func, [s for s in option_specs() if s.bag])


def _description_label(key: str) -> str:
    """`pose_rate_hz` -> `pose rate (Hz)`; keys with a slash (topic names) stay as they are
    (control characters escaped: topic names come from the file)."""
    if "/" in key:
        return printable(key)
    label = key.replace("_", " ")
    for unit, shown in ((" us", "us"), (" s", "s"), (" hz", "Hz")):
        if label.endswith(unit):
            return f"{label[: -len(unit)]} ({shown})"
    return label


# describe() values that read as one line: the keys of the nested dict -> its template.
_ONE_LINE_FORMS = {
    frozenset({"first", "last"}): "{first} .. {last}",
    frozenset(
        {"per_sweep", "bytes_each", "packet_size"}
    ): "{per_sweep} per sweep, {bytes_each} bytes each (packet size {packet_size})",
    frozenset({"sweeps_overlapping", "sweeps"}): "{sweeps_overlapping} of {sweeps} sweeps overlap the pose table",
    frozenset({"type", "messages", "rate_hz"}): "{type}, {messages} messages, {rate_hz:.3f} Hz",
    frozenset({"type", "messages"}): "{type}, {messages} messages",
}


def _description_text(value) -> str | None:
    """A describe() value as `info` prints it; None for a nested dict printed as indented lines."""
    if isinstance(value, dict):
        form = _ONE_LINE_FORMS.get(frozenset(value))
        return None if form is None else form.format(**value)
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return str(round(value, 3))  # durations and rates: ms and mHz are plenty to read
    if isinstance(value, (list, tuple)):
        return ", ".join(str(v) for v in value)
    return str(value)


def _echo_description(description: dict, indent: int = 0) -> None:
    """Print a reader's describe() dict as aligned `key: value` lines (nested dicts indented)."""
    labels = {key: _description_label(key) for key in description}
    width = max((len(label) for label in labels.values()), default=0)
    pad = " " * indent
    for key, value in description.items():
        label = labels[key]
        text = _description_text(value)
        if text is None:
            click.echo(f"{pad}{label}:")
            _echo_description(value, indent + 2)
            continue
        click.echo(f"{pad}{label + ':':<{width + 2}}{printable(text)}")


@cli.command()
@click.argument("data", type=click.Path(path_type=str))
@click.option(
    "--poses",
    type=click.Path(path_type=str),
    default=None,
    help="Pose file: M3ED pose h5, TUM or KITTI text (default: <seq>_pose_gt.h5 / poses.txt beside DATA).",
)
@click.option(
    "--deskew/--no-deskew", default=True, show_default=True, help="Count skips as a run with this setting would."
)
@click.option("--json", "as_json", is_flag=True, help="Print the description as JSON.")
@bag_options
def info(data: str, poses: str | None, deskew: bool, as_json: bool, metadata: str | None, **bag_options) -> None:
    """Describe a recording: sensor, mode, profile, sweeps, duration, pose coverage, skips."""
    import json

    from .datasets import open_dataset

    options = {"deskew": deskew, **{k: v for k, v in bag_options.items() if v is not None}}
    if poses is not None:
        options["pose_path"] = poses
    if metadata is not None:
        options["metadata_path"] = metadata
    description = open_dataset(data, **options).describe()
    if as_json:
        click.echo(json.dumps(description, indent=2))
    else:
        _echo_description(description)


def _check_out_prefix(out_prefix: str, overwrite: bool) -> None:
    """Before anything is read or written: OUT_PREFIX_data.h5 / _pose_gt.h5 can be written, and an M3ED
    pair already there is kept unless --overwrite (InputError naming the path otherwise)."""
    import os
    from pathlib import Path

    from .datasets.m3ed import DATA_SUFFIX, POSE_SUFFIX
    from .outputs.write import created_folders

    targets = [Path(f"{out_prefix}{suffix}") for suffix in (DATA_SUFFIX, POSE_SUFFIX)]
    made = created_folders(targets[0].parent)  # the folders the writer would make; the first that is there:
    folder = made[-1].parent if made else targets[0].parent
    if not folder.is_dir():
        raise InputError(f"{out_prefix}: {folder} is not a folder; choose another OUT_PREFIX")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"{out_prefix}: cannot write in {folder} (permission denied)")
    for path in targets:
        if (path.exists() or path.is_symlink()) and not path.is_file():
            raise InputError(f"{path}: exists and is not a regular file; choose another OUT_PREFIX")
    there = [str(path) for path in targets if path.exists()]
    if there and not overwrite:
        verb = "exists" if len(there) == 1 else "exist"
        raise InputError(f"{' and '.join(there)} {verb}; pass --overwrite to replace, or choose another OUT_PREFIX")


OVERWRITE_M3ED_HELP = "Replace OUT_PREFIX_data.h5 / OUT_PREFIX_pose_gt.h5 if they exist (refused otherwise)."


@cli.command()
@click.argument("out_prefix", type=click.Path(path_type=str))
@click.option("--overwrite", is_flag=True, help=OVERWRITE_M3ED_HELP)
@click.option(
    "--scans", type=click.IntRange(min=1), default=60, show_default=True, help="Sweeps to simulate (10 per second)."
)
@click.option("--mode", type=click.Choice(["512x10", "1024x10", "2048x10"]), default="1024x10", show_default=True)
@click.option("--beams", type=click.Choice(["16", "32", "64", "128"]), default="64", show_default=True)
@click.option("--profile", type=click.Choice(["LEGACY", "RNG19_RFL8_SIG16_NIR16"]), default="LEGACY", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True, help="Seeds the scene layout and the dropout.")
@click.option(
    "--scene",
    type=click.Choice(["town", "flat"]),
    default="town",
    show_default=True,
    help="town: buildings, wall hiding a courtyard, poles, trees, parked and moving cars; flat: ground only.",
)
@click.option(
    "--speed", "speed_mps", type=click.FloatRange(0.0, 30.0), default=5.0, show_default=True, help="Vehicle speed, m/s."
)
@click.option(
    "--metadata-shape",
    type=click.Choice(["flat", "nested"]),
    default="flat",
    show_default=True,
    help="Ouster metadata document shape (flat = firmware 2.x).",
)
@click.pass_context
def synth(ctx, out_prefix: str, overwrite: bool, beams: str, **scene_options) -> None:
    """Write a synthetic sequence OUT_PREFIX_data.h5 + OUT_PREFIX_pose_gt.h5 in M3ED layout."""
    from .datasets.synth import synthesize
    from .progress import progress

    _check_out_prefix(out_prefix, overwrite)
    quiet = ctx.obj.get("quiet", False)
    data_path, pose_path = synthesize(
        out_prefix,
        beams=int(beams),  # a click.Choice of the strings
        progress=lambda it, total, desc: progress(it, total=total, desc=desc, quiet=quiet),
        **scene_options,  # scans, mode, profile, seed, scene, speed_mps, metadata_shape: synthesize's keywords
    )
    click.echo(f"wrote {printable(data_path)}")
    click.echo(f"wrote {printable(pose_path)}")


@cli.command(
    cls=SectionedCommand,
    epilog="""\b
Examples:
  apgame-eval run data_samples/synth_town_data.h5 --out out/sample
  apgame-eval run m3ed/spot_indoor_building_loop_data.h5 --noise none,impulse --stop 300 --export-map""",
)
@click.argument("data", type=click.Path(path_type=str), required=False)
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=str),
    default=None,
    help="Output folder (default: out/<dataset name>).",
)
@click.option(
    "--config",
    "config_file",
    type=click.Path(path_type=str),
    default=None,
    help="Options from a TOML file (a batch manifest's [defaults] keys) or a run's config.json (its "
    "options and DATA, to repeat that run); options given on the command line win.",
)
@click.option("--overwrite", is_flag=True, help="Replace the results of another configuration in --out.")
@click.option(
    "--resume",
    "resume_dir",
    type=click.Path(path_type=str),
    default=None,
    help="Continue the run of this folder from its last checkpoint (same DATA and options).",
)
@click.option(
    "--serial-passes",
    is_flag=True,
    help="Run the noise passes in one thread, one scan at a time each (same files).",
)
@run_options
@click.pass_context
def run(
    ctx,
    data: str | None,
    out_dir: str | None,
    config_file: str | None,
    overwrite: bool,
    resume_dir: str | None,
    serial_passes: bool,
    **options,
) -> None:
    """Evaluate DATA: steps.csv, summary.csv, timing.csv, config.json and the paper-style table."""
    from .config import RunConfig
    from .kernel_cache import compiling_note
    from .pipeline import default_out_dir, describe_skips, run_evaluation
    from .table import format_choice_table, format_table, table_titles

    from_file = set()
    if config_file is not None:
        data, options, from_file = _with_config_file(ctx, config_file, data, options)
    if data is None:
        raise click.UsageError("Missing argument 'DATA' (or --config with a run's config.json).", ctx=ctx)
    if resume_dir is not None:
        if out_dir is not None and out_dir != resume_dir:
            raise InputError(f"--out {out_dir}: a resumed run writes into its own folder, --resume {resume_dir}")
        if overwrite:
            raise InputError(f"--overwrite: a resumed run continues the results in --resume {resume_dir}")
        out_dir = resume_dir
    if out_dir is None:
        out_dir = default_out_dir  # out/<dataset name>, once the data is open
    try:
        config = RunConfig.from_options(**options).checked()
    except OptionError as exc:
        if exc.option not in from_file:
            raise
        # the value came from the file, not a flag the user typed: name the file and its key
        raise InputError(f"{config_file}: {exc.option} = {exc.value!r}: expected {exc.expected}") from None
    with compiling_note():  # a note, not progress: printed with --quiet too
        result = run_evaluation(
            data,
            config,
            out_dir,
            quiet=ctx.obj["quiet"],
            overwrite=overwrite,
            command_line=["apgame-eval", *ctx.obj.get("argv", [])],
            concurrent_passes=not serial_passes,
            resume=resume_dir is not None,
        )
    cfg, rows = result.config, result.summary
    tables = [format_table(rows, cfg.noise.noise, title, metric) for metric, title in table_titles(cfg)]
    if cfg.learners.candidates:
        tables.append(format_choice_table(rows, cfg.noise.noise, cfg))
    click.echo("\n\n".join(tables))
    first = rows[0]
    skipped = (
        f", {first['skipped_scans']} skipped ({describe_skips(result.skips[first['noise']])})"
        if first["skipped_scans"]
        else ""
    )
    click.echo(f"\n{first['steps']} scans evaluated per pass{skipped}")
    click.echo(f"wrote {printable(result.out_dir)}/{', '.join(printable(n) for n in _run_outputs(result.out_dir))}")


def _with_config_file(ctx: click.Context, config_file: str, data: str | None, options: dict) -> tuple:
    """(DATA, run options, the names of the options taken from the file) with those of --config FILE
    taken where the command line gave none."""
    from click.core import ParameterSource

    from .config import options_from_file

    from_file, file_data = options_from_file(config_file)
    unset = (ParameterSource.DEFAULT, ParameterSource.DEFAULT_MAP)
    taken = {k: v for k, v in from_file.items() if ctx.get_parameter_source(k) in unset}
    return (data if data is not None else file_data), {**options, **taken}, set(taken)


def _run_outputs(out) -> list[str]:
    """The names of the files a finished run left in `out`, in run_folder's order (config.json,
    steps.csv, summary.csv, timing.csv, then offsets, rays and maps); a run writes no plot."""
    from fnmatch import fnmatch

    from .outputs.files import CHECKPOINT_FILE, RUN_FILE_PATTERNS, run_files

    patterns = [p for p in RUN_FILE_PATTERNS if p != CHECKPOINT_FILE and not p.startswith("plot")]
    names = [path.name for path in run_files(out)]  # sorted
    return [name for pattern in patterns for name in names if fnmatch(name, pattern)]


@cli.command(
    epilog="""\b
Examples:
  apgame-eval batch manifest.toml --out out/batch
  apgame-eval batch manifest.toml --out out/batch --jobs 2 --force"""
)
@click.argument("manifest", type=click.Path(path_type=str))
@click.option(
    "--out",
    "out_dir",
    type=click.Path(path_type=str),
    default=None,
    help="Output folder (default: out/<manifest name>).",
)
@click.option(
    "--jobs",
    "-j",
    "n_jobs",
    type=click.IntRange(min=1),
    default=1,
    show_default=True,
    help="Jobs at a time: 1 runs them one by one in this process, N > 1 on a local process pool "
    "(with dask: workers of a local Dask cluster when no --scheduler is given).",
)
@click.option(
    "--executor",
    type=click.Choice(["local", "dask"]),
    default="local",
    show_default=True,
    help="local: this machine; dask: a dask.distributed cluster (extra 'distributed').",
)
@click.option(
    "--scheduler", default=None, help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 (with --executor dask)."
)
@click.option("--force", is_flag=True, help="Rerun jobs whose folder already holds a complete summary.csv.")
@click.pass_context
def batch(
    ctx, manifest: str, out_dir: str | None, n_jobs: int, executor: str, scheduler: str | None, force: bool
) -> None:
    """Run a TOML manifest: one run per (sequence, noise, seed), then batch_summary.csv and failures.csv."""
    from pathlib import Path

    from .batch import run_batch
    from .compare import batch_table

    out = out_dir if out_dir is not None else str(Path("out") / Path(manifest).stem)
    result = run_batch(
        manifest,
        out,
        n_jobs=n_jobs,
        executor=executor,
        scheduler=scheduler,
        force=force,
        quiet=ctx.obj["quiet"],
        echo=click.echo,
    )
    table = batch_table(result.out_dir)
    if table:
        click.echo("\n" + table)
    if result.failures:
        raise RunFailed(
            f"{len(result.failures)} of {len(result.jobs)} jobs failed; see {result.out_dir / 'failures.csv'}"
        )


@cli.command(
    epilog="""\b
Examples:
  apgame-eval plot out/sample --kind error --out error.pdf --width 3.5 --x time
  apgame-eval plot out/batch --kind all --out figs/batch.png"""
)
@click.argument("folder", type=click.Path(path_type=str))
@click.option(
    "--kind",
    type=click.Choice(("all", "error", "scatter", "offsets", "regret", "map", "bars", "choices", "calibration")),
    default="all",
    show_default=True,
    help="error: error over time per learner; scatter: r vs r* before/after correction (per ray at --level ray with --save-rays); offsets: apg's "
    "and ogd's δ per bin with the items per bin; regret: ρ(t), log-log; map: top view of map_<noise>.ply "
    "(run with --export-map); bars: mean ± std per sequence x noise x learner; choices: regret of each "
    "learner's pick among the next views over time and hit rates (run with --candidates); calibration: the "
    "isotonic reliability curve of each learner's view estimates with MCB and DSC; all: each the data allows, "
    "into OUT_<kind>.EXT.",
)
@click.option(
    "--out",
    "out_path",
    type=click.Path(path_type=str),
    default=None,
    help="Figure file, .png, .pdf or .svg (default: FOLDER/plot.png).",
)
@click.option(
    "--width",
    type=float,
    default=7.0,
    show_default=True,
    help=f"Figure width, {limits.MIN_FIGURE_WIDTH_IN:g}-{limits.MAX_FIGURE_IN:g} in (3.5 = one column).",
)
@click.option(
    "--x",
    "x_axis",
    type=click.Choice(("step", "scan", "time")),
    default="step",
    show_default=True,
    help="error: x axis as evaluated step, scan index or seconds since the first scan.",
)
@click.option(
    "--window",
    type=int,
    default=10,
    show_default=True,
    help="error, choices: rolling mean over this many steps (1 to 2,000,000).",
)
@click.option("--dpi", type=int, default=200, show_default=True, help="PNG resolution (20 to 1200).")
def plot(folder: str, kind: str, out_path: str | None, width: float, x_axis: str, window: int, dpi: int) -> None:
    """Figures of a run folder or a batch folder (extra 'plot'): PNG, PDF or SVG by the file name."""
    from pathlib import Path

    from .plots import check_options, figures, save_figure

    out = Path(out_path) if out_path is not None else Path(folder) / "plot.png"
    check_options(kind, out, width, x_axis, window, dpi)
    for path, fig, skipped in figures(folder, kind, out, width=width, x=x_axis, window=window):
        if fig is None:
            click.echo(f"apgame-eval: skipped {printable(skipped)}", err=True)
            continue
        for note in fig.notes:
            click.echo(f"apgame-eval: note: {printable(note)}", err=True)
        click.echo(f"wrote {printable(save_figure(fig, path, dpi))}")


@cli.command(
    epilog="""\b
Examples:
  apgame-eval compare out/run-a out/run-b
  apgame-eval compare out/batch-0.2m out/batch-0.1m --metric mae_view --csv cmp.csv --latex cmp.tex"""
)
@click.argument("folders", nargs=-1, required=True, type=click.Path(path_type=str))
@click.option(
    "--metric",
    default="mae",
    show_default=True,
    help="A numeric summary.csv column (a batch: its mean ± std over seeds), e.g. mae, mae_view, regret; "
    "the reduction vs the baseline for mae and mae_view.",
)
@click.option("--csv", "csv_path", type=click.Path(path_type=str), default=None, help="Write the table as CSV.")
@click.option(
    "--latex",
    "latex_path",
    type=click.Path(path_type=str),
    default=None,
    help="Write the table as a LaTeX tabular (booktabs).",
)
def compare(folders, metric: str, csv_path: str | None, latex_path: str | None) -> None:
    """Compare run or batch folders: METRIC per (data file, noise, learner), a column per folder."""
    from .compare import compare as compare_folders
    from .compare import format_latex, format_text, read_folder
    from .outputs.csv_format import csv_text
    from .outputs.write import write_text_atomic

    for flag, target in (("--csv", csv_path), ("--latex", latex_path)):
        if target is not None:
            _refuse_a_results_file(flag, target, folders)
    result = compare_folders([read_folder(f) for f in folders], metric)
    for warning in result.warnings:
        click.echo(f"apgame-eval: warning: {warning}", err=True)
    for note in result.notes:
        click.echo(f"apgame-eval: note: {note}", err=True)
    if csv_path is not None:
        write_text_atomic(csv_path, csv_text(result.csv_columns(), result.csv_rows()))
        click.echo(f"wrote {printable(csv_path)}")
    if latex_path is not None:
        write_text_atomic(latex_path, format_latex(result))
        click.echo(f"wrote {printable(latex_path)}")
    if csv_path is None and latex_path is None:
        click.echo(format_text(result))


def _refuse_a_results_file(flag: str, target: str, folders) -> None:
    """InputError unless `target` is outside the compared folders' results: a run's or a batch's own
    file there (summary.csv, config.json, a job's steps.csv, ...) would be replaced by the table."""
    import fnmatch
    from pathlib import Path

    from .outputs.files import BATCH_SUMMARY, RUN_FILE_PATTERNS

    where = Path(target).resolve()
    for folder in folders:
        root = Path(folder).resolve()
        if where != root and root not in where.parents:
            continue
        if where.name == BATCH_SUMMARY or any(fnmatch.fnmatchcase(where.name, p) for p in RUN_FILE_PATTERNS):
            raise InputError(
                f"{flag} {target}: a results file of {folder}, which the table would replace; write it elsewhere"
            )


@cli.command()
@click.argument("bag", metavar="RECORDING", type=click.Path(path_type=str))
@click.argument("out_prefix", type=click.Path(path_type=str))
@bag_options
@click.option(
    "--poses",
    "pose_path",
    type=click.Path(path_type=str),
    default=None,
    help="Pose file: M3ED pose h5, TUM or KITTI text. Bags: instead of the pose topic; pcaps: required; "
    "KITTI folders: instead of poses.txt.",
)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_M3ED_HELP)
@click.pass_context
def convert(ctx, bag: str, out_prefix: str, metadata: str | None, overwrite: bool, **bag_options) -> None:
    """Convert RECORDING, an Ouster packet bag, pcap or OSF recording, or a KITTI folder (with --metadata
    of the sensor that took its clouds), to OUT_PREFIX_data.h5 + OUT_PREFIX_pose_gt.h5 (M3ED layout)."""
    from pathlib import Path

    from .datasets import is_capture

    if not Path(bag).exists():
        raise InputError(f"{bag}: no such file or directory")
    from .datasets.kitti import convert_kitti_folder, is_kitti_folder

    _check_out_prefix(out_prefix, overwrite)
    if is_kitti_folder(bag):
        quiet = ctx.obj.get("quiet", False)
        summary = convert_kitti_folder(bag, out_prefix, metadata_path=metadata, quiet=quiet, **bag_options)
        click.echo(f"wrote {printable(summary['data'])} ({summary['sweeps']} sweeps, one per scan of the folder)")
        click.echo(
            f"points: {summary['kept']} kept, {summary['off_model']} dropped as off the beam model, "
            f"{summary['collisions']} dropped as collisions (a nearer point in the pixel); largest position "
            f"error of a kept point {summary['max_error_mm']:.3f} mm; {summary['blank_scans']} scans without a kept point"
        )
        click.echo(
            f"wrote {printable(summary['poses'])} ({summary['pose_count']} poses from "
            f"{printable(summary['pose_source'])}, in the folder's world frame)"
        )
        return
    # bag_options: lidar_topic, pose_topic, world_frame, extrinsic, lidar_port and pose_path, as the converters name them
    lidar_port = bag_options.pop("lidar_port")
    if is_capture(bag) or Path(bag).suffix.lower() == ".osf":
        from .datasets.pcap import convert_pcap
        from .datasets.pcap.osf import convert_osf

        kind = "capture" if is_capture(bag) else "recording"
        extra = {"metadata_path": metadata, "lidar_port": lidar_port} if kind == "capture" else {}
        if kind == "recording" and metadata is not None:
            raise InputError(f"{bag}: --metadata does not apply to OSF files (they carry their own metadata)")
        converter = convert_pcap if kind == "capture" else convert_osf
        given = {k: v for k, v in bag_options.items() if v is not None}
        summary = converter(bag, out_prefix, quiet=ctx.obj.get("quiet", False), **extra, **given)
    else:
        from .datasets.rosbag import convert_bag

        if lidar_port is not None:
            raise InputError(f"{bag}: --lidar-port only applies to pcap captures")
        kind = "bag"
        summary = convert_bag(bag, out_prefix, quiet=ctx.obj.get("quiet", False), metadata_path=metadata, **bag_options)
    for note in summary.get("notes", ()):
        click.echo(f"apgame-eval: warning: {printable(note)}", err=True)
    click.echo(
        f"wrote {printable(summary['data'])} ({summary['sweeps']} sweeps as in the {kind}, "
        f"{summary['incomplete_sweeps']} incomplete ones kept blank)"
    )
    click.echo(
        f"wrote {printable(summary['poses'])} ({summary['pose_count']} poses from {printable(summary['pose_source'])}, "
        f"in the {'bag' if kind == 'bag' else 'pose file'}'s world frame)"
    )


GLOBAL_FLAGS = ("--debug", "--quiet", "-q")


def _hoist_global_flags(argv: list[str]) -> list[str]:
    """Let `apgame-eval run X --quiet` mean `apgame-eval --quiet run X` (flags before a `--` only)."""
    cut = argv.index("--") if "--" in argv else len(argv)
    head = argv[:cut]
    flags = [a for a in head if a in GLOBAL_FLAGS]
    return flags + [a for a in head if a not in GLOBAL_FLAGS] + argv[cut:]


def resume_command(argv: list[str], folder) -> list[str]:
    """The command that continues an interrupted `run` of `argv` from its checkpoint in `folder`:
    the same arguments, with --resume FOLDER for --out (and without --overwrite)."""
    kept, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in ("--out", "--resume"):
            skip = True
        elif not arg.startswith(("--out=", "--resume=")) and arg != "--overwrite":
            kept.append(arg)
    return ["apgame-eval", *kept, "--resume", str(folder)]


def _resume_hint(exc, argv: list[str]) -> str:
    """ "; continue with: <command>" (shell-quoted) when a run stopped leaving a checkpoint, else ""."""
    folder = getattr(exc, "checkpoint_folder", None)
    if folder is None or [a for a in argv if a not in GLOBAL_FLAGS][:1] != ["run"]:
        return ""
    return printable(f"; continue with: {shlex.join(resume_command(argv, folder))}")


# click >= 8.2 raises this for a group called without a command (8.1 prints the help itself)
_NO_ARGS_IS_HELP = getattr(click.exceptions, "NoArgsIsHelpError", ())


def usage_error_line(exc: click.ClickException) -> str:
    """click's message on one line (its Usage / Try / Error block folded), with where to read more."""
    text = printable(" ".join(exc.format_message().split()))
    ctx = getattr(exc, "ctx", None)
    return f"{text} (see {ctx.command_path} --help)" if ctx is not None else text


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the click group, map exceptions to exit codes."""
    interrupts.end_like_ctrl_c_on()
    argv = _hoist_global_flags(list(sys.argv[1:] if argv is None else argv))
    debug = "--debug" in argv
    try:
        cli.main(args=argv, prog_name="apgame-eval", standalone_mode=False, obj={"argv": list(argv)})
    except click.exceptions.Exit as exc:
        sys.exit(exc.exit_code)
    except _NO_ARGS_IS_HELP as exc:  # `apgame-eval` alone: the help, as click prints it
        exc.show()
        sys.exit(2)
    except click.ClickException as exc:  # usage errors: one line naming the option, exit 2
        click.echo(f"apgame-eval: error: {usage_error_line(exc)}", err=True)
        sys.exit(2 if exc.exit_code in (None, 1, 2) else exc.exit_code)
    except (click.exceptions.Abort, KeyboardInterrupt) as exc:  # click wraps Ctrl-C in Abort
        cause = exc.__cause__ if isinstance(exc, click.exceptions.Abort) else exc
        if isinstance(cause, Terminated):
            click.echo(
                f"apgame-eval: terminated by {signal.Signals(cause.signum).name}{_resume_hint(cause, argv)}", err=True
            )
            sys.exit(cause.exit_code)
        click.echo(f"apgame-eval: interrupted{_resume_hint(cause, argv)}", err=True)
        sys.exit(130)
    except ApgameError as exc:  # bad input or option (2), a run failed part-way or a write error (1)
        if debug:
            traceback.print_exc()
        click.echo(f"apgame-eval: error: {printable(exc.cli_message())}{_resume_hint(exc, argv)}", err=True)
        sys.exit(exc.exit_code)
    except Exception as exc:  # an unexpected failure: still one line unless --debug
        if debug:
            traceback.print_exc()
        click.echo(
            f"apgame-eval: internal error: {type(exc).__name__}: {printable(exc)} (rerun with --debug)", err=True
        )
        sys.exit(1)
    sys.exit(0)


if __name__ == "__main__":
    main()
