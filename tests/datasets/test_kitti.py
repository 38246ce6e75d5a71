"""KITTI-style scan folders: the synthetic drive written as velodyne/*.bin|npy|ply + times.txt + poses,
read back as the M3ED reader's sweeps, scored as the same drive, and bad folders refused."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import PEAK_RSS_LIMIT_MB, REPO, cli, cli_peak_rss, read_csv
from kitti_kit import (
    CAMERA_TR,
    brute_force_pixels,
    drive_scans,
    one_line_error,
    rigid,
    sensor_points,
    truth_poses,
    write_drive_metadata,
    write_kitti_folder,
    write_kitti_poses,
    write_tum,
)
from oracles import REQUIRED, oracle

import m3ed_eval
import m3ed_eval.datasets
from m3ed_eval.datasets import open_dataset
from m3ed_eval.datasets.kitti import KittiFolderDataset
from m3ed_eval.datasets.m3ed import M3EDDataset
from m3ed_eval.datasets.ouster import make_metadata
from m3ed_eval.datasets.scan import Scan
from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.limits import MAX_CLOUD_POINTS

RUN = dict(noise="none,impulse", rays=64, max_range=20.0)
RUN_ARGS = ["--noise", "none,impulse", "--rays", "64", "--max-range", "20"]


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(data h5, its sweeps read with one pose each) of a 10-sweep 512x10 16-beam synthetic drive."""
    data, _ = synthesize(tmp_path_factory.mktemp("kitti") / "drive", scans=10, mode="512x10", beams=16, seed=5)
    return data, drive_scans(data)


# ------------------------------------------------------------------ reading


@pytest.mark.parametrize("kind, atol", [("npy", 0.0), ("ply-ascii", 0.0), ("bin", 2e-5), ("ply", 2e-5)])
def test_scans_are_the_m3ed_sweeps_points(drive, tmp_path, kind, atol):
    """Every scan holds the sweep's returns in the sensor frame (float32 kinds: to float32 rounding of
    coordinates up to ~120 m) at its ts_end, placed with the reader's pose there."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / kind, data, kind=kind, scans=sweeps, reader_poses=True)
    ds = open_dataset(folder)
    assert isinstance(ds, KittiFolderDataset) and len(ds) == len(sweeps) and ds.info is None
    scans = list(ds)
    assert ds.skipped == {} and [s.index for s in scans] == [s.index for s in sweeps]
    for got, want in zip(scans, sweeps):
        assert got.ts_start_us == got.ts_end_us == want.ts_end_us
        np.testing.assert_allclose(got.xyz[0], sensor_points(want), rtol=0, atol=atol)
        np.testing.assert_allclose(got.column_poses, np.repeat(want.column_poses[:1], got.shape[1], 0), atol=1e-12)
        np.testing.assert_allclose(got.points_world(), want.points_world(), rtol=0, atol=atol + 1e-9)


def test_calib_tr_takes_camera_poses_to_the_lidar(drive, tmp_path):
    """poses.txt holds camera poses P_i = T_world_lidar @ inv(Tr): with calib.txt the LiDAR's world
    poses are the trajectory's again; --extrinsic replaces Tr."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "cam", data, kind="npy", calib_tr=CAMERA_TR, scans=sweeps)
    ds = KittiFolderDataset(folder)
    truth = truth_poses(data, [s.ts_end_us for s in sweeps])
    np.testing.assert_allclose(ds.poses.T, truth, rtol=0, atol=1e-9)
    assert len(ds.notes) == 1 and "no deskew" in ds.notes[0]  # calib present: no identity note
    identity = tmp_path / "identity.txt"
    identity.write_text(" ".join(f"{v:g}" for v in np.eye(4).reshape(-1)))
    raw = KittiFolderDataset(folder, extrinsic=str(identity))
    np.testing.assert_allclose(raw.poses.T, truth @ np.linalg.inv(CAMERA_TR), rtol=0, atol=1e-9)


def test_tum_poses_for_a_folder_and_no_calib_is_identity_said_once(drive, tmp_path, capsys):
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "f", data, kind="bin", scans=sweeps, poses=False)
    ts = np.arange(sweeps[0].ts_end_us - 50_000, sweeps[-1].ts_end_us + 50_001, 10_000, dtype=float)
    tum = write_tum(tmp_path / "gt_tum.txt", ts, truth_poses(data, ts))
    code, out, err = cli(["run", str(folder), "--poses", str(tum), "--out", str(tmp_path / "o"), *RUN_ARGS], capsys)
    assert code == 0, err
    assert err.count("no per-point times") == 1 and err.count("identity extrinsic") == 1, err
    assert "10 scans evaluated per pass" in out
    ds = KittiFolderDataset(folder, pose_path=tum)
    want = truth_poses(data, [s.ts_end_us for s in sweeps])
    np.testing.assert_allclose([s.column_poses[0] for s in ds], want, rtol=0, atol=1e-4)  # 100 Hz lerp + slerp


# ------------------------------------------------------------------ the same drive, two sources


class M3EDAsClouds:
    """The M3ED reader's sweeps (one pose each, at ts_end) as the point clouds a KITTI folder keeps:
    the returns only, each its own column, no beam model (so no no-return rays)."""

    def __init__(self, data):
        self.ds = M3EDDataset(data, deskew=False)
        self.name, self.info, self.skipped = self.ds.name, None, {}

    def __len__(self):
        return len(self.ds)

    def input_files(self):
        return self.ds.input_files()

    def describe(self):
        return self.ds.describe()

    def __iter__(self):
        for s in self.ds:
            points = sensor_points(s)
            n = len(points)
            yield Scan(
                index=s.index,
                ts_start_us=s.ts_end_us,
                ts_end_us=s.ts_end_us,
                xyz=points[None],
                range_m=np.linalg.norm(points, axis=1)[None],
                valid=np.ones((1, n), bool),
                column_ts_us=np.full(n, float(s.ts_end_us)),
                column_poses=np.repeat(s.column_poses[:1], n, axis=0),
            )


