"""Tests of `apgame-eval plot`: every kind on a run and a batch checked from the Figure objects, the readers, bad input.

Skipped when matplotlib (the optional `plot` extra) is not installed. Runs come from `result_folders` and the CLI.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import struct
import zipfile
from xml.etree import ElementTree

import numpy as np
import pytest
from cli_helpers import cells_tolerance, cli, cli_peak_rss, exit_code, read_csv

from m3ed_eval import limits, plots
from m3ed_eval.plots import (
    KINDS,
    figure,
    hindsight_view_errors,
    read_offsets,
    read_ply_vertices,
    read_steps,
    rolling_mean,
)

matplotlib = pytest.importorskip("matplotlib")
from matplotlib.text import Text  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# The unit rule of every axis and colour-bar label: a quantity ends in "(unit)" with one of UNITS,
# a count or an index starts with one of COUNT_LABELS (and needs no unit).
UNITS = {"bits-per-ray", "bits-per-voxel", "m", "s", "%"}
COUNT_LABELS = (
    "step (evaluated scan)",
    "scan index",
    "views t",
    "items per bin",
    "views per cell",
    "rays per cell",
    "bins in the file",
)
BOMB_RSS_MB = 400  # a plot of the tiny fixtures peaks near 170 MB; the bombs asked for 3 to 80 GB


@pytest.fixture(scope="module")
def folders(result_folders, tmp_path_factory):
    """A run and a batch (maps exported); from the CLI a ray-level run with --save-rays in bits per voxel and a
    horizon-3 run and a run of Baseline alone."""
    root = tmp_path_factory.mktemp("plots")
    small = ["run", str(result_folders["data"]), *"--rays 16 --max-range 15 --noise none --export-map".split()]
    ray, horizon = root / "ray", root / "horizon"
    ray_options = "--level ray --save-rays 3 --gain-unit bits-per-voxel".split()
    assert exit_code(["-q", *small, *ray_options, "--out", str(ray)]) == 0
    assert exit_code(["-q", *small, "--horizon", "3", "--out", str(horizon)]) == 0
    assert exit_code(["-q", *small, "--learners", "baseline", "--out", str(root / "baseline")]) == 0
    three = ["run", str(result_folders["data"]), *"--rays 16 --max-range 15 --export-map".split()]  # 3 noise types
    assert exit_code(["-q", *three, "--stop", "4", "--out", str(root / "three")]) == 0
    return {
        "run": result_folders["run_a"],
        "batch": result_folders["batch"],
        "ray": ray,
        "horizon": horizon,
        "baseline": root / "baseline",
        "three": root / "three",
    }


def _gain_unit(folder) -> str:
    run = next(p.parent for p in [folder / "config.json", *folder.glob("*/*/seed*/config.json")] if p.exists())
    return json.loads((run / "config.json").read_text())["parameters"]["gain_unit"]


def _drawn_texts(fig) -> list:
    """The figure's visible, non-empty Text artists, leaving out the labels of ticks outside their axis' view."""
    hidden = set()
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            low, high = sorted(axis.get_view_interval())
            slack = 1e-9 * (high - low)
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                if not low - slack <= tick.get_loc() <= high + slack:
                    hidden |= {tick.label1, tick.label2}
    return [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip() and t not in hidden]


def _has_data(ax) -> bool:
    for line in ax.get_lines():
        if np.isfinite(np.asarray(line.get_xydata(), dtype=float)).all(axis=1).any():
            return True
    for collection in ax.collections:
        values = collection.get_array()
        if values is not None and np.ma.count(values) > 0:
            return True
        if any(len(path.vertices) for path in collection.get_paths()):
            return True
    for image in ax.get_images():
        if np.ma.count(image.get_array()) > 0:
            return True
    for patch in ax.patches:
        if hasattr(patch, "get_data") and np.nansum(np.abs(patch.get_data().values)) > 0:  # stairs
            return True
        if hasattr(patch, "get_height") and patch.get_height() > 0:  # bars
            return True
    return False


def _check_unit(label: str, gain_unit: str) -> None:
    label = " ".join(label.split())  # a label wrapped onto more lines (plots.fit_texts) reads the same
    if label.startswith(COUNT_LABELS):
        return
    found = re.search(r"\(([^()]+)\)$", label)
    assert found and found.group(1) in UNITS, f"axis label {label!r} carries no unit"
    assert found.group(1) not in ("bits-per-ray", "bits-per-voxel") or found.group(1) == gain_unit, label


def check_figure(fig, gain_unit: str) -> None:
    """No text outside the canvas, a unit on every quantity's axis label, data in every panel, no legend in a panel."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    for text in _drawn_texts(fig):
        box = text.get_window_extent(renderer)
        assert box.x0 >= canvas.x0 - 1 and box.x1 <= canvas.x1 + 1, f"{text.get_text()!r} leaves the canvas sideways"
        assert box.y0 >= canvas.y0 - 1 and box.y1 <= canvas.y1 + 1, f"{text.get_text()!r} leaves the canvas"
    for ax in fig.axes:
        assert ax.get_visible()
        for label in (ax.get_xlabel(), ax.get_ylabel()):
            if label:
                _check_unit(label, gain_unit)
        assert _has_data(ax), f"an empty panel: {ax.get_title()!r}"
        assert ax.get_legend() is None  # the legend sits below the panels, over no curve


@pytest.mark.parametrize("width", [7.0, 3.5])
@pytest.mark.parametrize("where", ["run", "batch", "ray", "horizon"])
@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_fits_its_canvas_with_units_and_no_empty_panel(folders, where, kind, width):
    import matplotlib.pyplot as plt

    if kind == "regret" and where == "ray":
        with pytest.raises(Exception, match="no regret"):
            figure(folders[where], kind, width)
        return
    fig = figure(folders[where], kind, width)
    try:
        assert fig.get_size_inches()[0] == width
        assert 0.3 * width < fig.get_size_inches()[1] < 2.5 * width  # a sane height for one run or batch
        check_figure(fig, _gain_unit(folders[where]))
    finally:
        plt.close(fig)


