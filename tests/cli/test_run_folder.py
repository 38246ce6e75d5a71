"""Run folders: the data behind the figures (regret, offsets, rays), provenance, and refusing to mix configurations."""

import fcntl
import json
import math
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import CSV_REL, cli, cli_process, read_csv
from learner_kit import RefApg, brute_force_best_fixed_loss

from m3ed_eval import pipeline
from m3ed_eval.config import RunConfig
from m3ed_eval.outputs.files import LOCK_FILE
from m3ed_eval.run import NoisePass

FAST = ["--rays", "48", "--max-range", "20", "--noise", "none,impulse"]


@pytest.fixture(scope="module")
def run_dir(synth_sequence, tmp_path_factory):
    data, _ = synth_sequence
    out = tmp_path_factory.mktemp("figures") / "run"
    from cli_helpers import exit_code

    assert exit_code(["-q", "run", str(data), *FAST, "--stop", "12", "--save-rays", "3", "--out", str(out)]) == 0
    return data, out


def test_regret_column_is_apg_loss_so_far_minus_brute_force_hindsight(run_dir):
    _, out = run_dir
    steps = read_csv(out / "steps.csv")
    summary = {(r["noise"], r["learner"]): r for r in read_csv(out / "summary.csv")}
    for noise in ("none", "impulse"):
        mine = [r for r in steps if r["noise"] == noise]
        r = np.array([float(x["expected"]) for x in mine])
        r_star = np.array([float(x["realized"]) for x in mine])
        cells = np.minimum(np.floor(r * 100).astype(int), 99)
        apg_loss = np.cumsum([float(x["error_apg"]) for x in mine])
        for t, row in enumerate(mine):
            l_star = brute_force_best_fixed_loss(r[: t + 1], r_star[: t + 1], cells[: t + 1], 1.0)
            assert math.isclose(float(row["regret"]), apg_loss[t] - l_star, rel_tol=1e-9, abs_tol=1e-12)
        assert mine[-1]["regret"] == summary[(noise, "apg")]["regret"]
        t_s = [float(x["t_s"]) for x in mine]
        assert t_s[0] == 0.0 and t_s == [(int(x["t_us"]) - int(mine[0]["t_us"])) / 1e6 for x in mine]


def test_offsets_file_holds_the_final_table_of_a_replayed_apg(run_dir):
    _, out = run_dir
    steps = [r for r in read_csv(out / "steps.csv") if r["noise"] == "impulse"]
    ref = RefApg(100, 1.0, 1)
    for row in steps:  # view level: one item per update, the steps.csv view gains
        assert math.isclose(ref.predict([float(row["expected"])], 0)[0], float(row["estimate_apg"]), abs_tol=1e-12)
        ref.update([float(row["expected"])], [float(row["realized"])], 0)
    rows = read_csv(out / "offsets_impulse.csv")
    apg = [r for r in rows if r["learner"] == "apg"]
    assert len(apg) == 100 and len([r for r in rows if r["learner"] == "ogd"]) == 100
    for row in apg:
        b = int(row["bin"])
        assert math.isclose(float(row["delta"]), ref.delta[0][b], abs_tol=1e-12)
        assert float(row["alpha"]) == ref.alpha[0][b]
        assert math.isclose(float(row["bin_low"]), b / 100) and math.isclose(float(row["bin_high"]), (b + 1) / 100)
    assert all(r["alpha"] == "" for r in rows if r["learner"] == "ogd")


def test_save_rays_writes_the_first_scans_per_ray_gains(run_dir):
    _, out = run_dir
    steps = [r for r in read_csv(out / "steps.csv") if r["noise"] == "none"]
    with np.load(out / "rays_none.npz") as rays:
        assert sorted(rays.files) == sorted(["step", "scan_index", "expected", "realized", "view_estimate_baseline",
                                             "view_estimate_apg", "view_estimate_ogd"])  # fmt: skip
        assert rays["step"].tolist() == [s for s in range(3) for _ in range(48)]
        for s in range(3):
            ray = rays["step"] == s
            assert np.all((rays["expected"][ray] >= 0) & (rays["expected"][ray] <= 1))
            assert math.isclose(rays["expected"][ray].mean(), float(steps[s]["expected"]), rel_tol=CSV_REL)
            assert math.isclose(rays["realized"][ray].mean(), float(steps[s]["realized"]), rel_tol=CSV_REL)
            assert math.isclose(rays["view_estimate_apg"][s], float(steps[s]["estimate_apg"]), rel_tol=CSV_REL)


