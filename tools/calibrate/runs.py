"""Driving the slave as a scripted master: the excitation (recorded into a step log, compensation
off) and the validation (the paper's in-RCS experiment with whatever model is active).

Both go through the running slave — link, session, limits, compensator, drive — exactly as an
operator's steps do; only the master's segmenter is replaced by the script.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import structlog

from firmware_shims.world.profiles import VaryingProfile
from protocol.messages import AckStatus, ModelAction, StepMode
from protocol.steplog import COLUMNS, StepLogWriter
from tools.calibrate.design import (
    SEGMENT_STEPS,
    TAKE_UP_MM,
    Design,
    DesignedStep,
    Director,
    ProbeStep,
    SpeedPlan,
)
from tools.client import AdminLink, ClientError, ScriptedMaster, Target
from tools.evaluation.experiments import IN_RCS_V_MM_S
from tools.inprocess import RunTrace, Stroke, TraceRecorder, ack_values

log = structlog.get_logger("calibrate.runs")

#: what the design asked for, recorded beside each step
DESIGN_COLUMNS = ("block", "asked_mm", "asked_v_mm_s", "dwell_s")
VALIDATION_V_MM_S = 10.0  # positioning moves between validation runs
TAKE_UP_V_MM_S = 2.0
#: the last positioning move, in the run's own direction: the excitation's take-up, so that a
#: validation run starts as the recorded runs did
APPROACH_MM = TAKE_UP_MM
VALIDATION_MM = 120.0
END_CLEARANCE_MM = 1.0


@dataclass
class Recording:
    path: Path
    steps_n: int
    runs_n: int
    rejected_n: int
    interrupted: bool
    wall_s: float
    take_ups_n: int = 0  # the unrecorded take-up moves that began the runs
    #: what the speed probe found and how many steps were played slower for it
    speed: dict[str, object] = field(default_factory=dict)


class _Player:
    """The excitation's state while it plays: the session, where the slave is commanded, the
    run being recorded, the probe and the speed plan made from it."""

    def __init__(self, master: ScriptedMaster, design: Design, writer: StepLogWriter) -> None:
        self.master = master
        self.writer = writer
        self.director = Director(design.limits, master.position_mm)
        self.target_mm = master.commanded_mm
        self.run, self.run_t0, self.step_i = -1, time.monotonic(), 0
        self.probe: list[ProbeStep] = []
        self.plan: SpeedPlan | None = None
        self.slowed_n = self.take_ups_n = self.rejected_n = 0

    async def take_up(self) -> None:
        """The unrecorded move that begins a run, then the run's own label and clock."""
        m = self.master
        take_up = self.director.fit(TAKE_UP_MM, m.position_mm, m.commanded_mm)
        if take_up:
            self.target_mm += take_up
            took = await m.step(take_up, math.copysign(TAKE_UP_V_MM_S, take_up), self.target_mm)
            if took.status is AckStatus.DONE:
                self.take_ups_n += 1
            else:
                self.target_mm -= take_up
        self.run, self.run_t0, self.step_i = self.run + 1, time.monotonic(), 0

    def speed(self, asked: DesignedStep, delta_mm: float) -> float:
        """The design's speed, or slower on a drive the probe found capped."""
        if self.plan is None and asked.block != "probe":
            self.plan = SpeedPlan.from_probe(self.probe)
            if self.plan.capped:
                log.info(
                    "excitation_speed_capped",
                    cap_mm_s=round(self.plan.cap_mm_s, 2),
                    dwell_s=round(self.plan.dwell_s, 3),
                )
        if self.plan is None:
            return asked.v_mm_s
        v = self.plan.speed(delta_mm, asked.v_mm_s)
        self.slowed_n += v < asked.v_mm_s
        return v

    async def play(
        self, asked: DesignedStep, delta: float, time_scale: float
    ) -> dict[str, object] | None:
        """One designed step; its row, or None where the slave did not execute it."""
        m = self.master
        self.target_mm += delta
        t_s = (time.monotonic() - self.run_t0) * time_scale
        v = math.copysign(self.speed(asked, delta), delta)
        ack = await m.step(delta, v, self.target_mm, StepMode.VARYING)
        if ack.status is not AckStatus.DONE:
            self.rejected_n += 1
            self.target_mm -= delta  # not executed: the slave's command stays
            if ack.status is AckStatus.FAULT or self.rejected_n > 20:
                raise ClientError(f"step {ack.reason.name}: {ack.detail}")
            return None
        if asked.block == "probe":
            moved = ack.slave_after_mu - ack.slave_before_mu
            self.probe.append(ProbeStep(ack.sent_delta_mu, abs(v), moved, self.run))
        row = {
            "run": self.run,
            "step": self.step_i,
            "t_s": t_s,
            "master_mm": self.target_mm,
            "cmd_mm": delta,
            "master_v_mm_s": v,
            "sent_mm": ack.sent_delta_mu,
            "slave_before_mm": ack.slave_before_mu,
            "slave_after_mm": ack.slave_after_mu,
            "status": ack.status.name,
            "reason": ack.reason.name,
            "target_mm": self.target_mm,
            "move_ms": ack.move_ms,
            "total_ms": ack.total_ms,
            "force_n": ack.force_n,
            "block": asked.block,
            "asked_mm": asked.size_mm,
            "asked_v_mm_s": asked.v_mm_s,
            "dwell_s": asked.dwell_s,
        }
        self.step_i += 1
        return row


