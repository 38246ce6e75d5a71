"""Tests of `apgame-eval batch` (manifests, jobs, aggregation, failures, resume) and the cli/ scripts.

Two tiny synthetic sequences (512x10, 6 scans, 64 rays, 20 m) keep the real batches to seconds.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import math
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import CSV_REL, REPO, cli, cli_process, exit_code, rows_in

from m3ed_eval.batch import load_manifest, mean_std, run_job, summary_is_complete
from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.errors import InputError, RunFailed

SCRIPTS = REPO / "cli"
TINY = "rays = 64\nmax_range = 20.0\n"
DETERMINISTIC_OUTPUTS = ("steps.csv", "summary.csv", "config.json")


def assert_same_output(a, b):
    """Byte-identical files; config.json alike but for its provenance (start time, command line)."""
    if a.name != "config.json":
        assert a.read_bytes() == b.read_bytes(), a
        return
    docs = [json.loads(p.read_text()) for p in (a, b)]
    for doc in docs:
        assert set(doc.pop("provenance")) >= {"command_line", "started_utc", "version", "git_commit"}
    assert docs[0] == docs[1], a


@pytest.fixture(scope="module")
def sequences(tmp_path_factory):
    """A folder with seqs/alpha_data.h5 and seqs/beta_data.h5 (+ pose files), distinct scenes."""
    root = tmp_path_factory.mktemp("batch")
    (root / "seqs").mkdir()
    for name, seed in (("alpha", 1), ("beta", 2)):
        synthesize(root / "seqs" / name, scans=6, mode="512x10", seed=seed)
    return root


def write_manifest(folder: Path, text: str, name: str = "manifest.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ---------------------------------------------------------------- manifests


def test_manifest_globs_defaults_and_overrides(sequences):
    manifest = write_manifest(
        sequences,
        f"""
[defaults]
{TINY}noise = ["none", "impulse"]
seeds = [0, 1]
learners = ["baseline", "apg"]

[[sequence]]
data = "seqs/a*_data.h5"