@pytest.mark.parametrize("width", [3.0, 5.0, 7.0])
@pytest.mark.parametrize("where", ["three", "batch", "ray"])
@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_fits_any_width_with_three_noise_types_across(folders, where, kind, width):
    # three panels across at the default 7 in cut the third one's title and labels off, and widths
    # other than 3.5 and 7 (the range is 2-60) cut or overlapped text: long texts are wrapped now
    import matplotlib.pyplot as plt

    if kind == "regret" and where == "ray":
        return  # no regret at ray level (the test above)
    fig = figure(folders[where], kind, width)
    try:
        check_figure(fig, _gain_unit(folders[where]))
    finally:
        plt.close(fig)


def test_a_one_scan_run_shows_hindsight_and_whole_steps(result_folders, tmp_path):
    # a one-step pass: hindsight's line was a single point without a mark (in the legend, nowhere to
    # be seen), and a short pass got ticks at half steps
    import matplotlib.pyplot as plt

    out = tmp_path / "one"
    assert exit_code(["-q", "run", str(result_folders["data"]), *"--rays 16 --max-range 15 --noise none --stop 1".split(),
                      "--out", str(out)]) == 0  # fmt: skip
    fig = figure(out, "error", 7.0)
    try:
        (ax,) = fig.axes
        (hindsight,) = [line for line in ax.get_lines() if line.get_label().startswith("Hindsight")]
        assert len(hindsight.get_xdata()) == 1 and hindsight.get_marker() == "o"
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(float(t).is_integer() for t in ticks)
    finally:
        plt.close(fig)


def test_a_run_of_baseline_alone_draws_what_it_has_and_skips_the_rest(folders, tmp_path, capsys):
    import matplotlib.pyplot as plt

    code, out, err = cli(["plot", str(folders["baseline"]), "--out", str(tmp_path / "b.png")], capsys)
    assert code == 0
    kinds = ("error", "scatter", "map", "bars", "calibration")
    assert out.split() == [word for kind in kinds for word in ("wrote", str(tmp_path / f"b_{kind}.png"))]
    assert "skipped offsets" in err and "no apg or ogd learner" in err and "skipped regret" in err
    for kind in kinds:
        fig = figure(folders["baseline"], kind, 3.5)
        check_figure(fig, "bits-per-ray")
        plt.close(fig)
    fig = figure(folders["baseline"], "scatter")
    (mesh,) = [ax.collections[0] for ax in fig.axes if ax.get_title()]  # one histogram, each view counted once
    assert int(mesh.get_array().sum()) == len(read_csv(folders["baseline"] / "steps.csv"))
    plt.close(fig)
    fig = figure(folders["baseline"], "error")
    assert [ln.get_label() for ln in fig.axes[0].get_lines()] == ["Baseline"]  # the run computed no hindsight
    plt.close(fig)


def _check_file(path, fmt: str, width_in: float, dpi: int) -> None:
    data = path.read_bytes()
    assert len(data) > 1000
    if fmt == "png":
        assert data[:8] == PNG_SIGNATURE
        width_px, height_px = struct.unpack(">II", data[16:24])  # the IHDR chunk
        assert width_px == round(width_in * dpi) and height_px > 0
    elif fmt == "pdf":
        assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")
    else:
        svg = ElementTree.fromstring(data)
        assert svg.tag.endswith("svg") and float(svg.get("width").removesuffix("pt")) == pytest.approx(width_in * 72)


@pytest.mark.parametrize("where", ["run", "batch"])
@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_makes_a_file_of_the_format_and_width(folders, where, kind, tmp_path, capsys):
    formats = {"error": "pdf", "scatter": "png", "offsets": "svg", "regret": "png", "map": "png", "bars": "svg"}
    fmt = {**formats, "calibration": "pdf"}[kind]
    target = tmp_path / f"figure.{fmt}"
    code, out, err = cli(
        ["plot", str(folders[where]), "--kind", kind, "--out", str(target), "--width", "3.5", "--dpi", "100"], capsys
    )
    assert code == 0, err
    assert out.strip() == f"wrote {target}"
    _check_file(target, fmt, 3.5, 100)


def test_all_writes_one_file_per_kind(folders, tmp_path, capsys):
    target = tmp_path / "fig.png"
    code, out, err = cli(["plot", str(folders["run"]), "--out", str(target), "--x", "time"], capsys)
    assert code == 0 and err == ""
    for kind in KINDS:
        assert f"wrote {tmp_path / f'fig_{kind}.png'}" in out
        _check_file(tmp_path / f"fig_{kind}.png", "png", 7.0, 200)


def test_all_names_what_it_skips_and_map_says_which_option(result_folders, tmp_path, capsys):
    run = shutil.copytree(result_folders["run_b"], tmp_path / "run")
    for ply in run.glob("map_*.ply"):
        ply.unlink()
    code, out, err = cli(["plot", str(run), "--out", str(tmp_path / "f.svg")], capsys)
    assert code == 0 and "wrote" in out and "skipped map" in err and "the file is gone" in err
    code, _, err = cli(["plot", str(run), "--kind", "map", "--out", str(tmp_path / "m.png")], capsys)
    assert (
        code == 2 and "the run had --export-map" in err and "map_none.ply" in err and len(err.strip().splitlines()) == 1
    )
    # a run without --export-map is told the option; one cut short before its end, that it was
    config = json.loads((run / "config.json").read_text())
    config["parameters"]["export_map"] = False
    (run / "config.json").write_text(json.dumps(config))
    code, _, err = cli(["plot", str(run), "--kind", "map", "--out", str(tmp_path / "m.png")], capsys)
    assert code == 2 and "rerun apgame-eval run with --export-map" in err, err
    config["parameters"]["export_map"] = True
    (run / "config.json").write_text(json.dumps(config))
    summary = (run / "summary.csv").read_text().replace(",true", ",false")
    (run / "summary.csv").write_text(summary)
    code, _, err = cli(["plot", str(run), "--kind", "map", "--out", str(tmp_path / "m.png")], capsys)
    assert code == 2 and "the run was cut short before its end, where maps are written" in err, err


# ---------------------------------------------------------------- what each kind draws


def _lines(fig, label: str) -> list:
    return [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_label() == label]


def _legend_labels(fig) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