def test_kitti_folder_scores_as_the_h5_drive_where_they_carry_the_same_data(drive, tmp_path, monkeypatch):
    """The same returns at the same poses: steps.csv byte-identical to the h5 sweeps run as clouds."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "npy", data, kind="npy", scans=sweeps, reader_poses=True)
    with pytest.warns(UserWarning) as notes:
        m3ed_eval.evaluate(folder, tmp_path / "kitti", **RUN)
    said = [str(note.message) for note in notes]
    assert len(said) == 2 and "no per-point times" in said[0] and "identity extrinsic" in said[1]  # once each
    with monkeypatch.context() as patch:
        patch.setattr(m3ed_eval.datasets, "open_dataset", lambda path, **options: M3EDAsClouds(data))
        m3ed_eval.evaluate(data, tmp_path / "h5_clouds", **RUN)
    kitti = (tmp_path / "kitti" / "steps.csv").read_bytes()
    assert kitti == (tmp_path / "h5_clouds" / "steps.csv").read_bytes()
    assert kitti.count(b"\n") == 1 + 2 * len(sweeps)


def test_deskew_is_what_the_kitti_folder_lacks(drive, tmp_path):
    """The h5 with deskew places each column at its own time; the folder puts the whole sweep at
    ts_end: points move by up to the sweep's motion (5 m/s x 0.1 s plus the turn), and the scores differ."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "npy", data, kind="npy", scans=sweeps, reader_poses=True)
    deskewed = list(M3EDDataset(data, deskew=True))
    for flat, skewed, one_pose in zip(KittiFolderDataset(folder), deskewed, sweeps):
        np.testing.assert_array_equal(skewed.valid, one_pose.valid)
        moved = np.linalg.norm(flat.points_world() - skewed.points_world(), axis=1)
        np.testing.assert_allclose(flat.points_world(), one_pose.points_world(), rtol=0, atol=1e-9)
        ranges = np.linalg.norm(sensor_points(one_pose), axis=1)
        turn_rad = 5.0 * 0.1 / 80.0 + 0.02  # yaw along the 80 m arc, and roll / pitch wobble
        assert moved.max() <= 0.5 + turn_rad * ranges.max() + 1e-6
        assert np.median(moved) > 0.05  # most points sit at another column time than ts_end
    deskew_run = m3ed_eval.evaluate(data, None, **RUN)
    with pytest.warns(UserWarning):
        kitti_run = m3ed_eval.evaluate(folder, None, **RUN)
    realized = [[r["realized"] for r in run.steps] for run in (kitti_run, deskew_run)]
    assert realized[0] != realized[1]


# ------------------------------------------------------------------ info, selection


