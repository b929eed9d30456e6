"""Compensators: turn a commanded step into the displacement sent to the drive.

The slave asks `compensate(ctx)` before each move and tells `observe(...)` what happened after
it. Kinds (`CompensationConfig.kind`):

    none      send the command unchanged
    paper     the paper's rule: command + (command − the learned model's prediction)
    inverse   solve for the sent step whose predicted response equals the command (secant
              iterations on the learned model)
    model     the same inversion on the physics plant model of a plant file (no network)

`feedback = true` adds a trim on top of any kind: the measured position error before the step
is added to what the step must achieve, so error does not accumulate along the stroke. Every
sent step stays within `max_correction_mm` of the command. The learned and physics models are
in sibling modules (`onnx.py`, `plant_model.py`); nothing heavy is imported for `none`.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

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
    #: the largest feedback trim (|target − measured| before the step): the axis's following-
    #: error limit, past which the executor has already faulted
    max_trim_mu: float = math.inf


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


CompensatorKind = Literal["none", "paper", "inverse", "model"]


class CompensationConfig(BaseModel):
    """Defaults: the shipped GRU, inverted, with the feedback trim — the configuration that
    meets the in-RCS targets on the reference robot (docs/compensation.md)."""

    model_config = ConfigDict(extra="forbid")
    kind: CompensatorKind = "inverse"
    #: paper/inverse: the ONNX artefact (None = the shipped models/default.onnx)
    model_file: str | None = None
    #: model: the plant file whose physics is inverted (required for kind = "model")
    plant_file: str | None = None
    feedback: bool = True
    max_correction_mm: float = Field(default=1.0, ge=0.0, le=10.0)
    iterations_n: int = Field(default=4, ge=1, le=20)  # inverse/model: solver iterations
    #: the model store (store.py): uploaded models, activation without a restart, rollback;
    #: None = no store (`rcs model activate` and `rcs calibrate`'s deployment are refused)
    store_dir: str | None = None
    store_max_mb: float = Field(default=64.0, gt=0.0, le=4096.0)

    @model_validator(mode="after")
    def _needs(self) -> CompensationConfig:
        if self.kind == "model" and not self.plant_file:
            raise ValueError("kind = 'model' needs plant_file (the plant model to invert)")
        if self.model_file and self.kind not in ("paper", "inverse"):
            raise ValueError(f"model_file is used by kinds paper/inverse, not {self.kind!r}")
        return self


def build_compensator(config: CompensationConfig) -> Compensator:
    """The translation axis's compensator (the rotation axis is never compensated). A model
    that cannot be used raises ValueError naming the file and the reason."""
    if config.kind == "none" and not config.feedback:
        return IdentityCompensator()
    from slave_daemon.compensation.compensators import build

    return build(config)


def build_with_model(config: CompensationConfig, model_file: str) -> Compensator:
    """The configured compensator with another learned model (the model store's activation):
    the configured rule when it uses a model (paper/inverse), else the inversion."""
    kind = config.kind if config.kind in ("paper", "inverse") else "inverse"
    return build_compensator(
        config.model_copy(update={"kind": kind, "model_file": model_file, "plant_file": None})
    )


def build_with_plant(config: CompensationConfig, plant_file: str) -> Compensator:
    """The configured compensator's settings (feedback, bound) with the inversion of a plant
    file: a physics model from the store (`rcs calibrate`'s extended plant)."""
    return build_compensator(
        config.model_copy(update={"kind": "model", "plant_file": plant_file, "model_file": None})
    )


__all__ = [
    "CompensationConfig",
    "Compensator",
    "CompensatorKind",
    "IdentityCompensator",
    "StepContext",
    "build_compensator",
    "build_with_model",
    "build_with_plant",
]
