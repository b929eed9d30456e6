"""`rcs bench calibrate`: the whole `rcs calibrate --loopback` on robots unlike the reference
one, each a slave process on a made-up plant: before (the shipped model), after (the
candidate) and the oracle (the inversion of the true plant) on the paper's in-RCS validation,
with the time per stage.

Targets: after calibration with ≤ 2,000 excitation steps, per-step max and
end-of-stroke max ≤ 1.2 × the oracle's on every robot; the whole loopback calibration
≤ 10 minutes on this machine.

The ratio is taken on the twins (`tools.calibrate.pipeline.Twins`): the candidate and the
oracle each validated on a fresh robot with the same noise seed, so both meet the same noise
step for step and the ratio measures the compensation. On independent noise the maxima are a
few read-back counts at 2–3 σ of the noise, and the oracle against itself spans 0.8–1.6×: that
ratio (the calibrated slave's own validation, and the oracle again on new noise) is printed
beside it.

A robot whose calibration stops (an error in any stage) is one row, "failed in STAGE: reason",
and counts as not met; the robots after it are still measured and the JSON is written.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path
from typing import Any

from firmware_shims.drive.azd_kd.units import AxisUnits
from tools.bench import BenchResult
from tools.evaluation.floor import ratio_to_floor

NAME = "calibrate"
DESCRIPTION = "rcs calibrate --loopback on robots unlike the reference (before/after/oracle)"
RATIO_TARGET = 1.2
#: an oracle is a yardstick once it is within this of the noise floor (per step; at the end
#: of the stroke, or within one actuator step of it)
FLOOR_ORACLE_TARGET = 1.3
#: after calibration, on every robot: within this of the floor (the same rule)
FLOOR_AFTER_TARGET = 1.5
#: the loopback slave's translation step (the paper's 6 mm lead at the AZ default 1000 steps a
#: turn): every read-back position is a whole number of these
STEP_MM = AxisUnits().mu_per_step
WALL_TARGET_S = 600.0
REF_SIGMA_MM = 0.006666666666666667
REF_EFFECTS: list[dict[str, Any]] = [
    {"name": "step_saturation", "knee_mm": 3.0, "slope": 0.116},
    {"name": "velocity_lag", "knee_mm_s": 16.0, "slope_s": 0.0232},
]

#: made-up robots, each unlike the reference robot in one way (and one in several at once)
ROBOTS: dict[str, dict[str, Any]] = {
    "backlash": {
        "description": "the reference robot with 0.3 mm of backlash",
        "effects": [*REF_EFFECTS, {"name": "backlash", "gap_mm": 0.3}],
    },
    "lead": {
        "description": "a different screw lead: 6 % short of the nominal travel",
        "effects": [{"name": "scale", "ratio": -0.06}, *REF_EFFECTS],
    },
    "stroke-friction": {
        "description": "friction growing along the stroke (a catheter deeper in the vessel): "
        "every step loses 0.0008 mm per mm of depth beyond 15 mm, 0.096 mm at 135 mm (as much "
        "as 2.4 % of a 4 mm step)",
        "effects": [
            *REF_EFFECTS,
            {"name": "depth_friction", "entry_mm": 15.0, "loss_mm_per_mm": 0.0008},
        ],
    },
    "long-lead": {
        "description": "a screw-lead error growing along the stroke: the library's periodic "
        "lead error with a period of four strokes (480 mm, 2 mm amplitude), flat at 15 mm and "
        "losing 2.6 % of the step at 135 mm — less than a quarter cycle over the stroke",
        "effects": [
            *REF_EFFECTS,
            {
                "name": "periodic",
                "amplitude_mm": 2.0,
                "period_mm": 480.0,
                "phase_rad": math.pi / 2 - 2 * math.pi * 15.0 / 480.0,
            },
        ],
    },
    "combined": {
        "description": "all at once: lead 4 % short, stiction 0.03 mm, saturation knee 2 mm "
        "slope 0.2, velocity lag above 12 mm/s, backlash 0.15 mm, more noise",
        "sigma_mm": 0.01,
        "effects": [
            {"name": "scale", "ratio": -0.04},
            {"name": "stiction", "loss_mm": 0.03},
            {"name": "step_saturation", "knee_mm": 2.0, "slope": 0.2},
            {"name": "velocity_lag", "knee_mm_s": 12.0, "slope_s": 0.03},
            {"name": "backlash", "gap_mm": 0.15},
        ],
    },
}


#: robots partly or wholly outside the library: world-only physics (firmware_shims/world/
#: reality; the analysis cannot name it), each kind at least once, two beside library effects
WORLD_ROBOTS: dict[str, dict[str, Any]] = {
    "stiction-cyclic": {
        "description": "the issue's robot, all in the library: a friction loss of 0.1 mm a "
        "step, a velocity lag, a cyclic lead error of 0.03 mm over the 6 mm lead, small noise",
        "sigma_mm": 0.005,
        "effects": [
            {"name": "stiction", "loss_mm": 0.1},
            {"name": "velocity_lag", "knee_mm_s": 8.0, "slope_s": 0.01},
            {"name": "periodic", "amplitude_mm": 0.03, "period_mm": 6.0},
        ],
    },
    "hysteresis": {
        "description": "the reference robot with smooth (Dahl) hysteresis in the drive train: "
        "a lag of up to 0.08 mm taken up over 0.5 mm of travel",
        "effects": REF_EFFECTS,
        "world": [{"kind": "dahl_hysteresis", "width_mm": 0.08, "length_mm": 0.5}],
    },
    "two-leads": {
        "description": "a lead 2 % short forward and 1.5 % long back, with stiction 0.05 mm",
        "effects": [*REF_EFFECTS, {"name": "stiction", "loss_mm": 0.05}],
        "world": [{"kind": "direction_lead", "forward_ratio": -0.02, "backward_ratio": 0.015}],
    },
    "slip": {
        "description": "slip growing with acceleration: 0.001 mm per mm/s² above 10 mm/s²",
        "effects": REF_EFFECTS,
        "world": [{"kind": "accel_slip", "knee_mm_s2": 10.0, "loss_mm_per_mm_s2": 0.001}],
    },
    "speed-cap": {
        "description": "a drive capped at 12 mm/s with 50 ms of dwell to finish a step",
        "effects": REF_EFFECTS,
        "world": [{"kind": "speed_limit", "max_mm_s": 12.0, "dwell_s": 0.05}],
    },
    "warm-up": {
        "description": "a screw warming up: 3 % short once warm, settling over 0.2 m of travel",
        "effects": REF_EFFECTS,
        "world": [{"kind": "warmup_drift", "ratio": -0.03, "length_m": 0.2}],
    },
    "missed-steps": {
        "description": "one step in a hundred loses 4 motor steps (0.024 mm), with hysteresis",
        "effects": REF_EFFECTS,
        "world": [
            {"kind": "missed_steps", "probability": 0.01, "loss_mm": 0.024},
            {"kind": "dahl_hysteresis", "width_mm": 0.05, "length_mm": 0.3},
        ],
    },
}
ROBOTS.update(WORLD_ROBOTS)


def robot_plant(name: str) -> Any:
    from firmware_shims.world.plant import PlantSpec

    spec = ROBOTS[name]
    return PlantSpec.model_validate(
        {
            "sigma_mm": spec.get("sigma_mm", REF_SIGMA_MM),
            "effects": spec["effects"],
            "world": spec.get("world", []),
            "description": f"made-up robot '{name}': {spec['description']}",
        }
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from tools.calibrate.rotation_bench import ROTATION_ROBOTS
    from tools.commands import add_calibration_options

    parser.add_argument(
        "--robots",
        default=",".join(ROBOTS),
        help=f"comma-separated, of {', '.join(ROBOTS)}; the rotation's (`rcs calibrate --axis "
        f"rotation`): {', '.join(ROTATION_ROBOTS)}",
    )
    add_calibration_options(parser, runs=24, each=" per robot")
    parser.add_argument(
        "--time-scale", type=float, default=50.0, help="simulated time per real second"
    )
    parser.add_argument("--work", help="keep every robot's work directory here")
    parser.add_argument(
        "--replay",
        metavar="WORK",
        help="no slaves: replay a finished run's candidates (WORK as given to --work) "
        "in-process on the same noise draw: shipped, plant only, plant + learned, oracle",
    )


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.inf


def _ratios(m: dict[str, float], oracle: dict[str, float]) -> tuple[float, float]:
    """Per-step and end-of-stroke max of `m` ÷ the oracle's."""
    return (
        _ratio(m["step_max_mm"], oracle["step_max_mm"]),
        _ratio(m["end_max_mm"], oracle["end_max_mm"]),
    )


