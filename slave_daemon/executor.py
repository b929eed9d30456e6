"""Executes steps: limits check, compensation, the absolute drive move, completion, measured
position, and the latched fault (cleared only by an explicit reset, as Klipper latches a
shutdown with its reason).

The executor is independent of the network: the server feeds it steps and sends its acks.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import structlog

from firmware_shims.clamp import ClampActuator, ClampFault
from firmware_shims.drive import Drive, DriveFault, FaultReason
from firmware_shims.position_sensor import DriveFeedback, PositionSensor
from protocol.messages import (
    AckReason,
    AckStatus,
    Axis,
    Clamp,
    ClampAck,
    Move,
    MoveAck,
    Step,
    StepAck,
)
from slave_daemon.compensation import Compensator, StepContext

log = structlog.get_logger("slave.executor")

#: returns (force_n, age_ms); (None, None) when no sensor or no reading yet
ForceReader = Callable[[], tuple[float | None, float | None]]


@dataclass(frozen=True, slots=True)
class AxisLimits:
    """Soft limits, machine units."""

    min_mu: float
    max_mu: float
    max_step_mu: float
    min_speed_mu_s: float
    max_speed_mu_s: float
    #: how far past a soft limit a step may be expected to end: the carriage's own position
    #: error band, so that a stroke planned to end exactly on the limit is not refused
    tolerance_mu: float = 0.5
    #: the largest |measured − commanded position| (the following error) before the slave
    #: halts and latches FOLLOWING_ERROR; checked on each step's predicted end and its measured
    #: one, the commanded position accumulated over the session from the slave's measured frame
    following_error_mu: float = math.inf
    #: what the limit grows by per unit of net commanded travel since that frame was taken: a
    #: transmission's ratio error (a belt's) drifts in proportion to the travel, and is no fault
    #: (docs/slave-hardware.md, "The rotation axis"); 0: the limit is fixed
    following_error_ratio: float = 0.0

    def within(self, position_mu: float) -> bool:
        """`position_mu` is inside the soft limits, with the tolerance."""
        return self.min_mu - self.tolerance_mu <= position_mu <= self.max_mu + self.tolerance_mu

    def following_error_limit_mu(self, travel_mu: float) -> float:
        """The following-error limit after `travel_mu` of net commanded travel."""
        travel = abs(travel_mu) if math.isfinite(travel_mu) else 0.0
        return self.following_error_mu + self.following_error_ratio * travel


def wire_reason(reason: FaultReason) -> AckReason:
    """The wire's reason for a drive fault (the drive layer names its own; the names match)."""
    return AckReason[reason.name]


MOTION_FAULT_HINTS = {
    AckReason.FOLLOWING_ERROR: "the carriage is not where it was commanded: check the "
    "compensation model (rcs model), the plant and the drive, move it by hand if needed "
    "(rcs jog), then rcs reset",
    AckReason.BEYOND_LIMIT: "the carriage is past a soft limit: check the drive and the "
    "compensation, jog it back inside (rcs jog) after rcs reset",
}


class ReferenceRefused(Exception):
    """A home or zero the slave will not do in its present state (one line, why)."""


@dataclass
class LatchedFault:
    axis: Axis
    reason: AckReason
    detail: str
    alarm_code: int = 0
    hint: str = ""


