"""The effect library: one class per physical effect, and everything known about it.

A class carries its definition (docstring), its parameters (pydantic fields: units in the
names, physical bounds, so a hand-edited plant file fails loudly), its place in the
composition order (`stage`, then `rank`), its simulation (the stage's method, which both the
stateful `PlantSimulator` and the vectorised response in vector.py call) and the fit hints
the analysis needs (`natural_zero`, `search`, `neutral`, `starts`). The tables the rest of the
code reads (`EFFECT_TYPES`, `EFFECT_ORDER`, `PER_STEP`, `NOISE_EFFECTS`, `PARAM_NAMES`, the
analysis's candidate list `LIBRARY_NAMES`) derive from the classes, so adding an effect is one
class here and its tests (docs/analysis.md shows one).

Why the fit hints live on the class, not in a companion the analysis owns: how to bound and
start an effect is knowledge about that effect (a knee lies within the observed step sizes, a
loss starts from a least-squares fit of its regressor), and it changes whenever the
definition does, so it belongs in the one place a developer edits. The analysis's data and
algorithms (the log, its residual, the periodogram, the grid scan) stay in `tools/analysis`
and reach a class only through the `Span` and `Probe` protocols below, so this package
imports nothing from the analysis; the world-only effects (`firmware_shims.world.reality`)
share the `PhysicalEffect` shape but no hints, so the analysis has nothing to find them by.

Names and parameter names are a contract shared by the plant file, `rcs analyze` and its
OUT.json; renaming one is a file-format change.

Machine units: every effect is generic in its axis's machine unit (protocol/messages.py):
millimetres on translation, degrees on rotation. The parameter names say `mm` (the translation
axis's unit, and the library's); on the rotation axis the same parameter holds degrees, and the
plant file's `rotation` section and the analysis's report spell it in degrees (`unit_name`:
`gap_mm` → `gap_deg`, `knee_mm_s` → `knee_deg_s`, `ratio_per_m` → `ratio_per_kdeg`). Where an
axis's physics bounds a parameter tighter than the class does, `AXIS_BOUNDS` says so, once.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, Protocol, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from protocol.steplog import AXIS_UNITS

Params = dict[str, float]
#: a parameter's search range for the observed data and its typical magnitude (the optimiser
#: works in parameter / typical, so one finite-difference step suits all)
Search = tuple[float, float, float]


class PhysicalEffect(BaseModel):
    """The shape every simulated effect has (library and world-only): typed, bounded,
    immutable parameters."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)
    #: the order within its stage (per-step effects compose in it)
    rank: ClassVar[int] = 0
    #: True when only the carriage sees the effect (it lies in the mechanism, after the motor's
    #: own sensor), False when the motor's sensor sees it too (plant/sensing.py says why):
    #: the mechanism unless a class says otherwise
    after_motor_sensor: ClassVar[bool] = True

    def params(self) -> Params:
        return {k: float(v) for k, v in self.model_dump().items() if k not in ("name", "kind")}


class Stage(IntEnum):
    """Where in the composition an effect acts (the plant's canonical order)."""

    GRID = 0  # the drive's step grid on the commanded position
    STEP = 1  # each step's motion (`PlantEffect.apply`)
    PLAY = 2  # the cumulative position, sequentially (one state per run)
    MAP = 3  # the position reached, mapped to the carriage's (position-dependent lead)
    CARRY = 4  # across steps: part of a step's motion lands in the next
    NOISE = 5  # the error, not the deterministic response


#: stages with one slot in the composition (at most one library effect each)
SINGLE_STAGES = (Stage.GRID, Stage.PLAY, Stage.MAP, Stage.CARRY)


class Span(Protocol):
    """The observed ranges of a log (`tools.analysis.model.DataRanges`): outside them a knee,
    a period or a grid is unidentifiable."""

    @property
    def u_lo(self) -> float: ...  # |u| quantiles (mm)
    @property
    def u_hi(self) -> float: ...
    @property
    def v_lo(self) -> float: ...  # |v| quantiles (mm/s)
    @property
    def v_hi(self) -> float: ...
    @property
    def x_lo(self) -> float: ...  # commanded positions (mm)
    @property
    def x_hi(self) -> float: ...
    @property
    def travel_m(self) -> float: ...  # the session's travel
    @property
    def sigma0(self) -> float: ...  # robust spread of d − u (mm)
    @property
    def x_span(self) -> float: ...

    @property
    def period_hi_mm(self) -> float: ...

    @property
    def axis(self) -> str: ...  # the log's axis: its `AXIS_BOUNDS` and drive step
    @property
    def drive_step(self) -> float: ...  # `AXIS_DRIVE_STEP` of the axis (machine units)
    @property
    def unit(self) -> float: ...  # `AXIS_LENGTH_UNIT` of the axis