def test_learners_differ_in_line_style_and_marker_and_no_suptitle(folders):
    import matplotlib.pyplot as plt

    fig = figure(folders["run"], "error")
    lines = [ln for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")]
    assert [ln.get_label() for ln in lines] == ["Baseline", "Ours (apg)", "OGD", "Hindsight (best fixed)"]
    assert len({ln.get_linestyle() for ln in lines}) == 4 and len({ln.get_marker() for ln in lines}) == 4
    assert len({ln.get_color() for ln in lines}) == 4
    assert fig._suptitle is None and _legend_labels(fig) == [ln.get_label() for ln in lines]
    assert len(fig.axes) == 2  # two noise types, two panels: no empty third or fourth
    plt.close(fig)


def _rolling_by_hand(values, window: int) -> list[float]:
    return [
        sum(values[max(0, i - window + 1) : i + 1]) / len(values[max(0, i - window + 1) : i + 1])
        for i in range(len(values))
    ]


def test_hindsight_draws_its_own_error_whose_mean_is_the_summary_mae(folders):
    import matplotlib.pyplot as plt

    run = folders["run"]
    rows = read_csv(run / "steps.csv")
    summary = {(r["noise"], r["learner"]): r for r in read_csv(run / "summary.csv")}
    fig = figure(run, "error", window=3)
    for noise, line in zip(("none", "impulse"), _lines(fig, "Hindsight (best fixed)")):
        mine = [r for r in rows if r["noise"] == noise]
        errors = hindsight_view_errors(
            np.array([float(r["expected"]) for r in mine]), np.array([float(r["realized"]) for r in mine]), 100, 1.0
        )
        # the pipeline's ℓ* / items, from unrounded gains; steps.csv holds 10 significant digits
        assert np.mean(errors) == pytest.approx(float(summary[noise, "hindsight"]["mae"]), abs=1e-8)
        assert line.get_ydata() == pytest.approx(_rolling_by_hand(list(errors), 3), abs=1e-12)
        assert len(set(np.round(line.get_ydata(), 12))) > 1 or np.ptp(errors) == 0  # a curve, not a constant
    plt.close(fig)


def test_ray_level_error_says_per_ray_and_hindsight_is_labelled_a_pass_mean(folders):
    import matplotlib.pyplot as plt

    fig = figure(folders["ray"], "error")
    assert fig.axes[0].get_ylabel() == "error per ray (bits-per-voxel)"
    (line,) = _lines(fig, "Hindsight (best fixed): mean of the pass")
    mae = [r for r in read_csv(folders["ray"] / "summary.csv") if r["learner"] == "hindsight"][0]["mae"]
    assert set(line.get_ydata()) == {float(mae)}
    plt.close(fig)


def test_batch_error_is_the_mean_and_std_over_seeds_per_sequence(folders):
    import matplotlib.pyplot as plt

    batch = folders["batch"]
    seeds = sorted(batch.glob("*/none/seed*/steps.csv"))
    assert len(seeds) == 2
    curves = [_rolling_by_hand([float(r["error_baseline"]) for r in read_csv(p)], 4) for p in seeds]
    fig = figure(batch, "error", window=4)
    assert len(fig.axes) == 1  # one (sequence, noise), not one panel per job
    (line,) = _lines(fig, "Baseline")
    mean = [(a + b) / 2 for a, b in zip(*curves)]
    std = [abs(a - b) / math.sqrt(2) for a, b in zip(*curves)]  # sample std (ddof 1) of two values
    assert line.get_ydata() == pytest.approx(mean, abs=1e-12)
    band = [c for c in fig.axes[0].collections if c.get_facecolor()[0][:3] == pytest.approx(line_rgb(line))][0]
    top = band.get_paths()[0].vertices[:, 1].max()
    assert top == pytest.approx(max(m + s for m, s in zip(mean, std)), abs=1e-12)
    assert "2 seeds (mean ± std)" in fig.axes[0].get_title()
    plt.close(fig)


def line_rgb(line):
    return matplotlib.colors.to_rgb(line.get_color())


def test_scatter_counts_the_items_on_one_integer_colour_scale(result_folders, folders):
    import matplotlib.pyplot as plt

    fig = figure(result_folders["run_a"], "scatter")
    meshes = [ax.collections[0] for ax in fig.axes if ax.get_title()]  # the panels, not their colour bar
    steps = len(read_csv(result_folders["run_a"] / "steps.csv"))
    assert sum(int(mesh.get_array().sum()) for mesh in meshes) == 2 * steps  # one count per view, before and after
    assert len({(m.norm.vmin, m.norm.vmax) for m in meshes}) == 1 and len({id(m.norm) for m in meshes}) == 1
    (bar,) = [ax for ax in fig.axes if not ax.get_title()]
    ticks = [t for t in bar.get_xticks() if bar.get_xlim()[0] <= t <= bar.get_xlim()[1]]
    assert ticks and all(float(t).is_integer() for t in ticks)  # no 1.5 views
    assert bar.get_xlabel() == "views per cell"
    assert fig.get_size_inches()[1] < 4.0  # 7 in wide, one run of two noise types: one row of four squares
    plt.close(fig)


def test_scatter_at_ray_level_counts_the_saved_rays_on_a_log_scale_and_says_so(folders):
    import matplotlib.pyplot as plt

    fig = figure(folders["ray"], "scatter")
    meshes = [ax.collections[0] for ax in fig.axes if ax.get_title()]
    # 3 saved scans x 16 rays, every ray's (estimate, r*) in [0, beta]^2: one count each, before and after
    assert [int(mesh.get_array().sum()) for mesh in meshes] == [3 * 16, 3 * 16]
    assert isinstance(meshes[0].norm, matplotlib.colors.LogNorm)
    assert [ax.get_xlabel() for ax in fig.axes if not ax.get_title()] == ["rays per cell"]
    assert "3 scans, saved by --save-rays" in fig._suptitle.get_text()
    plt.close(fig)


def test_offsets_draw_delta_per_reached_bin_and_the_items_per_bin(folders):
    import matplotlib.pyplot as plt

    run = folders["run"]
    rows = [r for r in read_csv(run / "offsets_none.csv") if r["s"] == "0"]
    alpha = np.array([float(r["alpha"]) for r in rows if r["learner"] == "apg"])
    fig = figure(run, "offsets")
    (top,) = [ax for ax in fig.axes if ax.get_title() == "noise: none"]
    (bottom,) = [
        ax for ax in fig.axes if ax.get_ylabel() == "items per bin" and ax.get_position().x0 == top.get_position().x0
    ]
    for name, label in (("apg", "Ours (apg)"), ("ogd", "OGD")):
        (line,) = [ln for ln in top.get_lines() if ln.get_label() == label]
        delta = np.array([float(r["delta"]) for r in rows if r["learner"] == name])
        expected = np.where(alpha > 0, delta, np.nan)  # a bin no item reached keeps 0: drawn as a gap
        assert np.array_equal(line.get_ydata(), expected, equal_nan=True)
    (stairs,) = bottom.patches
    assert np.array_equal(stairs.get_data().values, alpha)
    assert bottom.get_ylabel() == "items per bin"
    assert "bin never reached (δ = 0)" in _legend_labels(fig)
    plt.close(fig)


def test_offsets_draw_one_line_per_horizon_position(folders):
    import matplotlib.pyplot as plt

    run = folders["horizon"]
    rows = read_csv(run / "offsets_none.csv")
    fig = figure(run, "offsets")
    for s in range(3):
        (line,) = _lines(fig, f"Ours (apg), s = {s}")
        mine = [r for r in rows if r["learner"] == "apg" and r["s"] == str(s)]
        reached = np.array([float(r["alpha"]) for r in mine]) > 0  # the cell (s, bin), not the bin at any s
        expected = np.where(reached, [float(r["delta"]) for r in mine], np.nan)
        assert np.array_equal(line.get_ydata(), expected, equal_nan=True)
    assert "Hindsight (best fixed): mean of the pass" in _legend_labels(figure(run, "error"))  # s is not in steps.csv
    plt.close("all")


def _labelled_ticks(axis) -> list[str]:
    low, high = sorted(axis.get_view_interval())
    return [t.label1.get_text() for t in axis.get_major_ticks() if low <= t.get_loc() <= high and t.label1.get_text()]


def test_regret_has_labelled_ticks_and_mathtext_guides(folders):
    import matplotlib.pyplot as plt

    fig = figure(folders["run"], "regret")
    fig.canvas.draw()  # tick labels are formatted when drawn
    for ax in fig.axes:
        assert len(_labelled_ticks(ax.yaxis)) >= 2 and len(_labelled_ticks(ax.xaxis)) >= 2
    assert {r"$\propto t^{0.5}$", r"$\propto t^{0.75}$"} <= set(_legend_labels(fig))
    plt.close(fig)


def test_map_shares_its_colour_scale_draws_the_sensor_path_and_the_bar_matches_the_panel(folders):
    import matplotlib.pyplot as plt

    run = folders["run"]
    fig = figure(run, "map")
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.get_images()]
    assert len(panels) == 2 and len({id(ax.get_images()[0].norm) for ax in panels}) == 1
    assert {ax.get_images()[0].get_interpolation() for ax in panels} == {"antialiased"}  # resampled, no moiré
    rows = read_csv(run / "steps.csv")
    top_z = max(read_ply_vertices(run / f"map_{noise}.ply")["z"].max() for noise in ("none", "impulse"))
    assert panels[0].get_images()[0].norm.vmax == pytest.approx(top_z)
    for ax, noise in zip(panels, ("none", "impulse")):
        (path,) = [ln for ln in ax.get_lines() if ln.get_label() == "sensor path"]
        assert len(path.get_xdata()) == len([r for r in rows if r["noise"] == noise])
    (bar,) = [ax for ax in fig.axes if not ax.get_images()]
    renderer = fig.canvas.get_renderer()
    assert bar.get_window_extent(renderer).height == pytest.approx(
        panels[0].get_window_extent(renderer).height, rel=0.05
    )
    assert fig.notes == []
    plt.close(fig)


