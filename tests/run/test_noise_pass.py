"""What a pass adds to summary.csv and calibration_<noise>.csv (issue 18 items 4 and 5), checked against
the run's own steps.csv: a circular block-resampling loop, scipy's Wilcoxon test and a pool-adjacent-violators
fit written here reproduce the intervals, p-values and calibration from the per-step columns."""

import numpy as np
import pytest
from cli_helpers import read_csv
from stats_kit import pava_reference, scipy_wilcoxon

from m3ed_eval.config import RunConfig
from m3ed_eval.pipeline import run_evaluation
from m3ed_eval.statistics import BOOTSTRAP_STREAM

LEARNERS = ("baseline", "apg", "ogd", "hindsight")
SCANS = 50  # the fewest scans that get intervals (5 blocks of 10)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    from m3ed_eval.datasets.synth import synthesize

    data, _ = synthesize(tmp_path_factory.mktemp("pass") / "seq", scans=SCANS, mode="512x10", beams=16, seed=3)
    return data


def _run(data, out, **options):
    options = {"noise": ("none",), "rays": 32, "max_range": 20.0, "learners": LEARNERS, "seed": 5, **options}
    return run_evaluation(data, RunConfig.from_options(**options), out, quiet=True).out_dir


@pytest.fixture(scope="module")
def view_run(sequence, tmp_path_factory):
    return _run(sequence, tmp_path_factory.mktemp("view") / "out")


def _column(rows, name):
    return np.array([float(r[name]) for r in rows])