class Probe(Protocol):
    """What a starting point may compute from a log and the current model's residual
    (`tools.analysis.model.LogProbe`)."""

    @property
    def ranges(self) -> Span: ...
    @property
    def u_mm(self) -> np.ndarray: ...
    @property
    def v_mm_s(self) -> np.ndarray: ...
    @property
    def x_before_mm(self) -> np.ndarray: ...  # commanded position before each step
    @property
    def travel_mm(self) -> np.ndarray: ...  # the session's travel before each step
    @property
    def moving(self) -> np.ndarray: ...
    @property
    def prev(self) -> np.ndarray: ...  # previous step of the same run, −1 at a run's first
    @property
    def resid(self) -> np.ndarray: ...  # the current model's innovations

    def least_squares(self, regressor: np.ndarray) -> float:
        """The residual's coefficient on `regressor` over the moving steps."""
        ...

    def periodogram(self, longest_mm: float | None) -> tuple[float, float, float]:
        """(amplitude, period, phase) of the best cyclic lead error in the residual."""
        ...

    def grid_scan(self) -> list[Params]:
        """The best step grids (`step_mm`, `phase_mm`) in the residual."""
        ...


@dataclass(frozen=True)
class StepInputs:
    """What the per-step effects read besides the step: the master velocity, the commanded
    position before the step and the session's travel before it (mm; None: zero)."""

    v_mm_s: np.ndarray
    x_mm: np.ndarray | None = None
    travel_mm: np.ndarray | None = None


def quantise(y_mm: np.ndarray | float, step_mm: float, phase_mm: float) -> np.ndarray:
    """The motor's step grid: the nearest grid point `phase_mm + k·step_mm`."""
    return phase_mm + step_mm * np.round((np.asarray(y_mm) - phase_mm) / step_mm)


#: the unit of an axis's session travel (drift: ratio per metre, per thousand degrees)
_TRAVEL_UNITS = {"mm": "m", "deg": "kdeg"}
#: physical bounds (machine units) an axis puts on a parameter beyond its class's own: the
#: rotation runs through a belt and pulleys, whose play is a few degrees at most and whose cyclic
#: error repeats once per pulley revolution (the output pulley's 360° at the longest, seen up to
#: 10 % longer or shorter in the measured frame: the belt's ratio error scales it too, and a fit
#: of a true 360° needs room on both sides of it)
AXIS_BOUNDS: dict[str, dict[tuple[str, str], tuple[float, float]]] = {
    "translation": {},
    "rotation": {
        ("backlash", "gap_mm"): (0.0, 5.0),
        ("periodic", "period_mm"): (1.0, 400.0),
        ("periodic", "amplitude_mm"): (0.0, 5.0),
        ("stiction", "loss_mm"): (0.0, 5.0),
    },
}


#: each axis's drive step (machine units): the finest motion its AZD-KD makes, 1000 steps a
#: turn (the translation's 6 mm lead; the rotation's 360° on a 1:1 belt). A step grid at it is
#: the drive itself, the finest grid the analysis searches
AXIS_DRIVE_STEP: dict[str, float] = {"translation": 0.006, "rotation": 0.36}
#: machine units per library millimetre in the fit hints' absolute constants (the floors of
#: typical sizes, starting points, the shortest period looked for), which were set for the
#: translation's steps: the rotation's steps and speeds are 6× the translation's (the master's
#: 1 mm is 6° of twist). Every range and start otherwise follows the log (its steps, speeds,
#: positions, noise, travel), the drive step and `AXIS_BOUNDS`
AXIS_LENGTH_UNIT: dict[str, float] = {"translation": 1.0, "rotation": 6.0}


def unit_name(param: str, unit: str) -> str:
    """A parameter's name in `unit` (the library's names are in mm): `gap_mm` → `gap_deg`."""
    if unit == "mm":
        return param
    travel = _TRAVEL_UNITS[unit]
    return "_".join(unit if t == "mm" else travel if t == "m" else t for t in param.split("_"))


