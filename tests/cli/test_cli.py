"""The CLI wiring: global flags anywhere, bag-only options refused on M3ED files, exit codes."""

import csv
import shutil
import subprocess

import pytest
from cli_helpers import REPO, cli, exit_code

from m3ed_eval.cli import _hoist_global_flags


def test_global_flags_are_hoisted_before_the_command_but_not_past_a_double_dash():
    assert _hoist_global_flags(["run", "x.h5", "--quiet", "--rays", "8"]) == ["--quiet", "run", "x.h5", "--rays", "8"]
    assert _hoist_global_flags(["info", "-q", "x", "--debug"]) == ["-q", "--debug", "info", "x"]
    assert _hoist_global_flags(["run", "x", "--", "-q"]) == ["run", "x", "--", "-q"]


def test_quiet_after_the_command_runs_without_a_progress_bar(make_synth, tmp_path, capsys):
    data, _ = make_synth(tmp_path, scans=3, mode="512x10", beams=16)
    code, out, err = cli(["run", str(data), "--out", str(tmp_path / "o"), "--noise", "none", "--rays", "16",
                          "--max-range", "15", "--quiet"], capsys)  # fmt: skip
    assert code == 0, err
    assert "scan/s" not in err and "Baseline" in out
    with open(tmp_path / "o" / "summary.csv", newline="") as f:
        assert {row["learner"] for row in csv.DictReader(f)} >= {"baseline", "apg"}


def test_bag_only_options_on_an_m3ed_file_are_one_line_exit_2(make_synth, tmp_path, capsys):
    data, _ = make_synth(tmp_path, scans=2, mode="512x10", beams=16)
    for command in (["info", str(data)], ["run", str(data), "--out", str(tmp_path / "o2")]):
        code, _, err = cli([*command, "--metadata", str(tmp_path / "meta.json")], capsys)
        assert code == 2
        lines = err.strip().splitlines()
        assert len(lines) == 1 and str(data) in lines[0] and "--metadata" in lines[0] and "ROS bags" in lines[0]


def test_the_cli_starts_without_loading_numba():
    """--help and bad options answer without paying numba's import; the kernels load when a command needs them."""
    import subprocess
    import sys

    code = "import sys, m3ed_eval.cli; print('numba' in sys.modules)"
    repo = str(REPO)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=repo, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr


@pytest.mark.parametrize(
    "argv,named",
    [
        (["run", "x.h5", "--rays", "many"], "--rays"),
        (["run", "x.h5", "--level", "pixel"], "--level"),
        (["run", "x.h5", "--frob"], "--frob"),
        (["run"], "DATA"),
        (["frob"], "frob"),
        (["run", "x.h5", "--noise"], "--noise"),
        (["plot", "f", "--kind", "pie"], "--kind"),
        (["--colour"], "--colour"),
    ],
)
def test_a_usage_error_is_one_line_naming_the_option(argv, named, capsys):
    code, out, err = cli(argv, capsys)
    assert code == 2 and out == ""
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("apgame-eval: error: ") and named in lines[0], err
    assert "Usage:" not in err and "Try " not in err


def test_a_usage_error_escapes_control_characters_from_the_command_line(capsys):
    code, _, err = cli(["run", "x.h5", "--level", "a\x1b[2Jb\nc"], capsys)
    assert code == 2 and "\x1b" not in err and "\\x1b[2Jb" in err and len(err.splitlines()) == 1


