"""Each physical effect is one class: the tables, the composition order and the analysis's
candidate list derive from the classes, every class's fit hints are consistent with its
parameters, and adding an effect takes one class (the worked example of docs/analysis.md)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import pytest

from firmware_shims.world.plant import (
    EFFECT_ORDER,
    EFFECT_TYPES,
    LIBRARY_NAMES,
    NOISE_EFFECTS,
    PARAM_NAMES,
    PlantEffect,
    PlantSpec,
    Stage,
    deterministic_response,
    make_effect,
    noise_scale,
)
from firmware_shims.world.plant.effects import PER_STEP, PhysicalEffect
from firmware_shims.world.plant.generate import generate_steplog
from firmware_shims.world.reality import KINDS, RANDOM_KINDS, WORLD_TYPES
from tools.analysis.data import StepData
from tools.analysis.fit import CANDIDATES
from tools.analysis.model import DataRanges, Model, start_grid

pytestmark = pytest.mark.timeout(120)
ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs" / "analysis.md"


def test_the_tables_derive_from_the_classes() -> None:
    key = {n: (int(c.stage), c.rank) for n, c in EFFECT_TYPES.items()}
    assert list(EFFECT_ORDER) == sorted(EFFECT_TYPES, key=key.__getitem__)
    assert tuple(n for n in EFFECT_ORDER if EFFECT_TYPES[n].stage is Stage.STEP) == PER_STEP
    assert tuple(n for n in EFFECT_ORDER if EFFECT_TYPES[n].stage is Stage.NOISE) == NOISE_EFFECTS
    assert CANDIDATES == LIBRARY_NAMES == tuple(EFFECT_TYPES)
    for name, cls in EFFECT_TYPES.items():
        assert cls.model_fields["name"].default == name
        assert PARAM_NAMES[name] == tuple(k for k in cls.model_fields if k != "name")


def test_the_composition_order_is_the_documented_one() -> None:
    """docs/analysis.md's composition paragraph names the effects in `EFFECT_ORDER`, and its
    table holds every library effect."""
    text = DOCS.read_text(encoding="utf-8")
    para = text[text.index("Composition: ") : text.index("The noise η has")]
    assert tuple(re.findall(r"`([a-z_0-9]+)`", para)) == EFFECT_ORDER[: -len(NOISE_EFFECTS)]
    table = set(re.findall(r"^\| `([a-z_0-9]+)` \|", text, flags=re.M))
    assert table == set(EFFECT_TYPES)


@pytest.fixture(scope="module")
def data() -> StepData:
    spec = PlantSpec(sigma_mm=0.03, effects=[make_effect("stiction", loss_mm=0.1)])
    return StepData.from_columns(generate_steplog(spec, 12, 25, seed=4))


@pytest.mark.parametrize("name", list(EFFECT_TYPES))
def test_each_class_fit_hints_fit_its_parameters(name: str, data: StepData) -> None:
    cls = EFFECT_TYPES[name]
    ranges = DataRanges.of(data)
    params = PARAM_NAMES[name]
    search = cls.search(ranges)
    assert tuple(search) == params
    assert all(lo < hi and typical > 0 for lo, hi, typical in search.values())
    assert {*cls.natural_zero, *cls.circular, *cls.piecewise} <= set(params)
    assert {ph for _, ph in cls.sign_folds} <= cls.circular
    assert {sg for sg, _ in cls.sign_folds} <= set(params) - cls.circular
    neutral = cls.neutral(ranges)
    assert tuple(neutral) == params
    make_effect(name, **neutral)  # physically valid
    assert all(cls.cycle(p, neutral) > 0 for p in cls.circular)
    for p, v in neutral.items():
        lo, hi, _ = search[p]
        assert p in cls.circular or lo <= v <= hi, (p, v, lo, hi)
        if p in cls.natural_zero:  # a strength at its lower bound: the effect is absent
            assert v == lo
    starts = start_grid(name, data, ranges, data.d_mm - data.u_mm)
    assert starts[-1] == neutral and len(starts) >= 2
    assert all(tuple(s) == params and np.all(np.isfinite(list(s.values()))) for s in starts)


@pytest.mark.parametrize("name", [n for n in EFFECT_TYPES if n not in NOISE_EFFECTS])
def test_each_neutral_effect_does_nothing(name: str, data: StepData) -> None:
    """At its neutral parameters an effect leaves the response as it is (a grid at the drive's
    own step: within half a step of each end)."""
    cls = EFFECT_TYPES[name]
    eff = cls.fast(cls.neutral(DataRanges.of(data)))
    det = deterministic_response(data.u_mm, data.v_mm_s, data.start_mm, [eff], data.layout)
    if cls.piecewise:
        assert np.max(np.abs(det - data.u_mm)) <= eff.step_mm + 1e-12
    else:
        np.testing.assert_allclose(det, data.u_mm, atol=1e-12)


def test_neutral_noise_effects_leave_the_noise_alone() -> None:
    spec = PlantSpec(sigma_mm=0.02, effects=[make_effect("spread", step_ratio=0.0, speed_s=0.0)])
    assert noise_scale(spec, np.array([3.0]), np.array([20.0]))[0] == 0.02
    assert PlantSpec(effects=[make_effect("ar1", phi=0.0)]).phi == 0.0


def test_single_stage_slots_hold_one_effect_each() -> None:
    for st in (Stage.GRID, Stage.PLAY, Stage.MAP, Stage.CARRY):
        assert sum(c.stage is st for c in EFFECT_TYPES.values()) == 1


def test_a_library_effect_is_defined_in_the_library_alone() -> None:
    """Defining one elsewhere would leave it out of the plant file's union: a clear error."""
    with pytest.raises(TypeError, match="define it in"):

        class Elsewhere(PlantEffect):  # pragma: no cover - the definition raises
            name: Literal["elsewhere"] = "elsewhere"
            stage: ClassVar[Stage] = Stage.STEP
            rank: ClassVar[int] = 99


