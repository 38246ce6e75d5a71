"""The Python API of docs/api.md: `evaluate` in memory or into a folder, `load_run`, RunResult's typed tables.

The truth is what `apgame-eval run` writes for the same options, read here with the csv module alone.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import sys
from pathlib import Path

import pytest
from cli_helpers import CSV_REL, REPO, SAMPLE, exit_code, python_run

import m3ed_eval
from m3ed_eval.config import OptionError, RunConfig
from m3ed_eval.errors import InputError

OPTIONS = dict(noise="none,impulse", rays=64, max_range=20.0, learners="apg,ogd,hindsight", stop=12)
FLAGS = [text for name, value in OPTIONS.items() for text in (f"--{name.replace('_', '-')}", str(value))]

# The Python type of every column, as docs/outputs.md states it (int, float, bool, text).
STEPS_INT = {"step", "scan_index", "t_us", "n_points", "n_rays", "known_voxels"}
SUMMARY_INT = set("steps items skipped_scans out_of_range_points seed rays bins horizon".split())
SUMMARY_INT |= {"start", "stop", "step", "burn_in_steps"}
SUMMARY_BOOL = {"complete", "deskew", "no_return_free"}
SUMMARY_STR = {"dataset", "noise", "learner", "level", "gain_unit", "skip_reasons", "context_feature"}


def expected_type(file: str, column: str) -> type:
    if file == "steps.csv":
        return str if column == "noise" else int if column in STEPS_INT else float
    return int if column in SUMMARY_INT else bool if column in SUMMARY_BOOL else str if column in SUMMARY_STR else float


def csv_text_of(value) -> str:
    """A value as README says the CSV files write it: blank for None, true/false, integers and text as
    they are, floats with format(v, ".10g"), ".0" added where that reads as an integer, -0.0 as 0.0."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (int, str)):
        return str(value)
    text = format(value, ".10g")
    text = "0" if text == "-0" else text
    return text + ".0" if text.lstrip("-").isdigit() else text


def csv_rows(path) -> tuple[list[str], list[list[str]]]:
    with open(path, newline="", encoding="utf-8") as fh:
        header, *rows = list(csv.reader(fh))
    return header, rows


def assert_rows_are_the_csv(rows: list[dict], path: Path) -> None:
    """Every row and cell of `rows` stands for the CSV file's: same columns, order, types and text."""
    header, cells = csv_rows(path)
    assert len(rows) == len(cells) > 0
    for n, (row, line) in enumerate(zip(rows, cells), start=2):
        assert list(row) == header, f"{path.name} line {n}"
        for column, text in zip(header, line):
            value = row[column]
            where = f"{path.name} line {n} {column} = {text!r}, in memory {value!r}"
            assert value is None if text == "" else type(value) is expected_type(path.name, column), where
            assert csv_text_of(value) == text, where
            if isinstance(value, float):
                assert abs(value - float(text)) <= CSV_REL * abs(value), where


# evaluate() in a child process whose working and temporary folders are empty, with an audit hook
# recording every file it opens for writing, every folder made and every rename or removal
AUDITED_EVALUATE = r"""
import json, os, sys

changes = []
WRITING = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
EVENTS = ("os.mkdir", "os.rename", "os.remove", "os.rmdir", "os.truncate", "os.symlink", "os.link",
          "shutil.copyfile", "shutil.move", "tempfile.mkstemp", "tempfile.mkdtemp")

def audit(event, args):
    if event == "open":
        path, mode, flags = args
        if isinstance(path, int):
            return
        writing = any(c in mode for c in "wax+") if isinstance(mode, str) else bool(flags & WRITING)
        if writing:
            changes.append(f"open for writing {os.fsdecode(path)}")
    elif event in EVENTS:
        changes.append(f"{event} {args!r}")

sys.addaudithook(audit)
import m3ed_eval

result = m3ed_eval.evaluate(sys.argv[1], **json.loads(sys.argv[2]))
# Python's bytecode and numba's kernel cache live in __pycache__ folders of the package; /dev/null is no file
changes = [c for c in changes if "__pycache__" not in c and not c.endswith(os.devnull)]
json.dump(dict(summary=result.summary, steps=result.steps, out_dir=result.out_dir, changes=changes), sys.stdout)
"""


