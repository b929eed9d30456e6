"""Recording training data from a (simulated) robot, as the paper did (section 4.1): strokes
of 120 mm from a fixed start, in uniform steps of 1–5 mm, until there are `per_value_n`
sequences for each step value (1500 each, 7500 in all, ~188 runs — the paper's numbers fall
out of its 120 mm stroke). The master's speed is drawn per run (the paper does not give it;
the evaluation moves at 5–16 mm/s, so the data covers 4–30 mm/s). Steps go through the slave's
own executor with no compensation (tools/inprocess.py).

Design "paper" is only that. Its windows always hold three equal steps, so a model trained on
it has never seen a short step after long ones (the end of a stroke, an operator's varying
increments, a feedback-trimmed command) and mispredicts exactly there. Design "mixed" (the
default) keeps the data size and spends half of it on the paper's uniform runs and half on
varying runs: each step's size drawn from 1–5 mm and its speed from 4–30 mm/s.

Both are forward strokes of 1–5 mm, so a model trained on them sends a retraction (negative
step and velocity, the operator pulling the tool back) or a step above 5 mm uncompensated
(outside its domain). Design "wide" (8 × per_value_n steps, 12,000 by default) keeps the
forward 1–5 mm core of "mixed" (3,750 uniform + 2,250 varying steps) and adds:

* retractions from the far end: the paper's uniform 1–5 mm runs mirrored, starting at
  135 mm (STROKE_START_MM + STROKE_MM) and stepping back (1,500 steps);
* wide varying runs in both directions (4,500 steps): steps of 1–11 mm (the master's 10 mm
  largest step plus the 1 mm a compensated step may add; a tenth of them exactly the 10 mm
  the master's limit clips to, and a third repeat the previous step, so there are runs of
  equal steps too), speeds of 1–30 mm/s (the master's 16 mm/s limit and beyond; slow hands
  too), half of the runs starting at the far end going back, and an occasional reversal
  within a run (an operator's correction), staying within the 15–135 mm stroke.
"""

from __future__ import annotations

import math
import os

import numpy as np
from tqdm import tqdm

from firmware_shims.world.plant import PlantSpec
from slave_daemon.compensation import IdentityCompensator
from tools.inprocess import Stroke, run_strokes, write_traces

STROKE_START_MM = 15.0
STROKE_MM = 120.0
STEP_VALUES_MM = (1.0, 2.0, 3.0, 4.0, 5.0)
SPEED_RANGE_MM_S = (4.0, 30.0)


def paper_strokes(
    per_value_n: int = 1500, seed: int = 0, step_values_mm: tuple[float, ...] = STEP_VALUES_MM
) -> list[Stroke]:
    rng = np.random.default_rng(seed)
    strokes = []
    for s in step_values_mm:
        per_run = round(STROKE_MM / s)
        left = per_value_n
        for _ in range(math.ceil(per_value_n / per_run)):
            n = min(per_run, left)
            left -= n
            v = float(rng.uniform(*SPEED_RANGE_MM_S))
            strokes.append(Stroke(STROKE_START_MM, [s] * n, [v] * n))
    return strokes


def varying_strokes(steps_n: int, seed: int) -> list[Stroke]:
    """Strokes of 120 mm in steps drawn from 1–5 mm at speeds drawn from 4–30 mm/s."""
    rng = np.random.default_rng(seed)
    lo, hi = STEP_VALUES_MM[0], STEP_VALUES_MM[-1]
    strokes, left = [], steps_n
    while left > 0:
        steps: list[float] = []
        while sum(steps) < STROKE_MM - lo and len(steps) < left:
            steps.append(float(rng.uniform(lo, hi)))
        v = rng.uniform(*SPEED_RANGE_MM_S, len(steps)).tolist()
        strokes.append(Stroke(STROKE_START_MM, steps, v))
        left -= len(steps)
    return strokes


