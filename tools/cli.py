"""`rcs`: one entry point, one module per sub-command in `tools/commands/` (each defines
`register(subparsers)` and sets `func` on its parser), discovered at start-up so that adding a
command never touches this file."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import tools.commands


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