@pytest.fixture(scope="module")
def in_memory(synth_sequence, tmp_path_factory):
    """What evaluate(data, **OPTIONS) kept in memory, the changes it made on disk, and its empty folders."""
    data, _ = synth_sequence
    cwd, tmp = tmp_path_factory.mktemp("cwd"), tmp_path_factory.mktemp("tmp")
    done = python_run(
        ["-c", AUDITED_EVALUATE, str(data), json.dumps(OPTIONS)], {"TMPDIR": str(tmp)}, cwd=cwd, timeout=600
    )
    assert done.returncode == 0, done.stderr
    return dict(json.loads(done.stdout), cwd=cwd, tmp=tmp)


@pytest.fixture(scope="module")
def cli_folder(synth_sequence, tmp_path_factory):
    """The folder of `apgame-eval run DATA --out FOLDER` with the options of OPTIONS."""
    data, _ = synth_sequence
    folder = tmp_path_factory.mktemp("cli") / "run"
    assert exit_code(["-q", "run", str(data), "--out", str(folder), *FLAGS]) == 0
    return folder


def test_evaluate_in_memory_writes_nothing_anywhere(in_memory):
    assert in_memory["changes"] == []
    assert list(in_memory["cwd"].iterdir()) == [] and list(in_memory["tmp"].iterdir()) == []
    assert in_memory["out_dir"] is None


def test_the_in_memory_tables_are_the_cli_files_cell_by_cell(in_memory, cli_folder):
    """Same numbers as summary.csv and steps.csv of the CLI, each value of its column's type."""
    assert_rows_are_the_csv(in_memory["summary"], cli_folder / "summary.csv")
    assert_rows_are_the_csv(in_memory["steps"], cli_folder / "steps.csv")
    summary = {(r["noise"], r["learner"]): r for r in in_memory["summary"]}
    assert list(summary) == [(n, lrn) for n in ("none", "impulse") for lrn in ("baseline", "apg", "ogd", "hindsight")]
    first = summary["none", "baseline"]
    assert first["complete"] is True and first["regret"] is None and first["skip_reasons"] is None
    assert first["stop"] == 12 and first["rays"] == 64 and first["max_range"] == 20.0
    assert [(r["noise"], r["step"]) for r in in_memory["steps"]] == [
        (n, s) for n in ("none", "impulse") for s in range(12)
    ]


def test_load_run_reads_a_folder_as_evaluate_keeps_it_in_memory(in_memory, cli_folder):
    loaded = m3ed_eval.load_run(cli_folder)
    assert loaded.summary == in_memory["summary"]
    assert loaded.steps == in_memory["steps"]
    assert loaded.skips == {"none": {}, "impulse": {}}
    assert loaded.config == RunConfig.from_options(**OPTIONS).checked()
    assert loaded.out_dir == cli_folder and loaded.complete


def test_evaluate_into_a_folder_writes_what_the_cli_writes(synth_sequence, cli_folder, tmp_path):
    data, _ = synth_sequence
    result = m3ed_eval.evaluate(data, tmp_path / "api", **OPTIONS)
    for name in ("steps.csv", "summary.csv"):
        assert (tmp_path / "api" / name).read_bytes() == (cli_folder / name).read_bytes()
    assert result.out_dir == tmp_path / "api"
    assert result == m3ed_eval.load_run(cli_folder)  # its steps read back from its own steps.csv
    assert_rows_are_the_csv(result.summary, cli_folder / "summary.csv")
    with pytest.raises(InputError, match="--overwrite"):  # another configuration in the folder
        m3ed_eval.evaluate(data, tmp_path / "api", **dict(OPTIONS, rays=32))
    replaced = m3ed_eval.evaluate(data, tmp_path / "api", overwrite=True, **dict(OPTIONS, rays=32))
    assert replaced.summary[0]["rays"] == 32 == m3ed_eval.load_run(tmp_path / "api").summary[0]["rays"]


