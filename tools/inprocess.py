"""Strokes through the slave's own code path, in one process: `StepExecutor` with the
compensator under test and a `SimDrive` on the plant, on a simulated clock running far faster
than real time. The same path records training data (`rcs train --record`, compensation
`none`), runs the bulk of the evaluation (`rcs evaluate`) and the calibration's noise floor;
only the network and the master daemon are left out.

Either axis: `axis=Axis.ROTATION` runs the strokes on the plant's rotation section, in degrees
(a `Stroke`'s and a `RunTrace`'s `_mm` fields then hold degrees: the axis's machine unit, as
in the step log), and the step log's rows say so.
"""

from __future__ import annotations

import asyncio
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.sim import ROTATION_ACCEL_DEG_S2, SimDrive
from firmware_shims.world.plant import PlantSpec
from protocol.messages import AckStatus, Axis, Step, StepAck, StepMode
from protocol.steplog import REQUIRED_COLUMNS, axis_fields, write_steplog
from slave_daemon.compensation import Compensator
from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor

#: wide soft limits: the evaluation measures tracking, not the limit checks (a compensated
#: drive command may run ahead of a lagging carriage, past the 135 mm soft limit)
EVAL_LIMITS = AxisLimits(
    min_mu=-1000.0, max_mu=1000.0, max_step_mu=50.0, min_speed_mu_s=0.5, max_speed_mu_s=500.0
)
#: the rotation's: unbounded turns (it has no stroke), steps and speeds of a catheter's twist
ROTATION_EVAL_LIMITS = AxisLimits(
    min_mu=-1e5, max_mu=1e5, max_step_mu=180.0, min_speed_mu_s=0.5, max_speed_mu_s=3600.0
)
TIME_SCALE = 1e6


def axis_name(axis: Axis) -> str:
    """The step log's and the plant file's name of an axis."""
    return axis.name.lower()


@dataclass(frozen=True)
class Stroke:
    """One run: the carriage starts at `start_mm`; the master commands `steps_mm` at
    `v_mm_s` (per step, signed like the step)."""

    start_mm: float
    steps_mm: Sequence[float]
    v_mm_s: Sequence[float]
    mode: StepMode = StepMode.UNIFORM


@dataclass
class RunTrace:
    cmd_mm: np.ndarray
    v_mm_s: np.ndarray
    sent_mm: np.ndarray
    before_mm: np.ndarray
    after_mm: np.ndarray
    target_mm: np.ndarray  # the master's commanded position after each step
    t_s: np.ndarray  # step start, simulated seconds from the run's start
    start_mm: float

    @property
    def step_error_mm(self) -> np.ndarray:
        """Per-step final error: what the slave moved minus what the master commanded."""
        return (self.after_mm - self.before_mm) - self.cmd_mm

    @property
    def position_error_mm(self) -> np.ndarray:
        """Slave minus master position after each step (accumulates without feedback)."""
        return self.after_mm - self.target_mm


class TraceRecorder:
    """A run's steps as they execute (step `i` of `n`), then its `RunTrace`."""

    def __init__(self, n: int) -> None:
        self._rec = {k: np.zeros(n) for k in ("cmd", "v", "sent", "before", "after", "target", "t")}

    def step(
        self,
        i: int,
        *,
        cmd_mm: float,
        v_mm_s: float,
        sent_mm: float,
        before_mm: float,
        after_mm: float,
        target_mm: float,
        t_s: float = 0.0,
    ) -> None:
        values = (cmd_mm, v_mm_s, sent_mm, before_mm, after_mm, target_mm, t_s)
        for column, value in zip(self._rec.values(), values, strict=True):
            column[i] = value

    def end(self, steps_n: int) -> None:
        """The run ended after `steps_n` steps (the rest were not executed)."""
        self._rec = {k: v[:steps_n] for k, v in self._rec.items()}

    def trace(self, start_mm: float) -> RunTrace:
        r = self._rec
        return RunTrace(
            r["cmd"], r["v"], r["sent"], r["before"], r["after"], r["target"], r["t"], start_mm
        )


