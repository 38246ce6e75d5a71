"""--poses FILE in TUM and KITTI text: the same runs as the M3ED pose h5, and bad pose files refused."""

import os

import numpy as np
import pytest
from cli_helpers import PEAK_RSS_LIMIT_MB, cli, cli_peak_rss
from kitti_kit import one_line_error, truth_poses, write_kitti_poses, write_tum

from m3ed_eval.datasets.m3ed import M3EDDataset, read_pose_table, write_pose_file
from m3ed_eval.datasets.pose_files import read_pose_file
from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.limits import MAX_POSE_TEXT_BYTES

RUN = ["--noise", "none,impulse", "--rays", "64", "--max-range", "20"]


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(data, pose h5) of a 10-sweep synthetic drive, 512x10 with 16 beams."""
    return synthesize(tmp_path_factory.mktemp("pose_files") / "drive", scans=10, mode="512x10", beams=16, seed=4)


def run_steps(capsys, data, out, *options) -> bytes:
    code, _, err = cli(["run", str(data), "--out", str(out), *RUN, *options], capsys)
    assert code == 0, err
    return (out / "steps.csv").read_bytes()


def test_tum_file_reproduces_the_h5_pose_run(drive, tmp_path, capsys):
    data, pose_h5 = drive
    table = read_pose_table(pose_h5)
    tum = write_tum(tmp_path / "drive_tum.txt", table.ts_us, table.T)
    read = read_pose_file(tum)
    # the text round trip (%.17g): times to the float, positions exact, rotations through quaternions
    np.testing.assert_allclose(read.ts_us, table.ts_us, rtol=0, atol=1e-6)
    np.testing.assert_allclose(read.T, table.T, rtol=0, atol=1e-9)
    # the table is the synthetic trajectory itself at its stamps
    np.testing.assert_allclose(read.T, truth_poses(data, table.ts_us), rtol=0, atol=1e-9)
    reference = run_steps(capsys, data, tmp_path / "h5")
    assert run_steps(capsys, data, tmp_path / "tum", "--poses", str(tum)) == reference
    assert run_steps(capsys, data, tmp_path / "tum_nd", "--poses", str(tum), "--no-deskew") == run_steps(
        capsys, data, tmp_path / "h5_nd", "--no-deskew"
    )


def test_kitti_file_reproduces_the_h5_run_of_the_same_poses(drive, tmp_path, capsys):
    """A KITTI file's pose i is sweep i's at its ts_end; an h5 holding the very poses at those times
    is the reference. With deskew the first sweep starts before the first pose: skipped by both."""
    data, _ = drive
    ds = M3EDDataset(data)
    T = truth_poses(data, ds.ts_end_us)
    kitti = write_kitti_poses(tmp_path / "drive_kitti.txt", T)
    h5 = write_pose_file(tmp_path / "per_sweep_pose_gt.h5", ds.ts_end_us, np.linalg.inv(T))
    read = read_pose_file(kitti, scan_times_us=ds.ts_end_us, times_from="ts_end")
    np.testing.assert_array_equal(read.ts_us, ds.ts_end_us)
    np.testing.assert_allclose(read.T, T, rtol=0, atol=1e-12)
    for options in ([], ["--no-deskew"]):
        reference = run_steps(capsys, data, tmp_path / f"h5{len(options)}", "--poses", str(h5), *options)
        assert run_steps(capsys, data, tmp_path / f"kitti{len(options)}", "--poses", str(kitti), *options) == reference
    skipped = M3EDDataset(data, pose_path=kitti)
    assert [s.index for s in skipped] == list(range(1, 10)) and skipped.skipped == {"outside_pose_table": 1}


def test_tum_file_without_comment_and_quaternion_rounded_to_nine_digits(drive, tmp_path):
    """evo and KISS-ICP print fewer digits: a quaternion off unit norm by rounding is renormalised."""
    data, pose_h5 = drive
    table = read_pose_table(pose_h5)
    tum = write_tum(tmp_path / "full.txt", table.ts_us, table.T)
    rows = [line.split() for line in tum.read_text().splitlines()[1:]]
    short = tmp_path / "short.txt"
    short.write_text("".join(" ".join(f"{float(v):.9g}" for v in row) + "\n" for row in rows))
    np.testing.assert_allclose(read_pose_file(short).T, table.T, rtol=0, atol=1e-6)


def pose_lines(drive, n=12) -> list[str]:
    table = read_pose_table(drive[1])
    return [
        " ".join(f"{v:.17g}" for v in (t * 1e-6, *M[:3, 3], 0.0, 0.0, 0.0, 1.0)) for t, M in zip(table.ts_us, table.T)
    ][:n]


@pytest.mark.parametrize(
    "case, fragments",
    [
        ("unsorted", (":5:", "goes back in time from line 4")),
        ("duplicate", (":5:", "repeats the time of line 4")),
        ("not_unit", (":3:", "quaternion", "norm 1.2", "not be orthonormal")),
        ("garbage_word", (":2:", "'x0.1' is not a number")),
        ("nan", (":4:", "NaN or inf")),
        # 1e303 s: 1e309 us overflows float64 (it once warned on stderr before its error)
        ("far_time", (":6:", "time 1e+303 s is beyond", "cannot hold")),
        ("short_line", (":6:", "7 numbers, expected 8")),
        ("nine_columns", (":1:", "9 numbers on the first pose line", "TUM", "KITTI")),
        ("empty", ("no poses",)),
        ("binary", ("not an HDF5 file, nor TUM or KITTI text",)),
        ("latin1", (":2: not UTF-8 text",)),
    ],
)
def test_bad_tum_files_are_refused_with_file_and_line(drive, tmp_path, capsys, case, fragments):
    lines = pose_lines(drive)
    if case == "unsorted":
        lines[3], lines[4] = lines[4], lines[3]
    elif case == "duplicate":
        lines[4] = lines[3]
    elif case == "not_unit":
        lines[2] = " ".join(lines[2].split()[:4] + ["0", "0", "0.6", "1.0440306508910551"])
    elif case == "garbage_word":
        lines[1] = lines[1].replace(lines[1].split()[1], "x0.1", 1)
    elif case == "nan":
        lines[3] = lines[3].replace(lines[3].split()[2], "nan", 1)
    elif case == "far_time":
        lines[5] = " ".join(["1e303", *lines[5].split()[1:]])
    elif case == "short_line":
        lines[5] = " ".join(lines[5].split()[:7])
    elif case == "nine_columns":
        lines = [line + " 1" for line in lines]
    elif case == "empty":
        lines = ["# nothing but a comment", ""]
    path = tmp_path / "poses.txt"
    if case == "binary":
        path.write_bytes(b"\x00\xff\xfe" + os.urandom(200))
    elif case == "latin1":
        path.write_bytes(("\n".join(lines[:1]) + "\n# caf\xe9\n").encode("latin-1"))
    else:
        path.write_text("\n".join(lines) + "\n")
    data = drive[0]
    one_line_error(
        capsys, ["run", str(data), "--poses", str(path), "--out", str(tmp_path / "out"), *RUN], str(path), *fragments
    )
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_bad_kitti_files_are_refused(drive, tmp_path, capsys):
    data, _ = drive
    ds = M3EDDataset(data)
    T = truth_poses(data, ds.ts_end_us)
    sheared = T.copy()
    sheared[6, 0, 1] += 0.01
    cases = {
        "sheared": (sheared, (":7:", "not orthonormal")),
        "mirrored": (T * np.array([1, 1, -1, 1])[None, :, None], (":1:", "det R = -1")),
        "one_short": (T[:-1], ("9 KITTI poses for 10 scans", "one pose per scan")),
    }
    for name, (poses, fragments) in cases.items():
        path = write_kitti_poses(tmp_path / f"{name}.txt", poses)
        one_line_error(capsys, ["info", str(data), "--poses", str(path)], str(path), *fragments)


def test_pose_text_over_its_bound_is_refused_before_it_is_read(drive, tmp_path):
    """A file one byte over the bound (text at its start, sparse after): refused by its size, so memory stays small."""
    path = tmp_path / "huge_tum.txt"
    with open(path, "wb") as f:
        f.write(b"# a comment line of TUM text\n" * 200)
        f.truncate(MAX_POSE_TEXT_BYTES + 1)
    code, err, peak_mb = cli_peak_rss(["info", str(drive[0]), "--poses", str(path)])
    assert code == 2 and err.count("\n") == 1, err
    assert f"{path}: {MAX_POSE_TEXT_BYTES + 1} bytes, more than the {MAX_POSE_TEXT_BYTES}" in err
    assert peak_mb < PEAK_RSS_LIMIT_MB


def test_kitti_pose_file_for_a_bag_is_refused(tmp_path):
    from m3ed_eval.errors import InputError

    path = write_kitti_poses(tmp_path / "k.txt", np.repeat(np.eye(4)[None], 3, axis=0))
    with pytest.raises(InputError, match="holds no times .* a bag gives none .* use a TUM pose file"):
        read_pose_file(path, times_from="a bag")


def test_tum_poses_for_a_bag_replace_its_pose_topic(tmp_path):
    """A PointCloud2 bag scored with a TUM file of its own motion places every point where the bag's
    PoseStamped topic does (the motion is exact under lerp + slerp, so both tables agree between samples)."""
    from bag_kit import T0_US, motion, pose_times, write_cloud_bag

    from m3ed_eval.datasets.rosbag import RosbagDataset

    path, _ = write_cloud_bag(tmp_path / "clouds.bag", "ros1", "t", (1, 200))
    ts = pose_times(T0_US - 100_000, T0_US + 500_000, rate_hz=20.0)
    tum = write_tum(tmp_path / "motion_tum.txt", ts, motion(ts))
    own, from_tum = list(RosbagDataset(path)), list(RosbagDataset(path, pose_path=tum))
    assert [s.index for s in from_tum] == [s.index for s in own] == [0, 1, 2]
    for a, b in zip(from_tum, own):
        np.testing.assert_allclose(a.points_world(), b.points_world(), rtol=0, atol=1e-6)
