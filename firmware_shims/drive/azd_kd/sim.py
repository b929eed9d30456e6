"""A register-level simulated AZD-KD: a pymodbus serial server on one end of a pty pair, so the real
client code (and mbpoll) talk to it byte for byte.

Each device id is one `SimAzdKd`: the registers of `registers.SIM_BLOCKS`, served by a pymodbus
`SimDevice` whose `action` hook runs on every access (overriding `setValues` on a datablock is
never called in pymodbus 3.16). The carriage moves over simulated time
(`firmware_shims.daemon.clock`): state is brought up to date lazily at each access, so no task
ticks in the background. A direct-data trigger asks the plant model how far the carriage really
goes (each axis's section of the plant file: the default robot for translation; the rotation
ideal unless the file has a rotation section, docs/analysis.md) and moves it along a
trapezoidal profile at the written speed and rates. Travel beyond the stroke stops at the end and
raises hardware overtravel (0x66). As the device: broadcast (id 0) is executed by every driver
and answered by none, an absent id gets silence, RTU framing is kept on receive (`SimLine`'s
`rtu.RtuReceiver`), every reply waits the transmission waiting time, HOME-END follows ZHOME and
P-PRESET, negative triggers update the running operation, STOP decelerates at the stop rate
(docs/slave-hardware.md). Faults are injected on demand per device: no answer, a corrupted CRC,
an exception code, an alarm in the middle of the next move."""

from __future__ import annotations

import asyncio
import contextlib
import enum
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import structlog
from pymodbus import FramerType
from pymodbus.constants import ExcCodes
from pymodbus.pdu import ModbusPDU
from pymodbus.server import ModbusSerialServer
from pymodbus.server.requesthandler import ServerRequestHandler
from pymodbus.simulator import DataType, SimData, SimDevice

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive
from firmware_shims.drive.azd_kd import registers as R
from firmware_shims.drive.azd_kd.config import AzdKdSimConfig
from firmware_shims.drive.azd_kd.drive import azd_kd_drives
from firmware_shims.drive.azd_kd.units import AxisUnits, Deceleration, Trapezoid
from firmware_shims.serial_line import char_time_s
from firmware_shims.serial_line.rtu import RtuReceiver, silences_s
from firmware_shims.serial_line.sim_pty import PtyPair, RelayPty, link_end, make_pty_pair
from firmware_shims.world.plant import PlantSpec, baseline_plant
from firmware_shims.world.plant.sensing import FeedbackSees, MotorSide
from firmware_shims.world.reality import Motions
from protocol.messages import Axis

log = structlog.get_logger("azd_kd.sim")

#: how long the client lets go of the GIL after each write to an in-process relay, so the relay
#: thread, woken by the bytes, reads them at once (a timed sleep lasts ~50 µs more than asked)
HANDOFF_S = 20e-6
ALARM_OVERTRAVEL = 0x66
#: how far past a stroke end a move may be computed to stop and still be at the end (float
#: rounding of clock times; far below a step)
STROKE_TOLERANCE_MU = 1e-6
#: the stored direct-data field a negative trigger updates in the running operation (public
#: AZ libraries: −1 current … −7 data No.), as register offsets in the block
NEGATIVE_TRIGGER_FIELD = {-1: 12, -2: 10, -3: 8, -4: 6, -5: 4, -6: 2, -7: 0}
ALARM_OPERATION_DATA = 0x70
ALARM_OVERLOAD = 0x30


class Fault(enum.Enum):
    NO_ANSWER = "no_answer"  # the request is executed, the answer never sent
    BAD_CRC = "bad_crc"  # the answer is sent with its CRC corrupted
    EXCEPTION = "exception"  # the request is refused with an exception code
    ALARM_MID_MOVE = "alarm_mid_move"  # the next move stops half-way with an alarm
    STALL = "stall"  # the next move crawls (a blocked carriage that raises no alarm)


@dataclass
class _Injection:
    fault: Fault
    count: int
    skip: int
    code: int


