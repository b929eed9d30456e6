"""The noise floor: the best any compensator acting before the move can do on a robot.

A compensator that knows the deterministic physics exactly still meets each step's noise
(the innovation, which nothing before the step can know) and the drive's step grid (the target
and the read-back are whole steps of `step_mm`, 0.006 mm on the loopback's AZD-KD). The floor
of a set of strokes is what the inversion of the true plant leaves on the *noise-only* robot
(the same noise model, no deterministic effect): per-step max and median, end-of-stroke max.
Accuracy figures are printed beside it, and an oracle is only a yardstick once it is shown to
reach it.

`simulate_session` is the lean loop both use: one drive (a `PlantSimulator`, the drive's step
grid on the command and the read-back) carrying its state from stroke to stroke, the
compensator under test reset at each stroke as at a new master session; no executor, no
clock, no daemon (fast enough to score every combination of effects in a test).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from firmware_shims.world.plant import NOISE_EFFECTS, PlantSpec
from protocol.messages import Axis
from slave_daemon.compensation import Compensator, StepContext
from tools.inprocess import EVAL_LIMITS, RunTrace, Stroke, TraceRecorder

#: how many noise draws an expected floor is the median of
FLOOR_DRAWS_N = 16


def _grid(x: float, step_mm: float) -> float:
    return x if step_mm <= 0 else step_mm * round(x / step_mm)


def simulate_session(
    plant: PlantSpec,
    compensator: Compensator,
    strokes: Sequence[Stroke],
    seed: int,
    *,
    step_mm: float = 0.0,
    simulator: Any = None,
) -> list[RunTrace]:
    """The strokes one after another on one drive: the first starts at its `start_mm`, each
    next one where the carriage is (its own start is not used; give strokes that chain, e.g.
    alternately forward and back). `simulator` replaces `plant.simulator(seed)` (a world with
    physics beyond the plant file)."""
    sim = simulator if simulator is not None else plant.simulator(seed)
    start = float(strokes[0].start_mm) if strokes else 0.0
    sim.reset(start)
    command = start  # the executor's idea of the drive's command (not on the grid)
    drive_steps = _grid(start, step_mm)  # the drive's own command, on the grid
    read = _grid(sim.position_mm, step_mm)
    out = []
    for st in strokes:
        compensator.reset()
        rec = TraceRecorder(len(st.steps_mm))
        target = base = read
        for i, (cmd, v) in enumerate(zip(st.steps_mm, st.v_mm_s, strict=True)):
            target += cmd
            ctx = StepContext(Axis.TRANSLATION, float(cmd), target, float(v), read, command)
            sent = compensator.compensate(ctx)
            goal = _grid(command + sent, step_mm)
            u = goal - drive_steps
            speed = max(abs(float(v)), EVAL_LIMITS.min_speed_mu_s)
            sim.step(u, math.copysign(speed, u) if u else 0.0)
            drive_steps, command = goal, command + sent
            after = _grid(sim.position_mm, step_mm)
            compensator.observe(ctx, sent, after - read)
            rec.step(
                i,
                cmd_mm=cmd,
                v_mm_s=v,
                sent_mm=sent,
                before_mm=read,
                after_mm=after,
                target_mm=target,
            )
            read = after
        out.append(rec.trace(base))
    return out


def oracle(plant: PlantSpec, *, feedback: bool = True, max_correction_mm: float = 1.0) -> Any:
    """The inversion of `plant` (the slave's `model` compensator)."""
    from slave_daemon.compensation.compensators import PhysicsPredictor, PredictiveCompensator

    return PredictiveCompensator(
        PhysicsPredictor(plant),
        rule="inverse",
        feedback=feedback,
        max_correction_mm=max_correction_mm,
    )


def noise_only(plant: PlantSpec) -> PlantSpec:
    """The robot's noise and its drive's step grid without its physics: the same σ, tails,
    correlation and spread, the `quantisation` of the commanded position if it has one, and a
    simulated world's random kinds (missed steps)."""
    keep = (*NOISE_EFFECTS, "quantisation")
    world: list[dict[str, Any]] = []
    if plant.world:  # a simulated robot's random world-only kinds are noise too
        from firmware_shims.world.reality import noise_only as world_noise

        world = world_noise(plant.world)
    effects = [e for e in plant.effects if e.name in keep]
    return plant.model_copy(update={"effects": effects, "world": world})


def maxima(traces: Sequence[RunTrace]) -> dict[str, float]:
    step = np.concatenate([np.abs(t.step_error_mm) for t in traces])
    end = np.array([abs(t.position_error_mm[-1]) for t in traces])
    return {
        "step_max_mm": float(step.max()),
        "step_median_mm": float(np.median(step)),
        "end_max_mm": float(end.max()),
    }


def noise_floor(
    plant: PlantSpec,
    strokes: Sequence[Stroke],
    *,
    step_mm: float = 0.0,
    feedback: bool = True,
    seed: int = 0,
    draws_n: int = FLOOR_DRAWS_N,
    max_correction_mm: float = 1.0,
) -> dict[str, float]:
    """The floor of `strokes` on `plant`'s noise and a drive grid of `step_mm`: each figure
    the median over `draws_n` noise draws (seeds `seed`, `seed + 1`, …; with `draws_n = 1` the
    draw of `seed` itself, paired with a session on that seed)."""
    quiet = noise_only(plant)
    comp = oracle(quiet, feedback=feedback, max_correction_mm=max_correction_mm)
    runs = [
        maxima(simulate_session(quiet, comp, strokes, seed + k, step_mm=step_mm))
        for k in range(draws_n)
    ]
    out = {k: float(np.median([r[k] for r in runs])) for k in runs[0]}
    out.update(step_mm=step_mm, draws_n=draws_n)
    return out


def ratio_to_floor(m: dict[str, float], floor: dict[str, float]) -> dict[str, float]:
    """Per-step and end-of-stroke max ÷ the floor's."""

    def r(a: float, b: float) -> float:
        return a / b if b > 0 else math.inf

    return {
        "step_max": r(m["step_max_mm"], floor["step_max_mm"]),
        "end_max": r(m["end_max_mm"], floor["end_max_mm"]),
    }


def floor_text(m: dict[str, float], floor: dict[str, float]) -> str:
    """'0.031 / 0.014 mm (1.05× / 1.00× the floor)': one accuracy figure beside the floor."""
    r = ratio_to_floor(m, floor)
    return (
        f"{m['step_max_mm']:.4f} / {m['end_max_mm']:.4f} mm "
        f"({r['step_max']:.2f}× / {r['end_max']:.2f}× the floor)"
    )
