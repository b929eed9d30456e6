"""The slave's configuration, validated in one place. Every section's model lives with the
object it configures; this file composes them."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from firmware_shims.clamp import BACKENDS as CLAMP_BACKENDS
from firmware_shims.clamp import ClampConfig, SimClampConfig
from firmware_shims.daemon.config import LinkConfig, machine_units, with_axis_defaults
from firmware_shims.drive.config import DriveConfig, default_drive_config
from firmware_shims.force import ForceConfig
from firmware_shims.position_sensor import DriveFeedbackConfig, PositionSensorConfig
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
    return AxisLimitsConfig(
        min_mu=-3600.0,
        max_mu=3600.0,
        max_step_mu=90.0,
        min_speed_mu_s=1.0,
        max_speed_mu_s=360.0,
        limit_tolerance_mu=1.0,
        following_error_mu=10.0,
    )


class SlaveConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    link: LinkConfig = LinkConfig()
    time_scale: float = Field(default=1.0, gt=0.0, le=1000.0)  # simulated backends only
    translation: AxisLimitsConfig = Field(default_factory=translation_limits)
    rotation: AxisLimitsConfig = Field(default_factory=rotation_limits)
    drive: DriveConfig = Field(default_factory=default_drive_config)
    compensation: CompensationConfig = CompensationConfig()  # the shipped GRU, inverted, + trim
    force: ForceConfig = ForceConfig()
    clamp: ClampConfig = Field(default_factory=SimClampConfig)
    position_sensor: PositionSensorConfig = Field(default_factory=DriveFeedbackConfig)
    max_monitors: int = Field(default=4, ge=0, le=32)
    log_format: Literal["json", "console"] = "json"
    log_level: str = "info"

    @model_validator(mode="before")
    @classmethod
    def _axis_defaults(cls, data: Any) -> Any:
        return with_axis_defaults(
            data, AxisLimitsConfig, {"translation": translation_limits, "rotation": rotation_limits}
        )

    @model_validator(mode="after")
    def _no_simulated_clamp_on_a_real_robot(self) -> SlaveConfig:
        """A simulated clamp beside real drives would let the interlock trust a clamp that does
        not exist: the robot's clamp must be the real one, or declared absent."""
        if self.drive.backend == "azd_kd" and CLAMP_BACKENDS.is_simulated(self.clamp.backend):
            raise ValueError(
                f'clamp: backend "{self.clamp.backend}" is simulated but the drives are real '
                '(drive.backend = "azd_kd"); set [clamp] backend = "gpio" for the real clamp, '
                'or backend = "none" if this robot has no tool clamp'
            )
        if self.drive.backend == "azd_kd" and self.position_sensor.backend == "sim_ls7366r":
            raise ValueError(
                'position_sensor: backend "sim_ls7366r" counts a simulated carriage but the '
                'drives are real (drive.backend = "azd_kd"); set backend = "ls7366r" for the '
                'real scale, or backend = "drive" for the drive\'s feedback'
            )
        return self