def library_name(param: str, unit: str) -> str:
    """The inverse of `unit_name`: `gap_deg` → `gap_mm`; a name in another unit raises."""
    if unit == "mm":
        return param
    tokens = param.split("_")
    travel = _TRAVEL_UNITS[unit]
    if "mm" in tokens or "m" in tokens:
        raise ValueError(f"{param}: this section is in {unit}: {unit_name(param, unit)}")
    return "_".join("mm" if t == unit else "m" if t == travel else t for t in tokens)


def check_axis_bounds(effects: Sequence[PhysicalEffect], axis: str) -> None:
    """Each parameter within its axis's bounds (`AXIS_BOUNDS`); one `ValueError` line if not."""
    bounds = AXIS_BOUNDS[axis]
    unit = AXIS_UNITS[axis]
    for e in effects:
        name = str(getattr(e, "name", getattr(e, "kind", "")))
        for param, value in e.params().items():
            lo_hi = bounds.get((name, param))
            if lo_hi is not None and not lo_hi[0] <= abs(value) <= lo_hi[1]:
                raise ValueError(
                    f"{axis}: {name}.{unit_name(param, unit)} = {value:g} is outside the "
                    f"{axis} axis's [{lo_hi[0]:g}, {lo_hi[1]:g}] {unit}"
                )


_LIBRARY: dict[str, type[PlantEffect]] = {}
_SEALED = False  # set once the library's classes are defined


class PlantEffect(PhysicalEffect):
    """A library effect: simulated, and known to the analysis (it may be fitted).

    Subclasses set `name` (a `Literal` field: the plant file's discriminator), `stage`,
    `rank`, `natural_zero`, and implement their stage's method and the fit hints. Defining a
    subclass registers it (in definition order: the analysis's candidate order)."""

    name: str
    stage: ClassVar[Stage]
    #: parameters whose lower bound 0 means "this part of the effect is absent" (an estimate
    #: there is an absent effect, never one "at a bound" of its search range)
    natural_zero: ClassVar[frozenset[str]] = frozenset()
    #: circular parameters (phases, each with its `cycle`): never at a bound
    circular: ClassVar[frozenset[str]] = frozenset()
    #: (signed, phase) pairs: the plant file stores the signed parameter ≥ 0, folding a
    #: negative value into the phase by half a cycle
    sign_folds: ClassVar[tuple[tuple[str, str], ...]] = ()
    #: parameters the likelihood is piecewise constant in (no gradient, no curvature): the
    #: analysis searches them on a grid and holds them in the gradient search
    piecewise: ClassVar[frozenset[str]] = frozenset()
    #: starting points a fit adding the effect takes to the end (the best by their own
    #: likelihood): more than one where the starts lie in basins of the likelihood that the
    #: starting values cannot rank
    basins: ClassVar[int] = 1
    #: the per-step effect reads the commanded position / the session's travel
    uses_position: ClassVar[bool] = False
    uses_travel: ClassVar[bool] = False

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs: Any) -> None:
        super().__pydantic_init_subclass__(**kwargs)
        name = cls.model_fields["name"].default
        if _SEALED:
            raise TypeError(f"library effect {name!r}: define it in {__name__} (one registry)")
        _LIBRARY[name] = cls

    @classmethod
    def fast(cls, params: Params) -> PlantEffect:
        """An instance without validation (the likelihood's inner loop: raw fitted values,
        not folded into the plant file's canonical form)."""
        values: dict[str, Any] = dict(params)
        return cls.model_construct(**values)

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        """A per-step effect on the step `det` (`sign`: the step's direction)."""
        raise NotImplementedError(f"{self.name} acts at stage {self.stage.name}, not per step")

    @classmethod
    def cycle(cls, param: str, params: Params) -> float:
        """The cycle of the circular parameter `param` at `params`."""
        raise NotImplementedError(f"{cls.__name__}.{param} is not circular")

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        """Each parameter's search range for data with ranges `r`, and its typical size."""
        raise NotImplementedError

    @classmethod
    def axis_search(cls, r: Span) -> dict[str, Search]:
        """`search(r)` within the physical bounds of the log's axis (`AXIS_BOUNDS`; a signed
        parameter's bound is on its magnitude, as `check_axis_bounds` reads it)."""
        out = {}
        bounds = AXIS_BOUNDS[r.axis]
        for p, (lo, hi, typical) in cls.search(r).items():
            b = bounds.get((cls.model_fields["name"].default, p))
            if b is not None:
                lo = max(lo, -b[1]) if lo < 0 else max(lo, b[0])
                hi = max(min(hi, b[1]), lo)
            out[p] = (lo, hi, typical)
        return out

    @classmethod
    def neutral(cls, r: Span) -> Params:
        """Parameters at which the effect does nothing (a grid: nothing measurable)."""
        raise NotImplementedError

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        """Starting points of a fit that adds this effect (the neutral one is added)."""
        raise NotImplementedError


