"""M3ED reader on synthetic sequences: counts, skips, slicing, deskew, surfaces, memory, bad input.

Truth: the synthetic scene's signed distance functions and the closed-form trajectory.
"""

import shutil
import tracemalloc

import h5py
import numpy as np
import pytest
from cli_helpers import cli

from m3ed_eval.datasets.m3ed import M3EDDataset, M3EDWriter, pose_path_for, write_pose_file
from m3ed_eval.datasets.ouster import encode_sweep, make_metadata, parse_metadata
from m3ed_eval.datasets.poses import invert_rigid
from m3ed_eval.datasets.synth import load_scene, load_spec
from m3ed_eval.errors import InputError


def surface_errors(ds, scene):
    errors = []
    for scan in ds:
        _, cols = np.nonzero(scan.valid)
        errors.append(scene.distance_to_surface(scan.points_world(), scan.column_ts_us[cols]))
    return np.concatenate(errors)


def test_scans_have_the_file_timing_and_rigid_poses(synth_sequence):
    data_path, pose_path = synth_sequence
    ds = M3EDDataset(data_path)
    with h5py.File(data_path, "r") as f:
        ts_start, ts_end = f["ouster/ts_start"][()], f["ouster/ts_end"][()]
    assert len(ds) == len(ts_start) == 20 and ds.pose_path == pose_path and ds.name == "town"
    assert ds.input_files() == [data_path, pose_path]
    scans = list(ds)
    assert [s.index for s in scans] == list(range(20)) and ds.skipped == {}
    w = ds.info.w
    for s in scans:
        assert (s.ts_start_us, s.ts_end_us) == (ts_start[s.index], ts_end[s.index])
        # The synthetic sensor fires column j at ts_start + j * 100 ms / W (ns clock, truncated).
        np.testing.assert_allclose(s.column_ts_us, s.ts_start_us + np.arange(w) * 1e5 / w, atol=1e-3)
        assert s.xyz.shape == (64, 1024, 3) and s.valid.shape == s.range_m.shape == (64, 1024)
        assert np.all(s.range_m[~s.valid] == 0) and np.all(s.range_m[s.valid] > 0)
        R = s.column_poses[:, :3, :3]
        np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
        # Points move along their beams: xyz = range * direction + offset.
        rebuilt = s.range_m[..., None] * s.lut_direction + s.lut_offset
        np.testing.assert_allclose(rebuilt[s.valid], s.xyz[s.valid], atol=1e-9)


def test_column_poses_follow_the_closed_form_trajectory(synth_sequence):
    data_path, _ = synth_sequence
    spec, scene = load_spec(data_path), load_scene(data_path)
    T_world_ground = invert_rigid(scene.T_ground_world)
    for deskew in (True, False):
        for s in M3EDDataset(data_path, deskew=deskew, start=3, stop=6):
            t = s.column_ts_us if deskew else np.full(len(s.column_ts_us), float(s.ts_end_us))
            truth = T_world_ground[None] @ spec.trajectory().T_ground_sensor(t)
            # Lerp + SLERP between 100 Hz samples of a smooth drive: micrometres, microradians.
            np.testing.assert_allclose(s.column_poses, truth, atol=2e-5)


def test_points_land_on_the_scene_surfaces_only_with_deskew(synth_sequence):
    data_path, _ = synth_sequence
    scene = load_scene(data_path)
    # every third of the 20 sweeps, the last one included: the scene's distance field takes ~0.3 s a sweep
    picked = dict(start=1, step=3)
    err = surface_errors(M3EDDataset(data_path, **picked), scene)
    assert len(err) > 7 * 30_000
    assert np.percentile(err, 95) < 0.005 and err.max() < 0.02
    # Driving at 5 m/s and yawing, one pose per sweep misplaces points by decimetres.
    err_no_deskew = surface_errors(M3EDDataset(data_path, **picked, deskew=False), scene)
    assert np.percentile(err_no_deskew, 95) > 0.05


