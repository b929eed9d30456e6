"""`rcs`: one entry point, one module per sub-command in `tools/commands/` (each defines
`register(subparsers)` and sets `func` on its parser), discovered at start-up so that adding a
command never touches this file."""

from __future__ import annotations

import os

# The offline tools solve many small problems (fits of a few parameters, 3-step windows): a
# multi-threaded BLAS spends more on waking threads than it saves (rcs analyze: 16 s → 9 s on
# 2 cores). Set before numpy is first imported; an explicit setting in the environment wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import pkgutil  # noqa: E402
import sys  # noqa: E402

import tools.commands  # noqa: E402


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rcs", description="Robotic catheter system: diagnostics, loopback, analysis."
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(tools.commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"tools.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