def _ramp(y: Any) -> Any:
    """max(0, y), on floats without numpy's per-call cost."""
    return max(y, 0.0) if isinstance(y, float) else np.maximum(0.0, y)


def _strength_loss(det: np.ndarray, sign: np.ndarray, loss: np.ndarray | float) -> np.ndarray:
    return sign * _ramp(abs(det) - loss)


def _knee_starts(
    values: np.ndarray, knee: str, slope: str, slopes: Sequence[float]
) -> list[Params]:
    """A knee at quantiles of the variable it acts on, with each of a few slopes."""
    return [
        {knee: float(np.quantile(values, q)), slope: sl}
        for q in (0.1, 0.3, 0.5, 0.7, 0.9)
        for sl in slopes
    ]


class Scale(PlantEffect):
    """Lead error of the screw: `det = (1 + ratio)·u`."""

    name: Literal["scale"] = "scale"
    ratio: float = Field(ge=-0.9, le=0.9)
    stage: ClassVar[Stage] = Stage.STEP
    rank: ClassVar[int] = 0

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        return (1.0 + self.ratio) * det

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        return {"ratio": (-0.5, 0.5, 0.01)}

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"ratio": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        return [{"ratio": x} for x in (-0.05, 0.0, 0.05)]


class Drift(PlantEffect):
    """A scale that drifts over the session (a screw warming up): `det = (1 + ratio_per_m·s)·u`,
    `s` the distance travelled (Σ|u|, metres) in the session before the step."""

    name: Literal["drift"] = "drift"
    ratio_per_m: float = Field(ge=-10.0, le=10.0)
    stage: ClassVar[Stage] = Stage.STEP
    rank: ClassVar[int] = 1
    uses_travel: ClassVar[bool] = True

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        t = np.zeros_like(det) if inp.travel_mm is None else inp.travel_mm
        return (1.0 + self.ratio_per_m * 1e-3 * t) * det

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        return {"ratio_per_m": (-0.5 / r.travel_m, 0.5 / r.travel_m, 0.01 / r.travel_m)}

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"ratio_per_m": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        return [{"ratio_per_m": p.least_squares(p.u_mm * p.travel_mm * 1e-3)}, {"ratio_per_m": 0.0}]


class Stiction(PlantEffect):
    """Lost motion on every step: `det = sign(u)·max(0, |u| − loss_mm)`."""

    name: Literal["stiction"] = "stiction"
    loss_mm: float = Field(ge=0.0, le=20.0)
    stage: ClassVar[Stage] = Stage.STEP
    rank: ClassVar[int] = 2
    natural_zero: ClassVar[frozenset[str]] = frozenset({"loss_mm"})

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        return _strength_loss(det, sign, self.loss_mm)

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi = max(r.u_hi, 1e-3)
        return {"loss_mm": (0.0, u_hi, max(0.02 * r.unit, 0.05 * u_hi))}

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"loss_mm": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        k = p.ranges.unit
        return [{"loss_mm": x * k} for x in (0.01, 0.05, 0.2, 0.5) if x * k < p.ranges.u_hi]


class DepthFriction(PlantEffect):
    """Friction growing with insertion depth: every step loses
    `loss_mm_per_mm·max(0, X − entry_mm)`, `X` the commanded position before the step:
    `det = sign(u)·max(0, |u| − loss_mm_per_mm·max(0, X − entry_mm))`."""

    name: Literal["depth_friction"] = "depth_friction"
    entry_mm: float = Field(ge=-1000.0, le=1000.0)
    loss_mm_per_mm: float = Field(ge=0.0, le=1.0)
    stage: ClassVar[Stage] = Stage.STEP
    rank: ClassVar[int] = 3
    natural_zero: ClassVar[frozenset[str]] = frozenset({"loss_mm_per_mm"})
    uses_position: ClassVar[bool] = True
    #: the entry point is searched this many spans before the first position (the catheter
    #: may already be inside when the log begins)
    ENTRY_BEFORE_SPANS: ClassVar[float] = 2.0

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        x = np.zeros_like(det) if inp.x_mm is None else inp.x_mm
        return _strength_loss(det, sign, self.loss_mm_per_mm * _ramp(x - self.entry_mm))

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi = max(r.u_hi, 1e-3)
        return {
            "entry_mm": (
                r.x_lo - cls.ENTRY_BEFORE_SPANS * r.x_span,
                r.x_hi,
                max(0.5 * r.unit, 0.02 * r.x_span),
            ),
            "loss_mm_per_mm": (0.0, u_hi / r.x_span, 0.05 * u_hi / r.x_span),
        }

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"entry_mm": 0.5 * (r.x_lo + r.x_hi), "loss_mm_per_mm": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        out = []
        s = np.sign(p.u_mm)
        for q in (-1.5, -0.6, -0.2, 0.02, 0.2, 0.4, 0.6, 0.8):  # entries before the data too
            e = p.ranges.x_lo + q * p.ranges.x_span
            loss = max(0.0, p.least_squares(-s * np.maximum(0.0, p.x_before_mm - e)))
            out.append({"entry_mm": e, "loss_mm_per_mm": loss})
        return out