def test_start_stop_step_select_the_same_scans(synth_sequence):
    data_path, _ = synth_sequence
    full = {s.index: s for s in M3EDDataset(data_path)}
    ds = M3EDDataset(data_path, start=2, stop=15, step=4)
    assert len(ds) == 4
    got = list(ds)
    assert [s.index for s in got] == [2, 6, 10, 14]
    for s in got:
        np.testing.assert_array_equal(s.xyz, full[s.index].xyz)
        np.testing.assert_array_equal(s.column_poses, full[s.index].column_poses)
    assert len(M3EDDataset(data_path, start=18, stop=99)) == 2
    with pytest.raises(InputError, match="step"):
        M3EDDataset(data_path, step=0)


def truncate_pose_file(pose_path, t_first_us, t_last_us, out_path):
    with h5py.File(pose_path, "r") as f:
        ts, Ln_T_L0 = f["ts"][()], f["Ln_T_L0"][()]
    keep = (ts >= t_first_us) & (ts <= t_last_us)
    return write_pose_file(out_path, ts[keep], Ln_T_L0[keep])


def test_scans_outside_the_pose_table_are_skipped_and_counted(tmp_path, make_synth):
    data_path, pose_path = make_synth(tmp_path, scans=10, mode="512x10", beams=16)
    spec = load_spec(data_path)
    t0 = spec.t0_us  # sweep k spans [t0 + k 100 ms, t0 + k 100 ms + 99.8 ms]; poses every 10 ms
    short = truncate_pose_file(pose_path, t0 + 250_000, t0 + 800_000, tmp_path / "short_pose_gt.h5")
    # With deskew a sweep needs its whole time span: sweeps 3..7. Without, only ts_end: 2..7.
    for deskew, expected in ((True, [3, 4, 5, 6, 7]), (False, [2, 3, 4, 5, 6, 7])):
        ds = M3EDDataset(data_path, pose_path=short, deskew=deskew)
        described = ds.describe()
        assert [s.index for s in ds] == expected
        assert ds.skipped == {"outside_pose_table": 10 - len(expected)}
        assert described["scans_outside_pose_table"] == 10 - len(expected)
        assert described["scans_to_evaluate"] == len(expected)
    # Poses from the truncated table are the full table's: same samples, same interpolation.
    full = {s.index: s for s in M3EDDataset(data_path)}
    for s in M3EDDataset(data_path, pose_path=short):
        np.testing.assert_allclose(s.column_poses, full[s.index].column_poses, atol=1e-12)


def write_sequence(prefix, metadata, timestamps_ns_fn, n_sweeps, t0_us=5_000_000, column_valid=None):
    """A hand-made sequence: constant 10 m ranges, chosen packet clock, identity poses."""
    info = parse_metadata(metadata)
    with M3EDWriter(prefix, metadata, info.packet_size, info.packets_per_frame) as writer:
        for k in range(n_sweeps):
            start = t0_us + 100_000 * k
            ts_ns = timestamps_ns_fn(start)
            packets = encode_sweep(
                np.full((info.h, info.w), 10_000), info, ts_ns, frame_id=k, column_valid=column_valid
            )
            writer.write_sweep(packets, start, start + 99_000)
    ts = t0_us - 50_000 + 10_000.0 * np.arange(10 * n_sweeps + 11)
    write_pose_file(f"{prefix}_pose_gt.h5", ts, np.repeat(np.eye(4)[None], len(ts), 0))
    return info


@pytest.mark.parametrize("clock", ["zero", "other_epoch", "same"])
def test_column_times_fall_back_to_a_ramp_when_packets_are_on_another_clock(tmp_path, clock):
    metadata = make_metadata("512x10", beams=16)
    w = 512
    fns = {
        "zero": lambda start: np.zeros(w, np.uint64),
        "other_epoch": lambda start: (1_700_000_000_000_000_000 + start * 1000 + np.arange(w) * 195_000).astype(
            np.uint64
        ),
        "same": lambda start: (start * 1000 + np.arange(w) * 190_000).astype(np.uint64),
    }
    write_sequence(tmp_path / "clock", metadata, fns[clock], 3)
    for s in M3EDDataset(tmp_path / "clock_data.h5"):
        if clock == "same":
            expected = s.ts_start_us + np.arange(w) * 190.0
        else:
            expected = s.ts_start_us + 99_000.0 * np.arange(w) / (w - 1)
        np.testing.assert_allclose(s.column_ts_us, expected, atol=1e-6)


