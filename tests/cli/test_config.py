"""Run options: each section checks its own values once; the CLI and manifests take names, types and help from it."""

import math
import os

import pytest
from cli_helpers import cli

from m3ed_eval.config import (
    GainOptions,
    LearnerOptions,
    MapOptions,
    NoiseOptions,
    OptionError,
    RunConfig,
    SourceOptions,
    option_specs,
)


@pytest.mark.parametrize(
    "section,values,option",
    [
        (GainOptions, dict(rays=0), "rays"), (GainOptions, dict(rays=2.5), "rays"), (GainOptions, dict(beta=0.0), "beta"),
        (GainOptions, dict(beta=math.inf), "beta"), (GainOptions, dict(gain_unit="nats"), "gain_unit"),
        (GainOptions, dict(level="pixel"), "level"), (LearnerOptions, dict(bins=0), "bins"),
        (LearnerOptions, dict(horizon=0), "horizon"), (LearnerOptions, dict(ogd_lr=-1.0), "ogd_lr"),
        (LearnerOptions, dict(learners="apg,oracle"), "learners"), (LearnerOptions, dict(learners=""), "learners"),
        (MapOptions, dict(resolution=0.0), "resolution"), (MapOptions, dict(max_range=math.nan), "max_range"),
        (MapOptions, dict(min_range=60.0), "min_range"), (NoiseOptions, dict(noise="none,salt"), "noise"),
        (NoiseOptions, dict(seed=-1), "seed"), (NoiseOptions, dict(impulse_prob=1.5), "impulse_prob"),
        (NoiseOptions, dict(impulse_low=0.0), "impulse_low"), (NoiseOptions, dict(impulse_high=0.1), "impulse_high"),
        (NoiseOptions, dict(gaussian_frac=-0.1), "gaussian_frac"), (SourceOptions, dict(start=-1), "start"),
        (SourceOptions, dict(stop=0), "stop"), (SourceOptions, dict(step=0), "step"),
        (SourceOptions, dict(min_valid_columns=1.5), "min_valid_columns"),
        (GainOptions, dict(expected="fsmi,rear-side"), "expected"), (GainOptions, dict(expected=""), "expected"),
    ],
)  # fmt: skip
def test_each_section_names_its_bad_value(section, values, option):
    with pytest.raises(OptionError) as info:
        section(**values).checked()
    assert info.value.option == option
    assert info.value.flag_message().startswith("--" + option.replace("_", "-"))


def test_names_are_normalised_and_baseline_always_scored():
    cfg = RunConfig.from_options(noise="impulse, none,impulse", learners="apg").checked()
    assert cfg.noise.noise == ("impulse", "none")
    assert cfg.learners.online == ("baseline", "apg") and cfg.learners.with_hindsight
    assert not RunConfig.from_options(learners="ogd").checked().learners.with_hindsight


def test_expected_formulas_keep_their_order_after_fsmi_which_is_always_scored():
    assert RunConfig().checked().gains.expected == ("fsmi",)
    cfg = RunConfig.from_options(expected="unknown, visible-entropy,unknown").checked()
    assert cfg.gains.expected == ("fsmi", "unknown", "visible-entropy")
    assert RunConfig.from_options(expected=("average-entropy", "fsmi")).checked().gains.expected == (
        "fsmi",
        "average-entropy",
    )


def test_flat_names_round_trip_and_unknown_names_are_refused():
    cfg = RunConfig.from_options(rays=64, resolution=0.1, level="ray", save_rays=2)
    assert (cfg.gains.rays, cfg.map.resolution, cfg.gains.level, cfg.output.save_rays) == (64, 0.1, "ray", 2)
    assert RunConfig.from_options(**cfg.flat()) == cfg
    assert cfg.replace(rays=8).gains.rays == 8 and cfg.replace(rays=8).map.resolution == 0.1
    with pytest.raises(TypeError, match="colour"):
        RunConfig.from_options(colour="red")
    names = [spec.name for spec in option_specs()]
    assert len(names) == len(set(names)) == len(RunConfig().flat())


