"""CSV/JSON writers: floats to 10 significant digits, RFC 4180 quoting, flushing, atomic replacement, the table."""

import csv
import errno
import hashlib
import json
import os
import subprocess

import numpy as np
import pytest
from cli_helpers import cli, exit_code

from m3ed_eval.config import RunConfig
from m3ed_eval.errors import InputError
from m3ed_eval.outputs.csv_format import fmt
from m3ed_eval.outputs.folder import input_file_record, sha256_text
from m3ed_eval.outputs.write import CsvRowWriter, check_writable, write_csv_atomic, write_json_atomic
from m3ed_eval.schema import steps_columns
from m3ed_eval.table import format_table, table_titles


def significant_digits(text: str) -> int:
    """Digits of a decimal mantissa from the first non-zero one, trailing zeros not counted."""
    mantissa = text.lstrip("-").split("e")[0].replace(".", "")
    return len(mantissa.strip("0")) or 1


def test_floats_have_at_most_10_significant_digits_and_blanks_are_empty():
    rng = np.random.default_rng(0)
    for x in np.concatenate([rng.normal(size=200) * 10.0 ** rng.integers(-12, 12, 200), [1e300, -1e-300]]):
        text = fmt(float(x))
        assert significant_digits(text) <= 10 and text == fmt(np.float64(x))
        # Rounded to 10 significant digits: off by at most half a unit of the 10th digit.
        assert abs(float(text) - x) <= 0.5 * 10.0 ** (np.floor(np.log10(abs(x))) - 9) * (1 + 1e-15)
    # Values with 10 or fewer significant digits are written exactly and read back exactly.
    for digits, exponent in zip(rng.integers(-(10**10) + 1, 10**10, 200), rng.integers(-20, 20, 200)):
        x = float(f"{digits}e{exponent}")
        assert float(fmt(x)) == x
    assert fmt(1 / 3) == "0.3333333333" and fmt(0.1 + 0.2) == "0.3" and fmt(2 / 3 * 1e-7) == "6.666666667e-08"
    assert fmt(74.951171875) == "74.95117188" and fmt(123456789012.0) == "1.23456789e+11"
    assert fmt(3.0) == "3.0" and fmt(-2.0) == "-2.0" and fmt(1e20) == "1e+20"  # a float stays a float
    assert fmt(0.0) == fmt(-0.0) == fmt(-1e-200 * 1e-200) == "0.0"
    assert fmt(float("inf")) == "inf" and fmt(float("-inf")) == "-inf"
    assert fmt(None) == "" and fmt(float("nan")) == ""
    assert fmt(True) == "true" and fmt(False) == "false" and fmt(np.bool_(True)) == "true"
    assert fmt(7) == "7" and fmt(np.int64(-3)) == "-3"
    assert "," not in fmt(1234567.5)


def test_row_writer_flushes_each_row_and_quotes_per_rfc4180(tmp_path):
    path = tmp_path / "x.csv"
    w = CsvRowWriter(path, ["a", "b", "c"])
    w.write({"a": 'he said "hi", then left', "b": 0.1, "c": None})
    with open(path, newline="") as fh:  # readable while the writer is still open
        rows = list(csv.reader(fh))
    assert rows == [["a", "b", "c"], ['he said "hi", then left', "0.1", ""]]
    w.write({"a": "line\nbreak", "b": 2})
    w.close()
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[2] == ["line\nbreak", "2", ""]
    raw = path.read_bytes()
    assert b"\r\n" not in raw and raw.endswith(b"\n")
    assert raw.startswith(b"a,b,c\n")


def test_atomic_csv_replaces_whole_files_and_leaves_nothing_behind_on_failure(tmp_path):
    path = tmp_path / "summary.csv"
    write_csv_atomic(path, ["k", "v"], [{"k": "x", "v": 1.5}])
    assert path.read_text() == "k,v\nx,1.5\n"

    class Boom:
        def __str__(self):
            raise RuntimeError("cannot format")

    with pytest.raises(RuntimeError):
        write_csv_atomic(path, ["k", "v"], [{"k": "y", "v": 2.0}, {"k": Boom(), "v": 3.0}])
    assert path.read_text() == "k,v\nx,1.5\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.csv"]


