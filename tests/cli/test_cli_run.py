"""`apgame-eval run` end to end on a synthetic drive: outputs, determinism, the table, exit codes."""

import json
import os
import subprocess
import sys

import pytest
from cli_helpers import REPO, csv_header, exit_code, fail_pass_at, read_csv

import m3ed_eval
from m3ed_eval.errors import InputError
from m3ed_eval.schema import steps_columns

FAST = ["--rays", "256", "--max-range", "30"]
SUMMARY_HEAD = [
    "dataset",
    "noise",
    "learner",
    "level",
    "steps",
    "items",
    "mae",
    "mae_view",
    "reduction_pct",
    "regret",
    "clipped_pct",
    "negative_pct",
    "skipped_scans",
    "skip_reasons",
    "out_of_range_points",
    "complete",
]


_main = exit_code
_read = read_csv


@pytest.fixture(scope="module")
def two_runs(synth_sequence, tmp_path_factory):
    data, _ = synth_sequence
    outs = []
    for k in range(2):
        out = tmp_path_factory.mktemp(f"run{k}")
        assert _main(["-q", "run", str(data), *FAST, "--out", str(out)]) == 0
        outs.append(out)
    return data, outs


def test_run_writes_the_documented_files_and_columns(two_runs):
    data, (out, _) = two_runs
    assert {"steps.csv", "summary.csv", "timing.csv", "config.json"} <= {p.name for p in out.iterdir()}
    header = csv_header(out / "steps.csv")
    assert header == steps_columns(["baseline", "apg", "ogd"])
    steps = _read(out / "steps.csv")
    assert len(steps) == 3 * 20
    for noise in ("none", "gaussian", "impulse"):
        mine = [r for r in steps if r["noise"] == noise]
        assert [int(r["step"]) for r in mine] == list(range(20))
        assert [int(r["scan_index"]) for r in mine] == list(range(20))
        assert all(int(r["n_rays"]) == 256 and int(r["n_points"]) > 0 for r in mine)
    head = csv_header(out / "summary.csv")
    assert head[: len(SUMMARY_HEAD)] == SUMMARY_HEAD and "rays" in head and "seed" in head
    summary = _read(out / "summary.csv")
    keys = [(r["noise"], r["learner"]) for r in summary]
    assert len(keys) == len(set(keys)) == 12
    assert {k[1] for k in keys} == {"baseline", "apg", "ogd", "hindsight"}
    assert all(r["complete"] == "true" and r["dataset"] == "town" and r["items"] == "20" for r in summary)
    assert all(r["level"] == "view" and r["mae"] == r["mae_view"] for r in summary if r["learner"] != "hindsight")
    config = json.loads((out / "config.json").read_text())
    assert config["version"] == m3ed_eval.__version__
    assert config["parameters"]["rays"] == 256 and config["parameters"]["max_range"] == 30.0
    assert config["parameters"]["level"] == "view"
    files = {os.path.basename(f["path"]): f for f in config["input_files"]}
    assert files[os.path.basename(data)]["size_bytes"] == os.path.getsize(data)
    assert len(files[os.path.basename(data)]["metadata_sha256"]) == 64
    timing = _read(out / "timing.csv")
    assert sum(r["kind"] == "pass" for r in timing) == 3 and sum(r["kind"] == "step" for r in timing) == 60


def test_hindsight_bounds_apg_and_regret_is_the_loss_difference(two_runs):
    _, (out, _) = two_runs
    summary = {(r["noise"], r["learner"]): r for r in _read(out / "summary.csv")}
    for noise in ("none", "gaussian", "impulse"):
        apg, base, best = (summary[(noise, n)] for n in ("apg", "baseline", "hindsight"))
        # hindsight is the best fixed offset table: baseline (offset 0) cannot do better
        assert float(best["mae"]) <= float(base["mae"])
        assert float(apg["regret"]) == pytest.approx(
            (float(apg["mae"]) - float(best["mae"])) * int(apg["items"]), rel=1e-6, abs=1e-12
        )


