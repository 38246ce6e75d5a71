"""Damaged and hostile input: fuzzed metadata and packets, a corrupted lzf chunk, sweep
validation, metadata that does not match the data, HDF5 files reading outside themselves,
control characters, and out-of-range measurement ids writing nothing outside the arrays.

Packets come from our encoder (read back by ouster-sdk in test_ouster.py) and are damaged at the byte
offsets of Ouster's documented layout (Ouster's packet format documentation), written out here, not taken from our code.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
from cli_helpers import cli
from fuzz_kit import examples
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from m3ed_eval.datasets import ouster as ous
from m3ed_eval.datasets.m3ed import M3EDDataset, write_pose_file
from m3ed_eval.datasets.validate import check_sweep
from m3ed_eval.errors import InputError

MODE, BEAMS, W = "512x10", 16, 512
# Appendix A, LEGACY with h beams: column block 16 + 12h + 4 bytes; measurement id at 8, frame
# id at 10, status u32 at 16 + 12h; 16 columns per packet.
COL = 16 + 12 * BEAMS + 4
PACKET = 16 * COL
STATUS_AT = 16 + 12 * BEAMS


def metadata_text() -> str:
    return ous.make_metadata(MODE, beams=BEAMS)


def sdk_sweep_packets(text: str, t0_ns: int, frame_id: int, rng) -> np.ndarray:
    """One sweep (P, packet_size) from our encoder (checked against ouster-sdk's reader in
    test_ouster.py): random ranges, a 100 ms column clock from t0_ns, every column valid."""
    info = ous.parse_metadata(text)
    range_mm = rng.integers(500, 60_000, (info.h, info.w))
    timestamps_ns = t0_ns + np.arange(W, dtype=np.uint64) * np.uint64(100_000_000 // W)
    return ous.encode_sweep(range_mm, info, timestamps_ns, frame_id=frame_id, column_valid=np.ones(W, bool))


def write_m3ed(prefix, sweeps, text=None, t0_us=5_000_000, chunks_of=1, compression="lzf", ts_start=None):
    """An M3ED pair from sdk packets: sweep k starts at t0 + 100 ms k; identity poses."""
    text = text or metadata_text()
    n = len(sweeps)
    data_path = f"{prefix}_data.h5"
    with h5py.File(data_path, "w") as f:
        rows = np.zeros((n, sweeps[0].shape[0], PACKET + 1), np.uint8)
        rows[:, :, :PACKET] = np.stack(sweeps)
        f.create_dataset("ouster/data", data=rows, chunks=(chunks_of, *rows.shape[1:]), compression=compression)
        f["ouster/metadata"] = text
        start = t0_us + 100_000 * np.arange(n) if ts_start is None else np.asarray(ts_start)
        f["ouster/ts_start"] = start.astype(np.int64)
        f["ouster/ts_end"] = (start + 99_900).astype(np.int64)
    ts = t0_us - 50_000 + 10_000.0 * np.arange(10 * n + 11)
    write_pose_file(f"{prefix}_pose_gt.h5", ts, np.repeat(np.eye(4)[None], len(ts), 0))
    return data_path


def make_sweeps(n, rng, text=None, t0_us=5_000_000):
    text = text or metadata_text()
    return [sdk_sweep_packets(text, (t0_us + 100_000 * k) * 1000, k, rng) for k in range(n)]


def assert_one_line_error(argv, capsys, *fragments):
    capsys.readouterr()
    code, _, err = cli(argv, capsys)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("apgame-eval: error:"), err
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def assert_same_scan(a, b):
    assert (a.index, a.ts_start_us, a.ts_end_us) == (b.index, b.ts_start_us, b.ts_end_us)
    for name in ("range_m", "xyz", "valid", "column_ts_us", "column_poses"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# ---------------------------------------------------------------------------------------------
# Fuzzing: only InputError or a valid result


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)
FIELDS = ("beam_altitude_angles", "beam_azimuth_angles", "lidar_mode", "data_format", "lidar_to_sensor_transform",
          "lidar_origin_to_beam_origin_mm", "beam_to_lidar_transform", "prod_sn", "initialization_id")  # fmt: skip


def parse_or_input_error(text):
    try:
        info = ous.parse_metadata(text, source="fuzz.json")
    except InputError as exc:
        assert "fuzz.json" in str(exc) and "\n" not in str(exc)
        return None
    assert info.h == info.beam_altitude_angles.size == info.beam_azimuth_angles.size > 0
    assert info.w == ous.LIDAR_MODES[info.mode][0] and info.w % info.columns_per_packet == 0
    return info


FUZZ = settings(max_examples=examples(120), deadline=None, suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(doc=JSON)
def test_parse_metadata_random_json(doc):
    parse_or_input_error(json.dumps(doc))


@FUZZ
@given(field=st.sampled_from(FIELDS), value=JSON, nested=st.booleans())
def test_parse_metadata_mutated_field(field, value, nested):
    doc = json.loads(ous.make_metadata(MODE, beams=BEAMS, shape="nested" if nested else "flat"))
    target = doc
    if nested:
        target = next((sec for sec in doc.values() if isinstance(sec, dict) and field in sec), doc)
    target[field] = value
    parse_or_input_error(json.dumps(doc))


@FUZZ
@given(data=st.data())
def test_parse_metadata_mutated_text(data):
    text = bytearray(metadata_text().encode())
    for _ in range(data.draw(st.integers(1, 8))):
        pos = data.draw(st.integers(0, len(text) - 1))
        text[pos] = data.draw(st.integers(0, 255))
    parse_or_input_error(bytes(text))


@pytest.mark.parametrize("text, words", [
    ("[" * 100_000 + "]" * 100_000, "deeper"),
    ('{"lidar_mode": ' + "7" * 5000 + "}", "5000 digits"),
    ('{"beam_altitude_angles": [[1, 2], [3]], "beam_azimuth_angles": [1, 2]}', "beam_altitude_angles"),
])  # fmt: skip
def test_parse_metadata_limits_are_input_errors(text, words):
    with pytest.raises(InputError, match=words):
        ous.parse_metadata(text, source="deep.json")


def test_non_rigid_lidar_to_sensor_is_an_input_error():
    doc = json.loads(metadata_text())
    doc["lidar_to_sensor_transform"] = [2, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 36.18, 0, 0, 0, 1]
    with pytest.raises(InputError, match="lidar_to_sensor_transform is not a rigid"):
        ous.parse_metadata(json.dumps(doc), source="m.json")


@pytest.fixture(scope="module", params=["LEGACY", "RNG19_RFL8_SIG16_NIR16"])
def clean_sweep(request):
    text = ous.make_metadata(MODE, beams=BEAMS, profile=request.param)
    return text, sdk_sweep_packets(text, 5_000_000_000, 7, np.random.default_rng(5))


def assert_valid_result(sweep, info):
    h, w = info.h, info.w
    assert sweep.range_mm.shape == (h, w) and sweep.xyz.shape == (h, w, 3) and sweep.valid.shape == (h, w)
    assert not np.any(sweep.valid & ~sweep.column_valid[None, :])
    assert np.all(sweep.xyz[~sweep.valid] == 0) and np.all(np.isfinite(sweep.xyz))
    assert np.all(sweep.range_mm <= ous.LEGACY_RANGE_MASK)
    assert check_sweep(sweep, info) in (None, "incomplete_sweep", "no_valid_columns", "bad_packet",
                                        "bad_timestamps", "too_few_valid_columns", "damaged_packets")  # fmt: skip


@FUZZ
@given(data=st.data())
def test_decode_sweep_bit_flipped_packets(clean_sweep, data):
    text, packets = clean_sweep
    info = ous.parse_metadata(text)
    flat = packets.copy().reshape(-1)
    for _ in range(data.draw(st.integers(1, 64))):
        bit = data.draw(st.integers(0, flat.size * 8 - 1))
        flat[bit // 8] ^= np.uint8(1 << (bit % 8))
    assert_valid_result(ous.decode_sweep(flat.reshape(packets.shape), info), info)


@FUZZ
@given(data=st.data())
def test_decode_sweep_random_packets(clean_sweep, data):
    info = ous.parse_metadata(clean_sweep[0])
    n = data.draw(st.integers(0, 40))
    size = info.packet_size
    stride = data.draw(st.sampled_from([size, size + 1, size - 1, 7]))
    seed = data.draw(st.integers(0, 2**32 - 1))
    packets = np.random.default_rng(seed).integers(0, 256, (n, stride), dtype=np.uint8)
    try:
        sweep = ous.decode_sweep(packets, info, source="fuzz packets")
    except InputError as exc:
        assert stride not in (size, size + 1) and "fuzz packets" in str(exc)
        return
    assert_valid_result(sweep, info)


# ---------------------------------------------------------------------------------------------
# Out-of-range measurement ids write nothing outside the arrays


def hostile_packets(rng, n=32):
    """Random LEGACY packets whose columns are all valid with measurement ids anywhere in u16."""
    packets = rng.integers(0, 256, (n, PACKET), dtype=np.uint8)
    cols = packets.reshape(n, 16, COL)
    cols[:, :, STATUS_AT : STATUS_AT + 4] = np.frombuffer(np.uint32(1).tobytes(), np.uint8)
    mids = rng.choice([0, W - 1, W, W + 1, 0x7FFF, 0xFFFF], size=(n, 16)).astype("<u2")
    cols[:, :, 8:10] = mids.view(np.uint8).reshape(n, 16, 2)
    return packets


def test_out_of_range_ids_write_nothing_outside_the_arrays():
    info = ous.parse_metadata(metadata_text())
    h, w, cpp, pad = info.h, info.w, info.columns_per_packet, 4096
    packets = hostile_packets(np.random.default_rng(1))
    n = packets.shape[0]

    def guarded(shape, dtype, canary):
        """A view of `shape` in the middle of a buffer whose `pad` elements either side hold `canary`."""
        size = int(np.prod(shape))
        buf = np.full(size + 2 * pad, canary, dtype)
        return buf, buf[pad : pad + size].reshape(shape)

    bufs, views = zip(*[
        guarded((h, w), np.uint32, 0xA5A5A5A5), guarded((h, w), np.uint16, 0xA5A5), guarded((h, w), np.uint16, 0xA5A5),
        guarded((h, w), np.uint16, 0xA5A5), guarded((w,), np.uint64, 0xA5A5A5A5A5A5A5A5), guarded((w,), np.uint16, 0xA5A5),
        guarded((w,), np.uint32, 0xA5A5A5A5), guarded((w,), np.bool_, True), guarded((n,), np.int64, -7),
        guarded((n * cpp,), np.int64, -7),
    ])  # fmt: skip
    for v in views:
        v[...] = 0
    ous._decode_packets(packets.reshape(-1), n, PACKET, ous.layout_for(info), ous.DecodeOut(*views))
    for buf, _view in zip(bufs, views):
        canary = buf[0]
        assert np.all(buf[:pad] == canary) and np.all(buf[-pad:] == canary)
    sweep = ous.decode_sweep(packets, info)
    assert check_sweep(sweep, info) == "bad_packet"


def test_out_of_range_ids_under_numba_boundscheck(tmp_path):
    script = textwrap.dedent(f"""
        import numpy as np
        from numba import njit
        from m3ed_eval.datasets import ouster as ous

        @njit
        def poke(a, i):
            a[i] = 1

        try:  # the check is on: an index past the end raises
            poke(np.zeros(3), 3)
            raise SystemExit("NUMBA_BOUNDSCHECK is not in effect")
        except IndexError:
            pass
        info = ous.parse_metadata(ous.make_metadata({MODE!r}, beams={BEAMS}))
        rng = np.random.default_rng(2)
        for _ in range(20):
            packets = rng.integers(0, 256, (40, info.packet_size), dtype=np.uint8)
            cols = packets.reshape(40, 16, -1)
            cols[:, :, {STATUS_AT}] = 1
            cols[:, :, 8:10] = rng.integers(0, 256, (40, 16, 2), dtype=np.uint8)
            ous.decode_sweep(packets, info)
        print("ok")
    """)
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "numba_cache"))
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


# ---------------------------------------------------------------------------------------------
# A corrupted lzf chunk, and damaged sweeps, are skipped and counted; the others read as clean


@pytest.fixture(scope="module")
def clean_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("clean")
    return write_m3ed(root / "clean", make_sweeps(5, np.random.default_rng(3)))


def copy_pair(src, dst_prefix):
    src_prefix = str(src)[: -len("_data.h5")]
    shutil.copy(src, f"{dst_prefix}_data.h5")
    shutil.copy(f"{src_prefix}_pose_gt.h5", f"{dst_prefix}_pose_gt.h5")
    return f"{dst_prefix}_data.h5"


def test_a_corrupted_lzf_chunk_skips_only_its_sweep(clean_file, tmp_path):
    path = copy_pair(clean_file, tmp_path / "bad")
    with h5py.File(path, "r") as f:
        chunk = f["ouster/data"].id.get_chunk_info(2)  # the chunk of sweep 2 of 5
    with open(path, "r+b") as fh:  # 0xFF opens an lzf back reference before the output's start
        fh.seek(chunk.byte_offset)
        fh.write(b"\xff" * chunk.size)
    clean, damaged = list(M3EDDataset(clean_file)), M3EDDataset(path)
    got = list(damaged)
    assert damaged.skipped == {"corrupt_chunk": 1}
    assert [s.index for s in got] == [0, 1, 3, 4]
    for a in got:
        assert_same_scan(a, clean[a.index])


def damage(packets, kind):
    """One damaged copy of a sweep's LEGACY packets (P, packet_size), at Appendix A offsets."""
    p = packets.copy()
    cols = p.reshape(p.shape[0], 16, COL)
    if kind == "frame_id":
        cols[5, :, 10:12] = [9, 9]  # packet 5 claims another frame
    elif kind == "repeated_ids":
        cols[:, :, 8:10] = np.arange(16, dtype="<u2").view(np.uint8).reshape(16, 2)  # every packet: columns 0-15
    elif kind == "id_beyond_width":
        cols[3, 2, 8:10] = np.frombuffer(np.uint16(W + 3).tobytes(), np.uint8)
    elif kind == "status_bits":
        cols[4, 0, STATUS_AT + 2] = 0x40
    elif kind == "time_backwards":
        cols[6, 0, 0:8] = np.frombuffer(np.uint64(1).tobytes(), np.uint8)
    elif kind == "time_jump":
        t = np.frombuffer(cols[7, 3, 0:8].tobytes(), "<u8")[0]
        cols[7:, :, 0:8] = np.frombuffer(np.uint64(t + 400_000_000).tobytes(), np.uint8)  # +0.4 s for the rest
    elif kind == "few_valid":
        cols[8:, :, 16 : STATUS_AT + 4] = 0  # 8 of 32 packets valid (25% of the columns), the rest zeroed
    return p


