"""The writers of a run's files: CSVs growing row by row (each row whole or not at all), later passes'
rows spooled beside them, whole files written atomically, disk room held for the summary, or all in memory.

A write that fails names the file (OutputWriteError); whole rows and whole files written before it stay.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import os
import tempfile
import threading
from pathlib import Path

from ..errors import InputError, OutputWriteError
from .csv_format import csv_line, csv_text, fmt, typed_rows
from .files import open_run_file, run_files

__all__ = [
    "CsvRowWriter",
    "FolderOutputs",
    "MemoryOutputs",
    "MemoryRows",
    "OutputWriteError",
    "RowSpool",
    "SpaceReserve",
    "check_writable",
    "created_folders",
    "remove_empty_folders",
    "write_csv_atomic",
    "write_json_atomic",
    "write_npz_atomic",
    "write_text_atomic",
]


def check_writable(out_dir: str | Path) -> Path:
    """Create `out_dir` if needed and prove a file can be written there; InputError naming --out."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    return out


def created_folders(out_dir: str | Path) -> list[Path]:
    """The folders that creating `out_dir` would make, deepest first (empty when it exists), spelt as
    `out_dir` is (a relative path ends at ".", which exists)."""
    missing, folder = [], Path(out_dir)
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    return missing


def remove_empty_folders(folders) -> None:
    """Remove those of `folders` (deepest first) that are still empty: a run stopped by bad input
    leaves no folder it made behind. A folder something else wrote into meanwhile stays."""
    for folder in folders:
        try:
            os.rmdir(folder)
        except OSError:
            return


def _write_failed(path, exc: OSError, what: str = "write failed", kept: str = "") -> OutputWriteError:
    return OutputWriteError(exc.errno, f"{path}: {what} ({exc.strerror or exc}){kept}")


