"""One noise pass of a run: one noise type over the whole stream with its own map, learners and tallies.

`NoisePass` predicts, realizes and scores each planning window, writes its rows, and gives its state to checkpoints (`state()` / `restore()`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import kernel_threads
from ..choices import ChoiceSums, oracle_pick, random_pick, score_choice
from ..config import RunConfig
from ..context import ScanContext
from ..errors import InputError, MapBudgetExceeded
from ..formulas import FSMI, full_names, split_name
from ..hindsight import make_hindsight
from ..learners import make_learner
from ..limits import MemoryPlan
from ..noise import NOISE_STREAM, scan_rng
from ..outputs.csv_format import fmt_float
from ..outputs.write import CsvRowWriter, RowSpool
from ..schema import (
    CALIBRATION_COLUMNS,
    CHOICE_REFERENCES,
    CHOICE_SUMMARY,
    OFFSETS_COLUMNS,
    PassTally,
    StepSeries,
    calibration_rows,
    offset_rows,
    regret,
    summary_rows,
)
from .ahead import AheadWalk
from .sampling import no_return_rays

ONE_BIN_WARN_SHARE = 0.9


@dataclass
class PassState:
    """What a checkpoint keeps of a pass between two planning windows. `map`, `learners`, `tally`
    and `hindsight` are the pass's own objects (a checkpoint fills them in place: the hindsight
    through its own state() / restore()), as are `context` (what the context features keep between
    scans) and `context_hindsights` (apg-ctx's references, by learner); `spool` holds the rows a
    later pass has spooled so far, `level` and `save_rays` the options its records are checked against;
    `series` the per-step errors, view estimates and realized gains behind the intervals and the calibration."""

    noise: str
    map: object
    learners: dict
    hindsight: object | None
    tally: PassTally
    cell_counts: np.ndarray
    first_t_us: int | None
    busy_s: float
    saved_rays: list
    spool: tuple[bytes, int] | None
    level: str
    save_rays: int
    context: ScanContext
    context_hindsights: dict
    series: StepSeries
    choice_sums: dict | None = None  # --candidates: ChoiceSums per learner and reference
    choice_spool: tuple[bytes, int] | None = None  # a later pass's choices.csv rows, as `spool`
    formula_hindsights: dict = field(default_factory=dict)  # the hindsight of each formula but fsmi


@dataclass
class ChoiceStep:
    """The candidates of one step (scan indices, t first), their expected and counterfactual realized
    view gains, each learner's view estimates, and the scores of the learners and references."""

    scan_indices: tuple
    expected: list
    realized: list
    estimates: dict
    scores: dict


class NoisePass:
    """One noise type over the whole sequence with a fresh map and fresh learners."""

    def __init__(self, config: RunConfig, noise: str, plan: MemoryPlan | None = None):
        """`plan` shares the run's memory; with `plan.walk_ahead` the pass walks the next evaluable
        scan of each item (the stream's LookAhead) on a thread of its own while it finishes the scan."""
        from ..mapping import OccupancyMap

        self.cfg = config
        self.noise = noise
        self.plan = plan
        self.map = OccupancyMap(
            resolution=config.map.resolution,
            max_range=config.map.max_range,
            min_range=config.map.min_range,
            no_return_free=config.map.no_return_free,
            discretize=config.map.discretize,
            max_bytes=None if plan is None else plan.map_bytes,
        )
        names, lrn, gains = config.learners.online, config.learners, config.gains
        contexts = lrn.context_learners  # apg-ctx learner name -> its context feature
        self.formulas = gains.expected
        # learners keyed by full name (`apg`, `apg@unknown`), fsmi's first; each learns from its formula's r
        # (apg-ctx on fsmi only: its cells split fsmi's bins by the context)
        self.learner_formula = {full: split_name(full)[1] for full in full_names(names, self.formulas)}
        self.learners = {
            full: make_learner(
                split_name(full)[0],
                bins=lrn.bins,
                beta=gains.beta,
                horizon=lrn.horizon,
                ogd_lr=lrn.ogd_lr,
                context_bins=lrn.context_bins,
                context_feature=contexts.get(full),
            )
            for full in self.learner_formula
        }
        self.context_features = contexts  # apg-ctx learners, each given z of its feature
        self.context = ScanContext(tuple(dict.fromkeys(contexts.values())), lrn.context_scale)
        self.context_hindsights = {
            n: make_hindsight(gains.level, lrn.bins, gains.beta, lrn.horizon, lrn.context_bins) for n in contexts
        }
        self.binning = self.learners["baseline"]
        # items above 0 per (s, bin): items at exactly 0 (every ray's expected gain <= 0) stay in
        # bin 0 whatever --beta and --bins are, so they say nothing about the bins' fit
        self.cell_counts = np.zeros(lrn.horizon * lrn.bins, np.int64)
        self.hindsight = make_hindsight(gains.level, lrn.bins, gains.beta, lrn.horizon) if lrn.with_hindsight else None
        self.formula_hindsights = {
            f: make_hindsight(gains.level, lrn.bins, gains.beta, lrn.horizon)
            for f in self.formulas[1:]
            if lrn.with_hindsight
        }
        self.tally = PassTally(noise, tuple(self.learners))
        self.tally.formula_counts = {f: [0, 0] for f in self.formulas[1:]}
        self.series = StepSeries(tuple(self.learners))
        self.pending: list = []  # (scan, rays) of the planning window being filled
        self.busy_s = 0.0  # this pass's own time, whatever the other passes did meanwhile
        self.first_t_us = None
        self.saved_rays: list[dict] = []  # per-ray records of the first --save-rays scans
        self.steps_writer: CsvRowWriter | RowSpool | None = None  # set once the run's files are open
        self.timing_writer: CsvRowWriter | None = None
        self._init_choices()
        # the run's rule (run.workers.walks_ahead: never with --candidates, which prepares already)
        self.ahead = AheadWalk(noise) if plan is not None and plan.walk_ahead else None

    def _to_unit(self, gain, counts):
        if self.cfg.gains.gain_unit == "bits-per-voxel":
            return np.divide(gain, counts, out=np.zeros_like(gain, dtype=np.float64), where=counts > 0)
        return np.asarray(gain, dtype=np.float64)

    def _formula_items(self, probe) -> dict:
        """{formula: (raw ray gains in the run's unit, clipped ray gains, learner items)} of a probe."""
        out = {}
        for f in self.formulas:
            g_raw = self._to_unit(probe.expected_gains[f], probe.voxel_counts)
            g = np.clip(g_raw, 0.0, self.cfg.gains.beta)
            out[f] = (g_raw, g, self._items(g))
        return out

    def _items(self, ray_gains_clipped: np.ndarray) -> np.ndarray:
        """The learner items of one scan: its view gain (one value) or its K clipped ray gains."""
        if self.cfg.gains.level == "view":
            return np.array([np.mean(ray_gains_clipped)])
        return ray_gains_clipped

    def _rays_world(self, scan):
        """(origins, points) of the scan's returns under this pass's noise (the clean ones are cached)."""
        if self.noise == "none":
            return scan.origins_world(), scan.points_world()
        c = self.cfg.noise
        return scan.noisy_rays_world(
            self.noise,
            scan_rng(c.seed, scan.index, NOISE_STREAM),
            c.gaussian_frac,
            c.impulse_prob,
            c.impulse_low,
            c.impulse_high,
        )

    def _no_return_kwargs(self, scan) -> dict:
        """integrate()'s no-return rays of the scan with --no-return-free, else none."""
        if not self.cfg.map.no_return_free:
            return {}
        origins, dirs = no_return_rays(scan)  # noise keeps a no-return pixel without a return
        return dict(no_return_dirs=dirs, no_return_origins=origins)

    def integrate(self, scan):
        """Integrate the scan under this pass's noise; the number of returns integrated."""
        try:
            # with --candidates the scan was walked for its dry runs already, or it was walked ahead:
            # that walk is integrated
            touch = self._prepared.pop(scan.index, None) or self._walked(scan)
            if touch is not None:
                stats = self.map.integrate_prepared(touch)
            else:
                stats = self.map.integrate(*self._rays_world(scan), **self._no_return_kwargs(scan))
        except MapBudgetExceeded as exc:
            if self.plan is None:
                raise
            share = f"share of pass '{self.noise}' ({self.plan.describe()})"
            raise MapBudgetExceeded(exc.needed_bytes, exc.budget_bytes, share) from None
        t = self.tally
        t.map_points += stats.rays
        # a point that is not finite is as lost as one beyond the key range: counted alike
        t.out_of_range_points += stats.skipped_out_of_bounds + stats.skipped_nonfinite
        if t.out_of_range_share > t.MAX_OUT_OF_RANGE_SHARE:
            raise InputError(
                f"pass '{self.noise}', scan {scan.index}: {t.out_of_range_points} of {t.map_points} "
                f"points so far ({100.0 * t.out_of_range_share:.1f}%, over "
                f"{100.0 * t.MAX_OUT_OF_RANGE_SHARE:g}%) fall outside the map's key range "
                f"(+-2^23 voxels of --resolution {self.cfg.map.resolution} m around the first "
                "origin); check the poses' units and jumps"
            )
        return scan.n_points

    def _walked(self, scan):
        """The scan's touch if it was walked ahead, else None (and no walk runs: integrate walks)."""
        if self.ahead is None:
            return None
        touch = self.ahead.take(scan.index)
        if touch is None:
            self.ahead.settle()  # the map's walk and a walk ahead share the walk grids
        return touch

    def _walk_ahead(self, item) -> None:
        """Start the walk of the next evaluable scan after `item`'s, to be integrated at its step.
        Not before the map's key frame is fixed: that stays the first integrated scan's doing."""
        ahead = getattr(item, "ahead", ())
        if self.ahead is None or not ahead or self.map.offset_voxels is None:
            return
        scan = ahead[0][0]
        prepare = lambda: self.map.prepare_scan(*self._rays_world(scan), **self._no_return_kwargs(scan))  # noqa: E731
        self.ahead.start(scan.index, prepare, kernel_threads.kernel_threads())

    def end_walks(self) -> None:
        """No walk ahead runs from here on (the pass ended, failed or was stopped)."""
        if self.ahead is not None:
            self.ahead.close()

    def feed(self, item) -> None:
        """One (scan, sampled rays) of the stream; a full planning window is evaluated at once."""
        t0 = time.perf_counter()
        self.pending.append(item)
        if len(self.pending) == self.cfg.learners.horizon:
            items, self.pending = self.pending, []
            self.window(items)
        self.busy_s += time.perf_counter() - t0

    def finish(self) -> None:
        """The stream ended: evaluate a last, shorter window."""
        t0 = time.perf_counter()
        if self.pending:
            items, self.pending = self.pending, []
            self.window(items)
        self.busy_s += time.perf_counter() - t0

    def window(self, items) -> None:
        """Scans t..t+Δt-1: all predicted from the map before t, realized one by one, then updates."""
        t0 = time.perf_counter()
        beta = self.cfg.gains.beta
        self._walk_ahead(items[0])  # walked while this window's scans are probed
        planned = []
        for s, (_, rays) in enumerate(items):
            if rays is None:
                self.tally.skipped_no_beams += 1
                planned.append(None)
                continue
            probe = self.map.probe_rays(rays.origins, rays.dirs, self.formulas)
            by_formula = self._formula_items(probe)
            g_raw, g, r = by_formula[FSMI]
            before = self.context.previous_position.copy()  # the robot's place before the scan, for choices
            z = self.context.of_scan(probe, self.map, rays.origins)  # {} without apg-ctx: nothing computed
            estimates = {
                name: learner.predict(by_formula[self.learner_formula[name]][2], s, **self._context_args(name, z))
                for name, learner in self.learners.items()
            }
            planned.append((rays, probe, g_raw, g, r, estimates, by_formula, z, before))
        updates = []
        for s, ((scan, _), plan) in enumerate(zip(items, planned)):
            self._walk_ahead(items[s])  # the next scan is walked while this one is finished
            if plan is None:
                self.integrate(scan)
                continue
            rays, probe, g_raw, g, r, estimates, by_formula, z, before = plan
            if s > 0:  # realized gain is what this scan removes: measure from the map just before it
                # (with --candidates, choose() takes t's expected gains of every formula from it too)
                probe = self.map.probe_rays(rays.origins, rays.dirs, self.formulas if self.candidates else (FSMI,))
            choice = self.choose(items[s], before, probe) if self.candidates else None  # from the map before the scan
            n_points = self.integrate(scan)
            g_star_raw = self._to_unit(probe.realized_gain(self.map), probe.voxel_counts)
            g_star = np.clip(g_star_raw, 0.0, beta)
            r_star = self._items(g_star)
            ray_gains = (g_raw, g, g_star_raw, g_star)
            self._score_and_write(scan, s, n_points, ray_gains, (r, by_formula, z), r_star, estimates)
            if choice is not None:
                self._write_choice(self.tally.steps - 1, choice)
            updates.append((s, by_formula, r_star, z))
            now = time.perf_counter()
            self.timing_writer.write(
                dict(noise=self.noise, kind="step", step=self.tally.steps - 1, scan_index=scan.index, seconds=now - t0)
            )
            t0 = now
        for s, by_formula, r_star, z in updates:
            for name, learner in self.learners.items():
                r = by_formula[self.learner_formula[name]][2]
                learner.update(r, r_star, s, **self._context_args(name, z))

    # ---- --candidates H: the choice among the next recorded views (docs/method.md) -----------------
    def _init_choices(self) -> None:
        self.candidates = self.cfg.learners.candidates
        names = (*self.learners, *CHOICE_REFERENCES)
        self.choice_sums = {name: ChoiceSums() for name in names} if self.candidates else None
        self.choices_writer = None  # set once the run's files are open (with --candidates)
        self.restored_choice_spool = None  # a resumed later pass's choices.csv rows, for its spool
        self._prepared: dict = {}  # scan index -> the candidate scan prepared for dry runs

    def _prepared_scan(self, scan):
        """The scan under this pass's noise (its own step's draws) as integrate() would take it."""
        touch = self._prepared.get(scan.index)
        if touch is None:
            touch = self.map.prepare_scan(*self._rays_world(scan), **self._no_return_kwargs(scan))
            self._prepared[scan.index] = touch
        return touch

    def choose(self, item, before, probe_t) -> ChoiceStep:
        """Scan t of `item` and the evaluable scans it looks ahead to, scored from the map just before
        t (`probe_t`: t's rays probed on that map, every formula, by window()): each candidate's
        expected view gain (its own ray sample), its counterfactual realized view
        gain (its own noisy scan dry-run into this map) and each learner's view estimate in its state
        before t's update, at horizon position min(c - t, horizon - 1); apg-ctx's context of each
        candidate from the same map, its motion from `before`, the position the robot held before t."""
        (scan, rays), ahead = item, getattr(item, "ahead", ())
        candidates = [(scan, rays), *ahead[: self.candidates - 1]]
        keep = {c.index for c, _ in candidates}
        self._prepared = {index: touch for index, touch in self._prepared.items() if index in keep}
        beta, last_s = self.cfg.gains.beta, self.cfg.learners.horizon - 1
        expected, realized = [], []
        estimates = {name: [] for name in self.learners}
        for k, (c_scan, c_rays) in enumerate(candidates):
            probe = probe_t if k == 0 else self.map.probe_rays(c_rays.origins, c_rays.dirs, self.formulas)
            c_formulas = self._formula_items(probe)
            g = c_formulas[FSMI][1]
            g_star_raw = self.map.counterfactual_gain(probe, self._prepared_scan(c_scan))
            g_star = np.clip(self._to_unit(g_star_raw, probe.voxel_counts), 0.0, beta)
            expected.append(float(np.mean(g)))
            realized.append(float(np.mean(g_star)))
            z = self.context.of_scan(probe, self.map, c_rays.origins, previous_position=before)
            for name, learner in self.learners.items():
                r = c_formulas[self.learner_formula[name]][2]
                estimate = learner.predict(r, min(k, last_s), **self._context_args(name, z))
                estimates[name].append(float(np.mean(estimate)))
        scores = {name: score_choice(est, realized) for name, est in estimates.items()}
        scores.update(random=random_pick(realized), oracle=oracle_pick(realized))
        return ChoiceStep(tuple(int(c.index) for c, _ in candidates), expected, realized, estimates, scores)

    def _write_choice(self, step: int, choice: ChoiceStep) -> None:
        """choices.csv's rows of one step (learners, then random and oracle), then their sums."""
        indices = choice.scan_indices
        for name, score in choice.scores.items():
            self.choices_writer.write(
                dict(
                    noise=self.noise,
                    step=step,
                    scan_index=indices[0],
                    learner=name,
                    n_candidates=score.n_candidates,
                    chosen_scan=None if score.chosen is None else indices[score.chosen],
                    best_scan=indices[score.best],
                    regret_choice=score.regret,
                    hit=score.hit,
                    kendall_tau=score.kendall_tau,
                    tied=score.tied,
                )
            )
        for name, score in choice.scores.items():
            self.choice_sums[name].add(score)

    def _with_choice_columns(self, rows: list[dict]) -> list[dict]:
        """summary rows with the choice columns (blank for hindsight), and the random pick's row."""
        blank = {c.name: None for c in CHOICE_SUMMARY}
        for row in rows:
            sums = self.choice_sums.get(row["learner"])
            row.update(blank if sums is None else sums.summary())
        no_error = dict(mae=None, mae_view=None, reduction_pct=None, regret=None)
        rows.append(dict(rows[0], learner="random", **no_error, **self.choice_sums["random"].summary(False)))
        return rows

    def _context_args(self, name: str, z: dict) -> dict:
        """The keyword arguments that give learner `name` the scan's context: z of its feature for apg-ctx."""
        feature = self.context_features.get(name)
        return {} if feature is None else {"z": z[feature]}

    def _score_and_write(self, scan, s, n_points, ray_gains, items, r_star, estimates):
        """Score one scan and write its row; the tallies and hindsight take the scan only once its
        row is written, so that a write error (disk full) leaves a summary that matches steps.csv.
        `items`: fsmi's items r, every formula's (g_raw, g, r), the scan's context z."""
        r, by_formula, z = items
        g_raw, g, g_star_raw, g_star = ray_gains
        t = self.tally
        step = t.steps
        stats = self.map.stats()
        view_realized = float(np.mean(g_star))
        first_t_us = int(scan.ts_end_us) if self.first_t_us is None else self.first_t_us
        row = dict(
            noise=self.noise,
            step=step,
            scan_index=int(scan.index),
            t_us=int(scan.ts_end_us),
            t_s=(int(scan.ts_end_us) - first_t_us) / 1e6,
            n_points=int(n_points),
            n_rays=int(g.size),
            expected=float(np.mean(g)),
            realized=view_realized,
            expected_raw_mean=float(np.mean(g_raw)),
            realized_raw_mean=float(np.mean(g_star_raw)),
            **self._formula_columns(by_formula),
            known_voxels=int(stats["known"]),
            map_entropy_bits=float(stats["entropy_bits"]),
        )
        losses, view_errors = {}, {}
        for name, est in estimates.items():
            losses[name] = float(np.sum(np.abs(est - r_star)))
            view_estimate = float(np.mean(est))
            view_errors[name] = abs(view_estimate - view_realized)
            row[f"estimate_{name}"] = view_estimate
            row[f"error_{name}"] = losses[name] / r.size
        # hindsight only records, so a pass cut short scores it on the same items as the learners;
        # at view level it takes the item before the row, whose regret column needs it
        per_step_regret = self.cfg.gains.level == "view" and self.hindsight is not None
        if per_step_regret:
            self.hindsight.update(r, r_star, s, step=step)
            if "apg" in losses:
                row["regret"] = regret(t.per_learner["apg"].loss_sum + losses["apg"], self.hindsight)
        try:
            self.steps_writer.write(row)
        except OSError:
            if per_step_regret:
                self.hindsight.forget_last()
            raise
        if self.hindsight is not None and not per_step_regret:
            self.hindsight.update(r, r_star, s, step=step)
        for f, hindsight in self.formula_hindsights.items():
            hindsight.update(by_formula[f][2], r_star, s, step=step)
        self.first_t_us = first_t_us
        t.steps += 1
        t.items += r.size
        t.expected_count += g_raw.size
        t.clipped_count += int(np.count_nonzero(g_raw > self.cfg.gains.beta))
        t.negative_count += int(np.count_nonzero(g_raw < 0))
        for f, counts in t.formula_counts.items():
            counts[0] += int(np.count_nonzero(by_formula[f][0] > self.cfg.gains.beta))
            counts[1] += int(np.count_nonzero(by_formula[f][0] < 0))
        for name in estimates:
            t.per_learner[name].loss_sum += losses[name]
            t.per_learner[name].view_error_sum += view_errors[name]
        self._record_context(r, r_star, s, step, z)
        # the statistics see the values as steps.csv holds them, so that anyone recomputes them from the file
        written = {key: float(fmt_float(row[key])) for key in row if key.startswith(("error_", "estimate_"))}
        self.series.append(
            float(fmt_float(view_realized)),
            {name: written[f"error_{name}"] for name in estimates},
            {name: written[f"estimate_{name}"] for name in estimates},
        )
        above_zero = r[r > 0]
        self.cell_counts += np.bincount(self.binning.cell_index(above_zero, s), minlength=self.cell_counts.size)
        if step < self.cfg.output.save_rays:
            self._save_rays(step, scan.index, g, g_star, estimates)

    def _record_context(self, r, r_star, s, step, z) -> None:
        """apg-ctx's references take the scan's items in their cells (s, bin(r), bin(z)); its burn-in
        count moves to this step while its running error (the tallies, this scan added) is not below apg's."""
        per_learner = self.tally.per_learner
        for name, reference in self.context_hindsights.items():
            reference.update(r, r_star, s, step=step, z=z[self.context_features[name]])
            if "apg" in per_learner and not per_learner[name].loss_sum < per_learner["apg"].loss_sum:
                per_learner[name].steps_not_below = self.tally.steps

    @staticmethod
    def _formula_columns(by_formula) -> dict:
        """steps.csv's expected@<formula> and expected_raw_mean@<formula> of the formulas but fsmi."""
        row = {}
        for f, (g_raw, g, _) in by_formula.items():
            if f != FSMI:
                row[f"expected@{f}"] = float(np.mean(g))
                row[f"expected_raw_mean@{f}"] = float(np.mean(g_raw))
        return row

    def _save_rays(self, step, scan_index, g, g_star, estimates):
        record = dict(step=step, scan_index=int(scan_index), expected=g, realized=g_star)
        key = "view_estimate_{}" if self.cfg.gains.level == "view" else "estimate_{}"
        record.update({key.format(name): est for name, est in estimates.items()})
        self.saved_rays.append(record)

    def write_extras(self, outputs) -> None:
        """offsets_<noise>.csv, and rays_<noise>.npz with --save-rays: the data behind the figures."""
        outputs.table(f"offsets_{self.noise}.csv", OFFSETS_COLUMNS, offset_rows(self.learners))
        outputs.table(f"calibration_{self.noise}.csv", CALIBRATION_COLUMNS, calibration_rows(self.series))
        if not self.saved_rays:
            return
        per_ray = {"step": [], "scan_index": [], "expected": [], "realized": []}
        arrays = {}
        for rec in self.saved_rays:
            k = rec["expected"].size
            per_ray["step"].append(np.full(k, rec["step"], np.int64))
            per_ray["scan_index"].append(np.full(k, rec["scan_index"], np.int64))
            per_ray["expected"].append(rec["expected"])
            per_ray["realized"].append(rec["realized"])
            for key, value in rec.items():
                if key.startswith(("estimate_", "view_estimate_")):
                    arrays.setdefault(key, []).append(value)
        arrays = {key: np.concatenate(parts) for key, parts in {**per_ray, **arrays}.items()}
        outputs.arrays(f"rays_{self.noise}.npz", arrays)

    def one_bin_share(self) -> tuple[float, int]:
        """The largest share of the pass's items above 0 that fell into one (s, bin) cell, and their count."""
        total = int(self.cell_counts.sum())
        return (float(self.cell_counts.max()) / total if total else 0.0), total

    def skip_counts(self, reader_skipped: dict) -> dict:
        """Scans not scored in this pass, by reason: the reader's and those without any beam."""
        counts = {reason: int(n) for reason, n in reader_skipped.items() if n}
        if self.tally.skipped_no_beams:
            counts["no_beam_directions"] = self.tally.skipped_no_beams
        return dict(sorted(counts.items()))

    def summary_rows(self, dataset: str, reader_skipped: dict, complete: bool, params: dict) -> list[dict]:
        skips = self.skip_counts(reader_skipped)
        common = dict(
            dataset=dataset,
            level=self.cfg.gains.level,
            complete=complete,
            skipped_scans=sum(skips.values()),
            skip_reasons=" ".join(f"{reason}={n}" for reason, n in skips.items()),
            **params,
        )
        hindsights = {FSMI: self.hindsight, **self.formula_hindsights}
        order = self.cfg.learners.online
        contexts = {name: (feature, self.context_hindsights[name]) for name, feature in self.context_features.items()}
        rows = [
            row
            for f in self.formulas
            for row in summary_rows(
                self.tally, hindsights.get(f), order, common, f, contexts if f == FSMI else None, self.series
            )
        ]
        return self._with_choice_columns(rows) if self.candidates else rows

    def one_bin_warning(self) -> str | None:
        """A warning when nearly all of the pass's items above 0 fell into one (s, bin) cell, else None."""
        share, above_zero = self.one_bin_share()
        if share < ONE_BIN_WARN_SHARE:
            return None
        gains, lrn = self.cfg.gains, self.cfg.learners
        return (
            f"{100.0 * share:.0f}% of the {above_zero} {gains.level}-level items above 0 of pass '{self.noise}' "
            f"fell into one bin "
            f"of [0, --beta {gains.beta}] (--bins {lrn.bins}, --gain-unit {gains.gain_unit}): the improvement "
            "function has one cell to learn; set --beta to the scale of the gains or change --bins"
        )

    def close_out(self, outputs, timing_writer) -> None:
        """A pass that saw the whole stream: its timing row, map export, extras; then its map is freed."""
        steps = self.tally.steps
        timing_writer.write(
            dict(
                noise=self.noise,
                kind="pass",
                step=steps,
                seconds=self.busy_s,
                scans_per_s=steps / self.busy_s if self.busy_s > 0 else None,
            )
        )
        self.end_walks()
        if self.cfg.output.export_map:
            self.map.export_ply(outputs.folder / f"map_{self.noise}.ply")
        # only the tallies are needed from here on: the map's memory is freed before the extras'
        # arrays are made, so that they do not add to the run's peak
        self.map = None
        self.write_extras(outputs)
        for reference in [self.hindsight, *self.formula_hindsights.values(), *self.context_hindsights.values()]:
            if reference is not None:
                reference.close()  # keeps ℓ* and the view errors, frees its records

    def state(self) -> PassState:
        """The pass between two planning windows, for a checkpoint (RuntimeError inside a window: a
        window is predicted from the map before its first scan, it cannot be cut)."""
        if self.pending:
            raise RuntimeError(f"checkpoint: pass '{self.noise}' has an unfinished planning window")
        spool = choice_spool = None
        if hasattr(self.steps_writer, "contents"):  # a later pass: its rows wait in a spool
            spool = (self.steps_writer.contents(), self.steps_writer.rows_written)
            if self.candidates:
                choice_spool = (self.choices_writer.contents(), self.choices_writer.rows_written)
        return PassState(
            noise=self.noise,
            map=self.map,
            learners=self.learners,
            hindsight=self.hindsight,
            tally=self.tally,
            cell_counts=self.cell_counts,
            first_t_us=self.first_t_us,
            busy_s=self.busy_s,
            saved_rays=self.saved_rays,
            spool=spool,
            level=self.cfg.gains.level,
            save_rays=self.cfg.output.save_rays,
            choice_sums=self.choice_sums,
            choice_spool=choice_spool,
            context=self.context,
            context_hindsights=self.context_hindsights,
            formula_hindsights=self.formula_hindsights,
            series=self.series,
        )

    def restore(self, state: PassState) -> None:
        """Take a checked state whose map, learners, tally and hindsight are this pass's own, filled
        in place; the rest is set here (the spooled rows go back with the run's outputs)."""
        own = (self.map, self.learners, self.tally, self.context, self.context_hindsights, self.series)
        theirs = (state.map, state.learners, state.tally, state.context, state.context_hindsights, state.series)
        if any(a is not b for a, b in zip(own, theirs)):
            raise ValueError(f"pass '{self.noise}': a state made of another pass's objects")
        self.cell_counts, self.first_t_us, self.busy_s = state.cell_counts, state.first_t_us, float(state.busy_s)
        self.saved_rays = state.saved_rays
        if self.candidates:
            self.choice_sums = state.choice_sums
            self.restored_choice_spool = state.choice_spool