[[sequence]]
data = "seqs/beta_data.h5"
name = "b"
max_range = 15
noise = "gaussian"
seeds = [3]
poses = "seqs/beta_pose_gt.h5"
""",
    )
    man = load_manifest(manifest)
    assert [s.name for s in man.sequences] == ["alpha", "b"]
    alpha, beta = man.sequences
    assert Path(alpha.data_path) == sequences / "seqs" / "alpha_data.h5"
    assert (alpha.config.gains.rays, alpha.config.map.max_range, alpha.config.noise.noise, alpha.seeds) == (
        64,
        20.0,
        ("none", "impulse"),
        (0, 1),
    )
    assert alpha.config.learners.learners == ("baseline", "apg") and alpha.config.source.poses is None
    assert (beta.config.gains.rays, beta.config.map.max_range, beta.config.noise.noise, beta.seeds) == (
        64,
        15.0,
        ("gaussian",),
        (3,),
    )
    assert Path(beta.config.source.poses) == sequences / "seqs" / "beta_pose_gt.h5"

    jobs = man.jobs(sequences / "out")
    assert [(j.sequence, j.noise, j.seed) for j in jobs] == [
        ("alpha", "none", 0),
        ("alpha", "none", 1),
        ("alpha", "impulse", 0),
        ("alpha", "impulse", 1),
        ("b", "gaussian", 3),
    ]
    for job in jobs:
        assert Path(job.out_dir) == sequences / "out" / job.sequence / job.noise / f"seed{job.seed}"
        assert job.config.noise.noise == (job.noise,) and job.config.noise.seed == job.seed


def test_glob_over_several_files_and_single_seed_key(sequences):
    man = load_manifest(write_manifest(sequences, '[defaults]\nseed = 4\n[[sequence]]\ndata = "seqs/*_data.h5"\n'))
    assert [(s.name, s.seeds) for s in man.sequences] == [("alpha", (4,)), ("beta", (4,))]
    assert man.sequences[0].config.noise.noise == ("none", "gaussian", "impulse")  # run's default


@pytest.mark.parametrize(
    "text, expected",
    [
        ('[defaults]\nrayz = 64\n[[sequence]]\ndata = "seqs/alpha_data.h5"\n', ["'rayz'", "[defaults]"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nmax-range = 3.0\n', ["'max-range'", "[[sequence]] #1"]),
        (
            '[[sequence]]\ndata = "seqs/alpha_data.h5"\n[[sequence]]\ndata = "seqs/beta_data.h5"\nout = "x"\n',
            ["'out'", "[[sequence]] #2"],
        ),
        ('[default]\nrays = 64\n[[sequence]]\ndata = "seqs/alpha_data.h5"\n', ["'default'"]),
        ('[[sequence]]\ndata = "nowhere/*_data.h5"\n', ["nowhere/*_data.h5", "matches no file"]),
        ('[[sequence]]\ndata = "seqs/gamma_data.h5"\n', ["seqs/gamma_data.h5", "no such file"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nrays = "many"\n', ["rays", "an integer"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nrays = 0\n', ["rays = 0", "[[sequence]] #1"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nnoise = ["none", "pink"]\n', ["pink"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nseeds = [0, -1]\n', ["seeds"]),
        ('[[sequence]]\ndata = "seqs/*_data.h5"\nname = "both"\n', ["name", "2 files"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nname = "a/b"\n', ["name = 'a/b'", "without slashes"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nname = "a\\u0000b"\n', ["name = 'a\\x00b'", "control characters"]),
        ('[[sequence]]\ndata = "seqs/alpha_data.h5"\nname = "a\\u001bb"\n', ["name = 'a\\x1bb'", "control characters"]),
        (
            '[[sequence]]\ndata = "seqs/alpha_data.h5"\n[[sequence]]\ndata = "seqs/a*_data.h5"\n',
            ["'alpha'", "already used"],
        ),
        ("[defaults]\nrays = 64\n", ["[[sequence]]"]),
        ("[defaults\nrays = 64\n", ["not valid TOML"]),
    ],
)
def test_bad_manifest_exits_2_with_one_line(sequences, tmp_path, capsys, text, expected):
    manifest = write_manifest(sequences, text, name="bad.toml")
    code, _, err = cli(["batch", str(manifest), "--out", str(tmp_path / "out")], capsys)
    assert code == 2
    line = err.strip()
    assert "\n" not in line and "Traceback" not in line
    assert str(manifest) in line
    for fragment in expected:
        assert fragment in line
    assert not (tmp_path / "out").exists()  # nothing runs, nothing is written


def test_missing_manifest_is_input_error(tmp_path):
    with pytest.raises(InputError, match="no such manifest"):
        load_manifest(tmp_path / "absent.toml")


# ---------------------------------------------------------------- statistics


def test_mean_std_against_statistics_module():
    rng = random.Random(7)
    for n in (2, 3, 5, 11):
        values = [rng.uniform(-50, 50) for _ in range(n)]
        mean, std = mean_std(values)
        assert mean == pytest.approx(statistics.mean(values), rel=1e-12, abs=1e-12)
        assert std == pytest.approx(statistics.stdev(values), rel=1e-12)
    assert mean_std([2.5]) == (2.5, None)
    assert mean_std([]) == (None, None)


# ---------------------------------------------------------------- a real batch


@pytest.fixture(scope="module")
def batch_run(sequences):
    """Both sequences x (none, impulse) x seeds (0, 1), run in-process."""
    manifest = write_manifest(
        sequences,
        f"""
[defaults]
{TINY}noise = ["none", "impulse"]
seeds = [0, 1]

