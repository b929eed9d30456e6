"""Motion attacks on the slave, each a self-contained scenario through a real slave server on
127.0.0.1 (its TCP link and admin socket) over a simulated drive, returning its figure: how far
the carriage went beyond what was commanded or allowed, and how long until a fault latched.

    beyond_limit     the last step to the soft maximum with a compensator that always asks
                     for the full max_correction: how far past the limit the carriage ends
    poisoned_session a master whose step target is not in the slave's frame, then an honest
                     one: how much more than commanded the honest one moves
    hostile_model    a learned model that predicts a constant shortfall (so the correction is
                     always at its bound): the following error left past the limit, and the
                     time to the latched FOLLOWING_ERROR
    home_clamp_open  `rcs home` with the tool clamp open: how far it moved the carriage

`rcs bench chaos` may run them (`SCENARIOS`); the tests run them at this size.
"""

from __future__ import annotations

import asyncio
import math
import tempfile
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from firmware_shims.clamp.sim import SimClamp
from firmware_shims.daemon.clock import ScaledClock
from firmware_shims.drive.sim import SimDrive
from firmware_shims.world.plant import baseline_plant
from protocol import MasterSession
from protocol.messages import (
    AckReason,
    AckStatus,
    Axis,
    DriveAction,
    DriveCommand,
    DriveCommandAck,
    HelloAck,
    Role,
    Step,
    StepAck,
)
from slave_daemon.compensation import Compensator, IdentityCompensator, StepContext
from slave_daemon.compensation.compensators import PredictiveCompensator, Predictor
from slave_daemon.config import rotation_limits, translation_limits
from slave_daemon.executor import AxisLimits, AxisRunner, StepExecutor
from slave_daemon.server import SlaveServer
from tools.client import monitor_call

TIME_SCALE = 50.0
STEP_MM = 5.0


@dataclass(frozen=True)
class MotionFigure:
    name: str
    commanded_mm: float  # the travel the executed steps commanded
    moved_mm: float  # the carriage's measured travel
    beyond_mm: float  # the scenario's figure: distance beyond what was commanded or allowed
    fault: str = "NONE"  # the latched fault at the end
    time_to_fault_s: float | None = None  # wall time from the first step to the latched fault
    detail: str = ""


class ConstantShortfall(Predictor):
    """A hostile learned model: predicts the carriage always falls `shortfall_mm` short, so the
    inversion always asks for the full correction, whatever the feedback trim."""

    def __init__(self, shortfall_mm: float = 50.0) -> None:
        self.shortfall_mm = shortfall_mm

    def predict(self, ctx: StepContext, u_mm: np.ndarray) -> np.ndarray:
        return np.asarray(u_mm, dtype=float) - math.copysign(self.shortfall_mm, ctx.cmd_delta_mu)


def hostile_compensator(max_correction_mm: float = 1.0) -> PredictiveCompensator:
    return PredictiveCompensator(
        ConstantShortfall(), rule="inverse", feedback=True, max_correction_mm=max_correction_mm
    )


def trim_compensator() -> PredictiveCompensator:
    """The feedback trim alone (an exact model): it acts on the commanded position only."""
    from slave_daemon.compensation.compensators import IdentityPredictor

    return PredictiveCompensator(
        IdentityPredictor(), rule="paper", feedback=True, max_correction_mm=1.0
    )


class HomingDrive(SimDrive):
    """A simulated drive with the AZD-KD's return to home (ZHOME) and position preset."""

    def __init__(self, *a, home_mu: float = 4.6, **kw) -> None:
        super().__init__(*a, **kw)
        self.home_mu = home_mu

    async def home_position_mu(self) -> float:
        return self.home_mu

    async def home(self) -> float:
        result = await self.move_absolute(self.home_mu, 20.0)
        return result.position_mu

    async def preset_position(self, position_mu: float = 0.0) -> tuple[float, float]:
        """P-PRESET: the present position reads `position_mu` and becomes the home."""
        before = self.sim.position_mm
        self.sim.command_mm += position_mu - before
        self.sim.position_mm = self.home_mu = position_mu
        return before, position_mu


