"""Compensators: turn a commanded step into the displacement sent to the drive.

The slave asks `compensate(ctx)` before each move and tells `observe(...)` what happened after
it. The identity compensator (`none`) sends the command unchanged. Learned and model-based
compensators live in sibling modules and are chosen by `CompensationConfig.kind`.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from protocol.messages import Axis


@dataclass(frozen=True, slots=True)
class StepContext:
    """Everything known about a step before it is sent to the drive."""

    axis: Axis
    cmd_delta_mu: float  # what the master commanded
    target_mu: float  # the master's absolute commanded position after this step
    master_v_mu_s: float  # the master's velocity during the step (signed)
    slave_position_mu: float  # measured position before the step
    drive_command_mu: float  # the drive's commanded (absolute) position before the step


class Compensator(abc.ABC):
    #: identifies the model in HelloAck and status ("" for none)
    model_id: str = ""

    @abc.abstractmethod
    def compensate(self, ctx: StepContext) -> float:
        """The displacement to send to the drive for this step (machine units)."""

    def observe(self, ctx: StepContext, sent_mu: float, measured_delta_mu: float) -> None:  # noqa: B027
        """The step was executed: `measured_delta_mu` is what the carriage really moved."""

    def reset(self) -> None:  # noqa: B027
        """Forget per-run state (a new master session)."""


class IdentityCompensator(Compensator):
    model_id = ""

    def compensate(self, ctx: StepContext) -> float:
        return ctx.cmd_delta_mu


class CompensationConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: Literal["none"] = "none"
    max_correction_mm: float = Field(default=1.0, ge=0.0, le=10.0)


def build_compensator(config: CompensationConfig) -> Compensator:
    """The translation axis's compensator (the rotation axis is never compensated)."""
    return IdentityCompensator()