DAMAGE = {
    "frame_id": "bad_packet", "repeated_ids": "bad_packet", "id_beyond_width": "bad_packet",
    "status_bits": "bad_packet", "time_backwards": "bad_timestamps", "time_jump": "bad_timestamps",
    "few_valid": "too_few_valid_columns",
}  # fmt: skip


@pytest.mark.parametrize("kind", list(DAMAGE))
def test_damaged_sweeps_are_skipped_by_reason(tmp_path, kind):
    sweeps = make_sweeps(3, np.random.default_rng(4))
    clean = list(M3EDDataset(write_m3ed(tmp_path / "clean", sweeps)))
    sweeps[1] = damage(sweeps[1], kind)
    ds = M3EDDataset(write_m3ed(tmp_path / "bad", sweeps))
    got = list(ds)
    assert ds.skipped == {DAMAGE[kind]: 1}
    assert [s.index for s in got] == [0, 2]
    for a in got:
        assert_same_scan(a, clean[a.index])


def test_min_valid_columns_is_a_reader_option(tmp_path):
    rng = np.random.default_rng(6)
    text = metadata_text()
    sweeps = [sdk_sweep_packets(text, (5_000_000 + 100_000 * k) * 1000, k, rng) for k in range(2)]
    for p in sweeps:  # packets 13-31 arrive with every column invalid, zeroed as a sensor sends them
        p.reshape(32, 16, COL)[13:, :, 16 : STATUS_AT + 4] = 0  # channels and status: 208 of 512 columns valid
    path = write_m3ed(tmp_path / "few", sweeps)
    ds = M3EDDataset(path)
    assert list(ds) == [] and ds.skipped == {"too_few_valid_columns": 2}
    scans = list(M3EDDataset(path, min_valid_columns=0.3))
    assert len(scans) == 2 and scans[0].column_valid.sum() == 208
    with pytest.raises(InputError, match="min_valid_columns"):
        M3EDDataset(path, min_valid_columns=1.5)


