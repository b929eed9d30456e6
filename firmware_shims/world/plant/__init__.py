"""The slave's plant model: how far the carriage really moves for a commanded step.

One library, used by the simulated drives (loopback mode) and by the analysis (`rcs analyze`).
Per step: `u` displacement sent to the drive (mm, signed), `v` master velocity (mm/s, signed),
`X` commanded cumulative position. The slave moves `d = det(u, v, X) + e`. The baseline is the
paper's in-silico model (Equation 5): `det = u`, `e ~ N(0, sigma^2)`.

`PlantSpec` is the plant *file* (JSON); `PlantSimulator` is the stateful per-run simulator the
drives use; `deterministic_response` (vector.py) is the same physics for whole logs at once;
`generate_steplog` (generate.py) writes synthetic step logs for tests and benchmarks. Effects
compose in `EFFECT_ORDER` (each effect's class, effects.py, says where it acts): the drive's
step grid (quantisation) on the commanded position, then scale, drift, stiction,
depth_friction, step_saturation, velocity_lag on the resulting step, then backlash on the
cumulative position, then periodic, then carry-over into the next step; ar1 and spread shape
the error.
Noise: `sigma_mm` is the scale of the innovation η (its standard deviation when Gaussian);
`noise_df` set makes η Student-t with that many degrees of freedom (heavy tails); `spread`
makes the scale grow with step size and speed.

Axes: the file's top level is the translation axis (mm); its `rotation` section, when present,
is the rotation axis's plant in the same shape, in degrees (`sigma_deg`, `gap_deg`, ...: the
library's parameters in that axis's machine unit, effects.py), within the rotation's own
bounds (`AXIS_BOUNDS`). Without it the rotation is ideal. `PlantSpec.axis(name)` is one axis's
plant; every simulator and the analysis run on it unchanged (they are unit-generic).
"""

from __future__ import annotations

import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar, overload

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_serializer,
    field_validator,
)

from firmware_shims.world.plant.effects import (
    AR1,
    AXIS_UNITS,
    EFFECT_ORDER,
    EFFECT_TYPES,
    LIBRARY_NAMES,
    NOISE_EFFECTS,
    PARAM_NAMES,
    Backlash,
    CarryOver,
    DepthFriction,
    Drift,
    Effect,
    Periodic,
    PlantEffect,
    Quantisation,
    Scale,
    Spread,
    Stage,
    StepInputs,
    StepSaturation,
    Stiction,
    VelocityLag,
    at_stage,
    check_axis_bounds,
    in_slot,
    library_name,
    make_effect,
    sort_effects,
    unit_name,
)
from firmware_shims.world.plant.vector import (
    Chains,
    RunLayout,
    deterministic_response,
    deterministic_responses,
    step_effects,
)

E = TypeVar("E", bound=PlantEffect)

__all__ = [
    "AR1",
    "AXIS_UNITS",
    "EFFECT_ORDER",
    "EFFECT_TYPES",
    "LIBRARY_NAMES",
    "NOISE_EFFECTS",
    "PARAM_NAMES",
    "Backlash",
    "CarryOver",
    "Chains",
    "DepthFriction",
    "Drift",
    "Effect",
    "Periodic",
    "PlantEffect",
    "PlantSimulator",
    "PlantSpec",
    "Quantisation",
    "RunLayout",
    "Scale",
    "Spread",
    "Stage",
    "StepSaturation",
    "Stiction",
    "VelocityLag",
    "baseline_plant",
    "belt_rotation_path",
    "default_plant",
    "deterministic_response",
    "deterministic_responses",
    "load_plant",
    "make_effect",
    "noise_scale",
    "reference_robot_path",
    "sample_innovations",
    "simulate_runs",
    "unit_name",
]