def test_summary_intervals_and_p_values_follow_from_the_steps(view_run):
    steps, summary = read_csv(view_run / "steps.csv"), {r["learner"]: r for r in read_csv(view_run / "summary.csv")}
    n = len(steps)
    assert n == SCANS
    errors = {name: _column(steps, f"error_{name}") for name in ("baseline", "apg", "ogd")}
    # the loop: SeedSequence([--seed, stream]), all starts in one draw, each resample built by hand
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([5, BOOTSTRAP_STREAM])))
    starts = rng.integers(0, n, size=(2000, -(-n // 10)))
    means = {  # circular blocks: 10 steps from each start, wrapping from the last step to the first
        name: np.array([np.concatenate([e[(s + np.arange(10)) % n] for s in row])[:n].mean() for row in starts])
        for name, e in errors.items()
    }
    for name in errors:
        row = summary[name]
        low, high = np.quantile(means[name], [0.025, 0.975])
        assert float(row["mae_ci_low"]) == pytest.approx(low, rel=1e-9)
        assert float(row["mae_ci_high"]) == pytest.approx(high, rel=1e-9)
        red = np.quantile(100 * (1 - means[name] / means["baseline"]), [0.025, 0.975])
        assert float(row["reduction_ci_low"]) == pytest.approx(red[0], rel=1e-9, abs=1e-9)
        assert float(row["reduction_ci_high"]) == pytest.approx(red[1], rel=1e-9, abs=1e-9)
        if name != "baseline":
            p = scipy_wilcoxon(errors[name] - errors["baseline"]).pvalue
            assert float(row["wilcoxon_p"]) == pytest.approx(p, rel=1e-9)
    assert summary["baseline"]["wilcoxon_p"] == ""
    # hindsight at view level: its per-step errors are its view errors, so it gets an interval too
    assert float(summary["hindsight"]["mae_ci_low"]) <= float(summary["hindsight"]["mae_ci_high"])
    assert summary["hindsight"]["mcb"] == ""


def test_calibration_file_is_the_isotonic_fit_of_the_realized_gain_on_each_estimate(view_run):
    steps = read_csv(view_run / "steps.csv")
    rows = read_csv(view_run / "calibration_none.csv")
    summary = {r["learner"]: r for r in read_csv(view_run / "summary.csv")}
    y = _column(steps, "realized")
    assert list(dict.fromkeys(r["learner"] for r in rows)) == ["baseline", "apg", "ogd"]  # the online learners
    for name in ("baseline", "apg", "ogd"):
        x = _column(steps, f"estimate_{name}")
        mine = [r for r in rows if r["learner"] == name]
        ux = np.unique(x)
        counts = np.array([np.sum(x == v) for v in ux])
        fitted = pava_reference(np.array([y[x == v].mean() for v in ux]), counts)
        x_iso = fitted[np.searchsorted(ux, x)]
        assert [int(r["piece"]) for r in mine] == list(range(len(mine)))
        assert sum(int(r["count"]) for r in mine) == len(steps)
        for r in mine:  # every estimate of the piece gets the piece's calibrated value
            inside = (x >= float(r["estimate_low"])) & (x <= float(r["estimate_high"]))
            assert inside.sum() == int(r["count"])
            np.testing.assert_allclose(x_iso[inside], float(r["calibrated"]), rtol=1e-9, atol=1e-12)
        mse = np.mean((x - y) ** 2)
        mcb, dsc, unc = mse - np.mean((x_iso - y) ** 2), np.var(y) - np.mean((x_iso - y) ** 2), np.var(y)
        for column, value in (("mse", mse), ("mcb", mcb), ("dsc", dsc), ("unc", unc)):
            assert float(mine[0][column]) == pytest.approx(value, rel=1e-9, abs=1e-12), (name, column)
        for column in ("mcb", "dsc", "unc"):
            assert summary[name][column] == mine[0][column]


def test_the_same_seed_twice_gives_byte_identical_files(sequence, view_run, tmp_path):
    again = _run(sequence, tmp_path / "again")
    for name in ("steps.csv", "summary.csv", "calibration_none.csv", "offsets_none.csv"):
        assert (again / name).read_bytes() == (view_run / name).read_bytes(), name


@pytest.mark.parametrize("stop", [1, 9])
def test_a_run_shorter_than_one_block_leaves_the_intervals_blank(sequence, tmp_path, stop):
    out = _run(sequence, tmp_path / "out", stop=stop, learners=("baseline", "apg"))
    summary = read_csv(out / "summary.csv")
    assert {r["steps"] for r in summary} == {str(stop)}
    for row in summary:
        assert [row[c] for c in ("mae_ci_low", "mae_ci_high", "reduction_ci_low", "reduction_ci_high")] == [""] * 4
    steps = read_csv(out / "steps.csv")
    rows = read_csv(out / "calibration_none.csv")
    assert sum(int(r["count"]) for r in rows if r["learner"] == "apg") == stop
    if stop == 1:  # one step: the fit is r* itself, so all the error is miscalibration
        (apg,) = [r for r in rows if r["learner"] == "apg"]
        error = float(steps[0]["estimate_apg"]) - float(steps[0]["realized"])
        assert float(apg["mcb"]) == pytest.approx(error**2, rel=1e-9)
        assert float(apg["dsc"]) == 0.0 and float(apg["unc"]) == 0.0


def test_ray_level_intervals_cover_the_online_learners_and_leave_hindsight_blank(sequence, tmp_path):
    out = _run(sequence, tmp_path / "ray", level="ray")
    summary = {r["learner"]: r for r in read_csv(out / "summary.csv")}
    steps = read_csv(out / "steps.csv")
    for name in ("baseline", "apg", "ogd"):
        # the per-step error is the mean over the scan's K rays, so their mean over steps is mae
        assert np.mean(_column(steps, f"error_{name}")) == pytest.approx(float(summary[name]["mae"]), rel=1e-9)
        assert float(summary[name]["mae_ci_low"]) <= float(summary[name]["mae_ci_high"])
    assert summary["hindsight"]["mae_ci_low"] == "" and summary["hindsight"]["wilcoxon_p"] == ""
    # calibration at ray level is that of the view estimates (the mean of the scan's ray estimates)
    rows = [r for r in read_csv(out / "calibration_none.csv") if r["learner"] == "apg"]
    x, y = _column(steps, "estimate_apg"), _column(steps, "realized")
    assert float(rows[0]["mse"]) == pytest.approx(np.mean((x - y) ** 2), rel=1e-9)
