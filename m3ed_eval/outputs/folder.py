"""The folder a run writes into: claiming it (refusing another configuration's results), holding it
(the lock, stale temporaries, no links), and the provenance config.json records (command, version, inputs).
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import hashlib
import json
import os
import stat
import subprocess
import sys
from pathlib import Path

from .. import __version__
from ..errors import InputError
from .files import LOCK_FILE, RUN_CONFIG, STALE_TEMPORARY_PATTERNS, WRITTEN_FILE_PATTERNS, run_files

__all__ = [
    "OUTPUT_ONLY_OPTIONS",
    "claim",
    "comparable_parameters",
    "configuration_difference",
    "git_commit",
    "hold_folder",
    "input_file_record",
    "provenance",
    "refuse_links",
    "remove_stale_temporaries",
    "same_configuration",
    "sha256_text",
]

# Options that choose extra outputs without changing any number: a rerun that differs only in
# these is the same configuration.
OUTPUT_ONLY_OPTIONS = ("export_map", "save_rays", "checkpoint_every")


def comparable_parameters(parameters: dict, ignored=OUTPUT_ONLY_OPTIONS) -> dict:
    """The parameters that decide a run's numbers (JSON-normalised, `ignored` options left out)."""
    normalised = json.loads(json.dumps(parameters, default=str))
    return {k: v for k, v in normalised.items() if k not in ignored}


def configuration_difference(doc: dict, parameters: dict, data_path, ignored=OUTPUT_ONLY_OPTIONS) -> str | None:
    """How config.json-like `doc` differs from this data and these parameters (`ignored` aside):
    "DATA A (now B), --flag C (now D)" for every differing option, or None when it does not differ."""
    then, now = comparable_parameters(doc.get("parameters") or {}, ignored), comparable_parameters(parameters, ignored)
    same_data = _same_file(doc.get("data_path"), data_path)
    differences = [] if same_data else [f"DATA {doc.get('data_path')} (now {data_path})"]
    for name in list(now) + [k for k in then if k not in now]:
        if then.get(name, "(not set)") != now.get(name, "(not set)"):
            differences.append(
                f"--{name.replace('_', '-')} {then.get(name, '(not set)')} (now {now.get(name, '(not set)')})"
            )
    return ", ".join(differences) or None


def _same_file(recorded, data_path) -> bool:
    """The data a config.json names is this data: the same path, or another spelling of it (relative or
    absolute, through a link) that reaches the same file from here."""
    if recorded == str(data_path):
        return True
    if not isinstance(recorded, str):
        return False
    try:
        return os.path.samefile(recorded, data_path)
    except (OSError, ValueError):  # either gone, or a path that cannot name a file
        return False


def same_configuration(doc: dict, parameters: dict, data_path, ignored=OUTPUT_ONLY_OPTIONS) -> bool:
    """config.json `doc` was written for this data and these parameters (`ignored` options aside)."""
    return configuration_difference(doc, parameters, data_path, ignored) is None


