"""ROS bag input: packet bags against the HDF5 path, PointCloud2 time conventions, pose sources,
TF chains, `convert`, and bad input through the CLI. Every bag is written with rosbags (bag_kit)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from bag_kit import (
    EPOCH_US,
    EXTRINSIC,
    FLOAT32,
    LAYOUTS,
    METADATA_TOPIC,
    PACKET_TOPIC,
    T0_US,
    Bag,
    bag_path,
    column_time_ns,
    declarations,
    make_cloud,
    motion,
    pose_times,
    rewrite_with_fields,
    rot_z,
    sqlite_bag_to_mcap,
    strip_definitions,
    write_cloud_bag,
    write_packet_bag,
)
from cli_helpers import cli, read_csv

from m3ed_eval.datasets import open_dataset
from m3ed_eval.datasets.m3ed import M3EDDataset, read_pose_table
from m3ed_eval.datasets.poses import invert_rigid
from m3ed_eval.datasets.rosbag import RosbagDataset
from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.errors import InputError

# ----------------------------------------------------------------------------- packet bags


@pytest.fixture(scope="module")
def synth_seqs(tmp_path_factory):
    out = {}
    for profile in ("LEGACY", "RNG19_RFL8_SIG16_NIR16"):
        root = tmp_path_factory.mktemp(profile.lower()[:6])
        data, poses = synthesize(root / "seq", scans=4, mode="512x10", beams=16, profile=profile, seed=3)
        with h5py.File(data, "r") as f:
            packets = f["/ouster/data"][()]
            meta = f["/ouster/metadata"][()]
            meta = meta.decode() if isinstance(meta, bytes) else str(meta)
        with h5py.File(poses, "r") as f:
            ts_us, T = f["ts"][()], invert_rigid(f["Ln_T_L0"][()])
        out[profile] = dict(data=data, poses=poses, packets=packets, metadata=meta, pose_ts=ts_us, pose_T=T)
    return out


def assert_same_scans(got, want, atol=1e-9):
    assert [s.index for s in got] == [s.index for s in want]
    for a, b in zip(got, want):
        assert (a.ts_start_us, a.ts_end_us) == (b.ts_start_us, b.ts_end_us)
        np.testing.assert_array_equal(a.column_ts_us, b.column_ts_us)
        np.testing.assert_array_equal(a.valid, b.valid)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.range_m, b.range_m)
        np.testing.assert_allclose(a.points_world(), b.points_world(), rtol=0, atol=atol)
        np.testing.assert_allclose(a.column_poses, b.column_poses, rtol=0, atol=atol)


@pytest.mark.parametrize(
    "version, profile, msgtype, pose_kind, strip",
    [
        ("ros1", "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", False),
        ("ros2", "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", True),
        ("ros2", "RNG19_RFL8_SIG16_NIR16", "ouster_sensor_msgs/msg/PacketMsg", "tf", True),
    ],
)
def test_packet_bag_matches_hdf5(tmp_path, synth_seqs, version, profile, msgtype, pose_kind, strip):
    seq = synth_seqs[profile]
    path = write_packet_bag(bag_path(tmp_path, version), version, seq, profile, msgtype, pose_kind)
    if strip:  # the metadata String keeps its definition: rosbags then reads none of the defaults
        strip_definitions(
            path, msgtype, "nav_msgs/msg/Odometry" if pose_kind == "odometry" else "tf2_msgs/msg/TFMessage"
        )
    ds = open_dataset(path)
    assert isinstance(ds, RosbagDataset)
    want = list(M3EDDataset(seq["data"]))
    assert len(ds) == len(want) == 4
    assert ds.info.profile == profile and ds.info.w == 512 and ds.info.h == 16
    got = list(ds)
    assert ds.skipped == {}
    assert_same_scans(got, want)
    d = ds.describe()
    assert d["lidar_topic"].startswith(PACKET_TOPIC) and d["sweeps"] == 4
    assert set(d["topics"]) == {
        PACKET_TOPIC,
        METADATA_TOPIC,
        "/os_node/imu_packets",
        "/odom" if pose_kind == "odometry" else "/tf",
    }


def test_packet_bag_mcap_storage(tmp_path, synth_seqs):
    seq = synth_seqs["LEGACY"]
    src = write_packet_bag(tmp_path / "sq", "ros2", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    path = sqlite_bag_to_mcap(src, tmp_path / "mc")
    ds = RosbagDataset(path)
    assert ds.format == "ROS 2 bag (mcap)"
    assert_same_scans(list(ds), list(M3EDDataset(seq["data"])))
    assert len(list(RosbagDataset(path / "mc.mcap"))) == 4  # the storage file names its folder


def test_packet_bag_incomplete_sweeps_and_selection(tmp_path, synth_seqs):
    seq = synth_seqs["LEGACY"]
    # The bag starts mid-sweep 0 (its first 3 packets missing) and loses one packet of sweep 2.
    drop = {(0, 0), (0, 1), (0, 2), (2, 17)}
    path = write_packet_bag(tmp_path / "gaps.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", drop)
    ds = RosbagDataset(path)
    got = list(ds)
    want = [s for s in M3EDDataset(seq["data"]) if s.index in (1, 3)]
    assert ds.skipped == {"incomplete_sweep": 2}
    assert_same_scans(got, want)
    sub = RosbagDataset(path, start=1, step=2)
    assert len(sub) == 2
    assert [s.index for s in sub] == [1, 3]
    no_deskew = list(RosbagDataset(path, deskew=False, start=1, stop=2))
    ref = [s for s in M3EDDataset(seq["data"], deskew=False) if s.index == 1]
    assert_same_scans(no_deskew, ref)


def test_packet_bag_short_packet_is_skipped_not_fatal(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    # sweep 1 loses packet 9 to a truncated message, sweep 2 its packet 30 to a 5-byte one
    short = {(1, 9): seq["packets"][1, 9][:100], (2, 30): np.arange(5, dtype=np.uint8)}
    path = write_packet_bag(tmp_path / "short.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry",
                            replace=short)  # fmt: skip
    ds = RosbagDataset(path)
    assert len(ds) == 4
    got = list(ds)
    assert ds.skipped == {"bad_packet": 2} and ds.bad_packets == 2
    assert_same_scans(got, [s for s in M3EDDataset(seq["data"]) if s.index in (0, 3)])
    code, _, err = cli(["info", str(path)], capsys)
    assert code == 0, err


def test_empty_pointcloud2_is_skipped_and_counted(tmp_path, capsys):
    rng = np.random.default_rng(2)
    path = tmp_path / "empty.bag"
    dtype = np.dtype(LAYOUTS["t"][0])
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 50_000, T0_US + 400_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        bag.cloud("/points", T0_US, "os_sensor", np.zeros((1, 0), dtype), LAYOUTS["t"][1])  # width 0 first
        cloud, valid, truth, _ = make_cloud("t", T0_US + 100_000, 1, 30, rng)
        bag.cloud("/points", T0_US + 100_000, "os_sensor", cloud, LAYOUTS["t"][1])
        bag.cloud("/points", T0_US + 200_000, "os_sensor", np.zeros((0, 0), dtype), LAYOUTS["t"][1])
    code, _, err = cli(["info", str(path)], capsys)
    assert code == 0, err
    ds = RosbagDataset(path)
    scans = list(ds)
    assert [s.index for s in scans] == [1] and ds.skipped == {"empty_cloud": 2}
    np.testing.assert_allclose(scans[0].points_world(), truth, rtol=0, atol=1e-8)


def test_clouds_in_reversed_time_order_are_skipped_and_counted(tmp_path):
    rng = np.random.default_rng(4)
    path = tmp_path / "back.bag"
    headers = [T0_US, T0_US + 200_000, T0_US + 100_000, T0_US + 300_000]  # the third goes back in time
    truths = []
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 50_000, T0_US + 500_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        for k, h_us in enumerate(headers):
            cloud, _, truth, _ = make_cloud("t", h_us, 1, 30, rng)
            bag.cloud("/points", h_us, "os_sensor", cloud, LAYOUTS["t"][1], bag_t_us=T0_US + 100_000 * k)
            truths.append(truth)
    ds = RosbagDataset(path)
    scans = list(ds)
    assert [s.index for s in scans] == [0, 1, 3] and ds.skipped == {"time_reversed": 1}
    for scan in scans:
        np.testing.assert_allclose(scan.points_world(), truths[scan.index], rtol=0, atol=1e-8)


def test_packet_bag_sensor_clock_not_on_ros_time(tmp_path, synth_seqs):
    """A sensor counting from power-on: column times keep their spacing, moved to the receive
    time of each sweep's first packet, so they land on the ROS clock of the poses."""
    seq = synth_seqs["LEGACY"]
    shift_us = 1_600_000_000_000_000
    path = write_packet_bag(tmp_path / "boot.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry",
                            ros_minus_sensor_us=shift_us)  # fmt: skip
    ds = RosbagDataset(path)
    got = list(ds)
    want = list(M3EDDataset(seq["data"]))
    assert len(got) == len(want) == 4 and ds.skipped == {}
    assert ds.clock.startswith("bag receive time")
    for a, b in zip(got, want):
        np.testing.assert_allclose(a.column_ts_us - shift_us, b.column_ts_us, rtol=0, atol=0.5)
        assert abs(a.ts_start_us - shift_us - b.ts_start_us) <= 1
        # 0.25 us time quantisation at ROS epoch times, at a few m/s: well under 1e-5 m.
        np.testing.assert_allclose(a.points_world(), b.points_world(), rtol=0, atol=1e-5)