def test_sweeps_without_valid_columns_are_skipped(tmp_path):
    metadata = make_metadata("512x10", beams=16)
    write_sequence(tmp_path / "dead", metadata, lambda start: (start * 1000 + np.arange(512) * 195_000).astype(np.uint64),
                   2, column_valid=np.zeros(512, bool))  # fmt: skip
    ds = M3EDDataset(tmp_path / "dead_data.h5")
    assert list(ds) == [] and ds.skipped == {"no_valid_columns": 2}


def test_dead_columns_are_flagged_so_no_return_free_skips_them(tmp_path):
    metadata = make_metadata("512x10", beams=16)
    column_valid = np.ones(512, bool)
    column_valid[96:128] = False  # two whole packets: a sensor marks packets invalid, not single columns
    write_sequence(tmp_path / "gap", metadata, lambda start: (start * 1000 + np.arange(512) * 195_000).astype(np.uint64),
                   1, column_valid=column_valid)  # fmt: skip
    (scan,) = list(M3EDDataset(tmp_path / "gap_data.h5"))
    np.testing.assert_array_equal(scan.extra["column_valid"], column_valid)
    assert not scan.valid[:, 96:128].any() and scan.valid[:, column_valid].all()


def test_reading_streams_one_sweep_at_a_time(tmp_path, synth_sequence, monkeypatch):
    data_path, pose_path = synth_sequence
    # A long file: the first sweep's packets repeated 60 times (48 MB uncompressed).
    with h5py.File(data_path, "r") as f:
        packets = f["ouster/data"][0][:, :-1]
        metadata = f["ouster/metadata"][()].decode()
        t0 = int(f["ouster/ts_start"][0])
    info = parse_metadata(metadata)
    n = 60
    with M3EDWriter(tmp_path / "long", metadata, info.packet_size, info.packets_per_frame) as writer:
        for k in range(n):
            writer.write_sweep(packets, t0 + 100_000 * k, t0 + 100_000 * k + 99_903)
    ts = t0 - 100_000 + 10_000.0 * np.arange(10 * n + 20)
    write_pose_file(tmp_path / "long_pose_gt.h5", ts, np.repeat(np.eye(4)[None], len(ts), 0))
    reads = []
    original = h5py.Dataset.__getitem__

    def recording_getitem(self, key):
        if self.name == "/ouster/data":
            reads.append(key)
        return original(self, key)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", recording_getitem)
    total_bytes = n * info.packets_per_frame * (info.packet_size + 1)

    def traced_peak(stop):
        ds = M3EDDataset(tmp_path / "long_data.h5", stop=stop)  # opening decodes sweep 0 (the metadata check)
        reads.clear()
        tracemalloc.start()
        try:
            count = sum(1 for _ in ds)
            return count, tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    count_short, peak_short = traced_peak(5)
    count, peak = traced_peak(None)
    assert (count_short, count) == (5, n)
    assert reads == list(range(n))  # one integer index (= one (1, P, B) chunk) per scan
    # Memory stays flat with the file's length and far below the data's size.
    assert peak < 1.25 * peak_short and peak < total_bytes / 3, (peak_short, peak, total_bytes)


