"""`AzdKdDrive`: one axis of the slave on an Oriental Motor AZD-KD, over Modbus RTU.

A move is ONE FC16 write of the direct-data block (absolute position, never resent: a lost
answer becomes a fault, never a second move), then status polls until IN-POS and READY and not
MOVE, then one read of the feedback position, which is the measured position in the ack. The
drive sleeps through most of the expected motion before polling, so the shared bus stays free
for the other axis and for STOP. Every failure becomes a `DriveFault` naming its reason.

Three transactions a step is the least the register map allows: the status (007Eh/007Fh) and
the feedback position (00CCh) are not adjacent, and reading the 80 registers between them would
cost far more line time than a second request. The status is read as its lower word alone when
every configured bit lives there (the factory default), and the first poll is timed to reach
the driver when the move should end: the trapezoid from the distance, speed and rates as
written, counted from when the trigger frame reached the driver, less the poll request's own
line time. So a step that goes as predicted costs exactly one status poll.
"""

from __future__ import annotations

import asyncio
import time

import structlog

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive, DriveFault, DriveStats, FaultReason, MoveResult
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.bus import SPIN_S, Line, ModbusBus, PortLine, spin_until
from firmware_shims.drive.azd_kd.config import AzdKdAxisConfig, AzdKdBusConfig, AzdKdConfig
from firmware_shims.drive.azd_kd.units import Trapezoid, current_permille
from protocol.messages import Axis

log = structlog.get_logger("azd_kd.drive")

#: the last part of the wait for the first poll that `sleep_until` leaves to a worker thread
#: (more than the loop's timers can overshoot: ~1.5 ms at worst here)
COARSE_S = 2e-3
#: a halt stops both axes one after the other: the first one's broadcast STOP serves both
BROADCAST_STOP_SHARED_S = 0.05
#: how long a ZHOME may take to show MOVE (or HOME-END, when already home) after its pulse
HOME_START_S = 0.05