FAR_END_MM = STROKE_START_MM + STROKE_MM
WIDE_STEP_MM = (1.0, 11.0)
WIDE_MAX_CMD_MM = 10.0  # the master's largest step (a longer one is clipped to it)
WIDE_SPEED_MM_S = (1.0, 30.0)
WIDE_REPEAT_P = 1 / 3  # the next step repeats the previous one (size and speed)
WIDE_CAP_P = 0.1  # the step is exactly the master's largest
WIDE_REVERSE_P = 0.08  # the operator reverses direction within a run


def retraction_strokes(
    per_value_n: int, seed: int, step_values_mm: tuple[float, ...] = STEP_VALUES_MM
) -> list[Stroke]:
    """The paper's uniform runs mirrored: from the far end back, negative steps and speeds."""
    return [
        Stroke(FAR_END_MM, [-s for s in st.steps_mm], [-v for v in st.v_mm_s])
        for st in paper_strokes(per_value_n, seed, step_values_mm)
    ]


def wide_strokes(steps_n: int, seed: int) -> list[Stroke]:
    """Runs of varying signed steps (1–11 mm, 1–30 mm/s) in both directions, see the module
    docstring; about 120 mm of travel each, never leaving the 15–135 mm stroke."""
    rng = np.random.default_rng(seed)
    strokes, left, r = [], steps_n, 0
    while left > 0:
        back = r % 2 == 1
        r += 1
        start = FAR_END_MM if back else STROKE_START_MM
        sign = -1.0 if back else 1.0
        pos, travel = start, 0.0
        steps: list[float] = []
        speeds: list[float] = []
        while travel < STROKE_MM and len(steps) < left:
            if steps and rng.random() < WIDE_REPEAT_P:
                size, v = abs(steps[-1]), abs(speeds[-1])
            else:
                size = (
                    WIDE_MAX_CMD_MM
                    if rng.random() < WIDE_CAP_P
                    else float(rng.uniform(*WIDE_STEP_MM))
                )
                v = float(rng.uniform(*WIDE_SPEED_MM_S))
            if steps and rng.random() < WIDE_REVERSE_P:
                sign = -sign
            if not STROKE_START_MM <= pos + sign * size <= FAR_END_MM:
                sign = -sign  # the end of the stroke: turn back
            pos += sign * size
            travel += size
            steps.append(sign * size)
            speeds.append(sign * v)
        strokes.append(Stroke(start, steps, speeds))
        left -= len(steps)
    return strokes


DESIGNS = ("mixed", "paper", "wide")


def design_strokes(design: str, per_value_n: int, seed: int) -> list[Stroke]:
    if design == "paper":
        return paper_strokes(per_value_n, seed)
    if design == "mixed":
        half = per_value_n // 2
        return paper_strokes(half, seed) + varying_strokes(
            (per_value_n - half) * len(STEP_VALUES_MM), seed + 1
        )
    if design == "wide":
        half = per_value_n // 2
        return (
            paper_strokes(half, seed)
            + varying_strokes(round(1.5 * per_value_n), seed + 1)
            + retraction_strokes(per_value_n // 5, seed + 2)
            + wide_strokes(3 * per_value_n, seed + 3)
        )
    raise ValueError(f"unknown data design {design!r}; known: {DESIGNS}")


def record(
    plant: PlantSpec,
    path: str | os.PathLike[str],
    *,
    per_value_n: int = 1500,
    seed: int = 0,
    design: str = "mixed",
    progress: bool = True,
) -> int:
    """Record `design` on `plant` into step log `path` (per_value_n × 5 steps, × 8 for
    "wide"); returns the number of rows."""
    strokes = design_strokes(design, per_value_n, seed)
    with tqdm(
        total=len(strokes), desc="record", unit="run", disable=not progress, leave=False
    ) as bar:
        traces = run_strokes(
            plant, IdentityCompensator, strokes, seed=seed * 100_003, progress=bar.update
        )
    return write_traces(path, traces)