def test_info_describes_the_folder(drive, tmp_path, capsys):
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="bin", calib_tr=CAMERA_TR, scans=sweeps)
    code, out, err = cli(["info", str(folder), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["format"] == "KITTI scan folder (velodyne/*.bin)"
    assert d["scans"] == d["selected_scans"] == d["poses"] == 10
    assert d["time_us"] == {"first": sweeps[0].ts_end_us, "last": sweeps[-1].ts_end_us}
    assert d["extrinsic"] == f"Tr of {folder / 'calib.txt'}" and d["deskew"].startswith("no")
    assert d["scans_to_evaluate"] == 10 and d["scans_outside_pose_table"] == 0
    code, out, err = cli(["info", str(folder)], capsys)
    assert code == 0 and "KITTI scan folder" in out, err


# ------------------------------------------------------------------ convert to M3ED (--metadata)

POINTS_LINE = re.compile(
    r"^points: (\d+) kept, (\d+) dropped as off the beam model, (\d+) dropped as collisions .*"
    r"error of a kept point ([0-9.]+) mm; (\d+) scans without a kept point$",
    re.MULTILINE,
)


def convert_folder(capsys, folder, out_prefix, metadata, *more) -> dict:
    """`apgame-eval convert FOLDER OUT_PREFIX --metadata JSON`: exit 0; the numbers of its points line."""
    code, out, err = cli(["convert", str(folder), str(out_prefix), "--metadata", str(metadata), *more], capsys)
    assert code == 0, err
    kept, off_model, collisions, error_mm, blank = POINTS_LINE.search(out).groups()
    return {
        "kept": int(kept),
        "off_model": int(off_model),
        "collisions": int(collisions),
        "max_error_mm": float(error_mm),
        "blank_scans": int(blank),
    }


def test_convert_round_trips_the_drive_through_its_beam_model(drive, tmp_path, capsys):
    """drive -> KITTI folder (float32 .bin, camera poses + Tr) -> convert --metadata (the drive's own)
    -> the M3ED reader: every return back in its pixel at the drive's range (float32 coordinates are
    off by at most 4 um, far inside the 1 mm range step), the same valid pixels, every column at the
    scan's times.txt time (ts_start = ts_end: nothing to deskew), each scan where the folder puts it;
    `info` reads the file as any M3ED one."""
    data, sweeps = drive
    few = sweeps[:4]
    folder = write_kitti_folder(tmp_path / "seq", data, kind="bin", calib_tr=CAMERA_TR, scans=few, reader_poses=True)
    summary = convert_folder(capsys, folder, tmp_path / "conv", write_drive_metadata(data, tmp_path / "sensor.json"))
    returns = [sensor_points(s) for s in few]
    float32_error_mm = max(np.linalg.norm(p - p.astype(np.float32), axis=1).max() for p in returns) * 1000.0
    assert summary == {
        "kept": sum(len(p) for p in returns),
        "off_model": 0,
        "collisions": 0,
        "max_error_mm": pytest.approx(float32_error_mm, abs=6e-4),  # printed to the micrometre
        "blank_scans": 0,
    }
    assert sorted(p.name for p in tmp_path.iterdir()) == ["conv_data.h5", "conv_pose_gt.h5", "sensor.json", "seq"]
    converted = M3EDDataset(tmp_path / "conv_data.h5")  # deskew on, as run's default
    got = list(converted)
    assert converted.skipped == {} and [s.index for s in got] == [s.index for s in few]
    for scan, want, placed in zip(got, few, KittiFolderDataset(folder)):
        np.testing.assert_array_equal(scan.valid, want.valid)
        np.testing.assert_array_equal(scan.range_m, want.range_m)
        np.testing.assert_allclose(scan.xyz, want.xyz, rtol=0, atol=1e-3)
        assert scan.ts_start_us == scan.ts_end_us == want.ts_end_us and np.all(scan.column_ts_us == want.ts_end_us)
        np.testing.assert_allclose(scan.column_poses, placed.column_poses[: scan.shape[1]], rtol=0, atol=1e-9)
        np.testing.assert_allclose(scan.points_world(), want.points_world(), rtol=0, atol=1e-3)
    code, out, err = cli(["info", str(tmp_path / "conv_data.h5"), "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert (d["format"], d["mode"], d["beams"], d["sweeps"], d["scans_to_evaluate"]) == (
        "M3ED HDF5",
        "512x10",
        16,
        4,
        4,
    )


def test_run_of_the_converted_folder_scores_as_the_drive_without_deskew(drive, tmp_path, capsys, monkeypatch):
    """Why `run` of the converted file and `run` of the folder cannot give one steps.csv: a KITTI
    cloud has no beam model, so the folder run samples its rays among its returns only and moves a
    noisy point along its own ray from the sensor origin, while the converted file knows every
    pixel's beam (its no-return pixels are rays too) and moves a point along its beam from the beam
    origin. Neither deskews (every column at the scan's one time), so what does hold, byte for byte:
    the converted file scores as the drive run with --no-deskew (the same ranges, LUT and poses at
    ts_end, the poses inverted twice: 1e-16 off, no voxel boundary between), and read as clouds
    (the beam model taken away) as the folder."""
    data, sweeps = drive
    few = sweeps[:4]
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=few, reader_poses=True)
    convert_folder(capsys, folder, tmp_path / "conv", write_drive_metadata(data, tmp_path / "sensor.json"))
    converted = tmp_path / "conv_data.h5"
    m3ed_eval.evaluate(converted, tmp_path / "converted", **RUN)
    m3ed_eval.evaluate(data, tmp_path / "drive", deskew=False, stop=len(few), **RUN)
    with pytest.warns(UserWarning):
        m3ed_eval.evaluate(folder, tmp_path / "folder", **RUN)
    with monkeypatch.context() as patch:
        patch.setattr(m3ed_eval.datasets, "open_dataset", lambda path, **options: M3EDAsClouds(converted))
        m3ed_eval.evaluate(converted, tmp_path / "clouds", **RUN)
    steps = {name: (tmp_path / name / "steps.csv").read_bytes() for name in ("converted", "drive", "folder", "clouds")}
    assert steps["converted"] == steps["drive"] and steps["converted"].count(b"\n") == 1 + 2 * len(few)
    assert steps["clouds"] == steps["folder"]
    assert steps["converted"] != steps["folder"]
    rows = {name: read_csv(tmp_path / name / "steps.csv") for name in ("converted", "folder")}
    same = ("noise", "step", "scan_index", "t_us", "t_s", "n_points", "n_rays")
    assert [[r[k] for k in same] for r in rows["converted"]] == [[r[k] for k in same] for r in rows["folder"]]


def hostile_cloud(scan, info, rng):
    """(cloud, counts by construction) from 1500 of one sweep's returns (sensor frame) and `info` (its
    sensor): 150 copies 5% farther along their own beam (from the beam origin: the same pixel, behind
    the return, so collisions), 10 returns turned half a column about the lidar axis (the beam model
    is symmetric about it: each lands exactly between two columns, off the model), 3 points straight
    up (far above the top beam) and 5 beyond the range field (LEGACY: 20 bits of mm, 1048 m)."""
    from m3ed_eval.datasets.ouster import xyz_lut

    direction, offset = xyz_lut(info)
    bx = info.beam_to_lidar_transform[0, 3]
    rows, cols = np.nonzero(scan.valid)
    subset = np.sort(rng.choice(len(rows), 1500, replace=False))
    rows, cols = rows[subset], cols[subset]
    returns = scan.xyz[rows, cols]
    origin = offset[rows, cols] + bx * 0.001 * direction[rows, cols]
    pick = rng.choice(len(returns), 150, replace=False)
    behind = origin[pick] + 1.05 * (returns[pick] - origin[pick])
    half = np.pi / info.w
    turn = np.array([[np.cos(half), -np.sin(half), 0], [np.sin(half), np.cos(half), 0], [0, 0, 1]])
    L = info.lidar_to_sensor_transform.copy()
    L[:3, 3] *= 0.001
    lidar = (returns[rng.choice(len(returns), 10, replace=False)] - L[:3, 3]) @ L[:3, :3]
    turned = (lidar @ turn.T) @ L[:3, :3].T + L[:3, 3]
    up = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 5.0], [0.0, -0.2, 9.0]])
    far = returns[:5] / np.linalg.norm(returns[:5], axis=1, keepdims=True) * 2000.0
    cloud = np.concatenate([returns, behind, turned, up, far])
    image = np.zeros(scan.shape)
    image[rows, cols] = scan.range_m[rows, cols]
    built = {"kept": len(returns), "off_model": 18, "collisions": 150}
    return cloud[rng.permutation(len(cloud))], built, image