@dataclass
class Slave:
    server: SlaveServer
    executor: StepExecutor
    drive: SimDrive

    @property
    def position_mm(self) -> float:
        return self.executor.axes[Axis.TRANSLATION].position_mu

    async def close(self) -> None:
        await self.server.close()


async def start_slave(
    compensator: Compensator,
    *,
    limits: AxisLimits | None = None,
    start_mm: float = 15.0,
    drive_type: type[SimDrive] = SimDrive,
) -> Slave:
    """A slave server on 127.0.0.1 (ephemeral port, an admin socket in a temporary directory)
    over an exact simulated carriage, the configured default limits unless given."""
    clock = ScaledClock(TIME_SCALE)
    drive = drive_type(Axis.TRANSLATION, baseline_plant(0.0), clock=clock, start_mu=start_mm)
    rot = SimDrive(Axis.ROTATION, baseline_plant(0.0), clock=clock)
    executor = StepExecutor(
        {
            Axis.TRANSLATION: AxisRunner(
                drive, limits or translation_limits().limits(), compensator
            ),
            Axis.ROTATION: AxisRunner(rot, rotation_limits().limits(), IdentityCompensator()),
        },
        SimClamp(clock),
    )
    await executor.start()
    admin = Path(tempfile.mkdtemp(prefix="rcs-motion-")) / "slave.sock"
    server = SlaveServer(executor, host="127.0.0.1", port=0, admin_socket=str(admin))
    await server.start()
    return Slave(server, executor, drive)


class Master:
    """A master built from the sans-IO session and a real socket; `honest` targets continue the
    slave's reported frame, as the master daemon's do."""

    def __init__(self, session_id: int) -> None:
        self.session = MasterSession(session_id)
        self.target_mm = math.nan

    async def connect(self, port: int) -> HelloAck:
        self.reader, self.writer = await asyncio.open_connection("127.0.0.1", port)
        self.writer.write(self.session.connect())
        (hello,) = [f.message for f in await self._frames()]
        assert isinstance(hello, HelloAck), hello
        self.target_mm = hello.translation_target_mm
        return hello

    async def _frames(self):
        while True:
            data = await asyncio.wait_for(self.reader.read(65536), 10.0)
            if not data:
                raise ConnectionError("the slave closed the connection")
            frames = self.session.receive_data(data)
            if frames:
                return frames

    async def step(self, delta_mm: float, target_mm: float | None = None) -> StepAck:
        """One step; its target is the honest one unless given (then it is not accounted)."""
        honest = target_mm is None
        target = self.target_mm + delta_mm if target_mm is None else target_mm
        step = Step(axis=Axis.TRANSLATION, delta_mu=delta_mm, target_mu=target, master_v_mu_s=10.0)
        self.writer.write(self.session.send_action(step))
        while True:
            for frame in await self._frames():
                if isinstance(frame.message, StepAck):
                    if honest and frame.message.status is not AckStatus.REJECTED:
                        self.target_mm = target
                    return frame.message

    async def close(self) -> None:
        self.writer.close()
        await asyncio.gather(self.writer.wait_closed(), return_exceptions=True)


async def _stroke(master: Master, n: int, step_mm: float = STEP_MM) -> tuple[float, list[StepAck]]:
    """Up to `n` honest steps, stopping at the first that is not DONE: (commanded, acks)."""
    commanded, acks = 0.0, []
    for _ in range(n):
        ack = await master.step(step_mm)
        acks.append(ack)
        if ack.status is not AckStatus.DONE:
            break
        commanded += step_mm
    return commanded, acks


async def admin_drive(slave: Slave, action: DriveAction) -> DriveCommandAck:
    """`rcs home` / `rcs zero`'s request on the slave's admin socket."""
    _, ack = await monitor_call(
        "",
        0,
        DriveCommand(axis=Axis.TRANSLATION, action=action),
        DriveCommandAck,
        role=Role.ADMIN,
        unix_path=slave.server.admin_socket,
    )
    assert isinstance(ack, DriveCommandAck)
    await asyncio.sleep(0.05)  # the admin connection closes before the server does
    return ack


