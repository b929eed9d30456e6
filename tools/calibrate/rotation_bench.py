"""`rcs bench calibrate --robots belt-play,...`: the rotation's robots — `rcs calibrate
--loopback --axis rotation` on made-up belts unlike the example belt, each with play, a ratio
error, a cyclic error per pulley revolution and compliance (a velocity lag), the translation
the reference robot's.

Target (issue, both axes): after calibration with ≤ 2,000 excitation steps, the rotation's
per-step max ≤ 1.2 × the oracle's (the true plant's rotation section inverted) on twins meeting
the same noise, and at the end of the stroke too or within one drive step (0.36°).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from tools.calibrate.axis import ROTATION_STEP_DEG

RATIO_TARGET = 1.2
SIGMA_DEG = 0.03


def _belt(
    play_deg: float, ratio: float, cyclic_deg: float, period_deg: float, knee: float, slope_s: float
) -> list[dict[str, Any]]:
    return [
        {"name": "scale", "ratio": ratio},
        {"name": "velocity_lag", "knee_deg_s": knee, "slope_s": slope_s},
        {"name": "backlash", "gap_deg": play_deg},
        {
            "name": "periodic",
            "amplitude_deg": cyclic_deg,
            "period_deg": period_deg,
            "phase_rad": 0.4,
        },
    ]


#: made-up belts: play 0.5–3°, ratio ±3 %, a cyclic error, compliance above a knee speed
ROTATION_ROBOTS: dict[str, dict[str, Any]] = {
    "belt-play": {
        "description": "a slack belt: 3° of play, ratio +1 %, 0.2° cyclic, compliance above "
        "120 °/s",
        "effects": _belt(3.0, 0.01, 0.2, 360.0, 120.0, 0.003),
    },
    "belt-ratio": {
        "description": "pulleys 3 % short, 0.5° of play, 0.4° cyclic per half turn, compliance "
        "above 60 °/s",
        "effects": _belt(0.5, -0.03, 0.4, 180.0, 60.0, 0.006),
    },
    "belt-cyclic": {
        "description": "an eccentric pulley: 0.8° cyclic per turn, 1° of play, ratio +3 %, "
        "compliance above 90 °/s",
        "effects": _belt(1.0, 0.03, 0.8, 360.0, 90.0, 0.004),
    },
    "belt-compliance": {
        "description": "a soft belt: losing 0.01° per °/s above 45 °/s, 2° of play, ratio "
        "−1.5 %, 0.3° cyclic per turn",
        "effects": _belt(2.0, -0.015, 0.3, 360.0, 45.0, 0.01),
    },
    "belt-introducer": {
        "description": "friction in the introducer: 0.4° of each twist lost while the catheter "
        "advances (a cross-axis effect, world-only), 1° of play, ratio −2 %, 0.3° cyclic",
        "effects": _belt(1.0, -0.02, 0.3, 360.0, 90.0, 0.004),
        "world": [{"kind": "cross_axis_loss", "loss_deg": 0.4}],
    },
}


def robot_plant(name: str) -> Any:
    """The reference robot's translation with the robot's rotation section."""
    from firmware_shims.world.plant import PlantSpec, reference_robot_path

    spec = ROTATION_ROBOTS[name]
    ref = PlantSpec.model_validate_json(reference_robot_path().read_text(encoding="utf-8"))
    rotation = {
        "sigma_deg": SIGMA_DEG,
        "effects": spec["effects"],
        "world": spec.get("world", []),
        "description": f"made-up belt '{name}': {spec['description']}",
    }
    return PlantSpec.model_validate(
        {**ref.model_dump(), "rotation": rotation, "description": f"made-up belt '{name}'"}
    )


def _ratio(a: float, b: float) -> float:
    """a ÷ b; an oracle's end error of 0 (to rounding: 2e-13°) makes any other infinitely worse."""
    return a / b if b > 1e-9 else float("inf")


def run_robot(name: str, work: Path, args: argparse.Namespace) -> tuple[list[dict], dict]:
    """One belt calibrated: its rows (uncompensated = shipped, after, the twins', the floor)
    and its figures."""
    from tools.calibrate.axis import calibrate_rotation_loopback
    from tools.calibrate.pipeline import Options
    from tools.evaluation.floor import ratio_to_floor

    work.mkdir(parents=True, exist_ok=True)
    plant_file = work / "plant.json"
    robot_plant(name).dump(plant_file)
    opts = Options.for_bench(args, work)
    t0 = time.monotonic()
    res = calibrate_rotation_loopback(plant_file, opts)
    wall = time.monotonic() - t0
    same, floor = res["same_noise"], res["floor"]
    sb, sa, o = same["before"], same["after"], same["oracle"]
    step_ratio = _ratio(sa["step_max_mm"], o["step_max_mm"])
    end_ratio = _ratio(sa["end_max_mm"], o["end_max_mm"])
    end_over_steps = (sa["end_max_mm"] - RATIO_TARGET * o["end_max_mm"]) / ROTATION_STEP_DEG
    met = step_ratio <= RATIO_TARGET and (end_ratio <= RATIO_TARGET or end_over_steps < 1.0)
    rows = []
    for label, m in (
        ("uncompensated = shipped (identity)", res["before"]),
        ("after", res["after"]),
        ("twin: uncompensated", sb),
        ("twin: after", sa),
        ("twin: oracle", o),
        ("noise floor (its noise and the 0.36° drive step)", floor),
    ):
        r = ratio_to_floor(m, floor)
        rows.append(
            {
                "robot": name,
                "model": label,
                "step max deg": m["step_max_mm"],
                "step median deg": m["step_median_mm"],
                "end max deg": m["end_max_mm"],
                "÷ oracle (step / end)": f"{step_ratio:.2f}× / {end_ratio:.2f}×"
                if label == "twin: after"
                else "",
                "÷ floor (step / end)": f"{r['step_max']:.2f}× / {r['end_max']:.2f}×",
                "target ≤1.2×": ("met" if met else "not met") if label == "twin: after" else "",
            }
        )
    figures = {
        "floor": floor,
        "before": res["before"],
        "after": res["after"],
        "same_noise": same,
        "step_ratio": step_ratio,
        "end_ratio": end_ratio,
        "end_over_target_steps": end_over_steps,
        "met": met,
        "accepted": res["accepted"],
        "deployed": res["deployed"],
        "effects": res["effects"],
        "cross_axis": res.get("cross_axis"),
        "steps_recorded": res["steps_recorded"],
        "stages_s": res["stages_s"],
        "wall_s": round(wall, 1),
        "model_id": res["model_id"],
    }
    return rows, figures


def notes(figures: dict[str, dict]) -> list[str]:
    out = []
    for name, f in figures.items():
        found = ", ".join(e["name"] for e in f["effects"])
        out.append(
            f"{name} (rotation): {f['steps_recorded']} steps, found {found}"
            + f"; accepted {f['accepted']}; {f['wall_s']:.0f} s; "
            + (f["cross_axis"]["text"] if f.get("cross_axis") else "no cross-axis check")
        )
    return out