class PlantSpec(BaseModel):
    """A plant file. `effects` is empty for the paper's baseline."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    version: int = 1
    sigma_mm: float = Field(default=0.0, ge=0.0, le=10.0)
    noise_df: float | None = Field(default=None, gt=1.0, le=1000.0)
    effects: list[Effect] = Field(default_factory=list)
    #: physics beyond the library, for simulated robots only: read by
    #: firmware_shims.world.reality alone (the analysis never sees it)
    world: list[dict[str, Any]] = Field(default_factory=list)
    description: str = ""
    provenance: dict[str, Any] = Field(default_factory=dict)
    #: the rotation axis's plant (degrees; the file spells its names in degrees); None: ideal,
    #: and left out of the file (a translation-only plant's file and content id are unchanged)
    rotation: PlantSpec | None = Field(default=None, exclude_if=lambda v: v is None)

    @field_validator("effects")
    @classmethod
    def _ordered(cls, v: list) -> list:
        return sort_effects(list(v))

    @field_validator("world")
    @classmethod
    def _world(cls, v: list) -> list:
        if v:
            from firmware_shims.world.reality import parse

            parse(v)
        return v

    @field_validator("rotation", mode="before")
    @classmethod
    def _rotation_names(cls, v: Any) -> Any:
        return _renamed(v, "deg", library_name) if isinstance(v, dict) else v

    @field_validator("rotation")
    @classmethod
    def _rotation(cls, v: PlantSpec | None) -> PlantSpec | None:
        if v is not None:
            if v.rotation is not None:
                raise ValueError("the rotation section has no rotation section of its own")
            from firmware_shims.world.reality import parse

            check_axis_bounds([*v.effects, *parse(v.world)], "rotation")
        return v

    @field_serializer("rotation")
    def _rotation_out(self, v: PlantSpec | None) -> dict[str, Any] | None:
        return None if v is None else _renamed(v.model_dump(mode="json"), "deg", unit_name)

    def axis(self, name: str) -> PlantSpec:
        """One axis's plant in its machine unit: "translation" (this file without its rotation
        section) or "rotation" (that section; ideal when the file has none)."""
        if name not in AXIS_UNITS:
            raise ValueError(f"axis {name!r}: expected one of {sorted(AXIS_UNITS)}")
        if name == "translation":
            return self.model_copy(update={"rotation": None}) if self.rotation else self
        return self.rotation or PlantSpec(description="ideal rotation")

    def effect(self, name: str) -> Any | None:
        return next((e for e in self.effects if e.name == name), None)

    def effect_of(self, kind: type[E]) -> E | None:
        """The plant's effect of class `kind`, if it has one."""
        return next((e for e in self.effects if isinstance(e, kind)), None)

    @property
    def phi(self) -> float:
        ar = self.effect_of(AR1)
        return float(ar.phi) if ar is not None else 0.0

    def simulator(self, seed: int | None = None, *, noise: bool = True) -> PlantSimulator:
        """The stateful simulator the drives run (with the world-only physics, if any);
        `noise=False`: its deterministic physics alone (a predictor's copy)."""
        if self.world:
            from firmware_shims.world.reality import WorldSimulator

            return WorldSimulator(self, seed, noise=noise)  # type: ignore[return-value]
        return PlantSimulator(self, seed, noise=noise)

    def dump(self, path: str | os.PathLike[str]) -> None:
        Path(path).write_text(self.model_dump_json(indent=2) + "\n", encoding="utf-8")


def _renamed(section: dict[str, Any], unit: str, rename: Any) -> dict[str, Any]:
    """An axis section with its parameter names (its own and its effects') passed through
    `rename(name, unit)`; descriptions and provenance are left as they are."""
    free = ("version", "noise_df", "effects", "world", "description", "provenance", "rotation")

    def params(d: Any) -> Any:
        if not isinstance(d, dict):
            return d
        return {k if k in ("name", "kind") else rename(k, unit): x for k, x in d.items()}

    out = {k if k in free else rename(k, unit): x for k, x in section.items()}
    for key in ("effects", "world"):
        if isinstance(out.get(key), list):
            out[key] = [params(d) for d in out[key]]
    return out


def noise_scale(spec: PlantSpec, u_mm: Any, v_mm_s: Any) -> Any:
    """Scale of each step's innovation: `sigma_mm`, grown with |u| and |v| by `spread`."""
    sp = spec.effect_of(Spread)
    return spec.sigma_mm if sp is None else sp.scale_mm(spec.sigma_mm, u_mm, v_mm_s)


def sample_innovations(
    rng: np.random.Generator, spec: PlantSpec, size: Any, scale: Any = None
) -> np.ndarray:
    """η draws: Gaussian of std `scale` (default `sigma_mm`), or Student-t of that scale."""
    sc = spec.sigma_mm if scale is None else scale
    if spec.noise_df is None:
        return sc * rng.standard_normal(size)
    return sc * rng.standard_t(spec.noise_df, size)