[[sequence]]
data = "seqs/*_data.h5"
""",
        name="batch.toml",
    )
    out = sequences / "batch_out"
    assert exit_code(["-q", "batch", str(manifest), "--out", str(out)]) == 0
    return manifest, out


def test_batch_layout(batch_run):
    _, out = batch_run
    job_dirs = sorted(str(p.parent.relative_to(out)) for p in out.glob("*/*/*/summary.csv"))
    assert job_dirs == sorted(
        f"{s}/{n}/seed{k}" for s in ("alpha", "beta") for n in ("none", "impulse") for k in (0, 1)
    )
    for job_dir in job_dirs:
        for name in DETERMINISTIC_OUTPUTS + ("timing.csv",):
            assert (out / job_dir / name).is_file()
        rows = read_csv(out / job_dir / "summary.csv")
        noise, seed = job_dir.split("/")[1], int(job_dir.split("/")[2][4:])
        assert {r["noise"] for r in rows} == {noise} and {r["seed"] for r in rows} == {str(seed)}
        assert all(r["complete"] == "true" for r in rows)
    assert read_csv(out / "failures.csv") == []
    assert (out / "failures.csv").read_text().startswith("sequence,noise,seed,exit_kind")


def test_batch_summary_statistics_from_job_summaries(batch_run):
    _, out = batch_run
    rows = read_csv(out / "batch_summary.csv")
    expected_keys = []
    for seq in ("alpha", "beta"):
        for noise in ("none", "impulse"):
            per_seed = [read_csv(out / seq / noise / f"seed{k}" / "summary.csv") for k in (0, 1)]
            for learner in [r["learner"] for r in per_seed[0]]:
                expected_keys.append((seq, noise, learner))
    assert [(r["sequence"], r["noise"], r["learner"]) for r in rows] == expected_keys
    assert {"baseline", "apg", "ogd", "hindsight"} <= {r["learner"] for r in rows}

    for row in rows:
        seed_rows = [
            next(
                r
                for r in read_csv(out / row["sequence"] / row["noise"] / f"seed{k}" / "summary.csv")
                if r["learner"] == row["learner"]
            )
            for k in (0, 1)
        ]
        assert row["count"] == "2" and row["seeds"] == "0 1"
        for metric in ("mae", "mae_view", "reduction_pct", "regret"):
            values = [float(r[metric]) for r in seed_rows if r[metric] != ""]
            if not values:
                assert row[f"{metric}_mean"] == "" and row[f"{metric}_std"] == ""
                continue
            assert float(row[f"{metric}_mean"]) == pytest.approx(statistics.mean(values), rel=CSV_REL, abs=1e-12)
            assert float(row[f"{metric}_std"]) == pytest.approx(statistics.stdev(values), rel=1e-9, abs=1e-12)
        assert (row["regret_mean"] != "") == (row["learner"] == "apg")
    # the two seeds really differ (different ray samples and noise), so std is informative
    assert any(float(r["mae_std"]) > 0 for r in rows if r["learner"] == "baseline")


def test_job_outputs_byte_identical_to_direct_run(batch_run, tmp_path, capsys):
    _, out = batch_run
    job = out / "alpha" / "impulse" / "seed1"
    import json

    data_path = json.loads((job / "config.json").read_text())["data_path"]
    assert Path(data_path).resolve() == (out.parent / "seqs" / "alpha_data.h5").resolve()
    direct = tmp_path / "direct"
    code, _, _ = cli(["run", data_path, "--out", str(direct), "--noise", "impulse", "--seed", "1",
                      "--rays", "64", "--max-range", "20"], capsys)  # fmt: skip
    assert code == 0
    for name in DETERMINISTIC_OUTPUTS:
        assert_same_output(direct / name, job / name)


def test_process_pool_matches_in_process(batch_run, tmp_path, capsys):
    manifest, out = batch_run
    pool_out = tmp_path / "pool"
    code, _, _ = cli(["batch", str(manifest), "--out", str(pool_out), "--jobs", "2"], capsys)
    assert code == 0
    files = sorted(
        p.relative_to(out) for p in out.rglob("*") if p.name in DETERMINISTIC_OUTPUTS + ("batch_summary.csv",)
    )
    assert len(files) == 8 * 3 + 1
    for rel in files:
        assert_same_output(pool_out / rel, out / rel)


def test_single_seed_std_blank(sequences, tmp_path, capsys):
    manifest = write_manifest(
        sequences,
        f'[defaults]\n{TINY}noise = "none"\nseeds = [5]\nlearners = "baseline"\n'
        '[[sequence]]\ndata = "seqs/beta_data.h5"\n',
        name="one.toml",
    )
    code, _, _ = cli(["batch", str(manifest), "--out", str(tmp_path)], capsys)
    assert code == 0
    (row,) = read_csv(tmp_path / "batch_summary.csv")
    (job_row,) = read_csv(tmp_path / "beta" / "none" / "seed5" / "summary.csv")
    assert (row["learner"], row["count"], row["seeds"]) == ("baseline", "1", "5")
    assert float(row["mae_mean"]) == float(job_row["mae"]) and row["mae_std"] == ""


# ---------------------------------------------------------------- failures and resume


def test_broken_sequence_is_listed_and_others_complete(sequences, tmp_path, capsys):
    folder = tmp_path / "data"
    folder.mkdir()
    for name in ("alpha_data.h5", "alpha_pose_gt.h5"):
        shutil.copy(sequences / "seqs" / name, folder / name)
    (folder / "broken_data.h5").write_bytes(b"this is not an HDF5 file\n" * 10)
    manifest = write_manifest(
        folder, f'[defaults]\n{TINY}noise = "none"\nseeds = [0, 1]\n[[sequence]]\ndata = "*_data.h5"\n'
    )
    out = tmp_path / "out"
    code, out_text, err = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 1
    assert "2 of 4 jobs failed" in err and str(out / "failures.csv") in err
    failures = read_csv(out / "failures.csv")
    assert [(f["sequence"], f["noise"], f["seed"]) for f in failures] == [
        ("broken", "none", "0"),
        ("broken", "none", "1"),
    ]
    for f in failures:
        assert f["exit_kind"] == "input_error" and f["exit_code"] == "2"
        assert "broken_data.h5" in f["error"] and "\n" not in f["error"]
    for seed in (0, 1):
        assert all(r["complete"] == "true" for r in read_csv(out / "alpha" / "none" / f"seed{seed}" / "summary.csv"))
    assert {r["sequence"] for r in read_csv(out / "batch_summary.csv")} == {"alpha"}
    assert "4 jobs: 2 ran, 0 skipped" in out_text


def test_resume_skips_complete_jobs(sequences, tmp_path, capsys):
    manifest = write_manifest(
        tmp_path,
        f'[defaults]\n{TINY}noise = "none"\nseeds = [0, 1]\nlearners = "baseline,apg"\n'
        f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\n',
    )
    out = tmp_path / "out"
    assert cli(["batch", str(manifest), "--out", str(out)], capsys)[0] == 0
    jobs = [out / "alpha" / "none" / f"seed{k}" for k in (0, 1)]
    first = {j: (j / "steps.csv").read_bytes() for j in jobs}

    def mtimes():
        return [os.stat(j / "steps.csv").st_mtime_ns for j in jobs]

    before = mtimes()
    code, text, _ = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 0 and "0 ran, 2 skipped" in text
    assert mtimes() == before

    # a job cut short (complete=false) is run again; the complete one stays
    summary = jobs[1] / "summary.csv"
    summary.write_text(summary.read_text().replace(",true,", ",false,"))
    code, text, _ = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 0 and "1 ran, 1 skipped" in text
    after = mtimes()
    assert after[0] == before[0] and after[1] != before[1]
    assert (jobs[1] / "steps.csv").read_bytes() == first[jobs[1]]
    assert all(r["complete"] == "true" for r in read_csv(summary))

    # other parameters in the manifest: the old outputs do not count as done
    manifest.write_text(manifest.read_text().replace("rays = 64", "rays = 48"))
    code, text, _ = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 0 and "2 ran, 0 skipped" in text
    assert {r["rays"] for r in read_csv(jobs[0] / "summary.csv")} == {"48"}

    code, text, _ = cli(["batch", str(manifest), "--out", str(out), "--force"], capsys)
    assert code == 0 and "2 ran, 0 skipped" in text


# ---------------------------------------------------------------- executors


@pytest.mark.skipif(importlib.util.find_spec("distributed") is not None, reason="dask.distributed is installed")
def test_dask_missing_is_a_clear_input_error(sequences, tmp_path, capsys):
    manifest = write_manifest(tmp_path, f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\n')
    code, _, err = cli(["batch", str(manifest), "--out", str(tmp_path / "out"), "--executor", "dask"], capsys)
    assert code == 2 and "dask" in err and "\n" not in err.strip()
    assert not (tmp_path / "out").exists()


def test_dask_local_cluster_matches_in_process(batch_run, tmp_path, capsys):
    pytest.importorskip("distributed")
    manifest, out = batch_run
    dask_out = tmp_path / "dask"
    code, _, _ = cli(["batch", str(manifest), "--out", str(dask_out), "--executor", "dask", "--jobs", "2"], capsys)
    assert code == 0
    for rel in [p.relative_to(out) for p in out.rglob("*") if p.name in DETERMINISTIC_OUTPUTS + ("batch_summary.csv",)]:
        assert_same_output(dask_out / rel, out / rel)


def test_bad_executor_options_exit_2(sequences, tmp_path, capsys):
    manifest = write_manifest(tmp_path, f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\n')
    code, _, err = cli(["batch", str(manifest), "--out", str(tmp_path / "o"), "--scheduler", "tcp://h:1"], capsys)
    assert code == 2 and "--scheduler" in err
    code, _, err = cli(["batch", str(manifest), "--jobs", "0"], capsys)
    assert code == 2 and "--jobs" in err


# ---------------------------------------------------------------- cli/ shell scripts


def script_env():
    return dict(os.environ, APGAME_EVAL=f"{sys.executable} -m m3ed_eval.cli")


@pytest.mark.parametrize("script", sorted(SCRIPTS.glob("*.sh")), ids=lambda p: p.name)
def test_script_syntax(script):
    assert subprocess.run(["bash", "-n", str(script)], capture_output=True).returncode == 0
    assert "set -euo pipefail" in script.read_text()


def test_scripts_exist():
    assert {p.name for p in SCRIPTS.glob("*.sh")} >= {"reproduce_table.sh", "run_folder.sh"}


@pytest.mark.parametrize("args", [[], ["only-one"], ["/no/such/folder", "out"]])
def test_run_folder_bad_arguments_exit_2(args, tmp_path):
    proc = subprocess.run(["bash", str(SCRIPTS / "run_folder.sh"), *args], capture_output=True, text=True,
                          env=script_env(), cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.splitlines()[-1].startswith("usage: run_folder.sh DIR OUT")


def test_reproduce_table_bad_arguments_exit_2(tmp_path):
    for args in (["a", "b", "c"], ["--bogus"], [str(tmp_path / "missing_data.h5")]):
        proc = subprocess.run(["bash", str(SCRIPTS / "reproduce_table.sh"), *args], capture_output=True, text=True,
                              env=script_env(), cwd=tmp_path)  # fmt: skip
        assert proc.returncode == 2, args
        assert proc.stderr.splitlines()[-1].startswith("usage: reproduce_table.sh")


def test_run_folder_continues_past_a_broken_file(sequences, tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    for name in ("beta_data.h5", "beta_pose_gt.h5"):
        shutil.copy(sequences / "seqs" / name, folder / name)
    (folder / "aaa_data.h5").write_bytes(b"broken")  # sorted first: the good one must still run
    out = tmp_path / "out"
    proc = subprocess.run(["bash", str(SCRIPTS / "run_folder.sh"), str(folder), str(out), "--rays", "32",
                           "--max-range", "20", "--noise", "none", "--learners", "baseline"],
                          capture_output=True, text=True, env=script_env())  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "2 sequences: 1 succeeded, 1 failed: aaa" in proc.stdout
    rows = read_csv(out / "beta" / "summary.csv")
    assert rows and all(r["complete"] == "true" for r in rows) and {r["rays"] for r in rows} == {"32"}
    assert not (out / "aaa" / "summary.csv").exists()
    assert math.isfinite(float(rows[0]["mae"]))


@pytest.mark.parametrize(
    "error, kind, code",
    [
        (RunFailed("data.h5: run stopped part-way (bad packet)\nsecond line"), "run_failed", 1),
        (InputError("data.h5: not an HDF5 file"), "input_error", 2),
        (ZeroDivisionError("division by zero"), "internal_error", 1),
    ],
)
def test_run_job_maps_failures_to_exit_kinds(sequences, tmp_path, monkeypatch, error, kind, code):
    import m3ed_eval.pipeline

    def failing_run(*args, **kwargs):
        raise error

    monkeypatch.setattr(m3ed_eval.pipeline, "run_evaluation", failing_run)
    manifest = write_manifest(tmp_path, f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\nseeds = [0]\n')
    job = load_manifest(manifest).jobs(tmp_path / "out")[0]
    result = run_job(job)
    assert (result["status"], result["exit_kind"], result["exit_code"]) == ("failed", kind, code)
    assert "\n" not in result["error"] and str(error).split("\n")[0] in result["error"]


# ---------------------------------------------------------------- the batch's own names, bounds of a manifest


@pytest.mark.parametrize("name", ["failures.csv", "batch_summary.csv", "manifest.toml", "Failures.CSV", ".hidden"])
def test_sequence_names_of_the_batch_files_are_refused(sequences, tmp_path, capsys, name):
    manifest = write_manifest(
        tmp_path, f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\nname = "{name}"\n'
    )
    out = tmp_path / "out"
    code, _, err = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 2 and err.count("\n") == 1
    assert str(manifest) in err and f"sequence name '{name}'" in err and "reserved" in err
    assert not out.exists()


def test_a_data_file_named_like_a_batch_file_is_refused(sequences, tmp_path, capsys):
    folder = tmp_path / "data"
    folder.mkdir()
    shutil.copy(sequences / "seqs" / "alpha_data.h5", folder / "batch_summary.csv_data.h5")
    shutil.copy(sequences / "seqs" / "alpha_pose_gt.h5", folder / "batch_summary.csv_pose_gt.h5")
    manifest = write_manifest(folder, '[[sequence]]\ndata = "*_data.h5"\n')
    code, _, err = cli(["batch", str(manifest), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "sequence name 'batch_summary.csv'" in err and str(manifest) in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("nesting", ["array", "inline table"])
def test_deeply_nested_manifest_is_one_line_exit_2(tmp_path, capsys, nesting):
    depth = 50_000
    value = "[" * depth + "]" * depth if nesting == "array" else "{a = " * depth + "1" + "}" * depth
    manifest = write_manifest(tmp_path, f"x = {value}\n")
    code, _, err = cli(["batch", str(manifest), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and err.count("\n") == 1 and str(manifest) in err and "nested too deeply" in err
    assert "Traceback" not in err and "RecursionError" not in err


def test_manifest_size_and_job_count_are_bounded(sequences, tmp_path, capsys):
    from m3ed_eval.limits import MAX_BATCH_JOBS, MAX_MANIFEST_BYTES

    data = sequences / "seqs" / "alpha_data.h5"
    big = write_manifest(tmp_path, f'[[sequence]]\ndata = "{data}"\n' + "#" * MAX_MANIFEST_BYTES + "\n", "big.toml")
    code, _, err = cli(["batch", str(big), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and str(big) in err and str(MAX_MANIFEST_BYTES) in err

    seeds = MAX_BATCH_JOBS // 3 + 1  # x 3 noise types: one job over the bound
    many = write_manifest(tmp_path, f'[defaults]\nnoise = ["none", "gaussian", "impulse"]\nseeds = {list(range(seeds))}\n'
                                    f'[[sequence]]\ndata = "{data}"\n', "many.toml")  # fmt: skip
    code, _, err = cli(["batch", str(many), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and err.count("\n") == 1 and str(many) in err and f"over {MAX_BATCH_JOBS} jobs" in err
    assert not (tmp_path / "out").exists()

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)  # never opened for writing: reading it would block forever
    code, _, err = cli(["batch", str(fifo), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "not a regular file" in err
    (tmp_path / "latin1.toml").write_bytes(b'# caf\xe9\n[[sequence]]\ndata = "x"\n')
    code, _, err = cli(["batch", str(tmp_path / "latin1.toml"), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "not UTF-8" in err


# ---------------------------------------------------------------- Ctrl-C, resume, the table at the end


def test_jobs_cancelled_by_ctrl_c_are_listed_in_failures(sequences, tmp_path, monkeypatch, capsys):
    import m3ed_eval.pipeline

    real_run, calls = m3ed_eval.pipeline.run_evaluation, []

    def interrupted_second_job(*args, **kwargs):
        calls.append(args[0])
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_run(*args, **kwargs)

    monkeypatch.setattr(m3ed_eval.pipeline, "run_evaluation", interrupted_second_job)
    manifest = write_manifest(tmp_path, f'[defaults]\n{TINY}noise = "none"\nseeds = [0, 1, 2, 3]\nlearners = "baseline"\n'
                                        f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\n')  # fmt: skip
    out = tmp_path / "out"
    code, _, err = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 130 and "interrupted" in err
    failures = read_csv(out / "failures.csv")
    assert [(f["seed"], f["exit_kind"], f["exit_code"]) for f in failures] == [
        (str(seed), "cancelled", "130") for seed in (1, 2, 3)
    ]
    assert all("interrupted" in f["error"] and f["out_dir"] == str(out / "alpha" / "none" / f"seed{f['seed']}")
               for f in failures)  # fmt: skip
    (row,) = read_csv(out / "batch_summary.csv")  # the job that finished is kept
    assert (row["learner"], row["seeds"]) == ("baseline", "0")


def _bar_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("batch")]


def test_progress_of_a_resumed_batch_counts_the_jobs_it_runs(sequences, tmp_path, capsys):
    data = sequences / "seqs" / "beta_data.h5"
    manifest = write_manifest(tmp_path, f'[defaults]\n{TINY}noise = "none"\nseeds = [0, 1]\nlearners = "baseline"\n'
                                        f'[[sequence]]\ndata = "{data}"\n')  # fmt: skip
    out = tmp_path / "out"
    assert exit_code(["batch", str(manifest), "--out", str(out)]) == 0
    capsys.readouterr()
    assert exit_code(["batch", str(manifest), "--out", str(out)]) == 0  # all complete: nothing to show a rate of
    err = capsys.readouterr().err
    assert _bar_lines(err) == [] and "job/s" not in err and "s/job" not in err

    manifest.write_text(manifest.read_text().replace("seeds = [0, 1]", "seeds = [0, 1, 2]"))
    assert exit_code(["batch", str(manifest), "--out", str(out)]) == 0
    last = _bar_lines(capsys.readouterr().err)[-1]
    assert last.startswith("batch (2 already complete): 100%") and " 1/1 " in last, last


def test_batch_prints_the_table_of_its_summary(batch_run, capsys):
    manifest, out = batch_run
    code, text, _ = cli(["batch", str(manifest), "--out", str(out)], capsys)  # every job complete: reads the summary
    assert code == 0
    lines = text.splitlines()
    assert any(line.startswith("mae per (dataset, noise, learner); batch: mean ± std over seeds") for line in lines)
    names = {"baseline": "Baseline", "apg": "Ours (apg)", "ogd": "OGD", "hindsight": "Hindsight (best fixed)"}
    for row in read_csv(out / "batch_summary.csv"):
        cell = f"{float(row['mae_mean']):.4f} ± {float(row['mae_std']):.4f}"
        assert any(line.split()[:2] == [row["sequence"], row["noise"]] and names[row["learner"]] in line
                   and cell in line for line in lines), row  # fmt: skip


def test_a_folder_in_the_way_of_failures_csv_still_leaves_batch_summary(sequences, tmp_path, capsys):
    manifest = write_manifest(tmp_path, f'[defaults]\n{TINY}noise = "none"\nseeds = [0]\nlearners = "baseline"\n'
                                        f'[[sequence]]\ndata = "{sequences / "seqs" / "alpha_data.h5"}"\n')  # fmt: skip
    out = tmp_path / "out"
    (out / "failures.csv").mkdir(parents=True)  # made by hand: the batch never makes a folder of that name
    code, _, err = cli(["batch", str(manifest), "--out", str(out)], capsys)
    assert code == 2 and err.count("\n") == 1 and f"{out / 'failures.csv'}: cannot write" in err
    (row,) = read_csv(out / "batch_summary.csv")
    assert (row["sequence"], row["learner"], row["seeds"]) == ("alpha", "baseline", "0")


def test_ctrl_c_on_a_process_pool_lists_every_unfinished_job(long_sequence, tmp_path):
    data, _ = long_sequence
    manifest = write_manifest(tmp_path, f'[defaults]\n{TINY}noise = "none"\nseeds = [0, 1, 2, 3]\nlearners = "baseline"\n'
                                        f'[[sequence]]\ndata = "{data}"\n')  # fmt: skip
    out = tmp_path / "out"
    jobs = {str(seed): out / "long" / "none" / f"seed{seed}" for seed in range(4)}
    proc = cli_process(["batch", str(manifest), "--out", str(out), "--jobs", "2"], start_new_session=True)
    deadline = time.monotonic() + 180
    while max(rows_in(j / "steps.csv") for j in jobs.values()) < 1 and proc.poll() is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C does: the batch and its workers
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 130, err
    failures = {f["seed"]: f for f in read_csv(out / "failures.csv")}
    complete = {seed for seed, job in jobs.items() if summary_is_complete(job / "summary.csv")}
    assert set(failures) | complete == set(jobs) and not set(failures) & complete
    assert len(failures) >= 2  # the two not started at least
    assert all(f["exit_kind"] == "cancelled" and f["exit_code"] == "130" for f in failures.values())
    assert {r["seeds"] for r in read_csv(out / "batch_summary.csv")} <= {" ".join(sorted(complete))}


def test_a_manifest_takes_candidates_and_the_batch_summary_their_statistics(sequences, tmp_path):
    from m3ed_eval.batch import run_batch

    manifest = write_manifest(
        tmp_path,
        f"""
