"""Drive backends, chosen by configuration: one place that turns a `[drive]` section into
`Drive` objects for both axes."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from firmware_shims.clock import Clock
from firmware_shims.drive import Drive
from firmware_shims.plant import PlantSpec, default_plant, load_plant
from firmware_shims.sim_drive import SimDrive
from protocol.messages import Axis


class SimDriveConfig(BaseModel):
    """In-process simulated carriage following a plant model (no bus at all)."""

    model_config = ConfigDict(extra="forbid")
    backend: Literal["sim"] = "sim"
    plant_file: str | None = None  # JSON plant file; None = the default reference robot
    sigma_mm: float | None = Field(default=None, ge=0.0)  # override: paper Eq. 5 with this sigma
    seed: int = 0
    accel_mm_s2: float = Field(default=200.0, gt=0.0)
    start_mm: float = 15.0  # where the carriage sits at start-up (inside the 15 mm limit zone)
    stroke_mm: tuple[float, float] = (0.0, 150.0)

    def plant(self) -> PlantSpec:
        from firmware_shims.plant import baseline_plant

        if self.sigma_mm is not None:
            return baseline_plant(self.sigma_mm)
        return load_plant(self.plant_file) if self.plant_file else default_plant()


DriveConfig = SimDriveConfig  # becomes a discriminated union as backends are added


def build_drives(config: SimDriveConfig, clock: Clock) -> dict[Axis, Drive]:
    """Both axes. The rotation axis is simulated ideal (no compensation is ever applied)."""
    from firmware_shims.plant import baseline_plant

    if isinstance(config, SimDriveConfig):
        return {
            Axis.TRANSLATION: SimDrive(
                Axis.TRANSLATION, config.plant(), clock=clock, seed=config.seed,
                start_mu=config.start_mm, accel_mu_s2=config.accel_mm_s2,
                stroke_mu=config.stroke_mm,
            ),
            Axis.ROTATION: SimDrive(
                Axis.ROTATION, baseline_plant(0.0), clock=clock, seed=config.seed + 1,
                accel_mu_s2=3600.0,
            ),
        }
    raise ValueError(f"unknown drive backend {config!r}")