@dataclass
class SimAxis:
    """One simulated driver on the bus."""

    device_id: int
    units: AxisUnits = field(default_factory=AxisUnits)
    plant: PlantSpec = field(default_factory=lambda: baseline_plant(0.0))
    seed: int | None = 0
    start_mu: float = 0.0
    stroke_mu: tuple[float, float] = (-math.inf, math.inf)
    bits: R.BitTable = field(default_factory=R.BitTable)
    # the driver's own ZHOME operating speed and rates (parameters the client never writes)
    home_speed_hz: int = 5000
    home_rate_hz_s: int = 30000
    feedback_sees: FeedbackSees = "carriage"  # what 0x00CC reads (world/plant/sensing.py)


@dataclass
class _Move:
    t0: float
    start_mu: float
    travel_mu: float  # what the carriage really covers (plant, clamped to the stroke)
    profile: Trapezoid | Deceleration  # the commanded move's timing, in machine units
    alarm_at: float | None  # absolute time of an alarm that stops the move, if any
    alarm_code: int = 0
    command_start_steps: float = 0.0  # the command position when the profile began
    homing: bool = False  # a ZHOME: HOME-END comes on when it ends as planned
    start_lost_mu: float = 0.0  # the mechanism's lost motion when the move began
    lost_travel_mu: float = 0.0  # and what the move adds to it

    @property
    def t_end(self) -> float:
        return self.t0 + self.profile.duration

    def _fraction(self, t: float) -> float:
        commanded = self.profile.distance
        return self.profile.travelled(t - self.t0) / commanded if commanded else 1.0

    def position(self, t: float) -> float:
        return self.start_mu + self.travel_mu * self._fraction(t)

    def lost(self, t: float) -> float:
        return self.start_lost_mu + self.lost_travel_mu * self._fraction(t)


