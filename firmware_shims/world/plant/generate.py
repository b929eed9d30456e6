"""Synthetic step logs: realistic motion through a known plant, for tests and benchmarks.

Step sizes and speeds are drawn independently (so that step saturation and velocity lag are
separable, as they must be on a well-designed calibration log), runs mostly advance with
occasional retractions (so that backlash shows), and start at random places along the stroke
(so that a periodic lead error is sampled at all phases).

Either axis: the profile and the plant are in the axis's machine unit (`ROTATION_MOTION`: a
catheter's twist in degrees, over four turns, so a cyclic error per pulley revolution is seen
at every phase), and `axis` names the rows' axis in the log.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware_shims.world.plant import Chains, PlantSpec, RunLayout, simulate_runs
from protocol.steplog import axis_fields


@dataclass(frozen=True)
class MotionProfile:
    step_mm: tuple[float, float] = (0.5, 8.0)  # |u| uniform in this range
    speed_mm_s: tuple[float, float] = (2.0, 50.0)  # |v| uniform in this range, independent
    reversal_prob: float = 0.15  # chance that a step retracts (changes direction)
    stroke_mm: tuple[float, float] = (0.0, 120.0)  # the active stroke (carriage stays inside)
    overhead_s: float = 0.02  # per-step ack/processing time


#: the rotation's motion in degrees: 2–30° twists at 20–200 °/s over ±2 turns
ROTATION_MOTION = MotionProfile(
    step_mm=(2.0, 30.0), speed_mm_s=(20.0, 200.0), stroke_mm=(-720.0, 720.0)
)


def generate_motion(
    n_runs: int,
    steps_per_run: int,
    rng: np.random.Generator,
    motion: MotionProfile = MotionProfile(),
) -> dict[str, np.ndarray]:
    """Commanded steps `u`, speeds `v` and start positions for `n_runs` runs."""
    lo, hi = motion.stroke_mm
    margin = 0.1 * (hi - lo)
    start = rng.uniform(lo + margin, hi - margin, n_runs)
    size = rng.uniform(*motion.step_mm, (n_runs, steps_per_run))
    speed = rng.uniform(*motion.speed_mm_s, (n_runs, steps_per_run))
    flip = rng.random((n_runs, steps_per_run)) < motion.reversal_prob
    direction = np.where(rng.random(n_runs) < 0.8, 1.0, -1.0)
    x = start.copy()
    u = np.empty((n_runs, steps_per_run))
    for k in range(steps_per_run):
        direction = np.where(flip[:, k], -direction, direction)
        nxt = x + direction * size[:, k]
        out = (nxt > hi - 1.0) | (nxt < lo + 1.0)
        direction = np.where(out, -direction, direction)
        u[:, k] = direction * size[:, k]
        x = x + u[:, k]
    v = np.sign(u) * speed
    return {
        "u_mm": u.ravel(),
        "v_mm_s": v.ravel(),
        "start_mm": start,
        "run": np.repeat(np.arange(n_runs), steps_per_run),
        "step": np.tile(np.arange(steps_per_run), n_runs),
    }


def generate_steplog(
    spec: PlantSpec,
    n_runs: int,
    steps_per_run: int,
    seed: int,
    motion: MotionProfile = MotionProfile(),
    consecutive: bool = False,
    axis: str | None = None,
) -> dict[str, np.ndarray]:
    """Columns of a step log (for `protocol.steplog.write_steplog`) recorded on plant `spec`
    (`axis`: rows of that axis, with the axis columns; None: the nine required columns, which
    read as translation).

    `consecutive`: each run starts where the previous one stopped, with the plant's state
    carried over (as loopback records runs: one drive, never reset); otherwise every run
    starts from rest at a random place (the drive reset before it)."""
    rng = np.random.default_rng(seed)
    if consecutive:
        m = generate_motion(1, n_runs * steps_per_run, rng, motion)
        m["run"] = np.repeat(np.arange(n_runs), steps_per_run)
        m["step"] = np.tile(np.arange(steps_per_run), n_runs)
    else:
        m = generate_motion(n_runs, steps_per_run, rng, motion)
    layout = RunLayout.from_runs(m["run"])
    carried = np.arange(n_runs) > 0 if consecutive else None
    chain = Chains.of(layout, carried).layout
    start0 = m["start_mm"]
    d = simulate_runs(
        spec, m["u_mm"], m["v_mm_s"], np.resize(start0, n_runs), layout, rng, carried
    )  # a carried run's start is not used
    slave_after = start0[chain.run_of] + chain.cumsum(d)
    master_all = start0[chain.run_of] + chain.cumsum(m["u_mm"])
    start = slave_after[layout.first] - d[layout.first]
    slave_before = layout.before(slave_after, start)
    master = master_all
    dt = np.abs(m["u_mm"]) / np.maximum(np.abs(m["v_mm_s"]), 1e-9) + motion.overhead_s
    t_after = layout.cumsum(dt)
    tagged = {} if axis is None else {k: np.full(d.size, v) for k, v in axis_fields(axis).items()}
    return {
        "run": m["run"],
        "step": m["step"],
        "t_s": t_after - dt,
        "master_mm": master,
        "cmd_mm": m["u_mm"],
        "master_v_mm_s": m["v_mm_s"],
        "sent_mm": m["u_mm"],
        "slave_before_mm": slave_before,
        "slave_after_mm": slave_after,
        **tagged,
    }
