"""Tests of `apgame-eval compare`: CSV cells recomputed from the folders' own summary files, LaTeX structure, errors.

The runs and the batch come from the session fixture `result_folders` (tiny synthetic drives).
"""

from __future__ import annotations

import csv
import math
import os
import re
import shutil

import pytest
from cli_helpers import CSV_REL, cells_tolerance, cli, read_csv

from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.schema import DISPLAY_NAMES


def _expected_cells(summary_rows, dataset_column, value_column):
    """{(dataset, noise, learner): (value, reduction %)} straight from a summary file's rows."""
    values = {(r[dataset_column], r["noise"], r["learner"]): float(r[value_column]) for r in summary_rows}
    return {key: (v, 100.0 * (1.0 - v / values[(key[0], key[1], "baseline")])) for key, v in values.items()}


def test_two_runs_and_a_batch_give_the_summaries_cells(result_folders, tmp_path, capsys):
    run_a, run_b, batch = result_folders["run_a"], result_folders["run_b"], result_folders["batch"]
    target = tmp_path / "cmp.csv"
    code, out, _ = cli(["compare", str(run_a), str(run_b), str(batch), "--csv", str(target)], capsys)
    assert code == 0 and str(target) in out

    expected = {
        "run_a": _expected_cells(read_csv(run_a / "summary.csv"), "dataset", "mae"),
        "run_b": _expected_cells(read_csv(run_b / "summary.csv"), "dataset", "mae"),
        "batch": _expected_cells(read_csv(batch / "batch_summary.csv"), "sequence", "mae_mean"),
    }
    rows = read_csv(target)
    assert list(rows[0]) == ["dataset", "noise", "learner", "run_a", "run_a_reduction_pct", "run_b",
                             "run_b_reduction_pct", "batch", "batch_std", "batch_reduction_pct"]  # fmt: skip
    # the batch's std over seeds is batch_summary's own mae_std
    stds = {(r["sequence"], r["noise"], r["learner"]): r["mae_std"] for r in read_csv(batch / "batch_summary.csv")}
    for row in rows:
        key = (row["dataset"], row["noise"], row["learner"])
        assert (row["batch_std"] == "") == (key not in stds or stds[key] == "")
        if row["batch_std"]:
            assert float(row["batch_std"]) == float(stds[key]) > 0
    all_keys = set().union(*expected.values())
    assert {(r["dataset"], r["noise"], r["learner"]) for r in rows} == all_keys and len(rows) == len(all_keys)
    # the runs hold noise none and impulse with baseline, apg, ogd, hindsight; the batch none only
    assert len(all_keys) == 8 and len(expected["batch"]) == 4
    for row in rows:
        key = (row["dataset"], row["noise"], row["learner"])
        for label, cells in expected.items():
            if key not in cells:
                assert row[label] == "" and row[f"{label}_reduction_pct"] == ""
                continue
            value, reduction = cells[key]
            assert float(row[label]) == value
            assert float(row[f"{label}_reduction_pct"]) == pytest.approx(reduction, rel=CSV_REL, abs=1e-12)
    # a run's own reduction_pct column says the same as the recomputed reduction
    # (compare's from the rounded mae cells: 100 v/b moves by up to 100 v/b 2 CSV_REL, then both are rounded)
    for r in read_csv(run_a / "summary.csv"):
        row = next(x for x in rows if (x["noise"], x["learner"]) == (r["noise"], r["learner"]))
        ours, theirs = float(row["run_a_reduction_pct"]), float(r["reduction_pct"])
        ratio = 1.0 - ours / 100.0
        assert ours == pytest.approx(theirs, rel=0, abs=200.0 * ratio * CSV_REL + cells_tolerance(ours, theirs) + 1e-12)