class SimAzdKd:
    """The driver behind one device id."""

    def __init__(self, axis: SimAxis, clock: Clock, motions: Motions | None = None) -> None:
        """`motions`: the world this driver's axis shares with the others on the bus."""
        self.axis = axis
        self.clock = clock
        self.k = axis.units.steps_per_mu
        self.plant = axis.plant.simulator(axis.seed)
        self.plant.reset(axis.start_mu)
        self.motions = motions or Motions()
        self.motions.attach(self.plant, axis.device_id)
        self.carriage_mu = axis.start_mu
        self.motor = MotorSide(axis.plant, axis.seed, axis.feedback_sees)
        self.lost_mu = 0.0  # the mechanism's lost motion: carriage − what the motor's sensor reads
        self.command_steps = axis.units.to_steps(axis.start_mu)
        self.alarm_code = 0
        self.move: _Move | None = None
        self.inputs = 0
        self.alarm_reset_reg = 0
        self.moves_n = 0
        self.pending_alarm: int = 0  # injected: next move alarms half-way with this code
        self.pending_stall = False  # injected: next move runs 1000 times slower
        self.preset_steps = 0  # parameter "preset position": the coordinate P-PRESET assigns
        self.p_preset_reg = 0
        self.presets_n = 0
        self.home_end = False  # HOME-END output: after a ZHOME or P-PRESET, until the next move
        self.running_block: list[int] | None = None  # the direct data of the running operation
        self.device = SimDevice(
            id=axis.device_id,
            simdata=[
                SimData(start, count=n, datatype=DataType.REGISTERS, readonly=start in R.READ_ONLY)
                for start, n in R.SIM_BLOCKS
            ],
            action=self._action,
        )
        self.exception_code: int = 0  # set by the server for the current request

    # -- state ----------------------------------------------------------------------------------
    @property
    def feedback_steps(self) -> int:
        """Feedback position (0x00CC): the motor's sensor, short of the carriage by the lost
        motion (none unless the axis is built with `feedback_sees="motor"`)."""
        return round((self.carriage_mu - self.lost_mu) * self.k)

    def carriage_at(self, t: float) -> float:
        """Where the carriage is at `t` (what an external scale on it reads)."""
        self.update(t)
        return self.carriage_mu

    def _at_rest(self) -> None:
        """The plant (and its motor-side twin) start again from where the axis stopped."""
        self.plant.reset(self.carriage_mu)
        self.motor.reset(self.carriage_mu - self.lost_mu)

    def update(self, now: float) -> None:
        """Advance the carriage to `now`."""
        move = self.move
        if move is None:
            return
        if move.alarm_at is not None and now >= move.alarm_at:
            self.carriage_mu = move.position(move.alarm_at)
            self.lost_mu = move.lost(move.alarm_at)
            if move.alarm_code == ALARM_OVERTRAVEL:  # stopped at the end, not a hair past it
                lo, hi = self.axis.stroke_mu
                c = self.carriage_mu
                self.carriage_mu = lo if abs(c - lo) < abs(c - hi) else hi
            self._halt(alarm=move.alarm_code)
        elif now >= move.t_end:
            self.carriage_mu = move.start_mu + move.travel_mu
            self.lost_mu = move.start_lost_mu + move.lost_travel_mu
            self.move = None
            self.home_end = move.homing
        else:
            self.carriage_mu = move.position(now)
            self.lost_mu = move.lost(now)

    def present_command_steps(self, now: float) -> int:
        """Command position (0x00C6): where the profile has got to, not the move's target."""
        move = self.move
        if move is None:
            return self.command_steps
        return round(move.command_start_steps + move.profile.travelled(now - move.t0) * self.k)

    def _halt(self, alarm: int = 0) -> None:
        """Stop where the carriage is; the command follows it (as after STOP or an alarm)."""
        self.move = None
        self.motions.end(self.axis.device_id, self.clock.now())
        self.command_steps = self.feedback_steps
        self._at_rest()
        if alarm:
            self.alarm_code = alarm
            log.info(
                "sim_alarm",
                device_id=self.axis.device_id,
                code=f"0x{alarm:02X}",
                name=R.alarm_name(alarm),
                position_mu=round(self.carriage_mu, 4),
            )

    def status_word(self) -> int:
        moving = self.move is not None
        stop_held = bool(self.inputs >> self.axis.bits.stop & 1)
        return self.axis.bits.word(
            ready=not moving and not self.alarm_code and not stop_held,
            alm_a=bool(self.alarm_code),
            move=moving,
            in_pos=not moving,
            home_end=self.home_end and not moving,
        )

    def _launch(
        self,
        now: float,
        profile: Trapezoid | Deceleration,
        travel_mu: float,
        *,
        lost_mu: float = 0.0,
        alarm_at: float | None = None,
        alarm_code: int = 0,
        homing: bool = False,
    ) -> None:
        """Run `profile` from the present position (the carriage covers `travel_mu`): stops at
        a stroke end with hardware overtravel."""
        command_start = self.present_command_steps(now)
        lo, hi = self.axis.stroke_mu
        end = self.carriage_mu + travel_mu
        if not lo - STROKE_TOLERANCE_MU <= end <= hi + STROKE_TOLERANCE_MU:
            bound = min(max(end, lo), hi)
            frac = max(0.0, (bound - self.carriage_mu) / travel_mu) if travel_mu else 0.0
            at = now + profile.time_at(frac * profile.distance)
            if alarm_at is None or at < alarm_at:
                alarm_at, alarm_code = at, ALARM_OVERTRAVEL
        self.home_end = False
        self.move = _Move(
            now,
            self.carriage_mu,
            travel_mu,
            profile,
            alarm_at,
            alarm_code,
            command_start,
            homing,
            start_lost_mu=self.lost_mu,
            lost_travel_mu=lost_mu,
        )
        if profile.duration == 0.0 and alarm_at is None:
            self.carriage_mu += travel_mu
            self.lost_mu += lost_mu
            self.move = None
            self.home_end = homing

    def _decelerate(self, now: float) -> None:
        """STOP: from the present speed to rest at the running operation's stop rate."""
        move = self.move
        assert move is not None
        speed = move.profile.speed_at(now - move.t0)
        block = self.running_block or []
        stop_rate = R.from_registers(block, 10) if block else self.axis.home_rate_hz_s
        distance = move.profile.distance
        ratio = move.travel_mu / distance if distance else 1.0
        lost_ratio = move.lost_travel_mu / distance if distance else 0.0
        command = self.present_command_steps(now)
        self.move = None
        self._at_rest()
        if speed == 0.0 or stop_rate <= 0:
            self.command_steps = self.feedback_steps
            return
        profile = Deceleration(speed, stop_rate / self.k)
        self.command_steps = command
        self._launch(now, profile, profile.distance * ratio, lost_mu=profile.distance * lost_ratio)
        self.command_steps = round(command + profile.distance * self.k)

    def _start_move(self, block: list[int], *, homing: bool = False) -> None:
        op_type = R.from_registers(block, 2)
        position = R.from_registers(block, 4)
        speed_hz = R.from_registers(block, 6)
        rate = R.from_registers(block, 8)
        stop_rate = R.from_registers(block, 10)
        now = self.clock.now()
        if self.move is not None:  # a new trigger mid-move starts from where the carriage is
            self.carriage_mu = self.move.position(now)
            self.lost_mu = self.move.lost(now)
            command = self.present_command_steps(now)
            self._halt()
            self.command_steps = command
        if self.alarm_code or self.inputs >> self.axis.bits.stop & 1:
            log.info(
                "sim_move_refused",
                device_id=self.axis.device_id,
                alarm=self.alarm_code,
                inputs=self.inputs,
            )
            return
        if (
            speed_hz <= 0
            or rate <= 0
            or stop_rate <= 0
            or op_type not in (R.OP_ABSOLUTE, R.OP_INCREMENTAL_COMMAND, R.OP_INCREMENTAL_FEEDBACK)
        ):
            self._halt(alarm=ALARM_OPERATION_DATA)
            return
        target = {
            R.OP_ABSOLUTE: position,
            R.OP_INCREMENTAL_COMMAND: self.command_steps + position,
            R.OP_INCREMENTAL_FEEDBACK: self.feedback_steps + position,
        }[op_type]
        u_mu = (target - self.command_steps) / self.k
        v_mu_s = speed_hz / self.k
        slow = 1000.0 if self.pending_stall else 1.0
        self.pending_stall = False
        profile = Trapezoid(u_mu, v_mu_s / slow, rate / self.k / slow, stop_rate / self.k / slow)
        self.moves_n += 1
        v_signed = math.copysign(v_mu_s, u_mu) if u_mu else 0.0
        self.motions.begin(self.axis.device_id, now, now + profile.duration)
        travel = self.plant.step(u_mu, v_signed)
        lost = self.motor.step(u_mu, v_signed, travel)
        alarm_at: float | None = None
        alarm_code = 0
        if self.pending_alarm and profile.duration > 0:
            alarm_at, alarm_code = now + profile.duration / 2.0, self.pending_alarm
            self.pending_alarm = 0
        self.running_block = list(block)
        self._launch(
            now,
            profile,
            travel,
            lost_mu=lost,
            alarm_at=alarm_at,
            alarm_code=alarm_code,
            homing=homing,
        )
        self.command_steps = target

    def _retrigger(self, trigger: int, written: list[int]) -> None:
        """A negative trigger: the one field it names goes into the running operation (which
        carries on from where it is, to its target); at rest nothing starts."""
        if self.move is None or self.running_block is None:
            return
        block = list(self.running_block)
        i = NEGATIVE_TRIGGER_FIELD[trigger]
        block[i : i + 2] = written[i : i + 2]
        if i != 4:  # the target stays where the running operation was going
            block[2:4] = R.to_registers(R.OP_ABSOLUTE)
            block[4:6] = R.to_registers(self.command_steps)
        homing = self.move.homing
        self._start_move(block, homing=homing)

    def _inputs(self, word: int) -> None:
        bits = self.axis.bits
        rising = word & ~self.inputs
        self.inputs = word
        if rising >> bits.stop & 1 and self.move is not None:
            now = self.clock.now()
            self.update(now)
            if self.move is not None:
                self._decelerate(now)
                log.info(
                    "sim_stopped",
                    device_id=self.axis.device_id,
                    position_mu=round(self.carriage_mu, 4),
                )
        if rising >> bits.alm_rst & 1:
            self.reset_alarm()
        if rising >> bits.zhome & 1:
            self.start_home()

    def start_home(self) -> None:
        """ZHOME: an absolute positioning to the home coordinate at the ZHOME parameters."""
        if self.move is not None:
            log.info("sim_home_refused", device_id=self.axis.device_id, why="moving")
            return
        a = self.axis
        self._start_move(
            R.direct_block(
                op_type=R.OP_ABSOLUTE,
                position_steps=self.preset_steps,
                speed_hz=a.home_speed_hz,
                rate_hz_s=a.home_rate_hz_s,
                stop_rate_hz_s=a.home_rate_hz_s,
                current_permille=1000,
            ),
            homing=True,
        )

    def preset(self) -> None:
        """P-PRESET: the present position becomes the preset coordinate (command and feedback);
        the carriage does not move, so the stroke's ends move in the new coordinates."""
        if self.move is not None:
            log.info("sim_preset_refused", device_id=self.axis.device_id, why="moving")
            return
        new_mu = self.preset_steps / self.k
        shift = new_mu - (self.carriage_mu - self.lost_mu)
        lo, hi = self.axis.stroke_mu
        self.axis.stroke_mu = (lo + shift, hi + shift)
        self.carriage_mu = new_mu + self.lost_mu  # the feedback reads the preset coordinate
        self.command_steps = self.preset_steps
        self._at_rest()
        self.presets_n += 1
        self.home_end = True
        log.info("sim_position_preset", device_id=self.axis.device_id, position_mu=round(new_mu, 4))

    def reset_alarm(self) -> None:
        if self.alarm_code and self.move is None:
            log.info("sim_alarm_reset", device_id=self.axis.device_id, code=self.alarm_code)
            self.alarm_code = 0

    # -- the Modbus side ------------------------------------------------------------------------
    def _refresh(self, regs: list[int], base: int) -> None:
        def put(address: int, value: int) -> None:
            regs[address - base : address - base + 2] = R.to_registers(value)

        put(R.OUTPUT_STATUS, self.status_word())
        put(R.ALARM_CODE, self.alarm_code)
        put(R.COMMAND_POSITION, self.present_command_steps(self.clock.now()))
        put(R.FEEDBACK_POSITION, self.feedback_steps)

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        if function_code not in R.FUNCTION_CODES:  # only what the driver documents
            return ExcCodes.ILLEGAL_FUNCTION
        if self.exception_code:
            code, self.exception_code = self.exception_code, 0
            return ExcCodes(code)
        self.update(self.clock.now())
        if values is not None:
            new = [int(v) for v in values]
            end = address + len(new)

            def written(reg: int) -> bool:
                return address <= reg < end

            if written(R.DIRECT_TRIGGER) or written(R.DIRECT_TRIGGER + 1):
                lo = R.DIRECT_BLOCK - start_address
                block = registers[lo : lo + R.DIRECT_COUNT]
                for i, v in enumerate(new):
                    if R.DIRECT_BLOCK <= address + i < R.DIRECT_BLOCK + R.DIRECT_COUNT:
                        block[address + i - R.DIRECT_BLOCK] = v
                trigger = R.from_registers(block, 14)
                if trigger in NEGATIVE_TRIGGER_FIELD:
                    self._retrigger(trigger, block)
                elif trigger > 0:
                    self._start_move(block)
                if trigger:
                    for reg in (R.DIRECT_TRIGGER, R.DIRECT_TRIGGER + 1):
                        if written(reg):  # the trigger reads back 0 once reflected
                            values[reg - address] = 0  # type: ignore[call-overload]
            if written(R.INPUT_COMMAND + 1) or written(R.INPUT_COMMAND):
                current = R.from_registers(registers, R.INPUT_COMMAND - start_address) & 0xFFFFFFFF
                word = [current >> 16, current & 0xFFFF]
                for reg in (R.INPUT_COMMAND, R.INPUT_COMMAND + 1):
                    if written(reg):
                        word[reg - R.INPUT_COMMAND] = new[reg - address]
                self._inputs((word[0] << 16) | word[1])
            if written(R.PRESET_POSITION) or written(R.PRESET_POSITION + 1):
                words = registers[
                    R.PRESET_POSITION - start_address : R.PRESET_POSITION - start_address + 2
                ]
                for reg in (R.PRESET_POSITION, R.PRESET_POSITION + 1):
                    if written(reg):
                        words[reg - R.PRESET_POSITION] = new[reg - address]
                self.preset_steps = R.from_registers(words)
            if written(R.P_PRESET + 1):
                value = new[R.P_PRESET + 1 - address]
                if value == 1 and self.p_preset_reg == 0:
                    self.preset()
                self.p_preset_reg = value
            if written(R.ALARM_RESET + 1):
                value = new[R.ALARM_RESET + 1 - address]
                if value == 1 and self.alarm_reset_reg == 0:
                    self.reset_alarm()
                self.alarm_reset_reg = value
        self._refresh(registers, start_address)
        return None