def _write_all(fd: int, data: bytes) -> None:
    """Every byte of `data` to `fd` (os.write may take part of it); OSError as the OS raised it."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _close(fd: int, path) -> None:
    """os.close, whose error (a network disk reports a lost write there) names `path`."""
    try:
        os.close(fd)
    except OSError as exc:
        raise _write_failed(path, exc) from None


class _WholeRows:
    """An open file that grows by whole rows: a row that does not fit is cut back off the file,
    and the error (naming `path`) is raised again by every later append (the disk stays full)."""

    def __init__(self, fd: int, path, whole_bytes: int = 0):
        self._fd, self.path, self._whole_bytes = fd, path, whole_bytes
        self.failed: OutputWriteError | None = None
        self.rows_written = 0

    def append(self, line: bytes) -> None:
        if self.failed is not None:
            raise self.failed
        try:
            _write_all(self._fd, line)
        except OSError as exc:
            try:  # a torn row must not stay: give back the bytes of the row that did not fit
                os.ftruncate(self._fd, self._whole_bytes)
            except OSError:
                pass
            self.failed = _write_failed(self.path, exc, kept=f"; {self.rows_written} whole rows kept")
            raise self.failed from None
        self._whole_bytes += len(line)

    def cut_back(self, whole_bytes: int, rows: int) -> None:
        """Give back every row after the first `rows` (`whole_bytes` bytes): rows that must not stay."""
        try:
            os.ftruncate(self._fd, whole_bytes)
            os.lseek(self._fd, whole_bytes, os.SEEK_SET)
        except OSError as exc:
            raise _write_failed(self.path, exc, "cutting back rows failed") from None
        self._whole_bytes, self.rows_written = int(whole_bytes), int(rows)

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            _close(fd, self.path)


class CsvRowWriter:
    """A CSV file written row by row, each row handed to the OS whole (it survives a crash).

    A write that fails part-way (disk full) is cut back to the last whole row and raised as
    OutputWriteError naming the file; later writes raise it again. `resume_at=(bytes, rows)`
    continues an earlier file instead (a resumed run): it is cut back to its first `bytes`, which
    hold the header and `rows` rows; InputError naming the file when it is shorter.
    """

    def __init__(self, path: str | Path, columns, resume_at: tuple[int, int] | None = None):
        self.path = Path(path)
        self.columns = list(columns)
        self._lock = threading.Lock()
        if resume_at is None:  # never through a link: a run must not clobber a file elsewhere
            self._file = _WholeRows(open_run_file(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), self.path)
            try:
                self._file.append(csv_line(self.columns))
            except OSError:
                self._file.close()
                raise
            return
        size, rows = (int(v) for v in resume_at)
        fd = open_run_file(self.path, os.O_WRONLY)
        self._file = _WholeRows(fd, self.path, size)
        if os.fstat(fd).st_size < size:
            self._file.close()
            raise InputError(
                f"{self.path}: shorter than the {size} bytes the checkpoint counted; the folder was changed since"
            )
        self._file.cut_back(size, rows)

    @property
    def rows_written(self) -> int:
        return self._file.rows_written

    @property
    def whole_bytes(self) -> int:
        """Bytes of the file that hold whole rows (header included)."""
        return self._file._whole_bytes

    def write(self, row: dict) -> None:
        self.append_line(csv_line([fmt(row.get(c)) for c in self.columns]))

    def append_line(self, line: bytes) -> None:
        """One whole CSV row, already formatted (threads may share a writer: rows never interleave)."""
        with self._lock:
            self._file.append(line)
            self._file.rows_written += 1

    def cut_back(self, whole_bytes: int, rows: int) -> None:
        """Drop the rows after the first `rows` (`whole_bytes` bytes, from `whole_bytes` earlier)."""
        with self._lock:
            self._file.cut_back(whole_bytes, rows)

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RowSpool:
    """Rows of a CSV (`path`) kept in an anonymous temporary file beside it until they can be
    appended in order. Unbuffered: a write error (disk full) shows at the row that did not fit,
    which is cut back off the spool, and never again when the spool is closed."""

    def __init__(self, path: str | Path, columns):
        self.columns = list(columns)
        self.path = Path(path)
        try:
            self._fh = tempfile.TemporaryFile(dir=self.path.parent, buffering=0)
        except OSError as exc:
            raise _write_failed(self.path, exc, "cannot make a temporary file beside it") from None
        self._rows = _WholeRows(self._fh.fileno(), f"{self.path} (a later pass's rows, kept beside it)")

    @property
    def rows_written(self) -> int:
        return self._rows.rows_written

    def write(self, row: dict) -> None:
        self._rows.append(csv_line([fmt(row.get(c)) for c in self.columns]))
        self._rows.rows_written += 1

    def contents(self) -> bytes:
        """Every row spooled so far, as the bytes they will be appended as."""
        size = self._rows._whole_bytes
        return os.pread(self._fh.fileno(), size, 0) if size else b""

    def restore(self, contents: bytes, rows: int) -> None:
        """Start from the rows of `contents()` of an earlier run (a resumed run)."""
        self._rows.cut_back(0, 0)
        self._rows.append(contents)
        self._rows.rows_written = int(rows)

    def drain_into(self, writer: CsvRowWriter) -> None:
        """Append every row, in order, to `writer`, whole rows only. When one does not fit, the
        rows of this spool already appended are cut back off `writer` (none of them stays:
        a summary counts a pass's rows all or not at all) and the error is raised."""
        start = writer.whole_bytes, writer.rows_written
        try:
            with open(os.dup(self._fh.fileno()), "rb") as fh:
                fh.seek(0)
                for line in fh:
                    writer.append_line(line)
        except OSError:
            writer.cut_back(*start)
            raise
        self._rows.cut_back(0, 0)

    def close(self) -> None:
        self._fh.close()  # unbuffered: nothing is written here

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class MemoryRows:
    """The rows of a CSV kept in memory as `typed_rows`: a run without a folder writes its steps.csv
    and timing.csv here, and a later pass's rows until they can follow the earlier passes'."""

    def __init__(self, file: str, columns):
        self.file = file
        self.columns = list(columns)
        self.rows: list[dict] = []
        self._lock = threading.Lock()

    @property
    def rows_written(self) -> int:
        return len(self.rows)

    def write(self, row: dict) -> None:
        typed = typed_rows(self.file, self.columns, [row])[0]
        with self._lock:  # threads may share a writer, as they share a CsvRowWriter
            self.rows.append(typed)

    def drain_into(self, writer) -> None:
        """Append every row, in order, to `writer` (any row writer), then hold none."""
        for row in self.rows:
            writer.write(row)
        self.rows.clear()

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class FolderOutputs:
    """Where a run's outputs go, in its folder: row files grow row by row (CsvRowWriter, later
    passes' rows spooled in RowSpool), whole files are written atomically. `MemoryOutputs` is the
    same interface for a run that writes nothing."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)

    def __str__(self) -> str:
        return str(self.folder)

    def row_writer(self, name: str, columns, resume_at=None) -> CsvRowWriter:
        return CsvRowWriter(self.folder / name, columns, resume_at=resume_at)

    def spool(self, name: str, columns) -> RowSpool:
        return RowSpool(self.folder / name, columns)

    def reserve(self, nbytes) -> SpaceReserve:
        """Disk room for the summary and config.json, held until released; `nbytes()` gives its size."""
        return SpaceReserve(self.folder, nbytes())

    def table(self, name: str, columns, rows) -> None:
        write_csv_atomic(self.folder / name, columns, rows)

    def document(self, name: str, doc: dict) -> None:
        write_json_atomic(self.folder / name, doc)

    def arrays(self, name: str, arrays: dict) -> None:
        write_npz_atomic(self.folder / name, arrays)

    def discard(self) -> None:
        """Remove every file of the run (bad input: nothing is left behind)."""
        for path in run_files(self.folder):
            path.unlink(missing_ok=True)


class MemoryOutputs:
    """A run's outputs kept in memory, nothing written to disk: `tables` holds each CSV's rows as
    `typed_rows` by file name, `documents` each JSON document. Row files and spools are MemoryRows."""

    folder = None

    def __init__(self):
        self.tables: dict[str, list[dict]] = {}
        self.documents: dict[str, dict] = {}

    def __str__(self) -> str:
        return "memory"

    def row_writer(self, name: str, columns, resume_at=None) -> MemoryRows:
        if resume_at is not None:
            raise ValueError("a run kept in memory has no earlier files to continue")
        writer = MemoryRows(name, columns)
        self.tables[name] = writer.rows
        return writer

    def spool(self, name: str, columns) -> MemoryRows:
        return MemoryRows(name, columns)

    def reserve(self, nbytes) -> _NoRoom:
        """No disk room to hold: memory is what the run already has."""
        return _NoRoom()

    def table(self, name: str, columns, rows) -> None:
        self.tables[name] = typed_rows(name, columns, rows)

    def document(self, name: str, doc: dict) -> None:
        self.documents[name] = json.loads(json.dumps(doc, default=_json_default))  # as config.json reads back

    def arrays(self, name: str, arrays: dict) -> None:
        raise ValueError(f"{name}: a run kept in memory writes no array files")

    def discard(self) -> None:
        self.tables.clear()
        self.documents.clear()


class _NoRoom:
    """SpaceReserve's interface where nothing is held (a run kept in memory)."""

    def release(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass


class SpaceReserve:
    """Disk space held (allocated, not just counted) in an anonymous file in `folder` and given
    back by `release()`, so that a run that fills the disk can still write its summary.

    A file size limit (EFBIG) is per file: it leaves the space alone, and no space is held then.
    Where the file system cannot allocate ahead (EOPNOTSUPP), zeros are written instead.
    """

    def __init__(self, folder: str | Path, nbytes: int):
        self.folder, self.nbytes = Path(folder), int(nbytes)
        self._fh = None
        try:
            self._fh = tempfile.TemporaryFile(dir=self.folder, buffering=0)
            self._allocate()
        except OSError as exc:
            self.release()
            if exc.errno == errno.EFBIG:
                return
            raise _write_failed(self.folder, exc, f"no room for the {self.nbytes} bytes kept for the summary") from None

    def _allocate(self) -> None:
        if self.nbytes <= 0:
            return
        try:
            os.posix_fallocate(self._fh.fileno(), 0, self.nbytes)
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                raise
            _write_all(self._fh.fileno(), bytes(self.nbytes))

    def release(self) -> None:
        if self._fh is not None:
            fh, self._fh = self._fh, None
            fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.release()


def _umask() -> int:
    """The process umask, read without setting it (os.umask would race with other threads)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022


def _atomic_write(path: Path, data: bytes) -> None:
    """`data` into a temporary file beside `path`, renamed over it once complete: `path` is
    whole or as before. OutputWriteError naming `path` when that fails (disk full, I/O error)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _write_failed(path, exc) from None
    try:
        try:
            _write_all(fd, data)
        finally:
            _close(fd, path)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; results are for colleagues too
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, OutputWriteError):
            raise _write_failed(path, exc) from None
        raise


def _atomic_write_text(path: Path, text: str) -> None:
    _atomic_write(path, text.encode("utf-8"))


def write_csv_atomic(path: str | Path, columns, rows) -> None:
    """A whole CSV written to a temporary name and renamed, so it is never seen half-written."""
    _atomic_write_text(Path(path), csv_text(columns, rows))


def write_text_atomic(path: str | Path, text: str) -> None:
    """A text file written to a temporary name and renamed; InputError naming it when that fails."""
    try:
        _atomic_write_text(Path(path), text)
    except OutputWriteError as exc:
        raise InputError(str(exc)) from None


def write_npz_atomic(path: str | Path, arrays: dict) -> None:
    """numpy arrays in one uncompressed .npz, written to a temporary name and renamed."""
    import numpy as np

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    _atomic_write(path, buf.getbuffer())


def write_json_atomic(path: str | Path, obj) -> None:
    """JSON with sorted keys and a trailing newline, written atomically."""
    _atomic_write_text(Path(path), json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(value):
    if hasattr(value, "item"):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