def test_many_sweeps_per_chunk_read_the_same_with_a_chunk_sized_cache(clean_file, tmp_path):
    sweeps = make_sweeps(5, np.random.default_rng(3))
    path = write_m3ed(tmp_path / "big_chunks", sweeps, chunks_of=5)
    ds = M3EDDataset(path)
    assert ds._cache_bytes >= 5 * 32 * (PACKET + 1)
    for a, b in zip(ds, M3EDDataset(clean_file)):
        assert_same_scan(a, b)


# ---------------------------------------------------------------------------------------------
# Metadata against the data, sweep order, files reading outside themselves: bad input


def test_mode_that_does_not_match_the_packets(tmp_path, capsys):
    doc = json.loads(metadata_text())
    doc["lidar_mode"] = "1024x10"  # with 16 beams the packet size still matches, the packet count does not
    del doc["data_format"]["columns_per_frame"]
    path = write_m3ed(tmp_path / "mode", make_sweeps(2, np.random.default_rng(1)), text=json.dumps(doc))
    line = assert_one_line_error(["info", path], capsys, path, "32 packets per sweep", "1024x10", "1024")
    assert "512 columns" in line


def test_sweeps_in_reversed_time_order(tmp_path, capsys):
    sweeps = make_sweeps(3, np.random.default_rng(1))
    path = write_m3ed(tmp_path / "rev", sweeps, ts_start=[5_200_000, 5_100_000, 5_000_000])
    assert_one_line_error(["info", path], capsys, path, "reversed time order", "5100000", "5200000")