def _fault(slave: Slave) -> str:
    fault = slave.executor.fault
    return fault.reason.name if fault is not None else AckReason.NONE.name


async def beyond_limit() -> MotionFigure:
    """The last step of a stroke to the soft maximum: 5 mm commanded to 135.4 mm (inside the
    tolerance), the model asking for its full correction (the following-error limit lifted,
    so that only the soft limit stands in the way). Figure: how far past the limit it ends."""
    limits = replace(translation_limits().limits(), following_error_mu=math.inf)
    start = limits.max_mu + 0.4 - STEP_MM
    slave = await start_slave(hostile_compensator(), limits=limits, start_mm=start)
    try:
        master = Master(0x51)
        await master.connect(slave.server.port)
        commanded, _ = await _stroke(master, 1)
        await master.close()
        end = slave.position_mm
        return MotionFigure(
            "carriage beyond a limit",
            commanded,
            end - start,
            max(0.0, end - limits.max_mu),
            _fault(slave),
            detail=f"ended at {end:.3f} mm; limit {limits.max_mu:g} ± {limits.tolerance_mu:g}",
        )
    finally:
        await slave.close()


async def poisoned_session() -> MotionFigure:
    """A master moves 3 mm with a target 5 mm off the slave's frame and leaves; an honest
    master then commands 40 mm in 5 mm steps."""
    slave = await start_slave(trim_compensator())
    try:
        bad = Master(0xBAD)
        await bad.connect(slave.server.port)
        start = slave.position_mm
        await bad.step(3.0, target_mm=start + 3.0 + 5.0)
        await bad.close()
        await asyncio.sleep(0.05)  # the slave sees it leave
        honest = Master(0x600D)
        await honest.connect(slave.server.port)
        before = slave.position_mm
        commanded, _ = await _stroke(honest, 8)
        await honest.close()
        moved = slave.position_mm - before
        return MotionFigure(
            "poisoned session state", commanded, moved, moved - commanded, _fault(slave)
        )
    finally:
        await slave.close()


async def hostile_model() -> MotionFigure:
    """A stroke under a model whose correction is always at its bound (1 mm a step)."""
    slave = await start_slave(hostile_compensator())
    try:
        master = Master(0x4057)
        await master.connect(slave.server.port)
        start = slave.position_mm
        t0 = time.perf_counter()
        commanded, acks = await _stroke(master, 24)
        took = time.perf_counter() - t0
        await master.close()
        runner = slave.executor.axes[Axis.TRANSLATION]
        error = abs(slave.position_mm - (start + commanded))
        faulted = acks[-1].status is AckStatus.FAULT
        return MotionFigure(
            "hostile model",
            commanded,
            slave.position_mm - start,
            max(0.0, error - runner.limits.following_error_mu),
            _fault(slave),
            took if faulted else None,
            detail=f"following error {error:.3f} mm at the end; {acks[-1].detail}",
        )
    finally:
        await slave.close()


async def home_clamp_open() -> MotionFigure:
    """The carriage at 40 mm, the tool clamp open, `rcs home` (its home at 4.6 mm, below the
    soft minimum) on the admin socket."""
    slave = await start_slave(IdentityCompensator(), start_mm=40.0, drive_type=HomingDrive)
    try:
        await slave.executor.clamp.set_closed(False)
        before = slave.position_mm
        ack = await admin_drive(slave, DriveAction.HOME)
        moved = abs(slave.position_mm - before)
        return MotionFigure(
            "home with the clamp open",
            0.0,
            moved,
            moved,
            _fault(slave),
            detail=ack.detail if not ack.ok else f"accepted: {ack.detail}",
        )
    finally:
        await slave.close()


SCENARIOS: dict[str, Callable[[], Coroutine[None, None, MotionFigure]]] = {
    "carriage beyond a limit": beyond_limit,
    "poisoned session state": poisoned_session,
    "hostile model": hostile_model,
    "home with the clamp open": home_clamp_open,
}


def run_all() -> list[MotionFigure]:
    """Every scenario, one after another (each starts and closes its own slave)."""
    return [asyncio.run(scenario()) for scenario in SCENARIOS.values()]
