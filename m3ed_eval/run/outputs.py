"""The files of one run, held from its start to its end: the row writers, the later passes' spools, the
disk room kept for the summary, config.json and summary.csv; and what a run cut short still saves.

`RunOutputs` writes into a folder (FolderOutputs) or keeps everything in memory (MemoryOutputs).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from .. import __version__
from ..config import RunConfig
from ..errors import InputError, OutputWriteError
from ..limits import CELL_CHARS, SKIP_REASONS_CHARS
from ..outputs.csv_format import csv_text, typed_rows
from ..outputs.folder import input_file_record
from ..outputs.read import RunResult
from ..outputs.write import FolderOutputs, MemoryOutputs
from ..schema import CHOICES_COLUMNS, SUMMARY_PARAMS, TIMING_COLUMNS, steps_columns, summary_columns


class RunOutputs:
    """The outputs of the passes `passes` of a run over `ds` into folder `out` (None: in memory).

    `open()` writes config.json and opens steps.csv and timing.csv (continued at a checkpoint's
    byte counts on resume), a spool per later pass, in disk room kept for the summary; `close()`
    (or leaving its `with` block) closes them and anything `hold()` was given. steps.csv takes the
    first pass's rows as they come and each later pass's rows once the passes before it are done
    (`drain_spools`), so that the rows come pass by pass. A pass whose rows cannot all be appended
    leaves `passes`: the summary counts exactly the rows that steps.csv holds."""

    def __init__(self, ds, config: RunConfig, out: Path | None, passes: list, config_doc: dict):
        self.ds, self.config, self.out, self.passes, self.config_doc = ds, config, out, passes, config_doc
        self.files = MemoryOutputs() if out is None else FolderOutputs(out)
        flat = config.flat()
        self.params = {col: flat[name] for col, name in SUMMARY_PARAMS}
        self.candidates = config.learners.candidates
        if self.candidates:
            self.params["candidates"] = self.candidates
        self.summary_columns = summary_columns(self.candidates)
        self.row_files: dict = {}  # steps.csv and timing.csv: their writers, for checkpoints
        self._held = contextlib.ExitStack()
        self._room = None
        self._drained = False

    @property
    def steps_writer(self):
        return self.row_files["steps.csv"]

    @property
    def timing_writer(self):
        return self.row_files["timing.csv"]

    def open(self, checkpoint, spooled: dict) -> None:
        """The start: room, config.json, the row files and spools, each pass given its writers (a
        later pass's spool refilled from `spooled`, {noise: (bytes, rows)} of the checkpoint). A
        folder where these cannot be written is bad usage (InputError, exit 2), nothing kept."""
        held = self._held
        try:
            self._room = held.enter_context(self.files.reserve(self._summary_room))
            self.files.document("config.json", self.config_doc)
            row_columns = {
                "steps.csv": steps_columns(self.config.learners.online, self.config.gains.expected),
                "timing.csv": TIMING_COLUMNS,
            }
            if self.candidates:
                row_columns["choices.csv"] = CHOICES_COLUMNS
            for name, columns in row_columns.items():
                resume_at = None if checkpoint is None else checkpoint.file_position(name)
                self.row_files[name] = held.enter_context(self.files.row_writer(name, columns, resume_at=resume_at))
            for i, p in enumerate(self.passes):
                p.steps_writer = (
                    self.steps_writer
                    if i == 0
                    else held.enter_context(self.files.spool("steps.csv", self.steps_writer.columns))
                )
                p.timing_writer = self.timing_writer
                if p.noise in spooled:
                    p.steps_writer.restore(*spooled[p.noise])
                if self.candidates:
                    self._open_choices(p, i, held)
        except OutputWriteError as exc:
            self.close()
            if checkpoint is None:  # a resumed run keeps its folder as it was
                self.files.discard()
            raise InputError(f"--out {self.out}: cannot write there ({exc})") from None

    def _open_choices(self, p, i: int, held) -> None:
        """choices.csv for pass `p` (the `i`th): the file for the first, a spool for a later one."""
        writer = self.row_files["choices.csv"]
        p.choices_writer = writer if i == 0 else held.enter_context(self.files.spool("choices.csv", writer.columns))
        if p.restored_choice_spool is not None:
            p.choices_writer.restore(*p.restored_choice_spool)

    def hold(self, context):
        """Enter `context` (the scan stream, its prefetcher) so that it is closed before the files."""
        return self._held.enter_context(context)

    def close(self) -> None:
        """Every row on disk (a close can report a lost write); gives back the room too."""
        self._held.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def discard(self) -> None:
        """Bad input: close and leave nothing behind."""
        self.close()
        self.files.discard()

    def drain_spools(self) -> None:
        """Later passes' rows into steps.csv, pass by pass (once, at the end or when cut short). A
        pass whose rows cannot all be appended (disk full) is left out of the summary, and its rows
        out of steps.csv."""
        if self._drained:
            return
        self._drained = True
        for n, p in enumerate(self.passes[1:], start=1):
            try:
                p.steps_writer.drain_into(self.steps_writer)
                if self.candidates:
                    p.choices_writer.drain_into(self.row_files["choices.csv"])
            except OSError:
                del self.passes[n:]
                raise

    def summary_rows(self, complete: bool) -> list[dict]:
        ds = self.ds
        return [row for p in self.passes for row in p.summary_rows(ds.name, dict(ds.skipped), complete, self.params)]

    def write_config(self) -> None:
        self.config_doc["skipped_scans"] = {p.noise: p.skip_counts(dict(self.ds.skipped)) for p in self.passes}
        self.files.document("config.json", self.config_doc)

    def write_summary(self) -> RunResult:
        """config.json then summary.csv of a complete run, into the room kept for them."""
        self._room.release()
        self.write_config()
        rows = self.summary_rows(True)
        self.files.table("summary.csv", self.summary_columns, rows)
        in_memory = self.files.tables if self.out is None else {}  # a folder's: read when asked for
        summary = typed_rows("summary.csv", self.summary_columns, rows)
        columns = steps_columns(self.config.learners.online, self.config.gains.expected)
        skipped = self.config_doc["skipped_scans"]
        return RunResult(
            summary,
            self.config,
            skipped,
            self.out,
            steps=in_memory.get("steps.csv"),
            steps_columns=columns,
            choices=in_memory.get("choices.csv"),
        )

    def save_cut_short(self) -> str:
        """What a run cut short keeps, each file whatever became of the one before: its rows (later
        passes' appended), config.json and summary.csv (into the room kept for them), then the
        offsets (and rays) files, which a full disk takes last. A note on what could not be saved."""
        unsaved_rows = _failure_of(self.drain_spools)
        unsaved = [_failure_of(self.close), _failure_of(self.write_config)]  # closing gives back the room too
        unsaved_summary = _failure_of(
            lambda: self.files.table("summary.csv", self.summary_columns, self.summary_rows(False))
        )
        unsaved += [_failure_of(lambda p=p: p.write_extras(self.files)) for p in self.passes]
        notes = [
            "summary.csv complete=false"
            if unsaved_summary is None
            else f"summary.csv could not be written: {unsaved_summary}"
        ]
        if unsaved_rows is not None:
            notes.append(f"the rows of the later passes could not be appended ({unsaved_rows}) and are left out")
        notes += [f"also not saved: {why}" for why in unsaved if why][:1]
        return "; ".join(notes)

    def _summary_room(self) -> int:
        """Bytes of disk kept from the start for config.json and summary.csv (SpaceReserve): the
        summary of a run that has scored nothing, each of its blank or zero cells as wide as a
        number can get and the skip reasons' room added, and the config document with its skip
        counts' room; each rounded up to whole blocks, and a block more for the folder's growth."""
        zero_rows = self.summary_rows(False)
        block = max(4096, os.statvfs(self.out).f_bsize)
        growing = sum(1 for row in zero_rows for value in row.values() if value in (None, 0, ""))
        summary = (
            len(csv_text(self.summary_columns, zero_rows)) + growing * CELL_CHARS + len(zero_rows) * SKIP_REASONS_CHARS
        )
        config = (
            len(json.dumps(self.config_doc, indent=2, sort_keys=True, default=str))
            + len(zero_rows) * SKIP_REASONS_CHARS
        )
        return sum(-(-n // block) * block for n in (summary, config)) + block


def config_document(config: RunConfig, ds, data_path, run_provenance: dict) -> dict:
    """config.json of a run: the package, the options, the input files (the first with the sensor's
    metadata hashed with sorted keys: the same sensor gives the same digest from an M3ED file, a bag
    or a converted bag), the sensor, the output files and the provenance."""
    files = list(ds.input_files())
    info = ds.info
    meta = getattr(info, "raw", None) if info is not None else None  # None for sources without (PointCloud2)
    records = [input_file_record(p, meta if i == 0 else None) for i, p in enumerate(files)]
    return {
        "package": "apgame-eval",
        "version": __version__,
        "dataset": ds.name,
        "data_path": str(data_path),
        "parameters": config.flat(),
        "online_learners": list(config.learners.online),
        "input_files": records,
        "sensor": {k: getattr(info, k, None) for k in ("w", "h", "mode", "profile")},
        "outputs": {
            "steps": "steps.csv",
            "summary": "summary.csv",
            "timing": "timing.csv",
            "offsets": "offsets_<noise>.csv",
            "map": "map_<noise>.ply" if config.output.export_map else None,
        },
        "provenance": run_provenance,
    }


def _failure_of(write) -> str | None:
    """Run `write` (saving what a run cut short still can); why it failed, or None."""
    try:
        write()
    except OSError as exc:
        return str(exc.strerror or exc)
    return None