class PlantSimulator:
    """Stateful per-run simulation: `reset(start)` at the start of a run, then `step(u, v)`.

    `position_mm` (actual) and `command_mm` (commanded cumulative X) are public: the simulated
    drive reads them and, when a move is interrupted, rewrites both. A change of `command_mm`
    made from outside shifts the internal backlash/periodic state by the same amount, so the
    plant stays consistent with the drive's idea of where it was told to go. Without a reset
    between runs every state (play, pending carry-over) carries into the next run, as on the
    robot; the session's travel (drift) is never reset."""

    def __init__(self, spec: PlantSpec, seed: int | None = None, *, noise: bool = True) -> None:
        self.spec = spec
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self._steps = at_stage(spec.effects, Stage.STEP)
        self._backlash: Backlash | None = in_slot(spec.effects, Stage.PLAY)
        self._periodic: Periodic | None = in_slot(spec.effects, Stage.MAP)
        self._grid: Quantisation | None = in_slot(spec.effects, Stage.GRID)
        carry: CarryOver | None = in_slot(spec.effects, Stage.CARRY)
        self._carry = carry if carry is not None and carry.fraction else None
        self._phi = spec.phi
        self.travel_mm = 0.0  # session travel Σ|u| (drift)
        self._inp: StepInputs | None = None  # the last one-candidate inputs (`_inputs`)
        self.reset(0.0)

    def reset(self, start_mm: float) -> None:
        """A new run from rest at `start_mm`: the play re-engages on the first move."""
        self.anchor(start_mm, start_mm)

    def anchor(self, command_mm: float, position_mm: float) -> None:
        """At rest, with the drive commanded to `command_mm` and the carriage at `position_mm`
        (a predictor joining a drive whose past it has not seen): the position-dependent state
        (the play's output, the cyclic error's argument) is taken from the carriage, which
        lags the command by every step's lost motion; the play engages on the first move, as
        after a reset."""
        self.position_mm = float(position_mm)
        self.command_mm = float(command_mm)
        self._seen_command = self.command_mm
        self._y = self.position_mm  # cumulative position after the per-step effects
        self._z: float | None = None  # backlash output, engaged on the first move
        self._e = 0.0  # last per-step error (ar1 state)
        self._pending = 0.0  # motion of the last step still to land (carry-over)

    def _inputs(self, v_mm_s: Any, x_mm: Any) -> StepInputs:
        """What the per-step effects read, kept while one candidate after another is predicted
        at the same speed, position and travel (an inversion's iterations: building the frozen
        dataclass anew cost ≈ 2.5 µs a prediction beside the GRU)."""
        key: tuple[Any, Any, Any] = (v_mm_s, x_mm, self.travel_mm)
        if not isinstance(v_mm_s, float):
            return StepInputs(*key)
        if self._inp is None or (self._inp.v_mm_s, self._inp.x_mm, self._inp.travel_mm) != key:
            self._inp = StepInputs(*key)
        return self._inp

    def _q(self, y: np.ndarray) -> np.ndarray:
        return y if self._grid is None else self._grid.grid_mm(y)

    def _s(self, x: np.ndarray) -> np.ndarray:
        return x if self._periodic is None else self._periodic.map_mm(x)

    def _absorb_rewrite(self) -> None:
        """A change of `command_mm` made from outside (an interrupted move) shifts the state."""
        if self.command_mm != self._seen_command:
            shift = self.command_mm - self._seen_command
            self._y += shift
            if self._z is not None:
                self._z += shift
            self._seen_command = self.command_mm

    def _trial(self, u: Any, v_mm_s: Any) -> tuple[Any, Any, Any | None]:
        """Motion of each candidate step from the present state before carry-over (nothing
        changes), with the per-step effects' output and the play's output after it. `u` and
        `v_mm_s` are float arrays, or floats for one step (the state broadcasts)."""
        x: Any = self.command_mm
        u_in = self._q(x + u) - self._q(x)
        du = step_effects(u_in, self._inputs(v_mm_s, x), self._steps)
        y0: Any = self._y
        bl = self._backlash
        z1: Any | None = None
        if bl is not None and bl.active:
            # engaged in this move's direction when not engaged yet
            z0: Any = bl.engaged_mm(y0, u) if self._z is None else self._z
            y1 = y0 + du
            z1 = bl.follow_mm(z0, y1)
            det = self._s(z1) - self._s(z0)
        else:
            y1 = y0 + du
            det = self._s(y1) - self._s(y0)
        return det, y1, z1

    @overload
    def preview(self, u_mm: float, v_mm_s: float) -> float: ...
    @overload
    def preview(self, u_mm: np.ndarray, v_mm_s: float) -> np.ndarray: ...
    def preview(self, u_mm: np.ndarray | float, v_mm_s: float) -> np.ndarray | float:
        """Noise-free displacement for each candidate step `u_mm` at speed |`v_mm_s`| (signed
        like each step), without taking it: what an inversion searches over. One candidate
        as a float is predicted on floats (an inversion's iterations: no array overhead)."""
        self._absorb_rewrite()
        one = isinstance(u_mm, float)
        u: Any = float(u_mm) if one else np.asarray(u_mm, dtype=float)
        v = math.copysign(abs(v_mm_s), u) if one else np.copysign(abs(v_mm_s), u)
        det = self._trial(u, v)[0]
        if self._carry is not None:
            det = self._carry.landed_mm(det, self._pending)
        if one:
            return float(det) if u != 0 else 0.0
        return np.where(u != 0, det, 0.0)

    def step(self, u_mm: float, v_mm_s: float) -> float:
        """Return the slave's actual displacement for a sent step `u_mm` at velocity `v_mm_s`."""
        self._absorb_rewrite()
        if not u_mm:
            self._e *= self._phi  # a zero step carries no innovation: the ar1 error decays
            return 0.0
        det_s, y1, z1 = self._trial(float(u_mm), float(v_mm_s))
        det = float(det_s)
        if self._carry is not None:
            det, self._pending = (
                self._carry.landed_mm(det, self._pending),
                self._carry.pending_mm(det),
            )
        self._y = float(y1)
        if z1 is not None:
            self._z = float(z1)
        scale = float(noise_scale(self.spec, u_mm, v_mm_s)) if self.noise else 0.0
        eta = float(sample_innovations(self.rng, self.spec, None, scale)) if scale else 0.0
        self._e = self._phi * self._e + eta
        d = det + self._e
        self.command_mm += u_mm
        self.travel_mm += abs(u_mm)
        self._seen_command = self.command_mm
        self.position_mm += d
        return d


