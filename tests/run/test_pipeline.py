"""The evaluation loop against a plain step-by-step replay, ray sampling by brute force, cut-short runs."""

import csv
import math
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from cli_helpers import REPO, fail_pass_at
from learner_kit import brute_force_best_fixed_loss
from noise_reference import apply_noise

from m3ed_eval.config import OptionError, RunConfig
from m3ed_eval.datasets import open_dataset
from m3ed_eval.datasets.poses import quaternion_to_matrix
from m3ed_eval.datasets.scan import Scan
from m3ed_eval.errors import InputError, RunFailed
from m3ed_eval.learners import make_learner
from m3ed_eval.mapping import OccupancyMap
from m3ed_eval.noise import NOISE_STREAM, scan_rng
from m3ed_eval.pipeline import run_evaluation
from m3ed_eval.run import NoisePass, ScanStream, no_return_rays, sample_rays


@pytest.fixture(scope="module")
def small_sequence(tmp_path_factory):
    from m3ed_eval.datasets.synth import synthesize

    return synthesize(tmp_path_factory.mktemp("small") / "small", scans=7, mode="512x10", beams=16, seed=3)


def _read(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _hand_scan(index=3, h=4, w=8, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(h, w, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d[0, :3] = 0.0  # pixels without a beam model must never be sampled
    q = rng.normal(size=(w, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    poses = np.tile(np.eye(4), (w, 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(q)
    poses[:, :3, 3] = rng.normal(size=(w, 3)) * 5
    rng_m = rng.uniform(1, 20, (h, w))
    return Scan(
        index=index,
        ts_start_us=0,
        ts_end_us=100_000,
        xyz=rng_m[..., None] * d,
        range_m=rng_m,
        valid=np.ones((h, w), bool),
        column_ts_us=np.linspace(0, 1e5, w),
        column_poses=poses,
        lut_direction=d,
        lut_offset=np.zeros_like(d),
    )


def _candidates(scan):
    out = []
    h, w = scan.range_m.shape
    for i in range(h):
        for j in range(w):
            dvec = scan.lut_direction[i, j]
            if np.any(dvec != 0):
                T = scan.column_poses[j]
                out.append((i, j, T[:3, 3], T[:3, :3] @ dvec))
    return out


def _match(scan, rays):
    cands = _candidates(scan)
    picked = []
    for o, d in zip(rays.origins, rays.dirs):
        hits = [(i, j) for i, j, co, cd in cands if np.allclose(o, co, atol=1e-12) and np.allclose(d, cd, atol=1e-12)]
        assert len(hits) == 1
        picked.append(hits[0])
    return picked, len(cands)


def test_sample_rays_are_distinct_beams_at_their_own_column_pose():
    scan = _hand_scan()
    rays = sample_rays(scan, 10, seed=5)
    picked, n = _match(scan, rays)
    assert len(set(picked)) == 10 and n == 29
    again = sample_rays(scan, 10, seed=5)
    assert np.array_equal(again.dirs, rays.dirs) and np.array_equal(again.origins, rays.origins)
    other = sample_rays(_hand_scan(index=4), 10, seed=5)
    assert not np.array_equal(other.dirs, rays.dirs)


def test_sample_rays_with_replacement_when_fewer_beams_than_rays():
    scan = _hand_scan()
    rays = sample_rays(scan, 100, seed=1)
    picked, n = _match(scan, rays)
    assert len(picked) == 100 and len(set(picked)) <= n
    empty = _hand_scan()
    empty.lut_direction = np.zeros_like(empty.lut_direction)
    assert sample_rays(empty, 10, seed=1) is None


def _formula_columns(e_of, view_of, beta):
    """A replayed row's values of the formulas but fsmi: view gain, raw mean, clipped and negative counts."""
    row = {}
    for f in list(e_of)[1:]:
        row[f"expected@{f}"] = view_of[f]
        row[f"expected_raw_mean@{f}"] = e_of[f].mean()
        row[f"clipped@{f}"] = int(np.sum(e_of[f] > beta))
        row[f"negative@{f}"] = int(np.sum(e_of[f] < 0))
    return row


def _replay(data, cfg):
    """The evaluation written out plainly: rows per noise pass, its fsmi item data and that of
    every --expected formula (formula -> [(s, r, r*)]); a formula f's learners are `name@f`."""
    checked = cfg.checked()
    scans = list(open_dataset(data, **checked.dataset_options()))
    cfg = SimpleNamespace(**checked.flat(), online_learners=checked.learners.online)
    out = {}
    for noise in cfg.noise:
        m = OccupancyMap(resolution=cfg.resolution, max_range=cfg.max_range, min_range=cfg.min_range)
        learners = {
            (n if f == "fsmi" else f"{n}@{f}"): (
                f,
                make_learner(n, bins=cfg.bins, beta=cfg.beta, horizon=cfg.horizon, ogd_lr=cfg.ogd_lr),
            )
            for f in cfg.expected
            for n in cfg.online_learners
        }
        rows, logs = [], {f: [] for f in cfg.expected}
        for w0 in range(0, len(scans), cfg.horizon):
            window = scans[w0 : w0 + cfg.horizon]
            planned = []
            for sc in window:
                rays = sample_rays(sc, cfg.rays, cfg.seed)
                p = m.probe_rays(rays.origins, rays.dirs)
                gains = m.expected_gains(rays.origins, rays.dirs, cfg.expected)
                per_voxel = cfg.gain_unit == "bits-per-voxel"
                planned.append((rays, {f: g / p.voxel_counts if per_voxel else g for f, g in gains.items()}))
            updates = []
            for s, sc in enumerate(window):
                rays, e_of = planned[s]
                e = e_of["fsmi"]
                p = m.probe_rays(rays.origins, rays.dirs)
                if noise != "none":
                    sc = sc.with_ranges(apply_noise(sc.range_m, noise, scan_rng(cfg.seed, sc.index, NOISE_STREAM)))
                m.integrate(sc.origins_world(), sc.points_world())
                rs = p.realized_gain(m)
                if cfg.gain_unit == "bits-per-voxel":
                    rs = rs / p.voxel_counts
                gs = np.clip(rs, 0, cfg.beta)
                view_rs = sum(gs.tolist()) / len(gs)
                rsc = np.array([view_rs]) if cfg.level == "view" else gs
                r_of, view_of = {}, {}
                for f, e_f in e_of.items():
                    g = np.clip(e_f, 0, cfg.beta)
                    view_of[f] = sum(g.tolist()) / len(g)
                    r_of[f] = np.array([view_of[f]]) if cfg.level == "view" else g
                view_r, r = view_of["fsmi"], r_of["fsmi"]
                row = dict(
                    scan_index=sc.index,
                    expected=view_r,
                    realized=view_rs,
                    expected_raw_mean=e.mean(),
                    realized_raw_mean=rs.mean(),
                    known_voxels=m.stats()["known"],
                    clipped=int(np.sum(e > cfg.beta)),
                    negative=int(np.sum(e < 0)),
                    n_rays=len(e),
                    n=len(r),
                )
                row.update(_formula_columns(e_of, view_of, cfg.beta))
                for name, (f, lrn) in learners.items():
                    est = lrn.predict(r_of[f], s)
                    assert np.all((est >= 0) & (est <= cfg.beta))  # estimates are clipped like r*
                    row[f"estimate_{name}"] = est.mean()
                    row[f"error_{name}"] = np.abs(est - rsc).mean()
                rows.append(row)
                for f in cfg.expected:
                    logs[f].append((s, r_of[f], rsc))
                updates.append((s, r_of, rsc))
            for s, r_of, rsc in updates:
                for f, lrn in learners.values():
                    lrn.update(r_of[f], rsc, s)
        out[noise] = (rows, logs["fsmi"], logs)
    return out


def _best_fixed_loss(items_log, bins, beta, level):
    """ℓ*: view level, the best of every breakpoint of every cell by brute force; ray level, the
    clipped loss of the per-cell median offset (the bounded-memory upper bound)."""
    cells = np.concatenate(
        [s * bins + np.minimum(np.floor(r * bins / beta).astype(int), bins - 1) for s, r, _ in items_log]
    )
    r = np.concatenate([r for _, r, _ in items_log])
    rs = np.concatenate([rs for _, _, rs in items_log])
    if level == "view":
        return brute_force_best_fixed_loss(r, rs, cells, beta)
    offsets = {c: np.median(rs[cells == c] - r[cells == c]) for c in np.unique(cells)}
    return sum(np.abs(np.clip(r[cells == c] + o, 0, beta) - rs[cells == c]).sum() for c, o in offsets.items())


@pytest.mark.parametrize(
    "horizon,unit,level",
    [
        (1, "bits-per-ray", "view"),
        (3, "bits-per-voxel", "view"),
        (1, "bits-per-ray", "ray"),
        (3, "bits-per-voxel", "ray"),
    ],
)
def test_rows_and_summary_match_a_plain_replay(small_sequence, tmp_path, horizon, unit, level):
    data, _ = small_sequence
    beta = 1.0 if unit == "bits-per-ray" else 0.05
    cfg = RunConfig.from_options(
        noise=("none", "gaussian"),
        rays=48,
        max_range=20.0,
        bins=8,
        beta=beta,
        horizon=horizon,
        gain_unit=unit,
        level=level,
    )
    result = run_evaluation(data, cfg, tmp_path / "out", quiet=True, warn=lambda m: None)
    steps = _read(tmp_path / "out" / "steps.csv")
    summary = _read(tmp_path / "out" / "summary.csv")
    ref = _replay(data, cfg)
    for noise, (ref_rows, items_log, _) in ref.items():
        got = [r for r in steps if r["noise"] == noise]
        assert len(got) == len(ref_rows) == 7
        for g, e in zip(got, ref_rows):
            assert int(g["scan_index"]) == e["scan_index"] and int(g["n_rays"]) == e["n_rays"]
            assert int(g["known_voxels"]) == e["known_voxels"]
            for key in (
                "expected",
                "realized",
                "expected_raw_mean",
                "realized_raw_mean",
                "estimate_apg",
                "error_apg",
                "estimate_ogd",
                "error_ogd",
                "estimate_baseline",
                "error_baseline",
            ):
                assert math.isclose(float(g[key]), e[key], rel_tol=1e-9, abs_tol=1e-12), key
        srows = {r["learner"]: r for r in summary if r["noise"] == noise}
        assert set(srows) == {"baseline", "apg", "ogd", "hindsight"}
        n_items = sum(e["n"] for e in ref_rows)
        realized = np.array([e["realized"] for e in ref_rows])
        mae = {}
        for name in ("baseline", "apg", "ogd"):
            mae[name] = sum(e[f"error_{name}"] * e["n"] for e in ref_rows) / n_items
            view = np.mean(np.abs(np.array([e[f"estimate_{name}"] for e in ref_rows]) - realized))
            assert math.isclose(float(srows[name]["mae"]), mae[name], rel_tol=1e-9)
            assert math.isclose(float(srows[name]["mae_view"]), view, rel_tol=1e-9)
        # from the replay's mae: the 10-digit mae cells would move a small reduction by more than 1e-9
        assert math.isclose(
            float(srows["apg"]["reduction_pct"]), 100 * (1 - mae["apg"] / mae["baseline"]), rel_tol=1e-9
        )
        l_star = _best_fixed_loss(items_log, 8, beta, level)
        apg_loss = sum(e["error_apg"] * e["n"] for e in ref_rows)
        assert math.isclose(float(srows["apg"]["regret"]), apg_loss - l_star, rel_tol=1e-7, abs_tol=1e-9)
        assert math.isclose(float(srows["hindsight"]["mae"]), l_star / n_items, rel_tol=1e-7, abs_tol=1e-12)
        assert srows["baseline"]["regret"] == "" and srows["ogd"]["regret"] == ""
        n_rays = sum(e["n_rays"] for e in ref_rows)
        clipped = 100 * sum(e["clipped"] for e in ref_rows) / n_rays
        negative = 100 * sum(e["negative"] for e in ref_rows) / n_rays
        assert all(math.isclose(float(r["clipped_pct"]), clipped) for r in srows.values())
        assert all(math.isclose(float(r["negative_pct"]), negative) for r in srows.values())
        assert all(r["complete"] == "true" and r["steps"] == "7" and r["items"] == str(n_items) for r in srows.values())
        assert all(
            r["horizon"] == str(horizon) and r["gain_unit"] == unit and r["level"] == level for r in srows.values()
        )
    assert len(result.summary) == 8


ALL_FORMULAS = ("fsmi", "visible-entropy", "unknown", "average-entropy")


@pytest.mark.parametrize("unit,level,beta", [("bits-per-ray", "view", 8.0), ("bits-per-voxel", "ray", 0.5)])
def test_expected_formulas_match_a_plain_replay_and_leave_fsmi_as_alone(small_sequence, tmp_path, unit, level, beta):
    data, _ = small_sequence
    options = dict(noise=("none", "gaussian"), rays=48, max_range=20.0, bins=8, beta=beta, horizon=2)
    cfg = RunConfig.from_options(**options, gain_unit=unit, level=level, expected=ALL_FORMULAS)
    run_evaluation(data, cfg, tmp_path / "all", quiet=True, warn=lambda m: None)
    run_evaluation(data, cfg.replace(expected=("fsmi",)), tmp_path / "fsmi", quiet=True, warn=lambda m: None)
    steps, summary = _read(tmp_path / "all" / "steps.csv"), _read(tmp_path / "all" / "summary.csv")
    alone_steps, alone_summary = _read(tmp_path / "fsmi" / "steps.csv"), _read(tmp_path / "fsmi" / "summary.csv")
    # fsmi's columns and rows are those of the run with fsmi alone, cell for cell
    assert [{k: row[k] for k in alone_steps[0]} for row in steps] == alone_steps
    assert [r for r in summary if "@" not in r["learner"]] == alone_summary
    others = ALL_FORMULAS[1:]
    assert all(f"{c}@{f}" in steps[0] for f in others for c in ("expected", "expected_raw_mean"))
    assert all(
        f"{c}_{n}@{f}" in steps[0] for f in others for n in ("baseline", "apg", "ogd") for c in ("estimate", "error")
    )
    assert [r["learner"] for r in summary if r["noise"] == "none"] == [
        n if f == "fsmi" else f"{n}@{f}" for f in ALL_FORMULAS for n in ("baseline", "apg", "ogd", "hindsight")
    ]
    for noise, (ref_rows, _, logs) in _replay(data, cfg).items():
        got = [r for r in steps if r["noise"] == noise]
        assert len(got) == len(ref_rows) == 7
        for g, e in zip(got, ref_rows):
            for key, value in e.items():
                if key.startswith(("expected", "estimate_", "error_")):
                    assert math.isclose(float(g[key]), value, rel_tol=1e-9, abs_tol=1e-12), key
        srows = {r["learner"]: r for r in summary if r["noise"] == noise}
        n_items, n_rays = sum(e["n"] for e in ref_rows), sum(e["n_rays"] for e in ref_rows)
        for f in others:
            mae = {n: sum(e[f"error_{n}@{f}"] * e["n"] for e in ref_rows) / n_items for n in ("baseline", "apg", "ogd")}
            for n in ("baseline", "apg", "ogd"):
                row = srows[f"{n}@{f}"]
                assert math.isclose(float(row["mae"]), mae[n], rel_tol=1e-9)
                assert math.isclose(float(row["reduction_pct"]), 100 * (1 - mae[n] / mae["baseline"]), abs_tol=1e-6)
                clipped = 100 * sum(e[f"clipped@{f}"] for e in ref_rows) / n_rays
                negative = 100 * sum(e[f"negative@{f}"] for e in ref_rows) / n_rays
                assert math.isclose(float(row["clipped_pct"]), clipped) and math.isclose(
                    float(row["negative_pct"]), negative
                )
            l_star = _best_fixed_loss(logs[f], 8, beta, level)
            apg_loss = mae["apg"] * n_items
            assert math.isclose(float(srows[f"apg@{f}"]["regret"]), apg_loss - l_star, rel_tol=1e-7, abs_tol=1e-9)
            assert math.isclose(float(srows[f"hindsight@{f}"]["mae"]), l_star / n_items, rel_tol=1e-7, abs_tol=1e-12)
        # the formulas are different numbers, not one formula under four names
        views = {f: [e["expected" if f == "fsmi" else f"expected@{f}"] for e in ref_rows] for f in ALL_FORMULAS}
        assert len({tuple(v) for v in views.values()}) == len(ALL_FORMULAS)


def test_bits_per_voxel_realized_gains_stay_within_one_bit_per_voxel(small_sequence, tmp_path):
    data, _ = small_sequence
    run_evaluation(
        data,
        RunConfig.from_options(noise=("impulse",), rays=32, max_range=20.0, gain_unit="bits-per-voxel", beta=0.1),
        tmp_path,
        quiet=True,
        warn=lambda m: None,
    )
    for r in _read(tmp_path / "steps.csv"):
        assert abs(float(r["realized_raw_mean"])) <= 1.0
        assert 0 <= float(r["realized"]) <= 0.1


def _assert_cut_short_files_agree(out, noises=("none", "gaussian", "impulse")):
    """steps.csv holds whole passes' rows in pass order, and summary.csv counts exactly those rows."""
    steps, summary = _read(out / "steps.csv"), _read(out / "summary.csv")
    order = [noises.index(r["noise"]) for r in steps]
    assert order == sorted(order)
    assert summary and all(r["complete"] == "false" for r in summary)
    for noise in noises:
        rows = [r for r in steps if r["noise"] == noise]
        assert [int(r["step"]) for r in rows] == list(range(len(rows)))
        assert {r["steps"] for r in summary if r["noise"] == noise} == {str(len(rows))}
    return steps


def test_interrupted_run_keeps_rows_and_marks_summary_incomplete(small_sequence, tmp_path, monkeypatch):
    data, _ = small_sequence
    out = tmp_path / "out"
    run_evaluation(data, RunConfig.from_options(rays=16, max_range=15.0), out, quiet=True, warn=lambda m: None)
    assert {r["complete"] for r in _read(out / "summary.csv")} == {"true"}  # must not vouch for the rerun
    fail_pass_at(monkeypatch, KeyboardInterrupt(), "none", at_scan=3)
    with pytest.raises(KeyboardInterrupt):
        run_evaluation(data, RunConfig.from_options(rays=16, max_range=15.0), out, quiet=True, warn=lambda m: None)
    steps = _assert_cut_short_files_agree(out)
    assert sum(r["noise"] == "none" for r in steps) == 3
    assert (out / "config.json").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_a_pass_cut_inside_a_window_scores_hindsight_on_the_same_rays(small_sequence, tmp_path, monkeypatch):
    # Cut during the second horizon-2 window, after its first scan was scored: the summary must be
    # that of a complete run over the same three scans (apg's loss and l* over the same rays).
    data, _ = small_sequence
    cfg = dict(noise=("none",), rays=16, max_range=15.0, horizon=2)
    run_evaluation(data, RunConfig.from_options(stop=3, **cfg), tmp_path / "ref", quiet=True, warn=lambda m: None)
    original, calls = NoisePass.integrate, {"n": 0}

    def integrate(self, scan):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return original(self, scan)

    monkeypatch.setattr(NoisePass, "integrate", integrate)
    with pytest.raises(KeyboardInterrupt):
        run_evaluation(data, RunConfig.from_options(**cfg), tmp_path / "cut", quiet=True, warn=lambda m: None)
    ref = {r["learner"]: r for r in _read(tmp_path / "ref" / "summary.csv")}
    cut = {r["learner"]: r for r in _read(tmp_path / "cut" / "summary.csv")}
    assert all(r["complete"] == "false" for r in cut.values())
    for learner in ("baseline", "apg", "hindsight"):
        for column in ("steps", "items", "mae", "mae_view", "regret"):
            assert cut[learner][column] == ref[learner][column], (learner, column)


def test_a_run_with_no_scan_to_evaluate_is_bad_input_and_leaves_nothing(small_sequence, tmp_path):
    import h5py

    from m3ed_eval.datasets.m3ed import write_pose_file

    data, pose_path = small_sequence
    with h5py.File(pose_path) as f:  # poses for the first 40 ms only: before the first sweep ends
        ts, Ln_T_L0 = f["ts"][:5], f["Ln_T_L0"][:5]
    write_pose_file(tmp_path / "short_pose_gt.h5", ts, Ln_T_L0)
    out = tmp_path / "out" / "nested"  # neither folder exists: the run makes both, and removes both
    with pytest.raises(InputError, match=r"no scan could be evaluated \(7 outside pose table\)"):
        run_evaluation(
            data,
            RunConfig.from_options(rays=16, max_range=15.0, poses=str(tmp_path / "short_pose_gt.h5")),
            out,
            quiet=True,
            warn=lambda m: None,
        )
    assert not (tmp_path / "out").exists()
    out.mkdir(parents=True)  # a folder that was there before stays, empty
    with pytest.raises(InputError, match=r"0 scans selected"):
        run_evaluation(data, RunConfig.from_options(rays=16, start=50), out, quiet=True, warn=lambda m: None)
    assert list(out.iterdir()) == []


def test_reader_error_on_the_prefetch_thread_is_the_same_clear_error(small_sequence, tmp_path, monkeypatch):
    data, _ = small_sequence
    original = ScanStream.__iter__

    def failing(self):
        for n, item in enumerate(original(self)):
            if n == 5:
                raise InputError(f"{data}:/ouster/data[5]: truncated packet")
            yield item

    monkeypatch.setattr(ScanStream, "__iter__", failing)
    with pytest.raises(RunFailed, match=r"truncated packet") as info:
        run_evaluation(data, RunConfig.from_options(rays=16, max_range=15.0), tmp_path, quiet=True, warn=lambda m: None)
    assert isinstance(info.value.__cause__, InputError) and "/ouster/data[5]" in str(info.value.__cause__)
    steps = _assert_cut_short_files_agree(tmp_path)
    assert all(int(r["scan_index"]) < 5 for r in steps)


def test_a_pass_failing_mid_run_stops_every_pass_and_names_the_error(small_sequence, tmp_path, monkeypatch):
    data, _ = small_sequence
    fail_pass_at(monkeypatch, RuntimeError("kernel exploded"), "gaussian", at_scan=4)
    with pytest.raises(RunFailed, match="RuntimeError: kernel exploded"):
        run_evaluation(data, RunConfig.from_options(rays=16, max_range=15.0), tmp_path, quiet=True, warn=lambda m: None)
    steps = _assert_cut_short_files_agree(tmp_path)
    assert sum(r["noise"] == "gaussian" for r in steps) == 4


@pytest.mark.parametrize("horizon", [1, 3])
def test_concurrent_passes_write_the_same_bytes_as_passes_one_at_a_time(small_sequence, tmp_path, horizon):
    data, _ = small_sequence
    cfg = RunConfig.from_options(rays=32, max_range=15.0, horizon=horizon)
    for concurrent in (True, False):
        run_evaluation(data, cfg, tmp_path / str(concurrent), quiet=True, warn=lambda m: None,
                       concurrent_passes=concurrent)  # fmt: skip
    one_at_a_time = tmp_path / "single"  # and each noise type run on its own, one after the other
    for noise in ("none", "gaussian", "impulse"):
        run_evaluation(data, cfg.replace(noise=(noise,)), one_at_a_time / noise, quiet=True, warn=lambda m: None)
    for name in ("steps.csv", "summary.csv"):
        assert (tmp_path / "True" / name).read_bytes() == (tmp_path / "False" / name).read_bytes(), name
    singles = [(one_at_a_time / n / "steps.csv").read_text().splitlines() for n in ("none", "gaussian", "impulse")]
    joined = singles[0] + [line for lines in singles[1:] for line in lines[1:]]
    assert (tmp_path / "True" / "steps.csv").read_text().splitlines() == joined


def test_one_bin_warning_fires_for_bits_per_voxel_at_beta_1_not_at_the_defaults(tmp_path):
    # the committed sample: view gains in bits-per-voxel are ~1e-3, all in the first of 100 bins
    from cli_helpers import SAMPLE as data

    for unit, expect in (("bits-per-voxel", 1), ("bits-per-ray", 0)):
        messages = []
        run_evaluation(data, RunConfig.from_options(noise=("none", "impulse"), gain_unit=unit, stop=20), tmp_path / unit,
                       quiet=True, warn=messages.append)  # fmt: skip
        assert len(messages) == expect, messages
        if expect:
            assert "--beta" in messages[0] and "--bins" in messages[0] and "one bin" in messages[0]


@pytest.mark.parametrize(
    "options,flag",
    [
        (dict(rays=0), "--rays"),
        (dict(bins=0), "--bins"),
        (dict(beta=0.0), "--beta"),
        (dict(beta=-1.0), "--beta"),
        (dict(noise="none,salt"), "--noise"),
        (dict(learners="apg,oracle"), "--learners"),
        (dict(gain_unit="nats"), "--gain-unit"),
        (dict(level="pixel"), "--level"),
        (dict(resolution=0.0), "--resolution"),
        (dict(max_range=-1.0), "--max-range"),
        (dict(min_range=60.0), "--min-range"),
        (dict(horizon=0), "--horizon"),
        (dict(step=0), "--step"),
        (dict(impulse_prob=2.0), "--impulse-prob"),
        (dict(ogd_lr=0.0), "--ogd-lr"),
    ],
)
def test_bad_options_fail_before_anything_is_written(small_sequence, tmp_path, options, flag):
    data, _ = small_sequence
    out = tmp_path / "never"
    with pytest.raises(OptionError) as info:
        run_evaluation(data, RunConfig.from_options(**options), out, quiet=True)
    assert info.value.flag_message().startswith(flag)
    assert not out.exists()


def test_no_return_rays_are_the_beams_without_a_return_in_valid_columns():
    scan = _hand_scan()
    scan.range_m[1, 2] = scan.range_m[2, 5] = scan.range_m[3, 7] = 0.0
    scan.range_m[0, 1] = 0.0  # no beam model there: not a ray
    origins, dirs = no_return_rays(scan)
    expect = [(1, 2), (2, 5), (3, 7)]
    assert len(dirs) == 3
    for (i, j), o, d in zip(expect, origins, dirs):
        T = scan.column_poses[j]
        np.testing.assert_allclose(o, T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(d, T[:3, :3] @ scan.lut_direction[i, j], atol=1e-12)
    scan.column_valid = np.arange(8) != 5
    assert len(no_return_rays(scan)[1]) == 2


def test_no_return_free_clears_more_space(small_sequence, tmp_path):
    data, _ = small_sequence
    known = {}
    for flag in (False, True):
        out = tmp_path / str(flag)
        run_evaluation(
            data,
            RunConfig.from_options(noise=("none",), rays=16, max_range=15.0, no_return_free=flag, stop=3),
            out,
            quiet=True,
            warn=lambda m: None,
        )
        known[flag] = [int(r["known_voxels"]) for r in _read(out / "steps.csv")]
    assert all(b > a for a, b in zip(known[False], known[True]))


# ---------------------------------------------------------------------------------------------
# A whole run writes the same bytes whatever the number of numba threads (the passes share the cores).


# The CLI with the passes walking their next scan ahead (run.ahead) or not (argv[1] "ahead" / "in-step");
# it says on stderr how many scans were integrated from a walk ahead.
CLI_WALKING = """
import atexit, sys
from m3ed_eval.run import ahead
ahead.WALK_AHEAD = sys.argv.pop(1) == "ahead"
walked, take = [0], ahead.AheadWalk.take
def counted(self, index):
    touch = take(self, index)
    walked[0] += touch is not None
    return touch
ahead.AheadWalk.take = counted
atexit.register(lambda: sys.stderr.write(f"walked ahead: {walked[0]}\\n"))
from m3ed_eval.cli import main
main()
"""


def test_steps_and_summary_are_byte_identical_for_1_2_and_4_threads(make_synth, tmp_path):
    # concurrent passes (walking in step) on 1 and 4 threads, serial ones walking ahead on 2 and 4,
    # against serial ones on 1 thread without the walk ahead
    data, _ = make_synth(tmp_path, scans=6, mode="1024x10", beams=32)
    outs = {}
    runs = [(1, "in-step", "--serial-passes"), (1, "ahead", ""), (4, "ahead", "")]
    runs += [(t, "ahead", "--serial-passes") for t in (2, 4)]
    for threads, walking, mode in runs:
        out = tmp_path / f"threads{threads}{walking}{mode}"
        env = dict(os.environ, PYTHONPATH=str(REPO), NUMBA_NUM_THREADS=str(threads))
        done = subprocess.run([sys.executable, "-c", CLI_WALKING, walking, "-q", "run", str(data), "--rays", "128",
                               "--max-range", "25", "--horizon", "2", "--out", str(out), *mode.split()], env=env,
                              capture_output=True, text=True, timeout=300)  # fmt: skip
        assert done.returncode == 0, done.stderr
        # serial passes walk ahead: three, each integrating every scan but its first from its walk
        assert f"walked ahead: {3 * 5 if (walking, mode) == ('ahead', '--serial-passes') else 0}" in done.stderr
        outs[threads, walking, mode] = out
    for name in ("steps.csv", "summary.csv", "offsets_none.csv", "offsets_impulse.csv", "calibration_gaussian.csv"):
        reference = (outs[runs[0]] / name).read_bytes()
        assert len(reference.splitlines()) > 2
        for run in runs[1:]:
            assert (outs[run] / name).read_bytes() == reference, (name, run)


def test_discretize_reaches_every_pass_map_and_is_octomaps_discrete_insertion(synth_sequence, tmp_path):
    """--discretize: the known voxels after each scan are those of an OccupancyMap(discretize=True) fed the
    same scans (a map replayed here), and differ from the default insertion's."""
    import m3ed_eval

    data, _ = synth_sequence
    options = dict(noise=("none",), rays=16, max_range=15.0, stop=4)
    steps = m3ed_eval.evaluate(data, discretize=True, **options).steps
    default = m3ed_eval.evaluate(data, **options).steps
    replay = OccupancyMap(resolution=0.2, max_range=15.0, discretize=True)
    known = []
    for scan in open_dataset(data, stop=4):
        replay.integrate(scan.origins_world(), scan.points_world())
        known.append(replay.stats()["known"])
    assert [row["known_voxels"] for row in steps] == known
    assert [row["known_voxels"] for row in default] != known