@pytest.mark.parametrize(
    "arguments, needle",
    [
        (dict(overwrite="no"), "overwrite must be True or False, not 'no'"),
        (dict(progress="no"), "progress must be True or False, not 'no'"),
        (dict(data=5), "data must be a path (str or os.PathLike), not 5"),
        (dict(out_dir=5), "out_dir must be a path (str or os.PathLike), not 5"),
    ],
)
def test_evaluates_own_arguments_of_another_type_raise_naming_them(synth_sequence, tmp_path, arguments, needle):
    # overwrite="no" replaced a folder's results of another configuration: a non-empty string is true
    data, _ = synth_sequence
    call = {"data": data, "out_dir": tmp_path / "out"} | arguments
    with pytest.raises(TypeError, match=re.escape(needle)):
        m3ed_eval.evaluate(call.pop("data"), call.pop("out_dir"), rays=16, **call)
    assert not (tmp_path / "out").exists()
    with pytest.raises(TypeError, match=re.escape("load_run(): folder must be a path")):
        m3ed_eval.load_run(5)


def test_bad_options_raise_naming_the_option_and_write_nothing(synth_sequence, tmp_path, monkeypatch):
    data, _ = synth_sequence
    monkeypatch.chdir(tmp_path)
    with pytest.raises(TypeError, match=r"unknown run option 'rayz' \(did you mean 'rays'\?\)"):
        m3ed_eval.evaluate(data, rayz=64)
    bad = [
        ("deskew", "no"),
        ("rays", True),
        ("rays", "64"),
        ("rays", 0),
        ("resolution", -1.0),
        ("noise", "fog"),
        ("noise", [1, 2]),
        ("poses", 5),
        ("lidar_topic", 3),
        ("level", "pixel"),
        ("save_rays", 2),
        ("export_map", True),
        ("checkpoint_every", 5),
    ]
    for name, value in bad:
        with pytest.raises(OptionError) as raised:
            m3ed_eval.evaluate(data, **{name: value})
        assert raised.value.option == name, (name, value, str(raised.value))
        assert str(raised.value).startswith(f"{name} "), str(raised.value)
    with pytest.raises(OptionError, match="save_rays 2: expected 0 without out_dir"):
        m3ed_eval.evaluate(data, save_rays=2)
    assert list(tmp_path.iterdir()) == []


def test_paths_may_be_pathlib_and_a_run_with_nothing_to_score_writes_nothing(synth_sequence, tmp_path, monkeypatch):
    data, poses = synth_sequence
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError, match=str(data)):
        m3ed_eval.evaluate(Path(data), poses=Path(poses), start=50, rays=16, max_range=15.0)
    assert list(tmp_path.iterdir()) == []


