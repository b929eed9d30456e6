"""`rcs bench NAME [--json | --json-out PATH]`: run one benchmark, print its table (or its
figures as JSON).

Only the named benchmark's module is imported; `rcs bench --help` lists them all."""

from __future__ import annotations

import argparse
import os
from types import ModuleType

from tools import commands
from tools.bench import discover, load, names
from tools.commands import add_json_options, emit_json


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="run a benchmark and print its figures")
    bench_sub = parser.add_subparsers(dest="bench", metavar="NAME", required=True)
    wanted = [a for a in commands.ARGV if not a.startswith("-")][1:2]
    # the one asked for is imported; with none (help, or a name that is not one) every one is
    only = wanted[0] if wanted and wanted[0] in names() else None
    modules = {only: load(only)} if only else discover()
    for name, module in sorted(modules.items()):
        add_bench(bench_sub, name, module)


def add_bench(bench_sub: argparse._SubParsersAction, name: str, module: ModuleType) -> None:
    # argparse formats help with %: a description saying "95 % intervals" must not be a format
    p = bench_sub.add_parser(name, help=module.DESCRIPTION.replace("%", "%%"))
    add_json_options(p, "the figures")
    module.add_arguments(p)
    p.set_defaults(func=_run, module=module)


def _run(args: argparse.Namespace) -> int:
    # benchmarks start their own simulated daemons: never on this machine's /etc/rcs files
    os.environ["RCS_CONFIG_DIR"] = ""
    result = args.module.run(args)
    if not emit_json(args, result.to_json(), f"rcs bench {result.name}"):
        print(f"# rcs bench {result.name}")
        print(result.table())
    return 0