def claim(out: Path, parameters: dict, data_path, overwrite: bool) -> None:
    """Make `out` ready for a run: refuse a folder holding another configuration's results
    (InputError naming --overwrite, nothing touched), else remove the earlier run's files."""
    earlier = run_files(out)
    if not earlier:
        return
    config_path = out / RUN_CONFIG
    try:
        doc = json.loads(config_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        doc = {}
    difference = configuration_difference(doc, parameters, data_path)
    if not overwrite and difference is not None:
        what = "the results of another configuration" if doc else "results without a readable config.json"
        made = f", made with {difference}" if doc else ""
        raise InputError(
            f"--out {out}: holds {what} ({', '.join(p.name for p in earlier[:4])}"
            f"{', ...' if len(earlier) > 4 else ''}){made}; choose another folder or pass --overwrite "
            "to replace them"
        )
    for path in earlier:
        path.unlink(missing_ok=True)


@contextlib.contextmanager
def hold_folder(out: Path):
    """Hold run folder `out` (existing) for a run: an exclusive lock on OUT/.apgame-eval.lock for as long as
    the context lasts (the file is removed as it ends); InputError naming the folder when another run
    holds it. Under the lock, temporary files that a killed run of ours left are removed, and a run file
    that is a link or not a regular file is refused (a run never writes through a link)."""
    lock_path = Path(out) / LOCK_FILE
    fd = _lock(lock_path, out)
    try:
        remove_stale_temporaries(Path(out))
        refuse_links(Path(out))
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(lock_path)  # still locked: a run that opened it meanwhile finds it gone (see _lock)
        os.close(fd)  # releases the lock


def _lock(lock_path: Path, out) -> int:
    """An open, exclusively locked file descriptor of `lock_path`, the file still at that name."""
    for _ in range(3):  # a run ending meanwhile removes the file we opened: open the new one
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC, 0o666)
        except OSError as exc:
            raise InputError(f"{lock_path}: cannot open the run folder's lock file ({_why(exc)})") from None
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise InputError(f"{lock_path}: the run folder's lock file is not a regular file")
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise InputError(f"{lock_path}: cannot lock the run folder ({_why(exc)})") from None
                _refuse_held(out)
            try:
                if os.stat(lock_path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                    return fd
            except OSError:
                pass
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    _refuse_held(out)


def _refuse_held(out):
    raise InputError(
        f"--out {out}: another run holds this folder (it locks {LOCK_FILE} there); wait for it "
        "to end or choose another folder"
    ) from None


def _why(exc: OSError) -> str:
    if exc.errno == errno.ELOOP:
        return "it is a symbolic link"
    return str(exc.strerror or exc)


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Remove the temporary files (STALE_TEMPORARY_PATTERNS) an earlier run of ours left in `out` when it
    was killed while writing; only regular files. Call it holding the folder's lock. The files removed."""
    removed = []
    for pattern in STALE_TEMPORARY_PATTERNS:
        for path in sorted(out.glob(pattern)):
            with contextlib.suppress(OSError):
                if stat.S_ISREG(path.lstat().st_mode):
                    path.unlink()
                    removed.append(path)
    return removed


def refuse_links(out: Path) -> None:
    """InputError naming the first of the run's files in `out` that is a symbolic link or not a regular file:
    a run writes those names, and must never write through a link into a file elsewhere."""
    for pattern in WRITTEN_FILE_PATTERNS:
        for path in sorted(out.glob(pattern)):
            mode = path.lstat().st_mode
            if stat.S_ISLNK(mode):
                raise InputError(
                    f"{path}: is a symbolic link; a run never writes through links (remove it, or choose another --out)"
                )
            if not stat.S_ISREG(mode):
                raise InputError(
                    f"{path}: is not a regular file; a run writes its results there (remove it, or "
                    "choose another --out)"
                )


def git_commit() -> str | None:
    """The commit of the git checkout the package runs from, if it is one (else None)."""
    source = Path(__file__).resolve().parents[2]  # the checkout holding m3ed_eval/outputs/
    if not (source / ".git").exists():
        return None
    try:
        done = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, check=False
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = done.stdout.strip()
    return commit if done.returncode == 0 and len(commit) == 40 else None


def provenance(command_line: list[str] | None = None) -> dict:
    """How the run was started: command line, UTC start time, package version, git commit."""
    return {
        "command_line": list(command_line) if command_line is not None else None,
        "python": sys.version.split()[0],
        "started_utc": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "version": __version__,
        "git_commit": git_commit(),
    }


def sha256_text(text) -> str | None:
    """sha256 hex digest of a metadata string (bytes, str, or a dict dumped with sorted keys)."""
    if text is None:
        return None
    if isinstance(text, dict):
        text = json.dumps(text, sort_keys=True)
    if isinstance(text, str):
        text = text.encode("utf-8")
    return hashlib.sha256(bytes(text)).hexdigest()


def input_file_record(path: str | Path, metadata_text=None) -> dict:
    """{path, size_bytes, metadata_sha256} for config.json."""
    p = Path(path)
    size = p.stat().st_size if p.is_file() else sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
    return {"path": str(p), "size_bytes": int(size), "metadata_sha256": sha256_text(metadata_text)}