class AzdKdDrive(Drive):
    def __init__(
        self,
        axis: Axis,
        bus: ModbusBus,
        config: AzdKdAxisConfig,
        *,
        clock: Clock,
        bits: R.BitTable | None = None,
    ) -> None:
        self.axis = axis
        self.bus = bus
        self.cfg = config
        self.device_id = config.device_id
        self.bits = bits or R.BitTable()
        self.clock = clock
        self.stats = DriveStats(extra={"device_id": config.device_id})
        self._open = False
        self._command_steps: int | None = None  # None: unknown (start-up, after stop/fault)
        self._feedback_steps: int | None = None
        self._stop_requested = False

    # -- lifetime -------------------------------------------------------------------------------
    async def open(self) -> None:
        await self.bus.acquire()
        self._open = True
        self.stats.extra["port"] = self.bus.port
        try:
            word = await self._status()
            await self._sync_command()
        except DriveFault:
            await self.close()
            raise
        state = self.bits.status(word)
        if state["alm_a"]:
            code = await self._alarm_code()
            log.warning(
                "drive_alarm_at_open",
                axis=self.axis.name,
                code=f"0x{code:02X}",
                name=R.alarm_name(code),
            )
        log.info("drive_open", axis=self.axis.name, device_id=self.device_id, **state)

    async def close(self) -> None:
        if self._open:
            self._open = False
            await self.bus.release()

    # -- registers ------------------------------------------------------------------------------
    async def _read32(self, address: int) -> int:
        return R.from_registers(await self.bus.read(self.device_id, address, 2, self.stats))

    async def _status(self) -> int:
        if self.bits.outputs_in_lower_word:
            return (await self.bus.read(self.device_id, R.OUTPUT_STATUS_LOWER, 1, self.stats))[0]
        return await self._read32(R.OUTPUT_STATUS) & 0xFFFFFFFF

    def step_frames(self) -> tuple[tuple[int, int], ...]:
        return step_frames(self.bits)

    async def _alarm_code(self) -> int:
        return await self._read32(R.ALARM_CODE)

    async def _sync_command(self) -> None:
        self._command_steps = await self._read32(R.COMMAND_POSITION)
        self._feedback_steps = await self._read32(R.FEEDBACK_POSITION)

    async def _pulse_input(self, bit: int) -> None:
        """An input bit on, then off (STOP, ALM-RST). Idempotent, so it may be resent."""
        await self.bus.write(self.device_id, R.INPUT_COMMAND, [0, 1 << bit], self.stats, retries=1)
        await self.bus.write(self.device_id, R.INPUT_COMMAND, [0, 0], self.stats, retries=1)

    async def read_state(self) -> dict[str, object]:
        """Status bits by name, the alarm named, both positions: for `rcs drive status`."""
        state: dict[str, object] = dict(self.bits.status(await self._status()))
        code = await self._alarm_code()
        await self._sync_command()
        assert self._command_steps is not None and self._feedback_steps is not None
        state.update(
            alarm_code=code,
            alarm=R.alarm_name(code),
            command_steps=self._command_steps,
            feedback_steps=self._feedback_steps,
            command_mu=self.cfg.to_mu(self._command_steps),
            feedback_mu=self.cfg.to_mu(self._feedback_steps),
        )
        if code:
            state["hint"] = R.alarm_hint(code)
        return state

    # -- Drive ----------------------------------------------------------------------------------
    async def read_position_mu(self) -> float:
        self._feedback_steps = await self._read32(R.FEEDBACK_POSITION)
        return self.cfg.to_mu(self._feedback_steps)

    async def _position_or_none(self) -> float | None:
        try:
            return await self.read_position_mu()
        except DriveFault:
            return None

    async def move_absolute(self, target_mu: float, speed_mu_s: float) -> MoveResult:
        cfg = self.cfg
        if not speed_mu_s > 0:
            raise DriveFault(FaultReason.SPEED_OUT_OF_RANGE, f"speed {speed_mu_s}")
        if self._command_steps is None or self._feedback_steps is None:
            await self._sync_command()
        assert self._command_steps is not None and self._feedback_steps is not None
        target_steps = cfg.to_steps(target_mu)
        u_steps = target_steps - self._command_steps
        expected_feedback = self._feedback_steps + u_steps
        speed_hz, rate, stop_rate = (
            cfg.speed_hz(speed_mu_s),
            cfg.rate_hz_s(cfg.accel_mu_s2),
            cfg.rate_hz_s(cfg.decel_mu_s2),
        )
        # the profile the driver will run: from the values as written (whole Hz), in steps
        expected_s = Trapezoid(u_steps, speed_hz, rate, stop_rate).duration
        block = R.direct_block(
            op_type=R.OP_ABSOLUTE,
            position_steps=target_steps,
            speed_hz=speed_hz,
            rate_hz_s=rate,
            stop_rate_hz_s=stop_rate,
            current_permille=current_permille(cfg.current_pct),
        )
        bus_s0 = self.stats.extra.get("bus_s", 0.0)
        self.stats.moves += 1
        self._stop_requested = False
        t0 = self.clock.now()
        self._command_steps = None  # unknown until the drive confirms the move
        await self.bus.write(self.device_id, R.DIRECT_BLOCK, block, self.stats, retries=0)
        self._command_steps = target_steps
        timeout_s = expected_s * cfg.timeout_factor + cfg.timeout_margin_s
        if expected_s > 0:  # no point polling while it surely moves
            # the move started when the trigger's last byte reached the driver; the poll is
            # read when its own request has crossed the line (both in wall time on the bus)
            frames = self.step_frames()
            scale = self.clock.time_scale
            poll_wall = (
                self.bus.sent_at + self.bus.wire_s(frames[0][0] - frames[1][0]) + expected_s / scale
            )
            await sleep_until(poll_wall)
        seen_move = False
        while True:
            state = self.bits.status(await self._status())
            elapsed = self.clock.now() - t0
            if self._stop_requested:
                self._command_steps = None
                raise DriveFault(
                    FaultReason.STOPPED,
                    "stopped during the move",
                    position_mu=await self._position_or_none(),
                )
            if state["alm_a"]:
                await self._raise_alarm(target_mu)
            if state["move"]:
                seen_move = True
            elif state["in_pos"] and state["ready"] and (seen_move or elapsed >= expected_s):
                break
            elif not state["ready"] and not seen_move and elapsed >= expected_s:
                self._command_steps = None
                raise DriveFault(
                    FaultReason.DRIVE_NOT_READY,
                    f"drive {self.device_id} not READY and did not move ({_flags(state)})",
                    hint="check the STOP input, motor excitation (C-ON) and SYS-BSY",
                    position_mu=await self._position_or_none(),
                )
            if elapsed > timeout_s:
                self._command_steps = None
                raise DriveFault(
                    FaultReason.MOVE_TIMEOUT,
                    f"move to {target_mu:.4f} not complete after {elapsed:.3f} s "
                    f"(expected {expected_s:.3f} s; {_flags(state)})",
                    hint="the carriage is blocked or the rates are wrong; stop and check",
                    position_mu=await self._position_or_none(),
                )
            await asyncio.sleep(cfg.poll_interval_s)
        feedback_mu = await self.read_position_mu()
        error_mu = cfg.to_mu(self._feedback_steps - expected_feedback)
        if abs(error_mu) > cfg.tolerance_mu:
            raise DriveFault(
                FaultReason.POSITION_MISMATCH,
                f"feedback {feedback_mu:.4f} is {error_mu:+.4f} off the move's expected end "
                f"(tolerance {cfg.tolerance_mu})",
                hint="steps lost or the carriage slipped: re-home before continuing",
                position_mu=feedback_mu,
            )
        return MoveResult(
            feedback_mu, self.clock.now() - t0, self.stats.extra.get("bus_s", 0.0) - bus_s0
        )

    async def _raise_alarm(self, target_mu: float) -> None:
        code = await self._alarm_code()
        self.stats.alarms += 1
        self.stats.extra["last_alarm"] = f"0x{code:02X} {R.alarm_name(code)}"
        self._command_steps = None
        raise DriveFault(
            FaultReason.DRIVE_ALARM,
            f"alarm 0x{code:02X} ({R.alarm_name(code)}) during the move to {target_mu:.4f}",
            alarm_code=code,
            hint=R.alarm_hint(code),
            position_mu=await self._position_or_none(),
        )

    async def stop(self) -> None:
        """STOP to every driver on the bus in one broadcast frame (unless one just went out:
        the other axis' stop of the same halt), then to this one by id, which confirms it."""
        self._stop_requested = True
        if not self._open:
            return
        self._command_steps = None
        try:
            if not self.bus.broadcast_recent(BROADCAST_STOP_SHARED_S):
                for word in (1 << self.bits.stop, 0):
                    await self.bus.broadcast(R.INPUT_COMMAND, [0, word], self.stats)
        finally:  # whatever became of the broadcast, the addressed STOP still goes
            await self._pulse_input(self.bits.stop)

    async def reset_alarm(self) -> None:
        self._command_steps = None
        await self._pulse_input(self.bits.alm_rst)

    # -- bring-up operations: rcs drive jog / home / zero (the caller bounds the targets) --------
    async def jog(self, distance_mu: float, speed_mu_s: float) -> MoveResult:
        """Move `distance_mu` from the measured position: one absolute move, like a step (a lost
        answer is a fault, never a second move)."""
        start_mu = await self.read_position_mu()
        return await self.move_absolute(start_mu + distance_mu, speed_mu_s)

    async def home(self, timeout_s: float = 30.0) -> float:
        """ZHOME: the driver's own high-speed return to its home (the position P-PRESET set), at
        its ZHOME speed and rate parameters. Waits for the end of the motion; returns the
        measured position."""
        await self._require_idle("return to home")
        self.stats.moves += 1
        self._stop_requested = False
        self._command_steps = None
        await self._pulse_input(self.bits.zhome)  # starts on the rising edge; absolute, so a
        t0 = self.clock.now()  # resent pulse goes to the same place
        seen_move = False
        while True:
            state = self.bits.status(await self._status())
            elapsed = self.clock.now() - t0
            if self._stop_requested:
                raise DriveFault(
                    FaultReason.STOPPED,
                    "stopped during the return to home",
                    position_mu=await self._position_or_none(),
                )
            if state["alm_a"]:
                await self._homing_failed(state, seen_move)
            if state["move"]:
                seen_move = True
            elif state["home_end"] and state["in_pos"] and state["ready"]:
                if await self._alarm_code():
                    await self._homing_failed(state, seen_move)
                break  # the driver says the return to home ended
            elif not state["move"] and (seen_move or elapsed >= HOME_START_S):
                await self._homing_failed(state, seen_move)
            if elapsed > timeout_s:
                raise DriveFault(
                    FaultReason.MOVE_TIMEOUT,
                    f"return to home not complete after {elapsed:.1f} s ({_flags(state)})",
                    hint="check the ZHOME speed parameters and that nothing blocks the carriage",
                    position_mu=await self._position_or_none(),
                )
            await asyncio.sleep(self.cfg.poll_interval_s)
        await self._sync_command()
        assert self._feedback_steps is not None
        return self.cfg.to_mu(self._feedback_steps)

    async def _homing_failed(self, state: dict[str, bool], seen_move: bool) -> None:
        """The motion ended (or never began) without HOME-END: say what the driver shows."""
        code = await self._alarm_code()
        self._command_steps = None
        if code:
            self.stats.alarms += 1
            why = f"alarm 0x{code:02X} ({R.alarm_name(code)})"
            hint = R.alarm_hint(code)
        elif seen_move:
            why = f"the motion ended without HOME-END ({_flags(state)})"
            hint = (
                "something stopped the return to home; check that HOME-END is assigned to "
                f"output bit {self.bits.home_end} (or set [drive.bits] home_end) and retry"
            )
        else:
            why = f"the driver did not start it ({_flags(state)})"
            hint = "check ZHOME's input assignment, the STOP input and the alarm, then retry"
        raise DriveFault(
            FaultReason.DRIVE_ALARM if code else FaultReason.DRIVE_NOT_READY,
            f"return to home failed on drive {self.device_id}: {why}",
            alarm_code=code,
            hint=hint,
            position_mu=await self._position_or_none(),
        )

    async def home_position_mu(self) -> float:
        """Where ZHOME goes: the preset position parameter."""
        return self.cfg.to_mu(await self._read32(R.PRESET_POSITION))

    async def preset_position(self, position_mu: float = 0.0) -> tuple[float, float]:
        """P-PRESET: the present position becomes `position_mu` (and the home of ZHOME). The AZ
        keeps it in its ABZO sensor across power cycles. Returns (before, after) positions."""
        await self._require_idle("position preset")
        before_mu = await self.read_position_mu()
        await self.bus.write(
            self.device_id,
            R.PRESET_POSITION,
            R.to_registers(self.cfg.to_steps(position_mu)),
            self.stats,
            retries=1,
        )
        for value in (0, 1):  # a maintenance command runs on 0 → 1
            await self.bus.write(self.device_id, R.P_PRESET, [0, value], self.stats, retries=1)
        self._command_steps = None
        await self._sync_command()
        assert self._feedback_steps is not None
        return before_mu, self.cfg.to_mu(self._feedback_steps)

    async def _require_idle(self, what: str) -> None:
        state = self.bits.status(await self._status())
        if state["move"] or state["alm_a"] or not state["ready"]:
            raise DriveFault(
                FaultReason.DRIVE_NOT_READY,
                f"drive {self.device_id} is not idle for the {what} ({_flags(state)})",
                hint="wait for the motion to end, or clear the alarm (rcs drive "
                "reset) after checking the robot",
            )


