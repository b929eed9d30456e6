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

Each axis has its own compensator. `[compensation]` is the translation's (mm);
`[compensation.rotation]` is the rotation's, in degrees, with the same kinds: identity unless
configured (no rotation model ships), `model` inverting the plant file's `rotation` section.
Inside, the rotation's settings become a `CompensationConfig` whose `_mm` fields hold degrees
(`for_axis`), as the step log's value columns do on rotation rows.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import structlog
from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol.messages import Axis

if TYPE_CHECKING:
    from firmware_shims.world.plant import PlantSpec

log = structlog.get_logger("slave.compensation")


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


class ModelChoice(BaseModel):
    """What each axis's section says about its model: the kind, the file it needs, the
    solver's iterations."""

    model_config = ConfigDict(extra="forbid")
    kind: CompensatorKind = "none"
    #: paper/inverse: the ONNX artefact
    model_file: str | None = None
    #: model: the plant file whose physics is inverted (required for kind = "model")
    plant_file: str | None = None
    iterations_n: int = Field(default=4, ge=1, le=20)  # inverse/model: solver iterations

    def _check_files(self, plant_file_is: str) -> None:
        if self.kind == "model" and not self.plant_file:
            raise ValueError(f"kind = 'model' needs plant_file ({plant_file_is})")
        if self.model_file and self.kind not in ("paper", "inverse"):
            raise ValueError(f"model_file is used by kinds paper/inverse, not {self.kind!r}")


class RotationCompensationConfig(ModelChoice):
    """`[compensation.rotation]`: the rotation axis's compensator, in degrees. The default is
    identity: a rotation model is a plant file's `rotation` section (kind "model", e.g. `rcs
    analyze --axis rotation`'s) or a learned model trained on rotation rows (paper/inverse:
    `model_file` required, the shipped model is translation's)."""

    feedback: bool = False
    max_correction_deg: float = Field(default=3.0, ge=0.0, le=10.0)

    @model_validator(mode="after")
    def _needs(self) -> RotationCompensationConfig:
        self._check_files("a plant file with a rotation section")
        if self.kind in ("paper", "inverse") and not self.model_file:
            raise ValueError(f"kind = {self.kind!r} needs model_file (no rotation model ships)")
        return self


class CompensationConfig(ModelChoice):
    """Defaults: the shipped GRU, inverted, with the feedback trim — the configuration that
    meets the in-RCS targets on the reference robot (docs/compensation.md). `model_file`
    None = the shipped models/default.onnx."""

    kind: CompensatorKind = "inverse"
    feedback: bool = True
    max_correction_mm: float = Field(default=1.0, ge=0.0, le=10.0)
    #: the model store (store.py): uploaded models, activation without a restart, rollback;
    #: None = no store (`rcs model activate` and `rcs calibrate`'s deployment are refused)
    store_dir: str | None = None
    store_max_mb: float = Field(default=64.0, gt=0.0, le=4096.0)
    #: the rotation axis's compensator (the store is shared: each model records its axis)
    rotation: RotationCompensationConfig = RotationCompensationConfig()

    @model_validator(mode="after")
    def _needs(self) -> CompensationConfig:
        self._check_files("the plant model to invert")
        return self

    def for_axis(self, axis: Axis) -> CompensationConfig:
        """One axis's settings in this model's shape (on rotation its `_mm` fields hold
        degrees); the store settings are the shared ones."""
        if axis is Axis.TRANSLATION:
            return self
        r = self.rotation
        return self.model_copy(
            update={
                "kind": r.kind,
                "model_file": r.model_file,
                "plant_file": r.plant_file,
                "feedback": r.feedback,
                "max_correction_mm": r.max_correction_deg,
                "iterations_n": r.iterations_n,
            }
        )


def rotation_plant(spec: PlantSpec, source: object) -> PlantSpec:
    """The rotation model of a plant file: its `rotation` section beside an ideal translation,
    the form the model store keeps (its content id names the rotation model). A file without
    one is refused: its rotation is ideal, there is nothing to invert."""
    from firmware_shims.world.plant import PlantSpec

    if spec.rotation is None:
        raise ValueError(f"{source} has no rotation section (an ideal rotation: nothing to invert)")
    return PlantSpec(
        rotation=spec.rotation, description=spec.description, provenance=spec.provenance
    )


def _plant_compensator(config: CompensationConfig, axis: Axis) -> Compensator:
    """Kind "model" on `axis`: translation inverts the file's top level, rotation its
    rotation section, the compensator named by the id of that section's stored form."""
    from slave_daemon.compensation.compensators import build

    if axis is Axis.TRANSLATION:
        return build(config)
    from firmware_shims.world.plant import load_plant
    from slave_daemon.compensation.plant_model import plant_id

    assert config.plant_file is not None  # the config validator requires it for "model"
    try:
        stored = rotation_plant(load_plant(config.plant_file), config.plant_file)
    except ValueError as exc:
        raise ValueError(f"rotation compensation plant file: {exc}") from exc
    comp = build(config, plant=stored.axis("rotation"))
    section_id = comp.predictor.model_id
    comp.predictor.model_id = plant_id(stored)
    comp.model_id = "+".join(
        p for p in (comp.predictor.model_id, "fb" if comp.feedback else "") if p
    )
    log.info(
        "rotation_compensator",
        model_id=comp.model_id,
        section_id=section_id,  # the id `compensator` logged: the section as a plant alone
        max_correction_deg=config.max_correction_mm,
    )
    return comp


def build_compensator(config: CompensationConfig, axis: Axis = Axis.TRANSLATION) -> Compensator:
    """`axis`'s compensator from the configuration (`[compensation]` for translation,
    `[compensation.rotation]` for rotation). A model that cannot be used raises ValueError
    naming the file and the reason."""
    cfg = config.for_axis(axis)
    if cfg.kind == "none" and not cfg.feedback:
        return IdentityCompensator()
    if cfg.kind == "model":
        return _plant_compensator(cfg, axis)
    from slave_daemon.compensation.compensators import build

    return build(cfg)


def build_with_model(
    config: CompensationConfig, model_file: str, axis: Axis = Axis.TRANSLATION
) -> Compensator:
    """The axis's configured compensator with another learned model (the model store's
    activation): the configured rule when it uses a model (paper/inverse), else the inversion."""
    cfg = config.for_axis(axis)
    kind = cfg.kind if cfg.kind in ("paper", "inverse") else "inverse"
    return build_compensator(
        cfg.model_copy(update={"kind": kind, "model_file": model_file, "plant_file": None})
    )


def build_with_plant(
    config: CompensationConfig, plant_file: str, axis: Axis = Axis.TRANSLATION
) -> Compensator:
    """The axis's configured compensator's settings (feedback, bound) with the inversion of a
    plant file: a physics model from the store (`rcs calibrate`'s extended plant)."""
    cfg = config.for_axis(axis)
    return _plant_compensator(
        cfg.model_copy(update={"kind": "model", "plant_file": plant_file, "model_file": None}),
        axis,
    )


__all__ = [
    "CompensationConfig",
    "Compensator",
    "CompensatorKind",
    "IdentityCompensator",
    "RotationCompensationConfig",
    "StepContext",
    "build_compensator",
    "build_with_model",
    "build_with_plant",
    "rotation_plant",
]
