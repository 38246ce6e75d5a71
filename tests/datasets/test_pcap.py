"""Ouster pcap / pcapng captures (and OSF): our reader against the packets that were sent.

Captures are written by tests/pcap_kit.py (classic pcap and pcapng, both byte orders, IPv4
fragments as a host sends them over a 1500-byte MTU) from a synthetic drive or from packets of
our encoder and of ouster-sdk's; the truth is the packets sent, ouster-sdk's XYZLut, and the same
drive read as an M3ED file. Hostile captures give one-line errors and exit 2 in bounded memory.
"""

import shutil
import struct
import warnings

import numpy as np
import pytest
from cli_helpers import PEAK_RSS_LIMIT_MB, cli, run_cli_measured
from kitti_kit import write_tum
from oracles import sdk_decode
from pcap_kit import (
    ETHERNET,
    IMU_PORT,
    LIDAR_PORT,
    LINUX_SLL,
    LINUX_SLL2,
    NULL,
    RAW_IP,
    drive_payloads,
    frames_of,
    ipv4_fragments,
    lidar_packets_of,
    link_frame,
    udp,
    write_drive_capture,
    write_pcap,
    write_pcapng,
)

from m3ed_eval.datasets import open_dataset
from m3ed_eval.datasets import ouster as ous
from m3ed_eval.datasets.m3ed import read_pose_table, write_pose_file
from m3ed_eval.datasets.pcap import PcapDataset
from m3ed_eval.datasets.pcap.net import UdpStream
from m3ed_eval.datasets.synth import synthesize
from m3ed_eval.limits import MAX_CAPTURE_BLOCK_BYTES, MAX_PENDING_DATAGRAMS

RUN = ["--rays", "64", "--noise", "none"]


@pytest.fixture(autouse=True)
def _quiet_sdk_deprecations():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        yield


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """(data_path, pose_path, packets (S, P, packet_size), metadata text) of a 4-sweep 512x10 16-beam drive."""
    data, poses = synthesize(tmp_path_factory.mktemp("drive") / "seq", scans=4, mode="512x10", beams=16, seed=1)
    payloads, metadata = drive_payloads(data, imu=False)
    info = ous.parse_metadata(metadata)
    packets = np.stack([np.frombuffer(p, np.uint8) for _, _, p in payloads]).reshape(4, info.packets_per_frame, -1)
    return data, poses, packets, metadata


def capture(tmp_path, drive, name="drive.pcap", kind="pcap", **options):
    return write_drive_capture(drive[0], tmp_path / name, kind=kind, **options)


def assert_one_line_error(code, err, *fragments):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("apgame-eval: error:"), err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def sent_packets(ds):
    """The packets of every complete sweep the reader framed, (S, P, packet_size)."""
    return np.stack([packets for _, packets, _, _, _ in ds.packet_sweeps() if packets is not None])


# ---------------------------------------------------------------------------------------------
# Containers and link layers


def reversed_fragments(frames_by_datagram):
    return [frame for frames in frames_by_datagram for frame in reversed(frames)]


CAPTURES = {
    "pcap little-endian us, Ethernet, fragmented": ("pcap", {}, {}),
    "pcap big-endian ns, Linux cooked": ("pcap", {"order": ">", "nanoseconds": True, "link": LINUX_SLL}, {}),
    "pcap raw IP, jumbo frames (no fragments)": ("pcap", {"link": RAW_IP}, {"mtu": 9000}),
    "pcap 802.1Q VLAN": ("pcap", {}, {"vlan": 12}),
    "pcap Linux cooked v2": ("pcap", {"link": LINUX_SLL2}, {}),
    "pcapng BSD loopback": ("pcapng", {"link": NULL}, {}),
    "pcapng little-endian us": ("pcapng", {}, {}),
    "pcapng big-endian ns": ("pcapng", {"order": ">", "tsresol": 9}, {}),
    "pcapng binary resolution 2^-20 s": ("pcapng", {"tsresol": 0x94}, {}),
    "pcapng simple packet blocks": ("pcapng", {"simple": True}, {}),
}