def test_sample_at_defaults_apg_halves_baseline_error_under_every_noise(tmp_path):
    # the paper's setup (view level, beta 1, 100 bins, 1024 rays) on the committed sample
    from cli_helpers import SAMPLE as data

    assert _main(["-q", "run", str(data), "--out", str(tmp_path / "view")]) == 0
    summary = {(r["noise"], r["learner"]): r for r in _read(tmp_path / "view" / "summary.csv")}
    for noise in ("none", "gaussian", "impulse"):
        base, apg = float(summary[(noise, "baseline")]["mae"]), float(summary[(noise, "apg")]["mae"])
        assert apg <= 0.5 * base, (noise, apg, base)
        assert summary[(noise, "apg")]["level"] == "view" and summary[(noise, "apg")]["items"] == "50"
    assert _main(["-q", "run", str(data), "--level", "ray", "--noise", "none", "--stop", "5",
                  "--out", str(tmp_path / "ray")]) == 0  # fmt: skip
    rows = _read(tmp_path / "ray" / "summary.csv")
    assert {r["level"] for r in rows} == {"ray"} and {r["items"] for r in rows} == {str(5 * 1024)}


@pytest.mark.parametrize("level", ["view", "ray"])
def test_same_inputs_and_seed_give_byte_identical_files_at_both_levels(synth_sequence, tmp_path, level):
    data, _ = synth_sequence
    outs = [tmp_path / f"{level}{k}" for k in range(2)]
    for out in outs:
        assert _main(["-q", "run", str(data), "--rays", "64", "--max-range", "20", "--stop", "6", "--level", level,
                      "--horizon", "2", "--out", str(out)]) == 0  # fmt: skip
    for name in ("steps.csv", "summary.csv"):
        assert (outs[0] / name).read_bytes() == (outs[1] / name).read_bytes()


