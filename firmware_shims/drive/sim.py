"""`SimDrive`: an in-process drive whose carriage follows a plant model over simulated time.

The fast path for unit tests and for `rcs loopback --drive sim`; the register-level AZD-KD
simulation on a pty is the faithful one. Motion time follows a trapezoidal speed profile.
"""

from __future__ import annotations

import asyncio
import math
from typing import TYPE_CHECKING

from firmware_shims.daemon.clock import Clock
from firmware_shims.drive import Drive, DriveFault, DriveStats, FaultReason, MoveResult
from firmware_shims.world.plant import PlantSpec
from firmware_shims.world.plant.sensing import FeedbackSees, MotorSide
from firmware_shims.world.reality import Motions
from protocol.messages import Axis

if TYPE_CHECKING:
    from firmware_shims.drive.config import SimDriveConfig


#: the simulated rotation's acceleration (the AZD-KD simulator's comes from the rates written)
ROTATION_ACCEL_DEG_S2 = 3600.0


def move_time_s(distance_mu: float, speed_mu_s: float, accel_mu_s2: float) -> float:
    """Duration of a trapezoidal (or triangular) move from rest to rest."""
    d = abs(distance_mu)
    if d == 0.0:
        return 0.0
    if speed_mu_s * speed_mu_s / accel_mu_s2 <= d:
        return d / speed_mu_s + speed_mu_s / accel_mu_s2
    return 2.0 * math.sqrt(d / accel_mu_s2)


class SimDrive(Drive):
    #: the acceleration of a drive built without one (the translation's default)
    ACCEL_MU_S2 = 200.0

    def __init__(
        self,
        axis: Axis,
        plant: PlantSpec,
        *,
        clock: Clock,
        seed: int | None = None,
        start_mu: float = 0.0,
        accel_mu_s2: float = ACCEL_MU_S2,
        stroke_mu: tuple[float, float] = (-math.inf, math.inf),
        feedback_sees: FeedbackSees = "carriage",
        motions: Motions | None = None,
    ) -> None:
        """`motions`: the world this drive's axis shares with the robot's other axis (its
        own, alone, without one)."""
        self.axis = axis
        self.stats = DriveStats()
        self.clock = clock
        self.accel_mu_s2 = accel_mu_s2
        self.stroke_mu = stroke_mu
        self.sim = plant.simulator(seed)
        self.sim.reset(start_mu)
        self.motions = motions or Motions()
        self.motions.attach(self.sim, axis)
        self.motor = MotorSide(plant, seed, feedback_sees)
        self.lost_mu = 0.0  # the mechanism's lost motion: carriage − what the feedback reads
        self._stop = asyncio.Event()
        self._alarm = 0

    @property
    def feedback_mu(self) -> float:
        """What the motor's sensor reads (the feedback register)."""
        return self.sim.position_mm - self.lost_mu

    def carriage_at(self, _t_s: float) -> float:
        """Where the carriage is (what an external scale on it reads)."""
        return self.sim.position_mm

    async def read_position_mu(self) -> float:
        self.stats.requests += 1
        return self.feedback_mu

    async def move_absolute(self, target_mu: float, speed_mu_s: float) -> MoveResult:
        if self._alarm:
            raise DriveFault(
                FaultReason.DRIVE_ALARM,
                "alarm active",
                alarm_code=self._alarm,
                hint="reset the alarm first (rcs reset)",
            )
        if speed_mu_s <= 0:
            raise DriveFault(FaultReason.SPEED_OUT_OF_RANGE, f"speed {speed_mu_s}")
        self.stats.moves += 1
        self.stats.requests += 1
        u = target_mu - self.sim.command_mm
        start = self.sim.position_mm
        duration = move_time_s(u, speed_mu_s, self.accel_mu_s2)
        self._stop.clear()
        t0 = self.clock.now()
        self.motions.begin(self.axis, t0, t0 + duration)
        stopped = False
        if duration > 0:
            try:  # asyncio.timeout: wait_for may swallow a cancellation on Python 3.11
                async with asyncio.timeout(duration / self.clock.time_scale):
                    await self._stop.wait()
                stopped = True
            except TimeoutError:
                pass
        elapsed = self.clock.now() - t0
        self.motions.end(self.axis, t0 + elapsed)
        v = speed_mu_s * math.copysign(1.0, u) if u else 0.0
        d = self.sim.step(u, v)
        lost = self.motor.step(u, v, d)
        if stopped:
            # the carriage stopped part-way; keep the plant's command in step with it
            frac = min(1.0, elapsed / duration) if duration else 1.0
            self.sim.position_mm = start + d * frac
            self.sim.command_mm = self.sim.command_mm - u + u * frac
            self.lost_mu += lost * frac
            self.motor.follow(self.sim.command_mm)
            raise DriveFault(
                FaultReason.STOPPED, "stopped during the move", position_mu=self.feedback_mu
            )
        self.lost_mu += lost
        lo, hi = self.stroke_mu
        if not lo <= self.sim.position_mm <= hi:
            self._alarm = 0x66  # travel beyond the stroke (hardware overtravel)
            self.stats.alarms += 1
            raise DriveFault(
                FaultReason.DRIVE_ALARM,
                "travel beyond the stroke",
                alarm_code=self._alarm,
                position_mu=self.feedback_mu,
            )
        return MoveResult(self.feedback_mu, elapsed)

    async def stop(self) -> None:
        self._stop.set()

    async def reset_alarm(self) -> None:
        self._alarm = 0


def build_sim_drives(config: SimDriveConfig, clock: Clock) -> dict[Axis, Drive]:
    """The "sim" backend: both axes in-process, no bus; each follows its axis of the plant
    file (the rotation ideal unless the file has a rotation section)."""
    plant = config.plant()
    motions = Motions()
    return {
        Axis.TRANSLATION: SimDrive(
            Axis.TRANSLATION,
            plant.axis("translation"),
            clock=clock,
            seed=config.seed,
            start_mu=config.start_mm,
            accel_mu_s2=config.accel_mm_s2,
            stroke_mu=config.stroke_mm,
            feedback_sees=config.feedback_sees,
            motions=motions,
        ),
        Axis.ROTATION: SimDrive(
            Axis.ROTATION,
            plant.axis("rotation"),
            clock=clock,
            seed=config.seed + 1,
            accel_mu_s2=ROTATION_ACCEL_DEG_S2,
            feedback_sees=config.feedback_sees,
            motions=motions,
        ),
    }