class StepSaturation(PlantEffect):
    """Large steps fall short: `det = sign(u)·(|u| − slope·max(0, |u| − knee_mm))`."""

    name: Literal["step_saturation"] = "step_saturation"
    knee_mm: float = Field(ge=0.0, le=200.0)
    slope: float = Field(ge=0.0, le=1.0)
    stage: ClassVar[Stage] = Stage.STEP
    rank: ClassVar[int] = 4
    natural_zero: ClassVar[frozenset[str]] = frozenset({"slope"})

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        a = abs(det)
        return sign * (a - self.slope * _ramp(a - self.knee_mm))

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi = max(r.u_hi, 1e-3)
        return {
            "knee_mm": (r.u_lo, r.u_hi, max(0.1 * r.unit, 0.1 * u_hi)),
            "slope": (0.0, 1.0, 0.05),
        }

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"knee_mm": r.u_hi, "slope": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        return _knee_starts(np.abs(p.u_mm[p.moving]), "knee_mm", "slope", (0.05, 0.2, 0.5))


class VelocityLag(PlantEffect):
    """Fast steps fall short: `det = sign(u)·max(0, |u| − slope_s·max(0, |v| − knee_mm_s))`."""

    name: Literal["velocity_lag"] = "velocity_lag"
    knee_mm_s: float = Field(ge=0.0, le=1000.0)
    slope_s: float = Field(ge=0.0, le=10.0)
    stage: ClassVar[Stage] = Stage.STEP
    rank: ClassVar[int] = 5
    natural_zero: ClassVar[frozenset[str]] = frozenset({"slope_s"})

    def apply(self, det: np.ndarray, sign: np.ndarray, inp: StepInputs) -> np.ndarray:
        lag = self.slope_s * _ramp(abs(inp.v_mm_s) - self.knee_mm_s)
        return _strength_loss(det, sign, lag)

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi, v_hi = max(r.u_hi, 1e-3), max(r.v_hi, 1e-3)
        return {
            "knee_mm_s": (r.v_lo, r.v_hi, max(0.5 * r.unit, 0.1 * v_hi)),
            "slope_s": (0.0, 2.0 * u_hi / v_hi, 0.2 * u_hi / v_hi / 10),
        }

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"knee_mm_s": r.v_hi, "slope_s": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        r = p.ranges
        slopes = [sl * r.u_hi / r.v_hi for sl in (0.02, 0.1, 0.3)]
        return _knee_starts(np.abs(p.v_mm_s[p.moving]), "knee_mm_s", "slope_s", slopes)


class Quantisation(PlantEffect):
    """Moves land on the motor's step grid: the drive rounds the commanded position `X` to
    `Q(X) = phase_mm + step_mm·round((X − phase_mm)/step_mm)` and moves `Q(X_i) − Q(X_{i−1})`
    (the step the other effects then act on). Stored with `phase_mm` in [0, step_mm)."""

    after_motor_sensor: ClassVar[bool] = False  # the drive sees it (plant/sensing.py)

    name: Literal["quantisation"] = "quantisation"
    step_mm: float = Field(gt=0.0, le=50.0)
    phase_mm: float = 0.0
    stage: ClassVar[Stage] = Stage.GRID
    # the drive's own step (`AXIS_DRIVE_STEP`, the finest grid searched): a grid no coarser
    # than the drive is none
    natural_zero: ClassVar[frozenset[str]] = frozenset({"step_mm"})
    circular: ClassVar[frozenset[str]] = frozenset({"phase_mm"})
    piecewise: ClassVar[frozenset[str]] = frozenset({"step_mm", "phase_mm"})

    @model_validator(mode="before")
    @classmethod
    def _fold_phase(cls, data: object) -> object:
        if isinstance(data, dict) and "step_mm" in data and float(data["step_mm"]) > 0:
            data = {**data, "phase_mm": float(data.get("phase_mm", 0.0)) % float(data["step_mm"])}
        return data

    def grid_mm(self, x_mm: np.ndarray) -> np.ndarray:
        """The grid point the drive moves to for a commanded position."""
        return quantise(x_mm, self.step_mm, self.phase_mm)

    @classmethod
    def cycle(cls, param: str, params: Params) -> float:
        return params["step_mm"]

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi = max(r.u_hi, 1e-3)
        typical = max(0.01 * r.unit, r.drive_step)
        return {
            "step_mm": (r.drive_step, max(u_hi, r.drive_step), typical),
            "phase_mm": (-1e3 * r.unit, 1e3 * r.unit, typical),
        }

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"step_mm": r.drive_step, "phase_mm": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        return p.grid_scan()