class _DriverPort(ServerRequestHandler):
    """pymodbus' request handler, answering sooner: the request runs as a task made directly
    (pymodbus goes through `run_coroutine_threadsafe`: a self-pipe wake-up, one more loop
    turn), and the answer goes to `transmit` (the driver's transmitter on the emulated line)
    when one is given, else is written to the port at once (pymodbus would wait for the loop's
    next turn). How soon the answer may reach the line is the line's business (its
    turnaround)."""

    def __init__(
        self, owner: ModbusSerialServer, transmit: Callable[[bytes], None] | None, **kw: object
    ) -> None:
        super().__init__(owner, **kw)
        self.transmit = transmit
        self._tasks: set[asyncio.Task[None]] = set()

    def handle_later(self) -> None:
        task = self.loop.create_task(self.handle_request())
        self._tasks.add(task)  # a reference until it ends, as asyncio asks
        task.add_done_callback(self._tasks.discard)

    def send(self, data: bytes, addr: tuple[str, int] | None = None) -> None:
        if self.transmit is None:
            transport = self.transport
            super().send(data, addr)
            ready = getattr(transport, "intern_write_ready", None)
            if data and ready is not None:  # pymodbus' own write routine, now
                ready()
            return
        self.recv_buffer = b""  # as pymodbus' send: what came before the answer is stale
        self.transmit(data)  # empty when a fault drops the answer: nothing goes out