@pytest.mark.parametrize("metadata_kind", ["bytes_scalar", "str_array1", "vlen_bytes"])
def test_real_m3ed_extras_are_ignored_and_metadata_in_any_string_form_is_read(tmp_path, make_synth, metadata_kind):
    data_path, pose_path = make_synth(tmp_path, scans=3, mode="512x10", beams=16)
    reference = [s.points_world() for s in M3EDDataset(data_path)]
    with h5py.File(data_path, "a") as f:
        text = f["ouster/metadata"][()]
        text = text.decode() if isinstance(text, bytes) else str(text if np.ndim(text) == 0 else text[0])
        del f["ouster/metadata"]
        if metadata_kind == "bytes_scalar":
            f.create_dataset("ouster/metadata", data=np.bytes_(text.encode()))
        elif metadata_kind == "str_array1":
            f.create_dataset("ouster/metadata", data=[text], dtype=h5py.string_dtype("utf-8"))
        else:
            f.create_dataset("ouster/metadata", data=text.encode(), dtype=h5py.string_dtype("ascii"))
        # what a real M3ED data file also holds, all of which the reader must ignore
        f.create_dataset("ouster/imu/accel", data=np.zeros((30, 3)))
        f.create_dataset("prophesee/left/xs", data=np.arange(1000, dtype=np.uint16), compression="lzf")
        f.create_dataset("ovc/left/data", data=np.zeros((2, 8, 8), np.uint8), chunks=(1, 8, 8))
        f.attrs["version"] = "1.2"
    got = [s.points_world() for s in M3EDDataset(data_path, pose_path=pose_path)]
    assert len(got) == len(reference)
    for a, b in zip(got, reference):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- bad input via the CLI


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    from m3ed_eval.datasets.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("small") / "small", scans=3, mode="512x10", beams=16)


def replace_dataset(path, name, data):
    with h5py.File(path, "a") as f:
        if name in f:
            del f[name]
        if data is not None:
            f.create_dataset(name, data=data)


def break_poses(pose_path, defect):
    with h5py.File(pose_path, "a") as f:
        T, ts = f["Ln_T_L0"][()], f["ts"][()]
        if defect == "nan":
            T[4, 1, 3] = np.nan
        elif defect == "non_rigid":
            T[4, :3, :3] *= 1.2
        elif defect == "non_monotonic":
            ts[6] = ts[3]
        elif defect == "far":
            T[4, 0, 3] = 1e20  # one absurd pose (Ln_T_L0 with identity-like rotation: as far in the world)
        elif defect == "jump":
            T[4:, 0, 3] -= 30.0  # 30 m between two poses 10 ms apart, then the same drive
        del f["Ln_T_L0"], f["ts"]
        f["Ln_T_L0"], f["ts"] = T, ts


BAD_INPUTS = {
    "missing_file": ("no such file", lambda d, p: d.unlink()),
    "not_hdf5": ("not an HDF5 file", lambda d, p: d.write_text("hello, not HDF5\n")),
    "missing_data": ("/ouster/data", lambda d, p: replace_dataset(d, "ouster/data", None)),
    "missing_metadata": ("/ouster/metadata", lambda d, p: replace_dataset(d, "ouster/metadata", None)),
    "missing_ts_start": ("/ouster/ts_start", lambda d, p: replace_dataset(d, "ouster/ts_start", None)),
    "ts_end_length": ("ts_end", lambda d, p: replace_dataset(d, "ouster/ts_end", np.arange(2, dtype=np.int64))),
    "wrong_packet_size": ("bytes", lambda d, p: replace_dataset(d, "ouster/data", np.zeros((3, 32, 1000), np.uint8))),
    "metadata_not_json": ("metadata", lambda d, p: replace_dataset(d, "ouster/metadata", "{not json")),
    "metadata_not_ouster": ("metadata", lambda d, p: replace_dataset(d, "ouster/metadata", '{"hello": 1}')),
    "missing_pose_file": ("--poses", lambda d, p: p.unlink()),
    "pose_not_hdf5": ("not an HDF5 file", lambda d, p: p.write_bytes(b"\x00" * 100)),
    "pose_missing_ts": ("ts", lambda d, p: replace_dataset(p, "ts", None)),
    "pose_nan": ("NaN", lambda d, p: break_poses(p, "nan")),
    "pose_non_rigid": ("not a rigid", lambda d, p: break_poses(p, "non_rigid")),
    "pose_non_monotonic": ("not strictly increasing", lambda d, p: break_poses(p, "non_monotonic")),
    "pose_far": ("pose 4 lies", lambda d, p: break_poses(p, "far")),
    "pose_jump": ("m/s, over the 100 m/s", lambda d, p: break_poses(p, "jump")),
}