async def run_stroke(
    plant: PlantSpec,
    compensator: Compensator,
    stroke: Stroke,
    seed: int,
    axis: Axis = Axis.TRANSLATION,
) -> RunTrace:
    clock = ScaledClock(TIME_SCALE)
    rotation = axis is Axis.ROTATION
    drive = SimDrive(
        axis,
        plant.axis(axis_name(axis)),
        clock=clock,
        seed=seed,
        start_mu=stroke.start_mm,
        accel_mu_s2=ROTATION_ACCEL_DEG_S2 if rotation else SimDrive.ACCEL_MU_S2,
    )
    compensator.reset()
    limits = ROTATION_EVAL_LIMITS if rotation else EVAL_LIMITS
    executor = StepExecutor({axis: AxisRunner(drive, limits, compensator)}, SimClamp(clock))
    await executor.start()
    rec = TraceRecorder(len(stroke.steps_mm))
    target = stroke.start_mm
    t0 = clock.now()
    try:
        for i, (cmd, v) in enumerate(zip(stroke.steps_mm, stroke.v_mm_s, strict=True)):
            target += cmd
            t_s = clock.now() - t0
            ack = await executor.execute_step(
                Step(
                    axis=axis,
                    mode=stroke.mode,
                    delta_mu=float(cmd),
                    target_mu=target,
                    master_v_mu_s=float(v),
                    master_mu=target,
                )
            )
            if ack.status is not AckStatus.DONE:
                raise RuntimeError(f"step {i} not done: {ack.reason.name} {ack.detail}")
            rec.step(i, **ack_values(ack, cmd, v, target), t_s=t_s)
    finally:
        await executor.close()
    return rec.trace(stroke.start_mm)


def ack_values(ack: StepAck, cmd_mm: float, v_mm_s: float, target_mm: float) -> dict[str, float]:
    """A step's row of a `TraceRecorder` from the slave's `StepAck`."""
    return {
        "cmd_mm": float(cmd_mm),
        "v_mm_s": float(v_mm_s),
        "sent_mm": ack.sent_delta_mu,
        "before_mm": ack.slave_before_mu,
        "after_mm": ack.slave_after_mu,
        "target_mm": target_mm,
    }


def run_strokes(
    plant: PlantSpec,
    make_compensator: Callable[[], Compensator],
    strokes: Sequence[Stroke],
    seed: int,
    progress: Callable[[int], None] | None = None,
    axis: Axis = Axis.TRANSLATION,
) -> list[RunTrace]:
    """Each stroke on a fresh drive (seed + index) with one compensator, reset per run."""

    async def main() -> list[RunTrace]:
        comp = make_compensator()
        out = []
        for i, stroke in enumerate(strokes):
            out.append(await run_stroke(plant, comp, stroke, seed + i, axis))
            if progress:
                progress(1)
        return out

    return asyncio.run(main())


#: the step-log column (protocol/steplog.py) each `RunTrace` field fills, beside run and step
TRACE_COLUMNS = {
    "t_s": "t_s",
    "master_mm": "target_mm",
    "cmd_mm": "cmd_mm",
    "master_v_mm_s": "v_mm_s",
    "sent_mm": "sent_mm",
    "slave_before_mm": "before_mm",
    "slave_after_mm": "after_mm",
    "target_mm": "target_mm",
}


def traces_to_steplog(
    traces: Sequence[RunTrace], axis: Axis = Axis.TRANSLATION
) -> dict[str, np.ndarray]:
    """Columns for `protocol.steplog.write_steplog`, one run per trace, each row of `axis`."""
    cols: dict[str, list[np.ndarray]] = {k: [] for k in (*REQUIRED_COLUMNS, "target_mm")}
    for r, tr in enumerate(traces):
        n = len(tr.cmd_mm)
        cols["run"].append(np.full(n, r))
        cols["step"].append(np.arange(n))
        for column, name in TRACE_COLUMNS.items():
            cols[column].append(getattr(tr, name))
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    n_rows = len(out["run"])
    for column, value in axis_fields(axis_name(axis)).items():
        out[column] = np.full(n_rows, value)
    return out


def write_traces(
    path: str | os.PathLike[str], traces: Sequence[RunTrace], axis: Axis = Axis.TRANSLATION
) -> int:
    """The traces as a step log at `path` (one run each, rows of `axis`); returns the number
    of rows."""
    cols = traces_to_steplog(traces, axis)
    write_steplog(path, cols)
    return len(cols["run"])


def uniform_stroke(start_mm: float, distance_mm: float, step_mm: float, v_mm_s: float) -> Stroke:
    n = math.ceil(abs(distance_mm) / step_mm - 1e-9)
    steps = [step_mm] * (n - 1) + [abs(distance_mm) - step_mm * (n - 1)]
    sign = 1.0 if distance_mm >= 0 else -1.0
    return Stroke(start_mm, [sign * s for s in steps], [sign * v_mm_s] * n)