async def record_excitation(
    target: Target,
    design: Design,
    out: Path,
    *,
    time_scale: float = 1.0,
    progress: Callable[[int], None] | None = None,
) -> Recording:
    """Play the design; every executed step is a row of `out` (flushed as it is written, so an
    interruption keeps what was recorded). A run (one way along the stroke, or `SEGMENT_STEPS`
    of it) begins with an unrecorded take-up move; each stroke is a master session of its own.
    Ctrl-C (cancellation) halts the robot."""
    t0 = time.monotonic()
    interrupted = False
    writer = StepLogWriter(out, COLUMNS + DESIGN_COLUMNS)
    p: _Player | None = None
    try:
        p = _Player(await _excitation_session(target), design, writer)
        try:
            for i, asked in enumerate(design.steps):
                m = p.master
                delta, new_run = p.director.direction(asked, m.position_mm, m.commanded_mm)
                if new_run:
                    # every stroke a new master session: the slave's commanded position starts
                    # again where the carriage is, so an uncalibrated robot's drift from the
                    # command is one stroke's, never the whole excitation's
                    await m.__aexit__(None, None, None)
                    p.master = m = await _excitation_session(target)
                    p.target_mm = m.commanded_mm
                # never inside the probe: a take-up would take what a capped step left late
                segment = p.step_i >= SEGMENT_STEPS and asked.block != "probe"
                if new_run or i == 0 or segment:
                    await p.take_up()
                    delta = p.director.fit(asked.size_mm, m.position_mm, m.commanded_mm)
                if delta == 0.0:
                    continue
                row = await p.play(asked, delta, time_scale)
                if row is None:
                    continue
                writer.write(row)
                if progress:
                    progress(1)
                if asked.dwell_s:
                    await asyncio.sleep(asked.dwell_s / time_scale)
        except (asyncio.CancelledError, KeyboardInterrupt):
            interrupted = True
            await p.master.stop("rcs calibrate interrupted")
            raise
        finally:
            await p.master.__aexit__(None, None, None)
    finally:
        writer.close()
        runs = _runs_in(out)
        rec = Recording(
            out,
            writer.rows,
            runs,
            p.rejected_n if p else 0,
            interrupted,
            time.monotonic() - t0,
            p.take_ups_n if p else 0,
            (p.plan or SpeedPlan()).summary(p.slowed_n) if p else {},
        )
    return rec


#: how long the slave may take to see the previous excitation session's master leave
SESSION_GONE_S = 5.0


async def _compensation_off(target: Target) -> None:
    """The slave runs the next master session uncompensated (the admin's COMPENSATION_OFF);
    refused while the previous session's master is still connected, so asked again until the
    slave has seen it leave."""
    deadline = time.monotonic() + SESSION_GONE_S
    while True:
        async with AdminLink(target) as admin:
            ack = await admin.command(ModelAction.COMPENSATION_OFF)
        if ack.ok:
            return
        if time.monotonic() > deadline:
            raise ClientError(f"compensation off refused: {ack.detail}")
        await asyncio.sleep(0.05)


async def _excitation_session(target: Target) -> ScriptedMaster:
    """A master session for the excitation, uncompensated, refused in one line where the robot
    cannot move."""
    await _compensation_off(target)
    master = await ScriptedMaster(target).__aenter__()
    hello = master.hello
    assert hello is not None
    why = (
        "the tool clamp is open: close it before calibrating"
        if not hello.clamp_closed
        else "the slave has a latched fault: check the robot, `rcs reset`"
        if hello.fault
        else ""
    )
    if why:
        await master.__aexit__(None, None, None)
        raise ClientError(why)
    return master


def _runs_in(path: Path) -> int:
    from protocol.steplog import read_steplog

    try:
        cols = read_steplog(path)
    except Exception:
        return 0
    return int(np.unique(cols["run"]).size)


