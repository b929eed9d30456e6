"""Teleoperation: sample the handle, cut its motion into steps (one `Segmenter` per axis), follow
the clamp lever, account for every acknowledgement and write the step log. It talks to the slave
only through `SlaveLink.submit`.

Both axes at once. When an axis has a step ready and the other has motion of its own to go with
it (its own step, or — a varying-mode axis such as the rotation — at least its smallest step
pending), the two go as ONE combined step (`Move`: one sequence number, one ack with each axis's
result), so the catheter rotates while it advances or retracts, as the operator's hand did.
Otherwise single steps go, the axes alternating so that a busy one cannot starve the other.
The clamp lever open never combines (the translation would be refused, and the rotation with it).

Window. Stop-and-wait by default: one action at a time. When the slave grants a window of 2
(`[link] window = 2`), the next translation or rotation step is sent while one executes, so that
the slave starts it on completion without a round trip; the acks still come one per step, in
order, and each is accounted as before. The clamp changes only with nothing in flight.

Nothing is lost silently: travel given up (refused by the slave, re-based after a fault or a
slave restart) is counted per reason in each axis's `AxisFrame`; every link outage is a
`LINK_DOWN` event row in the step log with the travel it cost; and a scripted run
(`exit_when_done`) whose commanded travel was not executed ends with a non-zero `outcome()`.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import structlog

from firmware_shims.daemon.clock import Clock
from firmware_shims.motion import KnobSample, MotionSource
from master_daemon.config import MasterConfig
from master_daemon.link import Acked, SlaveLink
from master_daemon.segmenter import PlannedStep, Segmenter
from protocol.frame import Frame
from protocol.messages import (
    AckStatus,
    Axis,
    Clamp,
    ClampAck,
    HeartbeatAck,
    HelloAck,
    Move,
    MoveAck,
    Step,
    StepAck,
    StepMode,
)
from protocol.steplog import LINK_DOWN, StepLogWriter
from protocol.tracking import HandTrace

log = structlog.get_logger("master")

# refusals the operator causes on purpose: motion with the clamp lever open is meant to be
# given up, so a scripted run that does it still succeeds
DELIBERATE = ("CLAMP_OPEN",)
UNITS = {Axis.TRANSLATION: "mm", Axis.ROTATION: "deg"}


@dataclass
class TeleopStats:
    steps_sent: int = 0  # actions: a combined step counts once, as the slave counts it
    combined_sent: int = 0  # combined steps (both axes at once)
    steps_done: int = 0
    steps_rejected: int = 0
    steps_fault: int = 0
    link_outages: int = 0
    rtt_ms: list[float] = field(default_factory=list)
    overhead_ms: list[float] = field(default_factory=list)  # rtt minus the drive's move time
    last_fault: str = ""  # "seq 12 FAULT/DRIVE_TIMEOUT"


@dataclass
class _InFlight:
    """An action sent and not yet acknowledged (it survives a reconnect: resent)."""

    seq: int
    action: Step | Move | Clamp
    planned: dict[Axis, PlannedStep]  # per axis moved (none for the clamp)
    reached_s: float | None  # translation steps: when the hand reached the step's target
    future: asyncio.Future[Acked] | None


@dataclass
class _Outage:
    t_s: float  # the master's clock when the session was lost
    reason: str


class Teleoperation:
    """The master's work over a `SlaveLink` (its `LinkPeer`)."""

    def __init__(
        self,
        config: MasterConfig,
        motion: MotionSource,
        clock: Clock,
        *,
        step_log: StepLogWriter | None = None,
    ) -> None:
        self.config = config
        self.motion = motion
        self.clock = clock
        self.step_log = step_log
        self.segmenters = {
            Axis.TRANSLATION: Segmenter(config.translation),
            Axis.ROTATION: Segmenter(config.rotation),
        }
        self.modes = {
            axis: StepMode.UNIFORM if seg.config.mode == "uniform" else StepMode.VARYING
            for axis, seg in self.segmenters.items()
        }
        self.stats = TeleopStats()
        self.slave_fault = False
        self.clamp_closed = True
        self.last_sample: KnobSample | None = None
        self.slave_mm = math.nan  # the slave's last reported translation
        self._sample_event = asyncio.Event()
        self._sampling: asyncio.Task[None] | None = None
        self._run_t0: float | None = None
        self._sessions = 0
        self._steps = 0  # acknowledged steps, both axes
        self._logged = {axis: 0 for axis in Axis}  # step rows written, per axis
        self.hand = HandTrace()  # translation, segmenter frame: when each target was reached
        self._in_flight: deque[_InFlight] = deque()  # oldest first
        self._next_axis = 0
        self._outage: _Outage | None = None
        self._done = False

    # -- LinkPeer ------------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self._done

    async def on_connected(self, ack: HelloAck) -> None:
        first = self._sessions == 0
        self._sessions += 1
        self.slave_fault = ack.fault
        self.clamp_closed = ack.clamp_closed
        self.slave_mm = ack.translation_mm
        lost = 0.0
        targets = {
            Axis.TRANSLATION: ack.translation_target_mm,
            Axis.ROTATION: ack.rotation_target_deg,
        }
        if not ack.resumed:
            self._abandon_in_flight()  # the slave lost it: given up below with the rest
            for axis, seg in self.segmenters.items():
                if not first:  # what we meant for the lost slave never moves the new one
                    given_up = seg.rebase("SLAVE_RESTARTED")
                    if axis is Axis.TRANSLATION:
                        lost = given_up
                seg.frame.anchor(targets[axis])
        else:
            # the slave's frame may have moved meanwhile (a reset, a new reference): continue
            # at its commanded position, unless a step of that axis is still to be answered
            busy = {axis for e in self._in_flight for axis in e.planned}
            for axis, seg in self.segmenters.items():
                if axis not in busy:
                    seg.frame.anchor(targets[axis])
        if self._outage is not None:
            self._log_outage(
                self._outage,
                "RESUMED" if ack.resumed else "SLAVE_RESTARTED",
                lost,
                ack.translation_target_mm,
            )
            self._outage = None
        if self._sampling is None:
            await self.motion.open()
            self._run_t0 = self.clock.now()
            self._sampling = asyncio.create_task(self._sample_loop())

    def on_heartbeat_ack(self, ack: HeartbeatAck) -> None:
        if self.slave_fault and not ack.fault:
            log.info("slave_fault_cleared", action="re-base pending motion")
            self._rebase_all("FAULT")
        self.slave_fault = ack.fault

    def on_link_down(self, reason: str) -> None:
        self.stats.link_outages += 1
        if self._outage is None:
            self._outage = _Outage(self.clock.now(), reason)
        pending = self.segmenters[Axis.TRANSLATION].pending_mu
        log.warning(
            "link_outage",
            error=reason,
            pending_mm=round(pending, 6),
            outages=self.stats.link_outages,
        )

    async def serve(self, link: SlaveLink) -> None:
        resent = link.resend_unacked()
        for entry in self._in_flight:
            entry.future = resent.pop(entry.seq)
        assert not resent, f"unacknowledged actions the teleoperation never sent: {list(resent)}"
        while True:
            self._take_acks()
            if self._finished(link):
                self._done = True
                log.info(
                    "done",
                    steps=self._steps,
                    travel_mm=self.travel_mm(),
                    link_outages=self.stats.link_outages,
                    **self._lost_fields(),
                )
                return
            sample = self.last_sample
            if sample is not None and sample.clamp_closed != self.clamp_closed:
                if not self._in_flight:  # the clamp changes with nothing in flight
                    self._submit(link, Clamp(closed=sample.clamp_closed))
                await self._next_ack()
                continue
            if len(self._in_flight) < link.window:
                next_step = self._plan()
                if next_step is not None:
                    self._send_step(link, next_step)
                    continue
                await self._next_ack_or_sample()
                continue
            await self._next_ack()

    def _abandon_in_flight(self) -> None:
        """What was in flight will never be acknowledged: it is pending travel again (for the
        re-base that follows to give up)."""
        while self._in_flight:
            entry = self._in_flight.popleft()
            for axis, planned in entry.planned.items():
                self.segmenters[axis].frame.recall(planned.delta_mu)

    async def _next_ack(self) -> None:
        """Wait for the oldest action's ack and account for it."""
        entry = self._in_flight[0]
        assert entry.future is not None
        await entry.future
        self._take_acks()

    async def _next_ack_or_sample(self) -> None:
        """Wait (at most 50 ms) for a new sample, or for an ack if something is in flight."""
        self._sample_event.clear()
        sampled = asyncio.ensure_future(self._sample_event.wait())
        waits: set[asyncio.Future[Any]] = {sampled}
        if self._in_flight and self._in_flight[0].future is not None:
            waits.add(self._in_flight[0].future)
        try:
            await asyncio.wait(waits, timeout=0.05, return_when=asyncio.FIRST_COMPLETED)
        finally:
            sampled.cancel()
        self._take_acks()

    def _take_acks(self) -> None:
        """Account for every ack that came, oldest first (a lost session raises LinkDown)."""
        while self._in_flight:
            entry = self._in_flight[0]
            if entry.future is None or not entry.future.done():
                return
            frame, rtt = entry.future.result()
            self._in_flight.popleft()
            action, ack = entry.action, frame.message
            if isinstance(action, Clamp):
                self._on_clamp_ack(frame)
                continue
            assert isinstance(ack, StepAck | MoveAck)
            self.stats.rtt_ms.append(rtt)
            self.stats.overhead_ms.append(max(0.0, rtt - ack.move_ms))
            if isinstance(action, Move):
                assert isinstance(ack, MoveAck)
                for axis, step in action.parts().items():
                    reached_s = entry.reached_s if axis is Axis.TRANSLATION else None
                    part = ack.part(axis)
                    planned = entry.planned[axis]
                    self._on_step_ack(step, planned, part, frame.seq, rtt, reached_s, True)
            else:
                assert isinstance(ack, StepAck)
                planned = entry.planned[action.axis]
                self._on_step_ack(action, planned, ack, frame.seq, rtt, entry.reached_s)

    def _submit(
        self,
        link: SlaveLink,
        action: Step | Move | Clamp,
        planned: dict[Axis, PlannedStep] | None = None,
        reached_s: float | None = None,
    ) -> None:
        future = link.submit(action)
        seq = link.session.unacked[-1][0]
        self._in_flight.append(_InFlight(seq, action, planned or {}, reached_s, future))

    # -- sampling ------------------------------------------------------------------------------
    async def _sample_loop(self) -> None:
        period = 1.0 / self.config.sample_rate_hz
        next_t = self.clock.now()
        while True:
            sample = await self.motion.read()
            self.last_sample = sample
            if not sample.clutch_engaged:
                self.segmenters[Axis.TRANSLATION].update(sample.t_s, sample.translation_mm)
                self.segmenters[Axis.ROTATION].update(sample.t_s, sample.rotation_deg)
            self.hand.add(sample.t_s, self.segmenters[Axis.TRANSLATION].position_mu)
            self._sample_event.set()
            # a fixed-rate schedule (sleep to the next deadline, not a period after the work),
            # restarted rather than bursting if the loop fell far behind
            next_t += period
            now = self.clock.now()
            if next_t < now - 10 * period:
                next_t = now
            await self.clock.sleep(next_t - now)

    # -- planning ------------------------------------------------------------------------------
    def _rebase_all(self, why: str) -> None:
        """Motion made while the slave cannot take it never moves it later."""
        for seg in self.segmenters.values():
            seg.rebase(why)

    def _plan(self) -> dict[Axis, PlannedStep] | None:
        """The next step: one axis's, or both axes' at once (a combined step)."""
        if self.slave_fault:
            self._rebase_all("FAULT")
            return None
        if self.last_sample is not None and self.last_sample.fault:
            self._rebase_all("SOURCE_FAULT")
            return None
        now = self.clock.now()
        if self.config.combined_steps and self.clamp_closed:
            return self._plan_combined(now)
        axes = (Axis.TRANSLATION, Axis.ROTATION)
        for i in range(2):  # alternate axes so one busy axis cannot starve the other
            axis = axes[(self._next_axis + i) % 2]
            step = self.segmenters[axis].next_step(now)
            if step is not None:
                self._next_axis = (axes.index(axis) + 1) % 2
                return {axis: step}
        return None

    def _plan_combined(self, now: float) -> dict[Axis, PlannedStep] | None:
        """A translation step takes with it the rotation the hand made over its travel (a
        combined step when that is at least the rotation's smallest step), so the rotation is
        never starved and never runs ahead of the translation; the rotation goes alone only
        while the translation has nothing to send (it is caught up with the hand)."""
        translation = self.segmenters[Axis.TRANSLATION].next_step(now)
        rotation = self.segmenters[Axis.ROTATION]
        if translation is None:
            alone = rotation.next_step(now)
            return {Axis.ROTATION: alone} if alone is not None else None
        planned = {Axis.TRANSLATION: translation}
        with_it = rotation.companion_step(now, self._reached_s(translation))
        if with_it is not None:
            planned[Axis.ROTATION] = with_it
        return planned

    def _reached_s(self, planned: PlannedStep) -> float:
        """When the hand reached the end of this translation step (segmenter frame)."""
        seg = self.segmenters[Axis.TRANSLATION]
        return self.hand.reached_at(
            seg.position_mu - seg.pending_mu + planned.delta_mu, planned.delta_mu, self.clock.now()
        )

    def _step_of(self, axis: Axis, planned: PlannedStep) -> Step:
        seg = self.segmenters[axis]
        return Step(
            axis=axis,
            mode=self.modes[axis],
            delta_mu=planned.delta_mu,
            target_mu=seg.frame.target_mu(planned.delta_mu),
            master_v_mu_s=planned.master_v_mu_s,
            master_mu=seg.hand_mu(),
        )

    def _send_step(self, link: SlaveLink, planned: dict[Axis, PlannedStep]) -> None:
        """Send one axis's step, or both axes' as one combined step."""
        steps = {axis: self._step_of(axis, p) for axis, p in planned.items()}
        t = planned.get(Axis.TRANSLATION)
        reached_s = self._reached_s(t) if t is not None else None
        action: Step | Move
        if len(steps) == 2:
            action = Move.of(steps[Axis.TRANSLATION], steps[Axis.ROTATION])
            self.stats.combined_sent += 1
        else:
            (action,) = steps.values()
        self._submit(link, action, planned, reached_s)
        for axis, p in planned.items():
            self.segmenters[axis].frame.dispatch(p.delta_mu)
        self.stats.steps_sent += 1

    # -- acknowledgements ----------------------------------------------------------------------
    def _on_step_ack(
        self,
        step: Step,
        planned: PlannedStep,
        ack: StepAck,
        seq: int,
        rtt: float,
        reached_s: float | None = None,
        combined: bool = False,
    ) -> None:
        """One axis's step acknowledged (a combined step's part, `combined`, likewise)."""
        if ack.force_n is not None:
            self.motion.show_force(ack.force_n)  # the operator's force indicator (DAC)
        axis = step.axis
        seg = self.segmenters[axis]
        if axis is Axis.TRANSLATION:
            self.slave_mm = ack.slave_after_mu
        if ack.status is AckStatus.REJECTED:
            self.stats.steps_rejected += 1
            seg.frame.refused(step.delta_mu, ack.reason.name)
            if ack.reason.name == "FAULT_LATCHED":
                self.slave_fault = True
            log.warning(
                "step_rejected",
                seq=seq,
                axis=axis.name,
                reason=ack.reason.name,
                detail=ack.detail,
                action="motion given up",
            )
            return
        seg.frame.executed(step.delta_mu)
        if ack.status is AckStatus.FAULT:
            self.stats.steps_fault += 1
            self.stats.last_fault = f"seq {seq} FAULT/{ack.reason.name}"
            self.slave_fault = True
            log.error(
                "step_fault",
                seq=seq,
                reason=ack.reason.name,
                alarm_code=ack.alarm_code,
                detail=ack.detail,
                hint="check the slave, then `rcs reset`",
            )
        else:
            self.stats.steps_done += 1
        self._log_step(seq, step, planned, ack, rtt, reached_s, combined)
        self._steps += 1

    def _on_clamp_ack(self, frame: Frame) -> None:
        ack = frame.message
        assert isinstance(ack, ClampAck)
        self.clamp_closed = ack.closed if ack.status is AckStatus.DONE else self.clamp_closed
        log.info("clamp_ack", closed=ack.closed, status=ack.status.name, reason=ack.reason.name)
        if ack.status is not AckStatus.DONE and self.last_sample is not None:
            # do not retry a refused clamp change in a loop: wait for the lever to move again
            self.clamp_closed = self.last_sample.clamp_closed

    # -- the step log --------------------------------------------------------------------------
    def _t_s(self, t: float) -> float:
        return max(0.0, t - (self._run_t0 or 0.0))

    def _log_step(
        self,
        seq: int,
        step: Step,
        planned: PlannedStep,
        ack: StepAck,
        rtt: float,
        reached: float | None,
        combined: bool,
    ) -> None:
        """One row per axis a step moved (a combined step: a row for each, the same `seq`); the
        value columns hold the axis's machine unit (degrees on a rotation row)."""
        if self.step_log is None:
            return
        now = self.clock.now()
        axis = step.axis
        seg = self.segmenters[axis]
        self.step_log.write(
            {
                "run": self.config.run_id,
                "step": self._logged[axis],
                "t_s": self._t_s(planned.t_s),
                "master_mm": step.master_mu,
                "cmd_mm": step.delta_mu,
                "master_v_mm_s": step.master_v_mu_s,
                "sent_mm": ack.sent_delta_mu,
                "slave_before_mm": ack.slave_before_mu,
                "slave_after_mm": ack.slave_after_mu,
                "seq": seq,
                "status": ack.status.name,
                "reason": ack.reason.name,
                "target_mm": step.target_mu,
                "move_ms": ack.move_ms,
                "total_ms": ack.total_ms,
                "rtt_ms": rtt,
                "force_n": ack.force_n,
                # tracking lag: the hand at the target → the slave's ack there (master's clock)
                "lag_ms": (now - reached) * 1e3 if reached is not None else None,
                "trail_mm": seg.hand_mu() - ack.slave_after_mu,  # the hand now, slave's frame
                "axis": axis.name.lower(),
                "unit": UNITS[axis],
                "combined": int(combined),
            }
        )
        self._logged[axis] += 1

    def _log_outage(self, outage: _Outage, how: str, lost_mm: float, target_mm: float) -> None:
        """A `LINK_DOWN` event row: when the session was lost, how it ended (RESUMED: pending
        travel carried on; SLAVE_RESTARTED: given up; GAVE_UP, SHUTDOWN: never reconnected), the
        translation that was not executed (`cmd_mm`) and how long it lasted (`total_ms`)."""
        down_ms = (self.clock.now() - outage.t_s) * 1e3 / self.clock.time_scale
        log.warning(
            "link_outage_over",
            how=how,
            lost_mm=round(lost_mm, 6),
            down_ms=round(down_ms, 1),
            error=outage.reason,
        )
        if self.step_log is None:
            return
        seg = self.segmenters[Axis.TRANSLATION]
        slave = self.slave_mm if math.isfinite(self.slave_mm) else 0.0
        self.step_log.write(
            {
                "run": self.config.run_id,
                "step": self._logged[Axis.TRANSLATION],
                "t_s": self._t_s(outage.t_s),
                "master_mm": seg.hand_mu(),
                "cmd_mm": lost_mm,
                "master_v_mm_s": 0.0,
                "sent_mm": 0.0,
                "slave_before_mm": slave,
                "slave_after_mm": slave,
                "status": LINK_DOWN,
                "reason": how,
                "target_mm": target_mm,
                "total_ms": down_ms,
            }
        )

    # -- the end -------------------------------------------------------------------------------
    def _finished(self, link: SlaveLink) -> bool:
        if not self.config.exit_when_done or not self.motion.finished:
            return False
        if not link.idle:
            return False
        return all(seg.drained() for seg in self.segmenters.values())

    def travel_mm(self) -> float:
        return self.segmenters[Axis.TRANSLATION].travel_mu()

    def _lost_fields(self) -> dict[str, Any]:
        return {
            f"lost_{UNITS[axis]}": seg.frame.lost_rounded() for axis, seg in self.segmenters.items()
        }

    def end_outage(self, how: str) -> None:
        """The run ends during an outage (GAVE_UP: the link gave up; SHUTDOWN: stopped): the
        outage ends here and its pending travel is never executed."""
        if self._outage is None:
            return
        self._abandon_in_flight()
        seg = self.segmenters[Axis.TRANSLATION]
        lost = seg.rebase(how)
        self.segmenters[Axis.ROTATION].rebase(how)
        self._log_outage(self._outage, how, lost, seg.frame.commanded_mu)
        self._outage = None

    def outcome(self) -> tuple[int, str]:
        """The exit code of a scripted run and, if non-zero, why in one line."""
        problems = []
        for axis, seg in self.segmenters.items():
            lost = seg.frame.lost_total_mu(exclude=DELIBERATE)
            if lost >= seg.p.resolution_mu:
                why = seg.frame.lost_why(exclude=DELIBERATE)
                problems.append(
                    f"{lost:.3f} {UNITS[axis]} of {axis.name.lower()} not executed ({why})"
                )
        if self.stats.steps_fault:
            problems.append(
                f"{self.stats.steps_fault} step(s) faulted, last {self.stats.last_fault}"
            )
        if not problems:
            return 0, ""
        return 1, "commanded travel not executed: " + "; ".join(problems)

    def status(self) -> dict[str, Any]:
        s = self.stats
        return {
            "steps_sent": s.steps_sent,
            "combined_sent": s.combined_sent,
            "steps_done": s.steps_done,
            "steps_rejected": s.steps_rejected,
            "steps_fault": s.steps_fault,
            "link_outages": s.link_outages,
            "travel_mm": self.travel_mm(),
            "slave_fault": self.slave_fault,
            "clamp_closed": self.clamp_closed,
            **self._lost_fields(),
        }

    async def close(self) -> None:
        self.end_outage("SHUTDOWN")
        if self._sampling is not None:
            self._sampling.cancel()
            await asyncio.gather(self._sampling, return_exceptions=True)
        await self.motion.close()
        if self.step_log is not None:
            self.step_log.close()