def test_a_bad_option_value_and_a_failed_run_escape_control_characters(make_synth, tmp_path, monkeypatch, capsys):
    from m3ed_eval.run import NoisePass

    data, _ = make_synth(tmp_path, name="a\x1b[2Jb", scans=3, mode="512x10", beams=16)
    code, _, err = cli(["run", str(data), "--noise", "none,sa\x1b]0;x\x07lt", "--out", str(tmp_path / "o")], capsys)
    assert (
        code == 2 and err == "apgame-eval: error: --noise sa\\x1b]0;x\\x07lt: expected any of none, gaussian, impulse\n"
    )

    def window(self, items):
        raise RuntimeError("the kernel broke")

    monkeypatch.setattr(NoisePass, "window", window)
    code, _, err = cli(["run", str(data), "--noise", "none", "--rays", "8", "--out", str(tmp_path / "o")], capsys)
    assert code == 1 and len(err.splitlines()) == 1 and "run stopped part-way" in err, err
    assert "\x1b" not in err and str(tmp_path / "a\\x1b[2Jb_data.h5") in err


def test_help_keeps_clicks_layout(capsys):
    code, out, _ = cli(["--help"], capsys)
    assert code == 0 and out.startswith("Usage: apgame-eval [OPTIONS] COMMAND") and "Commands:" in out
    # no command: the same help, as click prints it (click 8.2+ on stderr with exit 2, 8.1 on stdout with 0)
    assert exit_code([]) in (0, 2)
    shown = capsys.readouterr()
    assert (shown.out + shown.err).startswith(
        "Usage: apgame-eval [OPTIONS] COMMAND"
    ) and "Commands:" in shown.out + shown.err


def _git_head() -> str | None:
    if not (REPO / ".git").exists() or shutil.which("git") is None:
        return None
    done = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=30)
    return done.stdout.strip() if done.returncode == 0 else None


@pytest.mark.parametrize("flag", ["-V", "--version"])
def test_version_names_the_commit_of_a_git_checkout(flag, capsys):
    import m3ed_eval

    head = _git_head()
    if head is None:
        pytest.skip("not run from a git checkout")
    code, out, err = cli([flag], capsys)
    assert code == 0 and err == ""
    assert out == f"apgame-eval, version {m3ed_eval.__version__} (git commit {head})\n"


def test_version_without_git_or_with_a_hanging_git_is_the_version_alone(monkeypatch, capsys):
    import m3ed_eval
    from m3ed_eval.outputs import folder as run_folder

    monkeypatch.setenv("PATH", "")  # no git executable to be found
    code, out, err = cli(["-V"], capsys)
    assert (code, out, err) == (0, f"apgame-eval, version {m3ed_eval.__version__}\n", "")

    def hangs(*args, timeout=None, **kwargs):
        assert timeout is not None and timeout <= 5  # a stuck git must not hold up -V for long
        raise subprocess.TimeoutExpired(args[0], timeout)

    monkeypatch.setattr(run_folder.subprocess, "run", hangs)
    code, out, err = cli(["--version"], capsys)
    assert (code, out, err) == (0, f"apgame-eval, version {m3ed_eval.__version__}\n", "")


def _completion(monkeypatch, capsys, mode: str, words: str = "") -> str:
    monkeypatch.setenv("_APGAME_EVAL_COMPLETE", mode)
    monkeypatch.setenv("COMP_WORDS", words)
    monkeypatch.setenv("COMP_CWORD", str(len(words.split()) - (0 if words.endswith(" ") else 1)))
    assert exit_code([]) == 0
    return capsys.readouterr().out


def test_the_readme_completion_line_gives_a_bash_script_that_completes_commands_options_and_choices(
    monkeypatch, capsys
):
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert 'eval "$(_APGAME_EVAL_COMPLETE=bash_source apgame-eval)"' in readme
    script = _completion(monkeypatch, capsys, "bash_source")
    assert "complete -o nosort -F _apgame_eval_completion apgame-eval" in script
    assert _completion(monkeypatch, capsys, "bash_complete", "apgame-eval ru").split() == ["plain,run"]
    assert _completion(monkeypatch, capsys, "bash_complete", "apgame-eval run x.h5 --ra").split() == ["plain,--rays"]
    levels = _completion(monkeypatch, capsys, "bash_complete", "apgame-eval run x.h5 --level ")
    assert levels.split() == ["plain,view", "plain,ray"]