async def sleep_until(wall_t: float) -> None:
    """Until `wall_t` (time.monotonic), never sooner. The loop's own timers wake 0.9 ms late at
    p50 here (epoll counts whole milliseconds, rounded up), which would hold every first poll
    back that long: so the loop sleeps until `COARSE_S` before, a worker thread (the loop stays
    free) until `SPIN_S` before, and the last ≤ 0.25 ms is a bounded spin."""
    left = wall_t - time.monotonic()
    if left > COARSE_S:
        await asyncio.sleep(left - COARSE_S)
        left = wall_t - time.monotonic()
    if left > SPIN_S:
        await asyncio.get_running_loop().run_in_executor(None, time.sleep, left - SPIN_S)
    spin_until(wall_t)


def step_frames(bits: R.BitTable) -> tuple[tuple[int, int], ...]:
    """(request, reply) characters of one step that completes as predicted: the trigger write,
    one status poll, the feedback read — the least the register map allows, and the figure
    `rcs bench bus` and `rcs bench tracking` measure against."""
    status_regs = 1 if bits.outputs_in_lower_word else 2
    return (
        R.write_frame_bytes(R.DIRECT_COUNT),
        R.read_frame_bytes(status_regs),
        R.read_frame_bytes(2),
    )


def _flags(state: dict[str, bool]) -> str:
    return " ".join(name.upper().replace("_", "-") for name, on in state.items() if on) or "none"


def azd_kd_drives(
    config: AzdKdBusConfig, line: Line, parity: str, clock: Clock
) -> dict[Axis, Drive]:
    """Translation and rotation as two device ids on one bus over `line`."""
    bus = ModbusBus(
        line,
        baudrate=config.baudrate,
        parity=parity,
        stopbits=config.stopbits,
        timeout_s=config.timeout_s,
        read_retries=config.read_retries,
        frame_gap_s=config.frame_gap_s,
        broadcast_gap_s=config.broadcast_gap_s,
    )
    return {
        Axis.TRANSLATION: AzdKdDrive(
            Axis.TRANSLATION, bus, config.translation, clock=clock, bits=config.bits
        ),
        Axis.ROTATION: AzdKdDrive(
            Axis.ROTATION, bus, config.rotation, clock=clock, bits=config.bits
        ),
    }


def build_azd_kd_drives(config: AzdKdConfig, clock: Clock) -> dict[Axis, Drive]:
    """The "azd_kd" backend: the real drivers on an RS485 port."""
    return azd_kd_drives(config, PortLine(config.port), config.parity, clock)