def test_convert_counts_what_it_drops_as_a_brute_force_search_does(drive, tmp_path, capsys):
    """The printed counts against a cloud built to hold collisions and off-model points, and against an
    exhaustive search over all h x w beams (kitti_kit.brute_force_pixels): a point on a beam (within
    1e-4 rad, where the points built off it are 5e-3 rad or more away) whose range fits is kept unless
    a nearer one took its pixel; the kept ranges are the drive's."""
    data, sweeps = drive
    info = M3EDDataset(data).info
    cloud, built, range_m = hostile_cloud(sweeps[0], info, np.random.default_rng(7))
    pixel, angle, range_mm = brute_force_pixels(cloud, info)
    on_model = (angle < 1e-4) & (range_mm < (1 << 20) - 0.5)
    by_pixel = np.unique(pixel[on_model], return_counts=True)[1]
    brute = {"kept": len(by_pixel), "off_model": int(np.sum(~on_model)), "collisions": int(np.sum(by_pixel - 1))}
    assert brute == built
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=sweeps[:2], reader_poses=True)
    np.save(folder / "velodyne" / "000000.npy", cloud)
    summary = convert_folder(capsys, folder, tmp_path / "conv", write_drive_metadata(data, tmp_path / "sensor.json"))
    n_second = sweeps[1].n_points
    want = {"kept": brute["kept"] + n_second, "off_model": brute["off_model"], "collisions": brute["collisions"]}
    assert {k: summary[k] for k in want} == want and summary["max_error_mm"] < 0.001
    first = next(iter(M3EDDataset(tmp_path / "conv_data.h5")))
    np.testing.assert_array_equal(first.range_m, range_m)


@pytest.mark.parametrize("beams", [32, 64])
def test_convert_with_another_sensors_metadata_is_refused(drive, tmp_path, capsys, beams):
    """A 16-beam drive against a 32- or 64-beam sensor's metadata: a third to a half of its points lie
    off those beams; refused in one line naming the metadata, nothing written."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=sweeps[:2], reader_poses=True)
    other = tmp_path / "other.json"
    other.write_text(make_metadata("512x10", beams))
    line = one_line_error(
        capsys, ["convert", str(folder), str(tmp_path / "x"), "--metadata", str(other)], str(other), "off this sensor"
    )
    assert f"({beams} beams, 512x10)" in line and "nothing written" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.json", "seq"]


def test_convert_of_a_folder_without_metadata_says_what_to_pass(drive, tmp_path, capsys):
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=sweeps[:3])
    one_line_error(capsys, ["convert", str(folder), str(tmp_path / "x")], str(folder), "pass --metadata SENSOR.json")
    meta = write_drive_metadata(data, tmp_path / "sensor.json")
    argv = ["convert", str(folder), str(tmp_path / "x"), "--metadata", str(meta), "--lidar-topic", "/os/lidar"]
    one_line_error(capsys, argv, str(folder), "--lidar-topic only apply to ROS bags", "scans and poses are files")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sensor.json", "seq"]


def test_convert_keeps_clock_times_to_the_microsecond(drive, tmp_path, capsys):
    """times.txt on a clock since 1970 (1.7e9 s: stamps of 1.7e18 ns, which float64 holds to 256 ns):
    the M3ED reader reads every column back at exactly the scan's time, deskew on, so the last scan,
    at the pose table's last time, is not pushed out of it. The times are picked where t_us * 1000 ns
    alone would read back off."""
    data, sweeps = drive
    few = sweeps[:3]
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=few)
    t_us = 1_700_000_000_123_457 + 100_003 * np.arange(40)
    off = [t for t in t_us if float(np.float64(np.uint64(int(t) * 1000)) * 1e-3) != t]
    times = [int(t) for t in off[:3]]
    (folder / "times.txt").write_text("".join(f"{t / 1e6:.6f}\n" for t in times))
    convert_folder(capsys, folder, tmp_path / "conv", write_drive_metadata(data, tmp_path / "sensor.json"))
    ds = M3EDDataset(tmp_path / "conv_data.h5")
    scans = list(ds)
    assert ds.skipped == {} and [s.ts_end_us for s in scans] == times
    for scan, t in zip(scans, times):
        assert scan.ts_start_us == t and np.all(scan.column_ts_us == t)


# ------------------------------------------------------------------ bad folders


def folder_with(tmp_path, drive, kind="npy", n=3):
    data, sweeps = drive
    return write_kitti_folder(tmp_path / "bad", data, kind=kind, scans=sweeps[:n])


def test_bad_times_are_refused_with_their_line(drive, tmp_path, capsys):
    folder = folder_with(tmp_path, drive)
    times = folder / "times.txt"
    lines = times.read_text().splitlines()
    times.write_text("\n".join([lines[0], lines[2], lines[1]]) + "\n")
    one_line_error(capsys, ["info", str(folder)], f"{times}:3:", "strictly increasing")
    times.write_text("\n".join(lines[:2]) + "\n")
    one_line_error(capsys, ["info", str(folder)], str(times), "2 times for 3 scan files")
    times.write_text("\n".join([lines[0], "soon", lines[2]]) + "\n")
    one_line_error(capsys, ["info", str(folder)], f"{times}:2:", "'soon' is not a number")
    times.unlink()
    one_line_error(capsys, ["info", str(folder)], str(folder), "no times.txt")


def test_bad_scan_files_are_refused_naming_the_file(drive, tmp_path, capsys):
    folder = folder_with(tmp_path, drive, kind="bin")
    out = tmp_path / "out"
    argv = ["run", str(folder), "--out", str(out), *RUN_ARGS]
    scan = folder / "velodyne" / "000001.bin"
    scan.write_bytes(scan.read_bytes()[:-3])
    one_line_error(capsys, argv, str(scan), "not a whole number of 16-byte points")
    scan.write_bytes(b"")
    np.save(folder / "velodyne" / "000001.npy", np.zeros((5, 3)))
    one_line_error(capsys, ["info", str(folder)], "scans of several kinds (3 .bin, 1 .npy)")
    assert not out.exists()  # every file's size and header is checked before the run starts


@pytest.mark.parametrize(
    "content, fragments",
    [
        (lambda p: np.save(p, np.zeros((4, 3), np.int32)), ("int32", "float32 or float64")),
        (lambda p: np.save(p, np.zeros((4, 5))), ("(4, 5)", "(N, 3) or (N, 4)")),
        (lambda p: p.write_bytes(b"not numpy at all"), ("not a .npy array file",)),
    ],
)
def test_bad_npy_scans_are_refused(drive, tmp_path, capsys, content, fragments):
    folder = folder_with(tmp_path, drive, kind="npy")
    scan = folder / "velodyne" / "000000.npy"
    content(scan)
    one_line_error(capsys, ["run", str(folder), "--out", str(tmp_path / "o"), *RUN_ARGS], str(scan), *fragments)


def npy_header(shape) -> bytes:
    """The bytes of a .npy file's magic and header declaring float64 `shape`."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return buf.getvalue()


