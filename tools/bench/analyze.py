"""`rcs bench analyze`: `rcs analyze` on a generated 20,000-step log, as a subprocess so that
its wall time includes start-up and reading the CSV and its peak memory is its own."""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.bench import BenchResult

NAME = "analyze"
DESCRIPTION = (
    "rcs analyze on a generated 20,000-step log with the whole effect library: wall "
    "time and peak memory"
)
TARGET_S = 10.0  # with the physical search ranges (a 20,000-step log)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=400, help="runs in the step log")
    parser.add_argument("--steps", type=int, default=50, help="steps per run")
    parser.add_argument("--bootstrap", type=int, default=60, help="bootstrap replicates")
    parser.add_argument("--seed", type=int, default=1, help="random seed")


def run(args: argparse.Namespace) -> BenchResult:
    import json

    from firmware_shims.world.plant import PlantSpec, make_effect
    from firmware_shims.world.plant.generate import generate_steplog
    from protocol.steplog import write_steplog
    from tools.analysis.fit import CANDIDATES

    spec = PlantSpec(
        sigma_mm=0.05,
        effects=[
            make_effect("step_saturation", knee_mm=3.5, slope=0.2),
            make_effect("backlash", gap_mm=0.3),
        ],
    )
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "steplog.csv"
        write_steplog(log, generate_steplog(spec, args.runs, args.steps, seed=args.seed))
        out = Path(tmp) / "out.json"
        cmd = [
            sys.executable,
            "-m",
            "tools.cli",
            "analyze",
            str(log),
            "--json-out",
            str(out),
            "--out",
            str(Path(tmp) / "report"),
            "--bootstrap",
            str(args.bootstrap),
            "--no-progress",
        ]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise RuntimeError(f"rcs analyze failed: {proc.stderr}")
        res = json.loads(out.read_text())
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    peak_mib = after.ru_maxrss / 1024.0  # Linux: KiB; the largest child so far (this one)
    n = args.runs * args.steps
    found = ",".join(e["name"] for e in res["effects"])
    rows = [
        {
            "steps": n,
            "runs": args.runs,
            "bootstrap": args.bootstrap,
            "wall_s": wall,
            "cpu_s": cpu,
            "peak_rss_mib": peak_mib,
            "target_s": TARGET_S,
            "effects": found,
        }
    ]
    figures = {
        "steps": n,
        "wall_s": wall,
        "cpu_s": cpu,
        "peak_rss_mib": peak_mib,
        "target_wall_s": TARGET_S,
        "meets_target": wall <= TARGET_S,
        "effects_found": found,
        "truth": "step_saturation,backlash",
        "candidate_effects": len(CANDIDATES),
    }
    return BenchResult(NAME, rows, figures).with_target("wall time", wall, TARGET_S, unit=" s")