def test_bars_say_what_has_no_error_bar(folders, tmp_path):
    import matplotlib.pyplot as plt

    fig = figure(folders["run"], "bars")
    assert fig.axes[0].get_ylabel() == "mae (bits-per-ray)" and "no error bars" in fig.axes[0].get_title()
    plt.close(fig)
    batch = shutil.copytree(folders["batch"], tmp_path / "batch")
    rows = read_csv(batch / "batch_summary.csv")
    for row in rows:  # one seed left in every group
        row.update(count="1", seeds="0", mae_std="")
    with open(batch / "batch_summary.csv", "w", newline="") as fh:
        fh.write(",".join(rows[0]) + "\n" + "".join(",".join(r.values()) + "\n" for r in rows))
    fig = figure(batch, "bars", 3.5)
    check_figure(fig, "bits-per-ray")
    assert "1 = a single seed, no error bar" in fig.axes[0].get_title()
    bars = [c for c in fig.axes[0].containers if isinstance(c, matplotlib.container.ErrorbarContainer)]
    segments = [seg for c in bars for lines in c.lines[2] for seg in lines.get_segments()]
    assert bars and not any(seg.size and np.isfinite(seg).all() for seg in segments)  # no bar for a single seed
    assert [t.get_text() for t in fig.axes[0].texts] == ["1"] * len(rows)
    plt.close(fig)


# ---------------------------------------------------------------- readers


def test_read_steps_matches_the_csv(folders):
    learners, series = read_steps(folders["run"])
    rows = read_csv(folders["run"] / "steps.csv")
    assert learners == ["baseline", "apg", "ogd"] and list(series) == ["none", "impulse"]
    for noise in series:
        mine = [r for r in rows if r["noise"] == noise]
        for name in learners:
            # at view level the error is |estimate - realized| of the one view item
            for r, got in zip(mine, series[noise][f"error_{name}"]):
                estimate, realized = float(r[f"estimate_{name}"]), float(r["realized"])
                assert got == pytest.approx(
                    abs(estimate - realized), rel=0, abs=cells_tolerance(estimate, realized, got)
                )
        assert list(series[noise]["step"]) == [float(r["step"]) for r in mine]


