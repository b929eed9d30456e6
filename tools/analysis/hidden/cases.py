"""The hidden-effect set: logs from `generator` with what a right analysis must report.

A library case is right when the effect set found is exactly the truth, every parameter is
within its tolerance (`TOLERANCE`) and nothing is left unexplained. A case of physics outside
the library is right when the log is reported unexplained and every effect found is one of
the kind's honest approximations (never a noise effect soaking up a wrong mean).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tools.analysis.hidden.generator import OUTSIDE, ROTATION, Motion, Params, generate

#: tolerance per parameter: ("rel", fraction of the truth) or ("abs", value)
TOLERANCE: dict[str, tuple[str, float]] = {
    "gap_mm": ("rel", 0.20),
    "loss_mm": ("rel", 0.25),
    "ratio": ("rel", 0.20),
    "ratio_per_m": ("rel", 0.20),
    "knee_mm": ("abs", 0.7),
    "knee_mm_s": ("abs", 3.5),
    "slope": ("rel", 0.30),
    "slope_s": ("rel", 0.30),
    "amplitude_mm": ("rel", 0.25),
    "period_mm": ("rel", 0.10),
    "phi": ("abs", 0.15),
    "phase_rad": ("abs", 0.3),
    "entry_mm": ("abs", 6.0),
    "loss_mm_per_mm": ("rel", 0.25),
    "fraction": ("rel", 0.20),
    "step_ratio": ("rel", 0.30),
    "speed_s": ("rel", 0.30),
    "step_mm": ("rel", 0.20),
    "phase_mm": ("abs", 0.3),  # radians of the grid's pitch
}
MEAN_STEP_MM, MEAN_SPEED_MM_S = 4.25, 26.0  # of the default motion (a zero truth's yardstick)
#: the absolute tolerances of lengths and speeds on the rotation, in degrees: its steps and
#: speeds are 6× the translation's (the master's 1 mm is 6° of twist)
AXIS_TOLERANCE_SCALE = {"translation": 1.0, "rotation": 6.0}
SCALED_TOLERANCES = ("knee_mm", "knee_mm_s", "entry_mm")


@dataclass(frozen=True)
class Case:
    name: str
    effects: dict[str, Params]
    sigma_mm: float
    n_runs: int = 20
    steps: int = 60
    seed: int = 0
    consecutive: bool = False
    motion: Motion = field(default_factory=Motion)
    df: float | None = None
    outside: str | None = None
    labels: str = "r{:02d}"
    axis: str = "translation"  # rotation: every value in degrees, rows of that axis

    def columns(self) -> dict[str, np.ndarray]:
        return generate(
            self.effects,
            self.sigma_mm,
            self.n_runs,
            self.steps,
            self.seed,
            consecutive=self.consecutive,
            mo=self.motion,
            df=self.df,
            outside=self.outside,
            labels=self.labels,
            axis=None if self.axis == "translation" else self.axis,
        )


def param_error(
    name: str, key: str, truth: float, found: float, case: Case, params: Params
) -> float:
    """Error of one parameter in units of its tolerance (≤ 1 passes)."""
    kind, tol = TOLERANCE[key]
    if key in SCALED_TOLERANCES:
        tol *= AXIS_TOLERANCE_SCALE[case.axis]
    if key == "phase_rad":
        return abs((found - truth + math.pi) % (2 * math.pi) - math.pi) / tol
    if key == "phase_mm":
        q = params["step_mm"]
        return abs((found - truth + 0.5 * q) % q - 0.5 * q) * 2 * math.pi / q / tol
    if truth == 0.0:  # a part of an effect that is absent: judged against what it would do
        yard = {
            "step_ratio": case.sigma_mm / MEAN_STEP_MM,
            "speed_s": case.sigma_mm / MEAN_SPEED_MM_S,
        }
        return abs(found) / (tol * yard.get(key, 1.0))
    if kind == "rel":
        return abs(found - truth) / (tol * abs(truth))
    return abs(found - truth) / tol


@dataclass
class Verdict:
    case: str
    right: bool
    found: list[str]
    unexplained: bool
    why: str


def judge(case: Case, effects: dict[str, Params], unexplained: bool) -> Verdict:
    found = sorted(effects)
    if case.outside is not None:
        honest = OUTSIDE[case.outside][1] | set(case.effects)
        wrong = [n for n in found if n not in honest]
        ok = unexplained and not wrong
        why = "" if ok else ("not flagged unexplained" if not unexplained else "")
        if wrong:
            why += ("; " if why else "") + f"not honest: {','.join(wrong)}"
        return Verdict(case.name, ok, found, unexplained, why)
    truth = sorted(case.effects)
    if found != truth:
        return Verdict(case.name, False, found, unexplained, f"found {found}, truth {truth}")
    bad = []
    for n, ps in case.effects.items():
        for k, v in ps.items():
            err = param_error(n, k, v, effects[n][k], case, effects[n])
            if err > 1.0:
                bad.append(f"{n}.{k} {effects[n][k]:.4g} (truth {v:.4g})")
    if bad:
        return Verdict(case.name, False, found, unexplained, "; ".join(bad))
    if unexplained:
        return Verdict(case.name, False, found, unexplained, "right effects, but unexplained")
    return Verdict(case.name, True, found, unexplained, "")


def _singles(sigma: float, seed: int, consecutive: bool, tag: str) -> list[Case]:
    """Each library effect alone near the noise floor (3–5 σ in a typical step)."""
    s = sigma
    eff: dict[str, Params] = {
        "scale": {"ratio": 1.0 * s / MEAN_STEP_MM},
        "drift": {"ratio_per_m": 0.2 * s / MEAN_STEP_MM},
        "stiction": {"loss_mm": 4.0 * s},
        "depth_friction": {"entry_mm": 30.0, "loss_mm_per_mm": 4.0 * s / 70.0},
        "step_saturation": {"knee_mm": 4.0, "slope": 5.0 * s / 4.0},
        "velocity_lag": {"knee_mm_s": 20.0, "slope_s": 4.0 * s / 30.0},
        "quantisation": {"step_mm": 3.5 * s, "phase_mm": 0.4 * 3.5 * s},
        "backlash": {"gap_mm": 4.0 * s},
        "periodic": {"amplitude_mm": 2.5 * s, "period_mm": 9.0, "phase_rad": 1.2},
        "carry_over": {"fraction": 1.5 * s / 0.75},
        "ar1": {"phi": 0.3},
        "spread": {"step_ratio": 1.5 * s / MEAN_STEP_MM, "speed_s": 0.0},
    }
    return [
        Case(f"{tag}-{n}", {n: p}, s, seed=seed + i, consecutive=consecutive)
        for i, (n, p) in enumerate(eff.items())
    ]


def library_cases() -> list[Case]:
    out = _singles(0.03, 100, False, "floor")
    out += _singles(0.02, 200, True, "floor-consecutive")
    deep = Motion(stroke_mm=(35.0, 165.0))
    out += [
        # at the edges of the physical range
        Case("backlash-0.08-5x900", {"backlash": {"gap_mm": 0.08}}, 0.03, 5, 900, seed=301),
        Case("backlash-0.03", {"backlash": {"gap_mm": 0.03}}, 0.008, seed=302),
        Case(
            "backlash-0.03+periodic-0.012",
            {
                "backlash": {"gap_mm": 0.03},
                "periodic": {"amplitude_mm": 0.012, "period_mm": 6.0, "phase_rad": 2.0},
            },
            0.005,
            seed=303,
        ),
        Case(
            "depth-entry-0-before-data",
            {"depth_friction": {"entry_mm": 0.0, "loss_mm_per_mm": 0.0015}},
            0.03,
            seed=304,
            motion=deep,
        ),
        Case(
            "depth-entry-25-before-data",
            {"depth_friction": {"entry_mm": 25.0, "loss_mm_per_mm": 0.002}},
            0.03,
            seed=305,
            motion=deep,
        ),
        Case(
            "grid-0.025-2.5sigma",
            {"quantisation": {"step_mm": 0.025, "phase_mm": 0.01}},
            0.01,
            seed=306,
        ),
        Case(
            "grid-0.05+lead-1.2%",
            {"quantisation": {"step_mm": 0.05, "phase_mm": 0.02}, "scale": {"ratio": -0.012}},
            0.015,
            seed=307,
        ),
        Case(
            "grid-0.08-consecutive",
            {"quantisation": {"step_mm": 0.08, "phase_mm": 0.05}},
            0.02,
            12,
            100,
            seed=308,
            consecutive=True,
        ),
        Case("stiction-large", {"stiction": {"loss_mm": 0.6}}, 0.05, seed=309),
        Case("carry-0.03", {"carry_over": {"fraction": 0.03}}, 0.01, seed=310),
        # combinations of three, old and new
        Case(
            "stiction+velocity_lag+ar1",
            {
                "stiction": {"loss_mm": 0.15},
                "velocity_lag": {"knee_mm_s": 22.0, "slope_s": 0.01},
                "ar1": {"phi": 0.4},
            },
            0.03,
            seed=401,
        ),
        Case(
            "depth+backlash+periodic",
            {
                "depth_friction": {"entry_mm": 40.0, "loss_mm_per_mm": 0.002},
                "backlash": {"gap_mm": 0.2},
                "periodic": {"amplitude_mm": 0.1, "period_mm": 12.0, "phase_rad": 0.5},
            },
            0.03,
            seed=402,
        ),
        Case(
            "scale+carry+spread",
            {
                "scale": {"ratio": 0.03},
                "carry_over": {"fraction": 0.15},
                "spread": {"step_ratio": 0.01, "speed_s": 0.0},
            },
            0.03,
            seed=403,
        ),
        Case(
            "grid+stiction+periodic",
            {
                "quantisation": {"step_mm": 0.2, "phase_mm": 0.07},
                "stiction": {"loss_mm": 0.1},
                "periodic": {"amplitude_mm": 0.08, "period_mm": 8.0, "phase_rad": 3.0},
            },
            0.03,
            seed=404,
        ),
        Case(
            "drift+grid+backlash",
            {
                "drift": {"ratio_per_m": 0.008},
                "quantisation": {"step_mm": 0.25, "phase_mm": 0.1},
                "backlash": {"gap_mm": 0.25},
            },
            0.04,
            seed=405,
        ),
        Case(
            "saturation+backlash+ar1",
            {
                "step_saturation": {"knee_mm": 3.5, "slope": 0.2},
                "backlash": {"gap_mm": 0.3},
                "ar1": {"phi": 0.5},
            },
            0.04,
            seed=406,
        ),
        Case(
            "scale+stiction+velocity_lag",
            {
                "scale": {"ratio": -0.02},
                "stiction": {"loss_mm": 0.1},
                "velocity_lag": {"knee_mm_s": 18.0, "slope_s": 0.008},
            },
            0.03,
            seed=407,
        ),
        Case(
            "drift+depth+spread",
            {
                "drift": {"ratio_per_m": -0.006},
                "depth_friction": {"entry_mm": 30.0, "loss_mm_per_mm": 0.002},
                "spread": {"step_ratio": 0.0, "speed_s": 0.0015},
            },
            0.03,
            seed=408,
        ),
        Case(
            "backlash+carry+periodic-consecutive",
            {
                "backlash": {"gap_mm": 0.15},
                "carry_over": {"fraction": 0.1},
                "periodic": {"amplitude_mm": 0.06, "period_mm": 7.0, "phase_rad": 4.0},
            },
            0.02,
            12,
            100,
            seed=409,
            consecutive=True,
        ),
        Case(
            "saturation+velocity_lag+scale",
            {
                "step_saturation": {"knee_mm": 4.5, "slope": 0.15},
                "velocity_lag": {"knee_mm_s": 25.0, "slope_s": 0.01},
                "scale": {"ratio": 0.02},
            },
            0.04,
            seed=410,
        ),
        # short logs: few runs, blocks within runs
        Case(
            "short-1x200-saturation",
            {"step_saturation": {"knee_mm": 3.5, "slope": 0.25}},
            0.03,
            1,
            200,
            seed=501,
        ),
        Case("short-2x150-backlash", {"backlash": {"gap_mm": 0.25}}, 0.03, 2, 150, seed=502),
        Case("short-3x120-stiction", {"stiction": {"loss_mm": 0.15}}, 0.03, 3, 120, seed=503),
        Case("short-6x30-scale", {"scale": {"ratio": 0.04}}, 0.03, 6, 30, seed=504),
        Case("short-8x25-backlash", {"backlash": {"gap_mm": 0.3}}, 0.03, 8, 25, seed=505),
        Case(
            "short-2x200-lag-consecutive",
            {"velocity_lag": {"knee_mm_s": 20.0, "slope_s": 0.015}},
            0.03,
            2,
            200,
            seed=506,
            consecutive=True,
        ),
        Case(
            "labels-trial",
            {"stiction": {"loss_mm": 0.2}},
            0.03,
            seed=507,
            labels="trial-{:d}",
        ),
    ]
    return out


def rotation_cases() -> list[Case]:
    """A belt drive's physics in degrees (docs/analysis.md, the rotation axis): play 0.5–3°,
    a pulley ratio error of ±3 %, a cyclic error per 360° pulley revolution, compliance (a
    loss growing with speed above a knee), alone and together, on rotation rows."""

    def rot(name: str, effects: dict[str, Params], sigma: float, seed: int, **kw: Any) -> Case:
        return Case(
            f"rotation-{name}", effects, sigma, seed=seed, motion=ROTATION, axis="rotation", **kw
        )

    belt = {
        "scale": {"ratio": 0.02},
        "velocity_lag": {"knee_mm_s": 90.0, "slope_s": 0.004},
        "backlash": {"gap_mm": 3.0},
        "periodic": {"amplitude_mm": 0.5, "period_mm": 360.0, "phase_rad": 1.0},
    }
    return [
        rot("play-0.5", {"backlash": {"gap_mm": 0.5}}, 0.05, 701),
        rot("ratio-3%", {"scale": {"ratio": -0.03}}, 0.05, 702),
        rot(
            "cyclic-0.3-per-360",
            {"periodic": {"amplitude_mm": 0.3, "period_mm": 360.0, "phase_rad": 2.0}},
            0.05,
            703,
        ),
        rot("compliance", {"velocity_lag": {"knee_mm_s": 60.0, "slope_s": 0.006}}, 0.05, 704),
        rot("belt", belt, 0.03, 705),
        rot(
            "belt-consecutive",
            {
                "scale": {"ratio": -0.01},
                "backlash": {"gap_mm": 1.5},
                "periodic": {"amplitude_mm": 0.2, "period_mm": 360.0, "phase_rad": 4.0},
            },
            0.03,
            706,
            n_runs=12,
            steps=100,
            consecutive=True,
        ),
    ]


def outside_cases() -> list[Case]:
    return [
        Case(f"outside-{k}", {}, 0.01 if k != "missed_steps" else 0.02, seed=600 + i, outside=k)
        for i, k in enumerate(OUTSIDE)
    ]


def all_cases() -> list[Case]:
    return library_cases() + rotation_cases() + outside_cases()


#: cases the analysis once got wrong (true effects rejected by their own bounds, a search
#: ended by one rejection, noise effects soaking up a wrong mean, a deterministic sawtooth
#: unflagged): the fast subset the tests run
FAST = (
    "backlash-0.08-5x900",
    "depth-entry-25-before-data",
    "stiction+velocity_lag+ar1",
    "outside-direction_lead",
    "outside-truncate_grid",
)