@pytest.mark.parametrize("dtype", [np.complex128, np.bool_])
def test_sweep_times_that_are_not_real_numbers_are_refused(tmp_path, capsys, dtype):
    # complex times passed as "numbers" and lost their imaginary part with a warning on stderr
    path = write_m3ed(tmp_path / "cx", make_sweeps(2, np.random.default_rng(1)))
    with h5py.File(path, "r+") as f:
        start = f["ouster/ts_start"][:]
        del f["ouster/ts_start"]
        f["ouster/ts_start"] = start.astype(dtype)
    assert_one_line_error(["info", path], capsys, path, "/ouster/ts_start: expected finite real timestamps")


def test_non_rigid_lidar_to_sensor_in_a_file(tmp_path, capsys):
    doc = json.loads(metadata_text())
    doc["lidar_to_sensor_transform"][0] = -1.3
    path = write_m3ed(tmp_path / "skew", make_sweeps(1, np.random.default_rng(1)), text=json.dumps(doc))
    assert_one_line_error(["info", path], capsys, path, "not a rigid transform")


@pytest.mark.parametrize(
    "field, index, value, needle",
    [
        ("lidar_to_sensor_transform", 11, 1e300, "lidar_to_sensor_transform's translation"),
        ("beam_to_lidar_transform", 3, 1e30, "beam_to_lidar_transform's translation"),
        ("beam_to_lidar_transform", 0, 3.0, "beam_to_lidar_transform is not a rigid transform"),
        ("lidar_origin_to_beam_origin_mm", None, -2e4, "lidar_origin_to_beam_origin_mm"),
    ],
)
def test_frames_far_apart_or_not_rigid_in_the_metadata_are_refused_at_open(
    tmp_path, capsys, field, index, value, needle
):
    # a sensor's frames are tens of mm apart: metres off would put every point out of the map's key range
    doc = json.loads(metadata_text())
    if index is None:
        doc[field] = value
    else:
        doc[field][index] = value
    path = write_m3ed(tmp_path / "far", make_sweeps(1, np.random.default_rng(1)), text=json.dumps(doc))
    assert_one_line_error(["info", path], capsys, path, needle)