def test_latex_is_a_booktabs_tabular_with_one_row_per_key(result_folders, tmp_path, capsys):
    target = tmp_path / "cmp.tex"
    code, _, _ = cli(["compare", str(result_folders["run_a"]), str(result_folders["batch"]), "--latex", str(target),
                      "--metric", "mae_view"], capsys)  # fmt: skip
    assert code == 0
    text = target.read_text()
    lines = text.strip().splitlines()
    assert lines[0] == r"\begin{tabular}{lll" + "rr" * 2 + "}" and lines[-1] == r"\end{tabular}"
    rules = [i for i, line in enumerate(lines) if line in (r"\toprule", r"\midrule", r"\bottomrule")]
    assert [lines[i] for i in rules] == [r"\toprule", r"\midrule", r"\bottomrule"]
    body = lines[rules[1] + 1 : rules[2]]
    keys = {(r["dataset"], r["noise"], r["learner"]) for r in read_csv(result_folders["run_a"] / "summary.csv")}
    assert len(body) == len(keys) == 8
    for line in lines[rules[0] + 1 : rules[2]]:
        if line.startswith(r"\cmidrule") or line == r"\midrule":
            continue
        assert line.endswith(r" \\")
        # 3 key columns + 2 per folder, & not escaped as \&
        assert len(re.split(r"(?<!\\)&", line[:-3])) in (3 + 2 * 2, 3 + 2)  # header with \multicolumn spans 2
    assert "run\\_a" in text and "mae\\_view" in text  # underscores escaped
    assert text.count("{") == text.count("}")


def test_text_by_default_and_bad_folders_exit_2(result_folders, tmp_path, capsys):
    code, out, _ = cli(["compare", str(result_folders["run_a"]), str(result_folders["run_b"])], capsys)
    assert code == 0 and "run_a" in out and "run_b" in out and "Ours (apg)" in out

    code, _, err = cli(["compare", str(tmp_path / "absent")], capsys)
    assert code == 2 and "absent" in err and len(err.strip().splitlines()) == 1
    (tmp_path / "empty").mkdir()
    code, _, err = cli(["compare", str(tmp_path / "empty")], capsys)
    assert code == 2 and "summary.csv" in err
    code, _, err = cli(["compare", str(result_folders["batch"]), "--metric", "clipped_pct"], capsys)
    assert code == 2 and "batch_summary.csv" in err and "clipped_pct" in err


def test_same_folder_names_get_longer_labels(tmp_path):
    from m3ed_eval.compare import folder_labels

    assert folder_labels([tmp_path / "a" / "seed0", tmp_path / "b" / "seed0"]) == ["a/seed0", "b/seed0"]
    assert folder_labels([tmp_path / "x", tmp_path / "y"]) == ["x", "y"]


# ---------------------------------------------------------------- which rows line up, which parameters differ


def test_a_renamed_batch_sequence_lines_up_with_a_run_of_the_same_file(result_folders, make_batch, tmp_path, capsys):
    run_a, data = result_folders["run_a"], result_folders["data"]
    renamed = make_batch(tmp_path / "renamed.toml", data, tmp_path / "batch_renamed", name="renamed")
    target = tmp_path / "cmp.csv"
    code, _, err = cli(["compare", str(run_a), str(renamed), "--csv", str(target)], capsys)
    assert code == 0
    rows = read_csv(target)
    run_rows = {(r["noise"], r["learner"]): r for r in read_csv(run_a / "summary.csv")}
    batch_rows = {(r["noise"], r["learner"]): r for r in read_csv(renamed / "batch_summary.csv")}
    assert {r["sequence"] for r in batch_rows.values()} == {"renamed"}
    # one row per (noise, learner) of the run: the batch's none rows sit beside the run's, under the run's name
    assert len(rows) == len(run_rows) and {r["dataset"] for r in rows} == {"tiny"}
    for row in rows:
        key = (row["noise"], row["learner"])
        assert float(row[run_a.name]) == float(run_rows[key]["mae"])
        if key in batch_rows:
            assert float(row[renamed.name]) == float(batch_rows[key]["mae_mean"])
        else:
            assert row[renamed.name] == "" and key[0] == "impulse"
    assert "'renamed'" in err and "tiny_data.h5" in err and "warning" not in err  # same parameters: no warning


