"""Batch manifests: reading and checking a TOML manifest (format in cli/README.md) and expanding it
into jobs, one `run` per (sequence, noise, seed); every value is checked before any job runs.
"""

from __future__ import annotations

import glob
import itertools
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from ..config import option_specs
from ..errors import InputError, printable
from ..limits import MAX_BATCH_JOBS, MAX_MANIFEST_BYTES
from ..outputs.files import BATCH_SUMMARY

if TYPE_CHECKING:
    from ..config import RunConfig

# Keys of a [[sequence]] entry that are not run options.
SEQUENCE_KEYS = ("data", "name", "poses")
# Run options that hold paths: relative values are taken from the manifest's folder.
PATH_OPTIONS = tuple(spec.name for spec in option_specs() if spec.kind == "path")
# Files the batch itself writes in OUT: no sequence folder may take their names (compared
# case-insensitively, for case-insensitive file systems); names starting with "." are the
# temporary files of atomic writes.
FAILURES_FILE, MANIFEST_COPY = "failures.csv", "manifest.toml"
RESERVED_NAMES = (BATCH_SUMMARY, FAILURES_FILE, MANIFEST_COPY)


def _run_option_kinds() -> dict[str, str]:
    """Run option -> the kind of TOML value it takes (names, int, float, bool, path, str), from config.py."""
    return {spec.name: ("str" if spec.kind == "path" else spec.kind) for spec in option_specs()}


@dataclass(frozen=True, eq=False)  # identity semantics: jobs are dict keys
class Job:
    """One `run`: a sequence under one noise type and one seed, written to `out_dir`."""

    sequence: str
    noise: str
    seed: int
    data_path: str
    out_dir: str
    config: RunConfig  # validated, with noise == (noise,) and seed == seed

    @property
    def label(self) -> str:
        return f"{self.sequence}/{self.noise}/seed{self.seed}"


@dataclass
class Sequence:
    """One [[sequence]] data file with its merged options (defaults, then the entry's own)."""

    name: str
    data_path: str
    config: RunConfig  # validated; noise = every noise type of this sequence
    seeds: tuple


@dataclass
class Manifest:
    path: Path
    sequences: list = field(default_factory=list)

    def jobs(self, out_dir) -> list[Job]:
        """Every (sequence, noise, seed) job in manifest order, writing below `out_dir`."""
        out = Path(out_dir)
        jobs = []
        for seq in self.sequences:
            for noise in seq.config.noise.noise:
                for seed in seq.seeds:
                    config = seq.config.replace(noise=(noise,), seed=seed)
                    job_dir = out / seq.name / noise / f"seed{seed}"
                    jobs.append(Job(seq.name, noise, seed, seq.data_path, str(job_dir), config))
        return jobs


def _check_value(manifest: Path, table: str, key: str, value, kind: str):
    """The TOML value converted for RunConfig; InputError naming manifest, table and key."""

    def bad(expected: str):
        return InputError(f"{manifest}: {table}: {key} = {value!r}: expected {expected}")

    if kind == "names":
        if isinstance(value, str):
            return value
        if isinstance(value, list) and value and all(isinstance(v, str) for v in value):
            return tuple(value)
        raise bad("a name or a non-empty list of names")
    if kind == "bool":
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad("an integer")
        return value
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad("a number")
        return float(value)
    if not isinstance(value, str):
        raise bad("a string")
    return value


def _seeds(manifest: Path, table: str, value) -> tuple:
    if isinstance(value, bool) or not (
        isinstance(value, list)
        and value
        and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in value)
    ):
        raise InputError(f"{manifest}: {table}: seeds = {value!r}: expected a non-empty list of integers >= 0")
    if len(set(value)) != len(value):
        raise InputError(f"{manifest}: {table}: seeds = {value!r}: expected each seed once")
    return tuple(value)


def _options(manifest: Path, table: str, items: dict, kinds: dict, extra_keys=()) -> tuple[dict, tuple | None]:
    """Run options of one table (RunConfig keywords) and its seeds list (None when not given)."""
    options, seeds = {}, None
    for key, value in items.items():
        if key in extra_keys:
            continue
        if key == "seeds":
            seeds = _seeds(manifest, table, value)
        elif key in kinds:
            options[key] = _check_value(manifest, table, key, value, kinds[key])
            if key in PATH_OPTIONS:
                options[key] = str(manifest.parent / options[key])
        else:
            allowed = ", ".join(list(extra_keys) + ["seeds"] + sorted(kinds))
            raise InputError(f"{manifest}: unknown key '{key}' in {table}; expected one of {allowed}")
    if "seed" in options:
        if seeds is not None:
            raise InputError(f"{manifest}: {table}: give either seed or seeds, not both")
        seeds = _seeds(manifest, table, [options.pop("seed")])
    return options, seeds


def _sequence_name(path: Path) -> str:
    name = path.name
    for suffix in ("_data.h5", ".h5", ".bag", ".mcap", ".db3"):
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)]
    return name


def _data_paths(manifest: Path, table: str, pattern) -> list[Path]:
    if not isinstance(pattern, str) or not pattern:
        raise InputError(
            f"{manifest}: {table}: data = {pattern!r}: expected a path or glob (relative to {manifest.parent})"
        )
    full = manifest.parent / pattern
    if glob.has_magic(pattern):
        matches = sorted(Path(p) for p in itertools.islice(glob.iglob(str(full), recursive=True), MAX_BATCH_JOBS + 1))
        if len(matches) > MAX_BATCH_JOBS:
            raise InputError(f"{manifest}: {table}: data = {pattern!r} matches over {MAX_BATCH_JOBS} files")
        if not matches:
            raise InputError(f"{manifest}: {table}: data = {pattern!r} matches no file in {manifest.parent}")
        return matches
    if not full.exists():
        raise InputError(f"{manifest}: {table}: data = {pattern!r}: no such file ({full})")
    return [full]