def write_declaring(folder, kind: str, points: int) -> Path:
    """Scan 2 of `folder` as a .npy or binary .ply declaring `points` points and holding 10."""
    if kind == "npy":
        scan = folder / "velodyne" / "000002.npy"
        scan.write_bytes(npy_header((points, 3)) + np.zeros(30).tobytes())
        return scan
    scan = folder / "velodyne" / "000002.ply"
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex {points}\nproperty float x\nproperty float y\n"
    scan.write_bytes((header + "property float z\nend_header\n").encode() + np.zeros(30, "<f4").tobytes())
    return scan


@pytest.mark.parametrize(
    "kind, message", [("npy", "1000000000 points, more than the"), ("ply", "1000000000 PLY vertices")]
)
def test_a_declared_billion_points_is_refused_before_any_allocation(drive, tmp_path, kind, message):
    folder = folder_with(tmp_path, drive, kind="ply" if kind == "ply" else "npy")
    scan = write_declaring(folder, kind, 10**9)
    code, err, peak_mb = cli_peak_rss(["run", str(folder), "--out", str(tmp_path / "o"), *RUN_ARGS])
    assert code == 2 and err.strip().count("\n") == 0 and f"{scan}: {message}" in err, err
    assert str(MAX_CLOUD_POINTS) in err and peak_mb < PEAK_RSS_LIMIT_MB
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("kind", ["npy", "ply"])
def test_a_scan_declaring_more_than_it_holds_is_refused_at_open(drive, tmp_path, capsys, kind):
    folder = folder_with(tmp_path, drive, kind="ply" if kind == "ply" else "npy")
    scan = write_declaring(folder, kind, 1000)
    argv = ["run", str(folder), "--out", str(tmp_path / "o"), *RUN_ARGS]
    one_line_error(capsys, argv, str(scan), "1000", "truncated")
    assert not (tmp_path / "o").exists()


def test_bad_ply_headers_are_refused(drive, tmp_path, capsys):
    folder = folder_with(tmp_path, drive, kind="ply")
    scan = folder / "velodyne" / "000000.ply"
    cases = {
        b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n": "binary_big_endian",
        b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n": "x, y, z",
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty list uchar int v\nend_header\n": "scalar number",
        b"no ply here": "not a PLY file",
    }
    for content, fragment in cases.items():
        scan.write_bytes(content)
        one_line_error(capsys, ["run", str(folder), "--out", str(tmp_path / "o"), *RUN_ARGS], str(scan), fragment)
    assert not (tmp_path / "o").exists()


def test_a_scan_body_its_header_does_not_describe_is_skipped_and_counted(drive, tmp_path, capsys):
    folder = folder_with(tmp_path, drive, kind="ply-ascii")
    scan = folder / "velodyne" / "000001.ply"
    header = "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
    scan.write_text(header + "end_header\n1 2 3 4 five 6\n")
    ds = KittiFolderDataset(folder)
    assert [s.index for s in ds] == [0, 2] and ds.skipped == {"unreadable_scan": 1}
    code, out, err = cli(["run", str(folder), "--out", str(tmp_path / "o"), *RUN_ARGS], capsys)
    assert code == 0, err
    assert "2 scans evaluated per pass, 1 skipped (1 unreadable scan)" in out