def test_another_file_of_the_same_name_is_not_lined_up(result_folders, tmp_path, capsys):
    from m3ed_eval.config import RunConfig
    from m3ed_eval.pipeline import run_evaluation

    other, _ = synthesize(tmp_path / "tiny", scans=6, mode="512x10", beams=16, seed=7)  # another drive, same name
    config = RunConfig.from_options(
        noise=("none", "impulse"), rays=32, max_range=20.0, learners=("baseline", "apg", "ogd")
    )
    run_c = run_evaluation(other, config, tmp_path / "run_c", quiet=True).out_dir
    target = tmp_path / "cmp.csv"
    code, _, _ = cli(["compare", str(result_folders["run_a"]), str(run_c), "--csv", str(target)], capsys)
    assert code == 0
    rows = read_csv(target)
    assert len(rows) == 2 * 8  # 8 rows of each run, none beside the other's
    assert all((r["run_a"] == "") != (r["run_c"] == "") for r in rows)


def test_runs_that_differ_in_level_unit_or_rays_are_named(result_folders, tmp_path, capsys):
    from m3ed_eval.config import RunConfig
    from m3ed_eval.pipeline import run_evaluation

    run_a, run_b, data = result_folders["run_a"], result_folders["run_b"], result_folders["data"]
    code, _, err = cli(["compare", str(run_a), str(run_b)], capsys)
    assert code == 0
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert warnings == ["apgame-eval: warning: the folders differ in rays on tiny: run_a 32, run_b 48"]

    config = RunConfig.from_options(noise=("none",), rays=32, max_range=20.0, learners=("baseline", "apg", "ogd"),
                                    level="ray", gain_unit="bits-per-voxel")  # fmt: skip
    ray = run_evaluation(data, config, tmp_path / "ray", quiet=True).out_dir
    capsys.readouterr()  # the run's own warnings
    code, _, err = cli(["compare", str(run_a), str(ray)], capsys)
    assert code == 0
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings) == 2, err
    assert "level (view in run_a; ray in ray)" in warnings[0]
    assert "gain_unit (bits-per-ray in run_a; bits-per-voxel in ray)" in warnings[1]

    # a batch of the same parameters as run_a: nothing to warn about; a run's own seed is not a difference
    code, _, err = cli(["compare", str(run_a), str(result_folders["batch"])], capsys)
    assert code == 0 and "warning" not in err


# ---------------------------------------------------------------- metrics


def test_reduction_only_for_error_metrics(result_folders, tmp_path, capsys):
    run_a, batch = result_folders["run_a"], result_folders["batch"]
    target, latex = tmp_path / "regret.csv", tmp_path / "regret.tex"
    code, _, _ = cli(["compare", str(run_a), str(batch), "--metric", "regret", "--csv", str(target),
                      "--latex", str(latex)], capsys)  # fmt: skip
    assert code == 0
    rows = read_csv(target)
    assert list(rows[0]) == ["dataset", "noise", "learner", "run_a", "batch", "batch_std"]
    regrets = {(r["noise"], r["learner"]): r["regret"] for r in read_csv(run_a / "summary.csv")}
    for row in rows:
        assert row["run_a"] == regrets[(row["noise"], row["learner"])]
    assert "Red." not in latex.read_text() and latex.read_text().startswith(r"\begin{tabular}{lllrr}")
    code, out, _ = cli(["compare", str(run_a), "--metric", "regret"], capsys)
    assert code == 0 and "red. %" not in out and "reduction" not in out
    code, out, _ = cli(["compare", str(run_a), "--metric", "mae_view"], capsys)
    assert code == 0 and "red. %" in out