def _floor_text(m: dict[str, float], floor: dict[str, float]) -> str:
    r = ratio_to_floor(m, floor)
    return f"{r['step_max']:.2f}× / {r['end_max']:.2f}×"


def excess_over(value_mm: float, reference_mm: float, ratio: float) -> float:
    """By how many actuator steps `value_mm` exceeds `ratio` × `reference_mm`."""
    return (value_mm - ratio * reference_mm) / STEP_MM


def at_floor(m: dict[str, float], floor: dict[str, float], ratio: float) -> bool:
    """Per-step max within `ratio` × the floor's, and end-of-stroke max too or within one
    actuator step of it."""
    r = ratio_to_floor(m, floor)
    end_ok = r["end_max"] <= ratio or excess_over(m["end_max_mm"], floor["end_max_mm"], ratio) < 1
    return r["step_max"] <= ratio and end_ok


def excess_steps(after_mm: float, oracle_mm: float) -> float:
    """By how many actuator steps `after_mm` exceeds 1.2 × `oracle_mm` (≤ 0: the ratio is met).
    An end-of-stroke max of 0.014 mm is 2–3 steps of 0.006 mm and its 1.2 × a further 0.0028
    mm: one step more or less on one run, a rounding of the drive's target, moves the ratio by
    ±40 %, and the ratio cannot be resolved below that."""
    return excess_over(after_mm, oracle_mm, RATIO_TARGET)