class _DriverServer(ModbusSerialServer):
    """The serial server with `_DriverPort` handlers."""

    def __init__(self, *args: object, transmit: Callable[[bytes], None] | None, **kw: object):
        super().__init__(*args, **kw)  # type: ignore[arg-type]
        self._transmit = transmit

    def callback_new_connection(self) -> _DriverPort:
        return _DriverPort(
            self,
            self._transmit,
            trace_packet=self.trace_packet,
            trace_pdu=self.trace_pdu,
            trace_connect=self.trace_connect,
        )


class SimAzdKdServer:
    """Simulated drivers on one serial port (one RS485 bus), with fault injection and request
    counts (so tests can prove that nothing reached the bus)."""

    def __init__(
        self,
        axes: list[SimAxis],
        clock: Clock,
        *,
        port: str,
        baudrate: int = 115200,
        parity: str = "N",
        stopbits: int = 1,
        transmit: Callable[[bytes], None] | None = None,
    ) -> None:
        self.clock = clock
        self.transmit = transmit  # the emulated line's way in, if the answers skip the port
        motions = Motions()  # the drivers of one bus drive one robot
        self.drivers = {a.device_id: SimAzdKd(a, clock, motions) for a in axes}
        self.port = port
        self.baudrate = baudrate
        self.parity = parity
        self.stopbits = stopbits
        self.requests: Counter[int] = Counter()  # per device id
        self.writes: Counter[int] = Counter()
        self._injections: dict[int, list[_Injection]] = {}
        self._current: dict[int, Fault] = {}
        self._server: ModbusSerialServer | None = None
        self.receiver: RtuReceiver | None = None  # the line's framing gate, if it has one

    def driver(self, device_id: int) -> SimAzdKd:
        return self.drivers[device_id]

    def inject(
        self,
        device_id: int,
        fault: Fault,
        *,
        count: int = 1,
        skip: int = 0,
        code: int | None = None,
    ) -> None:
        """Apply `fault` to `count` requests (moves, for ALARM_MID_MOVE) after `skip` of them
        for this device; `code` is the exception code (default: device failure) or the alarm
        code (default: overload)."""
        if fault is Fault.ALARM_MID_MOVE:
            self.drivers[device_id].pending_alarm = ALARM_OVERLOAD if code is None else code
            return
        if fault is Fault.STALL:
            self.drivers[device_id].pending_stall = True
            return
        exc = int(ExcCodes.DEVICE_FAILURE) if code is None else code
        self._injections.setdefault(device_id, []).append(_Injection(fault, count, skip, exc))

    def clear_faults(self) -> None:
        self._injections.clear()
        self._current.clear()
        for d in self.drivers.values():
            d.pending_alarm = 0
            d.pending_stall = False
            d.exception_code = 0

    def _trace_pdu(self, sending: bool, pdu: ModbusPDU) -> ModbusPDU:
        if sending:
            return pdu
        dev = pdu.dev_id
        self.requests[dev] += 1
        if pdu.function_code in (5, 6, 15, 16, 22, 23):
            self.writes[dev] += 1
        self._current.pop(dev, None)
        for inj in self._injections.get(dev, []):
            if inj.skip:
                inj.skip -= 1
                continue
            if inj.count:
                inj.count -= 1
                if inj.fault is Fault.EXCEPTION and dev in self.drivers:
                    self.drivers[dev].exception_code = inj.code
                else:
                    self._current[dev] = inj.fault
                break
        return pdu

    def _trace_packet(self, sending: bool, data: bytes) -> bytes:
        if not sending or not data:
            return data
        fault = self._current.pop(data[0], None)
        if fault is Fault.NO_ANSWER:
            log.info("sim_fault_no_answer", device_id=data[0])
            return b""
        if fault is Fault.BAD_CRC:
            log.info("sim_fault_bad_crc", device_id=data[0])
            return data[:-1] + bytes([data[-1] ^ 0xFF])
        return data

    async def start(self) -> None:
        self._server = _DriverServer(
            [d.device for d in self.drivers.values()],
            transmit=self.transmit,
            framer=FramerType.RTU,
            port=self.port,
            baudrate=self.baudrate,
            parity=self.parity,
            stopbits=self.stopbits,
            bytesize=8,
            trace_packet=self._trace_packet,
            trace_pdu=self._trace_pdu,
            broadcast_enable=True,  # id 0: every driver executes it, none answers
        )
        await self._server.serve_forever(background=True)
        log.info("sim_azd_kd_listening", port=self.port, device_ids=sorted(self.drivers))

    async def close(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
            self._server = None


class SimLine:
    """A `bus.Line` that is a simulated bus: starts a pty pair and the simulated drivers on its
    device end, and hands the other end to the client."""

    def __init__(
        self,
        axes: list[SimAxis],
        clock: Clock,
        *,
        baudrate: int = 115200,
        byte_timing: bool = False,
        pty_kind: str = "relay",
        links: tuple[str | None, str | None] = (None, None),
        reply_delay_s: float = 0.0,
    ) -> None:
        self.axes = axes
        self.clock = clock
        self.baudrate = baudrate
        # emulate the real 8E1 line (11 bits a character), though the pty itself runs 8N1
        char_s = char_time_s(baudrate, "E") if byte_timing else 0.0
        self.char_s = char_s  # what a character really takes on this line (0: no line time)
        # the relay's client end is named only once the drivers listen, so whoever waits for
        # the name (mbpoll, a test) never writes into a line nobody reads yet
        self._client_link = links[0] if pty_kind == "relay" else None
        if self._client_link is not None:
            links = (None, links[1])
        # the drivers' receiver keeps RTU framing at the configured baud rate on an emulated
        # line (what breaks it is discarded), and ids nobody serves get silence ...
        t15_s, t35_s = silences_s(baudrate, "E")
        ids = frozenset(a.device_id for a in axes)
        self.receiver = RtuReceiver(t15_s, t35_s, serves=ids.__contains__, timing=byte_timing)
        # ... and answers no sooner than t3.5 after the request's last byte (the end of a frame
        # is known only then) plus its transmission waiting time, on an emulated line
        self.reply_delay_s = reply_delay_s
        turnaround_s = (t35_s if byte_timing else 0.0) + reply_delay_s
        self.pty: PtyPair = make_pty_pair(
            pty_kind, char_s=char_s, links=links, turnaround_s=turnaround_s, gate=self.receiver
        )
        self.server: SimAzdKdServer | None = None
        #: the relay thread shares the client's process: see `ModbusBus.handoff_s`
        self.handoff_s = HANDOFF_S if pty_kind == "relay" else 0.0

    async def open(self) -> str:
        client_end, device_end = await self.pty.start()
        # on the relay the drivers transmit straight onto the emulated line
        transmit = self.pty.transmit if isinstance(self.pty, RelayPty) else None
        self.server = SimAzdKdServer(
            self.axes, self.clock, port=device_end, baudrate=self.baudrate, transmit=transmit
        )
        self.server.receiver = self.receiver if isinstance(self.pty, RelayPty) else None
        try:
            await self.server.start()
        except Exception:
            await self.pty.close()
            raise
        if self._client_link is not None:
            client_end = link_end(client_end, self._client_link)
        return client_end

    def carriage_at(self, device_id: int, t: float) -> float:
        """Where the carriage of driver `device_id` is at `t` (an external scale's view); before
        the drivers run, where it starts."""
        if self.server is None:
            return next(a.start_mu for a in self.axes if a.device_id == device_id)
        return self.server.driver(device_id).carriage_at(t)

    async def close(self) -> None:
        if self.server is not None:
            await self.server.close()
        await self.pty.close()
        if self._client_link is not None:
            with contextlib.suppress(FileNotFoundError):
                Path(self._client_link).unlink()


def sim_axes(config: AzdKdSimConfig) -> list[SimAxis]:
    """The simulated drivers behind an "azd_kd_sim" bus: translation with the configured plant
    and stroke, rotation with its section of the plant file (ideal without one), unbounded."""
    t, r = config.translation, config.rotation
    plant = config.plant()
    return [
        SimAxis(
            t.device_id,
            units=t,
            plant=plant.axis("translation"),
            seed=config.seed,
            start_mu=config.start_mm,
            stroke_mu=config.stroke_mm,
            bits=config.bits,
            feedback_sees=config.feedback_sees,
        ),
        SimAxis(
            r.device_id,
            units=r,
            plant=plant.axis("rotation"),
            seed=config.seed + 1,
            start_mu=0.0,
            stroke_mu=(-math.inf, math.inf),
            bits=config.bits,
            feedback_sees=config.feedback_sees,
        ),
    ]


def build_sim_azd_kd_drives(config: AzdKdSimConfig, clock: Clock) -> dict[Axis, Drive]:
    """The "azd_kd_sim" backend: the real AZD-KD client over a pty to the simulated drivers."""
    line = SimLine(
        sim_axes(config),
        clock,
        baudrate=config.baudrate,
        byte_timing=config.byte_timing,
        pty_kind=config.pty,
        links=(config.link, None),
        reply_delay_s=config.reply_delay_s,
    )
    return azd_kd_drives(config, line, config.parity, clock)