@pytest.mark.parametrize("defect", list(BAD_INPUTS))
def test_bad_input_is_one_line_naming_the_file_and_exit_2(defect, small_sequence, tmp_path, capsys):
    words, damage = BAD_INPUTS[defect]
    data_path, pose_path = (tmp_path / small_sequence[0].name, tmp_path / small_sequence[1].name)
    shutil.copy(small_sequence[0], data_path)
    shutil.copy(small_sequence[1], pose_path)
    damage(data_path, pose_path)
    capsys.readouterr()
    code, _, err = cli(["info", str(data_path)], capsys)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    named = pose_path if defect.startswith(("pose", "missing_pose")) else data_path
    assert str(named) in lines[0] and words in lines[0], lines[0]
    if defect == "missing_pose_file":
        assert "tried" in lines[0] and str(pose_path_for(data_path)) in lines[0]


def test_explicit_pose_path_overrides_the_default(small_sequence, tmp_path):
    data_path, pose_path = small_sequence
    other = tmp_path / "elsewhere.h5"
    shutil.copy(pose_path, other)
    ds = M3EDDataset(data_path, pose_path=other)
    assert ds.pose_path == other and len(list(ds)) == 3


def test_the_second_return_of_a_dual_profile_file_scores_as_the_drive_it_carries(make_synth, tmp_path, capsys):
    """A LEGACY drive re-encoded as RNG19_RFL8_SIG16_NIR16_DUAL with the drive on its second return
    and other ranges on its first: `--return second` scores it exactly as the original file."""
    import json

    from m3ed_eval.datasets.ouster import decode_sweep

    data, poses = make_synth(tmp_path, "legacy", scans=3, mode="512x10", beams=16, seed=4)
    with h5py.File(data, "r") as f:
        packets, ts_start, ts_end = f["ouster/data"][()], f["ouster/ts_start"][()], f["ouster/ts_end"][()]
        text = f["ouster/metadata"][()].decode()
    legacy = parse_metadata(text)
    doc = json.loads(text)
    doc["data_format"]["udp_profile_lidar"] = "RNG19_RFL8_SIG16_NIR16_DUAL"
    dual = parse_metadata(json.dumps(doc))
    with M3EDWriter(tmp_path / "dual", json.dumps(doc), dual.packet_size, dual.packets_per_frame) as writer:
        for k in range(packets.shape[0]):
            sweep = decode_sweep(packets[k], legacy)
            first = sweep.range_mm // 2 + 500 * (sweep.range_mm > 0)  # another surface, nearer
            encoded = encode_sweep(first, dual, sweep.timestamps_ns, frame_id=sweep.frame_id,
                                   column_valid=sweep.column_valid, range2_mm=sweep.range_mm)  # fmt: skip
            writer.write_sweep(encoded, int(ts_start[k]), int(ts_end[k]))
    shutil.copy(poses, tmp_path / "dual_pose_gt.h5")
    runs = {"legacy": [str(data)], "second": [str(writer.data_path), "--return", "second"]}
    runs["first"] = [str(writer.data_path)]
    for name, args in runs.items():
        code, _, err = cli(["run", *args, "--out", str(tmp_path / name), "--rays", "64", "--noise", "none"], capsys)
        assert code == 0, err
    steps = {name: (tmp_path / name / "steps.csv").read_bytes() for name in runs}
    assert steps["second"] == steps["legacy"] and steps["first"] != steps["legacy"]
    code, _, err = cli(["run", str(data), "--return", "second", "--out", str(tmp_path / "refused")], capsys)
    assert code == 2 and err.count("\n") == 1 and not (tmp_path / "refused").exists(), err
    assert f"{data}: --return second needs an Ouster dual-return profile, but the recording holds LEGACY" in err
