"""Step-log columns as the arrays the analysis works on, and the units it holds out.

Runs keep their order of first appearance in the file (labels may be any string). A run whose
first measured position is where the previous run stopped is *carried*: the robot did not move
in between, so the plant's state (play, pending motion) carries over, as loopback's drive does.
Cross-validation holds out whole runs when there are enough of them, else contiguous blocks
of steps within runs (`Units`).

One axis at a time: the columns are one axis's rows (`read_steplog(..., axis=...)`), in its
machine unit (the `_mm` names hold degrees on rotation); the axis columns themselves are not
variables the diagnostics look at (a combined step is the other axis's business).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from firmware_shims.world.plant import RunLayout
from firmware_shims.world.plant.vector import Chains, prev_moving, session_travel
from protocol.steplog import AXIS_COLUMNS, REQUIRED_COLUMNS, TRANSLATION

#: a run whose start is within this of the previous run's end continues it (encoder counts)
CARRY_TOL_MM = 1e-3
#: with fewer runs than this, cross-validation and bootstrap use blocks of steps within runs
MIN_RUNS_FOR_RUN_CV = 4
MIN_BLOCK_STEPS = 10  # shortest block of steps held out together
TARGET_BLOCKS = 24  # blocks aimed for over the whole log when blocking within runs


@dataclass(frozen=True)
class StepData:
    """Steps sorted by run (order of first appearance) then step. `d_mm` is the measured slave
    displacement per step."""

    run_label: tuple[str, ...]  # per run, as in the file
    step: np.ndarray
    t_s: np.ndarray
    u_mm: np.ndarray  # sent to the drive
    v_mm_s: np.ndarray  # master velocity
    d_mm: np.ndarray  # slave_after − slave_before
    start_mm: np.ndarray  # per run: measured slave position before its first step
    carried: np.ndarray  # per run: continues the previous run's state
    layout: RunLayout = field(repr=False)
    extras: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    axis: str = "translation"  # whose machine unit, physical bounds and drive step

    @classmethod
    def from_columns(cls, cols: dict[str, np.ndarray], axis: str | None = None) -> StepData:
        """The log's columns (one axis's rows); `axis` by default the rows' `axis` column
        (translation without one)."""
        labels = np.asarray(cols["run"]).astype(str)
        uniq, first_at, inv = np.unique(labels, return_index=True, return_inverse=True)
        rank = np.empty(uniq.size, dtype=np.int64)
        rank[np.argsort(first_at, kind="stable")] = np.arange(uniq.size)
        run = rank[inv.ravel()]
        step = np.asarray(cols["step"], dtype=np.int64)
        order = np.lexsort((step, run))
        run, step = run[order], step[order]
        before = np.asarray(cols["slave_before_mm"], dtype=float)[order]
        after = np.asarray(cols["slave_after_mm"], dtype=float)[order]
        layout = RunLayout.from_runs(run)
        start = before[layout.first]
        end = after[layout.first + layout.length - 1]
        carried = np.zeros(layout.n_runs, dtype=bool)
        carried[1:] = np.abs(start[1:] - end[:-1]) <= CARRY_TOL_MM
        u = np.asarray(cols["sent_mm"], dtype=float)[order]
        extras: dict[str, np.ndarray] = {}
        for k, v in cols.items():
            known = (k in REQUIRED_COLUMNS and k != "cmd_mm") or k in AXIS_COLUMNS
            arr = np.asarray(v)
            if known or arr.dtype.kind not in "fiu":
                continue
            x = arr.astype(float)[order]
            if k == "cmd_mm" and np.allclose(x, u):
                continue  # no compensation: the same variable as the sent step
            if np.isfinite(x).sum() > 10 and np.nanstd(x) > 0:
                extras[k] = x
        return cls(
            run_label=tuple(str(x) for x in uniq[np.argsort(first_at, kind="stable")]),
            step=step,
            t_s=np.asarray(cols["t_s"], dtype=float)[order],
            u_mm=u,
            v_mm_s=np.asarray(cols["master_v_mm_s"], dtype=float)[order],
            d_mm=after - before,
            start_mm=start,
            carried=carried,
            layout=layout,
            extras=extras,
            axis=axis or _axis_of(cols),
        )

    @property
    def n_steps(self) -> int:
        return self.layout.n_steps

    @property
    def n_runs(self) -> int:
        return self.layout.n_runs

    @cached_property
    def moving(self) -> np.ndarray:
        return self.u_mm != 0

    @cached_property
    def chains(self) -> Chains:
        return Chains.of(self.layout, self.carried)

    @cached_property
    def x_after_mm(self) -> np.ndarray:
        return self.x_before_mm + self.u_mm

    def _from_chain_start(self, moved_mm: np.ndarray) -> np.ndarray:
        """Cumulative `moved_mm` before each step, from the measured start of each chain."""
        ch = self.chains
        cstart = self.start_mm[ch.start_run]
        after = cstart[ch.layout.run_of] + ch.layout.cumsum(moved_mm)
        return ch.layout.before(after, cstart)

    @cached_property
    def x_before_mm(self) -> np.ndarray:
        """Commanded cumulative position X before each step: from the measured start of each
        chain of runs, carried runs continuing the chain's commanded position (the plant's
        `deterministic_responses` definition; the grid scan, the starts and the diagnostics
        all use this one)."""
        return self._from_chain_start(self.u_mm)

    @cached_property
    def carriage_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """The carriage's position before and after each step, where a cyclic lead error acts
        (after the per-step losses and the play, which the commanded position X does not see:
        0.1 mm of stiction a step puts X 3 mm off in 30 steps): the measured one, from the
        same chain starts as X. The periodogram of the fit's start and the periodicity
        diagnostic both read it."""
        before = self._from_chain_start(self.d_mm)
        return before, before + self.d_mm

    @cached_property
    def prev(self) -> np.ndarray:
        """Previous moving step of the same chain of runs (-1 if none)."""
        return prev_moving(self.moving, self.chains.layout)

    @cached_property
    def next_moving(self) -> np.ndarray:
        """Next moving step of the same chain of runs (-1 if none): the inverse of `prev`."""
        nxt = np.full(self.n_steps, -1, dtype=np.int64)
        p = self.prev
        ok = p >= 0
        nxt[p[ok]] = np.flatnonzero(ok)
        return nxt

    @cached_property
    def travel_mm(self) -> np.ndarray:
        return session_travel(self.u_mm)

    @cached_property
    def reversal(self) -> np.ndarray:
        """True where the step moves against the previous non-zero step (same chain)."""
        s = np.sign(self.u_mm)
        p = self.prev
        last = np.where(p >= 0, s[np.maximum(p, 0)], 0.0)
        return (s != 0) & (last != 0) & (s != last)


def _axis_of(cols: dict[str, np.ndarray]) -> str:
    names = np.unique(np.asarray(cols.get("axis", []), dtype=str))
    names = names[names != ""]
    if names.size > 1:
        raise ValueError(f"the log's rows hold more than one axis: {', '.join(names)}")
    return str(names[0]) if names.size else TRANSLATION


@dataclass(frozen=True)
class Units:
    """What cross-validation holds out and the bootstrap resamples: runs, or contiguous blocks
    of steps within runs when the log has few runs."""

    unit_of: np.ndarray  # per step
    n_units: int
    scheme: str  # "runs" or "blocks_within_runs"
    block_steps: int  # typical steps per unit

    @classmethod
    def of(cls, data: StepData) -> Units:
        lay = data.layout
        if data.n_runs >= MIN_RUNS_FOR_RUN_CV:
            return cls(lay.run_of.copy(), data.n_runs, "runs", int(np.median(lay.length)))
        n_mov = int(data.moving.sum())
        if n_mov < 2 * MIN_BLOCK_STEPS * 4:
            per_run = max(n_mov / max(data.n_runs, 1), 1.0)
            runs = max(MIN_RUNS_FOR_RUN_CV, int(np.ceil(8 * MIN_BLOCK_STEPS / per_run)))
            raise ValueError(
                f"need at least {8 * MIN_BLOCK_STEPS} moving steps to hold out "
                f"blocks within {data.n_runs} run(s), got {n_mov}; record more runs, e.g. "
                f"`rcs loopback --runs {runs}` ({MIN_RUNS_FOR_RUN_CV} or more runs are held "
                "out whole)"
            )
        block = max(MIN_BLOCK_STEPS, n_mov // TARGET_BLOCKS)
        per_run = np.maximum(1, lay.length // block)
        offset = np.concatenate([[0], np.cumsum(per_run)[:-1]])
        pos = lay.pos_in_run
        k = np.minimum(pos * per_run[lay.run_of] // lay.length[lay.run_of], per_run[lay.run_of] - 1)
        unit_of = offset[lay.run_of] + k
        return cls(unit_of.astype(np.int64), int(per_run.sum()), "blocks_within_runs", block)

    def folds(self, k: int, seed: int) -> list[np.ndarray]:
        """Units to folds at random (blocked CV: a unit is held out whole)."""
        perm = np.random.default_rng(seed).permutation(self.n_units)
        k = max(2, min(k, self.n_units))
        return [np.sort(perm[i::k]) for i in range(k)]

    def weights(self, units: np.ndarray) -> np.ndarray:
        """Per-step weights selecting `units` (repeats count: bootstrap)."""
        counts = np.bincount(np.asarray(units, dtype=np.int64), minlength=self.n_units)
        return counts[self.unit_of].astype(float)

    def describe(self) -> str:
        if self.scheme == "runs":
            return f"blocked by run: {self.n_units} runs held out whole"
        return (
            f"blocked within runs: {self.n_units} contiguous blocks of ~{self.block_steps} "
            f"steps (fewer than {MIN_RUNS_FOR_RUN_CV} runs)"
        )
