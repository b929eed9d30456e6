"""`rcs bench hidden`: the hidden-effect set (`tools/analysis/hidden`), logs generated from
docs/analysis.md by a generator that never imports the plant, each judged right or wrong."""

from __future__ import annotations

import argparse
import time

from tools.bench import BenchResult

NAME = "hidden"
DESCRIPTION = (
    "rcs analyze on the hidden-effect set (library effects at the noise floor and at the "
    "edges of their range, combinations, short logs, physics outside the library): the score"
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--only", default="", help="comma-separated case names (or prefixes)")
    parser.add_argument("--bootstrap", type=int, default=20, help="bootstrap replicates")


def run(args: argparse.Namespace) -> BenchResult:
    from tools.analysis.hidden.cases import all_cases
    from tools.analysis.hidden.run import analyse_case

    cases = all_cases()
    if args.only:
        want = [w.strip() for w in args.only.split(",") if w.strip()]
        cases = [c for c in cases if any(c.name.startswith(w) for w in want)]
        if not cases:
            raise ValueError(f"no hidden case matches --only {args.only}")
    rows = []
    t0 = time.perf_counter()
    for c in cases:
        t = time.perf_counter()
        v = analyse_case(c, args.bootstrap)
        rows.append(
            {
                "case": c.name,
                "right": "yes" if v.right else "NO",
                "found": ",".join(v.found) or "-",
                "unexplained": v.unexplained,
                "why": v.why,
                "wall_s": time.perf_counter() - t,
            }
        )
    n_right = sum(r["right"] == "yes" for r in rows)
    figures = {
        "cases": len(rows),
        "right": n_right,
        "score": n_right / max(len(rows), 1),
        "wall_s": time.perf_counter() - t0,
        "wrong": [r["case"] for r in rows if r["right"] != "yes"],
    }
    return BenchResult(NAME, rows, figures).with_target(
        "cases right", n_right, len(rows), at_most=False
    )