def test_calib_and_poses_problems(drive, tmp_path, capsys):
    folder = folder_with(tmp_path, drive)
    calib = folder / "calib.txt"
    calib.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    one_line_error(capsys, ["info", str(folder)], str(calib), "no 'Tr:' line")
    calib.write_text("Tr: 1 0 0 0 0 1 0 0 0 0 2 0\n")
    one_line_error(capsys, ["info", str(folder)], f"{calib}:1:", "not orthonormal")
    calib.unlink()
    poses = folder / "poses.txt"
    T = np.repeat(np.eye(4)[None], 3, axis=0)
    T[1, :3, 3] = [0.1, 0, 0]
    T[2, :3, :3] *= 1.01
    write_kitti_poses(poses, T)
    one_line_error(capsys, ["info", str(folder)], f"{poses}:3:", "not orthonormal")
    poses.write_text(poses.read_text().splitlines()[0] + "\n")
    one_line_error(capsys, ["info", str(folder)], str(poses), "1 KITTI poses for 3 scans", "one pose per scan")
    poses.unlink()
    one_line_error(capsys, ["info", str(folder)], str(folder), "no poses.txt", "--poses")
    one_line_error(capsys, ["info", str(folder), "--lidar-topic", "/x"], "--lidar-topic only apply to ROS bags")
    second = ["run", str(folder), "--return", "second", "--out", str(folder.parent / "second")]
    one_line_error(capsys, second, str(folder), "--return second needs an Ouster dual-return profile", "point clouds")


def test_times_text_over_its_bound_is_refused_before_it_is_read(drive, tmp_path):
    from m3ed_eval.limits import MAX_TIMES_TEXT_BYTES

    folder = folder_with(tmp_path, drive)
    with open(folder / "times.txt", "wb") as f:
        f.truncate(MAX_TIMES_TEXT_BYTES + 1)
    code, err, peak_mb = cli_peak_rss(["info", str(folder)])
    assert code == 2 and f"{folder / 'times.txt'}: {MAX_TIMES_TEXT_BYTES + 1} bytes, more than" in err, err
    assert peak_mb < PEAK_RSS_LIMIT_MB


def test_scan_folder_order_is_natural(tmp_path):
    from m3ed_eval.datasets.kitti import list_scan_files

    (tmp_path / "v").mkdir()
    for name in ("10.bin", "9.bin", "100.bin", "scan_2.bin", "scan_10.bin"):
        (tmp_path / "v" / name).write_bytes(b"")
    assert [p.name for p in list_scan_files(tmp_path / "v")] == [
        "9.bin",
        "10.bin",
        "100.bin",
        "scan_2.bin",
        "scan_10.bin",
    ]


# ------------------------------------------------------------------ cli/evaluate_with_kiss_icp.sh, cli/run_folder.sh


def run_script(name, *args, env=None):
    env = dict(os.environ, APGAME_EVAL=f"{sys.executable} -m m3ed_eval.cli", PYTHONPATH=str(REPO), **(env or {}))
    return subprocess.run(["bash", str(REPO / "cli" / name), *map(str, args)], capture_output=True, text=True, env=env)


def test_kiss_icp_script_says_what_is_missing(drive, tmp_path):
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="bin", scans=sweeps[:2])
    missing = run_script("evaluate_with_kiss_icp.sh", folder, tmp_path / "out", env={"KISS_ICP": "no_such_kiss_icp"})
    assert missing.returncode == 2
    assert missing.stderr.splitlines() == [
        "evaluate_with_kiss_icp.sh: no_such_kiss_icp: command not found; install KISS-ICP (pip install kiss-icp) "
        "or set KISS_ICP to its kiss_icp_pipeline"
    ]
    m3ed = run_script("evaluate_with_kiss_icp.sh", data, env={"KISS_ICP": "true"})
    assert m3ed.returncode == 2 and "KISS-ICP cannot read it; run apgame-eval run on it directly" in m3ed.stderr
    assert not (tmp_path / "out").exists() and not (tmp_path / "out.kiss_icp").exists()


def kiss_icp_pipeline() -> str:
    """The kiss_icp_pipeline command beside the kiss_icp package (a skip without them, an error where
    oracles are required: the test extra installs kiss-icp)."""
    oracle("kiss_icp")
    found = shutil.which("kiss_icp_pipeline") or str(Path(sys.executable).with_name("kiss_icp_pipeline"))
    if not Path(found).exists():
        message = "kiss_icp imports but its kiss_icp_pipeline command is not installed"
        if REQUIRED:
            pytest.fail(message)
        pytest.skip(message)
    return found