def test_rolling_mean_by_hand():
    values = np.array([1.0, 3.0, np.nan, 5.0, 7.0])
    assert rolling_mean(values, 2) == pytest.approx([1.0, 2.0, 3.0, 5.0, 6.0])
    assert rolling_mean(values, 10) == pytest.approx([1.0, 2.0, 2.0, 3.0, 4.0])
    assert rolling_mean(values, 10**12) == pytest.approx([1.0, 2.0, 2.0, 3.0, 4.0])  # allocates no window


PLY_HEADER = (
    "ply\nformat binary_little_endian 1.0\ncomment by hand\nelement vertex {n}\nproperty float x\n"
    "property float y\nproperty float z\nproperty float p\nend_header\n"
)


def test_ply_and_offsets_readers_on_hand_written_files(tmp_path):
    points = [(0.1, 0.2, 0.3, 0.9), (-1.5, 2.5, 4.0, 0.7)]
    (tmp_path / "m.ply").write_bytes(PLY_HEADER.format(n=2).encode() + b"".join(struct.pack("<4f", *p) for p in points))
    vertices = read_ply_vertices(tmp_path / "m.ply")
    assert set(vertices) == {"x", "y", "z", "p"}
    assert vertices["y"] == pytest.approx([0.2, 2.5]) and vertices["p"] == pytest.approx([0.9, 0.7])

    (tmp_path / "o.csv").write_text(
        "learner,s,bin,bin_low,bin_high,delta,alpha\n"
        "apg,0,0,0.0,0.5,0.25,3\napg,0,1,0.5,1.0,-0.125,1\n"
        "apg,1,1,0.5,1.0,0.5,2\nogd,0,1,0.5,1.0,0.05,\n"
    )
    tables = read_offsets(tmp_path / "o.csv", bins=2, horizon=2)
    delta, edges, alpha = tables["apg"]
    assert np.array_equal(delta, [[0.25, -0.125], [np.nan, 0.5]], equal_nan=True)
    assert list(edges) == [0.0, 0.5, 1.0] and alpha[1, 1] == 2.0
    assert tables["ogd"][2] is None and np.isnan(tables["ogd"][0][0, 0])


# ---------------------------------------------------------------- bad input: one line, exit 2, bounded memory


def _one_line_exit_2(code: int, err: str, *names: str) -> None:
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "internal error" not in err, err
    for name in names:
        assert name in err, (name, err)


def test_bad_inputs_exit_2(folders, tmp_path, capsys):
    code, _, err = cli(["plot", str(tmp_path / "absent")], capsys)
    _one_line_exit_2(code, err, "absent")

    (tmp_path / "empty").mkdir()
    code, _, err = cli(["plot", str(tmp_path / "empty")], capsys)
    _one_line_exit_2(code, err, "steps.csv")

    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "steps.csv").write_text("noise,step\nnone,0\n")
    code, _, err = cli(["plot", str(bad), "--kind", "error"], capsys)
    _one_line_exit_2(code, err, "missing column")

    code, _, err = cli(["plot", str(folders["run"]), "--out", str(tmp_path / "figure.jpg")], capsys)
    _one_line_exit_2(code, err, ".png, .pdf or .svg")


@pytest.mark.parametrize(
    "option, value",
    [
        ("--width", "inf"),
        ("--width", "nan"),
        ("--width", "-3"),
        ("--width", "1"),
        ("--width", "2.9"),  # under the 3 in where a legend entry still fits
        ("--dpi", "100000"),
        ("--dpi", "0"),
        ("--window", "0"),
    ],
)
def test_option_values_out_of_range_are_one_line_naming_the_option(folders, tmp_path, capsys, option, value):
    code, _, err = cli(
        ["plot", str(folders["run"]), "--kind", "bars", option, value, "--out", str(tmp_path / "f.png")], capsys
    )
    _one_line_exit_2(code, err, f"{option} {value}")
    assert not (tmp_path / "f.png").exists()


@pytest.mark.parametrize("args", [["--width", "300"], ["--width", "60", "--dpi", "1200"], ["--dpi", "100000"]])
def test_canvas_bombs_are_refused_before_drawing(folders, tmp_path, args):
    code, err, peak_mb = cli_peak_rss(
        ["plot", str(folders["run"]), "--kind", "error", "--out", str(tmp_path / "f.png"), *args]
    )
    _one_line_exit_2(code, err, args[-2])
    assert peak_mb < BOMB_RSS_MB and not (tmp_path / "f.png").exists()


def _copy(folder, tmp_path):
    return shutil.copytree(folder, tmp_path / "copy")


def test_an_offsets_cell_far_past_the_horizon_is_refused_in_bounded_memory(folders, tmp_path):
    run = _copy(folders["run"], tmp_path)
    path = run / "offsets_none.csv"
    lines = path.read_text().splitlines()
    lines[1] = "apg,3000000," + lines[1].split(",", 2)[2]
    path.write_text("\n".join(lines) + "\n")
    code, err, peak_mb = cli_peak_rss(["plot", str(run), "--kind", "offsets", "--out", str(tmp_path / "o.png")])
    _one_line_exit_2(code, err, "offsets_none.csv", "line 2", "s = 3000000")
    assert peak_mb < BOMB_RSS_MB


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace("apg,0,1,", "apg,0,100000,", 1), "bin = 100000"),
        (lambda t: t.replace("apg,0,1,", "apg,0.5,1,", 1), "s = 0.5"),
        (lambda t: t.replace(",0.25,", ",inf,", 1), "expected a finite number"),
        (lambda t: t.replace(",0.25,", ",x,", 1), "delta = 'x'"),
        (lambda t: t.replace("apg,0,1,", "apg,0,1,9,", 1), "cells, expected 7"),
        (lambda t: t + "apg,0,0,0.0,0.01,0.25,1.0\n", "cell twice"),
        (lambda t: t.replace("apg,0,1,0.01,0.02", "apg,0,1,0.02,0.01", 1), "bin_low is not below bin_high"),
        (lambda t: "learner,s,bin\n", "missing column"),
        (lambda t: "learner,s" + ",x" * 2000 + "\n", "columns, over the limit"),
        (lambda t: "learner," + "x" * 100_000 + "\n", "a line longer than"),
        (lambda t: t.encode("utf-16"), "cannot read"),
    ],
)
def test_hostile_offsets_files_are_one_line_naming_the_file(folders, tmp_path, capsys, edit, message):
    run = _copy(folders["run"], tmp_path)
    path = run / "offsets_none.csv"
    text = edit(path.read_text())
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    code, _, err = cli(["plot", str(run), "--kind", "offsets", "--out", str(tmp_path / "o.png")], capsys)
    _one_line_exit_2(code, err, "offsets_none.csv", message)