def test_packet_bag_with_metadata_file_and_pose_file(tmp_path, synth_seqs):
    seq = synth_seqs["LEGACY"]
    path = tmp_path / "bare.bag"
    with Bag(path, "ros1") as bag:
        for sweep in seq["packets"]:
            for packet in sweep:
                bag.packet("/ouster/packets", "ouster_ros/msg/PacketMsg", column_time_ns(packet, "LEGACY"), packet)
    with pytest.raises(InputError, match="needs the sensor metadata"):
        RosbagDataset(path)
    meta = tmp_path / "meta.json"
    meta.write_text(seq["metadata"])
    ds = RosbagDataset(path, metadata_path=meta, pose_path=seq["poses"])
    assert_same_scans(list(ds), list(M3EDDataset(seq["data"])))
    assert meta in ds.input_files() and Path(seq["poses"]) in ds.input_files()
    fifo = tmp_path / "fifo.json"  # opening a FIFO would block until someone writes to it
    os.mkfifo(fifo)
    with pytest.raises(InputError, match=f"{fifo}: a FIFO, not a regular file"):
        RosbagDataset(path, metadata_path=fifo, pose_path=seq["poses"])


def test_convert_round_trip(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    path = write_packet_bag(tmp_path / "drive.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    prefix = tmp_path / "out" / "drive"
    code, out, err = cli(["convert", str(path), str(prefix)], capsys)
    assert code == 0, err
    data, poses = Path(f"{prefix}_data.h5"), Path(f"{prefix}_pose_gt.h5")
    assert out.splitlines() == [
        f"wrote {data} (4 sweeps as in the bag, 0 incomplete ones kept blank)",
        f"wrote {poses} ({len(seq['pose_ts'])} poses from /odom (nav_msgs/Odometry), in the bag's world frame)",
    ]
    # Byte for byte the synthetic M3ED file's packets and sweep times.
    with h5py.File(data, "r") as f, h5py.File(seq["data"], "r") as g:
        np.testing.assert_array_equal(f["/ouster/data"][()], g["/ouster/data"][()])
        np.testing.assert_array_equal(f["/ouster/ts_start"][()], g["/ouster/ts_start"][()])
        np.testing.assert_array_equal(f["/ouster/ts_end"][()], g["/ouster/ts_end"][()])
    # The poses in the bag's world (the synthetic drive's), at the bag's stamps (Odometry rounds
    # the stamps to ns and the rotations through quaternions).
    with h5py.File(poses, "r") as f:
        assert f["Ln_T_L0"].shape == (len(seq["pose_ts"]), 4, 4)
        np.testing.assert_allclose(f["ts"][()], seq["pose_ts"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(read_pose_table(poses).T, seq["pose_T"], rtol=0, atol=1e-9)
    # Every scan of the converted file is the bag's, to the bit: points, ranges, column times, poses.
    for deskew in (True, False):
        assert_same_scans(list(M3EDDataset(data, deskew=deskew)), list(RosbagDataset(path, deskew=deskew)), atol=0)


def steps_after(args, capsys) -> bytes:
    code, err = run_cli(["run", *args], capsys)
    assert code == 0, err
    return (Path(args[args.index("--out") + 1]) / "steps.csv").read_bytes()


@pytest.mark.parametrize(
    "version, profile, msgtype, pose_kind, drop, deskew",
    [
        ("ros1", "LEGACY", "ouster_ros/msg/PacketMsg", "odometry", {(1, 7)}, "--deskew"),
        ("ros2", "RNG19_RFL8_SIG16_NIR16", "ouster_sensor_msgs/msg/PacketMsg", "tf", set(), "--no-deskew"),
    ],
)
def test_run_on_a_converted_bag_gives_the_bags_steps_byte_for_byte(
    tmp_path, synth_seqs, capsys, version, profile, msgtype, pose_kind, drop, deskew
):
    """convert then run = run on the bag: the same steps.csv bytes, an incomplete sweep (kept blank,
    so that scan indices and their random streams agree) and a moving world frame included."""
    bag = write_packet_bag(bag_path(tmp_path, version), version, synth_seqs[profile], profile, msgtype, pose_kind, drop)
    options = ["--noise", "none,gaussian,impulse", "--rays", "96", "--max-range", "25", "--seed", "4", deskew]
    code, err = run_cli(["convert", str(bag), str(tmp_path / "conv" / "drive")], capsys)
    assert code == 0, err
    from_bag = steps_after([str(bag), "--out", str(tmp_path / "bag"), *options], capsys)
    converted = steps_after([str(tmp_path / "conv" / "drive_data.h5"), "--out", str(tmp_path / "h5"), *options], capsys)
    assert converted == from_bag
    rows = from_bag.decode().splitlines()
    scans = {row.split(",")[2] for row in rows[1:]}
    assert rows[0].split(",")[2] == "scan_index" and scans == ({"0", "2", "3"} if drop else {"0", "1", "2", "3"})


@pytest.mark.parametrize("convention", ["t", "time", "timestamp", "timestamp_ns", "header"])
@pytest.mark.parametrize("shape", [(4, 64), (1, 300)], ids=["organised", "unorganised"])
def test_pointcloud2_time_conventions(tmp_path, convention, shape):
    version = "ros2" if convention in ("t", "timestamp") else "ros1"
    path, truths = write_cloud_bag(bag_path(tmp_path, version), version, convention, shape)
    ds = RosbagDataset(path)
    assert ds.info is None and len(ds) == 3
    scans = list(ds)
    assert ds.skipped == {} and [s.index for s in scans] == [0, 1, 2]
    for scan, (valid, truth, t_us) in zip(scans, truths):
        assert scan.extra["time_field"] == convention.split("_")[0]
        if shape[0] > 1:
            assert scan.shape == shape
            np.testing.assert_array_equal(scan.valid, valid)
        else:
            assert scan.shape == (1, int(valid.sum()))  # NaN and zero points dropped
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=1e-8)
        cols = np.nonzero(scan.valid)[1]
        np.testing.assert_allclose(scan.column_ts_us[cols], t_us, rtol=0, atol=1e-3)
        np.testing.assert_allclose(scan.range_m[scan.valid], np.linalg.norm(scan.xyz[scan.valid], axis=-1), rtol=1e-12)
        # Noise moves a point along its ray: half the range is half the vector.
        half = scan.with_ranges(scan.range_m * 0.5)
        np.testing.assert_allclose(half.xyz[scan.valid], scan.xyz[scan.valid] * 0.5, rtol=1e-12)


@pytest.mark.parametrize("convention", ["t", "timestamp", "timestamp_ns"])
def test_pointcloud2_at_ros_epoch_times(tmp_path, convention):
    """At real ROS stamps, times quantise to 0.25 us: points stay within 2e-5 m of the truth."""
    path, truths = write_cloud_bag(tmp_path / "epoch.bag", "ros1", convention, (1, 300), t0_us=EPOCH_US)
    scans = list(RosbagDataset(path))
    assert len(scans) == 3
    for scan, (_, truth, _) in zip(scans, truths):
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=2e-5)


def test_pointcloud2_per_pixel_times_keep_each_point_time(tmp_path):
    path, truths = write_cloud_bag(tmp_path / "stagger.bag", "ros1", "t", (4, 64), per_pixel=True)
    scans = list(RosbagDataset(path))
    for scan, (valid, truth, _) in zip(scans, truths):
        assert scan.shape == (1, int(valid.sum())) and not scan.extra["organised"]
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=1e-8)


def test_pointcloud2_no_deskew_uses_end_pose(tmp_path):
    path, truths = write_cloud_bag(tmp_path / "nd.bag", "ros1", "t", (1, 200))
    for scan, (_, _, t_us) in zip(RosbagDataset(path, deskew=False), truths):
        expected = motion(np.ceil(t_us.max()))[0]
        np.testing.assert_allclose(scan.column_poses, np.broadcast_to(expected, scan.column_poses.shape), atol=1e-9)


# ----------------------------------------------------------------------------- pose sources


@pytest.mark.parametrize("source", ["tf_chain", "odometry_base", "pose_cov_base"])
def test_chain_with_static_extrinsic_matches_closed_form(tmp_path, source):
    path, truths = write_cloud_bag(tmp_path / source, "ros2", "t", (1, 150), pose=source)
    extrinsic = None
    if source == "odometry_base":
        extrinsic = tmp_path / "extrinsic.txt"
        np.savetxt(extrinsic, EXTRINSIC)
    elif source == "pose_cov_base":
        extrinsic = tmp_path / "extrinsic.npy"
        np.save(extrinsic, EXTRINSIC)
    ds = RosbagDataset(path, extrinsic=extrinsic)
    if source == "tf_chain":
        assert ds.world_frame == "odom"  # the root of os_sensor's tree
        assert "odom -> os_sensor" in ds.pose_source
    scans = list(ds)
    assert len(scans) == 3
    for scan, (_, truth, t_us) in zip(scans, truths):
        np.testing.assert_allclose(scan.column_poses, motion(t_us), rtol=0, atol=1e-9)
        np.testing.assert_allclose(scan.points_world(), truth, rtol=0, atol=1e-8)


def test_bad_extrinsic(tmp_path):
    path, _ = write_cloud_bag(tmp_path / "e.bag", "ros1", "t", (1, 20), n_clouds=1)
    bad = tmp_path / "e.txt"
    bad.write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n")
    with pytest.raises(InputError, match="expected 16 numbers"):
        RosbagDataset(path, extrinsic=bad)
    with pytest.raises(InputError, match="not a rigid transform"):
        RosbagDataset(path, extrinsic=np.diag([2.0, 1.0, 1.0, 1.0]))


def test_tf_two_dynamic_links_and_named_world(tmp_path):
    """map -> odom (dynamic, 7 Hz, a fixed offset), odom -> base_link (dynamic, 50 Hz, moving),
    base_link -> os_sensor (static); a decoy frame hangs off map."""
    rng = np.random.default_rng(1)
    map_T_odom = np.eye(4)
    map_T_odom[:3, :3] = rot_z(-0.7)
    map_T_odom[:3, 3] = [100.0, -20.0, 3.0]
    header = T0_US
    path = tmp_path / "chain"
    with Bag(path, "ros2") as bag:
        for t_us in pose_times(header - 300_000, header + 400_000, 7.0):
            bag.tf("/tf", t_us, [("map", "odom", map_T_odom), ("map", "decoy", np.eye(4))])
        for t_us in pose_times(header - 100_000, header + 300_000, 50.0):
            bag.tf("/tf", t_us, [("odom", "base_link", motion(t_us)[0] @ invert_rigid(EXTRINSIC))])
        bag.tf("/tf_static", header - 200_000, [("base_link", "os_sensor", EXTRINSIC)])
        cloud, valid, _, t_us = make_cloud("t", header, 1, 100, rng)
        bag.cloud("/points", header, "os_sensor", cloud, LAYOUTS["t"][1])
    for world, expected_left in (("map", map_T_odom), ("odom", np.eye(4))):
        scan = next(iter(RosbagDataset(path, world_frame=world)))
        np.testing.assert_allclose(scan.column_poses, expected_left @ motion(t_us), rtol=0, atol=1e-9)
    with pytest.raises(InputError, match="no frame 'nowhere'"):
        RosbagDataset(path, world_frame="nowhere")


def tf_cloud_bag(path, links_at, static_links=()):
    """A cloud on os_sensor with /tf holding links_at(t_us) at 50 Hz and /tf_static static_links."""
    rng = np.random.default_rng(6)
    with Bag(path, "ros2") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.tf("/tf", t_us, links_at(t_us))
        if static_links:
            bag.tf("/tf_static", T0_US - 30_000, list(static_links))
        cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    return path


def moving_sensor(t_us):
    return [("world", "os_sensor", motion(t_us)[0])]


def test_tf_frame_with_two_parents_or_a_cycle_is_refused(tmp_path, capsys):
    offset = np.eye(4)
    offset[:3, 3] = [21.0, 0.0, 0.0]

    def reparented(t_us):  # world's child until T0, then map's
        return moving_sensor(t_us) if t_us < T0_US else [("map", "os_sensor", motion(t_us)[0])]

    def chain_to_sensor(t_us):
        return [("a", "b", offset), ("b", "os_sensor", offset)]

    mutual = [("os_sensor", "x", offset), ("x", "os_sensor", np.eye(4))]  # the case, beside world
    cases = {
        "mutual": (moving_sensor, mutual, "two parents", ("'world' (on /tf)", "'x' (on /tf_static)")),
        "reparented": (reparented, (), "two parents", ("'world'", "'map'")),
        "cycle": (chain_to_sensor, [("os_sensor", "a", offset)], "cycle", ("a -> b -> os_sensor -> a",)),
    }
    for name, (links_at, static_links, problem, fragments) in cases.items():
        path = tf_cloud_bag(tmp_path / name, links_at, static_links)
        for cmd in (["info", str(path)], ["run", str(path), "--out", str(tmp_path / f"out_{name}")]):
            code, err = run_cli(cmd, capsys)
            assert_one_line_error(code, err, str(path), "os_sensor", problem, *fragments)
        assert not (tmp_path / f"out_{name}" / "steps.csv").exists()
    # Re-publishing a link under the same parent, on /tf over time and on /tf_static, is a tree.
    path = tf_cloud_bag(tmp_path / "same", moving_sensor, [("world", "os_sensor", motion(T0_US)[0])])
    assert len(list(RosbagDataset(path))) == 1


def test_scans_outside_pose_table_are_skipped(tmp_path):
    rng = np.random.default_rng(2)
    path = tmp_path / "short.bag"
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.pose_stamped("/pose", t_us, motion(t_us)[0])
        for k in range(3):  # the third cloud ends after the last pose
            cloud, *_ = make_cloud("t", T0_US + 60_000 * k, 1, 50, rng)
            bag.cloud("/points", T0_US + 60_000 * k, "os_sensor", cloud, LAYOUTS["t"][1])
    ds = RosbagDataset(path)
    assert [s.index for s in ds] == [0, 1]
    assert ds.skipped == {"outside_pose_table": 1}


# ----------------------------------------------------------------------------- topic choice and bad input


def run_cli(args, capsys) -> tuple[int, str]:
    code, _, err = cli(args, capsys)
    return code, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("apgame-eval: error:")
    for frag in fragments:
        assert frag in lines[0], lines[0]
    return lines[0]


def two_cloud_bag(path):
    rng = np.random.default_rng(3)
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        for topic in ("/front/points", "/rear/points"):
            cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
            bag.cloud(topic, T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    return path


def test_two_lidar_candidates(tmp_path, capsys):
    path = two_cloud_bag(tmp_path / "two.bag")
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "several LiDAR topics", "/front/points", "/rear/points", "--lidar-topic")
    ds = RosbagDataset(path, lidar_topic="/rear/points")
    assert ds.lidar_topic == "/rear/points" and len(list(ds)) == 1


def test_info_prints_topics_and_choice(tmp_path, capsys):
    path, _ = write_cloud_bag(tmp_path / "one.bag", "ros1", "t", (1, 50), n_clouds=2)
    code, out, _ = cli(["info", str(path)], capsys)
    assert code == 0
    n_poses = len(pose_times(T0_US - 50_000, T0_US + 300_000))
    for text in ("ROS 1 bag", f"geometry_msgs/PoseStamped, {n_poses} messages", "sensor_msgs/PointCloud2, 2 messages",
                 "/points (sensor_msgs/PointCloud2)", "/pose (geometry_msgs/PoseStamped)"):  # fmt: skip
        assert text in out, out
    d = RosbagDataset(two_cloud_bag(tmp_path / "two.bag"), lidar_topic="/front/points").describe()
    assert d["lidar_topic"] == "/front/points (sensor_msgs/PointCloud2)"
    assert d["pose_source"] == "/odom (nav_msgs/Odometry)"
    assert d["clouds"] == 1 and d["selected_scans"] == 1


def messages_by_topic(path):
    """{topic: message count}, and the first and last message times (ns), read with rosbags."""
    from rosbags.highlevel import AnyReader

    counts, times = {}, []
    with AnyReader([Path(path)]) as reader:
        for connection, t_ns, _ in reader.messages():
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            times.append(t_ns)
    return counts, min(times), max(times)


def test_info_json_of_bags_gives_numbers_read_from_the_bag(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    packet_bag = write_packet_bag(tmp_path / "p.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    cloud_bag, _ = write_cloud_bag(tmp_path / "c.bag", "ros1", "t", (1, 50), n_clouds=2)
    cloud_pose_ts = pose_times(T0_US - 50_000, T0_US + 300_000)  # write_cloud_bag's /pose stamps for 2 clouds
    for path, pose_topic, pose_ts in ((packet_bag, "/odom", seq["pose_ts"]), (cloud_bag, "/pose", cloud_pose_ts)):
        code, out, err = cli(["info", str(path), "--json"], capsys)
        assert code == 0 and err == "", err
        d = json.loads(out)
        counts, first_ns, last_ns = messages_by_topic(path)
        duration_s = (last_ns - first_ns) * 1e-9
        assert type(d["duration_s"]) is float and d["duration_s"] == pytest.approx(duration_s, abs=1e-6)
        assert {topic: entry["messages"] for topic, entry in d["topics"].items()} == counts
        for entry in d["topics"].values():
            assert type(entry["messages"]) is int and type(entry["rate_hz"]) is float
            assert entry["rate_hz"] == pytest.approx(entry["messages"] / duration_s, rel=1e-6)
        assert type(d["poses"]) is int and d["poses"] == counts[pose_topic] == len(pose_ts)
        assert d["pose_time_us"] == {"first": int(round(pose_ts[0])), "last": int(round(pose_ts[-1]))}
        assert all(type(t) is int for t in d["pose_time_us"].values())
    assert (d["clouds"], d["selected_scans"]) == (2, 2)  # the cloud bag
    d = json.loads(cli(["info", str(packet_bag), "--json"], capsys)[1])
    assert (d["sweeps"], d["beams"], d["columns"]) == (seq["packets"].shape[0], 16, 512)
    assert all(type(d[key]) is int for key in ("sweeps", "beams", "columns", "selected_scans"))


def test_no_lidar_topic(tmp_path, capsys):
    path = tmp_path / "odom_only.bag"
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US, T0_US + 100_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "no LiDAR topic", "/odom")


def test_two_pose_candidates_and_no_pose(tmp_path, capsys):
    rng = np.random.default_rng(4)
    path = tmp_path / "poses.bag"
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
            bag.pose_stamped("/gt", t_us, motion(t_us)[0])
        cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "several pose topics", "/gt", "/odom", "--pose-topic")
    assert len(list(RosbagDataset(path, pose_topic="/gt"))) == 1
    for kw in ({"world_frame": "map"}, {"world_frame": "map", "pose_topic": "/gt"}):
        with pytest.raises(InputError, match="--world-frame applies to TF poses only"):
            RosbagDataset(path, **kw)
    lonely = tmp_path / "lonely.bag"
    with Bag(lonely, "ros1") as bag:
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    code, err = run_cli(["info", str(lonely)], capsys)
    assert_one_line_error(code, err, "no pose source")


def test_forged_message_counts_in_the_index_are_refused(tmp_path, capsys):
    """rosbag2's metadata.yaml states each topic's count; one the bag's bytes cannot hold, a
    negative one or a word is exit 2 naming the bag and the topic (info printed 1e15 clouds)."""
    path, _ = write_cloud_bag(tmp_path / "b", "ros2", "t", (1, 20), n_clouds=2)
    meta = path / "metadata.yaml"
    honest = meta.read_text()
    entry = "- message_count: 2\n    topic_metadata:\n      name: /points"
    assert entry in honest
    others = sum(e["count"] for t, e in RosbagDataset(path).topics.items() if t != "/points")
    size = sum(p.stat().st_size for p in path.iterdir())  # the edits below only lengthen metadata.yaml
    for forged, problem in ((10**15, "more than its"), (size + 1, "more than its"), (-5, "-5"), ("many", "'many'")):
        meta.write_text(honest.replace(entry, entry.replace("count: 2", f"count: {forged}")))
        for cmd in (["info", str(path)], ["run", str(path), "--out", str(tmp_path / "out")]):
            code, err = run_cli(cmd, capsys)
            assert_one_line_error(code, err, str(path), "/points", problem, "index is")
        assert not (tmp_path / "out" / "steps.csv").exists()
    # The largest count the bytes allow, beside the other topics' honest counts, is taken as stated.
    meta.write_text(honest.replace(entry, entry.replace("count: 2", f"count: {size - others}")))
    assert RosbagDataset(path).describe()["clouds"] == size - others
    # the bag's own total (rosbags adds it up: a word there was an internal error)
    top = next(line for line in honest.splitlines() if line.startswith("  message_count: "))
    for forged in ("many", -1):
        meta.write_text(honest.replace(f"\n{top}\n", f"\n  message_count: {forged}\n"))
        code, err = run_cli(["info", str(path)], capsys)
        assert_one_line_error(code, err, str(path), f"claims {forged!r} messages in all", "index is corrupt")


@pytest.mark.parametrize("version", ["ros1", "ros2"])
def test_truncated_bag(tmp_path, capsys, version):
    path, _ = write_cloud_bag(bag_path(tmp_path, version), version, "t", (1, 300), n_clouds=3)
    target = path if version == "ros1" else next(path.glob("*.db3"))
    raw = target.read_bytes()
    target.write_bytes(raw[: len(raw) // 2])
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, str(path))


def test_pointcloud2_without_xyz_and_big_endian(tmp_path, capsys):
    path = tmp_path / "noz.bag"
    dtype = np.dtype({"names": ["x", "y", "intensity"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 12})
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 20_000, T0_US + 150_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        bag.cloud(
            "/points", T0_US, "os_sensor", np.zeros((1, 5), dtype), {"x": FLOAT32, "y": FLOAT32, "intensity": FLOAT32}
        )
    code, err = run_cli(["info", str(path)], capsys)
    assert_one_line_error(code, err, "no z field", "x, y, intensity")
    big = tmp_path / "big.bag"
    rng = np.random.default_rng(5)
    with Bag(big, "ros1") as bag:
        cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1], bigendian=True)
    code, err = run_cli(["info", str(big)], capsys)
    assert_one_line_error(code, err, "big-endian")


def definition_cases(tmp_path, synth_seqs):
    """(bag, topic) of every message type the readers read, in bags that `info` accepts."""
    seq = synth_seqs["LEGACY"]
    packets = write_packet_bag(tmp_path / "p.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    clouds = {}
    for pose in ("pose_stamped", "pose_cov_base"):
        clouds[pose], _ = write_cloud_bag(tmp_path / f"{pose}.bag", "ros1", "t", (1, 30), 1, pose)
    tf = tf_cloud_bag(tmp_path / "tf", moving_sensor)  # ROS 2: the ROS 1 store lacks tf2_msgs
    return [
        *((packets, topic) for topic in (PACKET_TOPIC, METADATA_TOPIC, "/odom")),
        (clouds["pose_stamped"], "/pose"),
        (clouds["pose_stamped"], "/points"),
        (clouds["pose_cov_base"], "/amcl_pose"),
        (tf, "/tf"),
    ]


def test_message_definition_that_does_not_match_its_type(tmp_path, synth_seqs, capsys):
    """Every top-level field of every type read, dropped or retyped in the bag's definition: a
    field the readers use is refused up front (exit 2, one line naming bag, topic, type and the
    field), one they do not use changes nothing; never an internal error."""
    from rosbags.highlevel import AnyReader

    from m3ed_eval.datasets.rosbag.io import READ_FIELDS

    refused = 0
    for n, (src, topic) in enumerate(definition_cases(tmp_path, synth_seqs)):
        with AnyReader([src]) as reader:
            msgtype = next(c.msgtype for c in reader.connections if c.topic == topic)
            fields = declarations(reader.typestore, msgtype)
        assert msgtype in READ_FIELDS
        for k, (name, kind) in enumerate(fields):
            other = "uint32" if kind == "string" else "string"
            dropped, retyped = fields[:k] + fields[k + 1 :], [*fields[:k], (name, other), *fields[k + 1 :]]
            for how, edited in (("drop", dropped), ("retype", retyped)):
                dst = rewrite_with_fields(src, tmp_path / f"{n}_{name}_{how}{src.suffix}", topic, edited)
                code, out, err = cli(["info", str(dst)], capsys)
                read = any(f.split(".")[0].removesuffix("[]") == name for f in READ_FIELDS[msgtype])
                if read:
                    assert_one_line_error(code, err, str(dst), topic, msgtype)
                    # rosbags 0.9 takes an empty ROS 2 definition for none, and decodes by its own
                    empty = not edited and src.is_dir()
                    assert (name in err and "does not match the type" in err) or (empty and "cannot decode" in err)
                    refused += 1
                else:
                    assert (code, err) == (0, ""), (topic, name, how, err)
    assert refused >= 30


@pytest.mark.parametrize("store_name", ["ROS2_FOXY", "ROS2_HUMBLE", "LATEST"])
def test_fields_read_are_in_the_standard_definitions(store_name):
    """The fields the definition check asks for are those of ROS' own message definitions."""
    from rosbags.typesys import Stores, get_typestore

    from m3ed_eval.datasets.rosbag import io

    store = get_typestore(Stores[store_name])
    io.register_packet_types(store)
    definitions = io.type_definitions(store)
    assert set(io.PACKET_TYPES) < set(io.READ_FIELDS)
    for msgtype, fields in io.READ_FIELDS.items():
        assert {f: io._leaf_kind(definitions, msgtype, f) for f in fields} == fields, msgtype


def test_packet_topic_without_metadata(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    path = tmp_path / "nometa.bag"
    with Bag(path, "ros1") as bag:
        for t_us, M in zip(seq["pose_ts"], seq["pose_T"]):
            bag.odometry("/odom", t_us, M)
        for packet in seq["packets"][0]:
            bag.packet(PACKET_TOPIC, "ouster_ros/msg/PacketMsg", column_time_ns(packet, "LEGACY"), packet)
    for cmd in (["info", str(path)], ["convert", str(path), str(tmp_path / "x")]):
        code, err = run_cli(cmd, capsys)
        assert_one_line_error(code, err, "needs the sensor metadata", "--metadata")


def test_convert_rejects_pointcloud2(tmp_path, capsys):
    path, _ = write_cloud_bag(tmp_path / "clouds.bag", "ros1", "t", (1, 50), n_clouds=1)
    code, err = run_cli(["convert", str(path), str(tmp_path / "x")], capsys)
    assert_one_line_error(code, err, "PointCloud2", "only Ouster packet bags convert")
    assert not list(tmp_path.glob("x*"))


def test_convert_without_a_usable_sweep_writes_nothing(tmp_path, synth_seqs, capsys):
    seq = synth_seqs["LEGACY"]
    every_sweep_short = {(s, 0) for s in range(len(seq["packets"]))}
    packet_type = "ouster_ros/msg/PacketMsg"
    path = write_packet_bag(tmp_path / "short.bag", "ros1", seq, "LEGACY", packet_type, "odometry", every_sweep_short)
    code, err = run_cli(["convert", str(path), str(tmp_path / "out" / "x")], capsys)
    assert_one_line_error(code, err, str(path), PACKET_TOPIC, "no usable sweep")
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_run_on_a_packet_bag_scores_as_on_the_hdf5_file(tmp_path, synth_seqs, capsys):
    import csv

    seq = synth_seqs["LEGACY"]
    bag = write_packet_bag(bag_path(tmp_path, "ros1"), "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    options = ["--noise", "none,impulse", "--rays", "64", "--max-range", "20"]
    outs = {}
    for name, source in (("bag", bag), ("h5", seq["data"])):
        outs[name] = tmp_path / f"out_{name}"
        code, err = run_cli(["-q", "run", str(source), "--out", str(outs[name]), *options], capsys)
        assert code == 0, err

    def rows(name, table):
        with open(outs[name] / table, newline="") as f:
            return list(csv.DictReader(f))

    for table, skip in (("steps.csv", set()), ("summary.csv", {"dataset"})):
        got, want = rows("bag", table), rows("h5", table)
        assert len(got) == len(want) > 0
        for a, b in zip(got, want):
            assert a.keys() == b.keys()
            for key in a.keys() - skip:
                try:
                    assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-9, abs=1e-9), (table, key)
                except ValueError:  # text columns (noise, learner, gain unit, blanks) must match exactly
                    assert a[key] == b[key], (table, key)


def test_a_dual_return_packet_bag_reads_either_return_as_the_hdf5_file(tmp_path):
    profile = "RNG19_RFL8_SIG16_NIR16_DUAL"
    data, poses = synthesize(tmp_path / "dual", scans=2, mode="512x10", beams=16, profile=profile, seed=3)
    with h5py.File(data, "r") as f:
        packets, meta = f["/ouster/data"][()], f["/ouster/metadata"][()].decode()
    with h5py.File(poses, "r") as f:
        ts_us, T = f["ts"][()], invert_rigid(f["Ln_T_L0"][()])
    seq = dict(packets=packets, metadata=meta, pose_ts=ts_us, pose_T=T)
    path = write_packet_bag(tmp_path / "dual.bag", "ros1", seq, profile, "ouster_ros/msg/PacketMsg", "odometry")
    for second in (False, True):
        got = list(RosbagDataset(path, second_return=second))
        want = list(M3EDDataset(data, second_return=second))
        assert_same_scans(got, want)
        # synth puts the scene on the first return and leaves the second empty
        assert all(scan.valid.any() != second for scan in got)


def test_second_return_of_a_single_return_bag_is_refused_naming_it(tmp_path, synth_seqs):
    path = write_packet_bag(
        tmp_path / "one.bag", "ros1", synth_seqs["LEGACY"], "LEGACY", "ouster_ros/msg/PacketMsg", "odometry"
    )
    with pytest.raises(InputError) as err:
        RosbagDataset(path, second_return=True)
    assert str(err.value) == (
        f"{path}:{PACKET_TOPIC}: --return second needs an Ouster dual-return profile, but the recording holds LEGACY"
    )


def test_a_damaged_cloud_after_the_first_is_skipped_and_counted_as_bad_cloud(tmp_path, capsys):
    path = tmp_path / "damaged.bag"
    rng = np.random.default_rng(11)
    with Bag(path, "ros1") as bag:
        for t_us in pose_times(T0_US - 50_000, T0_US + 700_000):
            bag.odometry("/odom", t_us, motion(t_us)[0])
        # cloud 2: a field past the end of a point; cloud 3: data cut short (fewer bytes than
        # height x row_step); both contradict their own layout
        damage = {2: {"offsets": {"x": 1000}}, 3: {"data_bytes": 5}}
        for k in range(5):
            t_us = T0_US + 100_000 * k
            cloud, *_ = make_cloud("t", t_us, 1, 40, rng)
            bag.cloud("/points", t_us, "os_sensor", cloud, LAYOUTS["t"][1], damage=damage.get(k))
    ds = RosbagDataset(path)
    assert [s.index for s in ds] == [0, 1, 4] and ds.skipped == {"bad_cloud": 2}
    out = tmp_path / "out"
    code, _, err = cli(
        ["-q", "run", str(path), "--noise", "none", "--rays", "8", "--max-range", "20", "--out", str(out)], capsys
    )
    assert code == 0, err
    rows = read_csv(out / "summary.csv")
    assert {r["skip_reasons"] for r in rows} == {"bad_cloud=2"} and {r["steps"] for r in rows} == {"3"}


@pytest.mark.parametrize("q_scale, norm", [(2.0, "norm 2"), (0.0, "norm 0")])
@pytest.mark.parametrize("source", ["odometry", "tf"])
def test_a_pose_quaternion_off_unit_norm_is_refused_naming_the_sample(tmp_path, capsys, q_scale, norm, source):
    # as a TUM file's: norm 2 was renormalised in silence, and norm 0 was named as NaN after sorting
    path = tmp_path / "q"
    rng = np.random.default_rng(3)
    times = pose_times(T0_US - 50_000, T0_US + 250_000)
    with Bag(path, "ros2") as bag:
        for k, t_us in enumerate(times):
            scale = q_scale if k == 4 else 1.0
            if source == "odometry":
                bag.odometry("/odom", t_us, motion(t_us)[0], q_scale=scale)
            else:
                bag.tf("/tf", t_us, [("odom", "os_sensor", motion(t_us)[0])], q_scale=scale)
        cloud, *_ = make_cloud("t", T0_US, 1, 20, rng)
        bag.cloud("/points", T0_US, "os_sensor", cloud, LAYOUTS["t"][1])
    code, err = run_cli(["info", str(path)], capsys)
    line = assert_one_line_error(code, err, str(path), f"pose 4 (stamp {times[4]:.0f} us)", norm, "unit quaternion")
    assert ("/odom" if source == "odometry" else "TF odom -> os_sensor") in line
