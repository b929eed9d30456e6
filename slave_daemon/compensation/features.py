"""The learned models' input: one definition, used by the training (tools/training) and by the
slave, so that the features a model was trained on are exactly the features it is given.

Per step i the row is the paper's three inputs (section 4.1):

    displacement_mm   the step's displacement (the master's command; in an uncompensated log
                      this is also what the drive was sent)
    master_v_mm_s     the master's velocity during the step (signed)
    velocity_ratio    the master/slave velocity ratio. Over one step both move for the same
                      time, so it is the displacement ratio u/d — of the *previous* step, the
                      last one whose slave velocity is known before this step is sent (the
                      current step's ratio would contain the answer). 1.0 at a run's start.

A window is the last `WINDOW_N` rows, oldest first; before a run's first steps it is padded
with `REST_ROW` (a step of nothing at rest), both in training and in the slave. Scaling is not
done here: it lives inside the exported model.
"""

from __future__ import annotations

import struct
from itertools import chain

import numpy as np

FEATURES = ("displacement_mm", "master_v_mm_s", "velocity_ratio")
FEATURE_VERSION = 1
WINDOW_N = 3
RATIO_CLIP = (0.0, 4.0)
REST_ROW = (0.0, 0.0, 1.0)
#: one window as the graph reads it: WINDOW_N rows of the features, float32, native order
_WINDOW_F32 = struct.Struct(f"={WINDOW_N * len(FEATURES)}f")
#: two such windows, one after the other (a batch of two candidates)
_WINDOWS2_F32 = struct.Struct(f"={2 * WINDOW_N * len(FEATURES)}f")


def velocity_ratio(u_mm: np.ndarray | float, d_mm: np.ndarray | float) -> np.ndarray:
    """Master/slave velocity ratio of executed steps, clipped (a slave that did not move would
    give infinity); 1.0 for a step that was not a move."""
    u = np.asarray(u_mm, dtype=float)
    d = np.asarray(d_mm, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(np.abs(d) > 1e-9, u / np.where(d == 0, 1.0, d), RATIO_CLIP[1])
    r = np.where(u == 0, 1.0, r)
    return np.clip(r, *RATIO_CLIP)


def _velocity_ratio_one(u_mm: float, d_mm: float) -> float:
    """`velocity_ratio` of one executed step, on floats (the slave's per-step path: numpy's
    scalar calls cost more, and evict what the next step's model run needs)."""
    if u_mm == 0:
        return 1.0
    r = u_mm / d_mm if abs(d_mm) > 1e-9 else RATIO_CLIP[1]
    return min(max(r, RATIO_CLIP[0]), RATIO_CLIP[1])


def step_rows(
    u_mm: np.ndarray, v_mm_s: np.ndarray, d_mm: np.ndarray, first: np.ndarray
) -> np.ndarray:
    """(n, 3) feature rows of consecutive steps; `first` marks each run's first step (no
    previous step: ratio 1.0)."""
    ratio = np.ones(len(u_mm))
    prev = velocity_ratio(u_mm[:-1], d_mm[:-1])
    ratio[1:] = prev
    ratio[np.asarray(first, dtype=bool)] = 1.0
    return np.stack([np.asarray(u_mm, float), np.asarray(v_mm_s, float), ratio], axis=1)


def windows(rows: np.ndarray, pos_in_run: np.ndarray) -> np.ndarray:
    """(n, WINDOW_N, 3) windows ending at each step, never crossing into the previous run."""
    n = rows.shape[0]
    out = np.empty((n, WINDOW_N, len(FEATURES)), dtype=np.float32)
    rest = np.asarray(REST_ROW, dtype=np.float32)
    for k in range(WINDOW_N):  # k = how many steps back
        lag = WINDOW_N - 1 - k
        idx = np.arange(n) - lag
        ok = np.asarray(pos_in_run) >= lag
        out[:, k, :] = rest
        out[ok, k, :] = rows[idx[ok]]
    return out


class FeatureWindow:
    """The slave's per-axis rolling window: the history rows plus the last step's ratio."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self._history = [REST_ROW] * (WINDOW_N - 1)
        self._flat = tuple(chain.from_iterable(self._history))
        self._ratio = 1.0

    def window(self, u_mm: float, v_mm_s: float) -> np.ndarray:
        """The (1, WINDOW_N, 3) window for a candidate step `u_mm` at `v_mm_s`."""
        rows = [*self._history, (u_mm, v_mm_s, self._ratio)]
        return np.asarray(rows, dtype=np.float32)[None, :, :]

    def fill(self, out: memoryview, u_mm: float, v_mm_s: float) -> None:
        """Write `window(u_mm, v_mm_s)` into `out`, the bytes of a model's bound float32 input
        (the per-step path: packed as numpy would cast it, without a numpy call)."""
        _WINDOW_F32.pack_into(out, 0, *self._flat, u_mm, v_mm_s, self._ratio)

    def fill_two(self, out: memoryview, u_a_mm: float, u_b_mm: float, v_mm_s: float) -> None:
        """`fill` of two candidates into a bound (2, WINDOW_N, 3) input: `windows([a, b], v)`."""
        r = self._ratio
        _WINDOWS2_F32.pack_into(
            out, 0, *self._flat, u_a_mm, v_mm_s, r, *self._flat, u_b_mm, v_mm_s, r
        )

    def windows(self, u_mm: np.ndarray, v_mm_s: float) -> np.ndarray:
        """(k, WINDOW_N, 3): the same history with k candidate steps (one batched inference)."""
        base = self.window(0.0, v_mm_s)
        out = np.repeat(base, len(u_mm), axis=0)
        out[:, -1, 0] = u_mm
        return out

    def push(self, u_mm: float, v_mm_s: float, d_mm: float) -> None:
        """A step was executed: `u_mm` sent, the slave moved `d_mm`."""
        self._history = [*self._history[1:], (u_mm, v_mm_s, self._ratio)]
        self._flat = tuple(chain.from_iterable(self._history))
        self._ratio = _velocity_ratio_one(float(u_mm), float(d_mm))