class Backlash(PlantEffect):
    """Play of width `gap_mm` on the cumulative position. Its state at a run's start is carried
    from the previous run when the runs are consecutive; otherwise a simulator engages it in the
    run's first direction and the analysis treats it as unknown (docs/analysis.md)."""

    name: Literal["backlash"] = "backlash"
    gap_mm: float = Field(ge=0.0, le=20.0)
    stage: ClassVar[Stage] = Stage.PLAY
    natural_zero: ClassVar[frozenset[str]] = frozenset({"gap_mm"})

    @property
    def active(self) -> bool:
        return self.gap_mm > 0

    def engaged_mm(self, y_mm: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The play's output at rest at `y_mm`, engaged for a first move in `direction`."""
        return y_mm - np.copysign(0.5 * self.gap_mm, direction)

    def follow_mm(self, z_mm: np.ndarray, y_mm: np.ndarray) -> np.ndarray:
        """The play's output after its input moves to `y_mm` (from output `z_mm`)."""
        h = 0.5 * self.gap_mm
        return np.clip(z_mm, y_mm - h, y_mm + h)

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi = max(r.u_hi, 1e-3)
        return {"gap_mm": (0.0, 2.0 * u_hi, max(0.02 * r.unit, 0.05 * u_hi))}

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"gap_mm": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        return [{"gap_mm": g * max(p.ranges.u_hi, 1e-3)} for g in (0.01, 0.03, 0.08, 0.2, 0.5)]


#: the largest cyclic lead error a plant file may hold
AMPLITUDE_MAX_MM = 10.0


class Periodic(PlantEffect):
    """Cyclic lead error: `S(x) = x + amplitude_mm·sin(2πx/period_mm + phase_rad)`.

    Stored in its simplest identifiable form (amplitude ≥ 0, phase in [0, 2π)); a negative
    amplitude is folded into the phase on validation so equal plants compare equal."""

    name: Literal["periodic"] = "periodic"
    amplitude_mm: float = Field(ge=-AMPLITUDE_MAX_MM, le=AMPLITUDE_MAX_MM)
    period_mm: float = Field(gt=0.0, le=1000.0)
    phase_rad: float = 0.0
    stage: ClassVar[Stage] = Stage.MAP
    circular: ClassVar[frozenset[str]] = frozenset({"phase_rad"})
    sign_folds: ClassVar[tuple[tuple[str, str], ...]] = (("amplitude_mm", "phase_rad"),)
    # a cycle within the span and a partial one over it: amplitude and period trade off along
    # the partial one, and a start there can sit on a ridge lower than its starting value says
    basins: ClassVar[int] = 2

    @model_validator(mode="before")
    @classmethod
    def _canonical(cls, data: object) -> object:
        if isinstance(data, dict) and "amplitude_mm" in data:
            amp = float(data["amplitude_mm"])
            phase = float(data.get("phase_rad", 0.0))
            if amp < 0:
                amp, phase = -amp, phase + math.pi
            data = {**data, "amplitude_mm": amp, "phase_rad": phase % (2.0 * math.pi)}
        return data

    @classmethod
    def cycle(cls, param: str, params: Params) -> float:
        return 2.0 * math.pi

    def map_mm(self, x_mm: np.ndarray) -> np.ndarray:
        """`S(x)`: where the carriage is when the screw's nominal position is `x_mm`."""
        arg = 2.0 * np.pi * x_mm / self.period_mm + self.phase_rad
        return x_mm + self.amplitude_mm * np.sin(arg)

    def moved_mm(self, after_mm: np.ndarray, before_mm: np.ndarray) -> np.ndarray:
        """`S(after) − S(before)`, written as a difference of sines (the vectorised form)."""
        w = 2.0 * np.pi / self.period_mm
        d = after_mm - before_mm
        return d + self.amplitude_mm * (
            np.sin(w * after_mm + self.phase_rad) - np.sin(w * before_mm + self.phase_rad)
        )

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi = max(r.u_hi, 1e-3)
        a_hi = min(2.0 * u_hi, AMPLITUDE_MAX_MM)  # within the field's bound: a fit may reach it
        k = r.unit
        return {
            "amplitude_mm": (-a_hi, a_hi, max(0.01 * k, 0.02 * u_hi)),
            "period_mm": (0.5 * k, max(1.0 * k, r.period_hi_mm), 0.5 * k),
            "phase_rad": (-4.0 * np.pi, 4.0 * np.pi, 0.3),
        }

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"amplitude_mm": 0.0, "period_mm": min(10.0 * r.unit, r.x_span), "phase_rad": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        # the best cycle within the span and the best partial cycle over it: the fit keeps
        # whichever start has the higher likelihood
        out = []
        for longest in (None, p.ranges.period_hi_mm):
            amp, per, ph = p.periodogram(longest)
            out.append({"amplitude_mm": amp, "period_mm": per, "phase_rad": ph})
        return out


class CarryOver(PlantEffect):
    """Part of a step's motion lands in the next step (settling, tool compliance, a completion
    signal before the load has stopped): `det_i = (1 − fraction)·m_i + fraction·m_{i−1}`, `m`
    the motion after all other effects; the pending part crosses into a consecutive run."""

    name: Literal["carry_over"] = "carry_over"
    fraction: float = Field(ge=0.0, le=0.95)
    stage: ClassVar[Stage] = Stage.CARRY
    natural_zero: ClassVar[frozenset[str]] = frozenset({"fraction"})

    def pending_mm(self, m_mm: Any) -> Any:
        """The part of a step's motion `m_mm` that lands in the next step."""
        return self.fraction * m_mm

    def landed_mm(self, m_mm: Any, pending_mm: Any) -> Any:
        """What a step with motion `m_mm` moves, the previous step's `pending_mm` included."""
        return (1.0 - self.fraction) * m_mm + pending_mm

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        return {"fraction": (0.0, 0.9, 0.02)}

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"fraction": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        up = np.where(p.prev >= 0, p.u_mm[np.maximum(p.prev, 0)], 0.0)
        c = p.least_squares(up - p.u_mm)
        return [{"fraction": float(np.clip(c, 0.0, 0.8))}, {"fraction": 0.05}]


class AR1(PlantEffect):
    """Correlated error: `e_i = phi·e_{i−1} + η_i` within a run."""

    after_motor_sensor: ClassVar[bool] = False  # the drive sees it (plant/sensing.py)

    name: Literal["ar1"] = "ar1"
    phi: float = Field(gt=-0.99, lt=0.99)
    stage: ClassVar[Stage] = Stage.NOISE
    rank: ClassVar[int] = 0

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        return {"phi": (-0.95, 0.95, 0.05)}

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"phi": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        ok = p.prev >= 0
        r = p.resid
        rho = float(np.corrcoef(r[ok], r[p.prev[ok]])[0, 1]) if ok.sum() > 3 else 0.0
        return [{"phi": float(np.clip(rho, -0.9, 0.9))}, {"phi": 0.0}]


class Spread(PlantEffect):
    """Heteroscedastic noise: the scale of step i's innovation is
    `sigma_mm + step_ratio·|u| + speed_s·|v|` (its standard deviation when Gaussian)."""

    after_motor_sensor: ClassVar[bool] = False  # the drive sees it (plant/sensing.py)

    name: Literal["spread"] = "spread"
    step_ratio: float = Field(ge=0.0, le=1.0)
    speed_s: float = Field(ge=0.0, le=1.0)
    stage: ClassVar[Stage] = Stage.NOISE
    rank: ClassVar[int] = 1
    natural_zero: ClassVar[frozenset[str]] = frozenset({"step_ratio", "speed_s"})

    def scale_mm(self, sigma_mm: Any, u_mm: Any, v_mm_s: Any) -> Any:
        """The innovation's scale of each step, from the plant's `sigma_mm`."""
        return sigma_mm + self.step_ratio * np.abs(u_mm) + self.speed_s * np.abs(v_mm_s)

    @classmethod
    def search(cls, r: Span) -> dict[str, Search]:
        u_hi, v_hi, s0 = max(r.u_hi, 1e-3), max(r.v_hi, 1e-3), r.sigma0
        return {
            "step_ratio": (
                0.0,
                min(1.0, 20.0 * s0 / max(r.u_lo, 1e-3)),
                max(1e-4, 0.1 * s0 / u_hi),
            ),
            "speed_s": (0.0, min(1.0, 20.0 * s0 / max(r.v_lo, 1e-3)), max(1e-5, 0.1 * s0 / v_hi)),
        }

    @classmethod
    def neutral(cls, r: Span) -> Params:
        return {"step_ratio": 0.0, "speed_s": 0.0}

    @classmethod
    def starts(cls, p: Probe) -> list[Params]:
        r = p.ranges
        s0 = r.sigma0
        return [
            {"step_ratio": a * s0 / max(r.u_hi, 1e-3), "speed_s": b * s0 / max(r.v_hi, 1e-3)}
            for a, b in ((0.5, 0.0), (0.0, 0.5), (2.0, 0.0), (0.0, 2.0), (1.0, 1.0))
        ]


_SEALED = True


def _order_key(cls: type[PlantEffect]) -> tuple[int, int]:
    return (int(cls.stage), cls.rank)


def _check_library() -> None:
    """Each stage slot holds what the composition can take; ranks are unique per stage."""
    keys = [_order_key(c) for c in _LIBRARY.values()]
    if len(set(keys)) != len(keys):
        raise TypeError(f"library effects share a (stage, rank): {sorted(keys)}")
    for st in SINGLE_STAGES:
        held = [n for n, c in _LIBRARY.items() if c.stage is st]
        if len(held) > 1:
            raise TypeError(f"stage {st.name} has one slot, held by {held}")


_check_library()

#: every library effect by name, in definition order (the analysis's candidate order)
EFFECT_TYPES: dict[str, type[PlantEffect]] = dict(_LIBRARY)
LIBRARY_NAMES: tuple[str, ...] = tuple(EFFECT_TYPES)
#: canonical composition order: the drive's step grid on the commanded position, per-step
#: effects on the resulting step, then backlash on the cumulative position, then periodic, then
#: carry-over of motion into the next step; ar1 and spread shape the noise
EFFECT_ORDER: tuple[str, ...] = tuple(
    sorted(EFFECT_TYPES, key=lambda n: _order_key(EFFECT_TYPES[n]))
)
PER_STEP: tuple[str, ...] = tuple(n for n in EFFECT_ORDER if EFFECT_TYPES[n].stage is Stage.STEP)
#: effects that shape the noise, not the deterministic response
NOISE_EFFECTS: tuple[str, ...] = tuple(
    n for n in EFFECT_ORDER if EFFECT_TYPES[n].stage is Stage.NOISE
)
PARAM_NAMES: dict[str, tuple[str, ...]] = {
    name: tuple(k for k in cls.model_fields if k != "name") for name, cls in EFFECT_TYPES.items()
}

if TYPE_CHECKING:
    Effect = PlantEffect
else:
    Effect = Annotated[Union[tuple(EFFECT_TYPES.values())], Field(discriminator="name")]  # noqa: UP007


def make_effect(name: str, **params: float) -> PlantEffect:
    """Build a typed effect from its table name and parameters (validates them)."""
    try:
        cls = EFFECT_TYPES[name]
    except KeyError as exc:
        raise ValueError(f"unknown effect {name!r}; known: {sorted(EFFECT_TYPES)}") from exc
    return cls(**params)


def order_key(effect: PlantEffect) -> tuple[int, int]:
    """An effect's place in the composition order."""
    return _order_key(type(effect))


def sort_effects(effects: Sequence[PlantEffect]) -> list[PlantEffect]:
    """Effects in composition order, one of each name."""
    names = [e.name for e in effects]
    if len(set(names)) != len(names):
        raise ValueError(f"each effect may appear once, got {names}")
    return sorted(effects, key=order_key)


def at_stage(effects: Sequence[PlantEffect], stage: Stage) -> list[PlantEffect]:
    """The effects acting at `stage`, in composition order."""
    return sorted((e for e in effects if type(e).stage is stage), key=order_key)


def in_slot(effects: Sequence[PlantEffect], stage: Stage) -> Any:
    """The effect in a single-slot stage, or None (typed `Any`: the caller knows its class)."""
    found = at_stage(effects, stage)
    return found[0] if found else None
