"""The schema module is the one definition of the output columns: what run, batch and plot write, and the docs."""

import pytest
from cli_helpers import REPO, cli, csv_header, exit_code

from m3ed_eval import schema
from m3ed_eval.batch import BATCH_SUMMARY_COLUMNS, SUMMARY_METRICS


@pytest.fixture(scope="module")
def run_dir(synth_sequence, tmp_path_factory):
    data, _ = synth_sequence
    out = tmp_path_factory.mktemp("schema")
    argv = ["-q", "run", str(data), "--rays", "32", "--max-range", "15", "--stop", "3", "--noise", "none",
            "--learners", "apg,ogd", "--out", str(out)]  # fmt: skip
    assert exit_code(argv) == 0
    return out


def test_run_writes_exactly_the_schema_columns(run_dir):
    assert csv_header(run_dir / "steps.csv") == [
        "noise", "step", "scan_index", "t_us", "t_s", "n_points", "n_rays", "expected", "realized",
        "expected_raw_mean", "realized_raw_mean", "estimate_baseline", "estimate_apg", "estimate_ogd",
        "error_baseline", "error_apg", "error_ogd", "regret", "known_voxels", "map_entropy_bits",
    ]  # fmt: skip
    assert csv_header(run_dir / "steps.csv") == schema.steps_columns(["baseline", "apg", "ogd"])
    assert tuple(csv_header(run_dir / "summary.csv")) == schema.SUMMARY_COLUMNS
    assert tuple(csv_header(run_dir / "timing.csv")) == schema.TIMING_COLUMNS
    assert tuple(csv_header(run_dir / "offsets_none.csv")) == schema.OFFSETS_COLUMNS


def test_batch_and_plot_read_schema_columns():
    from m3ed_eval.plots import STEP_COLUMNS

    summary_names = {c.name for c in schema.SUMMARY_BASE}
    assert set(SUMMARY_METRICS) <= summary_names
    assert {"noise", "learner", "level"} <= set(BATCH_SUMMARY_COLUMNS) and "noise" in summary_names
    assert set(STEP_COLUMNS) <= {c.name for c in schema.STEP_BASE}


def test_docs_outputs_is_generated_from_the_schema():
    committed = (REPO / "docs" / "outputs.md").read_text(encoding="utf-8")
    assert committed == schema.outputs_markdown(), "regenerate: python -m m3ed_eval.schema > docs/outputs.md"
    for column in schema.SUMMARY_COLUMNS:
        assert f"`{column}`" in committed


def test_plot_runs_on_what_run_wrote(run_dir, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    code, _, err = cli(["plot", str(run_dir), "--out", str(tmp_path / "f.png")], capsys)
    assert code == 0, err


def _imports(module_file) -> set[str]:
    """Every module a source file imports (top level or inside a function), relative ones as '.name'."""
    import ast

    names = set()
    for node in ast.walk(ast.parse(module_file.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add("." * node.level + (node.module or ""))
    return names


def test_the_metrics_and_the_table_are_maths_and_text_only_and_the_schema_names_no_writer():
    package = REPO / "m3ed_eval"
    # the formulas' names (learner@formula) are text only, shared by all three
    assert _imports(package / "formulas.py") == {"__future__"}
    assert _imports(package / "metrics.py") == {
        "__future__",
        "dataclasses",
        "typing",
        "numpy",
        ".formulas",
        ".statistics",
    }
    assert _imports(package / "statistics.py") == {
        "__future__",
        "dataclasses",
        "math",
        "numpy",
        "scipy.optimize",
    }
    assert _imports(package / "table.py") == {"__future__", "math", ".formulas", ".metrics", ".schema"}
    # the columns know the files' names, never how they are written or read
    assert {name for name in _imports(package / "schema.py") if name.startswith(".")} == {
        ".config",
        ".formulas",
        ".metrics",
        ".outputs.files",
        ".statistics",
    }