def _set_cell(lines: list, row: int, column: int, text: str) -> list:
    cells = lines[row].split(",")
    cells[column] = text
    return lines[:row] + [",".join(cells)] + lines[row + 1 :]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda lines: _set_cell(lines, 1, 1, "x"), "line 2: step = 'x'"),
        (lambda lines: lines[:2] + [lines[2] + ",1"], "line 3: 21 cells, expected 20"),
        (lambda lines: _set_cell(lines, 3, 5, "1e999"), "line 4: n_points = '1e999'"),
        (lambda lines: lines[:1], "no steps to plot"),
        (lambda lines: [lines[0].replace("error_", "err_")] + lines[1:], "error_<learner>"),
        (None, "not a regular file"),
    ],
)
def test_hostile_steps_files_are_one_line_naming_the_file(folders, tmp_path, capsys, edit, message):
    run = _copy(folders["run"], tmp_path)
    path = run / "steps.csv"
    lines = path.read_text().splitlines()
    path.unlink()
    if edit is None:
        os.mkfifo(path)  # a reader that opened it would wait forever
    else:
        path.write_text("\n".join(edit(lines)) + "\n")
    code, _, err = cli(["plot", str(run), "--kind", "error", "--out", str(tmp_path / "e.png")], capsys)
    _one_line_exit_2(code, err, "steps.csv", message)


