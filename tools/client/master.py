"""`ScriptedMaster`: a master connection that sends exactly the steps it is given (size, speed,
mode), one at a time, with heartbeats so the slave's deadman stays fed, and returns each
`StepAck`; `move` sends a combined step of both axes (rotate-on-advance) and returns its
`MoveAck`. It is the operator of the calibration's excitation and validation, and of `rcs jog`.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

from protocol.messages import (
    AckStatus,
    Axis,
    Heartbeat,
    HeartbeatAck,
    Move,
    MoveAck,
    Role,
    Step,
    StepAck,
    StepMode,
    Stop,
)
from tools.client.connection import ClientError, Connection, Target

#: positioning: within this of its goal, a step that gets no nearer ends it (see `move_to`)
STUCK_MM = 0.5


class ScriptedMaster(Connection):
    """A master that plays given steps. `position_mm` is the last measured slave position,
    `commanded_mm` the slave's commanded one (its frame: where it started the session plus the
    executed steps; on a robot that loses motion the two part)."""

    def __init__(self, target: Target, heartbeat_s: float = 0.1) -> None:
        super().__init__(target, Role.MASTER, software="rcs calibrate")
        self.heartbeat_s = heartbeat_s
        self.position_mm = math.nan
        self.commanded_mm = math.nan
        self.rotation_deg = math.nan
        self.rotation_commanded_deg = math.nan
        self._beat: asyncio.Task[None] | None = None

    async def __aenter__(self) -> ScriptedMaster:
        # the slave may not yet have seen our previous master connection close: a refusal as
        # BUSY right after one is retried for a moment
        for attempt in range(40):
            try:
                hello = await self.open()
                break
            except ClientError as exc:
                await self.close()
                if "BUSY" not in str(exc) or attempt == 39:
                    raise
                await asyncio.sleep(0.05)
        self.position_mm = hello.translation_mm
        self.commanded_mm = hello.translation_target_mm
        self.rotation_deg = hello.rotation_deg
        self.rotation_commanded_deg = hello.rotation_target_deg
        self._beat = asyncio.create_task(self._heartbeats())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._beat is not None:
            self._beat.cancel()
        await self.close()

    async def _heartbeats(self) -> None:
        while True:
            with contextlib.suppress(ClientError):
                self.send(Heartbeat(sent_ns=time.monotonic_ns()))
            await asyncio.sleep(self.heartbeat_s)

    async def step(
        self,
        delta_mm: float,
        v_mm_s: float,
        target_mm: float,
        mode: StepMode = StepMode.VARYING,
        timeout_s: float = 60.0,
        axis: Axis = Axis.TRANSLATION,
    ) -> StepAck:
        """One step of one axis (a rotation's in degrees: its `_mm` arguments hold them), its
        ack; the axis's measured and commanded positions follow it."""
        step = Step(
            axis=axis,
            mode=mode,
            delta_mu=delta_mm,
            target_mu=target_mm,
            master_v_mu_s=v_mm_s,
            master_mu=target_mm,
        )
        self.send_bytes(self.session.send_action(step))
        while True:
            msg = await self.receive((StepAck, HeartbeatAck), timeout_s)
            if isinstance(msg, StepAck):
                done = msg.status is AckStatus.DONE  # the slave's frame moves by what it executed
                if axis is Axis.ROTATION:
                    self.rotation_deg = msg.slave_after_mu
                    self.rotation_commanded_deg += msg.cmd_delta_mu if done else 0.0
                    return msg
                self.position_mm = msg.slave_after_mu
                if done:
                    self.commanded_mm += msg.cmd_delta_mu
                return msg

    async def move(
        self,
        delta_mm: float,
        v_mm_s: float,
        delta_deg: float,
        v_deg_s: float,
        *,
        timeout_s: float = 60.0,
    ) -> MoveAck:
        """One combined step: `delta_mm` of translation and `delta_deg` of rotation at once
        (rotate-on-advance), each at its own speed; targets from the slave's frame."""
        rotation_deg = self.rotation_commanded_deg
        move = Move(
            translation_mode=StepMode.VARYING,
            translation_delta_mm=delta_mm,
            translation_target_mm=self.commanded_mm + delta_mm,
            translation_v_mm_s=v_mm_s,
            master_translation_mm=self.commanded_mm + delta_mm,
            rotation_delta_deg=delta_deg,
            rotation_target_deg=rotation_deg + delta_deg,
            rotation_v_deg_s=v_deg_s,
            master_rotation_deg=rotation_deg + delta_deg,
        )
        self.send_bytes(self.session.send_action(move))
        while True:
            msg = await self.receive((MoveAck, HeartbeatAck), timeout_s)
            if isinstance(msg, MoveAck):
                self.position_mm = msg.translation_after_mm
                self.rotation_deg = msg.rotation_after_deg
                if msg.status is AckStatus.DONE:
                    self.commanded_mm += msg.translation_cmd_mm
                    self.rotation_commanded_deg += msg.rotation_cmd_deg
                return msg

    async def stop(self, reason: str) -> None:
        with contextlib.suppress(ClientError):
            self.send(Stop(reason=reason))
            await self.drain()

    async def _position_step(self, delta: float, v_mm_s: float) -> None:
        """A step towards a position, shortened so that the slave's commanded position stays
        inside its soft limits (it refuses a step that takes it past them)."""
        if self.hello is not None and math.isfinite(self.commanded_mm):
            lo, hi = self.hello.translation_min_mm, self.hello.translation_max_mm
            delta = min(max(delta, lo - self.commanded_mm), hi - self.commanded_mm)
            if delta == 0.0:
                return
        ack = await self.step(delta, math.copysign(v_mm_s, delta), self.position_mm + delta)
        if ack.status is not AckStatus.DONE:
            raise ClientError(f"positioning step refused: {ack.reason.name} {ack.detail}")

    async def move_in(self, x_mm: float, moves_n: int, v_mm_s: float, max_step_mm: float) -> None:
        """Bring the carriage towards `x_mm` in exactly `moves_n` steps (not recorded), each the
        rest of the way over the moves left, from where it was measured. The count never depends
        on how well the robot follows: two twin robots with the same noise seed then see the
        same noise draws in the run after it (the validation's common random numbers)."""
        for left in range(moves_n, 0, -1):
            err = x_mm - self.position_mm
            await self._position_step(max(-max_step_mm, min(max_step_mm, err / left)), v_mm_s)

    async def move_to(
        self,
        x_mm: float,
        v_mm_s: float,
        max_step_mm: float,
        tol_mm: float = 0.01,
        tries_n: int = 60,
    ) -> None:
        """Bring the carriage to `x_mm` (not recorded): steps towards it until within `tol_mm`.
        Each step's target is where it is meant to end, so the slave's trim adds nothing. On a
        robot whose short steps do not move (stiction, friction deep in the stroke) it stops
        where a step within `STUCK_MM` of the goal no longer gets nearer: the run then starts
        from there (a run's figures are relative to where it starts)."""
        for _ in range(tries_n):
            err = x_mm - self.position_mm
            if abs(err) <= tol_mm:
                return
            await self._position_step(max(-max_step_mm, min(max_step_mm, err)), v_mm_s)
            if abs(err) <= STUCK_MM and abs(x_mm - self.position_mm) >= abs(err) - tol_mm / 4:
                return
        raise ClientError(
            f"could not bring the carriage to {x_mm:.3f} mm "
            f"(at {self.position_mm:.3f} mm after {tries_n} steps)"
        )