def test_every_option_is_a_run_flag_and_bag_options_are_shared(capsys):
    code, run_help, _ = cli(["run", "--help"], capsys)
    assert code == 0
    for spec in option_specs():
        assert "--" + spec.name.replace("_", "-") in run_help, spec.name
    for command in ("info", "convert"):
        code, text, _ = cli([command, "--help"], capsys)
        assert code == 0
        for spec in option_specs():
            if spec.bag:
                assert "--" + spec.name.replace("_", "-") in text, (command, spec.name)


def test_the_cli_names_the_flag_of_a_bad_value(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    code, _, err = cli(["run", str(data), "--min-range", "99", "--out", str(tmp_path / "x")], capsys)
    assert (
        code == 2 and err.strip() == "apgame-eval: error: --min-range 99.0: expected 0 <= min range < --max-range 50.0"
    )
    assert not (tmp_path / "x").exists()


def test_docs_options_is_generated_from_the_config():
    from cli_helpers import REPO

    from m3ed_eval.config import options_markdown

    committed = (REPO / "docs" / "options.md").read_text(encoding="utf-8")
    assert committed == options_markdown(), "regenerate: python -m m3ed_eval.config > docs/options.md"
    for spec in option_specs():
        assert "`--" + spec.name.replace("_", "-") in committed


def test_an_unknown_formula_is_one_line_naming_the_flag_and_nothing_is_written(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    code, _, err = cli(["run", str(data), "--expected", "fsmi,rear-side", "--out", str(tmp_path / "x")], capsys)
    assert code == 2 and err.count("\n") == 1
    assert err.startswith("apgame-eval: error: --expected rear-side: expected any of fsmi, visible-entropy"), err
    assert not (tmp_path / "x").exists()


def test_a_parameter_column_and_a_config_key_are_the_options_long_name(synth_sequence, tmp_path, capsys):
    import json
    import re

    from cli_helpers import csv_header, read_csv

    from m3ed_eval.schema import SUMMARY_BASE, SUMMARY_STATS, SUMMARY_TAIL

    _, run_help, _ = cli(["run", "--help"], capsys)
    long_names = {flag[2:].replace("-", "_") for flag in re.findall(r"--[a-z][\w-]*", run_help)}
    data, _ = synth_sequence
    out = tmp_path / "out"
    code, _, err = cli(
        [
            "run",
            str(data),
            "--noise",
            "none",
            "--rays",
            "24",
            "--max-range",
            "12",
            "--start",
            "1",
            "--stop",
            "6",
            "--step",
            "2",
            "--out",
            str(out),
        ],
        capsys,
    )
    assert code == 0, err
    params = csv_header(out / "summary.csv")[len(SUMMARY_BASE) : -len(SUMMARY_TAIL + SUMMARY_STATS)]
    assert len(params) > 10 and set(params) <= long_names
    row = read_csv(out / "summary.csv")[0]
    assert (row["rays"], row["start"], row["stop"], row["step"], row["max_range"]) == ("24", "1", "6", "2", "12.0")
    parameters = json.loads((out / "config.json").read_text())["parameters"]
    assert set(parameters) <= long_names and parameters["rays"] == 24 and parameters["step"] == 2
    assert {int(r["n_rays"]) for r in read_csv(out / "steps.csv")} == {24}  # measured per scan: every ray probed


def test_run_config_toml_takes_manifest_keys_and_the_command_line_wins(synth_sequence, tmp_path, capsys):
    import json
    import shutil

    data, poses = synth_sequence
    folder = tmp_path / "cfg"
    folder.mkdir()
    shutil.copy(poses, folder / "my_poses.h5")
    (folder / "options.toml").write_text(
        'rays = 16\nmax_range = 12\nnoise = ["impulse"]\nseeds = [4]\nposes = "my_poses.h5"\nstop = 3\nlevel = "ray"\n'
    )
    out = tmp_path / "out"
    # --rays 1024 is the default value, given on the command line: it wins over the file's 16
    config = str(folder / "options.toml")
    code, _, err = cli(
        ["run", str(data), "--config", config, "--rays", "1024", "--level", "view", "--out", str(out)], capsys
    )
    assert code == 0, err
    parameters = json.loads((out / "config.json").read_text())["parameters"]
    assert (parameters["rays"], parameters["level"]) == (1024, "view")
    from_file = [parameters[k] for k in ("max_range", "noise", "seed", "stop")]
    assert from_file == [12.0, ["impulse"], 4, 3]
    assert parameters["poses"] == str(folder / "my_poses.h5")  # relative to the file's folder, as in a manifest


def _deep_toml(path):
    path.write_text("rays = " + "[" * 5000 + "]" * 5000 + "\n")


def _too_big(path):
    from m3ed_eval.limits import MAX_OPTIONS_FILE_BYTES

    path.write_text("# " + "x" * MAX_OPTIONS_FILE_BYTES + "\nrays = 8\n")


@pytest.mark.parametrize(
    "name,make,needle",
    [
        ("a.toml", lambda p: p.write_text("rays = 8\ncolour = 'red'\n"), "unknown key 'colour'"),
        ("a.toml", lambda p: p.write_text("rays = 'many'\n"), "rays = 'many': expected an integer"),
        # well typed but out of range: checked with the other options, still named by file and key
        ("a.toml", lambda p: p.write_text("rays = 0\n"), "rays = 0: expected an integer in [1,"),
        ("a.toml", lambda p: p.write_text("max_range = -2.0\n"), "max_range = -2.0: expected"),
        ("a.toml", lambda p: p.write_text("noise = 3\n"), "noise = 3: expected a name"),
        ("a.toml", lambda p: p.write_text("seeds = [1, 2]\n"), "a run takes one seed"),
        ("a.toml", lambda p: p.write_text("seed = 1\nseeds = [2]\n"), "either seed or seeds"),
        ("a.toml", lambda p: p.write_text("[defaults]\nrays = 8\n"), "unknown key 'defaults'"),
        ("a.toml", lambda p: p.write_text("rays = \n"), "not valid TOML"),
        ("a.toml", _deep_toml, "nested too deeply"),
        ("a.toml", _too_big, "too large"),
        ("a.toml", lambda p: p.write_bytes(b"rays = '\xff'\n"), "not UTF-8"),
        ("a.toml", lambda p: p.mkdir(), "not a regular file"),
        ("a.toml", lambda p: os.mkfifo(p), "not a regular file"),
        ("a.toml", lambda p: None, "cannot read"),
        ("config.json", lambda p: p.write_text('{"rays": 8}'), "not a run's config.json"),
        (
            "config.json",
            lambda p: p.write_text('{"parameters": {"rays_per_scan": 8}, "data_path": "x"}'),
            "unknown key 'rays_per_scan' in parameters",
        ),
        (
            "config.json",
            lambda p: p.write_text('{"parameters": {"rays": null}, "data_path": "x"}'),
            "rays = None: expected an integer",
        ),
        ("config.json", lambda p: p.write_text('{"parameters": {}, "data_path": 7}'), "not a run's config.json"),
        ("config.json", lambda p: p.write_text('{"parameters": '), "not valid JSON"),
    ],
)
def test_a_bad_config_file_is_one_line_naming_it_and_nothing_is_written(
    synth_sequence, tmp_path, capsys, name, make, needle
):
    data, _ = synth_sequence
    path = tmp_path / name
    make(path)
    out = tmp_path / "out"
    code, stdout, err = cli(["run", str(data), "--config", str(path), "--out", str(out)], capsys)
    lines = err.splitlines()
    assert code == 2 and stdout == "" and len(lines) == 1, err
    assert lines[0].startswith(f"apgame-eval: error: {path}: ") and needle in lines[0], err
    assert not out.exists()


def test_a_bad_flag_beside_a_config_file_is_named_as_the_flag(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    (tmp_path / "options.toml").write_text("rays = 0\n")
    out = tmp_path / "out"
    code, _, err = cli(
        ["run", str(data), "--config", str(tmp_path / "options.toml"), "--rays", "-3", "--out", str(out)], capsys
    )
    assert code == 2 and err.startswith("apgame-eval: error: --rays -3: expected"), err
    assert not out.exists()


def test_run_config_toml_names_no_data_so_data_is_still_needed(tmp_path, capsys):
    (tmp_path / "options.toml").write_text("rays = 16\n")
    code, out, err = cli(["run", "--config", str(tmp_path / "options.toml")], capsys)
    assert code == 2 and out == "" and len(err.splitlines()) == 1
    assert err.startswith("apgame-eval: error: Missing argument 'DATA' (or --config with a run's config.json)")