@pytest.mark.parametrize("case", list(CAPTURES))
def test_every_container_and_link_layer_gives_the_packets_sent(case, drive, tmp_path):
    kind, writer, framing = CAPTURES[case]
    payloads, metadata = drive_payloads(drive[0])  # with IMU packets on their own port
    frames = frames_of(payloads, link=writer.get("link", ETHERNET), **framing)
    path = (write_pcap if kind == "pcap" else write_pcapng)(tmp_path / f"d.{kind}", frames, **writer)
    path.with_suffix(".json").write_text(metadata)
    ds = PcapDataset(path, pose_path=drive[1])
    np.testing.assert_array_equal(sent_packets(ds), drive[2])
    assert ds.n_sweeps == 4 and ds.bad_packets == 0
    assert ds.survey[IMU_PORT] == {48: sum(1 for _, port, _ in payloads if port == IMU_PORT)}
    assert ds.datagram_counts == {"not_udp": 0, "incomplete_datagram": 0, "malformed": 0}
    # every sweep posed on its packet timestamps (simple blocks carry no capture time to check them by)
    scans = list(ds)
    assert [scan.index for scan in scans] == [0, 1, 2, 3] and ds.clock == "packet timestamps"
    if "simple" not in case:  # receive times to the capture's resolution
        times = [t for _, t in ds._lidar_buffers()]
        sent = [t for t, port, _ in payloads if port == LIDAR_PORT]
        resolution = writer.get("tsresol")
        ticks_per_s = 10**9 if writer.get("nanoseconds") else 10**6
        if resolution is not None:
            ticks_per_s = 2 ** (resolution & 0x7F) if resolution & 0x80 else 10**resolution
        step = -(-(10**9) // ticks_per_s)  # one tick in ns, rounded up
        assert all(abs(a - b) <= step for a, b in zip(times, sent)) and len(times) == len(sent)


def test_fragments_in_any_order_are_reassembled(drive, tmp_path):
    payloads, metadata = drive_payloads(drive[0], imu=False)
    frames = []
    for k, (t_ns, port, payload) in enumerate(payloads):
        pieces = [(t_ns, link_frame(ETHERNET, p)) for p in ipv4_fragments(udp(payload, port), k + 1)]
        assert len(pieces) == 3  # a 3392-byte packet over a 1500-byte MTU: real fragmentation
        frames += pieces[::-1] if k % 2 else [pieces[1], pieces[0], pieces[2]]
    path = write_pcap(tmp_path / "shuffled.pcap", frames)
    path.with_suffix(".json").write_text(metadata)
    np.testing.assert_array_equal(sent_packets(PcapDataset(path, pose_path=drive[1])), drive[2])


def test_pending_fragments_are_bounded_and_counted(tmp_path):
    # first fragments of 3 * MAX_PENDING_DATAGRAMS datagrams that never complete, then one whole datagram
    n = 3 * MAX_PENDING_DATAGRAMS
    frames = [(k, link_frame(ETHERNET, ipv4_fragments(udp(bytes(4000), 7502), k + 1)[0])) for k in range(n)]
    frames.append((n, link_frame(ETHERNET, ipv4_fragments(udp(b"whole", 7502), 60000)[0])))
    stream = UdpStream(tmp_path / "x.pcap")
    seen_pending = []
    records = ((ETHERNET, t, f) for t, f in frames)
    out = []
    for datagram in stream.datagrams(records):
        out.append(datagram)
        seen_pending.append(len(stream._pending))
    assert out == [(7502, n, b"whole")]
    assert max(seen_pending) <= MAX_PENDING_DATAGRAMS
    assert stream.counts["incomplete_datagram"] == n


def test_fragments_past_64_kb_or_overlapping_differently_spoil_their_datagram(tmp_path):
    good = ipv4_fragments(udp(bytes(3000), 7502), 5)
    past = bytearray(good[1])
    struct.pack_into(">H", past, 6, 0x2000 | 8190)  # offset 65,520 bytes: past any IPv4 datagram
    clash = bytearray(good[1])
    clash[-1] ^= 0xFF
    stream = UdpStream(tmp_path / "x.pcap")
    records = [(RAW_IP, 0, bytes(past)), (RAW_IP, 1, good[0]), (RAW_IP, 2, good[1]), (RAW_IP, 3, bytes(clash))]
    assert list(stream.datagrams(records + [(RAW_IP, 4, good[2])])) == []
    assert stream.counts["malformed"] == 2


# ---------------------------------------------------------------------------------------------
# The same drive as M3ED and as captures


def test_the_same_drive_as_h5_pcap_pcapng_and_converted_gives_identical_steps(drive, tmp_path, capsys):
    data, poses = drive[0], drive[1]
    pcap = capture(tmp_path, drive)
    pcapng = capture(tmp_path, drive, "drive_ng.pcapng", "pcapng", order=">", tsresol=9)
    table = read_pose_table(poses)
    tum = write_tum(tmp_path / "drive_tum.txt", table.ts_us, table.T)  # as evo and KISS-ICP write poses
    runs = {
        "h5": [str(data)],
        "pcap": [str(pcap), "--poses", str(poses)],
        "pcapng": [str(pcapng), "--poses", str(poses)],
        "pcap_tum": [str(pcap), "--poses", str(tum)],
    }
    for name, args in runs.items():
        code, _, err = cli(["run", *args, "--out", str(tmp_path / name), *RUN], capsys)
        assert code == 0, err
    code, out, err = cli(["convert", str(pcap), str(tmp_path / "conv"), "--poses", str(poses)], capsys)
    assert code == 0 and "4 sweeps as in the capture" in out, err
    code, _, err = cli(["run", str(tmp_path / "conv_data.h5"), "--out", str(tmp_path / "conv"), *RUN], capsys)
    assert code == 0, err
    expected = (tmp_path / "h5" / "steps.csv").read_bytes()
    assert expected.count(b"\n") == 5  # a header and the 4 scans
    for name in ("pcap", "pcapng", "pcap_tum", "conv"):
        assert (tmp_path / name / "steps.csv").read_bytes() == expected, name


def test_info_describes_the_capture(drive, tmp_path, capsys):
    import json

    pcap = capture(tmp_path, drive)
    code, out, err = cli(["info", str(pcap), "--poses", str(drive[1]), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    assert doc["format"] == "pcap" and doc["sweeps"] == 4 and doc["lidar_packets"] == 4 * 32
    assert doc["lidar_port"].startswith("7502 (udp_port_lidar of") and doc["truncated"] == "no"
    assert doc["metadata"] == str(pcap.with_suffix(".json"))


# ---------------------------------------------------------------------------------------------
# Every profile through a fragmented capture (our encoder: no oracle needed)


def profile_capture(tmp_path, profile, packets_of_sweeps, metadata, period_ns=100_000_000):
    payloads = []
    for k, packets in enumerate(packets_of_sweeps):
        payloads += lidar_packets_of(packets, 10**18 + k * period_ns, period_ns)
    path = write_pcap(tmp_path / f"{profile}.pcap", frames_of(payloads))
    path.with_suffix(".json").write_text(metadata)
    poses = write_pose_file(tmp_path / "poses.h5", [1e15 - 1e6, 1e15 + 1e6], np.stack([np.eye(4)] * 2))  # 1e18 ns
    return path, poses


@pytest.mark.parametrize("profile", ous.PROFILES)
def test_every_profile_reads_through_a_capture_with_either_return(profile, tmp_path):
    rng = np.random.default_rng(7)
    text = ous.make_metadata("512x10", 16, profile, "nested" if profile.startswith("FUSA") else "flat")
    info = ous.parse_metadata(text)
    layout = ous.layout_for(info)
    quantum = 1 << layout.range_shift
    ranges = [rng.integers(1, int(layout.range_mask) + 1, (2, 16, 512)) * quantum for _ in range(2)]
    ts = [10**18 + k * 100_000_000 + np.arange(512, dtype=np.uint64) * 195_000 for k in range(2)]
    dual = layout.returns == 2
    sweeps = [
        ous.encode_sweep(ranges[k][0], info, ts[k], frame_id=k, **({"range2_mm": ranges[k][1]} if dual else {}))
        for k in range(2)
    ]
    path, poses = profile_capture(tmp_path, profile, sweeps, text)
    assert info.packet_size > 1472 or profile == "RNG15_RFL8_NIR8"  # fragmented over a 1500-byte MTU
    first = [s for _, _, s, _, _ in PcapDataset(path, pose_path=poses).packet_sweeps()]
    for k in range(2):
        np.testing.assert_array_equal(first[k].range_mm, ranges[k][0])
    if dual:
        theirs = [s for _, _, s, _, _ in PcapDataset(path, pose_path=poses, second_return=True).packet_sweeps()]
        for k in range(2):
            np.testing.assert_array_equal(theirs[k].range_mm, ranges[k][1])


# ---------------------------------------------------------------------------------------------
# ouster-sdk as the truth (oracle environment)


@pytest.mark.parametrize("profile", ous.PROFILES)
def test_sdk_frames_through_our_capture_give_the_points_of_sdk_xyzlut(profile, sdk, tmp_path):
    rng = np.random.default_rng(11)
    text = ous.make_metadata("1024x10", 32, profile, "nested" if profile.startswith("FUSA") else "flat")
    info, si = ous.parse_metadata(text), sdk.SensorInfo(text)
    pf = sdk.PacketFormat(si)
    layout = ous.layout_for(info)
    sweeps, truths = [], []
    for k in range(2):
        frame = sdk.LidarFrame(si)
        frame.field("RANGE")[:] = rng.integers(0, int(layout.range_mask) + 1, (32, 1024)) << layout.range_shift
        if layout.returns == 2:
            frame.field("RANGE2")[:] = rng.integers(0, int(layout.range_mask) + 1, (32, 1024)) << layout.range_shift
        frame.timestamp[:] = 10**18 + k * 100_000_000 + np.arange(1024) * 97_000
        frame.measurement_id[:] = np.arange(1024)
        frame.status[:] = 1
        frame.frame_id = 30 + k
        packets = [p for p in sdk.frame_to_packets(frame, pf, si.init_id, si.sn) if isinstance(p, sdk.LidarPacket)]
        sweeps.append(np.stack([np.asarray(p.buf) for p in packets]))
        truths.append(frame)
    path, poses = profile_capture(tmp_path, profile, sweeps, text)
    returns = [("RANGE", False)] + ([("RANGE2", True)] if layout.returns == 2 else [])
    for field, second in returns:
        ours = [s for _, _, s, _, _ in PcapDataset(path, pose_path=poses, second_return=second).packet_sweeps()]
        for k in range(2):
            range_mm = truths[k].field(field)
            xyz = sdk.XYZLut(si)(range_mm)
            np.testing.assert_array_equal(ours[k].range_mm, range_mm)
            valid = range_mm > 0
            np.testing.assert_allclose(ours[k].xyz[valid], xyz[valid], rtol=0, atol=1e-6)
            assert not ours[k].xyz[~valid].any()
    # ouster-sdk reads our kit's capture as we do
    source = sdk_pcap_frames(sdk, path, text)
    for k in range(2):
        np.testing.assert_array_equal(source[k].field("RANGE"), truths[k].field("RANGE"))


def sdk_pcap_frames(sdk, path, text):
    import ouster.sdk.pcap as sdk_pcap

    meta = path.with_suffix(".sdk.json")
    meta.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        source = sdk_pcap.PcapScanSource(str(path), meta=[str(meta)])
        frames = [item[0] if not isinstance(item, sdk.LidarFrame) else item for item in source]
    return frames


def test_a_capture_written_by_ouster_sdk_reads_as_the_m3ed_file(sdk, drive, tmp_path):
    import ouster.sdk.pcap as sdk_pcap

    data, poses, sent, metadata = drive
    si = sdk.SensorInfo(metadata)
    pf = sdk.PacketFormat(si)
    packets = []
    for t_ns, _, payload in drive_payloads(data, imu=False)[0]:
        packet = sdk.LidarPacket(pf)
        np.asarray(packet.buf)[:] = np.frombuffer(payload, np.uint8)
        packet.host_timestamp = t_ns
        packets.append(packet)
    path = tmp_path / "sdk.pcap"
    sdk_pcap.record(packets, str(path), lidar_port=LIDAR_PORT)
    path.with_suffix(".json").write_text(metadata)
    np.testing.assert_array_equal(sent_packets(PcapDataset(path, pose_path=poses)), sent)


def test_osf_reads_as_the_m3ed_file(sdk, drive, tmp_path, capsys):
    import ouster.sdk.osf as osf

    data, poses, sent, metadata = drive
    si = sdk.SensorInfo(metadata)
    writer = osf.Writer(str(tmp_path / "drive.osf"), si)
    for packets in sent:
        writer.save(0, sdk_decode(si, packets))
    writer.close()
    for name, args in {"h5": [str(data)], "osf": [str(tmp_path / "drive.osf"), "--poses", str(poses)]}.items():
        code, _, err = cli(["run", *args, "--out", str(tmp_path / name), *RUN], capsys)
        assert code == 0, err
    assert (tmp_path / "osf" / "steps.csv").read_bytes() == (tmp_path / "h5" / "steps.csv").read_bytes()


def test_osf_without_the_ouster_extra_is_one_line(tmp_path, capsys):
    try:
        import ouster.sdk  # noqa: F401

        pytest.skip("ouster-sdk is installed here; the message is for installs without it")
    except ImportError:
        pass
    path = tmp_path / "drive.osf"
    path.write_bytes(b"\x00" * 64)
    code, _, err = cli(["run", str(path), "--poses", str(path), "--out", str(tmp_path / "o")], capsys)
    assert_one_line_error(code, err, f"{path}: reading .osf needs the ouster extra: pip install 'apgame-eval[ouster]'")
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# Bad captures: one line naming the file, exit 2; a truncated end read up to there


@pytest.mark.parametrize("kind", ["pcap", "pcapng"])
def test_a_capture_cut_part_way_through_a_record_keeps_what_was_read_and_says_so_once(kind, drive, tmp_path, capsys):
    pcap = capture(tmp_path, drive, f"drive.{kind}", kind)
    whole = pcap.read_bytes()
    pcap.write_bytes(whole[: len(whole) - 700])  # inside the last fragment of the last lidar packet
    code, _, err = cli(["run", str(pcap), "--poses", str(drive[1]), "--out", str(tmp_path / "o"), *RUN], capsys)
    assert code == 0, err
    warnings_said = [line for line in err.splitlines() if "warning" in line]
    assert len(warnings_said) == 1 and str(pcap) in warnings_said[0], err
    assert f"ends part-way through a {'record' if kind == 'pcap' else 'block'} at byte" in warnings_said[0]
    steps = (tmp_path / "o" / "steps.csv").read_text().splitlines()
    assert len(steps) == 1 + 3  # the last sweep lost its last packet: skipped as incomplete
    assert "incomplete_sweep" in (tmp_path / "o" / "summary.csv").read_text()


def test_a_cut_capture_is_said_through_the_runs_warn_and_by_convert(drive, tmp_path, capsys):
    """The note reaches a caller's warn (batch's jobs collect theirs so), not stderr behind its back."""
    from m3ed_eval import pipeline
    from m3ed_eval.config import RunConfig

    pcap = capture(tmp_path, drive)
    pcap.write_bytes(pcap.read_bytes()[:-700])
    said: list[str] = []
    config = RunConfig.from_options(rays=64, noise=("none",), poses=str(drive[1]))
    pipeline.run_evaluation(pcap, config, tmp_path / "o", quiet=True, warn=said.append)
    assert len(said) == 1 and str(pcap) in said[0] and "part-way through a record" in said[0], said
    assert capsys.readouterr().err == ""
    code, out, err = cli(["convert", str(pcap), str(tmp_path / "conv"), "--poses", str(drive[1])], capsys)
    assert code == 0, err
    (line,) = err.splitlines()
    assert line.startswith("apgame-eval: warning: ") and str(pcap) in line and "part-way through a record" in line


def test_a_capture_cut_inside_its_file_header_is_one_line(tmp_path, capsys, drive):
    pcap = capture(tmp_path, drive)
    pcap.write_bytes(pcap.read_bytes()[:10])
    code, _, err = cli(["info", str(pcap), "--poses", str(drive[1])], capsys)
    assert_one_line_error(code, err, str(pcap), "pcap file header cut short")


def test_wrong_port_is_one_line_naming_the_port_that_carries_the_packets(drive, tmp_path, capsys):
    payloads, metadata = drive_payloads(drive[0])
    moved = [(t, 7600 if port == LIDAR_PORT else port, p) for t, port, p in payloads]
    pcap = write_pcap(tmp_path / "moved.pcap", frames_of(moved))
    pcap.with_suffix(".json").write_text(metadata)
    code, _, err = cli(["info", str(pcap), "--poses", str(drive[1])], capsys)
    assert_one_line_error(code, err, str(pcap), "no datagrams on UDP port 7502", "pass --lidar-port 7600")
    code, out, err = cli(["info", str(pcap), "--poses", str(drive[1]), "--lidar-port", "7600"], capsys)
    assert code == 0 and "sweeps:" in out and " 4" in out, err


def test_metadata_of_another_sensor_is_one_line(drive, tmp_path, capsys):
    pcap = capture(tmp_path, drive)
    pcap.with_suffix(".json").write_text(ous.make_metadata("512x10", 32))
    code, _, err = cli(["run", str(pcap), "--poses", str(drive[1]), "--out", str(tmp_path / "o")], capsys)
    assert_one_line_error(code, err, str(pcap), "do not fit", "6464 bytes (32 beams", "3392 bytes")
    assert not (tmp_path / "o").exists()


def test_metadata_that_is_not_utf8_is_one_line(drive, tmp_path, capsys):
    # as an M3ED file's metadata: bytes replaced by U+FFFD would hide what the file says
    pcap = capture(tmp_path, drive)
    text = pcap.with_suffix(".json").read_bytes()
    pcap.with_suffix(".json").write_bytes(text.replace(b'"prod_line": "', b'"prod_line": "\xff', 1))
    code, _, err = cli(["info", str(pcap), "--poses", str(drive[1])], capsys)
    assert_one_line_error(code, err, str(pcap.with_suffix(".json")), "not UTF-8 text")


@pytest.mark.parametrize(
    "edit, args, expected",
    [
        ("no_metadata", [], "no sensor metadata: expected drive.json beside it; pass --metadata FILE"),
        ("none", ["--no-poses"], "holds no poses; pass --poses FILE"),
        ("none", ["--return", "second"], "--return second needs an Ouster dual-return profile"),
        ("none", ["--lidar-topic", "/os/lidar"], "--lidar-topic only apply to ROS bags"),
        ("link_147", [], "link type 147 is not one this reader knows"),
        ("not_a_capture", [], "not a pcap or pcapng capture"),
    ],
)
def test_bad_captures_and_options_are_one_line(edit, args, expected, drive, tmp_path, capsys):
    pcap = capture(tmp_path, drive)
    if edit == "no_metadata":
        pcap.with_suffix(".json").unlink()
    if edit == "link_147":
        raw = bytearray(pcap.read_bytes())
        struct.pack_into("<I", raw, 20, 147)
        pcap.write_bytes(bytes(raw))
    if edit == "not_a_capture":
        pcap.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(100))
    pose_args = [] if args == ["--no-poses"] else ["--poses", str(drive[1])]
    argv = ["run", str(pcap), *pose_args, *[a for a in args if a != "--no-poses"], "--out", str(tmp_path / "o")]
    code, _, err = cli(argv, capsys)
    assert_one_line_error(code, err, str(pcap), expected)
    assert not (tmp_path / "o").exists()


def test_lidar_port_is_refused_for_an_m3ed_file(drive, tmp_path, capsys):
    code, _, err = cli(["info", str(drive[0]), "--lidar-port", "7502"], capsys)
    assert_one_line_error(code, err, str(drive[0]), "--lidar-port only apply to pcap captures")


@pytest.mark.parametrize("kind", ["pcap", "pcapng"])
def test_a_record_declaring_gigabytes_is_refused_before_it_is_read(kind, drive, tmp_path):
    pcap = capture(tmp_path, drive, f"bomb.{kind}", kind)
    raw = bytearray(pcap.read_bytes())
    if kind == "pcap":
        struct.pack_into("<II", raw, 24 + 8, 0x7FFFFFFF, 0x7FFFFFFF)  # the first record's lengths
        at = 24
    else:
        shb_len = struct.unpack_from("<I", raw, 4)[0]
        idb_len = struct.unpack_from("<I", raw, shb_len + 4)[0]
        at = shb_len + idb_len
        struct.pack_into("<I", raw, at + 4, 0x7FFFFFFC)  # the first packet block's length
    pcap.write_bytes(bytes(raw))
    code, err, peak_mb = run_cli_measured("info", str(pcap), "--poses", str(drive[1]))
    assert_one_line_error(code, err, str(pcap), f"at byte {at}", f"over {MAX_CAPTURE_BLOCK_BYTES}")
    assert peak_mb < PEAK_RSS_LIMIT_MB


def test_open_dataset_finds_a_capture_by_its_magic_number(drive, tmp_path):
    pcap = capture(tmp_path, drive)
    renamed = tmp_path / "recording.bin"
    shutil.copy(pcap, renamed)
    ds = open_dataset(renamed, pose_path=drive[1], metadata_path=pcap.with_suffix(".json"))
    assert isinstance(ds, PcapDataset) and len(ds) == 4


def test_a_sensor_on_its_own_clock_is_placed_at_the_capture_time(tmp_path):
    info_text = ous.make_metadata("512x10", 16, "RNG19_RFL8_SIG16_NIR16")
    info = ous.parse_metadata(info_text)
    boot_ns = 5_000_000_000 + np.arange(512, dtype=np.uint64) * 195_312  # 5 s after power-on
    sweeps = [ous.encode_sweep(np.full((16, 512), 4000), info, boot_ns + k * 100_000_000, frame_id=k) for k in range(2)]
    path, poses = profile_capture(tmp_path, "own_clock", sweeps, info_text)
    ds = PcapDataset(path, pose_path=poses)
    scans = list(ds)
    assert len(scans) == 2, ds.skipped
    assert ds.clock == "capture receive time (packet timestamps are on another clock)"
    for k, scan in enumerate(scans):
        capture_us = (10**18 + k * 100_000_000) / 1000  # the capture time of the sweep's first packet
        expected = capture_us + (boot_ns - boot_ns[0]).astype(np.float64) / 1000
        np.testing.assert_allclose(scan.column_ts_us, expected, rtol=0, atol=1e-3)


def test_without_a_port_in_the_metadata_the_one_port_of_lidar_sized_datagrams_is_taken(drive, tmp_path, capsys):
    import json

    pcap = capture(tmp_path, drive)
    doc = json.loads(pcap.with_suffix(".json").read_text())
    del doc["udp_port_lidar"]
    pcap.with_suffix(".json").write_text(json.dumps(doc))
    code, out, err = cli(["info", str(pcap), "--poses", str(drive[1]), "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["lidar_port"] == "7502 (the one port with lidar-sized datagrams)"