class AxisRunner:
    """One axis: its drive, its compensator, the drive's commanded position and the slave's
    own commanded position (`target_mu`: where the executed steps say the carriage should be,
    in the slave's measured frame — never a value a master sent)."""

    def __init__(
        self,
        drive: Drive,
        limits: AxisLimits,
        compensator: Compensator,
        sensor: PositionSensor | None = None,
    ) -> None:
        self.drive = drive
        self.sensor = sensor or DriveFeedback()  # what measures the axis (its drive by default)
        self.axis = drive.axis
        self.limits = limits
        self.compensator = compensator
        self.position_mu = math.nan  # last measured position
        self.command_mu = math.nan  # the drive's absolute commanded position
        self.target_mu = math.nan  # the commanded position: session start + executed steps
        self.anchor_mu = math.nan  # the commanded position where that frame was taken
        self.target_mismatch_n = 0  # steps whose master target was not in the slave's frame

    def status(self) -> dict[str, Any]:
        """Where the axis is and what drives it (Klipper's `get_status`)."""
        lim = self.limits
        return {
            "position_mu": self.position_mu,
            "target_mu": self.target_mu,
            "command_mu": self.command_mu,
            "following_error_mu": self.position_mu - self.target_mu,
            "following_error_limit_mu": self.following_error_limit_mu(self.target_mu),
            "target_mismatch_n": self.target_mismatch_n,
            "limits": {
                "min_mu": lim.min_mu,
                "max_mu": lim.max_mu,
                "max_step_mu": lim.max_step_mu,
                "max_speed_mu_s": lim.max_speed_mu_s,
                "following_error_mu": lim.following_error_mu,
                "following_error_ratio": lim.following_error_ratio,
            },
            "model_id": self.compensator.model_id,
            "drive": self.drive.status(),
            "position_sensor": self.sensor.status(),
        }

    def following_error_limit_mu(self, commanded_mu: float) -> float:
        """The following-error limit at the commanded position `commanded_mu`."""
        return self.limits.following_error_limit_mu(commanded_mu - self.anchor_mu)

    def restart_frame(self) -> None:
        """The commanded position restarts where the axis was last measured."""
        self.target_mu = self.position_mu
        self.anchor_mu = self.position_mu

    def swap_compensator(self, compensator: Compensator) -> Compensator:
        """Replace the compensator between steps (a model activation, no restart); the new one
        starts with a fresh window. Returns the old one."""
        old, self.compensator = self.compensator, compensator
        compensator.reset()
        return old

    async def sync(self, *, new_frame: bool = False) -> None:
        """Read where the axis really is (start-up, a fault reset, a new reference) and make it
        the commanded position: what was commanded before no longer moves the carriage. With
        `new_frame` (start-up, a reference) the position sensor takes the drive's frame."""
        drive_mu = await self.drive.read_position_mu()
        if new_frame:
            self.sensor.rebase(drive_mu)
        self.position_mu = self.sensor.measure_mu(drive_mu)
        self.anchor()

    def anchor(self) -> None:
        """The commanded position restarts where the carriage was last measured (a new master
        session, a reset, a new reference); the compensator's trim with it."""
        self.command_mu = self.position_mu
        self.restart_frame()


@dataclass(frozen=True, slots=True)
class _Plan:
    """One axis's step, checked and compensated, not yet sent."""

    step: Step
    runner: AxisRunner
    ctx: StepContext
    commanded: float  # the slave's commanded position after the step
    sent: float  # the compensated displacement sent to the drive
    speed_mu_s: float
    before: float  # measured position before the step
    comp_ms: float

    @property
    def drive_target_mu(self) -> float:
        return self.runner.command_mu + self.sent