def replay(root: Path, runs_n: int, seed: int) -> BenchResult:
    """Each robot of a finished run (`--work`) in-process: the shipped model, the extended
    plant's inversion ("plant only"), the plant + learned residual, and the world's oracle, on
    the validation strokes and one noise draw (tools/evaluation/floor.py's session: one drive,
    the 0.006 mm grid), beside the floor of that draw."""
    from firmware_shims.world.plant import load_plant
    from slave_daemon.compensation import CompensationConfig
    from slave_daemon.compensation.compensators import build
    from tools.calibrate.runs import validation_strokes
    from tools.evaluation.floor import maxima, noise_floor, oracle, simulate_session

    strokes = validation_strokes(runs_n, seed + 11, 15.0, 135.0)
    rows: list[dict[str, Any]] = []
    figures: dict[str, Any] = {"robots": {}, "validation_runs": runs_n}
    for work in sorted(p for p in root.iterdir() if (p / "plant.json").is_file()):
        true = load_plant(work / "plant.json")
        comps: dict[str, Any] = {"shipped": build(CompensationConfig())}
        if (work / "analysis" / "extended_plant.json").is_file():
            comps["plant only"] = oracle(load_plant(work / "analysis" / "extended_plant.json"))
        if (work / "residual.onnx").is_file():
            comps["plant + learned"] = build(
                CompensationConfig(kind="inverse", model_file=str(work / "residual.onnx"))
            )
        comps["oracle"] = oracle(true)
        floor = noise_floor(true, strokes, step_mm=STEP_MM, seed=seed, draws_n=1)
        got = {
            k: maxima(simulate_session(true, c, strokes, seed, step_mm=STEP_MM))
            for k, c in comps.items()
        }
        for label, m in [*got.items(), ("noise floor (this draw)", floor)]:
            rows.append(
                {
                    "robot": work.name,
                    "model": label,
                    "step max mm": m["step_max_mm"],
                    "step median mm": m["step_median_mm"],
                    "end max mm": m["end_max_mm"],
                    "÷ floor (step / end)": _floor_text(m, floor),
                }
            )
        figures["robots"][work.name] = {"floor": floor, **got}
    return BenchResult(NAME, rows, figures, ["in-process replay on one noise draw"])