def test_json_is_sorted_and_atomic(tmp_path):
    path = tmp_path / "config.json"
    write_json_atomic(path, {"b": np.float64(0.25), "a": [np.int64(1)], "p": tmp_path})
    text = path.read_text()
    assert json.loads(text) == {"a": [1], "b": 0.25, "p": str(tmp_path)}
    assert text.index('"a"') < text.index('"b"') and text.endswith("\n")


def test_unwritable_out_is_an_input_error_naming_out(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(InputError, match="--out"):
        check_writable(blocker / "run")
    with pytest.raises(InputError, match="--out"):
        check_writable(blocker)
    made = check_writable(tmp_path / "new" / "run")
    assert made.is_dir() and list(made.iterdir()) == []


def test_metadata_digest_and_file_record(tmp_path):
    text = '{"lidar_mode": "1024x10"}'
    assert sha256_text(text) == hashlib.sha256(text.encode()).hexdigest()
    assert sha256_text(text.encode()) == sha256_text(text)
    assert sha256_text({"b": 1, "a": 2}) == sha256_text({"a": 2, "b": 1})
    assert sha256_text(None) is None
    f = tmp_path / "seq_data.h5"
    f.write_bytes(b"\0" * 1234)
    rec = input_file_record(f, text)
    assert rec == {"path": str(f), "size_bytes": 1234, "metadata_sha256": hashlib.sha256(text.encode()).hexdigest()}


def test_steps_columns_follow_the_design_order():
    assert steps_columns(["baseline", "apg"]) == [
        "noise",
        "step",
        "scan_index",
        "t_us",
        "t_s",
        "n_points",
        "n_rays",
        "expected",
        "realized",
        "expected_raw_mean",
        "realized_raw_mean",
        "estimate_baseline",
        "estimate_apg",
        "error_baseline",
        "error_apg",
        "regret",
        "known_voxels",
        "map_entropy_bits",
    ]


def test_table_has_a_row_per_learner_a_column_per_noise_and_the_reduction():
    rows = []
    maes = {("none", "baseline"): 0.5, ("none", "apg"): 0.4, ("impulse", "baseline"): 0.8, ("impulse", "apg"): 0.2}
    for (noise, learner), mae in maes.items():
        rows.append({"noise": noise, "learner": learner, "mae": mae, "mae_view": 10 * mae})
    table = format_table(rows, ["none", "impulse"], "Mean error, bits-per-ray")
    lines = table.splitlines()
    assert lines[0] == "Mean error, bits-per-ray"
    assert lines[1].split() == ["none", "impulse"]
    assert lines[2].split() == ["Baseline", "0.5000", "0.8000"]
    assert lines[3].split() == ["Ours", "(apg)", "0.4000", "0.2000"]
    assert lines[4].split()[-2:] == ["20.0", "75.0"]
    view = format_table(rows, ["none", "impulse"], "per view", metric="mae_view").splitlines()
    assert view[2].split()[-2:] == ["5.0000", "8.0000"]
    assert view[4].split()[-2:] == ["20.0", "75.0"]


def test_table_rows_per_learner_at_formula_and_a_reduction_row_per_formula():
    maes = {"baseline": 0.5, "apg": 0.4, "baseline@unknown": 0.8, "apg@unknown": 0.2, "hindsight@unknown": 0.1}
    rows = [{"noise": "none", "learner": learner, "mae": mae} for learner, mae in maes.items()]
    lines = format_table(rows, ["none"], "Mean error").splitlines()
    assert [line.rsplit(None, 1)[0].strip() for line in lines[2:]] == [
        "Baseline",
        "Ours (apg)",
        "Baseline@unknown",
        "Ours (apg)@unknown",
        "Hindsight (best fixed)@unknown",
        "Reduction, Ours vs Baseline (%)",
        "Reduction, apg@unknown vs baseline@unknown (%)",
    ]
    assert [line.split()[-1] for line in lines[-2:]] == ["20.0", "75.0"]  # each apg against its own baseline


def test_table_prints_each_interval_under_its_mean_and_a_dash_where_blank():
    rows = [
        dict(noise="none", learner="baseline", mae=0.5, mae_ci_low=0.41, mae_ci_high=0.6, reduction_ci_low=0.0),
        dict(noise="none", learner="apg", mae=0.4, mae_ci_low=0.3, mae_ci_high=0.45, reduction_ci_low=-2.5),
        dict(noise="impulse", learner="baseline", mae=0.8, mae_ci_low=None, mae_ci_high=None),
        dict(noise="impulse", learner="apg", mae=0.2, mae_ci_low=None, mae_ci_high=None),
    ]
    rows[0]["reduction_ci_high"], rows[1]["reduction_ci_high"] = 0.0, 31.25
    lines = format_table(rows, ["none", "impulse"], "t").splitlines()
    assert lines[2].split() == ["Baseline", "0.5000", "0.8000"]
    assert lines[3].split() == ["[0.4100,", "0.6000]", "-"]
    assert lines[4].split() == ["Ours", "(apg)", "0.4000", "0.2000"]
    assert lines[5].split() == ["[0.3000,", "0.4500]", "-"]
    assert lines[6].split()[-2:] == ["20.0", "75.0"]
    assert lines[7].split() == ["[-2.5,", "31.2]", "-"]  # apg's reduction interval
    # each interval sits right-aligned under its own column's mean
    assert lines[3].index("0.6000]") + len("0.6000]") == lines[2].index("0.5000") + len("0.5000")
    # mae_view has no interval: no extra lines
    assert len(format_table(rows, ["none", "impulse"], "t", metric="mae_view").splitlines()) == 5


def test_table_titles_name_the_level_unit_rays_and_beta():
    view = table_titles(RunConfig.from_options(rays=512, beta=0.5, gain_unit="bits-per-voxel"))
    assert view == [("mae", "Mean estimation error per view (view gain = mean of 512 clipped ray gains, "
                             "bits-per-voxel, β = 0.5)")]  # fmt: skip
    ray = table_titles(RunConfig.from_options(level="ray"))
    assert [metric for metric, _ in ray] == ["mae", "mae_view"]
    assert ray[0][1].startswith("Mean estimation error per ray (1024 rays per view")
    assert ray[1][1].startswith("Mean estimation error per view of the ray estimates")


def test_atomic_files_get_the_usual_permissions_not_mkstemps_0600(tmp_path):
    import os
    import stat

    old = os.umask(0o027)
    try:
        write_json_atomic(tmp_path / "c.json", {"a": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE(os.stat(tmp_path / "c.json").st_mode) == 0o640


# ---- write failures of a whole run: disk full, quota, I/O error, file size limit ----------------

RUN_ARGS = ["--rays", "32", "--max-range", "20", "--noise", "none,impulse"]


@pytest.fixture(scope="module")
def small_drive(tmp_path_factory):
    """A 12-scan 512x10 drive and the files of its unconstrained run (the truth a cut-short run's rows must prefix)."""
    from m3ed_eval.datasets.synth import synthesize

    root = tmp_path_factory.mktemp("write_failures")
    data, _ = synthesize(root / "drive", scans=12, mode="512x10", beams=16, seed=4)
    out = root / "reference"
    assert exit_code(["-q", "run", str(data), *RUN_ARGS, "--out", str(out)]) == 0
    return data, {p.name: p.read_bytes() for p in out.iterdir()}


class FailingDisk:
    """os.write that fails with `error` once `offset` bytes went to the files of `out` whose /proc link
    path contains `target` ("(deleted)": the anonymous spool), as a full disk or a failing one does."""

    def __init__(self, out, target: str, offset: int, error: int):
        self.out, self.target, self.offset, self.error = str(out), target, offset, error
        self.written = 0
        self.first_write: dict[str, bytes] = {}  # path -> bytes of its first write (config.json as it was)
        self._write = os.write

    def __call__(self, fd, data):
        try:
            path = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            path = ""
        if not path.startswith(self.out) or self.target not in path:
            return self._write(fd, data)
        room = self.offset - self.written
        if room <= 0:
            raise OSError(self.error, os.strerror(self.error))
        n = self._write(fd, bytes(data[:room]))
        self.written += n
        self.first_write.setdefault(path, bytes(data))
        return n


def _rows_by_noise(text: bytes) -> dict:
    lines = text.decode().splitlines(keepends=True)
    by_noise: dict[str, list[str]] = {}
    for line in lines[1:]:
        by_noise.setdefault(line.split(",", 1)[0], []).append(line)
    return lines[0], by_noise


def _assert_kept_whole(out, reference: dict) -> None:
    """Every file left is whole: steps.csv per noise a prefix of the unconstrained run's rows,
    summary.csv (if any) counting exactly those rows, timing rows whole, atomic files parseable."""
    header, rows = _rows_by_noise((out / "steps.csv").read_bytes())
    ref_header, ref_rows = _rows_by_noise(reference["steps.csv"])
    assert header == ref_header
    for noise, lines in rows.items():
        assert lines == ref_rows[noise][: len(lines)], noise
    timing = (out / "timing.csv").read_text()
    assert timing.endswith("\n") and {len(r) for r in csv.reader(timing.splitlines())} == {6}
    json.loads((out / "config.json").read_text())
    for path in out.glob("offsets_*.csv"):
        assert path.read_text().endswith("\n")
    if (out / "summary.csv").exists():
        summary = list(csv.DictReader((out / "summary.csv").read_text().splitlines()))
        assert {r["complete"] for r in summary} == {"false"}
        steps = {r["noise"]: int(r["steps"]) for r in summary}
        assert set(rows) <= set(steps) and all(n == len(rows.get(noise, ())) for noise, n in steps.items())


@pytest.mark.parametrize("target, offset, error, code, named", [
    ("config.json", 0, errno.ENOSPC, 2, "config.json: write failed"),  # at the start: nothing could be written
    ("steps.csv", 10, errno.EDQUOT, 2, "steps.csv: write failed"),  # its header
    ("steps.csv", 1500, errno.ENOSPC, 1, "steps.csv: write failed"),  # during the first pass's rows
    ("(deleted)", 1200, errno.EIO, 1, "steps.csv (a later pass's rows, kept beside it): write failed"),
    ("timing.csv", 700, errno.EFBIG, 1, "timing.csv: write failed"),
    ("offsets_impulse.csv", 100, errno.ENOSPC, 1, "offsets_impulse.csv: write failed"),
    ("config.json", 3000, errno.ENOSPC, 1, "config.json: write failed"),  # its update at the end
    ("summary.csv", 200, errno.EIO, 1, "summary.csv: write failed"),
])  # fmt: skip
def test_a_write_failure_names_the_file_and_keeps_what_was_whole(small_drive, tmp_path, monkeypatch, capsys, target,
                                                                 offset, error, code, named):  # fmt: skip
    data, reference = small_drive
    out = tmp_path / "out"
    disk = FailingDisk(out, target, offset, error)
    monkeypatch.setattr(os, "write", disk)
    rc, _, err = cli(["run", str(data), *RUN_ARGS, "--out", str(out)], capsys)
    monkeypatch.undo()
    assert rc == code, err
    assert len(err.strip().splitlines()) == 1 and "internal error" not in err
    assert f"{out}/{named} ({os.strerror(error)})" in err
    if code == 2:
        assert f"--out {out}: cannot write there" in err
        assert not out.exists()  # no run file left, nor the folder the run made
        return
    assert str(data) in err and "run stopped part-way" in err
    _assert_kept_whole(out, reference)
    if target == "summary.csv":
        assert not (out / "summary.csv").exists() and "summary.csv could not be written" in err
        assert (out / "steps.csv").read_bytes() == reference["steps.csv"]  # every row of the complete run kept
    else:
        assert (out / "summary.csv").exists() and "summary.csv complete=false" in err
    if target == "config.json":  # its update failed: the config.json of the start is whole
        assert (out / "config.json").read_bytes() == next(iter(disk.first_write.values()))


def _mount_tmpfs(where, size_kb: int):
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(where)],
                          capture_output=True, text=True, check=False)  # fmt: skip
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({done.stderr.strip() or done.returncode}): needs root")


@pytest.fixture
def small_disks(tmp_path):
    """small_disks(size_kb) -> the folder of a fresh tmpfs of that size (a real disk that fills up)."""
    mounted = []

    def make(size_kb: int):
        where = tmp_path / f"disk{len(mounted)}"
        _mount_tmpfs(where, size_kb)
        mounted.append(where)
        return where

    yield make
    for where in mounted:
        subprocess.run(["umount", str(where)], check=False)


def test_a_disk_that_fills_up_at_any_point_ends_in_one_line_and_whole_files(small_drive, small_disks, capsys):
    """A real full disk (tmpfs) of every size from too small to start with to large enough: exit 2
    naming --out with nothing left, exit 1 naming the file with whole files and a summary, or exit 0."""
    data, reference = small_drive
    pages = sum(-(-len(content) // 4096) for content in reference.values())
    codes = set()
    for size_kb in range(4, 4 * pages + 33, 12):  # every third page: still from too small to room enough
        out = small_disks(size_kb) / "out"
        rc, _, err = cli(["run", str(data), *RUN_ARGS, "--out", str(out)], capsys)
        codes.add(rc)
        assert rc in (0, 1, 2) and (rc == 0) == (err == ""), (size_kb, err)
        assert "internal error" not in err and len(err.strip().splitlines()) <= 1, (size_kb, err)
        if rc == 2:
            assert f"--out {out}: cannot write there" in err and os.strerror(errno.ENOSPC) in err
            assert not out.exists(), size_kb  # nothing left, nor the folder the run made
        elif rc == 1:
            assert f"{out}/" in err and f"write failed ({os.strerror(errno.ENOSPC)})" in err, err
            assert "summary.csv complete=false" in err, (size_kb, err)  # its room was kept from the start
            _assert_kept_whole(out, reference)
        else:
            for name in ("steps.csv", "summary.csv"):
                assert (out / name).read_bytes() == reference[name], (size_kb, name)
    assert codes == {0, 1, 2}  # the sizes cover a disk full at the start, part-way and never


# What report, results, run_folder and schema defined before the output files moved to outputs/, the
# metrics to metrics.py and the table to table.py (code written against them imports these names).
NAMES_BEFORE_THE_MOVE = {
    "report": "LINE_END FLOAT_DIGITS fmt_float fmt check_writable OutputWriteError CsvRowWriter RowSpool typed_rows "
    "MemoryRows FolderOutputs MemoryOutputs SpaceReserve csv_text write_csv_atomic write_text_atomic "
    "write_npz_atomic write_json_atomic sha256_text input_file_record table_titles format_table",
    "results": "RUN_SUMMARY BATCH_SUMMARY RUN_STEPS RUN_CONFIG number read_table FolderResults folder_kind "
    "read_results FRAME_DTYPES RunResult read_typed load_run",
    "run_folder": "RUN_FILES CHECKPOINT_FILE RUN_FILE_PATTERNS LOCK_FILE STALE_TEMPORARY_PATTERNS "
    "WRITTEN_FILE_PATTERNS OUTPUT_ONLY_OPTIONS comparable_parameters configuration_difference "
    "same_configuration run_files claim hold_folder remove_stale_temporaries refuse_links open_run_file provenance",
    "schema": "LearnerTally PassTally reduction_pct offset_rows summary_rows regret",
}
NEW_HOMES = (
    "metrics",
    "table",
    "outputs.files",
    "outputs.csv_format",
    "outputs.write",
    "outputs.folder",
    "outputs.read",
)


@pytest.mark.parametrize("old", sorted(NAMES_BEFORE_THE_MOVE))
def test_the_old_modules_still_give_every_name_and_it_is_the_one_of_its_new_home(old):
    import importlib

    module = importlib.import_module(f"m3ed_eval.{old}")
    homes = [importlib.import_module(f"m3ed_eval.{name}") for name in NEW_HOMES]
    for name in NAMES_BEFORE_THE_MOVE[old].split():
        defined_in = [home for home in homes if name in home.__all__]
        assert len(defined_in) == 1, f"{old}.{name}: defined in {[h.__name__ for h in defined_in]}"
        assert getattr(module, name) is getattr(defined_in[0], name), f"{old}.{name} is a copy"
        assert name in module.__all__