def validation_strokes(runs_n: int, seed: int, min_mm: float, max_mm: float) -> list[Stroke]:
    """The paper's in-RCS experiment (Figure 16): 120 mm in varying 3–5 mm steps at an
    operator's 5–16 mm/s (`rcs evaluate`'s in_rcs speeds); odd runs retract from the far end
    (both directions). A stroke keeps `END_CLEARANCE_MM` from each soft limit, so a model that
    runs a little ahead is measured, not refused: on the usual 120 mm between the limits it is
    118 mm long."""
    rng = np.random.default_rng(seed)
    distance = min(VALIDATION_MM, max_mm - min_mm - 2 * END_CLEARANCE_MM)
    if distance < 10.0:
        raise ValueError(f"soft limits [{min_mm}, {max_mm}] leave no room for the validation")
    out = []
    for i in range(runs_n):
        steps = VaryingProfile(distance, (3.0, 5.0), seed=seed + i).increments_mm
        v = float(rng.uniform(*IN_RCS_V_MM_S))
        if i % 2:
            out.append(
                Stroke(
                    max_mm - END_CLEARANCE_MM,
                    [-s for s in steps],
                    [-v] * len(steps),
                    StepMode.VARYING,
                )
            )
        else:
            out.append(Stroke(min_mm + END_CLEARANCE_MM, steps, [v] * len(steps), StepMode.VARYING))
    return out


def positioning_moves(distance_mm: float, max_step_mm: float) -> int:
    """How many steps bring the carriage `distance_mm` (nominal), with a margin of 1 mm for
    where the last run really ended."""
    return max(1, math.ceil((abs(distance_mm) + 1.0) / max_step_mm))


async def run_validation(
    target: Target, strokes: list[Stroke], progress: Callable[[int], None] | None = None
) -> list[RunTrace]:
    """Each stroke from its start (the carriage is brought there first, not recorded), with
    the master's position starting where the carriage is, as after an operator's clutch.

    The positioning takes a number of steps planned from the nominal path (where the last
    stroke was meant to end), never from how well the robot follows, so every validation of
    the same strokes makes the same number of moves: on twin simulated robots with one noise
    seed, two compensators meet the same noise, step for step. A run whose next step would
    take the slave's commanded position past a soft limit (a stroke that started off its start
    by more than the clearance) ends there: it is measured as far as it went, not refused."""
    traces = []
    nominal_mm: float | None = None  # where the previous stroke was meant to end
    for st in strokes:
        sign = 1.0 if st.steps_mm[0] > 0 else -1.0
        async with ScriptedMaster(target) as master:  # positioning: not part of the run
            hello = master.hello
            assert hello is not None
            goal = st.start_mm - sign * APPROACH_MM
            origin = master.position_mm if nominal_mm is None else nominal_mm
            moves_n = positioning_moves(goal - origin, hello.max_step_mm)
            await master.move_in(goal, moves_n, VALIDATION_V_MM_S, hello.max_step_mm)
            approach = st.start_mm - master.position_mm  # the last move, in the run's direction
            await master.step(approach, math.copysign(TAKE_UP_V_MM_S, approach), st.start_mm)
        nominal_mm = st.start_mm + float(np.sum(st.steps_mm))
        # a new master session, as an operator's stroke begins: the slave's window is fresh
        async with ScriptedMaster(target) as master:
            base = master.position_mm
            lo, hi = hello.translation_min_mm, hello.translation_max_mm
            rec = TraceRecorder(len(st.steps_mm))
            tgt, t0 = base, time.monotonic()
            for i, (cmd, v) in enumerate(zip(st.steps_mm, st.v_mm_s, strict=True)):
                if not lo <= tgt + cmd <= hi:
                    rec.end(i)
                    break
                tgt += cmd
                t_s = time.monotonic() - t0
                ack = await master.step(float(cmd), float(v), tgt, st.mode)
                if ack.status is not AckStatus.DONE:
                    raise ClientError(
                        f"validation step {i} {ack.status.name}: {ack.reason.name} {ack.detail}"
                    )
                rec.step(i, **ack_values(ack, cmd, v, tgt), t_s=t_s)
        traces.append(rec.trace(base))
        if progress:
            progress(1)
    return traces


def per_run(traces: list[RunTrace]) -> dict[str, list[float]]:
    """Per-run figures for the acceptance test: the run's worst step and its end error."""
    return {
        "step_max_mm": [float(np.max(np.abs(t.step_error_mm))) for t in traces],
        "end_mm": [float(abs(t.position_error_mm[-1])) for t in traces],
    }