def _measured(
    name: str, res: dict[str, Any], wall: float
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """One calibrated robot's rows and figures."""
    from tools.calibrate.pipeline import Z_NOISE

    rows: list[dict[str, Any]] = []
    b, a = res["before"], res["after"]
    same = res["same_noise"]  # the twins: the same noise step for step
    sb, sa, o = same["before"], same["after"], same["oracle"]
    step_ratio, end_ratio = _ratios(sa, o)
    # on independent noise (the calibrated slave's own validation against the oracle's
    # twin), and the oracle against itself on new noise: the spread of such a ratio
    free_step_ratio, free_end_ratio = _ratios(a, o)
    rep = res["oracle_repeat"]
    oracle_step_ratio, oracle_end_ratio = _ratios(rep, o)
    # an oracle 1e-5 off, on the same noise: the spread that rounding alone leaves
    hair = res["oracle_hair"]
    hair_step_ratio, hair_end_ratio = _ratios(hair, o)
    met = step_ratio <= RATIO_TARGET and end_ratio <= RATIO_TARGET
    over = {
        "step_max": excess_steps(sa["step_max_mm"], o["step_max_mm"]),
        "end": excess_steps(sa["end_max_mm"], o["end_max_mm"]),
    }
    # missed by less than one actuator step: met to the robot's resolution
    met_to_step = all(v < 1.0 for v in over.values())
    vs = res.get("versus_oracle", {})
    # worse than the oracle beyond what differs between runs (paired per run on the same
    # noise, 2 standard errors)
    worse = {k: bool(-t["gain_mm"] > Z_NOISE * t["se_mm"]) for k, t in vs.items()}
    paired = " / ".join(
        f"{-vs[k]['gain_mm'] * 1e3:+.1f}±{vs[k]['se_mm'] * 1e3:.1f} µm"
        for k in ("step_max", "end")
        if k in vs
    )
    ratios = {
        "after": f"{free_step_ratio:.2f}× / {free_end_ratio:.2f}× (new noise)",
        "twin: after": f"{step_ratio:.2f}× / {end_ratio:.2f}×",
        "oracle again (new noise)": f"{oracle_step_ratio:.2f}× / {oracle_end_ratio:.2f}×",
        "twin: oracle a hair off": f"{hair_step_ratio:.2f}× / {hair_end_ratio:.2f}×",
    }
    floor = res["floor"]
    to_floor = {k: ratio_to_floor(m, floor) for k, m in (("oracle", o), ("after", sa))}
    for label, m in (
        ("before (shipped)", b),
        ("after", a),
        ("twin: before (shipped)", sb),
        ("twin: after", sa),
        ("twin: oracle", o),
        ("oracle again (new noise)", rep),
        ("twin: oracle a hair off", hair),
    ):
        rows.append(
            {
                "robot": name,
                "model": label,
                "step max mm": m["step_max_mm"],
                "step median mm": m["step_median_mm"],
                "end max mm": m["end_max_mm"],
                "÷ oracle (step / end)": ratios.get(label, ""),
                "÷ floor (step / end)": _floor_text(m, floor),
                "target ≤1.2×": ("met" if met else "met to 1 step" if met_to_step else "not met")
                if label == "twin: after"
                else "",
                "twin after − oracle per run (step max / end)": (
                    paired + (" worse" if any(worse.values()) else " within noise")
                    if label == "twin: after" and paired
                    else ""
                ),
            }
        )
    rows.append(
        {
            "robot": name,
            "model": "noise floor (its noise and the drive step alone)",
            "step max mm": floor["step_max_mm"],
            "step median mm": floor["step_median_mm"],
            "end max mm": floor["end_max_mm"],
        }
    )
    figure = {
        "floor": floor,
        "oracle_vs_floor": to_floor["oracle"],
        "after_vs_floor": to_floor["after"],
        "oracle_at_floor": at_floor(o, floor, FLOOR_ORACLE_TARGET),
        "after_at_floor": at_floor(sa, floor, FLOOR_AFTER_TARGET),
        "before": b,
        "after": a,
        "same_noise": same,
        "oracle": o,
        "step_ratio": step_ratio,
        "end_ratio": end_ratio,
        "new_noise_step_ratio": free_step_ratio,
        "new_noise_end_ratio": free_end_ratio,
        "oracle_repeat": rep,
        "oracle_step_ratio": oracle_step_ratio,
        "oracle_end_ratio": oracle_end_ratio,
        "oracle_hair": hair,
        "hair_step_ratio": hair_step_ratio,
        "hair_end_ratio": hair_end_ratio,
        "met": met,
        "steps_over_target": over,
        "met_to_one_step": met_to_step,
        "versus_oracle": vs,
        "worse_than_oracle_beyond_noise": worse,
        "accepted": res["accepted"],
        "effects": [e["name"] for e in res["effects"]],
        "variant": res["training"]["variant"],
        "kind": res["training"]["kind"],
        "kind_reason": res["training"]["kind_reason"],
        "stages_s": res["stages_s"],
        "wall_s": round(wall, 1),
        "wall_met": wall <= WALL_TARGET_S,
        "steps_recorded": res["steps_recorded"],
        "model_id": res["model_id"],
    }
    return rows, figure


#: the columns of a robot's rows (a failed robot's row has them too: the table takes its
#: columns from the first row)
ROW_KEYS = (
    "robot",
    "model",
    "step max mm",
    "step median mm",
    "end max mm",
    "÷ oracle (step / end)",
    "÷ floor (step / end)",
    "target ≤1.2×",
    "twin after − oracle per run (step max / end)",
)


def failure_reason(exc: BaseException) -> str:
    """One line: the pipeline's own errors say what went wrong; anything else is named."""
    from tools.calibrate.pipeline import CalibrationError
    from tools.client import ClientError

    lines = str(exc).strip().splitlines()
    text = lines[0] if lines else ""
    if isinstance(exc, CalibrationError | ClientError) and text:
        return text
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _failed(
    name: str, exc: BaseException, wall: float, stages_s: dict[str, float]
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """A robot whose calibration stopped: one row with the reason, figures that count it as
    not met (the other robots are still measured)."""
    reason = failure_reason(exc)
    stage = next(reversed(stages_s), "start") if stages_s else "start"
    row: dict[str, Any] = dict.fromkeys(ROW_KEYS, "")
    row.update(robot=name, model=f"failed in {stage}: {reason}", **{"target ≤1.2×": "not met"})
    figure = {
        "failed": reason,
        "failed_stage": stage,
        "stages_s": dict(stages_s),
        "wall_s": round(wall, 1),
        "wall_met": False,
        "met": False,
        "met_to_one_step": False,
    }
    return [row], figure


def run(args: argparse.Namespace) -> BenchResult:
    from tools.calibrate.pipeline import Options, calibrate_loopback, quiet_logs

    quiet_logs()
    if args.replay:
        return replay(Path(args.replay), args.runs, args.seed)

    from tools.calibrate import rotation_bench

    names = [n.strip() for n in args.robots.split(",") if n.strip()]
    known = [*ROBOTS, *rotation_bench.ROTATION_ROBOTS]
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise SystemExit(f"rcs bench calibrate: unknown robots {unknown}; known: {known}")
    belts = [n for n in names if n in rotation_bench.ROTATION_ROBOTS]
    names = [n for n in names if n in ROBOTS]
    rows: list[dict[str, Any]] = []
    figures: dict[str, Any] = {
        "robots": {},
        "sim_steps": args.sim_steps,
        "steps": args.steps,
        "epochs": args.epochs,
        "validation_runs": args.runs,
    }
    with tempfile.TemporaryDirectory(prefix="rcs-bench-calibrate-") as tmp:
        root = Path(args.work) if args.work else Path(tmp)
        for name in names:
            work = root / name
            work.mkdir(parents=True, exist_ok=True)
            plant_file = work / "plant.json"
            robot_plant(name).dump(plant_file)
            opts = Options.for_bench(
                args,
                work,
                epochs_n=args.epochs,
                sim_steps_n=args.sim_steps,
                oracle_repeat=True,
                oracle_hair=True,
                kind=args.candidate,
            )
            t0 = time.monotonic()
            try:
                res = calibrate_loopback(plant_file, opts)
                got, figure = _measured(name, res, time.monotonic() - t0)
            except Exception as exc:  # one robot's failure is its row; the others are measured
                got, figure = _failed(name, exc, time.monotonic() - t0, opts.stages_s)
            rows += got
            figures["robots"][name] = figure
        belt_figures: dict[str, dict[str, Any]] = {}
        for name in belts:
            t0 = time.monotonic()
            try:
                belt_rows, belt_figures[name] = rotation_bench.run_robot(name, root / name, args)
            except Exception as exc:  # as a translation robot: its row, the others measured
                belt_rows, figures["robots"][name] = _failed(name, exc, time.monotonic() - t0, {})
            rows += belt_rows
    notes = []
    measured = {n: f for n, f in figures["robots"].items() if "failed" not in f}
    for name, f in figures["robots"].items():
        if "failed" in f:
            notes.append(
                f"{name}: FAILED in {f['failed_stage']} after {f['wall_s']:.0f} s: {f['failed']}"
            )
            continue
        stages = ", ".join(f"{k} {v:.0f} s" for k, v in f["stages_s"].items())
        notes.append(
            f"{name}: {f['steps_recorded']} steps, found {', '.join(f['effects'])}; "
            f"candidate {f['kind']} ({f['kind_reason']}; GRU variant {f['variant']}); "
            f"accepted {f['accepted']}; whole calibration "
            f"{f['wall_s']:.0f} s ({'met' if f['wall_met'] else 'not met'} ≤ "
            f"{WALL_TARGET_S:.0f} s): {stages}"
        )
    for name, f in measured.items():
        fo, fa = f["oracle_vs_floor"], f["after_vs_floor"]
        notes.append(
            f"{name}: noise floor {f['floor']['step_max_mm']:.4f} / {f['floor']['end_max_mm']:.4f}"
            f" mm; the oracle at {fo['step_max']:.2f}× / {fo['end_max']:.2f}× of it "
            f"({'a yardstick' if f['oracle_at_floor'] else 'NOT at the floor'}: target "
            f"≤{FLOOR_ORACLE_TARGET}×), after {fa['step_max']:.2f}× / {fa['end_max']:.2f}× "
            f"({'met' if f['after_at_floor'] else 'not met'} ≤{FLOOR_AFTER_TARGET}×)"
        )
    figures["failed"] = sorted(set(figures["robots"]) - set(measured))
    figures["all_met"] = all(f["met"] for f in figures["robots"].values())
    figures["all_met_to_one_step"] = all(f["met_to_one_step"] for f in figures["robots"].values())
    figures["actuator_step_mm"] = STEP_MM
    notes.append(
        "target ≤1.2× on the twins (the same noise step for step); 'met to 1 step': missed by "
        f"less than one actuator step (the read-back's resolution: {STEP_MM:.3f} mm on the "
        f"translation, {rotation_bench.ROTATION_STEP_DEG:.2f}° on the rotation)"
    )
    figures["wall_all_met"] = all(f["wall_met"] for f in figures["robots"].values())
    if belts:
        figures["rotation_robots"] = belt_figures
        figures["rotation_all_met"] = all(f["met"] for f in belt_figures.values())
        notes += rotation_bench.notes(belt_figures)
    return BenchResult(NAME, rows, figures, notes)
