"""`rcs bench analyze`: `rcs analyze` on a generated 20,000-step log, as a subprocess so that
its wall time includes start-up and reading the CSV and its peak memory is its own.

The analysis runs on every core (its forked workers' CPU is counted in the CPU time); on a
machine others share, a wall time says little alone: the load average is reported beside it,
and `--serial` runs the one-process analysis (`RCS_ANALYZE_WORKERS=1`) after it on the same
log, whose results must be the same. Each run is traced (`RCS_ANALYZE_TRACE`): its critical
path, the wall time it would take on free cores (`free_cores_wall_s`), is reported too."""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from tools.analysis.parallel import TRACE_ENV, WORKERS_ENV, critical_path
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
    parser.add_argument(
        "--workers",
        type=int,
        default=0,
        help="processes of the analysis (default: RCS_ANALYZE_WORKERS, else one per core)",
    )
    parser.add_argument(
        "--serial",
        action="store_true",
        help="also time the one-process analysis on the same log (its results must be equal)",
    )


@dataclass
class Timed:
    """One `rcs analyze` subprocess: wall and CPU (its workers' too), peak memory, OUT.json."""

    workers: str
    wall_s: float
    cpu_s: float
    peak_rss_mib: float
    load_1min: float
    out: dict
    trace: dict


def _timed(cmd: list[str], workers: str) -> Timed:
    trace_path = Path(cmd[cmd.index("--json-out") + 1]).with_suffix(".trace.json")
    env = {**os.environ, TRACE_ENV: str(trace_path)}
    if workers:
        env[WORKERS_ENV] = workers
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise RuntimeError(f"rcs analyze failed: {proc.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    peak_mib = after.ru_maxrss / 1024.0  # Linux: KiB; the largest child so far
    out = json.loads(Path(cmd[cmd.index("--json-out") + 1]).read_text())
    trace = json.loads(trace_path.read_text())
    return Timed(workers or "auto", wall, cpu, peak_mib, load, out, trace)


def run(args: argparse.Namespace) -> BenchResult:
    from firmware_shims.world.plant import PlantSpec, make_effect
    from firmware_shims.world.plant.generate import generate_steplog
    from protocol.steplog import write_steplog
    from tools.analysis.fit import CANDIDATES
    from tools.analysis.parallel import workers

    if args.workers < 0:
        raise ValueError(f"--workers {args.workers}: give at least 1 (0: one per core)")
    spec = PlantSpec(
        sigma_mm=0.05,
        effects=[
            make_effect("step_saturation", knee_mm=3.5, slope=0.2),
            make_effect("backlash", gap_mm=0.3),
        ],
    )
    chosen = str(args.workers) if args.workers else ""
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "steplog.csv"
        write_steplog(log, generate_steplog(spec, args.runs, args.steps, seed=args.seed))
        cmd = [
            sys.executable,
            "-m",
            "tools.cli",
            "analyze",
            str(log),
            "--json-out",
            str(Path(tmp) / "out.json"),
            "--out",
            str(Path(tmp) / "report"),
            "--bootstrap",
            str(args.bootstrap),
            "--no-progress",
        ]
        runs = [_timed(cmd, chosen)]
        if args.serial:
            runs.append(_timed(cmd, "1"))
    main = runs[0]
    n_workers = int(chosen) if chosen else workers()
    n = args.runs * args.steps
    found = ",".join(e["name"] for e in main.out["effects"])
    rows = [
        {
            "steps": n,
            "runs": args.runs,
            "bootstrap": args.bootstrap,
            "workers": r.workers,
            "wall_s": r.wall_s,
            "cpu_s": r.cpu_s,
            "load_1min": r.load_1min,
            "free_cores_wall_s": critical_path(r.trace, 1 if r.workers == "1" else n_workers),
            "peak_rss_mib": r.peak_rss_mib,
            "target_s": TARGET_S,
            "effects": ",".join(e["name"] for e in r.out["effects"]),
        }
        for r in runs
    ]
    figures = {
        "steps": n,
        "workers": n_workers,
        "wall_s": main.wall_s,
        "cpu_s": main.cpu_s,
        "free_cores_wall_s": critical_path(main.trace, n_workers),
        "one_core_wall_s": critical_path(main.trace, 1),
        "load_1min": main.load_1min,
        "peak_rss_mib": main.peak_rss_mib,
        "target_wall_s": TARGET_S,
        "meets_target": main.wall_s <= TARGET_S,
        "effects_found": found,
        "truth": "step_saturation,backlash",
        "candidate_effects": len(CANDIDATES),
    }
    res = BenchResult(NAME, rows, figures)
    if args.serial:
        serial = runs[1]
        same = _comparable(serial.out) == _comparable(main.out)
        figures |= {
            "serial_wall_s": serial.wall_s,
            "serial_cpu_s": serial.cpu_s,
            "serial_load_1min": serial.load_1min,
            "speedup": serial.wall_s / main.wall_s if main.wall_s > 0 else 0.0,
            "serial_results_equal": same,
        }
        if not same:
            res.notes.append("the one-process analysis found otherwise: see OUT.json of each")
    return res.with_target("wall time", main.wall_s, TARGET_S, unit=" s")


def _comparable(out: dict) -> dict:
    """OUT.json without what names the run's own files."""
    return {k: v for k, v in out.items() if k not in ("steplog", "plant_file")}
