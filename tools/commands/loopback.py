"""`rcs loopback`: run the master–slave pair on this machine with the simulated robot."""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

from tqdm import tqdm

from firmware_shims.daemon.config import ConfigError
from tools.commands import (
    add_json_options,
    add_override_options,
    add_stroke_options,
    emit_json,
    positive_float,
    positive_int,
)
from tools.loopback import LoopbackError, LoopbackInterrupted, LoopbackRun, run_loopback

# operator: firmware_shims/world/operator_model.py; rotate-advance and operator-steer turn the
# rotation while the knob travels (combined steps: both axes at once)
PROFILES = ["uniform", "varying", "operator", "rotate-advance", "operator-steer"]


def _range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected LO:HI in mm, got {text!r}") from exc
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError("need 0 < LO <= HI")
    return lo, hi


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "loopback", help="run the master and slave daemons on 127.0.0.1", description=__doc__
    )
    p.add_argument(
        "--profile",
        choices=PROFILES,
        default="uniform",
        help="the operator: uniform steps, varying increments, the operator model; "
        "rotate-advance (uniform, rotating as it goes) and operator-steer (the operator model "
        "steering) move both axes at once",
    )
    p.add_argument(
        "--step-mm", type=positive_float, default=5.0, help="uniform step size (1-10 mm)"
    )
    p.add_argument(
        "--steps-mm",
        type=_range,
        default=(3.0, 5.0),
        metavar="LO:HI",
        help="varying profile increments",
    )
    add_stroke_options(p, time_scale=10.0)
    p.add_argument("--runs", type=positive_int, default=1, help="strokes (odd runs retract)")
    p.add_argument(
        "--sigma-mm",
        type=float,
        default=None,
        help="use the paper's in-silico plant (Eq. 5) with this sigma",
    )
    p.add_argument("--plant", default=None, help="plant file (JSON) for the simulated slave")
    p.add_argument(
        "--compensator",
        choices=["none", "paper", "inverse", "model"],
        default=None,
        help="the slave's compensator (default: inverse, the shipped "
        "GRU; model needs --slave-set compensation.plant_file=...)",
    )
    p.add_argument(
        "--no-feedback",
        action="store_true",
        help="without the feedback trim (the measured error carried into the next command)",
    )
    add_override_options(p)
    p.add_argument(
        "--out", default=None, help="step log path (default: steplog-DATE-TIME.csv here)"
    )
    p.add_argument(
        "--keep-logs",
        action="store_true",
        help="keep the daemons' JSON logs (OUT.logs/) after a successful run",
    )
    add_json_options(p, "the summary")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else Path(f"steplog-{time.strftime('%Y%m%d-%H%M%S')}.csv")
    spec = LoopbackRun(
        profile=args.profile,
        distance_mm=args.distance_mm,
        step_mm=args.step_mm,
        steps_mm=args.steps_mm,
        velocity_mm_s=args.velocity_mm_s,
        runs=args.runs,
        seed=args.seed,
        time_scale=args.time_scale,
        sigma_mm=args.sigma_mm,
        plant_file=args.plant,
        master_set=args.master_set,
        slave_set=[
            *(["compensation.kind=" + args.compensator] if args.compensator else []),
            *(["compensation.feedback=false"] if args.no_feedback else []),
            *args.slave_set,
        ],
    )
    logs_dir = out.with_suffix(".logs")
    bar = tqdm(
        total=spec.runs,
        desc="loopback",
        unit="run",
        file=sys.stderr,
        leave=False,
        disable=spec.runs < 2,
    )

    def progress(done: int, runs: int) -> None:
        bar.update(1)

    try:
        result = run_loopback(spec, out, logs_dir, progress=progress)
    except LoopbackInterrupted as exc:
        bar.close()
        print(
            f"rcs loopback: interrupted; the step log of what ran ({exc.steps} steps): "
            f"{exc.step_log} (daemon logs: {exc.logs_dir})",
            file=sys.stderr,
        )
        return 130
    except ConfigError as exc:  # refused before anything started: no daemon, no file
        bar.close()
        detail = str(exc).replace("invalid configuration (defaults):\n", "")
        detail = detail.replace("(top): ", "").replace("Value error, ", "")
        print(f"rcs loopback: {' '.join(detail.split())}", file=sys.stderr)
        return 2
    except LoopbackError as exc:
        bar.close()
        text = str(exc)
        reason = "" if ": master exited with" in text else failure_reason(logs_dir)
        print(f"rcs loopback: {text}" + (f": {reason}" if reason else ""), file=sys.stderr)
        return 1
    finally:
        bar.close()
    if not args.keep_logs:
        shutil.rmtree(result.logs_dir, ignore_errors=True)
    s = result.summary
    if not s.get("steps"):
        print(
            f"rcs loopback: no step was executed (daemon logs: {result.logs_dir})", file=sys.stderr
        )
        return 1
    s["step_log"] = str(result.step_log)
    s["logs"] = str(result.logs_dir) if args.keep_logs else None
    if emit_json(args, s, "rcs loopback"):
        return 0
    combined = f" ({s['combined_steps']} combined)" if s.get("combined_steps") else ""
    print(f"loopback: {s['runs']} run(s), {s['steps']} steps{combined}, profile {args.profile}")
    print("  per-step error = slave displacement − command; final error = master − slave")
    print(
        f"  per-step error  mean {s['mean_step_error_mm']:+.4f} mm  "
        f"mean |e| {s['mean_abs_step_error_mm']:.4f} mm  max |e| "
        f"{s['max_abs_step_error_mm']:.4f} mm"
    )
    print("  final position error " + ", ".join(f"{e:+.4f}" for e in s["final_error_mm"]) + " mm")
    if "step_overhead_ms_p50" in s:
        print(
            f"  step round trip excluding motion: p50 {s['step_overhead_ms_p50']:.2f} ms, "
            f"p99 {s['step_overhead_ms_p99']:.2f} ms"
        )
    if s.get("link_outages"):
        print(f"  link outages: {s['link_outages']} (LINK_DOWN rows in the step log)")
    if "tracking_lag_ms_p50" in s:
        print(
            f"  tracking lag (hand at target -> slave there): p50 "
            f"{s['tracking_lag_ms_p50']:.1f} ms, p99 {s['tracking_lag_ms_p99']:.1f} ms, max "
            f"{s['tracking_lag_ms_max']:.1f} ms (x{args.time_scale:g} simulated time); slave "
            f"trails the hand by up to {s['trail_mm_max']:.2f} mm"
        )
    print(f"  step log: {result.step_log}")
    if args.keep_logs:
        print(f"  daemon logs: {result.logs_dir}")
    return 0


def failure_reason(logs_dir: Path) -> str:
    """The last error a daemon of a failed run reported: a master's (the last run's), else the
    slave's; its own error lines ("rcs-master: ...") first, else its last error-level event."""
    masters = sorted(
        logs_dir.glob("master-run*.jsonl"),
        key=lambda p: int(p.stem.removeprefix("master-run") or 0),
    )
    for path in [*masters[-1:], logs_dir / "slave.jsonl"]:
        if not path.exists():
            continue
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
        for i, line in enumerate(lines):
            if line.startswith(("rcs-master: ", "rcs-slave: ")):
                rest = " ".join(x.strip() for x in lines[i + 1 :] if x.startswith("  "))
                return " ".join(f"{line.split(': ', 1)[1]} {rest}".split())
        for line in reversed(lines):
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(event, dict) and event.get("level") in ("error", "critical"):
                detail = event.get("error") or event.get("detail") or ""
                return f"{event.get('event')}" + (f": {detail}" if detail else "")
    return ""