[defaults]
rays = 16
max_range = 15.0
noise = ["none"]
seeds = [0, 1]
candidates = 3
stop = 5
[[sequence]]
data = "{sequences / "seqs" / "alpha_data.h5"}"
""",
    )
    run_batch(manifest, tmp_path / "out", quiet=True, echo=lambda text: None)
    rows = read_csv(tmp_path / "out" / "batch_summary.csv")
    jobs = [read_csv(tmp_path / "out" / "alpha" / "none" / f"seed{k}" / "summary.csv") for k in (0, 1)]
    assert [r["learner"] for r in rows] == [r["learner"] for r in jobs[0]]
    for row in rows:
        seeds = [next(r for r in job if r["learner"] == row["learner"]) for job in jobs]
        assert all(r["candidates"] == "3" for r in seeds)
        for metric in ("choice_regret", "hit_rate", "kendall_tau", "tied_pct"):
            values = [float(r[metric]) for r in seeds if r[metric] != ""]
            if not values:
                assert row[f"{metric}_mean"] == ""
                continue
            assert float(row[f"{metric}_mean"]) == pytest.approx(statistics.mean(values), rel=CSV_REL, abs=1e-12)
    assert {r["learner"] for r in rows} >= {"baseline", "apg", "random"}


# ---------------------------------------------------------------- calibration and pooled intervals


def _fake_job(folder, seed, errors: dict, mcb: float):
    """A complete job folder written by hand: steps.csv with the per-step errors, summary.csv with mcb."""
    import types

    import numpy as np

    folder.mkdir(parents=True)
    names = list(errors)
    n = len(errors[names[0]])
    lines = ["noise,step," + ",".join(f"error_{name}" for name in names)]
    lines += [f"none,{t}," + ",".join(repr(float(errors[name][t])) for name in names) for t in range(n)]
    (folder / "steps.csv").write_text("\n".join(lines) + "\n")
    rows = [f"none,{name},view,{float(np.mean(errors[name]))!r},{mcb + i},true" for i, name in enumerate(names)]
    (folder / "summary.csv").write_text("noise,learner,level,mae,mcb,complete\n" + "\n".join(rows) + "\n")
    return types.SimpleNamespace(sequence="seq", noise="none", seed=seed, out_dir=str(folder))


def test_pooled_interval_resamples_each_seed_by_its_own_blocks(tmp_path):
    import numpy as np

    from m3ed_eval.batch.aggregate import aggregate
    from m3ed_eval.statistics import BOOTSTRAP_STREAM

    gen = np.random.default_rng(11)
    series = []
    for n in (53, 61):
        base = gen.gamma(2.0, 0.1, n)
        series.append({"baseline": base, "apg": base * gen.uniform(0.5, 1.0, n)})
    jobs = [_fake_job(tmp_path / f"seed{k}", k + 3, s, mcb=0.1 * (k + 1)) for k, s in enumerate(series)]
    rows = {r["learner"]: r for r in aggregate(jobs)}
    # the reference: one generator seeded by the seeds in order; seed after seed, each its own block starts
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([3, 4, BOOTSTRAP_STREAM])))
    sums = {"baseline": np.zeros(2000), "apg": np.zeros(2000)}
    for s in series:
        n = s["baseline"].size
        starts = rng.integers(0, n, size=(2000, -(-n // 10)))
        for name, values in s.items():
            # circular blocks: 10 steps from each start, wrapping from the last step to the first
            sums[name] += [np.concatenate([values[(b + np.arange(10)) % n] for b in row])[:n].sum() for row in starts]
    means = {name: total / 114 for name, total in sums.items()}
    for name in ("baseline", "apg"):
        low, high = np.quantile(means[name], [0.025, 0.975])
        assert rows[name]["mae_ci_low"] == pytest.approx(low, rel=1e-12)
        assert rows[name]["mae_ci_high"] == pytest.approx(high, rel=1e-12)
    red = np.quantile(100 * (1 - means["apg"] / means["baseline"]), [0.025, 0.975])
    assert rows["apg"]["reduction_ci_low"] == pytest.approx(red[0], rel=1e-12)
    assert rows["apg"]["reduction_ci_high"] == pytest.approx(red[1], rel=1e-12)
    # mcb over seeds, as mae: mean and sample std of the jobs' cells
    assert rows["apg"]["mcb_mean"] == pytest.approx(statistics.mean([1.1, 1.2]), rel=1e-12)
    assert rows["apg"]["mcb_std"] == pytest.approx(statistics.stdev([1.1, 1.2]), rel=1e-9)


def test_pooled_interval_is_blank_when_a_seed_is_shorter_than_five_blocks(batch_run):
    _, out = batch_run  # 6-scan sequences
    for row in read_csv(out / "batch_summary.csv"):
        assert [row[c] for c in ("mae_ci_low", "mae_ci_high", "reduction_ci_low", "reduction_ci_high")] == [""] * 4
        seeds = [read_csv(out / row["sequence"] / row["noise"] / f"seed{k}" / "summary.csv") for k in (0, 1)]
        mcb = [float(r["mcb"]) for rows in seeds for r in rows if r["learner"] == row["learner"] and r["mcb"]]
        if mcb:
            assert float(row["mcb_mean"]) == pytest.approx(statistics.mean(mcb), rel=CSV_REL, abs=1e-15)
        else:
            assert row["learner"] == "hindsight" and row["mcb_mean"] == ""