def test_the_world_effects_have_the_shape_but_no_fit_hints() -> None:
    assert (
        tuple(sorted(WORLD_TYPES, key=lambda k: (WORLD_TYPES[k].stage, WORLD_TYPES[k].rank)))
        == KINDS
    )
    assert RANDOM_KINDS == ("missed_steps",)
    for cls in WORLD_TYPES.values():
        assert issubclass(cls, PhysicalEffect) and not issubclass(cls, PlantEffect)
        assert not hasattr(cls, "search") and not hasattr(cls, "starts")
    assert not set(KINDS) & set(EFFECT_TYPES)


def test_a_model_packs_each_effect_from_its_class(data: StepData) -> None:
    ranges = DataRanges.of(data)
    model = Model.of(list(EFFECT_TYPES), ranges)
    assert model.names == EFFECT_ORDER
    assert [(p.effect, p.name) for p in model.defs[:-2]] == [
        (n, p) for n in EFFECT_ORDER for p in PARAM_NAMES[n]
    ]
    piece = [(p.effect, p.name) for p, h in zip(model.defs, model.piecewise, strict=True) if h]
    assert piece == [("quantisation", "step_mm"), ("quantisation", "phase_mm")]


EXAMPLE_PROBE = r"""
import json, pathlib, re, sys, importlib.util
import numpy as np
root = pathlib.Path(sys.argv[1])
docs = (root / "docs" / "analysis.md").read_text(encoding="utf-8")
section = docs[docs.index("## Adding an effect"):]
example = re.search(r"```python\n(.*?)```", section, flags=re.S).group(1)
src = (root / "firmware_shims/world/plant/effects.py").read_text(encoding="utf-8")
marker = "\n_SEALED = True\n"
assert marker in src
src = src.replace(marker, "\n\n" + example + marker)
name = "firmware_shims.world.plant.effects"
mod = importlib.util.module_from_spec(importlib.util.spec_from_loader(name, loader=None))
sys.modules[name] = mod
exec(compile(src, "effects.py", "exec"), mod.__dict__)
from firmware_shims.world.plant import EFFECT_ORDER, PlantSpec, RunLayout, make_effect
from firmware_shims.world.plant import deterministic_response
from firmware_shims.world.plant.generate import generate_steplog
from tools.analysis.data import StepData
from tools.analysis.fit import CANDIDATES, fit_new
from tools.analysis.model import DataRanges, Model
spec = PlantSpec(sigma_mm=0.01, effects=[make_effect("speed_scale", ratio_s=-0.002)])
data = StepData.from_columns(generate_steplog(spec, 20, 30, seed=3))
sim = spec.simulator(0, noise=False)
sim.reset(float(data.start_mm[0]))
n = int(data.layout.length[0])
stepped = [sim.step(float(u), float(v)) for u, v in zip(data.u_mm[:n], data.v_mm_s[:n])]
det = deterministic_response(data.u_mm, data.v_mm_s, data.start_mm, spec.effects, data.layout)
ranges = DataRanges.of(data)
fit = fit_new(Model.of(("speed_scale",), ranges), data, None, "speed_scale")
print(json.dumps({
    "order": list(EFFECT_ORDER),
    "candidates": list(CANDIDATES),
    "sim_vs_vector": float(np.max(np.abs(np.array(stepped) - det[:n]))),
    "formula": float(np.max(np.abs(det - (1 - 0.002 * np.abs(data.v_mm_s)) * data.u_mm))),
    "fitted": fit.model.split(fit.x)["speed_scale"]["ratio_s"],
}))
"""


def test_adding_an_effect_is_one_class() -> None:
    """The worked example of docs/analysis.md, added to the library's module as the one
    change: it composes where its class says, the simulators run it, and the analysis
    fits it from its hints."""
    out = subprocess.run(
        [sys.executable, "-c", EXAMPLE_PROBE, str(ROOT)],
        capture_output=True,
        text=True,
        timeout=100,
        cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["order"].index("speed_scale") == got["order"].index("velocity_lag") + 1
    assert got["candidates"][-1] == "speed_scale"
    assert got["sim_vs_vector"] < 1e-12 and got["formula"] < 1e-12
    assert got["fitted"] == pytest.approx(-0.002, abs=2e-4)
