"""Recording training data from a (simulated) robot, as the paper did (section 4.1): strokes
of 120 mm from a fixed start, in uniform steps of 1–5 mm, until there are `per_value_n`
sequences for each step value (1500 each, 7500 in all, ~188 runs — the paper's numbers fall
out of its 120 mm stroke). The master's speed is drawn per run (the paper does not give it;
the evaluation moves at 5–16 mm/s, so the data covers 4–30 mm/s). Steps go through the slave's
own executor with no compensation (tools/evaluation/inprocess.py).

Design "paper" is only that. Its windows always hold three equal steps, so a model trained on
it has never seen a short step after long ones (the end of a stroke, an operator's varying
increments, a feedback-trimmed command) and mispredicts exactly there. Design "mixed" (the
default) keeps the data size and spends half of it on the paper's uniform runs and half on
varying runs: each step's size drawn from 1–5 mm and its speed from 4–30 mm/s.
"""

from __future__ import annotations

import math
import os

import numpy as np
from tqdm import tqdm

from firmware_shims.plant import PlantSpec
from protocol.steplog import write_steplog
from slave_daemon.compensation import IdentityCompensator
from tools.evaluation.inprocess import Stroke, run_strokes, traces_to_steplog

STROKE_START_MM = 15.0
STROKE_MM = 120.0
STEP_VALUES_MM = (1.0, 2.0, 3.0, 4.0, 5.0)
SPEED_RANGE_MM_S = (4.0, 30.0)


def paper_strokes(per_value_n: int = 1500, seed: int = 0,
                  step_values_mm: tuple[float, ...] = STEP_VALUES_MM) -> list[Stroke]:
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


DESIGNS = ("mixed", "paper")


def design_strokes(design: str, per_value_n: int, seed: int) -> list[Stroke]:
    if design == "paper":
        return paper_strokes(per_value_n, seed)
    if design == "mixed":
        half = per_value_n // 2
        return (paper_strokes(half, seed)
                + varying_strokes((per_value_n - half) * len(STEP_VALUES_MM), seed + 1))
    raise ValueError(f"unknown data design {design!r}; known: {DESIGNS}")


def record(plant: PlantSpec, path: str | os.PathLike[str], *, per_value_n: int = 1500,
           seed: int = 0, design: str = "mixed", progress: bool = True) -> int:
    """Record `design` on `plant` into step log `path` (per_value_n × 5 steps); returns the
    number of rows."""
    strokes = design_strokes(design, per_value_n, seed)
    with tqdm(total=len(strokes), desc="record", unit="run", disable=not progress,
              leave=False) as bar:
        traces = run_strokes(plant, IdentityCompensator, strokes, seed=seed * 100_003,
                             progress=bar.update)
    cols = traces_to_steplog(traces)
    write_steplog(path, cols)
    return len(cols["run"])