@pytest.mark.oracle
def test_kiss_icp_end_to_end_on_a_60_scan_drive(tmp_path):
    """KISS-ICP's poses of a 60-scan synthetic drive (32 beams) stay within 0.5 m of the truth, and
    the run with them has mean errors within 10% of the run with the true poses."""
    kiss = kiss_icp_pipeline()
    data, _ = synthesize(tmp_path / "drive", scans=60, mode="1024x10", beams=32, seed=1)
    folder = write_kitti_folder(tmp_path / "kitti", data, kind="bin")
    proc = run_script(
        "evaluate_with_kiss_icp.sh", folder, tmp_path / "kiss", "--", "--noise", "none", env={"KISS_ICP": kiss}
    )
    assert proc.returncode == 0, proc.stderr
    ds = KittiFolderDataset(folder)
    kiss_poses = KittiFolderDataset(folder, pose_path=tmp_path / "kiss.kiss_icp" / "poses_kitti.txt").poses.T
    truth = truth_poses(data, ds.ts_us)
    np.testing.assert_allclose(ds.poses.T, truth, rtol=0, atol=1e-9)
    aligned = truth[:1] @ kiss_poses  # KISS-ICP's world is the first scan's LiDAR frame
    assert np.linalg.norm(aligned[:, :3, 3] - truth[:, :3, 3], axis=1).max() < 0.5
    code = subprocess.run(
        [
            sys.executable,
            "-m",
            "m3ed_eval.cli",
            "-q",
            "run",
            str(folder),
            "--noise",
            "none",
            "--out",
            str(tmp_path / "gt"),
        ],
        capture_output=True,
        text=True,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    ).returncode
    assert code == 0
    with_truth = {r["learner"]: float(r["mae"]) for r in read_csv(tmp_path / "gt" / "summary.csv")}
    with_kiss = {r["learner"]: float(r["mae"]) for r in read_csv(tmp_path / "kiss" / "summary.csv")}
    for learner in ("baseline", "apg"):
        assert abs(with_kiss[learner] - with_truth[learner]) <= 0.1 * with_truth[learner], (
            learner,
            with_kiss,
            with_truth,
        )


def test_run_folder_picks_up_kitti_folders(drive, tmp_path):
    data, sweeps = drive
    root = tmp_path / "recordings"
    write_kitti_folder(root / "seq_a", data, kind="bin", scans=sweeps[:3])
    write_kitti_folder(root / "seq_b", data, kind="npy", scans=sweeps[:2])
    proc = run_script("run_folder.sh", root, tmp_path / "out", "--rays", "16", "--max-range", "15", "--noise", "none")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "2 sequences: 2 succeeded, 0 failed"
    for name, steps in (("seq_a", 3), ("seq_b", 2)):
        assert len(read_csv(tmp_path / "out" / name / "steps.csv")) == steps


def test_batch_manifest_takes_kitti_folders_by_glob(drive, tmp_path):
    from m3ed_eval.batch import run_batch

    data, sweeps = drive
    write_kitti_folder(tmp_path / "kitti" / "seq_a", data, kind="bin", scans=sweeps[:3])
    write_kitti_folder(tmp_path / "kitti" / "seq_b", data, kind="ply", scans=sweeps[:2])
    manifest = tmp_path / "batch.toml"
    manifest.write_text('[defaults]\nrays = 16\nmax_range = 15.0\nnoise = ["none"]\n[[sequence]]\ndata = "kitti/*"\n')
    run_batch(manifest, tmp_path / "out", quiet=True, echo=lambda text: None)
    steps = {str(p.relative_to(tmp_path / "out")): len(read_csv(p)) for p in (tmp_path / "out").rglob("steps.csv")}
    assert steps == {"seq_a/none/seed0/steps.csv": 3, "seq_b/none/seed0/steps.csv": 2}, steps


def test_extrinsic_file_is_bounded_and_regular(drive, tmp_path, capsys):
    from m3ed_eval.limits import MAX_CALIB_BYTES

    folder = folder_with(tmp_path, drive)
    big = tmp_path / "extrinsic.txt"
    with open(big, "wb") as f:
        f.truncate(MAX_CALIB_BYTES + 1)
    one_line_error(capsys, ["info", str(folder), "--extrinsic", str(big)], str(big), "bytes, more than the")
    fifo = tmp_path / "extrinsic.fifo"
    os.mkfifo(fifo)
    one_line_error(capsys, ["info", str(folder), "--extrinsic", str(fifo)], str(fifo), "a FIFO")


def test_config_json_names_the_folder_files_once(drive, tmp_path, capsys):
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="bin", calib_tr=CAMERA_TR, scans=sweeps[:3])
    code, _, err = cli(["run", str(folder), "--out", str(tmp_path / "o"), *RUN_ARGS], capsys)
    assert code == 0, err
    records = json.loads((tmp_path / "o" / "config.json").read_text())["input_files"]
    scans_bytes = sum(p.stat().st_size for p in (folder / "velodyne").iterdir())
    assert [(r["path"], r["size_bytes"]) for r in records] == [
        (str(folder / "velodyne"), scans_bytes),
        *((str(folder / name), (folder / name).stat().st_size) for name in ("times.txt", "poses.txt", "calib.txt")),
    ]


