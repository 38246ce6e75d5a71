"""The options of one run, in typed sections (source, map, gains, learners, noise, output) that check their own values.

Each field carries its help text: the CLI builds its flags and batch manifests read their value types from here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from . import limits
from .errors import InputError, OptionError
from .formulas import FORMULAS, FSMI
from .learners import (
    CONTEXT_FEATURES,
    CONTEXT_LEARNER,
    DEFAULT_CONTEXT_BINS,
    LEARNERS,
    ONLINE_LEARNERS,
    context_learner_names,
)
from .noise import NOISE_KINDS

GAIN_UNITS = ("bits-per-ray", "bits-per-voxel")
LEVELS = ("view", "ray")
LIDAR_RETURNS = ("first", "second")
DEFAULT_MIN_VALID_COLUMNS = 0.5  # a sweep missing half its view is a broken capture, never a scan to score


def option(default, help: str, *, choices=None, kind=None, bag=False, flag=True, alias=None):
    """A dataclass field with what the CLI and manifests need to know of it.

    kind: "names" (a comma list of `choices`), "path", or None (from the default's type).
    bag: an option of the bag readers only. flag=False: not offered on the command line.
    alias: a second, shorter command-line flag (`--return` for lidar_return).
    """
    meta = dict(help=help, choices=choices, kind=kind, bag=bag, flag=flag, alias=alias)
    return field(default=default, metadata=meta)


def _names(value, name: str, allowed) -> tuple[str, ...]:
    items = [value] if isinstance(value, str) else list(value)
    out: list[str] = []
    for item in items:
        for part in str(item).split(","):
            part = part.strip()
            if part and part not in allowed:
                raise OptionError(name, part, f"any of {', '.join(allowed)}")
            if part and part not in out:
                out.append(part)
    if not out:
        raise OptionError(name, "''", f"at least one of {', '.join(allowed)}")
    return tuple(out)


def _whole(name: str, value, low: int, high: int | None = None, what: str = "an integer") -> int:
    """`value` as an int in [low, high]; OptionError otherwise (no float is silently truncated)."""
    try:
        ok = int(value) == value
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise OptionError(name, value, f"{what} {bound}")
    return int(value)


def _finite(name: str, value, expected: str, ok) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise OptionError(name, value, expected) from None
    if not (math.isfinite(x) and ok(x)):
        raise OptionError(name, value, expected)
    return x


class _Section:
    """A group of options; `checked()` returns a normalised copy or raises OptionError."""

    def checked(self):
        raise NotImplementedError


@dataclass(frozen=True)
class SourceOptions(_Section):
    poses: str | None = option(
        None,
        "Pose file: M3ED pose h5, TUM or KITTI text (default: <seq>_pose_gt.h5 / poses.txt beside DATA).",
        kind="path",
    )
    deskew: bool = option(True, "A pose per column, or one at ts_end (--no-deskew).")
    start: int = option(0, "First scan index.")
    stop: int | None = option(None, "Scan index to stop before (default: the end).")
    step: int = option(1, "Use every step-th scan.")
    min_valid_columns: float = option(DEFAULT_MIN_VALID_COLUMNS, "Skip sweeps with a smaller share of valid columns.")
    lidar_topic: str | None = option(None, "Bags: the Ouster or PointCloud2 topic.", bag=True)
    pose_topic: str | None = option(None, "Bags: the Odometry / PoseStamped / TF topic.", bag=True)
    world_frame: str | None = option(None, "Bags: the TF world frame.", bag=True)
    extrinsic: str | None = option(
        None,
        "Bags and pcaps: 4x4 sensor pose in the pose's child frame (.npy or 16 numbers); "
        "KITTI folders: replaces calib.txt's Tr.",
        kind="path",
        bag=True,
    )
    metadata: str | None = option(
        None,
        "Bags and pcaps: Ouster metadata JSON file (pcaps: <stem>.json beside it); "
        "KITTI folders, convert only: the sensor that took its clouds.",
        kind="path",
        bag=True,
    )
    lidar_port: int | None = option(None, "Pcaps: the lidar UDP port (default: the metadata's).", bag=True)
    lidar_return: str = option(
        "first", "Ouster dual-return profiles: which return to score.", choices=LIDAR_RETURNS, alias="--return"
    )

    def checked(self) -> SourceOptions:
        start = _whole("start", self.start, 0, what="a scan index")
        stop = None if self.stop is None else _whole("stop", self.stop, start + 1, what="a scan index")
        step = _whole("step", self.step, 1)
        share = _finite(
            "min_valid_columns", self.min_valid_columns, "a share of columns in [0, 1]", lambda x: 0.0 <= x <= 1.0
        )
        port = None if self.lidar_port is None else _whole("lidar_port", self.lidar_port, 1, 65535, what="a UDP port")
        if self.lidar_return not in LIDAR_RETURNS:
            raise OptionError("lidar_return", self.lidar_return, f"one of {', '.join(LIDAR_RETURNS)}")
        return dataclasses.replace(
            self, start=start, stop=stop, step=step, min_valid_columns=share, deskew=bool(self.deskew), lidar_port=port
        )


@dataclass(frozen=True)
class MapOptions(_Section):
    resolution: float = option(0.2, "Voxel size, m.")
    max_range: float = option(50.0, "Sensor model range, m.")
    min_range: float = option(0.0, "Returns at or below it are dropped, m.")
    no_return_free: bool = option(False, "No-return beams clear space up to --max-range.")
    discretize: bool = option(
        False,
        "OctoMap's discretized insertion: one ray per distinct end voxel, to its centre (faster; a slightly "
        "different map).",
    )
    max_map_gb: float | None = option(
        None,
        "The run's memory budget, GB, shared by every pass's map, ray records and the scans held; "
        "a map that would outgrow its share stops the run (default: half the machine's memory).",
    )

    def checked(self) -> MapOptions:
        res = _finite("resolution", self.resolution, "a voxel size > 0 in metres", lambda x: x > 0)
        max_range = _finite("max_range", self.max_range, "a range > 0 in metres", lambda x: x > 0)
        min_range = _finite(
            "min_range", self.min_range, f"0 <= min range < --max-range {max_range}", lambda x: 0 <= x < max_range
        )
        n = limits.MAX_VOXELS_PER_RAY
        _finite(
            "resolution",
            res,
            f"a voxel size >= --max-range {max_range} / {n} (at most {n} voxels per ray)",
            lambda x: limits.voxels_per_ray(max_range, x) <= n,
        )
        budget = (
            None
            if self.max_map_gb is None
            else _finite(
                "max_map_gb",
                self.max_map_gb,
                f"a memory budget in [{limits.MIN_MAP_GB}, {limits.MAX_MAP_GB:.0e}] GB",
                lambda x: limits.MIN_MAP_GB <= x <= limits.MAX_MAP_GB,
            )
        )
        return dataclasses.replace(
            self,
            resolution=res,
            max_range=max_range,
            min_range=min_range,
            no_return_free=bool(self.no_return_free),
            discretize=bool(self.discretize),
            max_map_gb=budget,
        )

    @property
    def map_budget_bytes(self) -> int:
        """--max-map-gb in bytes; half the machine's memory when not given."""
        gb = limits.default_max_map_gb() if self.max_map_gb is None else self.max_map_gb
        return int(gb * limits.GB)


@dataclass(frozen=True)
class GainOptions(_Section):
    rays: int = option(1024, "Sampled rays per scan (K).")
    beta: float = option(1.0, "Gains are clipped to [0, beta].")
    gain_unit: str = option(
        "bits-per-ray", "Gains summed along a ray, or divided by its voxel count.", choices=GAIN_UNITS
    )
    level: str = option(
        "view",
        "What one learner item is: view (one value per scan, the paper's M3ED setup) "
        "or ray (each sampled ray, the reference code's per-pixel form).",
        choices=LEVELS,
    )
    expected: tuple = option(
        (FSMI,),
        "Comma list of expected-gain formulas: fsmi, visible-entropy, unknown, average-entropy; "
        "each gets its own learners, named learner@formula (fsmi is always scored and keeps the plain names).",
        choices=FORMULAS,
        kind="names",
    )

    def checked(self) -> GainOptions:
        rays = _whole("rays", self.rays, 1, limits.MAX_RAYS)
        beta = _finite("beta", self.beta, "a finite value > 0", lambda x: x > 0)
        if self.gain_unit not in GAIN_UNITS:
            raise OptionError("gain_unit", self.gain_unit, f"one of {', '.join(GAIN_UNITS)}")
        if self.level not in LEVELS:
            raise OptionError("level", self.level, f"one of {', '.join(LEVELS)}")
        expected = _names(self.expected, "expected", FORMULAS)
        expected = (FSMI,) + tuple(f for f in expected if f != FSMI)  # the run's `expected` column is fsmi's
        return dataclasses.replace(self, rays=rays, beta=beta, expected=expected)


def _candidates(value) -> int:
    """--candidates: 0 (off) or a number of views in [MIN_CANDIDATES, MAX_CANDIDATES]."""
    low, high = limits.MIN_CANDIDATES, limits.MAX_CANDIDATES
    if value == 0 and int(value) == value:
        return 0
    return _whole("candidates", value, low, high, what="0 (off) or a number of views")


@dataclass(frozen=True)
class LearnerOptions(_Section):
    learners: tuple = option(
        ("baseline", "apg", "ogd"),
        "Comma list of baseline, apg, ogd, apg-ctx, apg-median, hindsight (baseline is always scored; "
        "hindsight is added with apg or apg-median).",
        choices=LEARNERS,
        kind="names",
    )
    bins: int = option(100, "Bins of the improvement function on [0, beta].")
    horizon: int = option(1, "Planning horizon in scans (Δt).")
    ogd_lr: float = option(0.1, "Constant rate of ogd.")
    candidates: int = option(
        0,
        "Score each learner's choice among the next H recorded views (choices.csv); 0 = off, else "
        f"{limits.MIN_CANDIDATES} .. {limits.MAX_CANDIDATES}.",
    )
    context: tuple = option(
        CONTEXT_FEATURES[:1],
        "apg-ctx: comma list of unknown-share, range, motion, one learner each "
        "(apg-ctx for one feature, apg-ctx-<feature> for several).",
        choices=CONTEXT_FEATURES,
        kind="names",
    )
    context_bins: int = option(DEFAULT_CONTEXT_BINS, "apg-ctx: bins of the context feature on [0, 1].")
    context_scale: float = option(1.0, "apg-ctx motion: distance in m that gives motion = 1.")

    def checked(self) -> LearnerOptions:
        bins = _whole("bins", self.bins, 1, limits.MAX_BINS)
        cells = limits.MAX_LEARNER_CELLS
        horizon = _whole(
            "horizon",
            self.horizon,
            1,
            min(limits.MAX_HORIZON, cells // bins),
            what=f"a number of scans (--horizon x --bins {bins} <= {cells})",
        )
        learners = _names(self.learners, "learners", LEARNERS)
        # apg-ctx holds context_bins cells per (s, bin): bounded with it only when it is run
        most = cells // (horizon * bins) if CONTEXT_LEARNER in learners else limits.MAX_BINS
        context_bins = _whole(
            "context_bins",
            self.context_bins,
            1,
            min(most, limits.MAX_BINS),
            what=f"a number of bins (--horizon {horizon} x --bins {bins} x --context-bins <= {cells})",
        )
        return dataclasses.replace(
            self,
            learners=learners,
            bins=bins,
            horizon=horizon,
            ogd_lr=_finite("ogd_lr", self.ogd_lr, "a finite value > 0", lambda x: x > 0),
            candidates=_candidates(self.candidates),
            context=_names(self.context, "context", CONTEXT_FEATURES),
            context_bins=context_bins,
            context_scale=_finite("context_scale", self.context_scale, "a distance > 0 in metres", lambda x: x > 0),
        )

    @property
    def online(self) -> tuple[str, ...]:
        """The learners scored scan by scan; baseline always, since reductions are relative to it;
        apg-ctx as one learner per --context feature (context_learner_names)."""
        chosen = []
        for n in self.learners:
            if n == CONTEXT_LEARNER:
                chosen += list(self.context_learners)
            elif n in ONLINE_LEARNERS and n != "baseline":
                chosen.append(n)
        return tuple(["baseline"] + chosen)

    @property
    def context_learners(self) -> dict[str, str]:
        """{apg-ctx learner name: its context feature}; empty without apg-ctx."""
        return context_learner_names(self.context) if CONTEXT_LEARNER in self.learners else {}

    @property
    def with_hindsight(self) -> bool:
        """ℓ* is needed for the regret of apg or apg-median (the same cells) or when hindsight is asked for."""
        return bool({"hindsight", "apg", "apg-median"} & set(self.learners))


@dataclass(frozen=True)
class NoiseOptions(_Section):
    noise: tuple = option(
        NOISE_KINDS, "Comma list of none, gaussian, impulse: one pass each.", choices=NOISE_KINDS, kind="names"
    )
    seed: int = option(0, "Seeds the ray samples and the noise.")
    gaussian_frac: float = option(0.125, "Gaussian sigma / range.")
    impulse_prob: float = option(0.5, "Share of returns replaced.")
    impulse_low: float = option(1.0 / 3.0, "Impulse factor range low end [default: 1/3].")
    impulse_high: float = option(5.0 / 3.0, "Impulse factor range high end [default: 5/3].")

    def checked(self) -> NoiseOptions:
        low = _finite("impulse_low", self.impulse_low, "a finite factor > 0 (ranges stay positive)", lambda x: x > 0)
        return dataclasses.replace(
            self,
            noise=_names(self.noise, "noise", NOISE_KINDS),
            seed=_whole("seed", self.seed, 0),
            gaussian_frac=_finite("gaussian_frac", self.gaussian_frac, "a finite value >= 0", lambda x: x >= 0),
            impulse_prob=_finite("impulse_prob", self.impulse_prob, "a probability in [0, 1]", lambda x: 0 <= x <= 1),
            impulse_low=low,
            impulse_high=_finite(
                "impulse_high", self.impulse_high, f"a finite factor >= --impulse-low {low}", lambda x: x >= low
            ),
        )


@dataclass(frozen=True)
class OutputOptions(_Section):
    export_map: bool = option(False, "Write each pass's final map as OUT/map_<noise>.ply (occupied voxels).")
    save_rays: int = option(0, "Write the first N scans' per-ray gains and estimates to OUT/rays_<noise>.npz.")
    checkpoint_every: int = option(
        0, "Every N scans, save the run's state (every pass's map) to OUT/checkpoint.npz for --resume; 0: never."
    )

    def checked(self) -> OutputOptions:
        return dataclasses.replace(
            self,
            export_map=bool(self.export_map),
            save_rays=_whole("save_rays", self.save_rays, 0, what="a number of scans"),
            checkpoint_every=_whole("checkpoint_every", self.checkpoint_every, 0, what="a number of scans"),
        )


SECTIONS = (
    ("source", SourceOptions),
    ("map", MapOptions),
    ("gains", GainOptions),
    ("learners", LearnerOptions),
    ("noise", NoiseOptions),
    ("output", OutputOptions),
)


def section_title(section: str) -> str:
    """A section's heading in `run --help` and docs/options.md: `map` -> `Map options`."""
    return f"{section.capitalize()} options"


@dataclass(frozen=True)
class OptionSpec:
    """One run option as the CLI and manifests see it."""

    name: str
    section: str
    default: object
    help: str
    kind: str  # names, path, bool, int, float, str
    choices: tuple | None
    bag: bool
    flag: bool
    alias: str | None = None


def _kind(f: dataclasses.Field) -> str:
    if f.metadata.get("kind"):
        return f.metadata["kind"]
    text = str(f.type).replace(" ", "")
    for kind in ("bool", "int", "float"):
        if text.startswith(kind):
            return kind
    return "str"


def option_specs() -> tuple[OptionSpec, ...]:
    """Every run option, section by section, in declaration order."""
    specs = []
    for section, cls in SECTIONS:
        for f in dataclasses.fields(cls):
            specs.append(
                OptionSpec(
                    f.name,
                    section,
                    f.default,
                    f.metadata["help"],
                    _kind(f),
                    f.metadata.get("choices"),
                    f.metadata.get("bag", False),
                    f.metadata.get("flag", True),
                    f.metadata.get("alias"),
                )
            )
    return tuple(specs)


@dataclass(frozen=True)
class RunConfig:
    """Every parameter of one run, in sections; `RunConfig.from_options(rays=256, ...)` takes the flat names."""

    source: SourceOptions = field(default_factory=SourceOptions)
    map: MapOptions = field(default_factory=MapOptions)
    gains: GainOptions = field(default_factory=GainOptions)
    learners: LearnerOptions = field(default_factory=LearnerOptions)
    noise: NoiseOptions = field(default_factory=NoiseOptions)
    output: OutputOptions = field(default_factory=OutputOptions)

    @classmethod
    def from_options(cls, **options) -> RunConfig:
        """Sections from `run`'s long option names (underscores); TypeError naming an unknown one."""
        by_section: dict[str, dict] = {name: {} for name, _ in SECTIONS}
        where = {spec.name: spec.section for spec in option_specs()}
        for name, value in options.items():
            if name not in where:
                raise TypeError(f"unknown run option {name!r}")
            by_section[where[name]][name] = value
        return cls(**{name: section_cls(**by_section[name]) for name, section_cls in SECTIONS})

    def checked(self) -> RunConfig:
        """Each section checked and normalised (OptionError for the first bad value), then the
        memory one planning window needs for its ray records against --max-map-gb."""
        config = RunConfig(**{name: getattr(self, name).checked() for name, _ in SECTIONS})
        m, g, lrn = config.map, config.gains, config.learners
        needed = limits.window_record_bytes(lrn.horizon, g.rays, m.max_range, m.resolution)
        if needed > m.map_budget_bytes:
            raise OptionError(
                "rays",
                g.rays,
                f"fewer rays: --horizon {lrn.horizon} x --rays {g.rays} rays of "
                f"--max-range {m.max_range} / --resolution {m.resolution} need "
                f"{needed / limits.GB:.3g} GB of ray records, over --max-map-gb "
                f"{m.map_budget_bytes / limits.GB:.3g}",
            )
        return config

    def replace(self, **options) -> RunConfig:
        """A copy with some options changed, by their flat names."""
        return RunConfig.from_options(**{**self.flat(), **options})

    def flat(self) -> dict:
        """{option name: value} over every section, in declaration order."""
        return {spec.name: getattr(getattr(self, spec.section), spec.name) for spec in option_specs()}

    def dataset_options(self) -> dict:
        """Keyword arguments of `datasets.open_dataset`."""
        s = self.source
        return dict(
            pose_path=s.poses,
            deskew=s.deskew,
            start=s.start,
            stop=s.stop,
            step=s.step,
            lidar_topic=s.lidar_topic,
            pose_topic=s.pose_topic,
            world_frame=s.world_frame,
            extrinsic=s.extrinsic,
            metadata_path=s.metadata,
            lidar_port=s.lidar_port,
            min_valid_columns=s.min_valid_columns,
            second_return=s.lidar_return == "second",
        )


def _read_options_file(path: Path) -> str:
    """The text of a --config file: a regular file (a FIFO would hang the read) under the size bound."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise InputError(f"{path}: cannot read the --config file ({exc.strerror or exc})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: not a regular file (--config takes a TOML file or a run's config.json)")
    limit = limits.MAX_OPTIONS_FILE_BYTES
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except OSError as exc:
        raise InputError(f"{path}: cannot read the --config file ({exc.strerror or exc})") from None
    if len(raw) > limit:
        raise InputError(f"{path}: over {limit} bytes, too large for a --config file of option values")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text (--config takes a TOML file or a run's config.json)") from None


def options_from_file(path) -> tuple[dict, str | None]:
    """`run --config FILE`: the run options it sets (RunConfig keywords) and the DATA it names.

    A TOML file holds the keys of a batch manifest's [defaults] (long option names with
    underscores, paths relative to the file's folder, `seed` or a one-element `seeds`); its DATA
    is None. A `.json` file is a run's config.json: its `parameters` (paths as recorded) and its
    `data_path`. InputError naming the file and the key for an unknown key or a bad value.
    """
    from .batch.manifest import _check_value, _options, _run_option_kinds  # the manifests' reading of each value

    path = Path(path)
    text = _read_options_file(path)
    is_json = path.suffix.lower() == ".json"
    try:
        doc = json.loads(text) if is_json else tomllib.loads(text)
    except RecursionError:
        raise InputError(f"{path}: nested too deeply for a --config file of option values") from None
    except ValueError as exc:  # JSONDecodeError and TOMLDecodeError
        raise InputError(f"{path}: not valid {'JSON' if is_json else 'TOML'} ({exc})") from None
    kinds = _run_option_kinds()
    if not is_json:
        options, seeds = _options(path, "--config", doc, kinds)
        if seeds is not None and len(seeds) != 1:
            raise InputError(f"{path}: seeds = {list(seeds)}: a run takes one seed (a batch runs several)")
        return ({**options, "seed": seeds[0]} if seeds else options), None
    parameters = doc.get("parameters") if isinstance(doc, dict) else None
    data_path = doc.get("data_path") if isinstance(doc, dict) else None
    if not isinstance(parameters, dict) or not isinstance(data_path, (str, type(None))):
        raise InputError(f"{path}: not a run's config.json (expected a parameters table and a data_path)")
    defaults = {spec.name: spec.default for spec in option_specs()}
    options = {}
    for key, value in parameters.items():
        if key not in kinds:
            raise InputError(f"{path}: unknown key '{key}' in parameters; expected one of {', '.join(sorted(kinds))}")
        unset = value is None and defaults[key] is None  # config.json writes null for an option not given
        options[key] = None if unset else _check_value(path, "parameters", key, value, kinds[key])
    return options, data_path


def options_markdown() -> str:
    """docs/options.md: every option of `run`, section by section, from the fields above."""
    lines = [
        "# Options of `apgame-eval run`",
        "",
        "Generated from `m3ed_eval/config.py` (`python -m m3ed_eval.config > docs/options.md`); a test keeps",
        "the two the same. In a batch manifest, and in a TOML file given to `run --config FILE`, each",
        "option is a key of its long name with underscores (paths relative to the file's folder). `--config`",
        "also takes a run's `config.json`, whose parameters and DATA repeat that run. Options given on the",
        "command line win over the file's. The options of `run` itself",
        "(`--out`, `--config`, `--overwrite`, `--resume`, `--serial-passes`) are in `apgame-eval run --help`.",
    ]
    section = None
    for spec in option_specs():
        if spec.section != section:
            section = spec.section
            lines += ["", f"## {section_title(section)}", "", "| option | default | meaning |", "|---|---|---|"]
        flag = "--" + spec.name.replace("_", "-") + (f"` / `{spec.alias}" if spec.alias else "")
        if spec.kind == "bool" and spec.default is True:
            flag = f"{flag} / --no-{flag[2:]}"
        default = ",".join(spec.default) if isinstance(spec.default, tuple) else spec.default
        default = "" if default is None else f"`{default:.6g}`" if isinstance(default, float) else f"`{default}`"
        choices = f" One of {', '.join(spec.choices)}." if spec.choices and spec.kind != "names" else ""
        lines.append(f"| `{flag}` | {default} | {spec.help}{choices} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(options_markdown(), end="")