def test_config_records_command_line_start_time_version_and_commit(run_dir):
    import m3ed_eval

    data, out = run_dir
    doc = json.loads((out / "config.json").read_text())
    prov = doc["provenance"]
    assert prov["command_line"][:3] == ["apgame-eval", "-q", "run"] and str(data) in prov["command_line"]
    assert prov["version"] == m3ed_eval.__version__
    assert len(prov["started_utc"]) == 20 and prov["started_utc"].endswith("Z")
    source = Path(m3ed_eval.__file__).resolve().parents[1]
    if (source / ".git").exists():
        head = subprocess.run(["git", "-C", str(source), "rev-parse", "HEAD"], capture_output=True, text=True)
        assert prov["git_commit"] == head.stdout.strip()


def test_another_configuration_is_refused_and_overwrite_replaces(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    out = tmp_path / "run"
    base = ["run", str(data), "--rays", "16", "--max-range", "15", "--noise", "none", "--stop", "3", "--out", str(out)]
    assert cli([*base, "--export-map"], capsys)[0] == 0
    (out / "plot.png").write_bytes(b"an old figure")
    (out / "notes.txt").write_text("mine")  # not a run file: never touched
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    code, _, err = cli([*base, "--rays", "32", "--seed", "3"], capsys)
    assert code == 2 and "--overwrite" in err and str(out) in err and len(err.strip().splitlines()) == 1
    assert "--rays 16 (now 32), --seed 0 (now 3)" in err  # every option that differs
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # the same configuration (extra outputs aside) simply reruns
    assert cli(base, capsys)[0] == 0
    assert not (out / "map_none.ply").exists() and not (out / "plot.png").exists()
    assert (out / "notes.txt").read_text() == "mine"
    code, _, _ = cli([*base, "--rays", "32", "--overwrite"], capsys)
    assert code == 0 and {r["rays"] for r in read_csv(out / "summary.csv")} == {"32"}


def test_the_same_data_by_another_path_is_the_same_configuration(synth_sequence, tmp_path, capsys, monkeypatch):
    # a relative DATA, then the same file by its absolute path (or through a link): the same run
    import os

    data, poses = synth_sequence
    out = tmp_path / "run"
    monkeypatch.chdir(data.parent)
    quick = ["--rays", "16", "--max-range", "15", "--noise", "none", "--stop", "2", "--out", str(out)]
    assert cli(["run", data.name, *quick], capsys)[0] == 0
    os.symlink(data.parent, tmp_path / "linked")  # the pose file beside it, reached the same way
    for spelling in (str(data.resolve()), str(tmp_path / "linked" / data.name)):
        code, _, err = cli(["run", spelling, *quick], capsys)
        assert code == 0, err
    # another file is still another configuration
    other = tmp_path / data.name
    other.write_bytes(data.read_bytes())
    (tmp_path / poses.name).write_bytes(poses.read_bytes())
    code, _, err = cli(["run", str(other), *quick], capsys)
    assert code == 2 and f"/linked/{data.name} (now {other})" in err, err  # the spelling the last run recorded


# ---- one run at a time in a folder, never writing through links, no stale temporaries (issue 21) ----------

QUICK = ["--rays", "16", "--max-range", "15", "--noise", "none"]


def _run_argv(data, out, *options):
    return ["run", str(data), *QUICK, *options, "--out", str(out)]


def test_two_runs_started_together_into_one_folder_one_is_refused(long_sequence, tmp_path, capsys):
    data, _ = long_sequence
    out = tmp_path / "shared"
    configurations = (["--seed", "1", "--stop", "40"], ["--seed", "2", "--stop", "40"])
    procs = [cli_process(_run_argv(data, out, *options)) for options in configurations]
    results = [(proc.wait(timeout=600), proc.communicate()[1]) for proc in procs]
    codes = sorted(code for code, _ in results)
    assert codes == [0, 2], results
    (winner,) = [i for i, (code, _) in enumerate(results) if code == 0]
    refusal = results[1 - winner][1]
    assert len(refusal.strip().splitlines()) == 1 and str(out) in refusal, refusal
    # started together, the second finds the folder locked; had the first already finished, its results
    # (another configuration) would refuse it just the same
    assert "another run holds this folder" in refusal or "another configuration" in refusal, refusal
    # the winner's outputs are whole: byte for byte those of the same run alone
    alone = tmp_path / "alone"
    assert cli(_run_argv(data, alone, *configurations[winner]), capsys)[0] == 0
    for name in ("steps.csv", "summary.csv"):
        assert (out / name).read_bytes() == (alone / name).read_bytes(), name
    assert json.loads((out / "config.json").read_text())["parameters"]["seed"] == winner + 1


@pytest.fixture
def held(tmp_path):
    """A run folder whose lock another process holds (this one, through its own open file)."""
    out = tmp_path / "held"
    out.mkdir()
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    yield out
    os.close(fd)


def test_a_folder_another_run_holds_is_refused_and_left_as_it_is(synth_sequence, held, capsys):
    data, _ = synth_sequence
    stale = held / ".checkpoint.npz.a1b2c3d4.tmp"  # may be the other run's checkpoint being written
    stale.write_bytes(b"x" * 1000)
    code, _, err = cli(_run_argv(data, held), capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"--out {held}: another run holds this folder" in err
    assert sorted(p.name for p in held.iterdir()) == sorted([LOCK_FILE, stale.name])


def test_temporaries_a_killed_run_left_are_removed_by_the_next_run(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    out = tmp_path / "run"
    out.mkdir()
    ours = [
        out / ".checkpoint.npz.k1ll3d_x.tmp",
        out / ".steps.csv.q9w8e7r6.tmp",
        out / ".offsets_none.csv.abcdefgh.tmp",
    ]
    for path in ours:
        path.write_bytes(bytes(100_000))
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"keep")
    kept = [out / ".checkpoint.npz.mine.tmp", out / "notes.tmp", out / ".plot.png.abcdefgh.tmp"]
    for path in kept:
        path.write_bytes(b"not ours")
    link = out / ".summary.csv.zzzzzzzz.tmp"
    link.symlink_to(victim)  # our pattern, but not a file we left: kept, and its target untouched
    assert cli(_run_argv(data, out, "--stop", "3"), capsys)[0] == 0
    assert not any(path.exists() for path in ours)
    assert all(path.read_bytes() == b"not ours" for path in kept)
    assert link.is_symlink() and victim.read_bytes() == b"keep"


WRITTEN = ["steps.csv", "timing.csv", "summary.csv", "config.json", "checkpoint.npz", "offsets_none.csv",
           "rays_none.npz", "map_none.ply", LOCK_FILE]  # fmt: skip


@pytest.mark.parametrize("name", WRITTEN)
def test_a_run_file_that_is_a_link_is_refused_and_its_target_kept(synth_sequence, tmp_path, capsys, name):
    data, _ = synth_sequence
    out = tmp_path / "run"
    out.mkdir()
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"precious")
    (out / name).symlink_to(victim)
    argv = _run_argv(data, out, "--stop", "4", "--export-map", "--save-rays", "1", "--checkpoint-every", "2")
    code, _, err = cli(argv, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and f"{out / name}" in err and "link" in err, err
    assert victim.read_bytes() == b"precious" and (out / name).is_symlink()


def test_a_fifo_as_steps_csv_is_refused_without_blocking(synth_sequence, tmp_path, capsys):
    data, _ = synth_sequence
    out = tmp_path / "run"
    out.mkdir()
    os.mkfifo(out / "steps.csv")
    code, _, err = cli(_run_argv(data, out, "--stop", "3"), capsys)
    assert code == 2 and f"{out / 'steps.csv'}: is not a regular file" in err, err


def _interrupted(data, out, monkeypatch):
    """A run with checkpoints every 2 scans, interrupted (Ctrl-C) at its 7th scan."""
    original, calls = NoisePass.window, []

    def window(self, items):
        calls.append(1)
        if len(calls) > 6:
            raise KeyboardInterrupt
        return original(self, items)

    config = RunConfig.from_options(rays=16, max_range=15.0, noise=("none",), checkpoint_every=2)
    with monkeypatch.context() as patch:
        patch.setattr(NoisePass, "window", window)
        with pytest.raises(KeyboardInterrupt):
            pipeline.run_evaluation(data, config, out, quiet=True)


@pytest.mark.parametrize("name", ["steps.csv", "timing.csv"])
def test_resume_never_truncates_the_target_of_a_row_file_replaced_by_a_link(synth_sequence, tmp_path, capsys,
                                                                             monkeypatch, name):  # fmt: skip
    data, _ = synth_sequence
    out = tmp_path / "run"
    _interrupted(data, out, monkeypatch)
    victim = tmp_path / "victim.csv"
    victim.write_bytes((out / name).read_bytes() + b"and more of mine\n")
    before = victim.read_bytes()
    (out / name).unlink()
    (out / name).symlink_to(victim)
    code, _, err = cli(["run", str(data), *QUICK, "--checkpoint-every", "2", "--resume", str(out)], capsys)
    assert code == 2 and f"{out / name}: is a symbolic link" in err, err
    assert victim.read_bytes() == before