def test_cloud_pixels_inverts_the_decoders_lut(tmp_path):
    """Every pixel of a sensor with a beam origin off the lidar axis in z, a tilted lidar_to_sensor,
    8 mm range steps (RNG15) and a column window, at random ranges, through the decoder's LUT: each
    point back at its pixel and range; the columns outside the window off the model (no sensor
    measures there)."""
    from m3ed_eval.datasets.kitti import cloud_pixels
    from m3ed_eval.datasets.ouster import parse_metadata, xyz_lut

    meta = json.loads(make_metadata("1024x10", 32, profile="RNG15_RFL8_NIR8"))
    meta["beam_to_lidar_transform"][11] = 5.0  # z offset of the beam origin, mm
    tilt, yaw = np.radians(3.0), np.radians(170.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    R = R @ np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    meta["lidar_to_sensor_transform"] = rigid(R, [10.0, -5.0, 40.0]).reshape(-1).tolist()
    meta["data_format"]["column_window"] = [100, 899]
    info = parse_metadata(json.dumps(meta))
    rng = np.random.default_rng(11)
    range_mm = rng.integers(60, 10_000, size=(info.h, info.w)) * 8
    direction, offset = xyz_lut(info)
    points = (range_mm[..., None] * 0.001 * direction + offset).reshape(-1, 3)
    cloud = cloud_pixels(points, info)
    inside = np.zeros(info.w, bool)
    inside[100:900] = True
    np.testing.assert_array_equal(cloud.range_mm, np.where(inside[None, :], range_mm, 0))
    assert (cloud.kept, cloud.off_model, cloud.collisions) == (info.h * 800, info.h * 224, 0)
    assert cloud.max_error_mm < 1e-6


def test_a_mode_of_twice_the_columns_of_the_same_beams_fits_every_second_column(drive):
    """The drive's 512x10 clouds against its sensor's beams at 1024x10 (make_metadata: the same
    serial, the same beams): column j's encoder angle is column 2j's, so every point is kept there
    and the odd columns stay without returns."""
    from m3ed_eval.datasets.kitti import cloud_pixels
    from m3ed_eval.datasets.ouster import parse_metadata

    data, sweeps = drive
    info = parse_metadata(make_metadata("1024x10", 16))
    np.testing.assert_array_equal(info.beam_altitude_angles, M3EDDataset(data).info.beam_altitude_angles)
    cloud = cloud_pixels(sensor_points(sweeps[0]), info)
    assert (cloud.kept, cloud.off_model, cloud.collisions) == (sweeps[0].n_points, 0, 0)
    np.testing.assert_array_equal(cloud.range_mm[:, ::2], np.rint(sweeps[0].range_m * 1000))
    assert not cloud.range_mm[:, 1::2].any()


def test_a_scan_without_returns_keeps_its_place_as_a_blank_sweep(drive, tmp_path, capsys):
    """A scan of no-return points (all at the origin) becomes all-zero packets that the M3ED reader
    skips, as the folder reader skips the scan, so the other sweeps keep their indices; a folder of
    nothing but such scans is refused in one line, nothing written."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=sweeps[:3], reader_poses=True)
    np.save(folder / "velodyne" / "000001.npy", np.zeros((20, 3)))
    meta = write_drive_metadata(data, tmp_path / "sensor.json")
    summary = convert_folder(capsys, folder, tmp_path / "conv", meta)
    assert summary["blank_scans"] == 1 and summary["kept"] == sweeps[0].n_points + sweeps[2].n_points
    ds = M3EDDataset(tmp_path / "conv_data.h5")
    assert [s.index for s in ds] == [0, 2] and ds.skipped == {"no_valid_columns": 1}
    folder_ds = KittiFolderDataset(folder)
    assert [s.index for s in folder_ds] == [0, 2] and folder_ds.skipped == {"empty_cloud": 1}
    for name in ("000000.npy", "000002.npy"):
        np.save(folder / "velodyne" / name, np.zeros((20, 3)))
    one_line_error(
        capsys,
        ["convert", str(folder), str(tmp_path / "x"), "--metadata", str(meta)],
        str(folder),
        "no scan holds a point",
    )
    assert not list(tmp_path.glob("x_*"))


@pytest.mark.parametrize("command", ["convert", "run", "info"])
def test_times_microsecond_stamps_cannot_hold_are_refused(drive, tmp_path, capsys, command):
    """A times.txt past microsecond stamps (1e13 s: 1e19 us, over 2**62): one line naming the file and
    line, from every command that reads the folder (run once wrote a 20-digit t_us)."""
    data, sweeps = drive
    folder = write_kitti_folder(tmp_path / "seq", data, kind="npy", scans=sweeps[:2])
    (folder / "times.txt").write_text("1.0\n1e13\n")
    argv = {
        "convert": [
            "convert",
            str(folder),
            str(tmp_path / "x"),
            "--metadata",
            str(write_drive_metadata(data, tmp_path / "m.json")),
        ],
        "run": ["run", str(folder), "--out", str(tmp_path / "x_out")],
        "info": ["info", str(folder)],
    }[command]
    one_line_error(capsys, argv, f"{folder / 'times.txt'}:2: time 10000000000000 s", "cannot hold")
    assert not list(tmp_path.glob("x_*"))


def test_ouster_sdk_reads_the_converted_packets_as_the_folders_points(drive, tmp_path, capsys, sdk):
    """Independent of our decoder: ouster-sdk's own packet reading and XYZLut of the converted file
    give back each scan's .bin points (float32) to within 0.01 mm, every column at the scan's time."""
    import h5py
    from oracles import sdk_decode

    data, sweeps = drive
    few = sweeps[:3]
    folder = write_kitti_folder(tmp_path / "seq", data, kind="bin", scans=few, reader_poses=True)
    metadata = write_drive_metadata(data, tmp_path / "sensor.json")
    convert_folder(capsys, folder, tmp_path / "conv", metadata)
    si = sdk.SensorInfo(metadata.read_text())
    lut = sdk.XYZLut(si)
    times_ns = np.round(np.loadtxt(folder / "times.txt") * 1e9)
    with h5py.File(tmp_path / "conv_data.h5", "r") as f:
        assert f["ouster/data"].shape[0] == len(few)
        for i in range(len(few)):
            frame = sdk_decode(si, f["ouster/data"][i])
            ranges = frame.field("RANGE")
            got = lut(ranges)[ranges > 0]
            want = np.fromfile(folder / "velodyne" / f"{i:06d}.bin", "<f4").reshape(-1, 4)[:, :3].astype(np.float64)
            assert len(got) == len(want)
            got, want = got[np.lexsort(got.T)], want[np.lexsort(want.T)]
            assert np.abs(got - want).max() < 1e-5
            assert np.all(np.abs(frame.timestamp.astype(np.float64) - times_ns[i]) < 1e3)
