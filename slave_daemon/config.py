"""The slave's configuration, validated in one place. Every section's model lives with the
object it configures; this file composes them."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from firmware_shims.daemon.config import AxisSections, LinkConfig, machine_units
from firmware_shims.registry import (
    CLAMP,
    DRIVE,
    FORCE,
    POSITION_SENSOR,
    BackendConfig,
    Chosen,
    Kind,
    backends_of,
)
from slave_daemon.compensation import CompensationConfig
from slave_daemon.executor import AxisLimits


class AxisLimitsConfig(BaseModel):
    """Soft limits of one axis in machine units (mm for translation, degrees for rotation)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    min_mu: float = Field(validation_alias=machine_units("min"))
    max_mu: float = Field(validation_alias=machine_units("max"))
    max_step_mu: float = Field(gt=0.0, validation_alias=machine_units("max_step"))
    min_speed_mu_s: float = Field(gt=0.0, validation_alias=machine_units("min_speed", "_s"))
    max_speed_mu_s: float = Field(gt=0.0, validation_alias=machine_units("max_speed", "_s"))
    #: a step may end this far past a limit (the carriage's position error band)
    limit_tolerance_mu: float = Field(ge=0.0, validation_alias=machine_units("limit_tolerance"))
    #: |measured − commanded position| past which the slave halts and latches FOLLOWING_ERROR
    following_error_mu: float = Field(
        gt=0.0, allow_inf_nan=False, validation_alias=machine_units("following_error")
    )
    #: ... plus this fraction of the net commanded travel since the slave's frame was taken (a
    #: session start, a reset, a home or zero): a belt's ratio error drifts in proportion
    following_error_ratio: float = Field(default=0.0, ge=0.0, le=0.5, allow_inf_nan=False)

    @model_validator(mode="after")
    def _ordered(self) -> AxisLimitsConfig:
        if self.min_mu >= self.max_mu:
            raise ValueError("min must be below max")
        if self.min_speed_mu_s > self.max_speed_mu_s:
            raise ValueError("min_speed must not exceed max_speed")
        if self.following_error_mu > self.max_mu - self.min_mu:
            raise ValueError("following_error must be within the soft-limit range (max − min)")
        return self

    def limits(self) -> AxisLimits:
        return AxisLimits(
            min_mu=self.min_mu,
            max_mu=self.max_mu,
            max_step_mu=self.max_step_mu,
            min_speed_mu_s=self.min_speed_mu_s,
            max_speed_mu_s=self.max_speed_mu_s,
            tolerance_mu=self.limit_tolerance_mu,
            following_error_mu=self.following_error_mu,
            following_error_ratio=self.following_error_ratio,
        )


def translation_limits() -> AxisLimitsConfig:
    """The active stroke: the EAS4's 150 mm stroke less the 15 mm limit-sensor zones at both
    ends, 120 mm active, one-to-one with the master's handle. The following-error limit (3 mm)
    is docs/slave-hardware.md's "Following error": 3σ of the paper's noisiest plant (σ = 1 mm
    per step), 30× the reference robot's compensated error, well short of the 15 mm zones."""
    return AxisLimitsConfig(
        min_mu=15.0,
        max_mu=135.0,
        max_step_mu=10.0,
        min_speed_mu_s=0.5,
        max_speed_mu_s=50.0,
        limit_tolerance_mu=0.5,
        following_error_mu=3.0,
    )


def rotation_limits() -> AxisLimitsConfig:
    """Ten turns either way. The following error may grow by 5 % of the net travel since the
    frame was taken, on top of 10°: a belt's ratio error (±3 % on the robots we simulate) drifts
    the tool in proportion to the travel, and is what calibration measures, not a fault; 10°
    holds its play, cyclic error and compliance (docs/slave-hardware.md, "The rotation
    axis")."""
    return AxisLimitsConfig(
        min_mu=-3600.0,
        max_mu=3600.0,
        max_step_mu=90.0,
        min_speed_mu_s=1.0,
        max_speed_mu_s=360.0,
        limit_tolerance_mu=1.0,
        following_error_mu=10.0,
        following_error_ratio=0.05,
    )


class SlaveConfig(AxisSections):
    model_config = ConfigDict(extra="forbid")
    AXIS_MODEL = AxisLimitsConfig
    AXIS_DEFAULTS = (translation_limits, rotation_limits)
    link: LinkConfig = LinkConfig()
    time_scale: float = Field(default=1.0, gt=0.0, le=1000.0)  # simulated backends only
    translation: AxisLimitsConfig = Field(default_factory=translation_limits)
    rotation: AxisLimitsConfig = Field(default_factory=rotation_limits)
    # the hardware boundaries: each section is the union of its registry's backend configs
    drive: Annotated[BackendConfig, DRIVE] = Field(default_factory=DRIVE.default_config)
    compensation: CompensationConfig = CompensationConfig()  # the shipped GRU, inverted, + trim
    force: Annotated[BackendConfig, FORCE] = Field(default_factory=FORCE.default_config)
    clamp: Annotated[BackendConfig, CLAMP] = Field(default_factory=CLAMP.default_config)
    position_sensor: Annotated[BackendConfig, POSITION_SENSOR] = Field(
        default_factory=POSITION_SENSOR.default_config
    )
    max_monitors: int = Field(default=4, ge=0, le=32)
    log_format: Literal["json", "console"] = "json"
    log_level: str = "info"

    @model_validator(mode="after")
    def _nothing_simulated_that_guards_real_drives(self) -> SlaveConfig:
        """A simulated clamp beside real drives would let the interlock trust a clamp that does
        not exist: beside real drives, each of `INTERLOCKS` must be real or declared absent."""
        if DRIVE.kind(self.drive.backend) is Kind.REAL:
            for chosen in backends_of(self):
                if chosen.section in INTERLOCKS and chosen.simulated:
                    raise ValueError(_simulated_beside_real(chosen, self.drive.backend))
        return self


#: the boundaries the slave's safety relies on: never simulated beside real drives
INTERLOCKS = ("clamp", "position_sensor")


def _simulated_beside_real(chosen: Chosen, drive_backend: str) -> str:
    section, names = chosen.section, chosen.registry.names

    def spelled(kind: Kind) -> str:
        return " or ".join(f'backend = "{n}"' for n in names(kind))

    fix = f"set [{section}] {spelled(Kind.REAL)} for the real {section}"
    if names(Kind.ABSENT):
        fix += f", or {spelled(Kind.ABSENT)} if this robot has no {section}"
    return (
        f'{section}: backend "{chosen.backend}" is simulated but the drives are real '
        f'(drive.backend = "{drive_backend}"); {fix}'
    )