class StepExecutor:
    def __init__(
        self,
        axes: dict[Axis, AxisRunner],
        clamp: ClampActuator,
        force: ForceReader | None = None,
    ) -> None:
        self.axes = axes
        self.clamp = clamp
        self.force = force or (lambda: (None, None))
        self.fault: LatchedFault | None = None
        self.steps_done = 0
        self.steps_rejected = 0
        self.steps_fault = 0
        self.combined_done = 0  # of steps_done: combined steps (both axes at once)

    @property
    def model_id(self) -> str:
        """The translation compensator's model (HelloAck's; each axis's is in `status()`)."""
        return self.axes[Axis.TRANSLATION].compensator.model_id

    def new_master_session(self) -> None:
        """A new master (not a resumed one) starts from the slave's measured frame: nothing an
        earlier master sent (its targets, the trim and step history they left) steers it."""
        for runner in self.axes.values():
            runner.compensator.reset()
            if not math.isnan(runner.position_mu):
                runner.restart_frame()

    def status(self) -> dict[str, Any]:
        fault = self.fault
        return {
            "axes": {axis.name.lower(): runner.status() for axis, runner in self.axes.items()},
            "clamp": self.clamp.status(),
            "fault": None
            if fault is None
            else {
                "axis": fault.axis.name,
                "reason": fault.reason.name,
                "detail": fault.detail,
                "alarm_code": fault.alarm_code,
                "hint": fault.hint,
            },
            "steps": {
                "done": self.steps_done,
                "rejected": self.steps_rejected,
                "fault": self.steps_fault,
                "combined": self.combined_done,
            },
            "model_id": self.model_id,
        }

    async def start(self) -> None:
        for runner in self.axes.values():
            await runner.drive.open()
            await runner.sensor.open()
            await runner.sync(new_frame=True)

    async def close(self) -> None:
        for runner in self.axes.values():
            try:
                await runner.drive.stop()
            finally:
                await runner.drive.close()
                await runner.sensor.close()

    # ------------------------------------------------------------------------------------------
    def _count(self, status: AckStatus) -> None:
        """One action acknowledged (a combined step counts once)."""
        if status is AckStatus.DONE:
            self.steps_done += 1
        elif status is AckStatus.REJECTED:
            self.steps_rejected += 1
        else:
            self.steps_fault += 1

    def _ack(
        self,
        step: Step,
        status: AckStatus,
        reason: AckReason,
        runner: AxisRunner | None,
        *,
        sent: float = 0.0,
        before: float | None = None,
        after: float | None = None,
        alarm: int = 0,
        detail: str = "",
        comp_ms: float = 0.0,
        move_ms: float = 0.0,
        t0: float = 0.0,
        count: bool = True,
    ) -> StepAck:
        pos = runner.position_mu if runner is not None else 0.0
        force_n, age_ms = self.force()
        if count:
            self._count(status)
        return StepAck(
            axis=step.axis,
            status=status,
            reason=reason,
            alarm_code=alarm,
            cmd_delta_mu=step.delta_mu,
            sent_delta_mu=sent,
            target_mu=step.target_mu,
            slave_before_mu=pos if before is None else before,
            slave_after_mu=pos if after is None else after,
            compensate_ms=comp_ms,
            move_ms=move_ms,
            total_ms=(time.perf_counter() - t0) * 1e3 if t0 else 0.0,
            force_n=force_n,
            force_age_ms=age_ms,
            detail=detail[:500],
        )

    def refuse(self, action: Step | Move, reason: AckReason, detail: str) -> StepAck | MoveAck:
        """Refuse a step without touching the drive (a look-ahead step that may not start)."""
        t0 = time.perf_counter()
        if isinstance(action, Move):
            return self._refuse_move(action, Axis.TRANSLATION, reason, detail, t0)
        return self._reject(action, reason, self.axes.get(action.axis), detail, t0)

    def _reject(
        self, step: Step, reason: AckReason, runner: AxisRunner | None, detail: str, t0: float
    ) -> StepAck:
        log.warning("step_rejected", axis=step.axis.name, reason=reason.name, detail=detail)
        return self._ack(step, AckStatus.REJECTED, reason, runner, detail=detail, t0=t0)

    def _refusal(self, step: Step) -> tuple[AckReason, str] | None:
        """Why this axis's step may not start (None: it may): the latched fault, the step and
        speed limits, the clamp interlock, the soft limits. Touches nothing."""
        runner = self.axes.get(step.axis)
        if runner is None:
            return AckReason.UNKNOWN_AXIS, f"axis {step.axis}"
        if self.fault is not None:
            return AckReason.FAULT_LATCHED, f"{self.fault.reason.name}: {self.fault.detail}"
        lim = runner.limits
        if abs(step.delta_mu) > lim.max_step_mu:
            return AckReason.STEP_TOO_LARGE, f"|{step.delta_mu:.4g}| > {lim.max_step_mu:.4g}"
        speed = abs(step.master_v_mu_s)
        if speed > lim.max_speed_mu_s:
            return (
                AckReason.SPEED_OUT_OF_RANGE,
                f"{speed:.4g} > {lim.max_speed_mu_s:.4g} per s",
            )
        if step.axis is Axis.TRANSLATION and not self.clamp.closed:
            return AckReason.CLAMP_OPEN, "clamp open: translating would let the tool slip"
        # the soft limits guard the carriage: where it is expected to end up, from where it
        # really is (below, the sent step is trimmed to them too); the command may differ from
        # it by no more than the following-error limit
        end = runner.position_mu + step.delta_mu
        if not lim.within(end):
            return (
                AckReason.OUT_OF_LIMITS,
                f"step would end at {end:.4f}, outside [{lim.min_mu}, {lim.max_mu}]",
            )
        return None

    def _plan(self, step: Step) -> _Plan | tuple[AckReason, str]:
        """Compensate a step that passed `_refusal`: what to send the drive, or why not (the
        carriage is at a soft limit)."""
        runner = self.axes[step.axis]
        lim = runner.limits
        # the commanded position is the slave's own (its measured frame at the session start
        # plus the executed steps): a target the master sent that disagrees moves nothing
        commanded = runner.target_mu + step.delta_mu
        self._check_master_target(runner, step, commanded)
        ctx = StepContext(
            axis=step.axis,
            cmd_delta_mu=step.delta_mu,
            target_mu=commanded,
            master_v_mu_s=step.master_v_mu_s,
            slave_position_mu=runner.position_mu,
            drive_command_mu=runner.command_mu,
            max_trim_mu=runner.following_error_limit_mu(runner.target_mu),
        )
        tc = time.perf_counter()
        sent = self._within_limits(runner, step, runner.compensator.compensate(ctx))
        comp_ms = (time.perf_counter() - tc) * 1e3
        if sent is None:
            return (
                AckReason.OUT_OF_LIMITS,
                f"the carriage at {runner.position_mu:.4f} is at a soft limit "
                f"[{lim.min_mu}, {lim.max_mu}]",
            )
        return _Plan(
            step,
            runner,
            ctx,
            commanded,
            sent,
            max(abs(step.master_v_mu_s), lim.min_speed_mu_s),
            runner.position_mu,
            comp_ms,
        )

    @staticmethod
    def _predicted_fault(plan: _Plan) -> str | None:
        """The following error of the step's predicted end (the drive doing what it is told):
        past the limit, nothing is sent."""
        limit = plan.runner.following_error_limit_mu(plan.commanded)
        predicted_error = plan.before + plan.sent - plan.commanded
        if abs(predicted_error) <= limit:
            return None
        return (
            f"the step would end {predicted_error:+.4f} from the commanded position "
            f"{plan.commanded:.4f} (limit ±{limit:.4g}); nothing sent"
        )

    @staticmethod
    async def _drive(plan: _Plan) -> float:
        """Move the axis as planned; the measured position after it. Raises DriveFault."""
        runner = plan.runner
        result = await runner.drive.move_absolute(plan.drive_target_mu, plan.speed_mu_s)
        return runner.sensor.measure_mu(result.position_mu)

    def _land(self, plan: _Plan, measured: float) -> tuple[AckReason, str] | None:
        """The axis completed its move: its new state, and what the measurement says is wrong
        (past a soft limit, following error), if anything."""
        runner = plan.runner
        runner.command_mu = plan.drive_target_mu
        runner.target_mu = plan.commanded
        runner.position_mu = measured
        runner.compensator.observe(plan.ctx, plan.sent, measured - plan.before)
        return self._measured_fault(runner, plan.commanded)

    async def execute_step(self, step: Step) -> StepAck:
        t0 = time.perf_counter()
        runner = self.axes.get(step.axis)
        refusal = self._refusal(step)
        if refusal is None:
            plan = self._plan(step)
            if isinstance(plan, tuple):
                refusal = plan
        if refusal is not None:
            reason, detail = refusal
            return self._reject(step, reason, runner, detail, t0)
        assert isinstance(plan, _Plan) and runner is not None
        predicted = self._predicted_fault(plan)
        if predicted is not None:
            return await self._latch_motion_fault(
                step,
                runner,
                AckReason.FOLLOWING_ERROR,
                predicted,
                sent=0.0,
                comp_ms=plan.comp_ms,
                t0=t0,
            )
        tm = time.perf_counter()
        try:
            measured = await self._drive(plan)
        except DriveFault as fault:
            return await self._fault(step, runner, fault, plan.sent, plan.before, plan.comp_ms, t0)
        move_ms = (time.perf_counter() - tm) * 1e3  # wall time in the drive call
        latched = self._land(plan, measured)
        if latched is not None:
            return await self._latch_motion_fault(
                step,
                runner,
                *latched,
                sent=plan.sent,
                before=plan.before,
                comp_ms=plan.comp_ms,
                move_ms=move_ms,
                t0=t0,
            )
        return self._ack(
            step,
            AckStatus.DONE,
            AckReason.NONE,
            runner,
            sent=plan.sent,
            before=plan.before,
            after=measured,
            comp_ms=plan.comp_ms,
            move_ms=move_ms,
            t0=t0,
        )

    # -- the combined step ----------------------------------------------------------------------
    def _refuse_move(
        self, move: Move, axis: Axis, reason: AckReason, detail: str, t0: float
    ) -> MoveAck:
        """Refuse a combined step as a whole: nothing moves on either axis."""
        log.warning("move_rejected", axis=axis.name, reason=reason.name, detail=detail)
        self._count(AckStatus.REJECTED)
        why = f"{axis.name.lower()}: {detail}"
        parts = {
            part_axis: self._ack(
                step,
                AckStatus.REJECTED,
                reason,
                self.axes.get(part_axis),
                detail=why,
                t0=t0,
                count=False,
            )
            for part_axis, step in move.parts().items()
        }
        return MoveAck.of(parts, status=AckStatus.REJECTED, reason=reason, axis=axis, detail=why)

    async def execute_move(self, move: Move) -> MoveAck:
        """A combined step: every check of both parts before either moves (all-or-nothing),
        each part compensated by its own axis's compensator, both drives started together (the
        bus serialises their writes, so the second follows the first within one transaction),
        one ack once both have completed. A fault on one axis halts both at once and latches;
        the ack names the axis and why."""
        t0 = time.perf_counter()
        steps = move.parts()
        plans: dict[Axis, _Plan] = {}
        for axis, step in steps.items():
            refusal = self._refusal(step)
            if refusal is not None:
                return self._refuse_move(move, axis, *refusal, t0)
        for axis, step in steps.items():
            plan = self._plan(step)
            if isinstance(plan, tuple):
                return self._refuse_move(move, axis, *plan, t0)
            plans[axis] = plan
        for axis, plan in plans.items():
            predicted = self._predicted_fault(plan)
            if predicted is not None:
                await self._latch(axis, AckReason.FOLLOWING_ERROR, predicted)
                return self._move_ack(move, plans, {}, AckReason.FOLLOWING_ERROR, axis, t0)
        tm = time.perf_counter()
        outcomes = await self._drive_together(plans)
        move_ms = (time.perf_counter() - tm) * 1e3
        faults = {axis: out for axis, out in outcomes.items() if isinstance(out, DriveFault)}
        if faults:
            # the axis that failed by itself, not the one our halt stopped
            axis = next(
                (a for a, f in faults.items() if f.reason is not FaultReason.STOPPED),
                next(iter(faults)),
            )
            fault = faults[axis]
            await self._latch(
                axis,
                wire_reason(fault.reason),
                fault.detail,
                fault.alarm_code,
                fault.hint,
                event="drive_fault",
            )
            landed: dict[Axis, float] = {}
            for part_axis, out in outcomes.items():
                if isinstance(out, DriveFault):
                    landed[part_axis] = await self._position_after(plans[part_axis].runner, out)
                else:
                    self._land(plans[part_axis], out)
                    landed[part_axis] = out
            detail = fault.detail + (f" (hint: {fault.hint})" if fault.hint else "")
            return self._move_ack(
                move, plans, landed, wire_reason(fault.reason), axis, t0, move_ms, detail, faults
            )
        measured = {axis: out for axis, out in outcomes.items() if not isinstance(out, DriveFault)}
        # every axis takes its new position first, then what the measurements say is checked
        found = {axis: self._land(plan, measured[axis]) for axis, plan in plans.items()}
        for axis, latched in found.items():
            if latched is not None:
                reason, detail = latched
                await self._latch(axis, reason, detail, hint=MOTION_FAULT_HINTS[reason])
                detail = f"{detail} (hint: {MOTION_FAULT_HINTS[reason]})"
                return self._move_ack(move, plans, measured, reason, axis, t0, move_ms, detail)
        return self._move_ack(move, plans, measured, AckReason.NONE, Axis.TRANSLATION, t0, move_ms)

    async def _drive_together(self, plans: dict[Axis, _Plan]) -> dict[Axis, float | DriveFault]:
        """Start every axis's move at once and wait for all; the first to fault halts the
        others now (they end STOPPED), not when they would have completed."""
        tasks = {axis: asyncio.ensure_future(self._drive(plan)) for axis, plan in plans.items()}
        try:
            _done, pending = await asyncio.wait(tasks.values(), return_when=asyncio.FIRST_EXCEPTION)
            if pending:
                await self.halt("one axis of a combined step faulted")
                await asyncio.wait(pending)
        finally:
            for task in tasks.values():
                task.cancel()
        out: dict[Axis, float | DriveFault] = {}
        for axis, task in tasks.items():
            exc = task.exception()
            if exc is not None and not isinstance(exc, DriveFault):
                raise exc
            out[axis] = exc if isinstance(exc, DriveFault) else task.result()
        return out

    def _move_ack(
        self,
        move: Move,
        plans: dict[Axis, _Plan],
        landed: dict[Axis, float],
        reason: AckReason,
        axis: Axis,
        t0: float,
        move_ms: float = 0.0,
        detail: str = "",
        faults: dict[Axis, DriveFault] | None = None,
    ) -> MoveAck:
        """The combined step's ack: DONE when `reason` is NONE, else FAULT on `axis` (the other
        axis's part DONE if it completed before the halt, FAULT/STOPPED if the halt cut it,
        REJECTED/FAULT_LATCHED if nothing was sent)."""
        status = AckStatus.DONE if reason is AckReason.NONE else AckStatus.FAULT
        self._count(status)
        self.combined_done += status is AckStatus.DONE
        faults = faults or {}
        parts: dict[Axis, StepAck] = {}
        for part_axis, step in move.parts().items():
            plan = plans[part_axis]
            fault = faults.get(part_axis)
            moved = part_axis in landed
            if part_axis is axis and status is AckStatus.FAULT:
                part_status, part_reason = AckStatus.FAULT, reason
            elif fault is not None:
                part_status, part_reason = AckStatus.FAULT, wire_reason(fault.reason)
            elif not moved:  # the other axis faulted before anything was sent
                part_status, part_reason = AckStatus.REJECTED, AckReason.FAULT_LATCHED
            else:
                part_status, part_reason = AckStatus.DONE, AckReason.NONE
            parts[part_axis] = self._ack(
                step,
                part_status,
                part_reason,
                plan.runner,
                sent=plan.sent if moved else 0.0,
                before=plan.before,
                after=landed.get(part_axis),
                alarm=fault.alarm_code if fault is not None else 0,
                detail=detail if part_axis is axis else "",
                comp_ms=plan.comp_ms,
                move_ms=move_ms if moved else 0.0,
                t0=t0,
                count=False,
            )
        return MoveAck.of(parts, status=status, reason=reason, axis=axis, move_ms=move_ms)

    async def _latch(
        self,
        axis: Axis,
        reason: AckReason,
        detail: str,
        alarm_code: int = 0,
        hint: str = "",
        *,
        event: str = "fault_latched",
    ) -> None:
        """Latch a fault on `axis` and halt every axis."""
        self.fault = LatchedFault(axis, reason, detail, alarm_code, hint)
        log.error(
            event,
            axis=axis.name,
            reason=reason.name,
            detail=detail,
            alarm_code=alarm_code,
            hint=hint,
        )
        await self.halt(reason.name.lower())

    async def _position_after(self, runner: AxisRunner, fault: DriveFault) -> float:
        """Where a faulted axis is now (measured; the last known position if it cannot be read),
        kept as its position."""
        after = fault.position_mu
        try:
            if after is None:
                after = await runner.drive.read_position_mu()
            after = runner.sensor.measure_mu(after)
        except DriveFault:
            return runner.position_mu
        if not math.isnan(after):
            runner.position_mu = after
        return runner.position_mu

    def _check_master_target(self, runner: AxisRunner, step: Step, commanded: float) -> None:
        """A master whose target is not in the slave's frame is buggy, hostile or re-anchored
        late: said once per session in the log and counted in status, never obeyed."""
        if abs(step.target_mu - commanded) <= runner.limits.tolerance_mu:
            return
        runner.target_mismatch_n += 1
        if runner.target_mismatch_n == 1:
            log.warning(
                "master_target_not_in_slave_frame",
                axis=step.axis.name,
                master_target_mu=step.target_mu,
                slave_commanded_mu=commanded,
                action="the slave's own commanded position is used",
            )

    @staticmethod
    def _within_limits(runner: AxisRunner, step: Step, sent: float) -> float | None:
        """The sent step trimmed so that its predicted end (where the carriage is plus what is
        sent) stays inside the soft limits and their tolerance (a correction may reach into
        that band, as a robot that falls short needs at the end of a stroke); None when it can
        no longer move the commanded way."""
        if step.delta_mu == 0.0 or sent == 0.0:
            return sent
        lim = runner.limits
        edge = lim.max_mu + lim.tolerance_mu if step.delta_mu > 0 else lim.min_mu - lim.tolerance_mu
        room = edge - runner.position_mu
        if room == 0.0 or math.copysign(1.0, room) != math.copysign(1.0, step.delta_mu):
            return None
        if abs(sent) > abs(room):
            log.info("step_trimmed_at_soft_limit", axis=step.axis.name, sent_mu=sent, to_mu=room)
            return room
        return sent

    @staticmethod
    def _measured_fault(runner: AxisRunner, commanded: float) -> tuple[AckReason, str] | None:
        """After a move: the carriage measured past a soft limit, or too far from its command."""
        lim, pos = runner.limits, runner.position_mu
        if not lim.within(pos):
            return (
                AckReason.BEYOND_LIMIT,
                f"the carriage measured at {pos:.4f}, past the soft limits "
                f"[{lim.min_mu}, {lim.max_mu}] ± {lim.tolerance_mu:g}",
            )
        error = pos - commanded
        limit = runner.following_error_limit_mu(commanded)
        if abs(error) > limit:
            return (
                AckReason.FOLLOWING_ERROR,
                f"the carriage measured at {pos:.4f}, {error:+.4f} from the commanded position "
                f"{commanded:.4f} (limit ±{limit:.4g})",
            )
        return None

    async def _latch_motion_fault(
        self,
        step: Step,
        runner: AxisRunner,
        reason: AckReason,
        detail: str,
        *,
        sent: float,
        before: float | None = None,
        comp_ms: float = 0.0,
        move_ms: float = 0.0,
        t0: float,
    ) -> StepAck:
        """The carriage is (or would be) where nobody commanded it: halt, latch, say why."""
        hint = MOTION_FAULT_HINTS[reason]
        await self._latch(step.axis, reason, detail, hint=hint)
        return self._ack(
            step,
            AckStatus.FAULT,
            reason,
            runner,
            sent=sent,
            before=before,
            detail=f"{detail} (hint: {hint})",
            comp_ms=comp_ms,
            move_ms=move_ms,
            t0=t0,
        )

    async def _fault(
        self,
        step: Step,
        runner: AxisRunner,
        fault: DriveFault,
        sent: float,
        before: float,
        comp_ms: float,
        t0: float,
    ) -> StepAck:
        await self._latch(
            step.axis,
            wire_reason(fault.reason),
            fault.detail,
            fault.alarm_code,
            fault.hint,
            event="drive_fault",
        )
        after = await self._position_after(runner, fault)
        detail = fault.detail + (f" (hint: {fault.hint})" if fault.hint else "")
        return self._ack(
            step,
            AckStatus.FAULT,
            wire_reason(fault.reason),
            runner,
            sent=sent,
            before=before,
            after=after,
            alarm=fault.alarm_code,
            detail=detail,
            comp_ms=comp_ms,
            t0=t0,
        )

    async def execute_clamp(self, clamp: Clamp) -> ClampAck:
        if self.fault is not None:
            return self._clamp_ack(AckStatus.REJECTED, AckReason.FAULT_LATCHED, self.fault.detail)
        try:
            await self.clamp.set_closed(clamp.closed)
        except ClampFault as exc:
            # the tool may be loose: latch, halt every axis, and say what to check
            self.fault = LatchedFault(
                Axis.TRANSLATION, AckReason.CLAMP_FAULT, exc.detail, hint=exc.hint
            )
            log.error(
                "fault_latched",
                reason=AckReason.CLAMP_FAULT.name,
                detail=exc.detail,
                hint=exc.hint,
                action="halt every axis",
            )
            await self.halt("clamp fault")
            return self._clamp_ack(AckStatus.FAULT, AckReason.CLAMP_FAULT, exc.detail)
        log.info("clamp", closed=self.clamp.closed)
        return self._clamp_ack(AckStatus.DONE)

    def _clamp_ack(
        self, status: AckStatus, reason: AckReason = AckReason.NONE, detail: str = ""
    ) -> ClampAck:
        """The clamp's answer, with where it is now (it may not be where it was asked to be)."""
        return ClampAck(closed=self.clamp.closed, status=status, reason=reason, detail=detail[:500])

    def internal_error_ack(
        self, action: Step | Move | Clamp, detail: str
    ) -> StepAck | MoveAck | ClampAck:
        self.fault = LatchedFault(Axis.TRANSLATION, AckReason.INTERNAL, detail)
        if isinstance(action, Move):
            parts = {
                axis: self._ack(
                    step,
                    AckStatus.FAULT,
                    AckReason.INTERNAL,
                    self.axes.get(axis),
                    detail=detail,
                    count=False,
                )
                for axis, step in action.parts().items()
            }
            self._count(AckStatus.FAULT)
            return MoveAck.of(parts, status=AckStatus.FAULT, reason=AckReason.INTERNAL)
        if isinstance(action, Clamp):
            return self._clamp_ack(AckStatus.FAULT, AckReason.INTERNAL, detail)
        return self._ack(
            action, AckStatus.FAULT, AckReason.INTERNAL, self.axes.get(action.axis), detail=detail
        )

    async def drive_reference(
        self, axis: Axis, home: bool, position_mu: float = 0.0, *, past_limits: bool = False
    ) -> tuple[float, float]:
        """`rcs home` / `rcs zero` through the slave: the drive's own return to home, or its
        present position made `position_mu`; then the axis re-reads where it is (its frame
        changed under it). Homing is a move: the clamp interlock holds, and a home outside the
        soft limits is refused unless `past_limits` says the caller means it. Raises
        ReferenceRefused, DriveFault, or NotImplementedError for a drive without it."""
        runner = self.axes[axis]
        drive: Any = runner.drive
        before = runner.position_mu
        if not math.isfinite(position_mu):
            raise ReferenceRefused(f"the position must be a finite number, not {position_mu}")
        if home:
            if not hasattr(drive, "home"):
                raise NotImplementedError(f"the {axis.name.lower()} drive has no homing")
            await self._may_home(runner, past_limits)
            await drive.home()
        else:
            if not hasattr(drive, "preset_position"):
                raise NotImplementedError(f"the {axis.name.lower()} drive cannot be zeroed")
            await drive.preset_position(position_mu)
        await runner.sync(new_frame=True)
        log.info(
            "drive_reference",
            axis=axis.name,
            action="home" if home else "zero",
            before_mu=before,
            after_mu=runner.position_mu,
            past_limits=past_limits and home,
        )
        return before, runner.position_mu

    async def _may_home(self, runner: AxisRunner, past_limits: bool) -> None:
        """Refuse a return to home that would let the tool slip or leave the soft limits."""
        if self.fault is not None:
            raise ReferenceRefused(
                f"refused: a fault is latched ({self.fault.reason.name}); rcs reset first"
            )
        if runner.axis is Axis.TRANSLATION and not self.clamp.closed:
            raise ReferenceRefused(
                "refused: the tool clamp is open (translating would let the tool slip); "
                "close it first"
            )
        home_of = getattr(runner.drive, "home_position_mu", None)
        lim = runner.limits
        if home_of is None or past_limits:
            if home_of is None and not past_limits:
                raise ReferenceRefused(
                    "refused: this drive does not say where its home is, so the return may "
                    "leave the soft limits; rcs home --past-limits to home anyway"
                )
            return
        home_mu = await home_of()
        if not lim.within(home_mu):
            raise ReferenceRefused(
                f"refused: the home is at {home_mu:.3f}, outside the soft limits "
                f"[{lim.min_mu:g}, {lim.max_mu:g}]; rcs home --past-limits to home anyway"
            )

    async def halt(self, why: str) -> None:
        """Stop every axis now. Never raises: a stop must reach every drive it can."""
        for runner in self.axes.values():
            try:
                await runner.drive.stop()
            except Exception as exc:
                log.error("stop_failed", axis=runner.axis.name, error=str(exc), why=why)

    async def reset(self) -> tuple[bool, str]:
        """Clear the drives' alarms and the latched fault, then re-read the positions."""
        previous = self.fault
        try:
            for runner in self.axes.values():
                await runner.drive.reset_alarm()
                await runner.sync()
        except DriveFault as exc:
            return False, f"reset failed: {exc}"
        self.fault = None
        log.info("fault_reset", previous=previous.reason.name if previous else None)
        return True, f"cleared {previous.reason.name}" if previous else "no fault latched"