@pytest.mark.parametrize("metric", ["skip_reasons", "level", "complete", "gain_unit", "learner"])
def test_text_columns_are_refused_as_metric(result_folders, metric, capsys):
    code, out, err = cli(["compare", str(result_folders["run_a"]), "--metric", metric], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and f"--metric {metric}: a text column" in err and "mae" in err


def test_batch_cells_carry_std_over_seeds(result_folders, capsys):
    batch = result_folders["batch"]
    code, out, _ = cli(["compare", str(batch)], capsys)
    assert code == 0
    for row in read_csv(batch / "batch_summary.csv"):
        cell = f"{float(row['mae_mean']):.4f} ± {float(row['mae_std']):.4f}"
        line = next(x for x in out.splitlines() if x.startswith("tiny") and f" {row['noise']} " in x
                    and x.split(None, 2)[2].startswith(DISPLAY_NAMES[row["learner"]]))  # fmt: skip
        assert cell in line


# ---------------------------------------------------------------- hostile summaries


def _summary_folder(root, name, rows, columns=("dataset", "noise", "learner", "mae")):
    folder = root / name
    folder.mkdir(parents=True)
    with open(folder / "summary.csv", "w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        writer.writerows(rows)
    return folder


def test_csv_cells_that_are_formulas_are_quoted_and_numbers_stay(tmp_path, capsys):
    formula = "=cmd|' /C calc'!A0"
    folder = _summary_folder(tmp_path, "=HYPERLINK(x)", [
        (formula, "+noise", "baseline", "0.5"), (formula, "+noise", "@learner", "-0.25"),
        ("\tTAB", "-x", "baseline", "0"), ("\tTAB", "-x", "apg", "0.1"),
    ])  # fmt: skip
    target = tmp_path / "cmp.csv"
    code, _, _ = cli(["compare", str(folder), "--csv", str(target)], capsys)
    assert code == 0
    with open(target, newline="", encoding="utf-8") as fh:
        header, *cells = list(csv.reader(fh))
    assert header == ["dataset", "noise", "learner", "'=HYPERLINK(x)", "'=HYPERLINK(x)_reduction_pct"]
    assert cells[0][:3] == ["'" + formula, "'+noise", "baseline"] and cells[0][3] == "0.5"
    assert cells[1][2:] == ["'@learner", "-0.25", "150.0"]  # a negative number stays a number
    assert cells[2][:2] == ["'\tTAB", "'-x"]
    # baseline 0: the reduction is undefined, blank as in every CSV of the tool
    assert cells[3][3:] == ["0.1", ""]
    for row in cells:
        for cell in row:
            assert not cell.startswith(("=", "+", "@", "\t", "\r")) and not (
                cell.startswith("-") and cell[1:2].isalpha()
            )


def test_a_formulas_learners_are_reduced_against_the_baseline_of_the_same_formula(tmp_path, capsys):
    maes = {"baseline": "0.5", "apg": "0.4", "baseline@unknown": "0.8", "apg@unknown": "0.2", "apg@other": "0.25"}
    # apg@other: `other` is no formula, so a learner of its own, reduced against baseline
    folder = _summary_folder(tmp_path, "formulas", [("seq", "none", name, mae) for name, mae in maes.items()])
    target = tmp_path / "cmp.csv"
    code, _, _ = cli(["compare", str(folder), "--csv", str(target)], capsys)
    assert code == 0
    reductions = {row["learner"]: row["formulas_reduction_pct"] for row in read_csv(target)}
    expected = {"baseline": "0.0", "apg": "20.0", "baseline@unknown": "0.0", "apg@unknown": "75.0", "apg@other": "50.0"}
    assert reductions == expected
    code, out, _ = cli(["compare", str(folder)], capsys)
    assert code == 0 and "Ours (apg)@unknown" in out and "Ours (apg)@other" not in out


def test_latex_writes_undefined_cells_as_dashes_and_escapes_control_characters(tmp_path, capsys):
    folder = _summary_folder(tmp_path, "esc", [
        ("seq\x1b[31m", "none", "baseline", "0"), ("seq\x1b[31m", "none", "apg", "0.2"),
        ("seq\x1b[31m", "none", "ogd", ""),
    ])  # fmt: skip
    target = tmp_path / "cmp.tex"
    code, _, _ = cli(["compare", str(folder), "--latex", str(target)], capsys)
    assert code == 0
    text = target.read_text()
    assert "\x1b" not in text and "nan" not in text and "inf" not in text
    body = text.split("\\midrule\n")[1].split("\\bottomrule")[0].splitlines()
    assert body[1].split(" & ")[3:] == ["0.2000", r"-- \\"]  # reduction vs a baseline of 0: undefined
    assert body[2].split(" & ")[3:] == ["--", r"-- \\"]
    assert body[0].startswith(r"seq\textbackslash{}x1b[31m & ")


def test_latex_writes_the_interval_after_the_mean_of_a_run_and_a_batch(result_folders, tmp_path, capsys):
    run, batch = result_folders["run_a"], result_folders["batch"]
    columns = ("dataset", "noise", "learner", "mae", "mae_ci_low", "mae_ci_high")
    folder = _summary_folder(tmp_path, "ci", [
        ("s", "none", "baseline", "0.115", "0.101", "0.129"), ("s", "none", "apg", "0.05", "", "0.07"),
    ], columns)  # fmt: skip
    target = tmp_path / "cmp.tex"
    code, _, _ = cli(["compare", str(folder), "--latex", str(target)], capsys)
    assert code == 0
    body = target.read_text().split("\\midrule\n")[1].split("\\bottomrule")[0].splitlines()
    assert body[0].split(" & ")[3] == "0.1150 [0.1010, 0.1290]"
    assert body[1].split(" & ")[3] == "0.0500"  # one end blank: no interval
    # a real run's and batch's cells: the interval columns of their own summaries
    code, _, _ = cli(["compare", str(run), str(batch), "--latex", str(target)], capsys)
    assert code == 0
    text = target.read_text()
    for row in read_csv(run / "summary.csv"):
        if row["mae_ci_low"]:
            assert f"{float(row['mae']):.4f} [{float(row['mae_ci_low']):.4f}, {float(row['mae_ci_high']):.4f}]" in text
    # the batch's seeds have 6 scans, under one block: its pooled intervals are blank, its cells mean ± std alone
    assert all(row["mae_ci_low"] == "" for row in read_csv(batch / "batch_summary.csv"))
    body = text.split("\\midrule\n")[1].split("\\bottomrule")[0].splitlines()
    batch_cells = [line.split(" & ")[5] for line in body]
    assert all("$\\pm$" in cell and "[" not in cell for cell in batch_cells if cell != "--")


def test_infinite_cells_are_bad_input(tmp_path, capsys):
    folder = _summary_folder(tmp_path, "inf", [("s", "none", "baseline", "inf"), ("s", "none", "apg", "inf")])
    code, _, err = cli(["compare", str(folder)], capsys)
    assert code == 2 and err.count("\n") == 1 and "summary.csv: line 2: mae = 'inf': expected a finite number" in err


def test_control_characters_reach_the_terminal_escaped(tmp_path, capsys):
    folder = _summary_folder(tmp_path, "dir\x1b]0;title\x07", [
        ("seq\x1b[2J", "none\r", "baseline", "0.5", "true"), ("seq\x1b[2J", "none\r", "apg\x9b", "0.25", "false"),
    ], columns=("dataset", "noise", "learner", "mae", "complete"))  # fmt: skip
    target = tmp_path / "out\x1b[1m.csv"
    code, out, err = cli(["compare", str(folder)], capsys)
    assert code == 0
    code2, out2, err2 = cli(["compare", str(folder), "--csv", str(target)], capsys)
    assert code2 == 0
    for stream in (out, err, out2, err2):
        assert not any(ch in stream for ch in "\x1b\x07\x9b\r")
    assert r"seq\x1b[2J" in out and r"apg\x9b" in out and r"dir\x1b]0;title\x07" in out
    assert r"dir\x1b]0;title\x07" in err  # the note on the cut-short run names the folder, escaped
    assert r"out\x1b[1m.csv" in out2


@pytest.mark.parametrize("row", [("s", "none"), ("s", "none", "apg", "0.5", "extra")])
def test_a_row_of_another_length_than_the_header_is_bad_input(tmp_path, capsys, row):
    # a cut or edited file: its missing cells are not blanks, and its extra ones belong to no column
    folder = _summary_folder(tmp_path, "cut", [("s", "none", "baseline", "0.5"), row])
    code, out, err = cli(["compare", str(folder)], capsys)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert f"{folder / 'summary.csv'}: line 3: expected 4 cells, as the header has" in err


def test_duplicate_rows_are_bad_input(tmp_path, capsys):
    folder = _summary_folder(tmp_path, "dup", [("s", "none", "baseline", "0.5"), ("s", "none", "baseline", "0.4")])
    code, _, err = cli(["compare", str(folder)], capsys)
    assert code == 2 and "line 3: a second row for s, none, baseline" in err and err.count("\n") == 1


def test_oversized_summary_is_refused_before_it_is_read(tmp_path, capsys):
    from m3ed_eval.limits import MAX_COMPARE_CSV_BYTES

    folder = _summary_folder(tmp_path, "big", [("s", "none", "baseline", "0.5")])
    with open(folder / "summary.csv", "r+b") as fh:
        fh.truncate(MAX_COMPARE_CSV_BYTES + 1)  # sparse: nothing is written to disk
    code, _, err = cli(["compare", str(folder)], capsys)
    assert code == 2 and str(folder / "summary.csv") in err and str(MAX_COMPARE_CSV_BYTES) in err


def test_a_config_json_fifo_or_folder_does_not_hang_compare(result_folders, tmp_path, capsys):
    fifo_run, folder_run = tmp_path / "fifo", tmp_path / "folder"
    for run in (fifo_run, folder_run):
        run.mkdir()
        shutil.copy(result_folders["run_a"] / "summary.csv", run / "summary.csv")
    os.mkfifo(fifo_run / "config.json")
    (folder_run / "config.json").mkdir()
    code, out, err = cli(["compare", str(fifo_run), str(folder_run)], capsys)
    assert code == 0 and "Baseline" in out
    assert f"{fifo_run}: no readable config.json" in err and f"{folder_run}: no readable config.json" in err


def test_compare_is_linear_in_rows_400k_rows(tmp_path):
    """Two folders of 200,000 rows (the quadratic version took 32 s for 40,000 and never ended for 400,000:
    it searched a list for every row); every cell checked against its closed form."""
    from m3ed_eval.compare import compare
    from m3ed_eval.outputs.read import FolderResults

    n_datasets, learners = 50_000, ("baseline", "apg", "ogd", "hindsight")
    folders = []
    for index, name in enumerate(("a", "b")):
        (tmp_path / name).mkdir()
        rows = [{"dataset": f"d{d}", "noise": "none", "learner": lr, "mae": f"{(d % 97 + j + 1 + index) / 128}"}
                for d in range(n_datasets) for j, lr in enumerate(learners)]  # fmt: skip
        folders.append(FolderResults(tmp_path / name, "run", tmp_path / name / "summary.csv",
                                     ["dataset", "noise", "learner", "mae"], rows, True))  # fmt: skip
    rows = compare(folders, "mae").csv_rows()
    assert len(rows) == n_datasets * len(learners)
    for i, row in enumerate(rows):
        d, j = divmod(i, len(learners))
        assert (row["dataset"], row["learner"]) == (f"d{d}", learners[j])
        for index, label in enumerate(("a", "b")):
            value, base = (d % 97 + j + 1 + index) / 128, (d % 97 + 1 + index) / 128
            assert row[label] == value
            assert math.isclose(row[f"{label}_reduction_pct"], 100 * (1 - value / base), rel_tol=1e-12, abs_tol=1e-12)


def test_choice_regret_compares_the_picks_and_the_random_one(tmp_path, capsys):
    data, _ = synthesize(tmp_path / "tiny", scans=5, mode="512x10", beams=16, seed=4)
    run = tmp_path / "run"
    flags = ["--rays", "16", "--max-range", "15", "--noise", "none", "--candidates", "2"]
    assert cli(["run", str(data), *flags, "--out", str(run)], capsys)[0] == 0
    target = tmp_path / "choice.csv"
    code, out, err = cli(["compare", str(run), "--metric", "choice_regret"], capsys)
    assert code == 0, err
    assert "red. %" not in out and "Random pick" in out
    assert cli(["compare", str(run), "--metric", "choice_regret", "--csv", str(target)], capsys)[0] == 0
    expected = {r["learner"]: r["choice_regret"] for r in read_csv(run / "summary.csv")}
    got = {r["learner"]: r["run"] for r in read_csv(target)}
    assert got == expected and expected["random"] != "" and expected["hindsight"] == ""


@pytest.mark.parametrize("target", ["run_a/summary.csv", "run_a/config.json", "batch/batch_summary.csv", "job"])
@pytest.mark.parametrize("flag", ["--csv", "--latex"])
def test_a_table_never_replaces_a_results_file_of_a_compared_folder(result_folders, capsys, target, flag):
    # a typo away: `compare r --csv r/summary.csv` replaced the run's summary with the table
    run, batch = result_folders["run_a"], result_folders["batch"]
    if target == "job":
        path = next(batch.rglob("steps.csv"))
    else:
        path = run.parent / target
    before = path.read_bytes()
    code, out, err = cli(["compare", str(run), str(batch), flag, str(path)], capsys)
    assert code == 2 and out == "" and err.count("\n") == 1, err
    assert f"{flag} {path}: a results file of" in err
    assert path.read_bytes() == before
    # beside them, under another name, is fine
    code, _, err = cli(["compare", str(run), flag, str(run / "comparison.txt")], capsys)
    assert code == 0, err


def test_a_metric_one_folder_lacks_leaves_its_cells_blank_with_a_note(result_folders, capsys, tmp_path):
    # a batch has no clipped_pct_mean: the run is still compared, the batch's cells are blank
    run, batch = result_folders["run_a"], result_folders["batch"]
    target = tmp_path / "t.csv"
    code, _, err = cli(["compare", str(run), str(batch), "--metric", "clipped_pct", "--csv", str(target)], capsys)
    assert code == 0, err
    assert f"{batch / 'batch_summary.csv'}: no column clipped_pct_mean; its clipped_pct cells are blank" in err
    rows = read_csv(target)
    run_column, batch_column = "run_a", "batch"  # clipped_pct is no error: no reduction columns
    summary = {(r["noise"], r["learner"]): r["clipped_pct"] for r in read_csv(run / "summary.csv")}
    assert all(r[batch_column] == "" for r in rows)
    assert sorted(float(r[run_column]) for r in rows if r[run_column]) == sorted(
        float(v) for v in summary.values() if v
    )


def test_candidates_count_only_for_the_choice_columns():
    from types import SimpleNamespace

    from m3ed_eval.compare import parameter_warnings

    origins = [{"d": SimpleNamespace(parameters={"candidates": h, "rays": 8})} for h in (0, 2)]
    keys_of = [{"d": ("file",)}, {"d": ("file",)}]
    assert parameter_warnings(["a", "b"], origins, keys_of, {("file",): "d"}, "mae") == []
    (line,) = parameter_warnings(["a", "b"], origins, keys_of, {("file",): "d"}, "choice_regret")
    assert line == "the folders differ in candidates on d: a 0, b 2"


def test_a_learner_only_a_later_folder_has_sits_with_its_data_and_noise(tmp_path, capsys):
    a = _summary_folder(tmp_path, "a", [("s", "none", "baseline", "0.5"), ("s", "none", "apg", "0.2"),
                                        ("s", "impulse", "baseline", "0.6"), ("s", "impulse", "apg", "0.3")])  # fmt: skip
    b = _summary_folder(tmp_path, "b", [("s", "none", "baseline", "0.5"), ("s", "none", "apg-median", "0.1"),
                                        ("s", "impulse", "baseline", "0.6"), ("s", "impulse", "apg-median", "0.2")])  # fmt: skip
    target = tmp_path / "t.csv"
    code, _, err = cli(["compare", str(a), str(b), "--csv", str(target)], capsys)
    assert code == 0, err
    rows = [(r["noise"], r["learner"]) for r in read_csv(target)]
    assert rows == [("none", "baseline"), ("none", "apg"), ("none", "apg-median"),
                    ("impulse", "baseline"), ("impulse", "apg"), ("impulse", "apg-median")]  # fmt: skip