def _read_manifest(manifest: Path) -> str:
    """The manifest's text: a regular file of at most MAX_MANIFEST_BYTES, UTF-8 (a FIFO never blocks)."""
    try:
        fd = os.open(manifest, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise InputError(f"{manifest}: no such manifest file") from None
    except OSError as exc:
        raise InputError(f"{manifest}: cannot read the manifest ({exc.strerror or exc})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputError(f"{manifest}: not a regular file (expected a TOML manifest)")
        if info.st_size > MAX_MANIFEST_BYTES:
            raise InputError(
                f"{manifest}: {info.st_size} bytes, over the {MAX_MANIFEST_BYTES} bytes a manifest may have"
            )
        data = os.read(fd, MAX_MANIFEST_BYTES + 1)
    except OSError as exc:
        raise InputError(f"{manifest}: cannot read the manifest ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if len(data) > MAX_MANIFEST_BYTES:  # grew after fstat
        raise InputError(f"{manifest}: over the {MAX_MANIFEST_BYTES} bytes a manifest may have")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{manifest}: not valid TOML (not UTF-8 at byte {exc.start})") from None


def _parse_toml(manifest: Path, text: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{manifest}: not valid TOML ({exc})") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise InputError(f"{manifest}: arrays or tables nested too deeply for a manifest") from None


def _check_sequence_name(manifest: Path, table: str, name: str, data_path) -> None:
    """Refuse a sequence name that would clash with a file the batch writes in OUT."""
    if name.lower() in RESERVED_NAMES or name.startswith("."):
        reserved = ", ".join(RESERVED_NAMES)
        raise InputError(
            f"{manifest}: {table}: sequence name '{name}' of {data_path} is reserved for the batch's own files "
            f"({reserved}, names starting with .); give the entry another name = ..."
        )


def load_manifest(path) -> Manifest:
    """Parse and check a batch manifest (format in cli/README.md); InputError for anything wrong.

    Every sequence's merged options are validated here, so a bad manifest stops the batch
    (exit 2) before any job runs.
    """
    from ..config import OptionError, RunConfig

    manifest = Path(path)
    doc = _parse_toml(manifest, _read_manifest(manifest))
    manifest = manifest.resolve()
    for key in doc:
        if key not in ("defaults", "sequence"):
            raise InputError(
                f"{manifest}: unknown top-level key or table '{key}'; expected [defaults] and [[sequence]]"
            )
    kinds = _run_option_kinds()
    defaults = doc.get("defaults", {})
    if not isinstance(defaults, dict):
        raise InputError(f"{manifest}: [defaults] must be a table")
    default_options, default_seeds = _options(manifest, "[defaults]", defaults, kinds)
    entries = doc.get("sequence")
    if not isinstance(entries, list) or not entries or not all(isinstance(e, dict) for e in entries):
        raise InputError(f"{manifest}: expected at least one [[sequence]] table with a data = path or glob")

    result = Manifest(manifest)
    seen: dict[str, Path] = {}
    n_jobs = 0
    for number, entry in enumerate(entries, start=1):
        table = f"[[sequence]] #{number}"
        if "data" not in entry:
            raise InputError(f"{manifest}: {table}: missing data = path or glob of the data file(s)")
        options, seeds = _options(manifest, table, entry, kinds, extra_keys=("data", "name"))
        merged = {**default_options, **options}
        seeds = seeds or default_seeds or (RunConfig().noise.seed,)
        try:
            config = RunConfig.from_options(**merged).checked()
        except OptionError as exc:
            raise InputError(f"{manifest}: {table}: {exc.option} = {exc.value!r}: expected {exc.expected}") from None
        paths = _data_paths(manifest, table, entry["data"])
        name = entry.get("name")
        if name is not None:
            # control characters are what printable() escapes (NUL cannot be in a file name at all; the
            # others would drive a terminal showing the folder)
            bad = not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in "/\\")
            if bad or printable(name) != name:
                raise InputError(
                    f"{manifest}: {table}: name = {name!r}: expected a folder name without slashes or control characters"
                )
            if len(paths) > 1:
                raise InputError(
                    f"{manifest}: {table}: name = {name!r} given but data matches {len(paths)} files; "
                    "drop name or split the entry"
                )
        n_jobs += len(paths) * len(config.noise.noise) * len(seeds)
        if n_jobs > MAX_BATCH_JOBS:
            raise InputError(
                f"{manifest}: {table}: the manifest makes over {MAX_BATCH_JOBS} jobs (sequences x noise types x "
                "seeds); split it into several batches"
            )
        for data_path in paths:
            seq_name = name or _sequence_name(data_path)
            _check_sequence_name(manifest, table, seq_name, data_path)
            if seq_name in seen:
                raise InputError(
                    f"{manifest}: {table}: sequence name '{seq_name}' of {data_path} is already used by "
                    f"{seen[seq_name]}; give the entries distinct name = ..."
                )
            seen[seq_name] = data_path
            result.sequences.append(Sequence(seq_name, str(data_path), config, seeds))
    return result
