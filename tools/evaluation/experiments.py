"""The paper's experiments, the compensators under test, and their figures (section 5).

in_silico_s1.0  150 mm in 5 mm steps, paper Eq. 5 plant with σ = 1.0 mm (Figure 13a, GRU)
in_silico_s1.5  the same with σ = 1.5 mm (Figure 13b, LSTM)
in_rcs          120 mm in varying 3–5 mm steps on the reference robot (Figure 16, GRU)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from firmware_shims.world.plant import PlantSpec, baseline_plant, default_plant
from firmware_shims.world.profiles import VaryingProfile
from protocol.messages import StepMode
from tools.inprocess import Stroke, uniform_stroke

IN_SILICO_V_MM_S = 10.0
IN_RCS_V_MM_S = (5.0, 16.0)  # the operator's speed per run (the paper: ≤ 16 mm/s keeps it small)

#: Table 3: maximum tracking error of published controllers (mm)
TABLE3 = [
    ("MLP-PID (Ma et al.)", "simulation/in-RCS", 1.50),
    ("RL-PID (Omisore et al.)", "simulation", 0.003),
    ("ADRC (Zhou et al.)", "RCS", 0.87),
    ("FSMC (Wang et al.)", "simulation", 0.65),
    ("LSTM/GRU (the paper)", "simulation/in-RCS", 0.04),
]


@dataclass(frozen=True)
class Experiment:
    name: str
    title: str
    plant: PlantSpec
    plant_label: str
    paper: dict = field(default_factory=dict)  # the paper's figures for it
    figure: str = ""

    def strokes(self, runs_n: int, seed: int) -> list[Stroke]:
        if self.name.startswith("in_silico"):
            return [uniform_stroke(0.0, 150.0, 5.0, IN_SILICO_V_MM_S) for _ in range(runs_n)]
        rng = np.random.default_rng(seed)
        out = []
        for i in range(runs_n):
            steps = VaryingProfile(120.0, (3.0, 5.0), seed=seed + i).increments_mm
            v = float(rng.uniform(*IN_RCS_V_MM_S))
            out.append(Stroke(15.0, steps, [v] * len(steps), StepMode.VARYING))
        return out


def experiments(reference: PlantSpec | None = None) -> list[Experiment]:
    return [
        Experiment(
            "in_silico_s1.0",
            "in silico: 150 mm in 5 mm steps, σ = 1.0 mm",
            baseline_plant(1.0),
            "paper Eq. 5, σ 1.0 mm",
            {
                "model": "GRU",
                "final_error_min_mm": 0.001,
                "final_error_max_mm": 0.1,
                "original_error_max_mm": 2.0,
            },
            "Figure 13a",
        ),
        Experiment(
            "in_silico_s1.5",
            "in silico: 150 mm in 5 mm steps, σ = 1.5 mm",
            baseline_plant(1.5),
            "paper Eq. 5, σ 1.5 mm",
            {"model": "LSTM", "final_error_mm": 1.25},
            "Figure 13b",
        ),
        Experiment(
            "in_rcs",
            "in RCS: 120 mm in varying 3–5 mm steps, reference robot",
            reference or default_plant(),
            "reference robot (default_plant())",
            {"model": "GRU", "final_error_min_mm": 0.014, "final_error_max_mm": 0.04},
            "Figure 16",
        ),
    ]


@dataclass(frozen=True)
class CompSpec:
    """A compensator under test: `model` names a learned variant (gru, gru-paper, lstm) for
    paper/inverse; kind "model" with the experiment's true plant is the oracle."""

    name: str
    kind: str
    feedback: bool
    model: str | None = None

    @property
    def oracle_name(self) -> str:
        return "oracle+fb" if self.feedback else "oracle"


def compensators(variants: list[str]) -> list[CompSpec]:
    out = []
    for fb in (False, True):
        sfx = "+fb" if fb else ""
        out.append(CompSpec(f"none{sfx}", "none", fb))
        for v in variants:
            out.append(CompSpec(f"paper-{v}{sfx}", "paper", fb, v))
            out.append(CompSpec(f"inverse-{v}{sfx}", "inverse", fb, v))
        out.append(CompSpec(f"oracle{sfx}", "model", fb))
    return out