def test_second_run_is_byte_identical(two_runs):
    _, (a, b) = two_runs
    for name in ("steps.csv", "summary.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes()


def test_the_printed_table(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    assert (
        _main(["-q", "run", str(data), "--rays", "64", "--max-range", "20", "--stop", "4", "--out", str(tmp_path)]) == 0
    )
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == "Mean estimation error per view (view gain = mean of 64 clipped ray gains, bits-per-ray, β = 1)"
    assert lines[1].split() == ["none", "gaussian", "impulse"]
    # each line of means has the line of their intervals under it: 4 scans, under one block, so blank (-)
    labels = [ln.split("  ")[0] for ln in lines[2:12:2]]
    assert labels == ["Baseline", "Ours (apg)", "OGD", "Hindsight (best fixed)", "Reduction, Ours vs Baseline (%)"]
    assert all(ln.split() == ["-", "-", "-"] for ln in lines[3:12:2])
    summary = {(r["noise"], r["learner"]): r for r in _read(tmp_path / "summary.csv")}
    printed = [float(v) for v in lines[2].split()[1:]]
    assert printed == [round(float(summary[(n, "baseline")]["mae"]), 4) for n in ("none", "gaussian", "impulse")]


def test_default_out_is_out_slash_dataset_name(synth_sequence, tmp_path, monkeypatch):
    data, _ = synth_sequence
    monkeypatch.chdir(tmp_path)
    assert _main(["-q", "run", str(data), "--noise", "none", "--rays", "16", "--stop", "2"]) == 0
    assert len(_read(tmp_path / "out" / "town" / "summary.csv")) == 4


@pytest.mark.parametrize(
    "args,needle",
    [
        (["--noise", "none,salt"], "--noise"),
        (["--learners", "apg,oracle"], "--learners"),
        (["--rays", "0"], "--rays"),
        (["--bins", "0"], "--bins"),
        (["--beta", "0"], "--beta"),
        (["--beta", "-0.5"], "--beta"),
        (["--max-map-gb", "0.001"], "--max-map-gb"),
        # its bytes would not fit an integer: a budget this size is a typo, not a machine
        (["--max-map-gb", "1e300"], "--max-map-gb"),
    ],
)
def test_bad_options_one_line_exit_2_nothing_written(synth_sequence, tmp_path, capsys, args, needle):
    data, _ = synth_sequence
    out = tmp_path / "out"
    assert _main(["-q", "run", str(data), *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and needle in err and "Traceback" not in err
    assert not out.exists()


def test_unwritable_out_one_line_exit_2(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert _main(["-q", "run", str(data), "--out", str(blocker / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--out" in err
    assert blocker.read_text() == "x"


@pytest.mark.parametrize("exc,code", [(KeyboardInterrupt(), 130), (InputError("x.h5:/ouster/data[3]: bad packet"), 1)])
def test_cut_short_runs_exit_130_or_1_and_mark_the_summary(synth_sequence, tmp_path, monkeypatch, capsys, exc, code):
    data, _ = synth_sequence
    fail_pass_at(monkeypatch, exc, "none", at_scan=2)
    assert _main(["-q", "run", str(data), "--rays", "16", "--max-range", "15", "--out", str(tmp_path)]) == code
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert sum(r["noise"] == "none" for r in _read(tmp_path / "steps.csv")) == 2
    summary = _read(tmp_path / "summary.csv")
    assert {r["complete"] for r in summary} == {"false"} and {r["steps"] for r in summary if r["noise"] == "none"} == {
        "2"
    }


def test_export_map_writes_occupied_voxels_on_the_scene_surfaces(make_synth, tmp_path):
    import numpy as np

    from m3ed_eval.datasets.synth import load_scene

    data, _ = make_synth(tmp_path, scans=3, mode="512x10", beams=16, scene="flat")
    out = tmp_path / "out"
    assert _main(["-q", "run", str(data), "--noise", "none", "--rays", "16", "--max-range", "20",
                  "--resolution", "0.25", "--export-map", "--out", str(out)]) == 0  # fmt: skip
    blob = (out / "map_none.ply").read_bytes()
    header, body = blob.split(b"end_header\n", 1)
    lines = header.decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    n = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
    vertices = np.frombuffer(body, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("p", "<f4")])
    assert n > 100 and len(vertices) == n
    assert (vertices["p"] > 0.5).all()
    centres = np.stack([vertices["x"], vertices["y"], vertices["z"]], axis=1).astype(np.float64)
    # a hit voxel's centre is within half its diagonal of the surface point that made it
    distance = np.abs(load_scene(data).distance_to_surface(centres))
    assert distance.max() <= 0.25 * np.sqrt(3) / 2 + 1e-6


def test_a_corrupted_chunk_is_skipped_by_reason_and_the_run_goes_on(make_synth, tmp_path, capsys):
    import shutil

    import h5py

    data, poses = make_synth(tmp_path, name="clean", scans=5, mode="512x10", beams=16)
    bad = tmp_path / "bad_data.h5"
    shutil.copy(data, bad)
    shutil.copy(poses, tmp_path / "bad_pose_gt.h5")
    with h5py.File(bad, "r") as f:
        chunk = f["ouster/data"].id.get_chunk_info(2)  # sweep 2 of 5
    with open(bad, "r+b") as fh:  # 0xFF starts an lzf back reference before the output: undecodable
        fh.seek(chunk.byte_offset)
        fh.write(b"\xff" * chunk.size)
    args = ["--rays", "32", "--max-range", "15", "--noise", "none"]
    assert _main(["-q", "run", str(data), *args, "--out", str(tmp_path / "clean_out")]) == 0
    capsys.readouterr()
    assert _main(["-q", "run", str(bad), *args, "--out", str(tmp_path / "bad_out")]) == 0
    assert "4 scans evaluated per pass, 1 skipped (1 corrupt chunk)" in capsys.readouterr().out
    clean, damaged = (_read(tmp_path / d / "steps.csv") for d in ("clean_out", "bad_out"))
    assert [r["scan_index"] for r in damaged] == ["0", "1", "3", "4"]
    assert damaged[:2] == clean[:2]  # the scans before the damage score exactly as on the clean file
    summary = _read(tmp_path / "bad_out" / "summary.csv")
    assert {(r["skipped_scans"], r["skip_reasons"], r["complete"]) for r in summary} == {
        ("1", "corrupt_chunk=1", "true")
    }
    config = json.loads((tmp_path / "bad_out" / "config.json").read_text())
    assert config["skipped_scans"] == {"none": {"corrupt_chunk": 1}}


def _ply_header(path):
    """(header lines, body bytes) of a binary PLY file, read as the PLY format defines it."""
    blob = path.read_bytes()
    header, body = blob.split(b"end_header\n", 1)
    return header.decode("ascii").splitlines(), body


@pytest.mark.parametrize("level", ["view", "ray"])
def test_the_wrote_line_lists_every_file_and_the_extras_are_as_docs_outputs_says(make_synth, tmp_path, capsys, level):
    import numpy as np

    from m3ed_eval.schema import MAP_PLY_PROPERTIES, RAYS_ARRAYS

    data, _ = make_synth(tmp_path, scans=4, mode="512x10", beams=16)
    out = tmp_path / "out"
    k, saved = 24, 2
    assert (
        _main(
            [
                "-q",
                "run",
                str(data),
                "--noise",
                "none,impulse",
                "--rays",
                str(k),
                "--max-range",
                "15",
                "--save-rays",
                str(saved),
                "--export-map",
                "--level",
                level,
                "--out",
                str(out),
            ]
        )
        == 0
    )
    last = capsys.readouterr().out.splitlines()[-1]
    on_disk = sorted(p.name for p in out.iterdir())
    assert on_disk == sorted(
        [
            "config.json",
            "steps.csv",
            "summary.csv",
            "timing.csv",
            "offsets_none.csv",
            "offsets_impulse.csv",
            "calibration_none.csv",
            "calibration_impulse.csv",
            "rays_none.npz",
            "rays_impulse.npz",
            "map_none.ply",
            "map_impulse.ply",
        ]
    )
    assert last.startswith(f"wrote {out}/")
    assert sorted(last[len(f"wrote {out}/") :].split(", ")) == on_disk

    steps = [r for r in _read(out / "steps.csv") if r["noise"] == "none"]
    rays = np.load(out / "rays_none.npz")
    learners = ["baseline", "apg", "ogd"]
    documented = {}
    for a in RAYS_ARRAYS:
        names = [a.name.format(learner=n) for n in learners] if "{learner}" in a.name else [a.name]
        if (a.name.startswith("view_") and level == "ray") or (a.name.startswith("estimate_") and level == "view"):
            continue
        length = {"(N,)": k * saved, "(S,)": saved}[a.shape]
        documented.update({name: (a.dtype, (length,)) for name in names})
    assert {name: (rays[name].dtype.str, rays[name].shape) for name in rays.files} == documented
    # per scan, the K saved rays are the ones behind steps.csv's view gains (their mean)
    assert list(rays["step"]) == [s for s in range(saved) for _ in range(k)]
    for s in range(saved):
        mine = rays["step"] == s
        assert set(rays["scan_index"][mine]) == {int(steps[s]["scan_index"])}
        assert float(rays["expected"][mine].mean()) == pytest.approx(float(steps[s]["expected"]), rel=1e-9)
        assert float(rays["realized"][mine].mean()) == pytest.approx(float(steps[s]["realized"]), rel=1e-9)
        if level == "view":
            assert rays["view_estimate_apg"][s] == pytest.approx(float(steps[s]["estimate_apg"]), rel=1e-9)
        else:
            assert float(rays["estimate_apg"][mine].mean()) == pytest.approx(float(steps[s]["estimate_apg"]), rel=1e-9)

    lines, body = _ply_header(out / "map_none.ply")
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    properties = [line.split()[1:] for line in lines if line.startswith("property")]
    assert properties == [[p.dtype, p.name] for p in MAP_PLY_PROPERTIES]
    n = int(next(line for line in lines if line.startswith("element vertex")).split()[2])
    vertices = np.frombuffer(body, dtype=[(p.name, "<f4") for p in MAP_PLY_PROPERTIES])
    assert len(vertices) == n > 0 and (vertices["probability"] > 0.5).all() and (vertices["probability"] <= 1).all()
    for axis in "xyz":  # centres: (i + 0.5) x the default 0.2 m voxels
        cells = vertices[axis].astype(np.float64) / 0.2 - 0.5
        assert np.abs(cells - np.round(cells)).max() < 1e-3


def test_control_characters_in_file_names_are_escaped_in_the_progress_bar_and_the_wrote_line(
    make_synth, tmp_path, capsys
):
    name = "evil\x1b[2J\x07seq"
    data, _ = make_synth(tmp_path, name=name, scans=2, mode="512x10", beams=16)
    out = tmp_path / "out\x1b]0;title\x07"
    # without -q: the progress bar writes its lines to the captured stderr
    assert _main(["run", str(data), "--noise", "none", "--rays", "8", "--max-range", "10", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    for stream in (printed.out, printed.err):
        assert not any(c in stream for c in "\x1b\x07"), stream
    assert "evil\\x1b[2J\\x07seq [none]" in printed.err  # the bar's description: the dataset name
    assert printed.out.splitlines()[-1].startswith("wrote " + str(tmp_path) + "/out\\x1b]0;title\\x07/config.json, ")
    assert (out / "summary.csv").is_file()  # the files themselves keep the names asked for


def test_run_config_of_a_runs_config_json_repeats_it_byte_for_byte(make_synth, tmp_path, capsys):
    data, _ = make_synth(tmp_path, scans=6, mode="512x10", beams=16)
    first, again = tmp_path / "first", tmp_path / "again"
    options = (
        "--rays 24 --max-range 12 --noise none,impulse --level ray --horizon 2 --seed 3 --bins 20 --beta 0.5 "
        "--learners apg,ogd,hindsight --start 1 --save-rays 1"
    ).split()
    assert _main(["-q", "run", str(data), *options, "--out", str(first)]) == 0
    # no DATA: the config.json names it
    assert _main(["-q", "run", "--config", str(first / "config.json"), "--out", str(again)]) == 0
    capsys.readouterr()
    for name in ("steps.csv", "summary.csv", "offsets_none.csv", "offsets_impulse.csv"):
        assert (again / name).read_bytes() == (first / name).read_bytes(), name
    then, now = (json.loads((d / "config.json").read_text()) for d in (first, again))
    assert now["parameters"] == then["parameters"] and now["data_path"] == then["data_path"] == str(data)
    assert now["parameters"]["rays"] == 24 and now["parameters"]["noise"] == ["none", "impulse"]


# ---------------------------------------------------------------------------------------------
# The first `run` says once on stderr that the numba kernels are compiling; later runs do not.
#
# Each run is a child process with NUMBA_CACHE_DIR set to a folder of the test's own, empty at
# first, so that numba compiles there whatever the package's __pycache__ holds.


NOTE = "apgame-eval: compiling the numba kernels once (10-20 s); later runs start at once"


def apgame_eval(args, cache_dir):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir),
               PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))  # fmt: skip
    return subprocess.run([sys.executable, "-m", "m3ed_eval.cli", *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=600)  # fmt: skip


def test_bad_input_compiles_nothing_and_shows_no_compile_note(tmp_path):
    """On an empty cache, bad input is still one line on stderr, without the note. (That a first
    run shows the note once and a later one not: tests/run/test_compile_helper.py, whose runs compile.)"""
    cache = tmp_path / "numba cache"
    cache.mkdir()
    bad = apgame_eval(["-q", "run", tmp_path / "absent_data.h5", "--out", tmp_path / "bad"], cache)
    assert bad.returncode == 2 and len(bad.stderr.splitlines()) == 1 and NOTE not in bad.stderr, bad.stderr
