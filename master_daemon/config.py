"""The master's configuration, validated in one place; each section's model lives with the
object it configures."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from firmware_shims.daemon.config import AxisSections, LinkConfig
from firmware_shims.motion.config import ProfileMotionConfig
from firmware_shims.registry import MOTION, BackendConfig
from master_daemon.segmenter import SegmenterConfig, rotation_segmenter, translation_segmenter
from master_daemon.status_server import StatusEndpointConfig

ProfileConfig = ProfileMotionConfig  # the scripted operator of loopback mode


class ReconnectConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    initial_s: float = Field(default=0.05, gt=0.0)
    max_s: float = Field(default=0.5, gt=0.0)  # a restarted slave is back within one try
    factor: float = Field(default=2.0, ge=1.0)
    # counted from the loss of the last session (or the start); None: keep trying (a daemon),
    # loopback sets a bound
    give_up_after_s: float | None = None


class MasterConfig(AxisSections):
    model_config = ConfigDict(extra="forbid")
    AXIS_MODEL = SegmenterConfig
    AXIS_DEFAULTS = (translation_segmenter, rotation_segmenter)
    link: LinkConfig = LinkConfig()
    reconnect: ReconnectConfig = ReconnectConfig()
    time_scale: float = Field(default=1.0, gt=0.0, le=1000.0)  # simulated backends only
    sample_rate_hz: float = Field(default=1000.0, gt=0.0, le=20000.0)
    translation: SegmenterConfig = Field(default_factory=translation_segmenter)
    rotation: SegmenterConfig = Field(default_factory=rotation_segmenter)
    motion: Annotated[BackendConfig, MOTION] = Field(default_factory=MOTION.default_config)
    step_log: str | None = None  # CSV path; None: no log
    status: StatusEndpointConfig = StatusEndpointConfig()  # for rcs status --master, rcs watch
    run_id: int = Field(default=0, ge=0)
    exit_when_done: bool = False  # scripted sources: exit once the profile is played and acked
    #: both axes' motion at once goes as one combined step (rotate-on-advance); false: one axis
    #: at a time, alternating (the protocol-2 behaviour)
    combined_steps: bool = True
    log_format: Literal["json", "console"] = "json"
    log_level: str = "info"

    @model_validator(mode="after")
    def _paper_steps(self) -> MasterConfig:
        t = self.translation
        if not 1.0 <= t.step_mu <= 10.0:
            raise ValueError(
                f"translation.step_mm must be 1–10 mm (the paper's steps), got {t.step_mu:g}"
            )
        if t.max_step_mu > 50.0:
            raise ValueError(
                f"translation.max_step_mm must be at most 50 mm, got {t.max_step_mu:g}"
            )
        return self