def test_external_storage_is_refused(clean_file, tmp_path, capsys):
    raw = tmp_path / "outside.bin"
    raw.write_bytes(b"\x00" * 8 * 5)
    path = copy_pair(clean_file, tmp_path / "ext")
    with h5py.File(path, "r+") as f:
        del f["ouster/ts_end"]
        f.create_dataset("ouster/ts_end", shape=(5,), dtype="<i8", external=[(str(raw), 0, 40)])
    assert_one_line_error(["info", path], capsys, path, "/ouster/ts_end", "external", "refused")


def test_virtual_sources_in_other_files_are_refused(clean_file, tmp_path, capsys):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["ts"] = np.arange(5, dtype=np.int64)
    path = copy_pair(clean_file, tmp_path / "virt")
    with h5py.File(path, "r+") as f:
        layout = h5py.VirtualLayout(shape=(5,), dtype=np.int64)
        layout[:] = h5py.VirtualSource(str(other), "ts", shape=(5,))
        del f["ouster/ts_start"]
        f.create_virtual_dataset("ouster/ts_start", layout)
    assert_one_line_error(["info", path], capsys, path, "/ouster/ts_start", "virtual", "refused")


@pytest.mark.parametrize("name", ["Ln_T_L0", "ts"])
def test_empty_pose_datasets_are_bad_input(clean_file, tmp_path, capsys, name):
    path = copy_pair(clean_file, tmp_path / "empty")
    pose = str(tmp_path / "empty_pose_gt.h5")
    with h5py.File(pose, "r+") as f:
        shape = (0, 4, 4) if name == "Ln_T_L0" else (0,)
        del f[name]
        f[name] = np.zeros(shape)
    assert_one_line_error(["info", path], capsys, pose, name, "empty")


def test_huge_integers_in_a_file_are_bad_input(tmp_path, capsys):
    text = metadata_text()
    assert '"initialization_id": 5431292' in text
    text = text.replace('"initialization_id": 5431292', '"initialization_id": ' + "9" * 5000)
    path = write_m3ed(tmp_path / "hugeint", make_sweeps(1, np.random.default_rng(1)), text=text)
    assert_one_line_error(["info", path], capsys, path, "5000 digits")


def test_info_escapes_control_characters_from_the_file(tmp_path, capsys):
    doc = json.loads(metadata_text())
    doc["prod_line"] = "OS-1-16\x1b[2J\x1b]0;owned\x07\r\n"
    path = write_m3ed(tmp_path / "esc", make_sweeps(1, np.random.default_rng(1)), text=json.dumps(doc))
    code, out, _ = cli(["info", path], capsys)
    assert code == 0
    assert "\x1b" not in out and "\x07" not in out and "\r" not in out
    sensor = next(line for line in out.splitlines() if line.startswith("sensor:"))
    assert "OS-1-16\\x1b[2J\\x1b]0;owned\\x07\\x0d\\x0a" in sensor