def copy_of(folder: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    return copy


def replace_cell(path: Path, line: int, column: str, text: str) -> None:
    header, rows = csv_rows(path)
    rows[line - 2][header.index(column)] = text
    with open(path, "w", newline="", encoding="utf-8") as fh:
        csv.writer(fh, lineterminator="\n").writerows([header, *rows])


@pytest.mark.parametrize(
    "spoil, named",
    [
        (
            lambda f: replace_cell(f / "summary.csv", 3, "mae", "abc"),
            r"summary.csv: line 3: mae = 'abc': expected a number",
        ),
        (lambda f: replace_cell(f / "summary.csv", 2, "complete", "yes"), r"summary.csv: line 2: complete = 'yes'"),
        (
            lambda f: replace_cell(f / "steps.csv", 5, "t_us", "1.5"),
            r"steps.csv: line 5: t_us = '1.5': expected an integer",
        ),
        (lambda f: f.joinpath("steps.csv").write_text("noise,step\nnone\n"), r"steps.csv: line 2: expected 2 cells"),
        (lambda f: f.joinpath("steps.csv").write_text("a,b\n1,2\n"), r"steps.csv: not a steps.csv .*noise, step"),
        (lambda f: f.joinpath("steps.csv").unlink(), r"steps.csv: cannot read"),
        (lambda f: f.joinpath("config.json").write_text("{"), r"config.json: not a config.json"),
        (lambda f: f.joinpath("config.json").write_text('{"parameters": {"fog": 1}}'), r"config.json: not a config"),
        (lambda f: f.joinpath("config.json").unlink(), r"config.json: cannot read"),
        (lambda f: f.joinpath("summary.csv").unlink(), r"neither summary.csv"),
        (lambda f: f.joinpath("batch_summary.csv").write_text("sequence\n"), r"a batch folder"),
    ],
)
def test_load_run_names_the_bad_file(cli_folder, tmp_path, spoil, named):
    folder = copy_of(cli_folder, tmp_path)
    spoil(folder)
    with pytest.raises(InputError, match=named) as raised:
        m3ed_eval.load_run(folder)
    assert str(folder) in str(raised.value) and "\n" not in str(raised.value)


def test_load_run_of_no_folder(tmp_path):
    with pytest.raises(InputError, match=f"{tmp_path / 'none'}: no such folder"):
        m3ed_eval.load_run(tmp_path / "none")


def test_frames_without_pandas_say_what_to_install(cli_folder, monkeypatch):
    result = m3ed_eval.load_run(cli_folder)
    monkeypatch.setitem(sys.modules, "pandas", None)  # an absent package: its import raises ImportError
    for frame in (result.summary_frame, result.steps_frame):
        with pytest.raises(ImportError, match=r"needs pandas \(pip install pandas\)"):
            frame()


def test_frames_have_the_column_types_as_dtypes(cli_folder):
    """Skipped where pandas is not installed (it is no dependency of the package)."""
    pd = pytest.importorskip("pandas")
    result = m3ed_eval.load_run(cli_folder)
    for file, rows, frame in (
        ("summary.csv", result.summary, result.summary_frame()),
        ("steps.csv", result.steps, result.steps_frame()),
    ):
        header, _ = csv_rows(cli_folder / file)
        assert list(frame.columns) == header and len(frame) == len(rows)
        dtypes = {int: pd.Int64Dtype(), float: "float64", bool: pd.BooleanDtype(), str: pd.StringDtype()}
        for column in header:
            assert frame[column].dtype == dtypes[expected_type(file, column)], (file, column)
            for value, cell in zip([row[column] for row in rows], frame[column]):
                assert (pd.isna(cell) and value is None) or cell == value, (file, column)


def test_import_loads_neither_numba_nor_the_pipeline():
    code = (
        "import sys, m3ed_eval; from m3ed_eval import evaluate, load_run, RunResult; "
        "print('numba' in sys.modules, 'm3ed_eval.pipeline' in sys.modules)"
    )
    done = python_run(["-c", code], timeout=120)
    assert done.returncode == 0 and done.stdout.split() == ["False", "False"], done.stderr
    assert sorted(m3ed_eval.__all__) == ["RunResult", "__version__", "evaluate", "load_run"]


def test_the_example_script_prints_the_cli_numbers_and_writes_nothing(tmp_path):
    """docs/examples/evaluate_sample.py on the committed sample against `run` with the same options."""
    assert (
        exit_code(
            ["-q", "run", str(SAMPLE), "--noise", "none,impulse", "--rays", "256", "--out", str(tmp_path / "cli")]
        )
        == 0
    )
    with open(tmp_path / "cli" / "summary.csv", newline="", encoding="utf-8") as fh:
        expected = {(r["learner"], r["noise"]): f"{float(r['mae']):.4f}" for r in csv.DictReader(fh)}
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    done = python_run([str(REPO / "docs" / "examples" / "evaluate_sample.py")], cwd=cwd, timeout=600)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    head = lines.index("learner" + " " * 5 + "none".rjust(10) + "impulse".rjust(10))
    printed = {}
    for line in lines[head + 1 : head + 5]:
        learner, *values = line.split()
        printed.update({(learner, noise): value for noise, value in zip(("none", "impulse"), values)})
    assert printed == expected
    assert any(line.startswith("last scan of pass 'none' (scan 49)") for line in lines)
    assert list(cwd.iterdir()) == []


def test_a_run_failing_part_way_in_memory_says_so_and_writes_nothing(synth_sequence, tmp_path, monkeypatch):
    from m3ed_eval.errors import RunFailed
    from m3ed_eval.run import NoisePass

    data, _ = synth_sequence
    integrate = NoisePass.integrate

    def integrate_three(self, scan):
        if scan.index == 3:
            raise RuntimeError("disk on fire")
        return integrate(self, scan)

    monkeypatch.setattr(NoisePass, "integrate", integrate_three)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(RunFailed) as raised:
        m3ed_eval.evaluate(data, rays=16, max_range=15.0, stop=6)
    message = str(raised.value)
    assert message.startswith(f"{data}: run stopped part-way (RuntimeError: disk on fire)")
    assert "a run kept in memory keeps nothing of it (give out_dir" in message and "\n" not in message
    assert list(tmp_path.iterdir()) == []