def _m3ed_pair(prefix) -> dict:
    """{path: bytes} of an existing OUT_PREFIX_data.h5 / _pose_gt.h5 pair made by the test."""
    contents = {}
    for suffix in ("_data.h5", "_pose_gt.h5"):
        path = prefix.parent / (prefix.name + suffix)
        path.write_bytes(b"an earlier file " + suffix.encode())
        contents[path] = path.read_bytes()
    return contents


def test_convert_and_synth_refuse_to_replace_an_m3ed_pair_without_overwrite(tmp_path, capsys):
    prefix = tmp_path / "drive"
    earlier = _m3ed_pair(prefix)
    bag = tmp_path / "drive.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")  # never opened: the refusal comes first
    for command in (["convert", str(bag), str(prefix)], ["synth", str(prefix), "--scans", "2"]):
        code, out, err = cli(command, capsys)
        assert code == 2 and out == ""
        lines = err.splitlines()
        assert len(lines) == 1 and all(str(p) in lines[0] for p in earlier) and "--overwrite" in lines[0], err
        assert {p: p.read_bytes() for p in earlier} == earlier
    (tmp_path / "drive_pose_gt.h5").unlink()
    code, _, err = cli(["synth", str(prefix), "--scans", "2"], capsys)
    assert code == 2 and f"{prefix}_data.h5 exists;" in err and "pose_gt" not in err


@pytest.mark.parametrize("where", ["under_a_file", "data_is_a_folder", "poses_is_a_folder"])
def test_convert_and_synth_refuse_an_out_prefix_they_cannot_write_before_any_work(tmp_path, capsys, where):
    (tmp_path / "a_file").write_text("x")
    prefix = tmp_path / "a_file" / "drive" if where == "under_a_file" else tmp_path / "drive"
    if where != "under_a_file":
        (tmp_path / f"drive{'_data.h5' if where == 'data_is_a_folder' else '_pose_gt.h5'}").mkdir()
    before = sorted(p.name for p in tmp_path.rglob("*"))
    bag = tmp_path / "drive.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")  # never opened: the refusal comes first
    for command in (["convert", str(bag), str(prefix)], ["synth", str(prefix), "--scans", "2", "--overwrite"]):
        code, out, err = cli(command, capsys)
        lines = err.splitlines()
        assert code == 2 and out == "" and len(lines) == 1, err
        expected = "is not a folder" if where == "under_a_file" else "is not a regular file"
        assert lines[0].startswith("apgame-eval: error: ") and expected in lines[0], err
        assert sorted(p.name for p in tmp_path.rglob("*") if p != bag) == before  # nothing written, nothing left


def test_overwrite_replaces_the_pair(tmp_path, capsys, monkeypatch):
    import h5py

    from m3ed_eval.datasets import rosbag

    prefix = tmp_path / "town"
    earlier = _m3ed_pair(prefix)
    code, out, err = cli(
        ["synth", str(prefix), "--scans", "2", "--mode", "512x10", "--beams", "16", "--overwrite"], capsys
    )
    assert code == 0, err
    assert out.splitlines() == [f"wrote {p}" for p in earlier]
    with h5py.File(f"{prefix}_data.h5", "r") as f:
        assert f["/ouster/ts_end"].shape == (2,)
    # convert with --overwrite gets past the refusal to the converter itself
    calls = []

    def converter(bag, out_prefix, **options):
        calls.append(out_prefix)
        return dict(
            data=f"{out_prefix}_data.h5",
            poses=f"{out_prefix}_pose_gt.h5",
            sweeps=2,
            incomplete_sweeps=0,
            pose_count=3,
            pose_source="odometry",
        )

    monkeypatch.setattr(rosbag, "convert_bag", converter)
    bag = tmp_path / "drive.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n")
    code, _, err = cli(["convert", str(bag), str(prefix), "--overwrite"], capsys)
    assert code == 0 and calls == [str(prefix)], err
