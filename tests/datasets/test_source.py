"""Every reader satisfies the ScanSource protocol the pipeline types against."""

from __future__ import annotations

import h5py
from bag_kit import write_cloud_bag, write_packet_bag

from m3ed_eval.datasets import open_dataset
from m3ed_eval.datasets.m3ed import M3EDDataset
from m3ed_eval.datasets.poses import invert_rigid
from m3ed_eval.datasets.rosbag import RosbagDataset
from m3ed_eval.datasets.source import ScanSource


def test_every_reader_is_a_scan_source(tmp_path, make_synth):
    data, poses = make_synth(tmp_path, scans=2, mode="512x10", beams=16)
    with h5py.File(data, "r") as f:
        packets = f["/ouster/data"][()]
        meta = f["/ouster/metadata"][()].decode()
    with h5py.File(poses, "r") as f:
        seq = dict(packets=packets, metadata=meta, pose_ts=f["ts"][()], pose_T=invert_rigid(f["Ln_T_L0"][()]))
    packet_bag = write_packet_bag(tmp_path / "p.bag", "ros1", seq, "LEGACY", "ouster_ros/msg/PacketMsg", "odometry")
    cloud_bag, _ = write_cloud_bag(tmp_path / "c.bag", "ros1", "t", (1, 40), n_clouds=2)
    sources = [M3EDDataset(data), open_dataset(packet_bag), open_dataset(cloud_bag)]
    assert [type(s) for s in sources] == [M3EDDataset, RosbagDataset, RosbagDataset]
    for source in sources:
        assert isinstance(source, ScanSource), type(source)
        scans = list(source)
        assert len(scans) <= len(source) and isinstance(source.skipped, dict)
        assert all(f.exists() for f in source.input_files()) and source.name
        assert source.describe()["file"]
        for scan in scans:  # the field and the older extra["column_valid"] are one value
            assert scan.column_valid is scan.extra.get("column_valid")
    assert sources[0].info is not None and sources[2].info is None
    assert list(sources[0])[0].column_valid.shape == (sources[0].info.w,)
    assert list(sources[2])[0].column_valid is None


def test_a_class_without_the_interface_is_not_a_scan_source():
    class NotASource:
        name = "x"

        def __len__(self):
            return 0

    assert not isinstance(NotASource(), ScanSource)


def test_bag_options_on_an_m3ed_file_are_refused_naming_the_file_and_every_flag(tmp_path, make_synth, capsys):
    from cli_helpers import cli

    from m3ed_eval.config import option_specs

    data, _ = make_synth(tmp_path, scans=2, mode="512x10", beams=16)
    # the options whose help says they are for bags (some for pcaps too): each one alone, then all at once
    bag_flags = ["--" + spec.name.replace("_", "-") for spec in option_specs() if spec.help.startswith("Bags")]
    assert len(bag_flags) == 5
    pcaps_too = {"--metadata", "--extrinsic"}  # "Bags and pcaps: ..."
    value = str(tmp_path / "seq_pose_gt.h5")  # an existing file, for the path options
    for flags in [[flag] for flag in bag_flags] + [bag_flags]:
        args = [arg for flag in flags for arg in (flag, value)]
        code, _, err = cli(["run", str(data), "--out", str(tmp_path / "out"), *args], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        readers = "ROS bags and pcaps" if pcaps_too & set(flags) else "ROS bags"
        assert f"{data}: {', '.join(sorted(flags))} only apply to {readers} (M3ED" in err
    assert not (tmp_path / "out").exists()


def test_a_folder_that_is_no_recording_says_what_it_would_need(tmp_path):
    import pytest

    from m3ed_eval.errors import InputError

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(InputError, match=r"neither a ROS 2 bag \(metadata.yaml\) nor a KITTI scan folder"):
        open_dataset(empty)
    # a ROS 2 bag whose metadata.yaml is gone: named as such, not as a missing M3ED file
    bag = write_cloud_bag(tmp_path / "bag", "ros2", "t", (1, 20))[0]
    (bag / "metadata.yaml").unlink()
    with pytest.raises(InputError, match=r"a folder of ROS 2 bag files \(bag\.db3\) without metadata.yaml"):
        open_dataset(bag)