def simulate_runs(
    spec: PlantSpec,
    u_mm: np.ndarray,
    v_mm_s: np.ndarray,
    start_mm: np.ndarray,
    layout: RunLayout,
    rng: np.random.Generator,
    carried: np.ndarray | None = None,
) -> np.ndarray:
    """Actual displacements `d` for whole runs (vectorised twin of `PlantSimulator`; a run
    with `carried[r]` continues run r−1 as the simulator does without a reset)."""
    from scipy.signal import lfilter

    det = deterministic_response(u_mm, v_mm_s, start_mm, spec.effects, layout, carried)
    moving = np.asarray(u_mm) != 0
    scale = noise_scale(spec, u_mm, v_mm_s)
    eta = np.where(moving, sample_innovations(rng, spec, det.size, scale), 0.0)
    phi = spec.phi
    if phi:
        # filter each run (zero steps carry η = 0, so the error decays over them, as in the
        # stateful simulator)
        lay = Chains.of(layout, carried).layout
        idx = lay.padded
        mask = np.arange(idx.shape[1])[None, :] < lay.length[:, None]
        ep = np.where(mask, eta[idx], 0.0)
        e = np.empty_like(eta)
        e[idx[mask]] = lfilter([1.0], [1.0, -phi], ep, axis=1)[mask]
        eta = np.where(moving, e, 0.0)
    return det + eta


def baseline_plant(sigma_mm: float) -> PlantSpec:
    return PlantSpec(sigma_mm=sigma_mm, description=f"paper Eq. 5, sigma {sigma_mm:.3g} mm")


def load_plant(path: str | os.PathLike[str]) -> PlantSpec:
    """A plant file, validated; any problem is one `ValueError` line naming the file."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"cannot read plant file {path}: {exc}") from exc
    try:
        return PlantSpec.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = [str(x) for x in first["loc"]]
        if loc and loc[0] == "rotation":  # named as the file spells them (in degrees)
            loc = [unit_name(x, "deg") for x in loc]
        raise ValueError(f"{path}: not a plant file: {'.'.join(loc)}: {first['msg']}") from None


def reference_robot_path() -> Path:
    return Path(str(resources.files(__name__).joinpath("reference_robot.json")))


def belt_rotation_path() -> Path:
    """The shipped example of a rotation section: the reference robot's translation beside a
    belt-and-pulley rotation (the default robot's rotation is ideal: docs/analysis.md)."""
    return Path(str(resources.files(__name__).joinpath("belt_rotation.json")))


def default_plant() -> PlantSpec:
    """The default robot of loopback mode: the reference robot calibrated by
    `rcs analyze --paper` (see docs/analysis.md)."""
    return load_plant(reference_robot_path())