def test_csv_rows_past_the_limit_are_refused(folders, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(limits, "MAX_CSV_ROWS", 5)  # steps.csv holds 12 rows
    # a figure of this run drawn earlier in this process left its steps in the per-file cache
    plots._cached_steps.cache_clear()
    code, _, err = cli(
        ["plot", str(folders["run"]), "--kind", "error", "--window", "2", "--out", str(tmp_path / "e.png")], capsys
    )
    _one_line_exit_2(code, err, "steps.csv", "more than 5 rows")


def test_more_panels_than_the_limit_are_refused(folders, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(limits, "MAX_PLOT_PANELS", 1)  # two noise types
    code, _, err = cli(["plot", str(folders["run"]), "--kind", "error", "--out", str(tmp_path / "e.png")], capsys)
    _one_line_exit_2(code, err, "more than 1 panels")


@pytest.mark.parametrize(
    "content, message",
    [
        ("[" * 100_000, "not a config.json"),
        ('{"parameters": {"beta": "big"}}', "parameters.beta"),
        ('{"parameters": []}', "no 'parameters' object"),
        (
            '{"parameters": {"beta": 1.0, "resolution": 0.2, "bins": 100, "horizon": 1, "level": "view", '
            '"gain_unit": "bits-per-ray", "learners": 5}}',
            "parameters.learners = '5'",
        ),
        (None, "not a regular file"),
    ],
)
def test_a_hostile_config_json_is_one_line_naming_it(folders, tmp_path, capsys, content, message):
    run = _copy(folders["run"], tmp_path)
    (run / "config.json").unlink()
    if content is None:
        (run / "config.json").mkdir()
    else:
        (run / "config.json").write_text(content)
    code, _, err = cli(["plot", str(run), "--kind", "error", "--out", str(tmp_path / "e.png")], capsys)
    _one_line_exit_2(code, err, "config.json", message)


def _map_run(folders, tmp_path, body: bytes):
    run = _copy(folders["run"], tmp_path)
    (run / "map_none.ply").write_bytes(body)
    return run


@pytest.mark.parametrize(
    "body, message",
    [
        (PLY_HEADER.format(n=2).encode() + b"\0" * 31, "declares 2 vertices (32 bytes) but 31 bytes follow"),
        (PLY_HEADER.format(n=-1).encode(), "expected one element"),
        (PLY_HEADER.format(n=1).replace("vertex 1", "vertex 1\nelement face 3").encode() + b"\0" * 16, "one element"),
        (PLY_HEADER.format(n=1).replace("property float p", "property list uchar int v").encode(), "property list"),
        (PLY_HEADER.format(n=1).replace("property float p", "property float x").encode(), "repeat a name"),
        (PLY_HEADER.format(n=1).replace("binary_little_endian", "ascii").encode(), "binary little-endian"),
        (PLY_HEADER.format(n=1).encode() + struct.pack("<4f", math.nan, 0, 0, 1), "NaN or infinite"),
        (b"ply\n" + b"comment x\n" * 10_000, "not a PLY file"),
        (b"", "not a PLY file"),
    ],
)
def test_hostile_map_files_are_one_line_naming_the_file(folders, tmp_path, capsys, body, message):
    run = _map_run(folders, tmp_path, body)
    code, _, err = cli(["plot", str(run), "--kind", "map", "--out", str(tmp_path / "m.png")], capsys)
    _one_line_exit_2(code, err, "map_none.ply", message)


def test_all_refuses_a_bad_file_rather_than_skipping_it(folders, tmp_path, capsys):
    run = _map_run(folders, tmp_path, PLY_HEADER.format(n=3).encode())
    code, out, err = cli(["plot", str(run), "--out", str(tmp_path / "f.png")], capsys)
    _one_line_exit_2(code, err, "map_none.ply", "declares 3 vertices")
    assert "wrote" in out and not (tmp_path / "f_map.png").exists()  # the kinds before map are kept


def test_a_200_byte_ply_declaring_1e10_vertices_is_refused_in_bounded_memory(folders, tmp_path):
    body = PLY_HEADER.format(n=10**10).encode()
    run = _map_run(folders, tmp_path, body + b"\0" * (200 - len(body)))
    code, err, peak_mb = cli_peak_rss(["plot", str(run), "--kind", "map", "--out", str(tmp_path / "m.png")])
    _one_line_exit_2(code, err, "map_none.ply", "10000000000 vertices")
    assert peak_mb < BOMB_RSS_MB


def test_a_far_vertex_coarsens_the_top_view_instead_of_allocating_it(folders, tmp_path):
    import matplotlib.pyplot as plt

    points = [(0.0, 0.0, 1.0, 0.9), (1e30, -1e30, 2.0, 0.9)]
    run = _map_run(
        folders, tmp_path, PLY_HEADER.format(n=2).encode() + b"".join(struct.pack("<4f", *p) for p in points)
    )
    fig = figure(run, "map")
    image = fig.axes[0].get_images()[0]
    assert max(image.get_array().shape) <= limits.MAX_MAP_IMAGE_SIDE
    plt.close(fig)


def _npy_header(shape, dtype="<f8") -> bytes:
    header = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (-(len(header) + 11) % 64) + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header


def _ray_run(folders, tmp_path, body: bytes):
    run = _copy(folders["ray"], tmp_path)
    (run / "rays_none.npz").write_bytes(body)
    return run


def _npz(members: dict) -> bytes:
    path_bytes = zipfile.io.BytesIO()
    with zipfile.ZipFile(path_bytes, "w") as archive:
        for name, data in members.items():
            archive.writestr(name, data)
    return path_bytes.getvalue()


def test_a_200_byte_npy_declaring_1e10_doubles_is_refused_in_bounded_memory(folders, tmp_path):
    npy = _npy_header((10**10,))
    for body, message in (
        (npy + b"\0" * (200 - len(npy)), "rays_none.npz"),
        (_npz({"expected.npy": npy + b"\0" * 8}), "array expected"),
    ):
        run = _ray_run(folders, tmp_path / str(len(body)), body)
        code, err, peak_mb = cli_peak_rss(["plot", str(run), "--kind", "scatter", "--out", str(tmp_path / "s.png")])
        _one_line_exit_2(code, err, "rays_none.npz", message)
        assert peak_mb < BOMB_RSS_MB


def test_an_npz_member_whose_directory_declares_3_gb_is_refused_before_inflating(folders, tmp_path):
    npy = _npy_header((375_000_000,))
    body = bytearray(_npz({"expected.npy": npy + b"\0" * 8}))
    declared = len(npy) + 3_000_000_000
    for signature, size_offset in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):  # local header, central directory
        at = body.index(signature) + size_offset
        body[at : at + 4] = struct.pack("<I", declared)
    run = _ray_run(folders, tmp_path, bytes(body))
    code, err, peak_mb = cli_peak_rss(["plot", str(run), "--kind", "scatter", "--out", str(tmp_path / "s.png")])
    _one_line_exit_2(code, err, "rays_none.npz", "at most 50000000 values")
    assert peak_mb < BOMB_RSS_MB


@pytest.mark.parametrize(
    "members, message",
    [
        ({"step.npy": _npy_header((2,), "|O") + b"\0" * 16}, "expected numbers"),
        ({"step.npy": _npy_header((2,)) + b"\0" * 8}, "its member holds"),
        ({"step.npy": b"not an array"}, "not a rays_<noise>.npz"),
        ({"step.npy": _npy_header((2,)) + b"\0" * 16}, "missing expected, realized"),
        ({f"a{k}.npy": b"" for k in range(100)}, "100 arrays"),
        ({f"{n}.npy": _npy_header((1, 1)) + b"\0" * 8 for n in ("step", "expected", "realized")}, "one value per ray"),
    ],
)
def test_hostile_saved_rays_are_one_line_naming_the_file(folders, tmp_path, capsys, members, message):
    run = _ray_run(folders, tmp_path, _npz(members))
    code, _, err = cli(["plot", str(run), "--kind", "scatter", "--out", str(tmp_path / "s.png")], capsys)
    _one_line_exit_2(code, err, "rays_none.npz", message)


# ---------------------------------------------------------------- --kind choices (runs with --candidates)


@pytest.fixture(scope="module")
def choices_run(result_folders, tmp_path_factory):
    out = tmp_path_factory.mktemp("choices") / "run"
    flags = "--rays 16 --max-range 15 --noise none,impulse --candidates 3".split()
    assert exit_code(["-q", "run", str(result_folders["data"]), *flags, "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("width", [7.0, 3.5])
def test_choices_draws_each_learners_regret_and_hit_rate_beside_the_random_pick(choices_run, width):
    import matplotlib.pyplot as plt

    fig = figure(choices_run, "choices", width, window=1)
    try:
        assert fig.get_size_inches()[0] == width
        check_figure(fig, "bits-per-ray")
        rows = read_csv(choices_run / "choices.csv")
        curves = [ax for ax in fig.axes if ax.get_lines()]
        bars = [ax for ax in fig.axes if ax.patches]
        assert len(curves) == len(bars) == 2  # one panel per noise type
        for noise, ax, ax_hit in zip(("none", "impulse"), curves, bars):
            mine = [r for r in rows if r["noise"] == noise]
            drawn = {line.get_label(): line.get_ydata() for line in ax.get_lines()}
            assert list(drawn) == ["Baseline", "Ours (apg)", "OGD", "Random pick"]  # no oracle: 0 by definition
            for learner, label in (("baseline", "Baseline"), ("random", "Random pick")):
                regrets = [float(r["regret_choice"]) for r in mine if r["learner"] == learner]
                assert np.allclose(drawn[label], regrets)  # window 1: the rows themselves
            heights = [patch.get_height() for patch in ax_hit.patches]
            names = ("baseline", "apg", "ogd", "random")
            hits = [100 * np.mean([float(r["hit"]) for r in mine if r["learner"] == n]) for n in names]
            assert np.allclose(heights, hits)
    finally:
        plt.close(fig)


def test_all_draws_choices_only_where_the_run_has_them(choices_run, folders, tmp_path, capsys):
    code, out, err = cli(["plot", str(choices_run), "--out", str(tmp_path / "c.png")], capsys)
    assert code == 0 and f"wrote {tmp_path / 'c_choices.png'}" in out, err
    _check_file(tmp_path / "c_choices.png", "png", 7.0, 200)
    code, out, err = cli(["plot", str(folders["run"]), "--kind", "choices", "--out", str(tmp_path / "n.png")], capsys)
    assert code == 2 and err.count("\n") == 1 and "choices.csv" in err and "--candidates" in err, err
    assert not (tmp_path / "n.png").exists()


def test_a_choices_csv_with_a_bad_cell_is_one_line_naming_it(choices_run, tmp_path, capsys):
    run = shutil.copytree(choices_run, tmp_path / "run")
    text = (run / "choices.csv").read_text().splitlines()
    cells = text[3].split(",")
    cells[7] = "lots"  # regret_choice
    text[3] = ",".join(cells)
    (run / "choices.csv").write_text("\n".join(text) + "\n")
    code, _, err = cli(["plot", str(run), "--kind", "choices", "--out", str(tmp_path / "c.png")], capsys)
    assert code == 2 and err.count("\n") == 1 and "choices.csv" in err and "line 4" in err, err


def test_a_run_with_another_formula_draws_its_learners_by_their_at_names(result_folders, tmp_path, capsys):
    import matplotlib.pyplot as plt

    from m3ed_eval.config import RunConfig
    from m3ed_eval.pipeline import run_evaluation

    config = RunConfig.from_options(noise=("none",), rays=32, max_range=20.0, expected=("fsmi", "unknown"), beta=8.0)
    run = run_evaluation(result_folders["data"], config, tmp_path / "run", quiet=True, warn=lambda m: None).out_dir
    fig = figure(run, "error")
    labels = [ln.get_label() for ln in fig.axes[0].get_lines() if not ln.get_label().startswith("_")]
    learners = ["Baseline", "Ours (apg)", "OGD"]
    assert labels == learners + [f"{name}@unknown" for name in learners] + ["Hindsight (best fixed)"]
    assert _legend_labels(fig) == labels
    plt.close(fig)
    for kind in ("scatter", "offsets", "bars"):
        fig = figure(run, kind)
        check_figure(fig, "bits-per-ray")
        plt.close(fig)
    code, _, err = cli(["plot", str(run), "--kind", "all", "--out", str(tmp_path / "f.png")], capsys)
    assert code == 0, err


# ---------------------------------------------------------------- calibration


def test_calibration_draws_each_learners_isotonic_steps_from_the_file(folders):
    import matplotlib.pyplot as plt

    run = folders["run"]
    rows = read_csv(run / "calibration_none.csv")
    fig = figure(run, "calibration")
    (ax,) = [ax for ax in fig.axes if ax.get_title() == "noise: none"]
    for name, label in (("baseline", "Baseline"), ("apg", "Ours (apg)"), ("ogd", "OGD")):
        mine = [r for r in rows if r["learner"] == name]
        (line,) = [ln for ln in ax.get_lines() if ln.get_label() == label]
        # each piece is a flat step from its lowest to its highest estimate at its calibrated value
        xs = [float(r[c]) for r in mine for c in ("estimate_low", "estimate_high")]
        ys = [float(r["calibrated"]) for r in mine for _ in (0, 1)]
        assert np.array_equal(line.get_xdata(), xs) and np.array_equal(line.get_ydata(), ys)
        corner = [t.get_text() for t in ax.texts][0]
        assert f"{label}: MCB {float(mine[0]['mcb']):.3g}, DSC {float(mine[0]['dsc']):.3g}" in corner
    assert "calibrated (r* = estimate)" in _legend_labels(fig)
    plt.close(fig)


def test_calibration_of_a_batch_draws_one_curve_per_seed(folders):
    import matplotlib.pyplot as plt

    fig = figure(folders["batch"], "calibration")
    (ax,) = [ax for ax in fig.axes if ax.get_title().endswith("2 seeds")]
    apg = [ln for ln in ax.get_lines() if ln.get_color() == "#D55E00"]
    assert len(apg) == 2 and [ln.get_label() for ln in apg][0] == "Ours (apg)"
    plt.close(fig)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda lines: _set_cell(lines, 1, 5, ""), "line 2: calibrated is blank"),
        (lambda lines: _set_cell(lines, 1, 5, "nan"), "line 2: calibrated = 'nan'"),
        (lambda lines: [lines[0].replace("calibrated", "fit")] + lines[1:], "missing column(s) calibrated"),
        (lambda lines: [lines[0], lines[2], lines[1], *lines[3:]], "pieces out of order"),
    ],
)
def test_hostile_calibration_files_are_one_line_naming_the_file(folders, tmp_path, capsys, edit, message):
    run = _copy(folders["run"], tmp_path)
    path = run / "calibration_none.csv"
    lines = path.read_text().splitlines()
    assert len([line for line in lines if line.startswith("baseline,")]) >= 2  # two pieces to swap
    path.write_text("\n".join(edit(lines)) + "\n")
    code, _, err = cli(["plot", str(run), "--kind", "calibration", "--out", str(tmp_path / "c.png")], capsys)
    _one_line_exit_2(code, err, "calibration_none.csv", message)


def test_a_run_without_calibration_files_is_skipped_by_all(folders, tmp_path, capsys):
    run = _copy(folders["run"], tmp_path)
    for path in run.glob("calibration_*.csv"):
        path.unlink()
    code, out, err = cli(["plot", str(run), "--out", str(tmp_path / "f.png")], capsys)
    assert code == 0 and "skipped calibration" in err and "calibration_none.csv" in err
    assert not (tmp_path / "f_calibration.png").exists()


def test_a_batch_draws_its_noise_types_in_a_runs_order(result_folders, tmp_path):
    # by name, impulse came before none
    from m3ed_eval.plots import groups

    batch = result_folders["batch"]
    job = next(batch.glob("*/none/seed0"))
    fake = tmp_path / "batch"
    fake.mkdir()
    shutil.copy(batch / "batch_summary.csv", fake / "batch_summary.csv")
    for sequence in ("b_seq", "a_seq"):
        for noise in ("impulse", "none", "gaussian"):
            shutil.copytree(job, fake / sequence / noise / "seed0")
    assert [g.title for g in groups(fake)] == [
        f"{s} / {n}" for s in ("a_seq", "b_seq") for n in ("none", "gaussian", "impulse")
    ]
