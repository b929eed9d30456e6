"""Vectorised plant: the deterministic response of whole runs at once, for the analysis.

The stateful `PlantSimulator` walks one step at a time (what a drive needs); fitting needs the
response of thousands of steps per likelihood evaluation, so everything here is numpy over the
whole log. Only the backlash (play) operator is sequential: it loops over the step index with
all runs at once, or over steps in plain Python when there are few long runs.

A log is one session: `drift` counts the distance travelled from the log's first step, and a
run marked `carried` continues the previous run's state (play, pending carry-over, the
cumulative position) as the simulator does when it is not reset between runs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np

from firmware_shims.world.plant.effects import (
    PlantEffect,
    Stage,
    StepInputs,
    at_stage,
    in_slot,
)


@dataclass(frozen=True)
class RunLayout:
    """Where each run sits in the flat step arrays (steps sorted by run, then step)."""

    run_of: np.ndarray  # run index (0..n_runs-1) per step
    first: np.ndarray  # index of each run's first step
    length: np.ndarray  # steps per run
    memo: dict = field(default_factory=dict, compare=False, repr=False)  # per-u derived data

    @classmethod
    def from_runs(cls, run_ids: np.ndarray) -> RunLayout:
        run_ids = np.asarray(run_ids)
        n = run_ids.size
        if n == 0:
            z = np.zeros(0, dtype=np.int64)
            return cls(z, z, z)
        new = np.ones(n, dtype=bool)
        new[1:] = run_ids[1:] != run_ids[:-1]
        first = np.flatnonzero(new)
        run_of = np.cumsum(new) - 1
        length = np.diff(np.append(first, n))
        return cls(run_of.astype(np.int64), first.astype(np.int64), length.astype(np.int64))

    @property
    def n_steps(self) -> int:
        return int(self.run_of.size)

    @property
    def n_runs(self) -> int:
        return int(self.first.size)

    @cached_property
    def pos_in_run(self) -> np.ndarray:
        return np.arange(self.n_steps) - self.first[self.run_of]

    @cached_property
    def prev(self) -> np.ndarray:
        """Index of the previous step of the same run, or -1 at a run's first step."""
        p = np.arange(self.n_steps) - 1
        p[self.first] = -1
        return p

    @cached_property
    def padded(self) -> np.ndarray:
        """(n_runs, max_len) step indices; padding repeats the run's last step."""
        max_len = int(self.length.max()) if self.n_runs else 0
        k = np.minimum(np.arange(max_len)[None, :], (self.length - 1)[:, None])
        return self.first[:, None] + k

    @cached_property
    def padded_t(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(max_len, n_runs) indices, and where the real steps sit in it (flat) and in the log."""
        pt = np.ascontiguousarray(self.padded.T)
        valid = np.arange(pt.shape[0])[:, None] < self.length[None, :]
        return pt, np.flatnonzero(valid.ravel()), pt[valid]

    def cumsum(self, x: np.ndarray) -> np.ndarray:
        """Cumulative sum restarting at each run."""
        c = np.cumsum(x)
        return c - (c[self.first] - x[self.first])[self.run_of]

    def before(self, after: np.ndarray, start: np.ndarray) -> np.ndarray:
        """Value before each step given values after each step and each run's start value."""
        b = np.empty_like(after)
        b[1:] = after[:-1]
        b[self.first] = start
        return b


def per_step(
    u_mm: np.ndarray,
    v_mm_s: np.ndarray,
    effects: Sequence[PlantEffect],
    x_mm: np.ndarray | None = None,
    travel_mm: np.ndarray | None = None,
) -> np.ndarray:
    """The per-step effects among `effects` applied to `u`, in the plant's canonical order.

    `x_mm` is the commanded position before each step, `travel_mm` the session's travel
    before it (the effects that use them say so); both default to 0."""
    steps = at_stage(effects, Stage.STEP)
    inp = StepInputs(np.asarray(v_mm_s), x_mm, travel_mm)
    return step_effects(np.asarray(u_mm, dtype=float), inp, steps)


def step_effects(det: Any, inp: StepInputs, steps: Sequence[PlantEffect]) -> Any:
    """`per_step` on effects already selected and ordered (`at_stage(..., Stage.STEP)`), for
    arrays or plain floats alike (the simulator's one-candidate path: the same arithmetic
    without numpy's per-array cost)."""
    s: Any = (math.copysign(1.0, det) if det else 0.0) if isinstance(det, float) else np.sign(det)
    for e in steps:
        det = e.apply(det, s, inp)
    return det


def play_operator(
    x_after: np.ndarray, z0: np.ndarray, gap_mm: float, layout: RunLayout
) -> np.ndarray:
    """Backlash output after each step: z follows x with a dead band of width `gap_mm`.

    `z0` holds each run's initial output, shape (n_runs,) or (K, n_runs) for K initial states
    at once (the result then has shape (K, n_steps))."""
    h = 0.5 * gap_mm
    z0 = np.asarray(z0, dtype=float)
    multi = z0.ndim == 2
    z0m = z0 if multi else z0[None, :]
    n_k = z0m.shape[0]
    n_runs = layout.n_runs
    max_len = int(layout.length.max()) if n_runs else 0
    out = np.empty((n_k, x_after.size))
    # a numpy column step costs ~5 µs, a Python scalar step ~0.2 µs: pick the cheaper loop
    if max_len * 5e-6 < n_k * layout.n_steps * 2e-7:
        pt, flat, steps = layout.padded_t
        xp = x_after[pt]
        lo, hi = xp - h, xp + h
        z = z0m.copy()
        zp = np.empty((max_len, n_k, n_runs))
        for k in range(max_len):
            np.maximum(z, lo[k], out=z)
            np.minimum(z, hi[k], out=z)
            zp[k] = z
        out[:, steps] = zp.transpose(1, 0, 2).reshape(n_k, -1)[:, flat]
        return out if multi else out[0]
    xs = x_after.tolist()
    for j in range(n_k):
        res = [0.0] * len(xs)
        for r in range(n_runs):
            zz = float(z0m[j, r])
            i0 = int(layout.first[r])
            for i in range(i0, i0 + int(layout.length[r])):
                x = xs[i]
                if zz < x - h:
                    zz = x - h
                elif zz > x + h:
                    zz = x + h
                res[i] = zz
        out[j] = res
    return out if multi else out[0]


def first_direction(u_mm: np.ndarray, layout: RunLayout) -> np.ndarray:
    """Sign of each run's first non-zero step (+1 for a run with none)."""
    key = ("first_direction", id(u_mm))
    hit = layout.memo.get(key)
    if hit is not None and hit[0] is u_mm:
        return hit[1]
    nz = u_mm != 0
    idx = np.where(nz, np.arange(u_mm.size), np.iinfo(np.int64).max)
    first_nz = np.minimum.reduceat(idx, layout.first) if layout.n_runs else idx[:0]
    sign = np.ones(layout.n_runs)
    ok = first_nz < u_mm.size
    sign[ok] = np.sign(u_mm[first_nz[ok]])
    layout.memo[key] = (u_mm, sign)
    return sign


@dataclass(frozen=True)
class Chains:
    """Runs joined where a run continues the previous one's state (`carried`)."""

    layout: RunLayout  # over steps, one "run" per chain
    start_run: np.ndarray  # per chain: its first run

    @classmethod
    def of(cls, layout: RunLayout, carried: np.ndarray | None) -> Chains:
        key = ("chains", None if carried is None else np.asarray(carried, bool).tobytes())
        hit = layout.memo.get(key)
        if hit is not None:
            return hit
        if carried is None or not np.any(np.asarray(carried)[1:]):
            out = cls(layout, np.arange(layout.n_runs))
        else:
            new = ~np.asarray(carried, dtype=bool)
            new[0] = True
            chain_of_run = np.cumsum(new) - 1
            out = cls(RunLayout.from_runs(chain_of_run[layout.run_of]), np.flatnonzero(new))
        layout.memo[key] = out
        return out


def prev_moving(moving: np.ndarray, layout: RunLayout) -> np.ndarray:
    """Index of the previous moving step of the same run (-1 if none)."""
    idx = np.maximum.accumulate(np.where(moving, np.arange(moving.size), -1))
    prev = np.empty_like(idx)
    prev[1:] = idx[:-1]
    if prev.size:
        prev[0] = -1
    prev[prev < layout.first[layout.run_of]] = -1
    return prev


def session_travel(u_mm: np.ndarray) -> np.ndarray:
    """Distance travelled (mm) in the session before each step: Σ|u| of the steps before it."""
    a = np.abs(np.asarray(u_mm, dtype=float))
    return np.cumsum(a) - a


def deterministic_responses(
    u_mm: np.ndarray,
    v_mm_s: np.ndarray,
    start_mm: np.ndarray,
    effects: Sequence[PlantEffect],
    layout: RunLayout,
    carried: np.ndarray | None = None,
    play_lost: Sequence[float] = (0.0,),
) -> list[np.ndarray]:
    """`det` per step for whole runs, for each initial play state in `play_lost`.

    `start_mm` holds each run's start position (commanded = actual at the start); a run with
    `carried[r]` continues run r−1 (its start is not used). `play_lost` is the fraction of the
    gap a chain's first move loses (0: engaged in its first direction, the simulators'
    convention after a reset). Noise effects (ar1, spread) are ignored here."""
    u = np.asarray(u_mm, dtype=float)
    ch = Chains.of(layout, carried)
    cl = ch.layout
    cstart = np.asarray(start_mm, dtype=float)[ch.start_run]
    steps = at_stage(effects, Stage.STEP)
    grid = in_slot(effects, Stage.GRID)
    need_x = grid is not None or any(e.uses_position for e in steps)
    x_after = cstart[cl.run_of] + cl.cumsum(u) if need_x else None
    x_before = cl.before(x_after, cstart) if x_after is not None else None
    u_in = u
    if grid is not None:  # the drive moves between grid points of the commanded position
        assert x_after is not None and x_before is not None
        u_in = grid.grid_mm(x_after) - grid.grid_mm(x_before)
    travel = session_travel(u) if any(e.uses_travel for e in steps) else None
    det = per_step(u_in, np.asarray(v_mm_s, dtype=float), steps, x_before, travel)
    moving = u != 0
    play = in_slot(effects, Stage.PLAY)
    periodic = in_slot(effects, Stage.MAP)
    carry = in_slot(effects, Stage.CARRY)
    if play is None and periodic is None and carry is None:
        return [np.where(moving, det, 0.0)] * len(play_lost)
    y_after = cstart[cl.run_of] + cl.cumsum(det)
    y0 = cstart
    prev = prev_moving(moving, cl) if carry is not None else None

    def finish(z_after: np.ndarray, z_before: np.ndarray, mov: np.ndarray = moving) -> np.ndarray:
        d = z_after - z_before if periodic is None else periodic.moved_mm(z_after, z_before)
        return np.where(mov, d, 0.0)

    def carried_over(d: np.ndarray) -> np.ndarray:
        if carry is None:
            return d
        assert prev is not None
        return np.where(
            moving, carry.landed_mm(d, carry.pending_mm(np.where(prev >= 0, d[prev], 0.0))), 0.0
        )

    if play is None or not play.active:
        d = carried_over(finish(y_after, cl.before(y_after, y0)))
        return [d] * len(play_lost)
    gap = play.gap_mm
    h = 0.5 * gap
    s = first_direction(u, cl)
    lost = np.asarray(play_lost, dtype=float)
    z_init = y0[None, :] - s[None, :] * h * (1.0 - 2.0 * lost[:, None])
    z_after = play_operator(y_after, z_init[0], gap, cl)
    z_before = cl.before(z_after, z_init[0])
    m0 = finish(z_after, z_before)
    outs = [carried_over(m0)]
    if lost.size == 1:
        return outs
    # the other initial states differ only until the play first engages: walk each chain's
    # first steps until every state has met state 0's output, and redo only those steps
    pt, _, _ = cl.padded_t
    valid = np.arange(pt.shape[0])[:, None] < cl.length[None, :]
    z = z_init[1:].copy()  # (K−1, n_chains), all states walked at once
    rows = []
    for j in range(pt.shape[0]):
        x = y_after[pt[j]]
        np.maximum(z, x - h, out=z)
        np.minimum(z, x + h, out=z)
        rows.append(z.copy())
        if np.all((z == z_after[pt[j]]) | ~valid[j]):
            break
    n_rows = len(rows)
    za = np.stack(rows, axis=1)  # (K−1, n_rows, n_chains)
    zb = np.concatenate([z_init[1:, None, :], za[:, :-1]], axis=1)
    ok = valid[:n_rows]
    idx = pt[:n_rows][ok]
    for k in range(lost.size - 1):
        mk = m0.copy()
        mk[idx] = finish(za[k][ok], zb[k][ok], moving[idx])
        outs.append(carried_over(mk))
    return outs


def deterministic_response(
    u_mm: np.ndarray,
    v_mm_s: np.ndarray,
    start_mm: np.ndarray,
    effects: Sequence[PlantEffect],
    layout: RunLayout,
    carried: np.ndarray | None = None,
) -> np.ndarray:
    """`det` per step for whole runs: the step grid, per-step effects, then backlash, then
    periodic, then carry-over (see `deterministic_responses`)."""
    return deterministic_responses(u_mm, v_mm_s, start_mm, effects, layout, carried)[0]
