"""`rcs calibrate`: excite the robot through its running slave (compensation off), analyse the
recording (`rcs analyze`), train a candidate (`rcs train`'s pipeline, plus data simulated from
the extended plant where it measurably helps), validate it on the robot against the current
model (the paper's in-RCS experiment) and deploy it to the slave's model store when it is
better by more than run-to-run noise — without restarting the slave. `rcs model rollback`
undoes it.

`--loopback --plant FILE` starts a slave whose simulated robot is FILE and runs the same loop
on this machine; the validation is then repeated on twin robots that meet the same noise step
for step — one with the current model, one with the candidate, one with the oracle (the
inversion of the true plant) — so the three differ by their compensation alone.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from tools.client import ClientError, add_target_options, args_target
from tools.commands import add_calibration_options, add_json_options, add_out_option, emit_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="measure the robot and install a model that fits it",
        description=__doc__,
    )
    add_target_options(p)
    p.add_argument(
        "--loopback",
        action="store_true",
        help="start a simulated slave (and its twins, one with the oracle) on this machine",
    )
    p.add_argument(
        "--plant",
        metavar="PLANT.json",
        help="with --loopback: the simulated robot (default: the reference robot)",
    )
    p.add_argument(
        "--axis",
        choices=("translation", "rotation", "both"),
        default="translation",
        help="the axis to calibrate (rotation: in degrees, the plant inverted; both: the "
        "translation, then the rotation; default translation)",
    )
    add_calibration_options(p, runs=8)
    p.add_argument(
        "--time-scale",
        type=float,
        default=None,
        help="the simulated slave's time scale (dwells are shortened by it; default "
        "50 with --loopback, 1 otherwise: a real robot runs in real time)",
    )
    deploy = p.add_mutually_exclusive_group()
    deploy.add_argument(
        "--deploy", action="store_true", help="keep the candidate active even if it is not better"
    )
    deploy.add_argument(
        "--no-deploy",
        action="store_true",
        help="validate only: always go back to the current model",
    )
    p.add_argument(
        "--work",
        help="directory for the step log, analysis and candidate (default: calibrate-DATE here)",
    )
    add_out_option(p, "directory for REPORT.md (default: WORK/report)", aliases=("--report",))
    add_json_options(p, "the result")
    p.add_argument("--no-progress", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from tools.calibrate.axis import by_axis
    from tools.calibrate.pipeline import (
        CalibrationError,
        Options,
        calibrate,
        calibrate_loopback,
        quiet_logs,
    )

    work = Path(args.work or f"calibrate-{time.strftime('%Y%m%d-%H%M%S')}")
    opts = Options(
        work=work,
        steps_n=args.steps,
        seed=args.seed,
        epochs_n=args.epochs,
        sim_steps_n=args.sim_steps,
        validation_runs_n=args.runs,
        deploy="force" if args.deploy else "never" if args.no_deploy else "auto",
        report_dir=Path(args.out) if args.out else work / "report",
        progress=not args.no_progress,
        kind=args.candidate,
    )
    if args.steps < 1 or args.runs < 2 or args.epochs < 1:
        print("rcs calibrate: --steps and --epochs must be >= 1, --runs >= 2", file=sys.stderr)
        return 2
    quiet_logs()
    try:
        if args.loopback:
            from firmware_shims.world.plant import load_plant, reference_robot_path

            opts.time_scale = args.time_scale or 50.0
            plant = Path(args.plant) if args.plant else reference_robot_path()
            if not plant.is_file():
                print(f"rcs calibrate: no plant file {plant}", file=sys.stderr)
                return 2
            try:
                load_plant(plant)  # refused here, before any slave starts
            except ValueError as exc:
                print(f"rcs calibrate: {exc}", file=sys.stderr)
                return 2
            result = by_axis(args.axis, opts, lambda o: calibrate_loopback(plant, o), plant)
        else:
            opts.time_scale = args.time_scale or 1.0
            target = args_target(args)
            result = by_axis(args.axis, opts, lambda o: calibrate(target, o), target)
    except (CalibrationError, ClientError, OSError) as exc:
        print(f"rcs calibrate: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            f"rcs calibrate: interrupted; the robot was halted; what was recorded is in "
            f"{work / 'excitation.csv'}",
            file=sys.stderr,
        )
        return 130
    if emit_json(args, result, "rcs calibrate"):
        return 0
    if args.axis != "translation":
        from tools.calibrate.axis import print_by_axis

        return print_by_axis(result, _print)
    return _print(result)


def _print(result: dict) -> int:
    print(
        f"recorded {result['steps_recorded']} steps; effects: "
        + (", ".join(e["name"] for e in result["effects"]) or "none")
    )
    floor = result.get("floor")
    _metrics(result, floor=floor)
    same = result.get("same_noise")
    if same:
        print("  on twin robots meeting the same noise:")
        _metrics(same, ("before", "after", "oracle"), floor)
    if floor:
        print(
            f"  noise floor ({floor['source']}: its noise and the {floor['step_mm']:.3f} mm "
            f"drive step alone) per-step max {floor['step_max_mm']:.4f} mm  end-of-stroke max "
            f"{floor['end_max_mm']:.4f} mm"
        )
    print(
        f"candidate {result['model_id']}: {'accepted' if result['accepted'] else 'refused'}"
        f"; active model {result['active_model_id_after']}"
        f"{'' if result['deployed'] else ' (not deployed)'}"
    )
    print("  time per stage: " + ", ".join(f"{k} {v:.1f} s" for k, v in result["stages_s"].items()))
    if result.get("report"):
        print(f"  report: {result['report']}")
    return 0


NAMES = {"before": "current", "after": "candidate", "oracle": "oracle"}


def _metrics(
    blocks: dict, keys: tuple[str, ...] = ("before", "after"), floor: dict | None = None
) -> None:
    from tools.evaluation.floor import ratio_to_floor

    for key in keys:
        m = blocks.get(key)
        if m:
            r = ratio_to_floor(m, floor) if floor else None
            beside = f"  ({r['step_max']:.2f}× / {r['end_max']:.2f}× the floor)" if r else ""
            print(
                f"  {NAMES[key]:<9} per-step max {m['step_max_mm']:.4f} mm  median "
                f"{m['step_median_mm']:.4f} mm  end-of-stroke max {m['end_max_mm']:.4f} mm" + beside
            )
